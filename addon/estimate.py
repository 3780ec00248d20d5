"""A plan before the work: what a run will cost, from a short measured probe (bpy).

``estimate_run`` bakes and fits a random subset of the surface's vertices (``PROBE_VERTICES``,
every faced direction each, in a private cache) and renders the report's two images at two
small sizes, then scales what it measured to the whole run:

- bake: the probe's render set-up once plus the rays times the samples at the probe's rate
  (chunks after the first, whose time holds the set-up);
- fit: the fit of every mode (measured as the run measures them) of a third of the probe's
  vertices and of all of them, ``a + b * vertices`` through the two; peak memory the same
  way from the two fits' numpy peaks (``tracemalloc``, the dense bake values included),
  above the process's memory now. A clustered PCA is fitted on the probe with its clusters
  scaled to the probe (:func:`probe_spec`), so that each cluster holds as many vertices as
  in the run. With byte budgets the modes are every candidate ``./pvrt fit --bytes`` fits
  for them at the run's size (:func:`.modes.budget_candidates`, the channel energies from
  the probe's bake), without the re-coding of the best ones' tables after; the probe bakes
  RGBA, so an editable-colour bake's SH-per-channel candidates (sized by its element
  channels' energies) are left out;
- report: per view one Cycles volume render and one mesh render per mode, each linear in
  pixels (``a + b * pixels`` through the two sizes);
- disk: the bake cache (16 bytes a ray, the masks) and each mode's stored bytes.

:func:`plan_budget` turns an estimate, a time budget and a memory budget into what to run:
the report's resolution and views first, then directions (not below ``MIN_DIRECTIONS``),
then vertices, which the memory budget may cut further.
"""

from __future__ import annotations

import math
import re
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from . import bake, bake_cache, directions as dirs_mod, modes, render_compare, shc
from .scene import surface_arrays

PROBE_VERTICES = 1500
#: The fewest directions a budget cuts to before it cuts vertices (the fit's higher SH
#: orders need them: order 19 has 400 coefficients per vertex over its ~half-sphere).
MIN_DIRECTIONS = 500
#: Never fewer vertices than this from a budget.
MIN_VERTICES = 2000
PROBE_RESOLUTIONS = (96, 192)
#: The share of the budget a report may take when the run is over it: the rest goes to the
#: bake and the fit, whose vertices make the images (a clinical scan's 8 Cycles renders at
#: 512^2 alone were over a 15-minute budget).
REPORT_SHARE = 1 / 3
#: The smallest report a budget cuts to: resolution first, then views.
MIN_RESOLUTION = 192
MIN_VIEWS = 4


def _peak_rss_bytes() -> int:
    """This process's peak resident memory so far (0 where unknown): the import's and the
    probe's Cycles renders' included, which no vertex count changes."""
    try:
        import resource
    except ImportError:       # Windows
        return 0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)   # bytes there, else kB


def _rss_bytes() -> int:
    """This process's resident memory now (Linux /proc; 0 where unknown)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096
    except (OSError, ValueError, IndexError):
        return 0


def _probe_bake(surface, volume, dirs, samples, heldout, heldout_samples, idx, work):
    """Bake the probe vertices; (result, figures, seconds per ray-sample, set-up seconds).

    The rate comes from the main part's chunks after the first (equal sizes, in render
    order before the held-out part's); everything else the wall time holds is set-up.
    """
    chunk_rays = max(16384, bake.default_chunk_rays(samples) // 8)
    t0 = time.perf_counter()
    result = bake.bake(surface, volume, dirs, samples, vertices=idx, heldout=heldout,
                       heldout_samples=heldout_samples, cache_dir=work / "bake",
                       chunk_rays=chunk_rays, log=lambda _m: None)
    wall = time.perf_counter() - t0
    chunk_s = np.asarray(result.stats["chunk_seconds"], np.float64)
    main_rays = int(np.count_nonzero(result.mask))
    n_main = len(bake_cache.ray_bounds(main_rays, chunk_rays)) - 1
    per_chunk = main_rays / n_main * samples
    timed = chunk_s[1:n_main] if n_main > 1 else chunk_s[:1]
    seconds_per_work = float(timed.sum()) / (per_chunk * len(timed))
    held_work = (int(np.count_nonzero(result.heldout.mask)) * heldout_samples
                 if result.heldout is not None else 0)
    setup = max(0.0, wall - seconds_per_work * (main_rays * samples + held_work))
    return result, {"probe_rays": int(result.stats["rays"]), "probe_seconds": round(wall, 2),
                    "ray_samples_per_s": round(1.0 / seconds_per_work),
                    "setup_s": round(setup, 2)}, seconds_per_work, setup


_PCA_CLUSTERS = re.compile(r"^pca(\d+)(?:x(\d+))?(.*)$")


def probe_spec(spec: str, probe_vertices: int, n_vertices: int) -> str:
    """``spec`` as a probe of ``probe_vertices`` of the run's ``n_vertices`` fits it: a
    clustered PCA (or a sparse mode's clustered PCA base) with its clusters scaled by
    ``probe_vertices / n_vertices``, at least one, so that a cluster holds about as many
    vertices as in the run and costs about as much a vertex (``pca48x16`` of 16,000
    vertices is ``pca48x2`` on 1,500); any other spec as it is."""
    m = _PCA_CLUSTERS.match(spec)
    if not m:
        return spec
    weights, clusters = int(m.group(1)), int(m.group(2) or modes.DEFAULT_CLUSTERS)
    if probe_vertices >= n_vertices:
        return spec
    scaled = round(clusters * probe_vertices / max(n_vertices, 1))
    if n_vertices / clusters > weights:   # as a budget's candidates (modes.pca_candidates)
        scaled = min(scaled, (probe_vertices - 1) // weights)   # rounded up, they might not
    return f"pca{weights}x{max(1, min(clusters, scaled))}{m.group(3)}"


def _probe_subset(result, idx) -> bake_cache.BakeResult:
    """The bake of the probe vertices ``idx`` (a sorted subset of the baked ones) alone."""
    keep = np.zeros(result.mask.shape[0], bool)
    keep[idx] = True
    rows = np.repeat(keep, np.count_nonzero(result.mask, axis=1))
    held_rows = np.repeat(keep, np.count_nonzero(result.heldout.mask, axis=1))
    return bake_cache.BakeResult(result.directions, result.mask[idx], result.packed[rows],
                                 result.samples, result.seed, result.method,
                                 bake_cache.HeldOut(result.heldout.directions,
                                                    result.heldout.mask[idx],
                                                    result.heldout.packed[held_rows],
                                                    result.heldout.samples),
                                 ramp=result.ramp)


def _probe_fit(result, idx, specs):
    """Seconds and numpy peak bytes of fitting ``specs`` to the probe vertices ``idx`` (a
    sorted subset of the baked ones)."""
    sub = _probe_subset(result, idx)
    tracemalloc.start()
    t0 = time.perf_counter()
    fitted = modes.fit_all(specs, sub)
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del fitted
    return seconds, peak


def _linear_in_pixels(times: dict) -> tuple[float, float]:
    (r0, t0), (r1, t1) = sorted(times.items())
    b = max((t1 - t0) / (r1 * r1 - r0 * r0), 0.0)
    return max(t0 - b * r0 * r0, 0.0), b


def _probe_report(surface, volume, render_samples):
    """(volume render, mesh render) seconds as ``a + b * pixels`` each."""
    d = np.array([0.3, -0.9, 0.3]) / np.linalg.norm([0.3, -0.9, 0.3])
    vol_t, mesh_t = {}, {}
    for res in PROBE_RESOLUTIONS:
        _, vol_t[res] = render_compare.render_volume(volume, d, samples=render_samples,
                                                     resolution=res)
        _, mesh_t[res] = render_compare.render_mesh(surface, volume, d, samples=16,
                                                    resolution=res)
    return _linear_in_pixels(vol_t), _linear_in_pixels(mesh_t)


def estimate_run(surface, volume, *, n_directions: int, samples: int, n_heldout: int,
                 heldout_samples: int | None, specs, resolution: int, n_views: int,
                 render_samples: int = 32, editable_colours: bool = False,
                 probe_vertices: int = PROBE_VERTICES, seed: int = 0,
                 byte_budgets=None) -> dict:
    """What ``run_job`` (or ``./pvrt fit --bytes byte_budgets``, given them: then ``specs``
    is not used) will cost on this machine for the surface and volume in the scene.

    Returns a dict: vertices, directions, rays (main, held-out), seconds (bake, fit, report,
    total, each an estimate), bake_parts (the bake's seconds: setup, main, heldout),
    peak_rss_gb, disk_gb (bake cache, fit), modes (spec and bytes per vertex; with budgets
    one row a budget, at most its bytes, ``mode`` None where nothing is within it),
    budget_candidates (the specs the budgets fit; empty without them) and the probe's own
    figures.
    """
    budgets = [float(b) for b in byte_budgets or ()]
    specs = [] if budgets else modes.parse_modes(specs)
    pos, nrm = surface_arrays(surface)
    n_vertices = len(pos)
    dirs = dirs_mod.fibonacci_sphere(n_directions)
    held = dirs_mod.heldout_directions(n_heldout) if n_heldout else None
    hs = int(heldout_samples or max(16, 4 * int(samples)))
    passes, channels = 1, 4
    if editable_colours:     # each pass renders every ray again; E + 1 channels are stored
        from . import element_colours

        n_elements = bake.editable_ramp(volume).n_elements
        passes, channels = element_colours.n_passes(n_elements), n_elements + 1
    rays = int(np.count_nonzero(dirs_mod.faced_mask(nrm, dirs))) * passes
    held_rays = int(np.count_nonzero(dirs_mod.faced_mask(nrm, held))) * passes if n_heldout else 0

    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(n_vertices, min(probe_vertices, n_vertices), replace=False))
    work = Path(tempfile.mkdtemp(prefix="pvrt-estimate-"))
    rss_now = _rss_bytes()
    try:
        result, probe, seconds_per_work, setup = _probe_bake(
            surface, volume, dirs, samples, held, hs, idx, work)
        fitted, fits_any = specs, []          # fits_any: whether anything is within each budget
        if budgets:
            energies = None           # the probe's RGBA says nothing of element channels
            if not editable_colours:
                subset = _probe_subset(result, idx)
                energies, _ = shc.principal_channels(shc.channel_moments(subset.values,
                                                                         subset.mask))
                del subset
            fitted = modes.budget_candidates(budgets, n_directions, n_vertices, channels,
                                             energies)
            fits_any = [bool(modes.candidates_within(b, n_directions, n_vertices, channels,
                                                     energies)) for b in budgets]
        small = idx[::3]
        fit_small, peak_small = _probe_fit(
            result, small, [probe_spec(s, len(small), n_vertices) for s in fitted])
        fit_s, fit_peak = _probe_fit(
            result, idx, [probe_spec(s, len(idx), n_vertices) for s in fitted])
        (va, vb), (ma, mb) = _probe_report(surface, volume, render_samples) if n_views \
            else ((0.0, 0.0), (0.0, 0.0))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    scale = n_vertices / len(idx)
    bake_parts = {"setup": setup, "main": seconds_per_work * rays * samples,
                  "heldout": seconds_per_work * held_rays * hs}
    bake_s = sum(bake_parts.values())
    per_vertex = max((fit_s - fit_small) / (len(idx) - len(small)), fit_s / len(idx) / 4)
    fit_total = max(fit_s - per_vertex * len(idx), 0.0) + per_vertex * n_vertices
    pixels = resolution * resolution
    shown = len(budgets) or len(specs)      # a budget's one chosen mode each
    report_s = n_views * ((va + vb * pixels) + shown * (ma + mb * pixels))
    # a budget's mode at most its bytes; None (and no bytes) where no candidate is within it
    mode_rows = [{"mode": f"<= {b:g} B" if within else None, "budget": b,
                  "bytes_per_vertex": b if within else 0.0}
                 for b, within in zip(budgets, fits_any)] or [
        {"mode": s, "bytes_per_vertex": round(modes.bytes_per_vertex(
            s, n_directions, n_vertices, channels), 1)} for s in specs]
    # the fit's numpy peak (the dense bake values included), a + b * vertices like its time
    mem_per_vertex = min(max((fit_peak - peak_small) / (len(idx) - len(small)), 0.0),
                         fit_peak / len(idx))
    peak = rss_now + fit_peak + mem_per_vertex * (n_vertices - len(idx))
    reached = _peak_rss_bytes()
    return {
        "vertices": n_vertices, "directions": n_directions, "samples": samples,
        "rays": {"main": rays, "heldout": held_rays, "total": rays + held_rays},
        "bake_parts": {k: round(t, 1) for k, t in bake_parts.items()},
        "seconds": {"bake": round(bake_s, 1), "fit": round(fit_total, 1),
                    "report": round(report_s, 1),
                    "total": round(bake_s + fit_total + report_s, 1)},
        "peak_rss_gb": round(max(peak, reached) / 2 ** 30, 2),
        "memory": {"fixed_bytes": float(peak - mem_per_vertex * n_vertices),
                   "per_vertex_bytes": float(mem_per_vertex), "reached_bytes": float(reached)},
        "report_cost": {"views": n_views, "resolution": resolution, "modes": shown,
                        "volume_s": [va, vb], "mesh_s": [ma, mb]},
        "disk_gb": {"bake_cache": round((rays + held_rays) * 16 / 2 ** 30
                                        + n_vertices * (n_directions + (n_heldout or 0))
                                        / 2 ** 30, 3),
                    "fit": round(sum(r["bytes_per_vertex"] for r in mode_rows)
                                 * n_vertices / 2 ** 30, 3)},
        "modes": mode_rows,
        "budget_candidates": fitted if budgets else [],
        "probe": {**probe, "vertices": int(len(idx)), "fit_s": round(fit_s, 2),
                  "fit_s_third": round(fit_small, 2),
                  "fit_peak_mb": round(fit_peak / 2 ** 20, 1),
                  "fit_peak_mb_third": round(peak_small / 2 ** 20, 1)},
    }


def report_seconds(estimate: dict, resolution: int, views: int) -> float:
    """The report's estimated seconds at ``resolution`` and ``views`` (the estimate's own
    report time when it carries no per-pixel costs)."""
    cost = estimate.get("report_cost")
    if cost is None:
        return estimate["seconds"]["report"]
    (va, vb), (ma, mb) = cost["volume_s"], cost["mesh_s"]
    n = cost["modes"]
    return views * ((va + n * ma) + (vb + n * mb) * resolution * resolution)


def _cut_report(estimate: dict, allowed_s: float) -> tuple[int, int]:
    """Resolution (down to ``MIN_RESOLUTION``, in steps of 16), then views (down to
    ``MIN_VIEWS``) that bring the report within ``allowed_s``."""
    cost = estimate.get("report_cost")
    if cost is None:
        return None, None
    res, views = cost["resolution"], cost["views"]
    if report_seconds(estimate, res, views) <= allowed_s or views == 0:
        return res, views
    (va, vb), (ma, mb) = cost["volume_s"], cost["mesh_s"]
    fixed, per_pixel = va + cost["modes"] * ma, vb + cost["modes"] * mb
    pixels = (allowed_s / views - fixed) / per_pixel if per_pixel > 0 else float("inf")
    side = int(math.sqrt(max(pixels, 0.0)) // 16 * 16)
    res = min(res, max(min(res, MIN_RESOLUTION), side))
    if report_seconds(estimate, res, views) > allowed_s:
        per_view = report_seconds(estimate, res, 1)
        views = max(min(views, MIN_VIEWS), int(allowed_s // per_view) if per_view > 0 else views)
    return res, views


def memory_vertices(estimate: dict, memory_gb: float | None) -> int:
    """The most vertices whose estimated peak memory stays within ``memory_gb`` (all of them
    when None or when the estimate carries no memory model)."""
    mem = estimate.get("memory")
    if memory_gb is None or mem is None or mem["per_vertex_bytes"] <= 0:
        return estimate["vertices"]
    room = memory_gb * 2 ** 30 - mem["fixed_bytes"]
    return int(min(estimate["vertices"], max(room, 0.0) // mem["per_vertex_bytes"]))


def _bake_and_fit_costs(estimate: dict) -> tuple[float, float, float]:
    """(seconds whatever the size, seconds that scale with vertices x directions, seconds
    that scale with vertices only) of the estimate's bake and fit: the bake's set-up is
    fixed, its held-out part has as many directions whatever the baked ones, the main part
    and the fit scale with both. An estimate without ``bake_parts`` scales it all."""
    sec = estimate["seconds"]
    parts = estimate.get("bake_parts")
    if parts is None:
        return 0.0, sec["bake"] + sec["fit"], 0.0
    return parts["setup"], parts["main"] + sec["fit"], parts["heldout"]


def plan_budget(estimate: dict, budget_s: float, memory_gb: float | None = None) -> dict:
    """Report size, directions and vertices that bring ``estimate`` within ``budget_s``
    seconds and ``memory_gb`` of peak memory.

    The bake's main part and the fit scale with vertices x directions, its held-out part with
    vertices (:func:`_bake_and_fit_costs`), the report with views x pixels. A run over
    the budget first gets its report cut to ``REPORT_SHARE`` of the budget (resolution down
    to ``MIN_RESOLUTION``, then views down to ``MIN_VIEWS``); the rest of the budget goes to
    the bake and the fit: directions are cut first, down to ``MIN_DIRECTIONS``, then vertices
    (not below ``MIN_VERTICES``). Vertices are also cut to what ``memory_gb`` allows
    (:func:`memory_vertices`). Returns ``{"directions", "vertices", "resolution", "views",
    "seconds", "phase_seconds", "peak_rss_gb", "fits"}`` (``peak_rss_gb`` None without a
    memory model; never below the peak the process reached already), ``fits`` False when
    even the smallest run is over the budget.
    """
    sec = estimate["seconds"]
    setup, per_vd, per_v = _bake_and_fit_costs(estimate)
    d, v = estimate["directions"], estimate["vertices"]
    cost = estimate.get("report_cost") or {}
    res, views = cost.get("resolution"), cost.get("views")
    v_memory = max(min(v, MIN_VERTICES), memory_vertices(estimate, memory_gb))
    new_d, new_v = d, min(v, v_memory)
    if sec["total"] > budget_s and per_vd + per_v > 0:
        res, views = _cut_report(estimate, REPORT_SHARE * budget_s)
        room = max(budget_s - report_seconds(estimate, res, views) - setup, 0.0)
        # directions first: at all vertices, the share of them the room leaves
        share = (room - per_v) / per_vd if per_vd > 0 else 0.0
        new_d = max(min(d, MIN_DIRECTIONS), int(math.floor(d * min(max(share, 0.0), 1.0))))
        per_vertex = (per_vd * new_d / d + per_v) / v
        if per_vertex * new_v > room:
            new_v = max(min(v, MIN_VERTICES), int(math.floor(room / per_vertex)))
        new_v = min(new_v, v_memory)
    kept = new_d * new_v / (d * v)          # of vertices x directions
    phases = {"bake": setup + (per_vd - sec["fit"]) * kept + per_v * new_v / v,
              "fit": sec["fit"] * kept, "report": report_seconds(estimate, res, views)}
    seconds = sum(phases.values())
    mem = estimate.get("memory")
    peak = None if mem is None else round(max(
        mem["fixed_bytes"] + mem["per_vertex_bytes"] * new_v, mem.get("reached_bytes", 0.0))
        / 2 ** 30, 2)
    return {"directions": int(new_d), "vertices": int(new_v), "resolution": res,
            "views": views, "seconds": round(seconds, 1),
            "phase_seconds": {k: round(t, 1) for k, t in phases.items()},
            "peak_rss_gb": peak,
            "fits": seconds <= budget_s}
