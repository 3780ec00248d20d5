"""The main job: scan -> isosurface -> bake -> fit -> live setup -> report, resumable.

``run_job`` is what ``./pvrt run``, ``blender -b --command pvrt run`` and the sidebar's
background bake all execute. Run again after an interruption it reuses the imported .blend
(when the import settings match) and every finished bake chunk.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import bpy
import numpy as np

from . import (directions as dirs_mod, isosurface, live, metrics, modes as modes_mod, pipeline,
               render_compare, scene, worker)

DEFAULT_MODES = "sh49,sh100,sh196,sh400,pca16x32,pca49x32,interp"


def _log(message: str):
    import sys

    print(f"pvrt run: {message}", file=sys.stderr, flush=True)


def import_key(source, preset, iso, max_vertices, min_component_voxels, refine=1.0,
               raw_options=None) -> str:
    """What the import depends on; a file made by an older extraction rule never matches.
    ``raw_options`` (raw shape and dtype, a DICOM folder's series ...) count when given."""
    key = [str(source), preset, iso, max_vertices, min_component_voxels, float(refine),
           f"extraction {isosurface.EXTRACTION}"]
    if raw_options:
        key.append(sorted((k, str(v)) for k, v in raw_options.items()))
    return json.dumps(key)


def open_or_import(source: str, out: Path, *, preset=None, iso=None, max_vertices=None,
                   min_component_voxels: int = 27, refine: float = 1.0,
                   raw_options=None) -> bool:
    """Open ``out`` if it was imported from the same input with the same settings, else
    import afresh and save it there. Returns True when the existing file was reused."""
    out = Path(out).resolve()
    key = import_key(Path(source).resolve() if Path(source).exists() else source, preset,
                     iso, max_vertices, min_component_voxels, refine, raw_options)
    if out.exists():
        bpy.ops.wm.open_mainfile(filepath=str(out))
        surf = scene.find_object("surface")
        if surf is not None and surf.get("pvrt_import_key") == key:
            return True
        _log(f"{out} was made from other inputs: importing again")
    started = time.perf_counter()
    vol = pipeline.load_volume(source, **(raw_options or {}))
    bpy.ops.wm.read_homefile(use_empty=True)
    imported = pipeline.import_volume(vol, preset=preset, iso=iso, max_vertices=max_vertices,
                                      min_component_voxels=min_component_voxels,
                                      vdb_path=pipeline.cache_dir_for(out) / "volume.vdb",
                                      refine=refine)
    imported.surface_object["pvrt_import_key"] = key
    # what importing this scan again costs (a budget that cuts the surface re-imports it)
    imported.surface_object["pvrt_import_seconds"] = time.perf_counter() - started
    pipeline.save_blend(out)
    return False


def recolour_rate(surface, name: str, perspective: bool = False, repeats: int = 30) -> float:
    """Recolours per second of mode ``name`` (evaluate + write + mesh update), median-based.

    Views from seeded random directions; perspective ones from three bounding radii off the
    surface's centre, as the live preview recolours them (:func:`live.recolour_eye`)."""
    rng = np.random.default_rng(0)
    views = rng.normal(size=(repeats + 3, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    pos = live.world_positions(surface)
    centre = 0.5 * (pos.min(0) + pos.max(0))
    radius = 0.5 * float(np.linalg.norm(pos.max(0) - pos.min(0)))
    times = []
    for v in views:
        t0 = time.perf_counter()
        if perspective:
            live.recolour_eye(surface, centre + 3.0 * radius * v, name)
        else:
            live.recolour_direction(surface, v, name=name)
        times.append(time.perf_counter() - t0)
    return float(1.0 / np.median(times[3:]))


#: Views that image PSNR is measured from (seeded random directions, see
#: :func:`image_views`).
IMAGE_VIEWS = 8
IMAGE_VIEW_SEED = 99


def image_views(n: int = IMAGE_VIEWS, seed: int = IMAGE_VIEW_SEED) -> np.ndarray:
    """The (n, 3) view directions of the report's image PSNR: independent random directions,
    so they fall anywhere relative to the baked ones, as a user's views do."""
    return dirs_mod.random_directions(n, seed)


EEVEE_ROWS = {"eevee": False, "eevee tuned": True}


def _eevee_rows(volume, views, volume_renders, resolution: int) -> list[dict]:
    """Table rows of EEVEE's own render of the Volume object (default and tuned volume
    settings) against the same Cycles renders, at the same views, pooled like the modes."""
    out = []
    for name, tuned in EEVEE_ROWS.items():
        pairs, psnrs, seconds = [], [], []
        for d, (reference, _) in zip(views, volume_renders):
            img, s = render_compare.render_volume_eevee(volume, d, resolution=resolution,
                                                        tuned=tuned)
            covered = render_compare.image_mask(reference, img)
            pairs.append((img[covered], reference[covered]))
            psnrs.append(metrics.psnr(img, reference, covered))
            seconds.append(s)
        render_s = float(np.median(seconds))
        out.append({"mode": name, "bytes_per_vertex": None, "recolours_per_s": 1.0 / render_s,
                    "render_s": render_s, "bake_s": None, "fit_s": None, "psnr_vertex": None,
                    "psnr_image": metrics.psnr_pooled([p for p, _ in pairs],
                                                      [t for _, t in pairs]),
                    "psnr_image_min": min(psnrs), "psnr_image_max": max(psnrs),
                    "image_views": len(psnrs),
                    "note": "EEVEE on this machine's software rasteriser"})
    return out


def measure_table(surface, volume, rows: list[dict], bake_seconds: float, *,
                  views, resolution: int, samples: int, out_dir: Path,
                  eevee: bool = False) -> tuple[list, list]:
    """Table 1 rows (one per mode plus Cycles, and EEVEE's own volume render at its default
    and tuned settings when ``eevee``) and the comparison images written.

    A mode's ``psnr_image`` pools the squared errors of the covered pixels of every view
    (:func:`metrics.psnr_pooled`); ``psnr_image_min`` / ``_max`` are the spread of the views'
    own PSNRs beside it.
    """
    table, images = [], []
    volume_seconds = []
    volume_renders = []
    pixels: dict[str, list] = {}
    for i, d in enumerate(views):
        volume_render = render_compare.render_volume(volume, d, samples=samples,
                                                     resolution=resolution, seed=i)
        volume_seconds.append(volume_render[1])
        if eevee:
            volume_renders.append(volume_render)
        for row in rows:
            try:
                result = render_compare.compare_view(surface, volume, d, mode=row["spec"],
                                                     resolution=resolution,
                                                     volume_render=volume_render)
            except ValueError:  # a mode the preview cannot show
                continue
            row.setdefault("image_psnrs", []).append(result["psnr"])
            covered = render_compare.image_mask(result["volume"], result["mesh"])
            pixels.setdefault(row["spec"], []).append((result["mesh"][covered],
                                                       result["volume"][covered]))
            if i == 0:
                path = out_dir / f"view0_{row['spec'].replace(':', '_')}.png"
                render_compare.save_side_by_side(result, path)
                images.append((f"{row['spec']}: Cycles volume | recoloured mesh | |diff| x4",
                               path.name))
    cycles_s = float(np.median(volume_seconds)) if volume_seconds else None
    table.append({"mode": "cycles", "bytes_per_vertex": None,
                  "recolours_per_s": 1.0 / cycles_s if cycles_s else None,
                  "render_s": cycles_s, "bake_s": None, "fit_s": None,
                  "psnr_vertex": None, "psnr_image": None})
    if eevee and volume_renders:
        table += _eevee_rows(volume, views, volume_renders, resolution)
    for row in rows:
        live.set_model(surface, row["spec"])
        views_psnr = row.get("image_psnrs") or []
        pooled = pixels.get(row["spec"])
        table.append({
            "mode": row["spec"], "bytes_per_vertex": row["bytes_per_vertex_stored"],
            "stored_bits": row["stored_bits"], "bytes_per_vertex_float32": row["bytes_per_vertex"],
            "recolours_per_s": recolour_rate(surface, row["spec"]),
            "recolours_per_s_perspective": recolour_rate(surface, row["spec"], True, 10),
            "bake_s": bake_seconds, "fit_s": row["fit_seconds"],
            "psnr_vertex": row["psnr_stored"], "psnr_vertex_float32": row["psnr"],
            "psnr_image": metrics.psnr_pooled([p for p, _ in pooled], [t for _, t in pooled])
            if pooled else None,
            "psnr_image_min": min(views_psnr) if views_psnr else None,
            "psnr_image_max": max(views_psnr) if views_psnr else None,
            "image_views": len(views_psnr), "alpha_rmse": row["alpha_rmse"],
            **{k: row[k] for k in modes_mod.BYTES_DISTRIBUTION_KEYS if k in row}})
    return table, images


#: ``./pvrt run``'s default time budget (minutes) on the machine it runs on.
DEFAULT_BUDGET_MINUTES = 15.0
#: ``./pvrt run``'s default peak-memory budget (GB): the vertices are cut to what it allows.
DEFAULT_MEMORY_GB = 8.0
#: Ray-samples per second below which no machine here bakes (a deliberately low rate: under
#: a tenth of the budget at it, a run needs no probe to know it fits).
SLOW_RATE = 100_000


class OverBudget(ValueError):
    """The run asked for is estimated above the budget; ``plan`` is the estimate."""

    def __init__(self, message, plan):
        super().__init__(message)
        self.plan = plan


def _may_exceed(surface, n_directions, samples, budget_minutes) -> bool:
    """Whether the run could exceed the budget (else no probe is needed): faced rays at
    ``SLOW_RATE`` above a tenth of it."""
    from .scene import surface_arrays

    _, nrm = surface_arrays(surface)
    rays = int(np.count_nonzero(dirs_mod.faced_mask(nrm, dirs_mod.fibonacci_sphere(
        n_directions))))
    return rays * samples / SLOW_RATE > 0.1 * 60.0 * budget_minutes


def _apply_budget(plan: dict, budget_minutes: float, explicit: bool,
                  memory_gb: float | None = DEFAULT_MEMORY_GB, spent_s: float = 0.0,
                  reimport_s: float = 0.0) -> dict:
    """What to run with under the time and memory budgets (report size, directions,
    vertices), logged; OverBudget when the caller asked for more than it explicitly.

    ``spent_s``: seconds the run has taken already (the import and the probe), out of the
    budget; ``reimport_s``: what importing again with fewer vertices will take, out of it
    too when the run is cut."""
    from . import estimate

    total = plan["seconds"]["total"]
    budget_s = max(60.0 * budget_minutes - spent_s, 0.0)
    cost = plan.get("report_cost") or {}
    full = (f"{plan['vertices']:,} vertices x {plan['directions']} directions: estimated "
            f"{total / 60:.1f} min ({plan['rays']['total']:,} rays, peak "
            f"{plan['peak_rss_gb']:.1f} GB)")
    limits = f"{budget_minutes:g} min" + (f", {memory_gb:g} GB" if memory_gb else "") + " budget"
    chosen = estimate.plan_budget(plan, budget_s, memory_gb)
    if chosen["vertices"] < plan["vertices"] and reimport_s:
        chosen = estimate.plan_budget(plan, max(budget_s - reimport_s, 0.0), memory_gb)
    kept = {"minutes": budget_minutes, "memory_gb": memory_gb, "full": plan,
            "spent_s": round(spent_s, 1), "reimport_s": round(reimport_s, 1)}
    if chosen["vertices"] == plan["vertices"] and total <= budget_s:
        _log(f"{limits}: {full}")
        return {**kept, "directions": plan["directions"], "vertices": plan["vertices"],
                "resolution": cost.get("resolution"), "views": cost.get("views"),
                "estimate_s": total, "cut": False, "estimate_phase_seconds": {
                    k: plan["seconds"][k] for k in ("bake", "fit", "report")}}
    if explicit:
        raise OverBudget(f"{full}, over the {limits}; run with --no-budget to run it anyway, "
                         "or --budget-minutes N / --memory-gb N", plan)
    report = ("" if chosen["resolution"] is None else
              f", report {chosen['views']} views at {chosen['resolution']}^2")
    _log(f"{limits}: the full run would be {full}; running "
         f"{chosen['vertices']:,} vertices x {chosen['directions']} directions{report} "
         f"instead (estimated {chosen['seconds'] / 60:.1f} min)"
         + ("" if chosen["fits"] else "; still over the budget at the smallest size allowed"))
    return {**kept, "directions": chosen["directions"], "vertices": chosen["vertices"],
            "resolution": chosen["resolution"], "views": chosen["views"],
            "estimate_s": chosen["seconds"], "estimate_phase_seconds": chosen["phase_seconds"],
            "estimate_peak_rss_gb": chosen["peak_rss_gb"],
            "cut": True}


def run_job(source: str, out: Path, *, preset=None, iso=None, max_vertices=None,
            min_component_voxels: int = 27, refine: float = 1.0,
            n_directions: int = 1000, samples: int = 1,
            n_heldout: int = 64, heldout_samples: int | None = None,
            modes: str = DEFAULT_MODES, report_dir: Path | None = None,
            resolution: int = 512, n_views: int = IMAGE_VIEWS, render_samples: int = 32,
            raw_options=None, bake_progress=None, fit_progress=None,
            editable_colours: bool = False, estimate_only: bool = False, eevee: bool = False,
            budget_minutes: float | None = DEFAULT_BUDGET_MINUTES,
            memory_gb: float | None = DEFAULT_MEMORY_GB, explicit: bool = False) -> dict:
    """The whole pipeline; returns the figures that the CLI prints.

    ``editable_colours``: bake per ramp element (``bake.bake``), so the preview's colours stay
    editable. ``eevee``: the report also measures EEVEE's own render of the Volume object
    (default and tuned settings) at the same views. ``estimate_only``: import, then return :func:`estimate.estimate_run`'s plan
    without baking. ``budget_minutes`` (None: no budget): a run estimated above it, or above
    ``memory_gb`` of peak memory, is cut to fit (a smaller report, fewer directions, then
    vertices: :func:`estimate.plan_budget`) and says so, unless ``explicit`` (the caller asked
    for these directions or vertices): then it stops with the estimate (:class:`OverBudget`).
    """
    from . import report

    started = time.perf_counter()
    out = Path(out).resolve()
    _log(f"import {source}")
    import_kw = dict(preset=preset, iso=iso, min_component_voxels=min_component_voxels,
                     refine=refine, raw_options=raw_options)
    reused = open_or_import(source, out, max_vertices=max_vertices, **import_kw)
    surface = scene.find_object("surface")
    volume = scene.find_object("volume")
    estimate_kw = dict(n_directions=n_directions, samples=samples, n_heldout=n_heldout,
                       heldout_samples=heldout_samples, specs=modes, resolution=resolution,
                       n_views=n_views, render_samples=render_samples,
                       editable_colours=editable_colours)
    budget = None
    if estimate_only or (budget_minutes is not None and _may_exceed(
            surface, n_directions, samples, budget_minutes)):
        from . import estimate

        _log("estimate: probing the bake, the fit and the report")
        plan = estimate.estimate_run(surface, volume, **estimate_kw)
        if estimate_only:
            return {"output": str(out), "estimate": plan,
                    "seconds": round(time.perf_counter() - started, 2)}
        # the import (again, if the surface is cut) and the probe count against the budget
        budget = _apply_budget(plan, budget_minutes, explicit, memory_gb,
                               spent_s=time.perf_counter() - started,
                               reimport_s=surface.get("pvrt_import_seconds", 0.0))
        if budget["vertices"] < plan["vertices"]:
            _log(f"budget: re-importing with at most {budget['vertices']} vertices")
            reused = open_or_import(source, out, max_vertices=budget["vertices"], **import_kw)
            surface = scene.find_object("surface")
            volume = scene.find_object("volume")
        n_directions = budget["directions"]
        if budget["resolution"] is not None:
            resolution, n_views = budget["resolution"], budget["views"]
    _log(f"bake {len(surface.data.vertices)} vertices x {n_directions} directions, "
         f"{samples} spp" + (" (resuming)" if reused else ""))
    baked = pipeline.bake_blend(out, directions=n_directions, samples=samples,
                                heldout=n_heldout, heldout_samples=heldout_samples, resume=True,
                                progress=bake_progress or worker.bake_progress,
                                editable_colours=editable_colours)
    if baked["rays_rendered"]:  # seconds of this bake, resumed parts added up
        earlier = surface.get("pvrt_bake_seconds", 0.0) if baked["status"] == "resumed" else 0.0
        surface["pvrt_bake_seconds"] = earlier + baked["seconds"]
    bake_seconds = surface.get("pvrt_bake_seconds", baked["seconds"])
    phases = {"bake": baked["seconds"]}
    _log(f"fit {modes}")
    fit_started = time.perf_counter()
    rows = pipeline.fit_surface(surface, out, modes, progress=fit_progress)
    phases["fit"] = time.perf_counter() - fit_started
    pipeline.save_blend(out)
    report_dir = Path(report_dir) if report_dir else out.with_name(out.stem + "_report")
    report_dir.mkdir(parents=True, exist_ok=True)
    _log(f"measure and report into {report_dir}")
    views = image_views(n_views)
    report_started = time.perf_counter()
    table, images = measure_table(surface, volume, rows, bake_seconds, views=views,
                                  resolution=resolution, samples=render_samples,
                                  out_dir=report_dir, eevee=eevee)
    phases["report"] = time.perf_counter() - report_started
    live.set_model(surface, rows[0]["spec"])
    live.set_live(surface, True)
    pipeline.save_blend(out)
    html = report.write_report(report_dir, {
        "title": f"PVRT report: {Path(str(source)).name}",
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                   f"Blender {bpy.app.version_string}",
        "command": f"pvrt run {source} -o {out}", "vertices": len(surface.data.vertices),
        "resolution": resolution, "rows": table, "images": images, "bake": baked, "fit": rows})
    return {"output": str(out), "report": str(html), "vertices": len(surface.data.vertices),
            "reused_import": reused, "bake": baked, "budget": budget,
            "phase_seconds": {k: round(v, 2) for k, v in phases.items()},
            "modes": [{k: r.get(k) for k in ("mode", "bytes_per_vertex", "recolours_per_s",
                                             "psnr_vertex", "psnr_image", "psnr_image_min",
                                             "psnr_image_max")} for r in table],
            "seconds": round(time.perf_counter() - started, 2)}
