"""Fit figures on the full Neghip bake (4,000 directions): one JSON line.

- every mode's held-out PSNR over faced directions, bytes per vertex (float32, 16, 8 bit),
  16-bit loss and fit seconds; all modes' total fit time;
- issue 15's per-vertex budgets, 300 B and 1.2 KB: the best of each family's fixed
  candidates within each (as stored), and the mode ``./pvrt fit --bytes 300,1200`` chooses
  there from every family (:func:`modes.fit_within_bytes`: how many candidates, the
  storage chosen, bytes, held-out PSNR and fit seconds, and the whole search's seconds;
  a mode's fit seconds hold the SH fit and PCA preparation it shares with the other
  candidates over its base only if it was the first of them fitted);
- the interpolated mode beside what the direction spacing and bake noise allow it, on
  ``NOISE_VERTICES`` random vertices: those vertices' rays baked again with another seed
  give the bake's noise variance ``sigma^2`` (half the mean squared difference), and baked
  once more towards every one of the 4,000 directions at ``CLEAN_SAMPLES`` spp (no unbaked
  corner, ``sigma^2 samples / CLEAN_SAMPLES`` noise) they give the spacing term: the same
  barycentric interpolation of these nearly noise-free samples against the held-out truth.
  The limit adds the bake's noise carried by the interpolation weights
  (``sigma^2 sum w^2``); the held-out truth's own noise is in both sides. Both bakes are
  cached beside the main one;
- the fit time of all these modes (with and without measuring each one's held-out error at
  float32, 16 and 8 bits) and of the main job's default modes.

    make bench-fit        (the first run bakes Neghip, about 10-15 minutes on 2 cores)
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from neghip_bake import neghip_bake  # noqa: E402

from pvrt.addon import directions, interp, main_job, metrics, modes  # noqa: E402

SH_CANDIDATES = ["sh9", "sh16", "sh25", "sh36", "sh49", "sh100", "sh196", "sh289", "sh400"]
SHC_CANDIDATES = ["shc49", "shc100", "shc196", "shc400", "shc900"]
PCA_CANDIDATES = ["pca16x16", "pca32x16", "pca48x16", "pca64x16", "pca48x32",
                  "pca260x16sh900"]
BUDGETS = {"300B": 300, "1.2KB": 1200}
NOISE_VERTICES = 1500
CLEAN_SAMPLES = 8


def best_under(rows, family, budget):
    fits = [r for r in rows if re.match(r"[a-z]+", r["spec"]).group() == family
            and r["bytes_per_vertex_stored"] <= budget]
    return max(fits, key=lambda r: r["psnr_stored"]) if fits else None


def subset_bake(path: Path, bake, idx, name: str, samples: int, seed: int,
                margin: float = directions.DEFAULT_MARGIN):
    """The main bake's rays of vertices ``idx`` baked again (cached as ``name``)."""
    from pvrt.addon import bake as bake_mod, pipeline, scene

    return bake_mod.bake(scene.find_object("surface"), scene.find_object("volume"),
                         bake.directions, samples, vertices=idx, seed=seed, margin=margin,
                         cache_dir=pipeline.cache_dir_for(path) / name, resume=True,
                         log=lambda _m: None)


def interp_limit(path: Path, bake, model, n: int = NOISE_VERTICES) -> dict:
    """The interpolated mode's held-out error on ``n`` random vertices against what the
    direction spacing and the bake's noise allow it (MSE over their faced held-out RGB
    entries, and PSNRs at the full held-out set's peak)."""
    idx = np.sort(np.random.default_rng(5).choice(bake.mask.shape[0], n, replace=False))
    again = subset_bake(path, bake, idx, "noise_seed", bake.samples, bake.seed + 1)
    m = again.mask[idx]
    sigma2 = float(np.mean((bake.values[idx][m][:, :3].astype(np.float64)
                            - again.values[idx][m][:, :3]) ** 2) / 2)
    clean = subset_bake(path, bake, idx, "clean_all_directions", CLEAN_SAMPLES,
                        bake.seed + 2, margin=-2.0)
    h = bake.heldout
    truth, hmask = h.values[idx], h.mask[idx]
    _, w = model.grid.locate(h.directions)
    carried = float(np.mean(np.broadcast_to((w ** 2).sum(axis=1), hmask.shape)[hmask]))

    def mse(pred):
        return float(np.mean((pred - truth)[hmask][:, :3].astype(np.float64) ** 2))

    clean_model = interp.InterpModel(clean.values[idx], bake.directions)
    clean_mse = mse(clean_model.evaluate_set(h.directions))
    heldout_noise = sigma2 * bake.samples / h.samples
    terms = {"vertices": n, "clean_samples": CLEAN_SAMPLES, "bake_noise_variance": sigma2,
             "interpolated_noise_mse": sigma2 * carried, "heldout_noise_mse": heldout_noise,
             "spacing_mse": clean_mse - sigma2 * bake.samples / CLEAN_SAMPLES * carried
             - heldout_noise}
    limit = terms["spacing_mse"] + terms["interpolated_noise_mse"] + heldout_noise
    stored = model.quantized(16).evaluate_set(h.directions)[idx]
    peak = float(np.percentile(h.values[h.mask][:, :3], metrics.PEAK_PERCENTILE))
    terms.update(mse=mse(stored), limit_mse=limit,
                 psnr=20 * np.log10(peak / np.sqrt(mse(stored))),
                 limit_psnr=20 * np.log10(peak / np.sqrt(limit)),
                 spacing_only_psnr=20 * np.log10(peak / np.sqrt(terms["spacing_mse"])))
    terms["below_limit_db"] = terms["limit_psnr"] - terms["psnr"]
    return terms


def budget_choices(bake) -> dict:
    """What ``./pvrt fit --bytes`` chooses at each of ``BUDGETS``, and the search's seconds."""
    started = time.perf_counter()
    fitted, chosen = modes.fit_within_bytes(list(BUDGETS.values()), bake)
    seconds = time.perf_counter() - started
    rows = {row["spec"]: row for _, row in fitted}
    out = {"seconds": round(seconds, 1)}
    for label, pick in zip(BUDGETS, chosen):
        row = rows.get(pick["spec"], {})
        out[label] = {**{k: pick[k] for k in ("spec", "stored_bits", "bytes_per_vertex",
                                              "psnr_vertex")},
                      "fit_seconds": row.get("fit_seconds"),
                      "fill_seconds": row.get("fill_seconds"),
                      "candidates": len(pick["candidates"])}
    return out


def main():
    path, bake_figures, bake = neghip_bake()
    bake.values  # built once, outside the timings
    started = time.perf_counter()
    default = modes.fit_all(main_job.DEFAULT_MODES, bake)
    default_seconds = time.perf_counter() - started
    del default
    started = time.perf_counter()
    fitted = modes.fit_all(SH_CANDIDATES + SHC_CANDIDATES + PCA_CANDIDATES + ["interp"], bake)
    total = time.perf_counter() - started
    rows = [row for _, row in fitted]
    budgets = {}
    for label, budget in BUDGETS.items():
        best = {f: best_under(rows, f, budget) for f in ("sh", "shc", "pca")}
        budgets[label] = {f: b and {k: b[k] for k in ("spec", "stored_bits",
                                                      "bytes_per_vertex_stored", "psnr_stored")}
                          for f, b in best.items()}
        s, p = best["sh"], best["pca"]
        budgets[label]["pca_gain_db"] = (p["psnr_stored"] - s["psnr_stored"]) if s and p else None
    interp_row = next(r for r in rows if r["spec"] == "interp")
    by_spec = {row["spec"]: model for model, row in fitted}
    limit = interp_limit(path, bake, by_spec["interp"])
    limit["psnr_all_vertices"] = interp_row["psnr_16bit"]
    del fitted, by_spec
    chosen = budget_choices(bake)
    for label in BUDGETS:
        s = budgets[label]["sh"]
        budgets[label]["chosen"] = chosen[label]
        budgets[label]["chosen_gain_over_sh_db"] = (
            chosen[label]["psnr_vertex"] - s["psnr_stored"]
            if s and chosen[label]["psnr_vertex"] is not None else None)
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
        "budget_search_seconds": chosen["seconds"],
        "interp": limit,
        "modes": [{k: r[k] for k in ("spec", "coefficients", "bytes_per_vertex",
                                     "bytes_per_vertex_16bit", "bytes_per_vertex_8bit",
                                     "stored_bits", "psnr", "psnr_16bit", "psnr_8bit",
                                     "alpha_rmse", "fit_seconds")}
                  for r in rows],
        "bake": bake_figures,
    }
    Path(os.environ.get("BENCH_OUT", "bench-out")).mkdir(parents=True, exist_ok=True)
    (Path(os.environ.get("BENCH_OUT", "bench-out")) / "bench_fit.json").write_text(
        json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))


if __name__ == "__main__":
    main()
