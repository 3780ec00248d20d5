"""The pipeline steps that both front ends (sidebar and CLI) call."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import bpy

from . import isosurface, scene, transfer, volume as volume_mod
from .paths import cache_dir_for
from .worker import bake_progress

PHANTOM_PREFIX = "phantom"


def save_blend(path: str | Path):
    """Save the open file as ``path`` (folders made, paths stored relative to it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()), relative_remap=True)


def load_volume(source: str, **raw_options) -> volume_mod.Volume:
    """Read a file or folder, or make the built-in phantom (``phantom`` or ``phantom:N``)."""
    if source == PHANTOM_PREFIX or source.startswith(PHANTOM_PREFIX + ":"):
        size = int(source.split(":", 1)[1]) if ":" in source else 48
        return volume_mod.phantom(size)
    from . import readers

    return readers.read_volume(source, **raw_options)


@dataclass
class Imported:
    volume_object: bpy.types.Object
    surface_object: bpy.types.Object
    iso: float
    stats: dict


def import_volume(vol: volume_mod.Volume, *, preset: str | None, iso: float | None,
                  max_vertices: int | None, min_component_voxels: int,
                  vdb_path: str | Path, refine: float = 1.0) -> Imported:
    """Build the volume object and its isosurface mesh in the current scene, in place of the
    PVRT pair it had (:func:`remove_pvrt_objects`).

    Everything that can fail (TF, isosurface) runs before anything is created, so a bad input
    leaves neither Blender data nor files behind (and the previous pair as it was).
    """
    tf = transfer.preset_for(vol, preset)
    level = tf.lowest_visible_value() if iso is None else float(iso)
    surface = isosurface.extract_visible(vol, tf, level, min_component_voxels=min_component_voxels,
                                         max_vertices=max_vertices, refine=refine)
    vdb_path = Path(vdb_path)
    created_dir = not vdb_path.parent.exists()
    try:
        vol_obj = scene.create_volume_object(vol, tf, vdb_path)
    except Exception:
        if created_dir:
            shutil.rmtree(vdb_path.parent, ignore_errors=True)
        raise
    surf_obj = scene.create_surface_object(surface)
    surf_obj["pvrt_iso"] = level
    surf_obj["pvrt_preset"] = tf.name
    surf_obj["pvrt_source"] = vol.source
    surf_obj["pvrt_scene_scale"] = vol.scene_scale
    surf_obj["pvrt_refine"] = float(refine)
    if remove_pvrt_objects(keep=(vol_obj, surf_obj)):    # an import replaces the scene's pair
        for obj, name in ((vol_obj, scene.VOLUME_NAME), (surf_obj, scene.SURFACE_NAME)):
            obj.name = obj.data.name = name              # the names the replaced pair freed
    return Imported(vol_obj, surf_obj, level, dict(surface.stats))


def remove_pvrt_objects(scene=None, keep=()) -> list[str]:
    """Remove the scene's PVRT volume and surface objects other than ``keep``, with their
    data where nothing else uses it, and what the live preview keeps for them; returns their
    names. A scene holds one pair: its bake cache belongs to the .blend, and every step
    finds the pair by its role."""
    from . import live

    scene = scene or bpy.context.scene
    kept = {o.session_uid for o in keep}
    removed = []
    for obj in [o for o in scene.objects if o.get("pvrt_role") in ("volume", "surface")
                and o.session_uid not in kept]:
        data = obj.data
        removed.append(obj.name)
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0:
            pool = bpy.data.meshes if isinstance(data, bpy.types.Mesh) else bpy.data.volumes
            pool.remove(data)
    live.forget_removed_objects()
    return removed


def bake_dir(blend_path) -> Path:
    from . import bake_cache

    return bake_cache.default_cache_dir(blend_path)


def fit_dir(blend_path) -> Path:
    return cache_dir_for(blend_path) / "fit"


def fit_surface(surface_obj, blend_path, specs, *, tolerance_db: float = 30.0,
                progress=None, bytes_budgets=None) -> list[dict]:
    """Fit ``specs`` from the surface's finished bake, store them and attach them to the
    live preview (the first spec is shown). Returns the measured rows.

    ``bytes_budgets`` (per-vertex bytes, instead of ``specs``): the most accurate mode within
    each (:func:`.modes.fit_within_bytes`); its rows then carry ``budget`` and the
    ``candidates`` measured for it."""
    from . import bake_cache, live, modes

    result = bake_cache.load_result(bake_dir(blend_path))
    n_vertices = len(surface_obj.data.vertices)
    if result.mask.shape[0] != n_vertices:
        raise ValueError(f"{bake_dir(blend_path)}: the bake has {result.mask.shape[0]} vertices "
                         f"but the surface has {n_vertices}; bake again")
    if bytes_budgets:
        fitted, chosen = modes.fit_within_bytes(bytes_budgets, result, progress=progress)
        if not fitted:
            raise ValueError(f"no mode fits within {', '.join(f'{b:g}' for b in bytes_budgets)} "
                             "bytes per vertex")
        by_spec = {row["spec"]: row for _, row in fitted}
        for c in chosen:
            if c["spec"]:
                by_spec[c["spec"]].setdefault("budgets", []).append(
                    {"budget": c["budget"], "candidates": c["candidates"]})
    else:
        fitted = modes.fit_all(specs, result, tolerance_db, progress=progress)
    out = fit_dir(blend_path)
    modes.save(out, fitted, inputs_hash=str(result.stats.get("inputs_hash", "")))
    _set_bake_frame(surface_obj, blend_path)
    for model, row in fitted:
        live.attach_model(surface_obj, model, path=out / f"{modes.file_stem(row['spec'])}.npz",
                          write=False, name=row["spec"])
    live.set_model(surface_obj, fitted[0][1]["spec"])
    return [row for _, row in fitted]


def _set_bake_frame(surface_obj, blend_path) -> None:
    """The surface's model frame: its world matrix when baked (the object's now for a bake
    that did not record it)."""
    from . import bake_cache, live

    frame = bake_cache.surface_matrix(bake_dir(blend_path))
    live.set_model_frame(surface_obj, surface_obj.matrix_world if frame is None else frame)


def attach_fitted(surface_obj, blend_path) -> list[dict]:
    """Attach every mode stored in the fit folder to the live preview; show the first."""
    from . import live, modes

    folder = fit_dir(blend_path)
    rows = modes.load_summary(folder)["modes"]
    _set_bake_frame(surface_obj, blend_path)
    for row in rows:
        live.attach_model(surface_obj, modes.load(folder, row["spec"]),
                          path=folder / f"{modes.file_stem(row['spec'])}.npz", write=False,
                          name=row["spec"])
    if rows:
        live.set_model(surface_obj, rows[0]["spec"])
    return rows


def bake_blend(path, *, directions: int, samples: int, heldout: int, heldout_samples=None,
               method: str = "ray", resume: bool = False, seed: int = 0,
               progress=bake_progress, cluster=None, chunk_rays=None,
               step_rate: float = 1.0, editable_colours: bool = False) -> dict:
    """Bake the open .blend's surface into its cache (on ``cluster`` if given: see
    :func:`.distributed.on_cluster`); returns the bake's figures. Bad settings raise
    BakeError."""
    import sys

    from . import bake, directions as dirs

    if directions < 1 or samples < 1:
        raise bake.BakeError("--directions and --samples must be at least 1")
    if not step_rate > 0:
        raise bake.BakeError("--step-rate must be positive")
    render_chunks = None
    if cluster:
        from . import distributed

        render_chunks = distributed.on_cluster(cluster)
    result = bake.bake_scene(
        directions=dirs.fibonacci_sphere(directions), samples=samples, method=method,
        cache_dir=bake_dir(path), resume=resume, seed=seed,
        heldout=dirs.heldout_directions(heldout) if heldout else None,
        heldout_samples=heldout_samples, progress=progress, render_chunks=render_chunks,
        chunk_rays=chunk_rays, step_rate=step_rate, editable_colours=editable_colours,
        log=lambda message: print(f"pvrt bake: {message}", file=sys.stderr))
    st = result.stats
    return {key: st.get(key) for key in (
        "rays", "rays_rendered", "samples", "seconds", "rays_per_s", "chunks", "chunks_reused",
        "method", "device", "status", "cache", "heldout_rays", "heldout_samples", "vertices",
        "directions", "colour_elements", "colour_passes")
        + (("cluster", "dashboard", "workers") if cluster else ())}


def set_colours(surface_obj, changes: dict) -> dict:
    """Set Transfer Function element colours ``{index: (r, g, b)}`` and recolour the surface's
    editable-colours preview for them (viewport colours and native coefficients).

    Raises ValueError for a bad element index or colour, or a surface without an editable
    model shown. Returns the ramp's colours, the stale reason ('' if none) and the seconds.
    """
    from . import live, live_colours
    from ..shaders import volume_material

    node = live.volume_ramp()
    if node is None:
        raise ValueError("the scene has no PVRT volume with a Transfer Function ramp")
    name, editable = live_colours.shown_editable(surface_obj)
    if editable is None:
        raise ValueError(f"the shown model {name or '(none)'} was not fitted to an "
                         "editable-colours bake: bake with --editable-colours, then fit")
    colours = [list(c) for c in volume_material.element_colours(node)]
    for i, rgb in changes.items():
        if not 0 <= int(i) < len(colours):
            raise ValueError(f"element {i}: the ramp has elements 0 to {len(colours) - 1}")
        if len(rgb) != 3 or not all(v >= 0 for v in rgb):
            raise ValueError(f"element {i}: a colour is three numbers R,G,B, each >= 0")
        colours[int(i)] = [float(v) for v in rgb]
    volume_material.set_element_colours(node, colours)
    seconds = live_colours.apply_colours(surface_obj, force=True)
    return {"mode": name, "colours": colours, "seconds": seconds,
            "stale": str(surface_obj.get("pvrt_colours_stale", ""))}
