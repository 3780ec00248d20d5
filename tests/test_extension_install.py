"""The linux-x64 zip installs, enables, bakes and goes away again, the way a user installs it.

The zip is built by ``tools/build_extension.py`` (Blender's own extension tool; reused when the
sources and wheels are unchanged) exactly as ``make extension`` builds it for linux-x64, with
the wheels of both Pythons (cp311 for Blender 4.5-5.0, cp313 for 5.1+), into
``build/test-extension``. It is installed with ``bpy.ops.extensions.package_install_files``
into a private repository in a temporary folder, with ``BLENDER_USER_EXTENSIONS`` pointing to a
temporary folder as well, so the wheels land in a private ``.local/lib/python3.X/site-packages``
and nothing is installed under ~/.config/blender. The test checks that Blender installed the
wheels of its own Python only (cp311 on 4.5 / 5.0, cp313 on 5.2 / 5.3), that the bundled
packages import from there (numpy from Blender's own), and that the installed package imports
a volume and bakes a few of its rays.

The development copy that conftest enables (``bl_ext.pvrt_test.pvrt``) registers the same
operator, panel and ``Scene.pvrt`` names; two enabled copies would overwrite each other's RNA
registrations, and disabling one would remove the other's. So the development copy is disabled
for the duration of this test and enabled again afterwards (same module objects, so the
``pvrt`` aliases stay valid).

Time here: about 6 s with the wheels in ``wheels/``; with an empty ``wheels/`` the download of
the 17 linux wheels (about 120 MB) adds about 10 s.
"""

import importlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
import zipfile
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parent.parent
DEV_PACKAGE = "bl_ext.pvrt_test.pvrt"
REPO_MODULE = "pvrt_install_test"
PACKAGE = f"bl_ext.{REPO_MODULE}.pvrt"
BUILD_OUT = ROOT / "build" / "test-extension"

# Run with the private site-packages first: every bundled distribution must come from there,
# numpy from Blender's (here: the venv's) own.
WHEEL_CHECK = r"""
import importlib, json, sys
site = sys.argv[1]
sys.path.insert(0, site)
mods = ["skimage", "skimage.measure", "scipy.ndimage", "imageio", "tifffile", "networkx",
        "lazy_loader", "PIL.Image", "packaging.version", "nibabel", "pydicom", "nrrd",
        "typing_extensions", "importlib_resources", "threadpoolctl", "pylibjpeg", "libjpeg",
        "openjpeg"]
out = {m: importlib.import_module(m).__file__ for m in mods}
import pydicom
from pydicom.data import get_testdata_file
# the bundled decoders: JPEG-LS (libjpeg) and JPEG 2000 (openjpeg) twins of MR_small
out["decoded_equal"] = [bool((pydicom.dcmread(get_testdata_file(name)).pixel_array
                              == pydicom.dcmread(get_testdata_file("MR_small.dcm")).pixel_array
                              ).all())
                        for name in ("MR_small_jpeg_ls_lossless.dcm", "MR_small_jp2klossless.dcm")]
import numpy as np, skimage.measure
v, f, _n, _x = skimage.measure.marching_cubes(np.pad(np.ones((4, 4, 4)), 2), 0.5)
out["numpy"] = np.__file__
out["marching_cubes"] = [len(v), len(f)]
print(json.dumps(out))
"""


def _build_zip():
    t0 = time.time()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "build_extension.py"), "--out", str(BUILD_OUT),
         "--platform", "linux-x64"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    zip_path = BUILD_OUT / f"{manifest['id']}-{manifest['version']}-linux_x64.zip"
    assert zip_path.is_file(), proc.stdout[-3000:]
    print(f"build_extension: {time.time() - t0:.1f} s\n{proc.stdout}")
    return zip_path


def _modules_of(package):
    return sorted(n for n in sys.modules if n == package or n.startswith(package + "."))


def test_linux_zip_installs_enables_imports_and_uninstalls(monkeypatch):
    zip_path = _build_zip()
    prefs = bpy.context.preferences
    dev_module = sys.modules.get(DEV_PACKAGE)
    assert DEV_PACKAGE in prefs.addons

    tmp = Path(tempfile.mkdtemp(prefix="pvrt-install-"))
    repo_dir = tmp / "repo"
    user_ext = tmp / "user_extensions"
    site = user_ext / ".local" / "lib" / "python{}.{}".format(*sys.version_info[:2]) / \
        "site-packages"
    monkeypatch.setenv("BLENDER_USER_EXTENSIONS", str(user_ext))
    assert Path(bpy.utils.user_resource("EXTENSIONS")) == user_ext
    sys_path_before = list(sys.path)

    bpy.ops.preferences.addon_disable(module=DEV_PACKAGE)
    repo = prefs.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE,
                                      custom_directory=str(repo_dir), source="USER")
    try:
        # Install and enable through Blender's extension API.
        result = bpy.ops.extensions.package_install_files(
            filepath=str(zip_path), repo=REPO_MODULE, enable_on_install=True)
        assert result == {"FINISHED"}
        assert (repo_dir / "pvrt" / "blender_manifest.toml").is_file()
        assert not (repo_dir / "pvrt" / "tests").exists()
        assert PACKAGE in prefs.addons
        package = sys.modules[PACKAGE]
        assert Path(package.__file__).resolve().parent == (repo_dir / "pvrt").resolve()

        # The zip holds both Pythons' wheels; Blender installed this Python's only, privately.
        with zipfile.ZipFile(zip_path) as zf:
            bundled = [Path(n).name for n in zf.namelist() if n.endswith(".whl")]
        assert [w for w in bundled if "-cp313-" in w] and [w for w in bundled if "-cp311-" in w]
        assert not [w for w in bundled if w.startswith("numpy-")]
        installed = sorted(p.name for p in site.glob("*.dist-info"))
        names = {n.split("-")[0].lower() for n in installed}
        assert {"scikit_image", "scipy", "nibabel", "pydicom", "pynrrd", "pillow", "pylibjpeg",
                "pylibjpeg_libjpeg", "pylibjpeg_openjpeg"} <= names, installed
        assert "numpy" not in names
        so_files = [p.name for p in site.rglob("*.so")]
        tag = "-{}{}-".format(*sys.version_info[:2])
        assert so_files and not [s for s in so_files if ".cpython-3" in s and tag not in s]
        check = subprocess.run([sys.executable, "-c", WHEEL_CHECK, str(site)],
                               capture_output=True, text=True, timeout=300)
        assert check.returncode == 0, check.stderr[-3000:]
        files = json.loads(check.stdout.strip().splitlines()[-1])
        assert files.pop("decoded_equal") == [True, True]
        for mod, path in files.items():
            if mod in ("numpy", "marching_cubes"):
                continue
            assert Path(path).resolve().is_relative_to(site.resolve()), (mod, path)
        assert not Path(files["numpy"]).resolve().is_relative_to(site.resolve())
        assert files["marching_cubes"][0] > 0

        # One import through the installed package: volume, isosurface, Volume object.
        volume = importlib.import_module(PACKAGE + ".addon.volume")
        isosurface = importlib.import_module(PACKAGE + ".addon.isosurface")
        transfer = importlib.import_module(PACKAGE + ".addon.transfer")
        scene = importlib.import_module(PACKAGE + ".addon.scene")
        assert scene.__file__.startswith(str(repo_dir))
        vol = volume.phantom(16)
        tf = transfer.preset_for(vol)
        surface = isosurface.extract_isosurface(vol, tf.lowest_visible_value())
        assert len(surface.vertices) > 0
        obj = scene.create_volume_object(vol, tf, tmp / "phantom.vdb")
        assert obj.type == "VOLUME" and obj["pvrt_role"] == "volume"
        assert (tmp / "phantom.vdb").stat().st_size > 0
        assert hasattr(bpy.types.Scene, "pvrt")
        # ... and a little bake with the installed package's OSL camera
        bake = importlib.import_module(PACKAGE + ".addon.bake")
        directions = importlib.import_module(PACKAGE + ".addon.directions")
        small = isosurface.extract_isosurface(vol, tf.lowest_visible_value(), max_vertices=60)
        baked = bake.bake(scene.create_surface_object(small), obj,
                          directions.fibonacci_sphere(6), 1, cache_dir=tmp / "bake")
        assert baked.mask.shape == (len(small.vertices), 6) and baked.mask.any()
        assert baked.packed.shape == (baked.mask.sum(), 4) and baked.packed[:, 3].max() > 0.05

        # Disable, uninstall: nothing of it stays.
        bpy.ops.preferences.addon_disable(module=PACKAGE)
        assert PACKAGE not in prefs.addons
        result = bpy.ops.extensions.package_uninstall(repo_directory=str(repo_dir),
                                                      pkg_id="pvrt")
        assert result == {"FINISHED"}
        assert not (repo_dir / "pvrt").exists()
        assert not list(site.glob("*.dist-info")) if site.exists() else True
    finally:
        if PACKAGE in prefs.addons:
            bpy.ops.preferences.addon_disable(module=PACKAGE)
        prefs.extensions.repos.remove(repo)
        monkeypatch.undo()
        sys.path[:] = [p for p in sys.path if p in sys_path_before or not p.startswith(str(tmp))]
        bpy.ops.preferences.addon_enable(module=DEV_PACKAGE)
        shutil.rmtree(tmp, ignore_errors=True)

    assert not _modules_of(PACKAGE), _modules_of(PACKAGE)
    assert not _modules_of(f"bl_ext.{REPO_MODULE}")
    assert PACKAGE not in prefs.addons
    assert not [p for p in sys.path if p.startswith(str(tmp))]
    # The development copy is back, as the same module objects the `pvrt` aliases point to.
    assert DEV_PACKAGE in prefs.addons
    assert sys.modules[DEV_PACKAGE] is dev_module is sys.modules["pvrt"]
    assert hasattr(bpy.types.Scene, "pvrt")
    assert hasattr(bpy.types, "PVRT_OT_import_volume") and hasattr(bpy.types, "PVRT_PT_main")
