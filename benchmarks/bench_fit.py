"""Fit figures on the full Neghip bake (4,000 directions): one JSON line.

- every mode's held-out PSNR over faced directions, bytes per vertex (float32, 16, 8 bit),
  16-bit loss and fit seconds; all modes' total fit time;
- clustered PCA against SH at the paper's 294 B and 2.4 KB per vertex budgets (16-bit
  storage, the best of each family that fits the budget);
- the interpolated mode beside what the direction spacing and bake noise allow: the error of
  interpolating the samples of a sharp, nearly noise-free estimate of the signal (the best
  2.4 KB clustered PCA) at the held-out directions (spacing), plus the bake's noise carried by
  the interpolation weights (``sigma^2 sum w^2``), plus the held-out truth's own noise
  (``sigma^2 samples / held-out samples``), ``sigma^2`` measured: the same rays of
  ``NOISE_VERTICES`` random vertices baked again with another seed, half the mean squared
  difference (cached beside the bake). Two estimates from the data alone are printed beside
  it: the nugget of the samples' variogram over the triangulation's edges
  (``interp.nugget_variance``) and the order-19 SH fit's training and held-out errors
  (``fit.noise_variance``);
- the fit time of all these modes (with and without measuring each one's held-out error at
  float32, 16 and 8 bits) and of the main job's default modes.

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

from pvrt.addon import fit, interp, main_job, metrics, modes  # noqa: E402

SH_CANDIDATES = ["sh9", "sh16", "sh25", "sh36", "sh49", "sh100", "sh196", "sh289", "sh400"]
PCA_CANDIDATES = ["pca16x16", "pca32x16", "pca48x16", "pca64x16", "pca48x32",
                  "pca260x16sh900"]
BUDGETS = {"294B": 294, "2.4KB": 2400}
NOISE_VERTICES = 1500


def best_under(rows, family, budget):
    fits = [r for r in rows if r["spec"].startswith(family)
            and r["bytes_per_vertex_16bit"] <= budget]
    return max(fits, key=lambda r: r["psnr_16bit"]) if fits else None


def measured_noise_variance(path: Path, bake, n: int = NOISE_VERTICES) -> float:
    """Per-sample noise variance of the bake (RGB): ``n`` vertices' rays baked again with
    another seed, half the mean squared difference over the baked entries."""
    from pvrt.addon import bake as bake_mod, pipeline, scene

    idx = np.sort(np.random.default_rng(5).choice(bake.mask.shape[0], n, replace=False))
    again = bake_mod.bake(scene.find_object("surface"), scene.find_object("volume"),
                          bake.directions, bake.samples, vertices=idx, seed=bake.seed + 1,
                          cache_dir=pipeline.cache_dir_for(path) / "noise_seed",
                          resume=True, log=lambda _m: None)
    m = again.mask[idx]
    diff = bake.values[idx][m][:, :3] - again.values[idx][m][:, :3]
    return float(np.mean(diff.astype(np.float64) ** 2) / 2)


def interp_limit(bake, signal, sh_model, sigma2: float) -> dict:
    """What the direction spacing and the bake's noise allow the interpolated mode (MSE terms
    over the faced held-out RGB entries, and the PSNR of their sum)."""
    h = bake.heldout
    truth = h.values
    samples = signal.evaluate_set(bake.directions)
    at_held = signal.evaluate_set(h.directions)
    model = interp.InterpModel(samples, bake.directions)
    spacing = float(np.mean((model.evaluate_set(h.directions) - at_held)[h.mask][:, :3] ** 2))
    nugget = interp.nugget_variance(bake.values, bake.mask, bake.directions)
    from_fit = fit.noise_variance(sh_model, bake.values, bake.mask, bake.directions, truth,
                                  h.mask, h.directions, bake.samples / h.samples)
    _, w = model.grid.locate(h.directions)
    carried = float(np.mean(np.broadcast_to((w ** 2).sum(axis=1), h.mask.shape)[h.mask]))
    terms = {"spacing_mse": spacing, "bake_noise_variance": sigma2,
             "interpolated_noise_mse": sigma2 * carried,
             "heldout_noise_mse": sigma2 * bake.samples / h.samples,
             "bake_noise_variance_from_variogram": nugget,
             "bake_noise_variance_from_sh400_fit": from_fit}
    peak = float(np.percentile(truth[h.mask][:, :3], metrics.PEAK_PERCENTILE))
    total = terms["spacing_mse"] + terms["interpolated_noise_mse"] + terms["heldout_noise_mse"]
    terms.update(limit_psnr=20 * np.log10(peak / np.sqrt(total)),
                 spacing_only_psnr=20 * np.log10(peak / np.sqrt(spacing)))
    return terms


def main():
    path, bake_figures, bake = neghip_bake()
    bake.values  # built once, outside the timings
    started = time.perf_counter()
    default = modes.fit_all(main_job.DEFAULT_MODES, bake)
    default_seconds = time.perf_counter() - started
    del default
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
    by_spec = {row["spec"]: model for model, row in fitted}
    limit = interp_limit(bake, by_spec[budgets["2.4KB"]["pca"]["spec"]], by_spec["sh400"],
                         measured_noise_variance(path, bake))
    limit["psnr"] = interp_row["psnr"]
    limit["below_limit_db"] = limit["limit_psnr"] - interp_row["psnr"]
    out = {
        "benchmark": "fit", "volume": "neghip", "vertices": int(bake.mask.shape[0]),
        "directions": int(bake.mask.shape[1]), "samples": bake.samples,
        "heldout_directions": len(bake.heldout.directions),
        "heldout_samples": bake.heldout.samples,
        "fit_seconds_all_modes": round(total, 2),
        "fit_seconds_all_modes_fitting_only": round(sum(r["fit_seconds"] for r in rows), 2),
        "fit_seconds_default_modes": round(default_seconds, 2),
        "default_modes": main_job.DEFAULT_MODES,
        "max_16bit_loss_db": max(r["psnr"] - r["psnr_16bit"] for r in rows),
        "budgets": budgets,
        "interp": limit,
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
