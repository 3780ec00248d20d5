"""Command-line front end: ``./pvrt SUBCOMMAND ...`` and ``blender -b --command pvrt ...``.

Every subcommand prints one JSON object as its last stdout line. Bad input exits with code 2
and a one-line message on stderr that names the file and the problem.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

EXIT_BAD_INPUT = 2


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def _raw_options(args) -> dict:
    opts = {}
    if getattr(args, "shape", None):
        opts["shape"] = tuple(int(s) for s in args.shape.split(","))
    if getattr(args, "dtype", None):
        opts["dtype"] = args.dtype
    if getattr(args, "spacing", None):
        opts["spacing"] = tuple(float(s) for s in args.spacing.split(","))
    if getattr(args, "endian", None):
        opts["endian"] = args.endian
    return opts


def _add_raw_options(p):
    p.add_argument("--shape", help="raw files: X,Y,Z")
    p.add_argument("--dtype", help="raw files: uint8, int16, float32, ...")
    p.add_argument("--spacing", help="voxel size in mm: SX,SY,SZ")
    p.add_argument("--endian", choices=["little", "big"], help="raw files: byte order")


def cmd_info(args) -> dict:
    from . import pipeline, readers

    vol = pipeline.load_volume(args.file, **_raw_options(args))
    return readers.volume_info(vol)


def _new_file():
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)


def _save(out: Path):
    import bpy

    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out.resolve()), relative_remap=True)


def cmd_import(args) -> dict:
    from . import pipeline

    out = Path(args.output)
    if out.suffix != ".blend":
        raise CliError(f"{out}: the output must be a .blend file")
    started = time.perf_counter()
    vol = pipeline.load_volume(args.file, **_raw_options(args))
    _new_file()
    imported = pipeline.import_volume(
        vol, preset=args.preset, iso=args.iso, max_vertices=args.max_vertices,
        min_component_voxels=args.min_component_voxels,
        vdb_path=pipeline.cache_dir_for(out) / "volume.vdb")
    _save(out)
    return {"output": str(out), "iso": imported.iso, "shape": list(vol.shape),
            "vertices_full": imported.stats["vertices_full"],
            "vertices": imported.stats["vertices"], "faces": imported.stats["faces"],
            "specks_removed": imported.stats["specks_removed"],
            "cavity_voxels_filled": imported.stats["cavity_voxels_filled"],
            "preset": imported.surface_object["pvrt_preset"],
            "seconds": round(time.perf_counter() - started, 3)}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pvrt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="print a volume's shape, spacing, range and orientation")
    p.add_argument("file")
    _add_raw_options(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("import", help="write a .blend with the volume and its isosurface")
    p.add_argument("file", help="a scan file or folder, or 'phantom[:N]'")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--preset", help="transfer function preset")
    p.add_argument("--iso", type=float, help="isosurface level (default: lowest visible value)")
    p.add_argument("--max-vertices", type=int)
    p.add_argument("--min-component-voxels", type=int, default=27)
    _add_raw_options(p)
    p.set_defaults(func=cmd_import)
    for extra in _EXTRA_COMMANDS:
        extra(sub)
    return parser


#: Functions that add subcommands (bake, fit, report, run, render) to the parser.
_EXTRA_COMMANDS = []


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except (CliError, ValueError, OSError) as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"pvrt {args.command}: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    sys.stdout.flush()
    print(json.dumps(result))
    return 0
