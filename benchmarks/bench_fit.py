"""Fit figures on the full Neghip bake (4,000 directions): one JSON line.

- every mode's held-out PSNR over faced directions, bytes per vertex (float32, 16, 8 bit),
  16-bit loss and fit seconds; all modes' total fit time;
- clustered PCA against SH at the paper's 294 B and 2.4 KB per vertex budgets (16-bit
  storage, the best of each family that fits the budget);
- the interpolated mode beside what the direction spacing and bake noise allow: the same
  interpolation of a noise-free band-limited signal (spacing) and the bake's noise floor.

    make bench-fit        (the first run bakes Neghip, about 10-15 minutes on 2 cores)
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from neghip_bake import neghip_bake  # noqa: E402

from pvrt.addon import interp, metrics, modes, sh  # noqa: E402

SH_CANDIDATES = ["sh9", "sh16", "sh25", "sh36", "sh49", "sh100", "sh196", "sh289", "sh400"]
PCA_CANDIDATES = ["pca16x16", "pca32x16", "pca48x16", "pca64x16", "pca48x32", "pca96x32",
                  "pca256x32", "pca384x16"]
BUDGETS = {"294B": 294, "2.4KB": 2400}


def best_under(rows, family, budget):
    fits = [r for r in rows if r["spec"].startswith(family)
            and r["bytes_per_vertex_16bit"] <= budget]
    return max(fits, key=lambda r: r["psnr_16bit"]) if fits else None


def interp_ceiling(bake) -> float:
    """PSNR of interpolating the order-19 SH fit of the bake, sampled at the bake's
    directions, against the same fit at the held-out directions: the spacing's limit."""
    fit = modes.fit_mode("sh400", bake)
    truth_h = fit.evaluate_set(bake.heldout.directions)
    samples = fit.evaluate_set(bake.directions)
    model = interp.InterpModel(samples, bake.directions)
    return metrics.psnr(model.evaluate_set(bake.heldout.directions), truth_h,
                        bake.heldout.mask)


def main():
    path, bake_figures, bake = neghip_bake()
    started = time.perf_counter()
    fitted = modes.fit_all(SH_CANDIDATES + PCA_CANDIDATES + ["interp"], bake)
    total = time.perf_counter() - started
    rows = [row for _, row in fitted]
    budgets = {}
    for label, budget in BUDGETS.items():
        s, p = best_under(rows, "sh", budget), best_under(rows, "pca", budget)
        budgets[label] = {"sh": s and {k: s[k] for k in ("spec", "bytes_per_vertex_16bit",
                                                         "psnr_16bit")},
                          "pca": p and {k: p[k] for k in ("spec", "bytes_per_vertex_16bit",
                                                          "psnr_16bit")},
                          "pca_gain_db": (p["psnr_16bit"] - s["psnr_16bit"]) if s and p else None}
    interp_row = next(r for r in rows if r["spec"] == "interp")
    out = {
        "benchmark": "fit", "volume": "neghip", "vertices": int(bake.mask.shape[0]),
        "directions": int(bake.mask.shape[1]), "samples": bake.samples,
        "heldout_directions": len(bake.heldout.directions),
        "heldout_samples": bake.heldout.samples,
        "fit_seconds_all_modes": round(total, 2),
        "max_16bit_loss_db": max(r["psnr"] - r["psnr_16bit"] for r in rows),
        "budgets": budgets,
        "interp": {"psnr": interp_row["psnr"], "spacing_limit_psnr": interp_ceiling(bake)},
        "modes": [{k: r[k] for k in ("spec", "coefficients", "bytes_per_vertex",
                                     "bytes_per_vertex_16bit", "bytes_per_vertex_8bit", "psnr",
                                     "psnr_16bit", "psnr_8bit", "alpha_rmse", "fit_seconds")}
                  for r in rows],
        "bake": bake_figures,
    }
    Path(os.environ.get("BENCH_OUT", "bench-out")).mkdir(parents=True, exist_ok=True)
    (Path(os.environ.get("BENCH_OUT", "bench-out")) / "bench_fit.json").write_text(
        json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
