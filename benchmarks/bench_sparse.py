"""Sparse residual samples (``<base>+r<N>``) on the full Neghip bake: one JSON line.

For each mode: stored bytes per vertex (``modes.stored_bits``) with their spread over the
vertices and split (base, samples, shared tables), per-vertex held-out PSNR over faced
directions as stored, fit seconds (the sparse part alone: its base is fitted first, as its own mode), and
the recolour rate of the stored model through ``recolour.Recolourer`` (numpy, without the
mesh write that ``make bench-live`` adds) towards one direction and towards one direction
per vertex. The bases and the interpolated mode are measured beside them.

    make bench-sparse     (the first run bakes Neghip, about 10-15 minutes on 2 cores)
    SPARSE_MODES=pca48x16+r50,... make bench-sparse   (other sparse modes)
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_live import timed  # noqa: E402
from neghip_bake import neghip_bake  # noqa: E402

from pvrt.addon import directions, modes, recolour  # noqa: E402

SPARSE = ("pca48x16+r50,pca48x16+r100,pca128x16sh900+r100,pca260x16sh900+r100,"
          "pca260x16sh900+r400,pca260x16sh900+r1000")
SECONDS = 3.0


def rate(fn, seconds: float = SECONDS) -> float:
    """Calls of ``fn`` per second (median run), over at least ``seconds``."""
    return 1.0 / timed(fn, seconds)[0]


def recolour_rates(model, rng) -> dict:
    r = recolour.Recolourer(model)
    one = directions.fibonacci_sphere(7)[3]
    per_vertex = rng.normal(size=(r.n_vertices, 3))
    per_vertex /= np.linalg.norm(per_vertex, axis=1, keepdims=True)
    return {"recolours_per_s_one": round(rate(lambda: r.colours(one)), 1),
            "recolours_per_s_per_vertex": round(rate(lambda: r.colours(per_vertex)), 1)}


def main() -> None:
    sparse = modes.parse_modes(os.environ.get("SPARSE_MODES", SPARSE))
    bases = list(dict.fromkeys(modes.split_sparse(s)[0] for s in sparse))
    specs = bases + sparse + ["interp"]
    _, _, bake = neghip_bake()
    started = time.perf_counter()
    fitted = modes.fit_all(specs, bake)
    total = time.perf_counter() - started
    rng = np.random.default_rng(0)
    rows = []
    for model, row in fitted:
        stored = model.quantized(row["stored_bits"])
        out = {k: row.get(k) for k in ("spec", "stored_bits", "bytes_per_vertex_stored",
                                       "psnr_stored",
                                       "fit_seconds", "bytes_per_vertex_percentiles",
                                       "bytes_split")}
        out.update(recolour_rates(stored, rng))
        rows.append(out)
        print(json.dumps(out), file=sys.stderr, flush=True)
        del stored
    print(json.dumps({"vertices": int(bake.mask.shape[0]),
                      "directions": int(bake.mask.shape[1]), "modes": rows,
                      "fit_and_measure_seconds": round(total, 1)}))


if __name__ == "__main__":
    main()
