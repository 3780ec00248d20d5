"""The scaling figure: the same pipeline on the phantom at 32^3, 64^3, 128^3 and 256^3.

For each size: vertices, import seconds, bake seconds (and rays, rays/s), fit seconds (SH 49),
seconds per recolour (SH 49, one direction); then the fitted exponent of each against the
vertex count. Prints one JSON line and writes bench-out/bench_sizes.json.

Bake seconds include Cycles' fixed set-up per render; ``bake_sampling_s`` subtracts the
set-up measured with a 1,024-ray render of the same volume, which is the part that grows with
the vertices.

The ray-march step is the same length in the scene at every size (``--step world``, the
default: step rate n/64, one voxel of the 64^3 phantom), because the phantom's content does not
change with its resolution. A one-voxel step would make a ray's cost grow with n, so the bake
would grow as vertices^1.5 whatever the pipeline does (``--step voxel`` shows it). Each size
reports ``step_error_psnr``: the baked rays against the same rays at a 4x finer step.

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


from pvrt.addon import bake, main_job, metrics, pipeline, report, scene  # noqa: E402


def step_error(surface, volume, step_rate: float, rays: int = 4096) -> float:
    """PSNR of ``rays`` random faced rays at ``step_rate`` against a 4x finer step (16 spp)."""
    rng = np.random.default_rng(1)
    pos, nrm = scene.surface_arrays(surface)
    v = rng.integers(len(pos), size=rays)
    d = rng.normal(size=(rays, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where((d * nrm[v]).sum(1, keepdims=True) < 0, -d, d)  # the faced side
    origins = pos[v] + bake.EPS_VOXELS * bake.voxel_size(volume) * d
    coarse = bake.trace_rays(volume, origins, -d, 16, seed=2, step_rate=step_rate)
    fine = bake.trace_rays(volume, origins, -d, 16, seed=3, step_rate=step_rate / 4)
    return metrics.psnr(coarse[None], fine[None])


def one_size(n: int, directions: int, samples: int, out_dir: Path, step: str) -> dict:
    blend = out_dir / f"phantom{n}.blend"
    t0 = time.perf_counter()
    main_job.open_or_import(f"phantom:{n}", blend)
    import_s = time.perf_counter() - t0
    surface, volume = scene.find_object("surface"), scene.find_object("volume")
    t0 = time.perf_counter()
    bake.trace_rays(volume, np.zeros((1024, 3)), np.tile([0.0, 0.0, -1.0], (1024, 1)), samples)
    setup_s = time.perf_counter() - t0
    step_rate = n / 64 if step == "world" else 1.0
    figures = pipeline.bake_blend(blend, directions=directions, samples=samples, heldout=16,
                                  resume=False, progress=None, step_rate=step_rate)
    t0 = time.perf_counter()
    pipeline.fit_surface(surface, blend, ["sh49"])
    fit_s = time.perf_counter() - t0
    recolour_s = 1.0 / main_job.recolour_rate(surface, "sh49")
    main_chunks = figures["chunks"] - 1  # the held-out part is one more render
    return {"size": n, "vertices": len(surface.data.vertices), "import_s": import_s,
            "step_rate": step_rate, "step_error_psnr": step_error(surface, volume, step_rate),
            "bake_s": figures["seconds"], "rays": figures["rays"],
            "rays_per_s": figures["rays_per_s"], "render_setup_s": setup_s,
            "bake_sampling_s": max(figures["seconds"] - setup_s * (main_chunks + 1), 1e-3),
            "fit_s": fit_s, "recolour_s": recolour_s}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default=os.environ.get("SIZES", "32,64,128,256"))
    ap.add_argument("--directions", type=int, default=int(os.environ.get("DIRECTIONS", 200)))
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--step", choices=["world", "voxel"], default=os.environ.get("STEP", "world"),
                    help="ray-march step: one 64^3 voxel at every size, or one voxel")
    args = ap.parse_args()
    out_dir = Path(os.environ.get("BENCH_OUT", "bench-out"))
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [one_size(int(n), args.directions, args.samples, out_dir / "sizes", args.step)
            for n in args.sizes.split(",")]
    v = [r["vertices"] for r in rows]
    exponents = {k: report.fit_exponent(v, [r[k] for r in rows])
                 for k in ("bake_s", "bake_sampling_s", "fit_s", "recolour_s")}
    out = {"benchmark": "sizes", "directions": args.directions, "samples": args.samples,
           "step": args.step,
           "rows": rows, "exponents_vs_vertices": exponents}
    (out_dir / "bench_sizes.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
