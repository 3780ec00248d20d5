"""Image PSNR of the modes already fitted to a .blend, at the report's seeded random views.

Opens a .blend that ``./pvrt fit`` has fitted (for example with ``--bytes 300,1200``, whose
chosen modes ``./pvrt run --modes`` cannot reproduce: a budget may re-code a mode's tables),
attaches its stored modes and measures them as ``./pvrt run`` measures its report
(:func:`main_job.measure_table`): the same Cycles reference views, pooled squared errors over
the covered pixels, the views' spread, recolour rates, and with ``--eevee`` EEVEE's own volume
render at its default and tuned settings. Prints the rows as one JSON line (last line of
stdout) and writes them to ``bench-out/image/<blend stem>.json``.

    make bench-image BLEND=bench-out/neghip/neghip.blend   (or: .venv/bin/python
    benchmarks/bench_image.py BLEND [--views 8] [--resolution 256] [--eevee])
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

import bpy  # noqa: E402

from pvrt.addon import main_job, modes, pipeline, scene  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("blend")
    p.add_argument("--views", type=int, default=main_job.IMAGE_VIEWS)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--samples", type=int, default=32, help="Cycles volume render samples")
    p.add_argument("--eevee", action="store_true")
    p.add_argument("--modes", help="only these fitted modes (default: every one stored)")
    args = p.parse_args(argv)

    blend = Path(args.blend).resolve()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    surface, volume = scene.find_object("surface"), scene.find_object("volume")
    if surface is None or volume is None:
        raise SystemExit(f"{blend}: no PVRT surface and volume in it; run ./pvrt import first")
    rows = modes.load_summary(pipeline.fit_dir(blend))["modes"]
    if args.modes:
        wanted = modes.parse_modes(args.modes)
        rows = [r for r in rows if r["spec"] in wanted]
    pipeline.attach_fitted(surface, blend)
    out_dir = Path(os.environ.get("BENCH_OUT", ROOT / "bench-out")) / "image"
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    table, _ = main_job.measure_table(
        surface, volume, rows, None, views=main_job.image_views(args.views),
        resolution=args.resolution, samples=args.samples, out_dir=out_dir, eevee=args.eevee)
    for entry in table:
        row = next((r for r in rows if r["spec"] == entry["mode"]), {})
        entry.update({k: row[k] for k in ("table_bits", "budgets") if k in row})
        entry.pop("bake_s", None)
    out = {"blend": str(blend), "views": args.views, "resolution": args.resolution,
           "samples": args.samples, "seconds": round(time.perf_counter() - started, 1),
           "table": table}
    (out_dir / f"{blend.stem}.json").write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()
