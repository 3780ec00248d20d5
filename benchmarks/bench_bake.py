"""Bake benchmark (``make bench-bake``): ray method vs ortho reference on Neghip.

Neghip (``<repo>/../shared/data/neghip_64x64x64_uint8.raw``), isosurface at the lowest visible
value of the electron_density preset. A subset of vertices x directions is baked with both
methods at equal sample counts; each is compared (RMSE over premultiplied RGBA of the pairs
both baked) with a high-sample ray reference of the same rays. Also: the Cycles noise floor
per sample count (two seeds, same rays), the fixed cost per render, the ray rate on a large
chunk of the full surface, and the projected time of a full bake at 4,000 directions.
Prints progress lines to stderr and one JSON line last on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import load_pvrt  # noqa: E402

load_pvrt.load()

import bpy  # noqa: E402
import numpy as np  # noqa: E402

from pvrt.addon import bake, compat, directions, isosurface, metrics, scene, transfer  # noqa: E402
from pvrt.addon.volume import Volume, axis_affine  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "neghip_64x64x64_uint8.raw"


def say(*a):
    print(*a, file=sys.stderr, flush=True)


def load_neghip() -> Volume:
    try:
        from pvrt.addon.readers import read_volume

        return read_volume(DATA)
    except Exception as exc:  # noqa: BLE001 - fall back to the documented raw layout
        say(f"readers.read_volume failed ({exc}); reading the raw file directly")
        data = np.fromfile(DATA, np.uint8).reshape(64, 64, 64).transpose(2, 1, 0)
        return Volume(data.astype(np.float32), (1, 1, 1), axis_affine((1, 1, 1)),
                      modality="density", source=str(DATA))


def rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, default=300)
    ap.add_argument("--directions", type=int, default=64)
    ap.add_argument("--samples", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--ray-samples", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--biased-samples", type=int, nargs="*", default=[1, 4])
    ap.add_argument("--reference-samples", type=int, default=1024)
    ap.add_argument("--fresh-ortho-directions", type=int, default=16)
    ap.add_argument("--full-directions", type=int, default=4000)
    ap.add_argument("--rate-directions", type=int, default=48)
    ap.add_argument("--rate-samples", type=int, default=4)
    args = ap.parse_args()

    # Blender prints render lines on stdout: keep stdout for the JSON line only
    json_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)

    t_all = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="pvrt-bench-bake-"))
    bpy.ops.wm.read_homefile(use_empty=True)
    vol = load_neghip()
    tf = transfer.preset_for(vol, "electron_density")
    iso = tf.lowest_visible_value()
    surf = isosurface.extract_visible(vol, tf, iso)
    vobj = scene.create_volume_object(vol, tf, work / "neghip.vdb")
    sobj = scene.create_surface_object(surf)
    pos, nrm = scene.surface_arrays(sobj)
    n_vert = len(pos)
    say(f"neghip: iso {iso:g}, {n_vert} vertices, {len(surf.faces)} faces")

    rng = np.random.default_rng(0)
    subset = np.sort(rng.choice(n_vert, min(args.vertices, n_vert), replace=False))
    dirs = directions.fibonacci_sphere(args.directions)
    out = {"dataset": "neghip_64x64x64_uint8", "iso": iso, "vertices_full": n_vert,
           "faces_full": int(len(surf.faces)), "subset_vertices": int(len(subset)),
           "subset_directions": args.directions}

    def run(method, spp, seed=0, dirs_=None, **kw):
        dirs_ = dirs if dirs_ is None else dirs_
        tag = "-".join(f"{k}{v}" for k, v in sorted(kw.items()))
        t = time.perf_counter()
        r = bake.bake(sobj, vobj, dirs_, spp, method=method, seed=seed, vertices=subset,
                      cache_dir=work / f"{method}-{spp}-{seed}-{len(dirs_)}-{tag}", log=say, **kw)
        r.stats["wall_s"] = time.perf_counter() - t
        say(f"{method} {spp} spp seed {seed} {tag}: {r.stats['rays']} rays, "
            f"{r.stats['wall_s']:.1f} s, chunks {r.stats['chunks']}, "
            f"first chunk {r.stats['chunk_seconds'][0]:.1f} s")
        return r

    # null scattering where Cycles has it (5.0+); Cycles 4.5 ray-marches only, and there every
    # run below ray-marches (the "_biased" runs)
    null = compat.CYCLES_NULL_SCATTERING
    out["blender"] = bpy.app.version_string
    out["null_scattering"] = null
    ref = run("ray", args.reference_samples, seed=99, biased=not null)
    out["reference"] = {"method": "ray", "samples": args.reference_samples,
                        "seconds": ref.stats["wall_s"], "rays": ref.stats["rays"]}

    # noise floor: two seeds, same rays; per-bake noise = rms(a - b) / sqrt(2)
    ray_runs, noise = {}, {}
    unbiased_spp = sorted(set(args.ray_samples) | set(args.samples))
    variants = [(spp, False) for spp in unbiased_spp] if null else []
    marched_spp = args.biased_samples if null else sorted(set(unbiased_spp) |
                                                          set(args.biased_samples))
    variants += [(spp, True) for spp in marched_spp]
    for spp, biased in variants:
        a, b = run("ray", spp, 0, biased=biased), run("ray", spp, 1, biased=biased)
        name = f"{spp}{'_biased' if biased else ''}"
        ray_runs[name] = (spp, biased, a)
        m = a.mask
        noise[name] = {"rgba_rmse": rmse(a.values[m], b.values[m]) / math.sqrt(2),
                       # PSNR (metrics.psnr, peak = 99.9th percentile of the reference) of
                       # one bake's noise: the two-seed difference has sqrt(2) x the noise
                       "psnr_db": metrics.psnr(a.values, b.values, m) + 20 * math.log10(
                           math.sqrt(2)),
                       "alpha_rmse": rmse(a.values[m][:, 3], b.values[m][:, 3]) / math.sqrt(2)}
    sig = ref.values[ref.mask]
    out["signal_rms_rgba"] = float(np.sqrt(np.mean(sig.astype(np.float64) ** 2)))
    top = max(spp for spp, biased, _ in ray_runs.values() if biased != null)
    out["reference_noise_rgba"] = (noise[f"{top}{'' if null else '_biased'}"]["rgba_rmse"]
                                   * math.sqrt(top / args.reference_samples))
    out["noise_floor"] = noise

    # ortho: persistent Cycles session (fast, not resumable bit-for-bit) for the errors,
    # and a fresh-session run (the resumable default) on a few directions for its cost
    ortho_runs = {spp: run("ortho", spp, 0, persistent=True, biased=not null)
                  for spp in args.samples}
    nf = args.fresh_ortho_directions
    fresh = run("ortho", args.samples[0], 0, dirs_=dirs[:nf], biased=not null)
    fresh_per_render = fresh.stats["seconds"] / nf
    ortho_biased = {spp: run("ortho", spp, 0, biased=True) for spp in args.biased_samples}
    common = ortho_runs[args.samples[0]].mask      # ortho's visible pairs (same for all spp)
    rv = ref.values[common]
    methods = {}
    for name, (spp, biased, r) in ray_runs.items():
        methods[f"ray_{name}"] = {"method": "ray", "samples": spp, "biased": biased,
                                  "seconds": r.stats["wall_s"], "rays": r.stats["rays"],
                                  "chunk_seconds": r.stats["chunk_seconds"],
                                  "rmse": rmse(r.values[common], rv),
                                  "psnr_db_vs_reference": metrics.psnr(r.values, ref.values,
                                                                       ref.mask),
                                  "rmse_all_faced_pairs": rmse(r.values[ref.mask],
                                                               ref.values[ref.mask])}
    for spp, r in ortho_runs.items():
        cs = r.stats["chunk_seconds"]
        methods[f"ortho_{spp}"] = {
            "method": "ortho", "samples": spp, "persistent": True, "biased": not null,
            "seconds": r.stats["wall_s"], "rmse": rmse(r.values[common], rv),
            "renders": args.directions, "pairs": int(r.mask.sum()),
            "seconds_per_render_after_first_chunk": float(np.sum(cs[1:]) / max(1, len(cs) - 1)
                                                          / bake.ORTHO_CHUNK_DIRECTIONS)}
    for spp, r in ortho_biased.items():
        methods[f"ortho_{spp}_biased"] = {
            "method": "ortho", "samples": spp, "persistent": False, "biased": True,
            "seconds": r.stats["wall_s"], "rmse": rmse(r.values[common], rv),
            "renders": args.directions, "pairs": int(r.mask.sum()),
            "seconds_per_render": r.stats["seconds"] / args.directions}
    out["ortho_fresh_session"] = {"samples": args.samples[0], "renders": nf,
                                  "seconds": fresh.stats["wall_s"],
                                  "seconds_per_render": fresh_per_render}
    out["pairs_compared"] = int(common.sum())
    out["faced_pairs"] = int(ref.mask.sum())
    out["ortho_coverage"] = float(common.sum() / ref.mask.sum())
    out["methods"] = methods

    # speed-up at equal error: for each ortho run, the cheapest ray run with no larger error
    speedups = {}
    for key in [f"ortho_{spp}" for spp in args.samples] + [
            f"ortho_{spp}_biased" for spp in args.biased_samples]:
        spp = methods[key]["samples"]
        o = methods[key]
        o_fresh_s = fresh_per_render * args.directions
        ok = [m for m in methods.values() if m["method"] == "ray" and m["rmse"] <= o["rmse"]]
        same = methods[f"ray_{spp}"] if null else methods[f"ray_{spp}_biased"]
        eq = {"ortho_rmse": o["rmse"], "equal_samples": o["seconds"] / same["seconds"]}
        if ok:
            best = min(ok, key=lambda m: m["seconds"])
            eq.update(ray_samples=best["samples"], ray_biased=best["biased"],
                      ray_rmse=best["rmse"], equal_error=o["seconds"] / best["seconds"],
                      equal_error_vs_fresh_ortho=o_fresh_s / best["seconds"])
        speedups[key] = eq
    out["speedup"] = speedups

    # the ray rate on big chunks of the full surface, and the projected full bake
    rate_dirs = directions.fibonacci_sphere(args.rate_directions)
    n_rate = int(directions.faced_mask(nrm, rate_dirs).sum())
    fixed_by_mode = {}
    for biased in ((False, True) if null else (True,)):
        r = bake._Renderer(vobj, "ray", "CPU", biased=biased, step_rate=1.0)
        try:
            times = []
            for k in range(3):
                t1 = time.perf_counter()
                r.trace(pos[:16] + 0.001 * nrm[:16], -nrm[:16], 1, k)
                times.append(time.perf_counter() - t1)
        finally:
            r.close()
        fixed_by_mode[biased] = float(np.median(times))
    rates = {}
    for biased, spp in ((False, args.rate_samples), (True, 1), (True, 4))[0 if null else 1:]:
        fixed = fixed_by_mode[biased]
        big = bake.bake(sobj, vobj, rate_dirs, spp, cache_dir=work / f"rate-{biased}-{spp}",
                        chunk_rays=int(math.ceil(n_rate / 2)), biased=biased, log=say)
        cs = big.stats["chunk_seconds"]
        rate = (n_rate / 2) / max(cs[-1] - fixed, 1e-3)
        say(f"rate: {n_rate} rays at {spp} spp biased={biased}: chunks "
            f"{['%.1f' % c for c in cs]} s")
        rates[f"{'biased' if biased else 'unbiased'}_{spp}"] = {
            "rays": n_rate, "samples": spp, "biased": biased, "chunk_seconds": cs,
            "sampling_rays_per_s": rate, "bake_rays_per_s": big.stats["rays_per_s"],
            "fixed_s_per_render": fixed}
    out["fixed_s_per_render"] = {"unbiased": fixed_by_mode.get(False),
                                 "biased": fixed_by_mode[True]}
    out["rate"] = rates
    full_dirs = directions.fibonacci_sphere(args.full_directions)
    n_full = sum(int(directions.faced_mask(nrm[i:i + 4096], full_dirs).sum())
                 for i in range(0, n_vert, 4096))
    proj = {}
    for name, info in rates.items():
        chunk = bake.default_chunk_rays(info["samples"])
        n_chunks = math.ceil(n_full / chunk)
        sec = n_chunks * info["fixed_s_per_render"] + n_full / info["sampling_rays_per_s"]
        proj[name] = {"samples": info["samples"], "biased": info["biased"], "chunks": n_chunks,
                      "chunk_rays": chunk, "seconds": sec, "minutes": sec / 60}
    out["projected_full"] = {"directions": args.full_directions, "rays": n_full, **proj,
                             "ortho_fresh_minutes":
                                 args.full_directions * fresh_per_render / 60,
                             "ortho_persistent_minutes":
                                 args.full_directions
                                 * methods[f"ortho_{args.samples[0]}"][
                                     "seconds_per_render_after_first_chunk"] / 60}
    out["seconds_total"] = time.perf_counter() - t_all
    json_out.write(json.dumps(out) + "\n")
    json_out.flush()


if __name__ == "__main__":
    main()
