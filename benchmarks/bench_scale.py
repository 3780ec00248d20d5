"""Cluster bake benchmark (``make bench-scale``): the same Neghip bake subset in one process and
on Dask local clusters of 1 and 2 worker processes.

Neghip (``<repo>/../shared/data``) at the lowest visible value of the electron_density preset;
a fixed random subset of vertices x Fibonacci directions at 1 spp, in several chunks (one task
each). For every cluster size: the cluster's start-up, a cold bake (the workers start their
Blender sessions) and a warm bake (sessions running). Every bake is checked identical to the
single-process one, chunk for chunk. The speed-up is warm 1-worker time over warm 2-worker time
(2 cores here: near 2x is the ceiling). One Cycles render already uses every core, so two
workers on one machine gain only what they overlap; the same runs with one Cycles thread per
worker (``PVRT_CYCLES_THREADS=1``, each worker standing for a machine) show the scaling of the
Dask path itself. ``parallel_ceiling_*`` is the speed-up two plain processes get over one
on this machine at that moment (other jobs on the machine lower it). The per-task overhead of the Dask path is (warm 1-worker time -
single-process time) / chunks, both at full threads. Prints one JSON line (stdout, last) and writes
it to $BENCH_OUT/bench_scale.json (default bench-out/).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
NEGHIP = ROOT.parent / "shared" / "data" / "neghip_64x64x64_uint8.raw"


def say(*a):
    print(*a, file=sys.stderr, flush=True)


def _burn(n: int) -> float:
    t = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    return time.perf_counter() - t


def parallel_ceiling(n: int = 5_000_000) -> float:
    """Speed-up two processes get over one on this machine right now (pure Python loop):
    about 2 on an idle 2-core machine, less when other jobs hold cores."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_burn, [1000, 1000])                 # start-up out of the timing
        one = pool.apply(_burn, (2 * n,))
        t = time.perf_counter()
        pool.map(_burn, [n, n])
        two = time.perf_counter() - t
    return one / two


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, default=2000)
    ap.add_argument("--directions", type=int, default=256)
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--chunk-rays", type=int, default=32_000)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=2, help="warm bakes per setting (best kept)")
    args = ap.parse_args()

    # Blender and the workers print render lines on stdout: keep it for the JSON line only
    json_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)

    import load_pvrt

    load_pvrt.load()
    import numpy as np

    from pvrt.addon import bake, bake_cache, cli, directions, distributed, scene

    if not NEGHIP.exists():
        raise SystemExit(f"{NEGHIP} is missing: the benchmark needs ../shared/data")
    out_dir = Path(os.environ.get("BENCH_OUT", ROOT / "bench-out")).resolve()
    work = Path(tempfile.mkdtemp(prefix="pvrt-bench-scale-", dir=out_dir if out_dir.is_dir()
                                 else None))
    blend = work / "neghip.blend"
    if cli.main(["import", str(NEGHIP), "-o", str(blend), "--preset", "electron_density"]):
        raise SystemExit("import failed")
    cli._open(str(blend))
    n_vert = len(scene.surface_arrays(scene.find_object("surface"))[0])
    subset = np.sort(np.random.default_rng(0).choice(n_vert, min(args.vertices, n_vert),
                                                     replace=False))
    dirs = directions.fibonacci_sphere(args.directions)
    kw = dict(directions=dirs, samples=args.samples, seed=0, chunk_rays=args.chunk_rays,
              vertices=subset, log=say)

    def run(tag, cluster=None):
        cache = work / f"cache-{tag}"
        t = time.perf_counter()
        r = bake.bake_scene(cache_dir=cache, render_chunks=distributed.on_cluster(cluster)
                            if cluster is not None else None, **kw)
        wall = time.perf_counter() - t
        say(f"{tag}: {r.stats['rays']} rays in {r.stats['chunks']} chunks, {wall:.1f} s")
        return r, wall, cache

    singles = [run(f"single{k}") for k in range(args.repeat)]
    single, t_single, single_cache = min(singles, key=lambda r: r[1])
    chunks = single.stats["chunks"]

    def identical(cache):
        for i in range(chunks):
            name = bake_cache.BakeCache.chunk_name("main", i)
            if not np.array_equal(np.load(cache / name), np.load(single_cache / name)):
                return False
        return True

    out = {"dataset": "neghip_64x64x64_uint8", "vertices_full": n_vert,
           "subset_vertices": int(len(subset)), "directions": args.directions,
           "samples": args.samples, "rays": single.stats["rays"], "chunks": chunks,
           "cpus": os.cpu_count(), "load_avg_1min_at_start": os.getloadavg()[0],
           "parallel_ceiling_at_start": parallel_ceiling(),
           "single_process_s": t_single}
    def clusters(threads):
        # threads 0: every worker's Cycles uses all cores (one worker already fills this
        # machine); 1: one core per worker, as if each worker were its own machine
        os.environ["PVRT_CYCLES_THREADS"] = str(threads)
        res = {}
        for n in args.workers:
            t = time.perf_counter()
            with distributed.connect(f"local:{n}", log=say) as client:
                startup = time.perf_counter() - t
                cold, t_cold, cold_cache = run(f"local{n}-threads{threads}-cold", client)
                warm = []
                for k in range(args.repeat):
                    warm.append(run(f"local{n}-threads{threads}-warm{k}", client))
            r, t_warm, warm_cache = min(warm, key=lambda w: w[1])
            workers = r.stats["workers"]
            res[str(n)] = {
                "workers": n, "startup_s": startup, "cold_bake_s": t_cold, "bake_s": t_warm,
                "identical": identical(cold_cache) and all(identical(w[2]) for w in warm),
                "rays_per_s": r.stats["rays"] / t_warm,
                "per_worker_rays_per_s": sorted(w["rays_per_s"] for w in workers.values()),
                "per_worker_chunks": sorted(w["chunks"] for w in workers.values())}
        if "1" in res and "2" in res:
            res["speedup_2_vs_1"] = res["1"]["bake_s"] / res["2"]["bake_s"]
        os.environ.pop("PVRT_CYCLES_THREADS")
        return res

    c = out["clusters"] = clusters(0)
    out["clusters_one_thread_per_worker"] = clusters(1)
    if "1" in c:
        out["overhead_per_task_s"] = (c["1"]["bake_s"] - t_single) / chunks
        out["session_start_s"] = c["1"]["cold_bake_s"] - c["1"]["bake_s"]
    if "2" in c:
        out["speedup_2_vs_single_process"] = t_single / c["2"]["bake_s"]
    out["load_avg_1min_at_end"] = os.getloadavg()[0]
    out["parallel_ceiling_at_end"] = parallel_ceiling()
    line = json.dumps(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_scale.json").write_text(line + "\n")
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    print(line, file=json_out, flush=True)


if __name__ == "__main__":
    main()
