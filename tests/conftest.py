"""Test isolation, after Molecular Nodes: the extension is installed into a private
extensions repository and enabled the way Blender enables an installed extension; every test
starts from a fresh empty file.

The enabled package (``bl_ext.pvrt_test.pvrt``) and all its submodules are aliased as
``pvrt`` so that tests write ``from pvrt.addon import sh`` and get the very modules that the
registered operators use.
"""

import importlib
import os
import pkgutil
import shutil
import sys
import tempfile
from pathlib import Path

import bpy
import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"
REPO_MODULE = "pvrt_test"
PACKAGE = f"bl_ext.{REPO_MODULE}.pvrt"

_ext_dir = Path(tempfile.mkdtemp(prefix="pvrt-ext-"))


def _install_extension():
    os.symlink(ROOT, _ext_dir / "pvrt")
    repos = bpy.context.preferences.extensions.repos
    repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=str(_ext_dir),
              source="USER")
    bpy.ops.preferences.addon_enable(module=PACKAGE)
    package = importlib.import_module(PACKAGE)
    for info in pkgutil.walk_packages(package.__path__, PACKAGE + "."):
        if ".tests" in info.name or ".tools" in info.name or ".benchmarks" in info.name:
            continue
        importlib.import_module(info.name)
    for name in list(sys.modules):
        if name == PACKAGE or name.startswith(PACKAGE + "."):
            sys.modules["pvrt" + name[len(PACKAGE):]] = sys.modules[name]


_install_extension()


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_ext_dir, ignore_errors=True)
    session.config._pvrt_exitstatus = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """The last hook of the run, after the summary: free what keeps the process alive, then
    end the process where ``bpy`` can hang at exit (Blender 4.5, ``compat.EXIT_MAY_HANG``)."""
    from pvrt.addon import bake, compat

    bake.release_renderer()
    if compat.EXIT_MAY_HANG and hasattr(config, "_pvrt_exitstatus"):
        compat.exit_process(config._pvrt_exitstatus)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: runs a real Cycles bake (end to end)")


@pytest.fixture(autouse=True)
def fresh_file():
    """Every test starts with an empty scene; the extension stays enabled."""
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture
def shared_data():
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA
