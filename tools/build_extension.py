"""Build the installable extension zips with Blender's own extension tool.

    python tools/build_extension.py --out dist                      # what `make extension` runs
    python tools/build_extension.py --out build/x --platform linux-x64 --python 3.11

Steps:
1. Resolve the wheels the extension needs at run time, per target (platform, Python): start
   from RUNTIME_ROOTS, follow each wheel's own ``Requires-Dist`` (markers evaluated for that
   target), skip what Blender bundles (numpy). Versions come from the pins in requirements.txt
   (the versions the test suite runs against); an unpinned dependency is an error.
2. Download missing wheels into ``wheels/`` (gitignored, reused) with
   ``pip download --only-binary=:all: --no-deps --platform ... --python-version ...
   --implementation cp --abi ...``. Wheels already there that fit the target are reused.
3. Stage a copy of the extension (the files the committed manifest's [build] rules select, plus
   a few build-only paths excluded here) into ``build/extension/...``, with the wheels under
   ``./wheels/`` and a manifest copy that adds ``platforms`` and ``wheels``. The committed
   ``blender_manifest.toml`` is never touched. (blender_ext.py needs the manifest at the root
   of ``--source-dir`` and skips symlinks, so the staging tree holds real copies / hard links.)
4. ``blender_ext.py build --split-platforms --output-dir|--output-filepath ...``, then
   ``blender_ext.py validate`` on every zip, then a check that every zip holds exactly one
   wheel per required distribution for each of its Pythons.

One zip per platform serves both Pythons. Blender (bl_pkg, read in bpy 5.0.1:
``bl_extension_ops._extensions_wheel_filter_for_this_system``) filters an extension's wheels
by platform AND by Python version (the wheel's python tag must equal the running
``sys.version_info[:2]``, or be abi3 no newer than it) before installing them, and
``bl_pkg.manifest_compatible_with_wheel_data_or_error`` computes the extension's Python
versions as the union over its wheels. So a linux-x64 zip holding cp311 and cp313 wheels
installs only the cp311 ones in Blender 4.5-5.0 and, by the same code, only the cp313 ones in
Blender 5.1+ (not run here: no Python 3.13 Blender on this machine); the pure-Python wheels
(py3-none-any) are shared. tests/test_extension_install.py checks this
in bpy 5.0.1: the full linux-x64 zip installs its cp311 wheels only. With ``--python`` a
subset can be built; such zips carry the Python tag in their name
(``pvrt-0.1.0-cp311-linux_x64.zip``) so they never collide with the full ones.

A build whose inputs (staged files, wheel names and sizes, this script, blender_ext.py) match
the previous one in the same output directory is not redone (``--force`` rebuilds).
"""

from __future__ import annotations

import argparse
import email.parser
import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

from packaging import tags as pkg_tags
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name, parse_wheel_filename
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "blender_manifest.toml"
REQUIREMENTS = ROOT / "requirements.txt"
WHEELS_DIR = ROOT / "wheels"
STAGING_ROOT = ROOT / "build" / "extension"

# What the extension imports at run time beyond Blender's bundled modules. Their dependencies
# are found from the wheels' metadata.
RUNTIME_ROOTS = ["scikit-image", "nibabel", "pydicom", "pylibjpeg", "pylibjpeg-libjpeg",
                 "pylibjpeg-openjpeg", "pynrrd", "threadpoolctl"]
# Blender bundles these; bundling another copy would shadow Blender's own (and bpy pins numpy).
BUNDLED_BY_BLENDER = {"numpy"}

# Build-only paths that the committed manifest's [build] exclusions do not cover (yet).
EXTRA_EXCLUDES = ["/.*", "/build/", "/bench-out/", "*.pyc", "*.zip", "/wheels/"]


@dataclass(frozen=True)
class Platform:
    blender: str            # Blender's platform name, as in the manifest's `platforms`
    pip_platforms: tuple    # wheel platform tags accepted, best first
    markers: tuple          # PEP 508 marker environment (platform part), (key, value) pairs


def _manylinux(arch):
    # Blender 4.5+ official Linux builds need glibc >= 2.28: accept manylinux up to 2_28.
    tags_ = [f"manylinux_2_{minor}_{arch}" for minor in range(28, 16, -1)]
    return tuple(tags_ + [f"manylinux2014_{arch}", f"manylinux2010_{arch}", f"manylinux1_{arch}"])


def _macos(arch, newest=(12, 0)):
    # Blender 4.5 supports macOS 11.2+, but scipy 1.17's arm64 wheels start at macOS 12.0
    # (there are also 14.0 "Accelerate" builds). Accept up to 12.0 so the wheels run on 12+.
    out = []
    for major in range(newest[0], 10, -1):
        out += [f"macosx_{major}_0_{arch}", f"macosx_{major}_0_universal2"]
    return tuple(out)


def _markers(sys_platform, platform_system, platform_machine, os_name):
    return tuple(dict(sys_platform=sys_platform, platform_system=platform_system,
                      platform_machine=platform_machine, os_name=os_name).items())


PLATFORMS = {
    "linux-x64": Platform("linux-x64", _manylinux("x86_64"),
                          _markers("linux", "Linux", "x86_64", "posix")),
    "windows-x64": Platform("windows-x64", ("win_amd64",),
                            _markers("win32", "Windows", "AMD64", "nt")),
    "macos-arm64": Platform("macos-arm64", _macos("arm64"),
                            _markers("darwin", "Darwin", "arm64", "posix")),
}
# Blender 4.5 LTS - 5.0 run CPython 3.11, Blender 5.1+ run CPython 3.13.
PYTHONS = {"3.11": "3.11.11", "3.13": "3.13.5"}


@dataclass(frozen=True)
class Target:
    platform: Platform
    python: str  # "3.11"

    @property
    def py_nodot(self):
        return self.python.replace(".", "")

    @property
    def name(self):
        return f"{self.platform.blender}/cp{self.py_nodot}"

    def marker_env(self, extra=""):
        env = dict(self.platform.markers)
        env.update(python_version=self.python, python_full_version=PYTHONS[self.python],
                   implementation_name="cpython", platform_python_implementation="CPython",
                   implementation_version=PYTHONS[self.python], platform_release="",
                   platform_version="", extra=extra)
        return env

    def supported_tags(self):
        """Tags a CPython of this version on this platform accepts, best first (as pip ranks)."""
        ver = tuple(int(p) for p in self.python.split("."))
        interp = f"cp{self.py_nodot}"
        plats = list(self.platform.pip_platforms)
        return list(pkg_tags.cpython_tags(ver, abis=[interp, "abi3", "none"], platforms=plats)) + \
            list(pkg_tags.compatible_tags(ver, interpreter=interp, platforms=plats))


def log(*args):
    print("[build_extension]", *args, flush=True)


def read_pins(path=REQUIREMENTS, env=None):
    """``{name: version}`` of the ``==`` pins in ``path``; a pin with a marker (one version
    per Python, e.g. ``; python_version < "3.13"``) counts where ``env`` (a target's
    ``marker_env()``) satisfies it, and never without ``env``."""
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("-"):
            continue
        req = Requirement(line)
        if req.marker is not None and (env is None or not req.marker.evaluate(env)):
            continue
        specs = list(req.specifier)
        if len(specs) == 1 and specs[0].operator == "==":
            pins[canonicalize_name(req.name)] = specs[0].version
    return pins


def wheel_metadata_requires(wheel_path):
    with zipfile.ZipFile(wheel_path) as zf:
        name = next(n for n in zf.namelist()
                    if n.count("/") == 1 and n.endswith(".dist-info/METADATA"))
        msg = email.parser.BytesParser().parsebytes(zf.read(name), headersonly=True)
    return [Requirement(r) for r in (msg.get_all("Requires-Dist") or [])]


class WheelCache:
    """``wheels/``: reuse what fits a target, download (pip) what is missing."""

    def __init__(self, directory=WHEELS_DIR):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.downloaded = 0

    def find(self, target, name, version):
        ranks = {t: i for i, t in enumerate(target.supported_tags())}
        best = None
        for path in self.dir.glob("*.whl"):
            try:
                wname, wver, _build, wtags = parse_wheel_filename(path.name)
            except Exception:
                continue
            if wname != name or wver != Version(version):
                continue
            rank = min((ranks[t] for t in wtags if t in ranks), default=None)
            if rank is not None and (best is None or rank < best[0]):
                best = (rank, path)
        return best[1] if best else None

    def download(self, target, pins):
        """pip download ``name==version`` for every (name, version) in ``pins`` (one pip call)."""
        if not pins:
            return
        cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check",
               "--no-input", "--progress-bar", "off", "--only-binary=:all:", "--no-deps",
               "--implementation", "cp", "--python-version", target.python,
               "--abi", f"cp{target.py_nodot}", "--abi", "abi3", "--abi", "none",
               "--dest", str(self.dir)]
        for plat in target.platform.pip_platforms:
            cmd += ["--platform", plat]
        cmd += [f"{n}=={v}" for n, v in sorted(pins.items())]
        log(f"{target.name}: pip download {' '.join(cmd[-len(pins):])}")
        t0 = time.time()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
            raise SystemExit(f"pip download failed for {target.name}: {sorted(pins)}")
        self.downloaded += len(pins)
        log(f"{target.name}: downloaded {len(pins)} wheel(s) in {time.time() - t0:.1f} s")


# The numpy of each Python's Blender lines, as their test venvs pin it (1.26 for 4.5-5.0, 2.x
# for 5.2-5.3). The bundled wheels' numpy requirements are checked against it.
BLENDER_NUMPY = {python: read_pins(ROOT / "requirements" / f"blender-{line}.txt")["numpy"]
                 for python, line in (("3.11", "5.0"), ("3.13", "5.3"))}


def resolve_target(target, pins, cache):
    """Return {dist name: wheel path} for everything the extension needs on ``target``."""
    resolved = {}
    extras_of = {}                        # name -> extras requested by dependants
    constraints = {}                      # name -> [(requirement, required by)]
    pending = [canonicalize_name(n) for n in RUNTIME_ROOTS]
    while pending:
        pending = sorted(set(pending))
        for name in pending:
            if name not in pins:
                raise SystemExit(
                    f"{target.name}: '{name}' is needed at run time but has no '==' pin in "
                    f"{REQUIREMENTS.name}; pin it there (the tests run against those versions)")
        cache.download(target, {n: pins[n] for n in pending
                                if cache.find(target, n, pins[n]) is None})
        next_pending = []
        for name in pending:
            path = cache.find(target, name, pins[name])
            if path is None:
                raise SystemExit(f"{target.name}: no wheel of {name}=={pins[name]} fits "
                                 f"(tags tried: {target.platform.pip_platforms})")
            resolved[name] = path
            for dep in wheel_metadata_requires(path):
                if dep.marker is not None and not any(
                        dep.marker.evaluate(target.marker_env(extra=e))
                        for e in extras_of.get(name, {""})):
                    continue
                dep_name = canonicalize_name(dep.name)
                constraints.setdefault(dep_name, []).append((dep, name))
                if dep_name in BUNDLED_BY_BLENDER:
                    continue
                wanted = extras_of.get(dep_name, {""}) | set(dep.extras)
                if wanted != extras_of.get(dep_name, {""}):
                    extras_of[dep_name] = wanted
                    resolved.pop(dep_name, None)  # (re)visit for the extra's dependencies
                if dep_name not in resolved:
                    next_pending.append(dep_name)
        pending = next_pending

    unchecked = []
    for dep_name, reqs in sorted(constraints.items()):
        have = pins.get(dep_name) if dep_name not in BUNDLED_BY_BLENDER else \
            BLENDER_NUMPY.get(target.python) if dep_name == "numpy" else None
        for req, by in reqs:
            if have is None:
                if req.specifier:
                    unchecked.append(f"{by}: {req}")
            elif not req.specifier.contains(have, prereleases=True):
                raise SystemExit(f"{target.name}: {dep_name}=={have} does not satisfy '{req}' "
                                 f"(required by {by})")
    if unchecked:
        log(f"{target.name}: needs from Blender's own modules (version unknown here, not "
            f"checked): {'; '.join(unchecked)}")
    return resolved


def find_blender_ext():
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("the bpy module is not installed in this Python (run `make venv`)")
    for base in spec.submodule_search_locations:
        hits = sorted(Path(base).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if hits:
            return hits[-1]
    raise SystemExit("blender_ext.py not found inside the bpy module")


def load_blender_ext(path):
    spec = importlib.util.spec_from_file_location("_pvrt_blender_ext", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def source_files(blender_ext, manifest_data):
    """The files blender_ext.py would pack from the repository root, by its own rules."""
    patterns = list(manifest_data.get("build", {}).get("paths_exclude_pattern", []))
    match = blender_ext.PathPatternMatch(patterns + EXTRA_EXCLUDES)

    def keep(rel, is_dir):
        rel = rel.replace(os.sep, "/")
        return not match.test_path(rel + "/" if is_dir else rel)

    files = [rel for _abs, rel in blender_ext.scandir_recursive(str(ROOT), filter_fn=keep)]
    return sorted(f for f in files if f != MANIFEST.name)


def toml_list(values):
    return "[\n" + "".join(f'  "{v}",\n' for v in values) + "]"


def staged_manifest(manifest_text, platforms, wheels):
    """The committed manifest plus top-level ``platforms`` and ``wheels`` (before any table)."""
    lines = manifest_text.splitlines(keepends=True)
    at = next((i for i, ln in enumerate(lines) if re.match(r"\s*\[", ln)), len(lines))
    added = ("\n# Added by tools/build_extension.py (staging copy only).\n"
             f"platforms = {toml_list(platforms)}\n"
             f"wheels = {toml_list(wheels)}\n\n")
    return "".join(lines[:at]) + added + "".join(lines[at:])


def link_or_copy(src, dst):
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def stage(staging, files, manifest_text, wheel_paths):
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    for rel in files:
        dst = staging / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst)
    for path in wheel_paths:
        link_or_copy(path, staging / "wheels" / path.name)
    (staging / MANIFEST.name).write_text(manifest_text)


def fingerprint(staging, extra_files):
    h = hashlib.sha256()
    for path in sorted(p for p in staging.rglob("*") if p.is_file()):
        rel = path.relative_to(staging).as_posix()
        h.update(rel.encode() + b"\0")
        if path.suffix == ".whl":  # wheel files are immutable per name; size guards truncation
            h.update(str(path.stat().st_size).encode())
        else:
            h.update(path.read_bytes())
        h.update(b"\0")
    for path in extra_files:
        h.update(Path(path).read_bytes())
    return h.hexdigest()


def run_ext(blender_ext_path, *args):
    cmd = [sys.executable, str(blender_ext_path), *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout + proc.stderr)
        raise SystemExit(f"blender_ext.py {args[0]} failed (exit {proc.returncode})")
    return proc.stdout


def check_zip(zip_path, targets, required):
    """Every Python of the zip finds exactly one wheel per required distribution."""
    with zipfile.ZipFile(zip_path) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read(MANIFEST.name).decode())
    wheels = manifest.get("build", {}).get("generated", {}).get("wheels", manifest.get("wheels"))
    missing_files = [w for w in wheels if w.lstrip("./") not in names]
    if missing_files:
        raise SystemExit(f"{zip_path.name}: manifest lists wheels not in the zip: {missing_files}")
    for target in targets:
        ranks = set(target.supported_tags())
        have = {}
        for w in wheels:
            wname, _v, _b, wtags = parse_wheel_filename(Path(w).name)
            if ranks & set(wtags):
                have.setdefault(wname, []).append(w)
        # Blender installs every wheel whose tags fit (it does not read markers), so a pure
        # wheel needed by one Python only (importlib-resources, for 3.11) is also installed on
        # the other: harmless. What matters: each required distribution exactly once.
        want = set(required[target.name])
        lacking = sorted(want - set(have))
        doubled = sorted(n for n, v in have.items() if len(v) != 1)
        if lacking or doubled:
            raise SystemExit(f"{zip_path.name}: {target.name}: missing wheels {lacking}, "
                             f"more than one wheel for {doubled}")
    return wheels


class BuildLock:
    """One build at a time per checkout (two `make test` runs share build/ and wheels/)."""

    def __enter__(self):
        STAGING_ROOT.mkdir(parents=True, exist_ok=True)
        self.fh = open(STAGING_ROOT / ".lock", "w")
        try:
            import fcntl
        except ImportError:  # Windows: no lock, builds are rarely concurrent there
            return self
        fcntl.flock(self.fh, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        self.fh.close()


def main(argv=None):
    with BuildLock():
        return _main(argv)


def _main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="dist", help="output directory for the zips")
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                        help="platform(s) to build (default: all)")
    parser.add_argument("--python", action="append", choices=sorted(PYTHONS),
                        help="Python version(s) whose wheels go into the zips (default: all)")
    parser.add_argument("--wheels-dir", default=str(WHEELS_DIR))
    parser.add_argument("--force", action="store_true", help="rebuild even if up to date")
    args = parser.parse_args(argv)

    t_start = time.time()
    platforms = [PLATFORMS[p] for p in (args.platform or PLATFORMS)]
    pythons = sorted(set(args.python or PYTHONS))
    targets = [Target(p, py) for p in platforms for py in pythons]
    out_dir = Path(args.out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)

    manifest_text = MANIFEST.read_text()
    manifest_data = tomllib.loads(manifest_text)
    for key in ("platforms", "wheels"):
        if key in manifest_data:
            raise SystemExit(f"{MANIFEST.name} already sets '{key}'; this script generates it")
    ext_id, ext_version = manifest_data["id"], manifest_data["version"]

    # 1-2. Wheels.
    cache = WheelCache(args.wheels_dir)
    required = {}
    wheel_paths = set()
    for target in targets:
        pins = read_pins(env=target.marker_env())
        resolved = resolve_target(target, pins, cache)
        required[target.name] = sorted(resolved)
        wheel_paths.update(resolved.values())
        log(f"{target.name}: {len(resolved)} wheels: "
            + ", ".join(f"{n}=={pins[n]}" for n in sorted(resolved)))
    wheel_paths = sorted(wheel_paths, key=lambda p: p.name)

    # 3. Staging copy.
    blender_ext_path = find_blender_ext()
    blender_ext = load_blender_ext(blender_ext_path)
    files = source_files(blender_ext, manifest_data)
    all_pythons = pythons == sorted(PYTHONS)
    py_tag = "" if all_pythons else "-".join(f"cp{p.replace('.', '')}" for p in pythons)
    staging = STAGING_ROOT / f"{out_dir.name}-{hashlib.sha1(str(out_dir).encode()).hexdigest()[:8]}"
    stage(staging, files,
          staged_manifest(manifest_text, [p.blender for p in platforms],
                          [f"./wheels/{p.name}" for p in wheel_paths]),
          wheel_paths)

    base = f"{ext_id}-{ext_version}" + (f"-{py_tag}" if py_tag else "")
    zips = [out_dir / f"{base}-{p.blender.replace('-', '_')}.zip" for p in platforms]
    stamp_path = out_dir / f".{base}.build-inputs.json"
    digest = fingerprint(staging, [__file__, blender_ext_path])
    stamp = {"inputs": digest, "zips": [z.name for z in zips]}
    up_to_date = (not args.force and stamp_path.exists() and all(z.exists() for z in zips)
                  and json.loads(stamp_path.read_text()) == stamp)

    # 4. Build with Blender's tool, validate, check.
    if up_to_date:
        log(f"up to date (same inputs as the last build): {', '.join(z.name for z in zips)}")
    else:
        stamp_path.unlink(missing_ok=True)
        build_args = ["build", "--source-dir", staging, "--split-platforms"]
        if py_tag:
            build_args += ["--output-filepath", out_dir / f"{base}.zip"]
        else:
            build_args += ["--output-dir", out_dir]
        t0 = time.time()
        run_ext(blender_ext_path, *build_args)
        log(f"built {len(zips)} zip(s) in {time.time() - t0:.1f} s")
    for platform, z in zip(platforms, zips):
        if not z.exists():
            raise SystemExit(f"expected {z} was not produced")
        run_ext(blender_ext_path, "validate", z)
        wheels = check_zip(z, [t for t in targets if t.platform == platform], required)
        log(f"{z.relative_to(out_dir.parent)}: "
            f"{z.stat().st_size / 1e6:.1f} MB, {len(wheels)} wheels, python "
            f"{', '.join(pythons)}, validated")
    if not up_to_date:
        stamp_path.write_text(json.dumps(stamp, indent=1))
    log(f"done in {time.time() - t_start:.1f} s ({cache.downloaded} wheel(s) downloaded)")
    return zips


if __name__ == "__main__":
    main()
