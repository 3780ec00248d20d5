"""The scaling figure: the same pipeline on the phantom at 32^3, 64^3, 128^3 and 256^3.

For each size: vertices, import seconds, bake seconds (and rays, rays/s), fit seconds (SH 49),
seconds per recolour (SH 49, one direction); then the fitted exponent of each against the
vertex count. Prints one JSON line and writes bench-out/bench_sizes.json.

Bake seconds include Cycles' fixed set-up per render; ``bake_sampling_s`` subtracts the
set-up measured with a 1,024-ray render of the same volume, which is the part that grows with
the vertices.

    make bench-sizes [SIZES=32,64,128,256] [DIRECTIONS=200]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

import bpy  # noqa: E402

from pvrt.addon import bake, cli, live, main_job, pipeline, report, scene  # noqa: E402


def one_size(n: int, directions: int, samples: int, out_dir: Path) -> dict:
    blend = out_dir / f"phantom{n}.blend"
    t0 = time.perf_counter()
    main_job.open_or_import(f"phantom:{n}", blend)
    import_s = time.perf_counter() - t0
    surface, volume = scene.find_object("surface"), scene.find_object("volume")
    t0 = time.perf_counter()
    bake.trace_rays(volume, np.zeros((1024, 3)), np.tile([0.0, 0.0, -1.0], (1024, 1)), samples)
    setup_s = time.perf_counter() - t0
    figures = cli.bake_blend(blend, directions=directions, samples=samples, heldout=16,
                             resume=False, progress=None)
    t0 = time.perf_counter()
    pipeline.fit_surface(surface, blend, ["sh49"])
    fit_s = time.perf_counter() - t0
    recolour_s = 1.0 / main_job.recolour_rate(surface, "sh49")
    main_chunks = figures["chunks"] - 1  # the held-out part is one more render
    return {"size": n, "vertices": len(surface.data.vertices), "import_s": import_s,
            "bake_s": figures["seconds"], "rays": figures["rays"],
            "rays_per_s": figures["rays_per_s"], "render_setup_s": setup_s,
            "bake_sampling_s": max(figures["seconds"] - setup_s * (main_chunks + 1), 1e-3),
            "fit_s": fit_s, "recolour_s": recolour_s}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default=os.environ.get("SIZES", "32,64,128,256"))
    ap.add_argument("--directions", type=int, default=int(os.environ.get("DIRECTIONS", 200)))
    ap.add_argument("--samples", type=int, default=1)
    args = ap.parse_args()
    out_dir = Path(os.environ.get("BENCH_OUT", "bench-out"))
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [one_size(int(n), args.directions, args.samples, out_dir / "sizes")
            for n in args.sizes.split(",")]
    v = [r["vertices"] for r in rows]
    exponents = {k: report.fit_exponent(v, [r[k] for r in rows])
                 for k in ("bake_s", "bake_sampling_s", "fit_s", "recolour_s")}
    out = {"benchmark": "sizes", "directions": args.directions, "samples": args.samples,
           "rows": rows, "exponents_vs_vertices": exponents}
    (out_dir / "bench_sizes.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
