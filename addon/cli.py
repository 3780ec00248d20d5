"""Command-line front end: ``./pvrt SUBCOMMAND ...`` and ``blender -b --command pvrt ...``.

Every subcommand prints one JSON object as its last stdout line. Bad input exits with code 2
and a one-line message on stderr that names the file and the problem (``PVRT_DEBUG=1`` shows
the traceback instead). Progress goes to stderr as ``PVRT-PROGRESS {json}`` lines.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

EXIT_BAD_INPUT = 2
#: Smallest image side the comparison renders take (the report's views, ``render``).
MIN_RESOLUTION = 16


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error contract: one line on stderr, exit code 2 (``--help``
    still prints the usage)."""

    def error(self, message):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {' '.join(message.split())}\n")


def _at_least(minimum: int):
    """argparse type: an integer of at least ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value
    parse.__name__ = "integer"
    return parse


def _number(ok, wanted: str):
    """argparse type: a finite number for which ``ok(value)`` holds, else "must be
    ``wanted``"."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and ok(value)):
            raise argparse.ArgumentTypeError(f"must be {wanted}, got {text}")
        return value
    parse.__name__ = "number"
    return parse


_positive = _number(lambda v: v > 0, "a number above 0")
_finite = _number(lambda v: True, "a finite number")


#: Options whose value is a comma-separated vector that may start with a minus sign, which
#: argparse would take for an option (``--camera-direction -1,0,0``).
VECTOR_OPTIONS = ("--camera-direction", "--spacing", "--colour")


def _glue_vector_values(argv: list[str]) -> list[str]:
    """``[--spacing, -1,1,1]`` -> ``[--spacing=-1,1,1]`` for the ``VECTOR_OPTIONS``."""
    out, i = [], 0
    while i < len(argv):
        token = argv[i]
        if token in VECTOR_OPTIONS and i + 1 < len(argv) and \
                re.match(r"^-[\d.]", argv[i + 1]):
            out.append(f"{token}={argv[i + 1]}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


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
    if getattr(args, "series", None):
        opts["series"] = args.series
    return opts


def _add_extraction_options(p):
    """The isosurface options that ``import`` and ``run`` share."""
    p.add_argument("--max-vertices", type=_at_least(3))
    p.add_argument("--min-component-voxels", type=_at_least(0), default=27,
                   help="drop components with fewer visible voxels, unless they reach half "
                        "the transfer function's peak opacity (default 27)")
    p.add_argument("--refine", type=_finite, default=1.0,
                   help="extract the isosurface on a grid this many times finer (about "
                        "REFINE^2 as many vertices, for colours with sub-voxel detail; at "
                        "most 8, and at most 2^30 voxels resampled)")


def _add_sampling_options(p, directions_default=1000):
    """Directions, samples and the held-out set: what ``bake``, ``run`` and ``estimate``
    share (``run`` takes None, meaning 1,000 but not asked for explicitly: its budget)."""
    p.add_argument("--directions", type=_at_least(1), default=directions_default,
                   help="baked view directions (default 1000)")
    p.add_argument("--samples", type=_at_least(1), default=1,
                   help="Cycles samples per ray (ray-marched volumes: 1 spp has a noise floor "
                        "of about 50 dB, far above the fit's error)")
    p.add_argument("--heldout", type=_at_least(0), default=64,
                   help="held-out directions (0: none)")
    p.add_argument("--heldout-samples", type=_at_least(1),
                   help="default: 4 x samples, at least 16")


def _add_raw_options(p):
    p.add_argument("--shape", help="raw files: X,Y,Z")
    p.add_argument("--dtype", help="raw files: uint8, int16, float32, ...")
    p.add_argument("--spacing", help="voxel size in mm: SX,SY,SZ")
    p.add_argument("--endian", choices=["little", "big"], help="raw files: byte order")
    p.add_argument("--series", metavar="UID",
                   help="DICOM folders holding several series: the SeriesInstanceUID to read "
                        "(default: the one with the most files)")


def cmd_info(args) -> dict:
    from . import pipeline, readers

    vol = pipeline.load_volume(args.file, **_raw_options(args))
    return readers.volume_info(vol)


def _new_file():
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)


def cmd_import(args) -> dict:
    from . import pipeline

    out = Path(args.output)
    if out.suffix != ".blend":
        raise CliError(f"{out}: the output must be a .blend file")
    started = time.perf_counter()
    vol = pipeline.load_volume(args.file, **_raw_options(args))
    _new_file()
    vdb = pipeline.cache_dir_for(out) / "volume.vdb"
    made = [p for p in (vdb.parent, vdb) if not p.exists()]
    imported = pipeline.import_volume(
        vol, preset=args.preset, iso=args.iso, max_vertices=args.max_vertices,
        min_component_voxels=args.min_component_voxels, refine=args.refine, vdb_path=vdb)
    try:
        pipeline.save_blend(out)
    except (RuntimeError, OSError):
        for path in reversed(made):          # nothing half-written: the grid without its file
            path.unlink() if path.is_file() else shutil.rmtree(path, ignore_errors=True)
        raise
    return {"output": str(out), "iso": imported.iso, "shape": list(vol.shape),
            "vertices_full": imported.stats["vertices_full"],
            "vertices_full_estimated": bool(imported.stats["vertices_full_estimated"]),
            "vertices": imported.stats["vertices"], "faces": imported.stats["faces"],
            "specks_removed": imported.stats["specks_removed"],
            "cavity_voxels_filled": imported.stats["cavity_voxels_filled"],
            "preset": imported.surface_object["pvrt_preset"],
            "seconds": round(time.perf_counter() - started, 3)}


def _open(blend: str):
    import bpy

    path = Path(blend)
    if not path.is_file():
        raise CliError(f"{blend}: no such .blend file")
    bpy.ops.wm.open_mainfile(filepath=str(path.resolve()))
    return path.resolve()


def _surface(path):
    from . import scene

    obj = scene.find_object("surface")
    if obj is None:
        raise CliError(f"{path}: has no PVRT surface; run ./pvrt import first")
    return obj


def mode_specs(sh_arg: str, pca_args, interpolated: bool) -> list[str]:
    """Mode specs from the fit command's options (see ``modes``)."""
    specs = []
    for item in filter(None, (sh_arg or "").split(",")):
        specs.append("sh:auto" if item.strip() == "auto" else f"sh{int(item)}")
    for budget in pca_args:
        m, _, q = budget.partition(",")
        specs.append(f"pca{int(m)}" + (f"x{int(q)}" if q else ""))
    if interpolated:
        specs.append("interp")
    if not specs:
        raise CliError("nothing to fit: give --sh, --pca or --interpolated")
    return specs


def cmd_bake(args) -> dict:
    from . import bake, pipeline

    path = _open(args.blend)
    _surface(path)
    try:
        return pipeline.bake_blend(path, directions=args.directions, samples=args.samples,
                                   heldout=args.heldout, heldout_samples=args.heldout_samples,
                                   method=args.method, resume=args.resume, seed=args.seed,
                                   cluster=args.cluster, chunk_rays=args.chunk_rays,
                                   step_rate=args.step_rate,
                                   editable_colours=args.editable_colours)
    except bake.BakeError as exc:
        raise CliError(f"{path}: {exc}") from None


def cmd_fit(args) -> dict:
    from . import pipeline
    from .worker import progress_line

    path = _open(args.blend)
    surface = _surface(path)
    specs = args.modes or mode_specs(args.sh, args.pca, args.interpolated)
    budgets = _byte_budgets(args.bytes) if args.bytes else None
    started = time.perf_counter()
    rows = pipeline.fit_surface(
        surface, path, specs, tolerance_db=args.tolerance, bytes_budgets=budgets,
        progress=lambda i, n, row: progress_line("fit", i, n, {"mode": row["spec"],
                                                                 "psnr": row["psnr"]}))
    if not args.no_save:
        pipeline.save_blend(path)
    out = {"blend": str(path), "modes": rows, "seconds": round(time.perf_counter() - started, 3)}
    if budgets:
        out["budgets"] = [{"budget": b["budget"], "mode": row["spec"],
                           "bytes_per_vertex": row["bytes_per_vertex_stored"],
                           "stored_bits": row["stored_bits"],
                           "psnr_vertex": row["psnr_stored"],
                           "candidates": b["candidates"]}
                          for row in rows for b in row.get("budgets", [])]
        out["budgets"].sort(key=lambda b: b["budget"])
    return out


def _byte_budgets(text: str) -> list[float]:
    from . import modes

    try:
        return modes.parse_byte_budgets(text)
    except ValueError as exc:
        raise CliError(f"--bytes: {exc}") from None


def cmd_colours(args) -> dict:
    from . import pipeline

    if len(args.element) != len(args.colour):
        raise CliError("give one --colour R,G,B for each --element I")
    changes = {}
    for i, text in zip(args.element, args.colour):
        try:
            changes[i] = [float(v) for v in text.split(",")]
        except ValueError:
            raise CliError(f"--colour must be three numbers R,G,B: {text!r}") from None
    path = _open(args.blend)
    surface = _surface(path)
    out = pipeline.set_colours(surface, changes)
    if not args.no_save:
        pipeline.save_blend(path)
    return {"blend": str(path), **out}


def cmd_estimate(args) -> dict:
    from . import estimate, scene

    if args.heldout < 1:
        raise CliError("estimate: the fit it measures needs held-out directions "
                       "(--heldout 1 or more)")
    path = _open(args.blend)
    surface = _surface(path)
    plan = estimate.estimate_run(
        surface, scene.find_object("volume"), n_directions=args.directions,
        samples=args.samples, n_heldout=args.heldout, heldout_samples=args.heldout_samples,
        specs=args.modes, resolution=args.resolution, n_views=args.views,
        editable_colours=args.editable_colours,
        byte_budgets=_byte_budgets(args.bytes) if args.bytes else None)
    return {"blend": str(path), "estimate": plan}


def _vector(text: str, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not any(values):
        raise CliError(f"{what} must be three numbers X,Y,Z, not all zero: {text!r}")
    return values


def cmd_render(args) -> dict:
    from . import render_compare, scene

    from . import live

    d = _vector(args.camera_direction, "--camera-direction")
    path = _open(args.blend)
    surface = _surface(path)
    shown = live.available(surface)
    if not shown:
        raise CliError(f"{path}: no fitted mode is attached to its surface: run "
                       "'./pvrt fit' first")
    if args.mode and args.mode not in shown:
        raise CliError(f"{path}: no fitted mode {args.mode!r}; it has {', '.join(shown)}")
    result = render_compare.compare_view(surface, scene.find_object("volume"), d,
                                         mode=args.mode, samples=args.samples,
                                         resolution=args.resolution)
    image = render_compare.save_side_by_side(result, args.output)
    return {"image": str(image), **{k: v for k, v in result.items()
                                    if k not in ("volume", "mesh")}}


def cmd_run(args) -> dict:
    from . import main_job

    out = Path(args.output)
    if out.suffix != ".blend":
        raise CliError(f"{out}: the output must be a .blend file")
    explicit = args.directions is not None or args.max_vertices is not None
    if args.modes:
        from . import modes

        modes.parse_modes(args.modes)        # before the import and bake, not after them
    try:
        return _run(args, out, explicit)
    except main_job.OverBudget as exc:
        print(json.dumps({"estimate": exc.plan}))
        raise CliError(str(exc)) from None


def _run(args, out, explicit):
    from . import main_job

    return main_job.run_job(
        args.file, out, preset=args.preset, iso=args.iso, max_vertices=args.max_vertices,
        min_component_voxels=args.min_component_voxels, refine=args.refine,
        estimate_only=args.estimate, explicit=explicit,
        budget_minutes=None if args.no_budget else args.budget_minutes,
        memory_gb=args.memory_gb, n_directions=args.directions or 1000,
        samples=args.samples, n_heldout=args.heldout, heldout_samples=args.heldout_samples,
        modes=args.modes or main_job.DEFAULT_MODES, report_dir=args.report,
        resolution=args.resolution, n_views=args.views, raw_options=_raw_options(args),
        editable_colours=args.editable_colours, eevee=args.eevee)


def cmd_report(args) -> dict:
    from . import modes, pipeline

    path = Path(args.blend).resolve()
    scaling = _scaling_rows(args.scaling) if args.scaling else None
    summary = modes.load_summary(pipeline.fit_dir(path))
    if not isinstance(summary, dict) or not isinstance(summary.get("modes"), list):
        raise CliError(f"{pipeline.fit_dir(path)}: its summary lists no fitted modes: run "
                       "'./pvrt fit' again")
    rows = [{**{k: row.get(k) for k in ("spec", "name", "coefficients", "bytes_per_vertex",
                                        "bytes_per_vertex_16bit", "bytes_per_vertex_8bit",
                                        "stored_bits", "bytes_per_vertex_stored", "psnr",
                                        "psnr_16bit", "psnr_8bit", "psnr_stored", "alpha_rmse",
                                        "fit_seconds")},
             **{k: row[k] for k in ("budgets",) + modes.BYTES_DISTRIBUTION_KEYS if k in row}}
            for row in summary["modes"]]
    out = {"blend": str(path), "modes": rows}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
        out["json"] = args.json
    if args.output:
        out["html"] = str(_write_html(path, rows, Path(args.output), scaling))
    return out


def _write_html(path: Path, rows: list[dict], out_dir: Path, scaling: list | None) -> Path:
    """The HTML report: the measured Table 1 of ``./pvrt run`` when there is one (its
    report.json next to the .blend), else the fit figures alone; plus a scaling figure."""
    from . import modes, report

    run_dir = path.with_name(path.stem + "_report")
    if (run_dir / "report.json").exists():
        data = json.loads((run_dir / "report.json").read_text())
        out_dir.mkdir(parents=True, exist_ok=True)
        for _, image in data.get("images", []):
            if (run_dir / image).exists() and run_dir.resolve() != out_dir.resolve():
                shutil.copy(run_dir / image, out_dir / image)
    else:
        data = {"title": f"PVRT report: {path.name}", "command": " ".join(sys.argv),
                "rows": [{"mode": r["spec"], "bytes_per_vertex": r["bytes_per_vertex_stored"],
                          "stored_bits": r["stored_bits"], "fit_s": r["fit_seconds"],
                          "psnr_vertex": r["psnr_stored"],
                          **{k: r[k] for k in modes.BYTES_DISTRIBUTION_KEYS if k in r}}
                         for r in rows]}
    if scaling:
        data["scaling"] = scaling
    return report.write_report(out_dir, data)


def _scaling_rows(path) -> list[dict]:
    """The rows of a ``make bench-sizes`` JSON (bench-out/bench_sizes.json), checked before
    any of the report is written."""
    try:
        rows = json.loads(Path(path).read_text()).get("rows")
    except (OSError, ValueError, AttributeError) as exc:
        raise CliError(f"--scaling {path}: not a bench_sizes.json ({exc})") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise CliError(f"--scaling {path}: not a bench_sizes.json (no list of 'rows')")
    return rows


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pvrt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="print a volume's shape, spacing, range and orientation")
    p.add_argument("file")
    _add_raw_options(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("import", help="write a .blend with the volume and its isosurface")
    p.add_argument("file", help="a scan file or folder, or 'phantom[:N]'")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--preset", help="transfer function preset")
    p.add_argument("--iso", type=_finite,
                   help="isosurface level (default: lowest visible value)")
    _add_extraction_options(p)
    _add_raw_options(p)
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("bake", help="bake exit radiance with Cycles into the bake cache")
    p.add_argument("blend")
    _add_sampling_options(p)
    p.add_argument("--method", choices=["ray", "ortho"], default="ray")
    p.add_argument("--resume", action="store_true", help="reuse finished chunks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="render the chunks on a Dask cluster: tcp://HOST:PORT of a running "
                        "'dask scheduler', or local:N worker processes here; the .blend and "
                        "its cache folder must be on a folder all workers reach")
    p.add_argument("--step-rate", type=_positive, default=1.0,
                   help="Cycles' volume step rate: the ray-march step in voxels (1: one "
                        "voxel; larger is faster and coarser)")
    p.add_argument("--chunk-rays", type=_at_least(1),
                   help="rays per render, one task each on a cluster (default: about 8 M "
                        "ray-samples per chunk)")
    p.add_argument("--editable-colours", action="store_true",
                   help="bake one channel per colour of the Transfer Function ramp, so that "
                        "'pvrt colours' (or the sidebar) recolours without a new bake; "
                        "ceil((colours - 1) / 3) renders per ray")
    p.set_defaults(func=cmd_bake)

    p = sub.add_parser("estimate", help="what baking and fitting this .blend would cost "
                                        "(a short measured probe), without doing it")
    p.add_argument("blend")
    _add_sampling_options(p)
    p.add_argument("--modes", default="sh49,sh100,sh196,sh400,pca16x32,pca49x32,interp")
    p.add_argument("--bytes", help="per-vertex byte budgets instead of --modes, as 'pvrt fit "
                                   "--bytes' takes them: the fit of every candidate they try")
    p.add_argument("--views", type=_at_least(0), default=0,
                   help="report views to count (./pvrt run renders 8; the sidebar none)")
    p.add_argument("--resolution", type=_at_least(MIN_RESOLUTION), default=512)
    p.add_argument("--editable-colours", action="store_true")
    p.set_defaults(func=cmd_estimate)

    p = sub.add_parser("colours", help="set Transfer Function colours and recolour the "
                                       "preview (editable-colours bakes), no new bake")
    p.add_argument("blend")
    p.add_argument("--element", type=_at_least(0), action="append", default=[], required=True,
                   help="the ramp element to change (0 is the leftmost); may repeat")
    p.add_argument("--colour", action="append", default=[], required=True,
                   help="its new linear colour R,G,B; one per --element")
    p.add_argument("--no-save", action="store_true", help="do not save the .blend")
    p.set_defaults(func=cmd_colours)

    p = sub.add_parser("fit", help="fit SH / clustered PCA / interpolated modes to the bake")
    p.add_argument("blend")
    p.add_argument("--sh", default="49,100,196,400",
                   help="SH coefficient counts, comma separated, or 'auto'")
    p.add_argument("--tolerance", type=_finite, default=30.0,
                   help="with --sh auto: the held-out PSNR (dB) to meet")
    p.add_argument("--pca", action="append", default=[],
                   help="clustered PCA budget M[,CLUSTERS]; may repeat")
    p.add_argument("--interpolated", action="store_true", help="also the interpolated mode")
    p.add_argument("--bytes", help="per-vertex byte budgets, e.g. 300,1200: for each, the most "
                                   "accurate mode of any family within it (held-out PSNR "
                                   "and bytes as stored, in 8 or 16 bits or a clustered "
                                   "PCA's weights entropy-coded in 6, shared tables "
                                   "amortised; the best clustered PCAs' tables take "
                                   "the bytes they leave)")
    p.add_argument("--modes", help="mode specs instead of the three options above, e.g. "
                                   "sh49,pca48x16,interp")
    p.add_argument("--no-save", action="store_true",
                   help="store the fitted modes in the cache only, not in the .blend")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("render", help="the recoloured mesh beside the Cycles volume render")
    p.add_argument("blend")
    p.add_argument("--camera-direction", required=True,
                   help="X,Y,Z: from the object towards the camera")
    p.add_argument("--mode", help="a fitted mode (default: the one shown)")
    p.add_argument("--samples", type=_at_least(1), default=64, help="volume render samples")
    p.add_argument("--resolution", type=_at_least(MIN_RESOLUTION), default=512)
    p.add_argument("-o", "--output", required=True, help="the side-by-side PNG")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("run", help="import, bake, fit, live setup and report in one go")
    p.add_argument("file", help="a scan file or folder, or 'phantom[:N]'")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--preset")
    p.add_argument("--iso", type=_finite)
    _add_extraction_options(p)
    _add_sampling_options(p, directions_default=None)
    p.add_argument("--modes", default=None, help="e.g. sh49,sh400,pca49x32,interp")
    p.add_argument("--estimate", action="store_true",
                   help="import, then print what the run would cost (vertices, rays, bake, "
                        "fit and report time from a short measured probe, peak memory, disk, "
                        "bytes per mode) and stop")
    p.add_argument("--budget-minutes", type=_positive, default=15.0,
                   help="time budget of the run (default 15): a larger run is cut to fit "
                        "(a smaller report, fewer directions, then vertices), or, when "
                        "--directions or --max-vertices ask for it, stops with the estimate")
    p.add_argument("--memory-gb", type=_positive, default=8.0,
                   help="peak-memory budget (default 8): the vertices are cut to what it "
                        "allows, from the estimate's measured probe")
    p.add_argument("--no-budget", action="store_true", help="run whatever it costs")
    p.add_argument("--report", help="report folder (default OUT_report next to OUT)")
    p.add_argument("--resolution", type=_at_least(MIN_RESOLUTION), default=512,
                   help="comparison image size")
    p.add_argument("--views", type=_at_least(0), default=8,
                   help="random views for image PSNR (their squared errors pooled)")
    p.add_argument("--eevee", action="store_true",
                   help="the report also measures EEVEE's own render of the volume (default "
                        "and tuned volume settings) against the same Cycles renders")
    p.add_argument("--editable-colours", action="store_true",
                   help="bake per colour of the Transfer Function ramp (see 'pvrt bake')")
    _add_raw_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="the measured modes as JSON and an HTML report")
    p.add_argument("blend")
    p.add_argument("--json", help="write the per-mode figures here")
    p.add_argument("-o", "--output", help="write the HTML report into this folder")
    p.add_argument("--scaling", help="bench-out/bench_sizes.json: add the scaling figure")
    p.set_defaults(func=cmd_report)
    return parser


#: glibc's ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep the memory the job frees for its next arrays.

    By default every allocation over 32 MiB is a mapping of its own, handed back to the
    kernel when freed, so the next large array is faulted in and zeroed again: a third of
    the CPU time of ``fit --bytes`` on the Neghip bake was the kernel's (FIGURES.md,
    2026-12-20). Only for the command line's own process; Blender's interactive session
    keeps its allocator as it is. Returns whether it took effect (glibc only)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(
            libc.mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1))
    except (OSError, AttributeError):
        return False


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(_glue_vector_values(sys.argv[1:] if argv is None else list(argv)))
    keep_freed_memory()
    try:
        result = args.func(args)
    except (CliError, ValueError, OSError, RuntimeError) as exc:
        if os.environ.get("PVRT_DEBUG"):
            raise
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"pvrt {args.command}: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError as exc:
        if os.environ.get("PVRT_DEBUG"):
            raise
        print(f"pvrt {args.command}: out of memory: {' '.join(str(exc).split())}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    sys.stdout.flush()
    print(json.dumps(result))
    return 0
