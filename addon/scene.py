"""Blender objects of the pipeline: the volume (a real OpenVDB grid) and the surface mesh."""

from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from . import compat
from .paths import cache_dir_for
from .isosurface import Surface
from .transfer import TransferFunction
from .volume import Volume
from ..shaders.volume_material import GRID_NAME, build_volume_material

VOLUME_NAME = "PVRT Volume"
SURFACE_NAME = "PVRT Surface"


def openvdb():
    """The openvdb module that Blender bundles (hidden from sys.path until exposed)."""
    bpy.utils.expose_bundled_modules()
    import openvdb as vdb

    return vdb


def write_vdb(volume: Volume, path: str | os.PathLike) -> Path:
    """Write ``volume`` as a float grid ``density`` whose transform maps index to world."""
    vdb = openvdb()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    grid = vdb.FloatGrid(float(volume.data.min()))
    grid.copyFromArray(volume.data)
    grid.transform = vdb.createLinearTransform(volume.world_matrix().T.tolist())
    grid.name = GRID_NAME
    tmp = path.with_suffix(".vdb.part")
    vdb.write(str(tmp), grids=[grid])
    os.replace(tmp, path)
    return path


def create_volume_object(volume: Volume, tf: TransferFunction, vdb_path,
                         name: str = VOLUME_NAME) -> bpy.types.Object:
    """A Volume object showing ``volume`` through ``tf`` (writes the .vdb first)."""
    path = write_vdb(volume, Path(vdb_path).resolve())
    data = bpy.data.volumes.new(name)
    data.filepath = bpy.path.relpath(str(path)) if bpy.data.filepath else str(path)
    obj = bpy.data.objects.new(name, data)
    place_volume_object(obj, volume.world_matrix())
    data.materials.append(build_volume_material(tf, name))
    obj["pvrt_role"] = "volume"
    obj["pvrt_source"] = volume.source
    obj["pvrt_scene_scale"] = volume.scene_scale
    obj["pvrt_preset"] = tf.name
    bpy.context.scene.collection.objects.link(obj)
    return obj


def place_volume_object(obj, grid_matrix, placed_before: bool = False) -> None:
    """Move ``obj`` so that Cycles shows voxel i at ``grid_matrix @ i`` on this Blender.

    ``placed_before``: whether it was placed for a line with the half-voxel shift of Blender
    before 5.0 (False also when never placed). Only the difference is applied, so a transform
    the user gave the volume stays. Records what was applied (``pvrt_half_voxel``), so that a
    file opened on another line is placed again (:func:`replace_volume_objects`).
    """
    from mathutils import Matrix

    now = compat.volume_object_offset(grid_matrix)
    before = compat.volume_object_offset(grid_matrix, placed_before)
    delta = [a - b for a, b in zip(now, before)]
    # from the basis (location, rotation, scale): matrix_world is stale until the depsgraph
    # is evaluated (right after a file is loaded, or after a change of location)
    obj.matrix_basis = Matrix.Translation(delta) @ obj.matrix_basis
    obj["pvrt_half_voxel"] = int(compat.CYCLES_HALF_VOXEL_SHIFT)


def replace_volume_objects() -> list:
    """Place again the volume objects of a file saved on a line that places them otherwise."""
    moved = []
    for obj in bpy.data.objects:
        placed_before = bool(obj.get("pvrt_half_voxel", 0))
        if obj.get("pvrt_role") != "volume" or obj.type != "VOLUME" or obj.library or \
                placed_before == compat.CYCLES_HALF_VOXEL_SHIFT:
            continue
        grids = obj.data.grids
        if not grids.load() or len(grids) == 0:
            continue
        place_volume_object(obj, np.array(grids[0].matrix_object), placed_before)
        moved.append(obj)
    return moved


def create_surface_object(surface: Surface, name: str = SURFACE_NAME) -> bpy.types.Object:
    """A mesh object with the isosurface, its outward normals as attribute ``pvrt_normal``."""
    mesh = bpy.data.meshes.new(name)
    nv, nf = len(surface.vertices), len(surface.faces)
    mesh.vertices.add(nv)
    mesh.vertices.foreach_set("co", surface.vertices.astype(np.float32).ravel())
    mesh.loops.add(3 * nf)
    mesh.loops.foreach_set("vertex_index", surface.faces.astype(np.int32).ravel())
    mesh.polygons.add(nf)
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(nf, dtype=bool))
    mesh.update(calc_edges=True)
    mesh.validate(clean_customdata=False)
    attr = mesh.attributes.new("pvrt_normal", "FLOAT_VECTOR", "POINT")
    attr.data.foreach_set("vector", surface.normals.astype(np.float32).ravel())
    obj = bpy.data.objects.new(name, mesh)
    obj["pvrt_role"] = "surface"
    for key, value in surface.stats.items():
        obj[f"pvrt_{key}"] = value
    bpy.context.scene.collection.objects.link(obj)
    return obj


def world_matrix(obj) -> np.ndarray:
    """(4, 4) float64 world matrix of ``obj`` from its basis and parents: unlike
    ``obj.matrix_world``, right even before the depsgraph has been evaluated."""
    m = np.array(obj.matrix_basis, dtype=np.float64)
    if obj.parent is not None:
        m = world_matrix(obj.parent) @ np.array(obj.matrix_parent_inverse) @ m
    return m


def find_object(role: str, scene=None) -> bpy.types.Object | None:
    """The scene's object with ``pvrt_role == role``, if any."""
    scene = scene or bpy.context.scene
    for obj in scene.objects:
        if obj.get("pvrt_role") == role:
            return obj
    return None


def surface_local_arrays(obj: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
    """Object-space vertex positions and the ``pvrt_normal`` attribute, each (N, 3) float32."""
    mesh = obj.data
    n = len(mesh.vertices)
    co = np.empty(3 * n, np.float32)
    mesh.vertices.foreach_get("co", co)
    nrm = np.empty(3 * n, np.float32)
    mesh.attributes["pvrt_normal"].data.foreach_get("vector", nrm)
    return co.reshape(n, 3), nrm.reshape(n, 3)


def surface_arrays(obj: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertex positions and outward unit normals, each (N, 3) float64."""
    co, nrm = surface_local_arrays(obj)
    m = world_matrix(obj)
    pos = co.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    nw = nrm.astype(np.float64) @ np.linalg.inv(m[:3, :3])
    nw /= np.linalg.norm(nw, axis=1, keepdims=True).clip(1e-12)
    return pos, nw


def remove_unused_grids(blend_path) -> list[Path]:
    """Delete the .vdb files in ``<blend stem>_pvrt/`` that no volume of the open file uses
    (the grids of volumes a later import replaced), as Blender drops unused data on saving."""
    folder = cache_dir_for(blend_path)
    used = {Path(bpy.path.abspath(v.filepath)).resolve() for v in bpy.data.volumes if v.filepath}
    removed = [p for p in folder.glob("*.vdb") if p.resolve() not in used]
    for p in removed:
        p.unlink()
    return removed


def adopt_temporary_vdbs(blend_path) -> list[Path]:
    """Move the .vdb files of volumes imported into an unsaved file next to ``blend_path``.

    An import before the first save writes its grid to a temporary folder (marked
    ``pvrt_temporary``); on saving, the grid moves into ``<blend stem>_pvrt/`` and the path
    becomes relative, so the saved file does not point into a folder the system may clear.
    """
    import shutil

    blend_path = Path(blend_path)
    moved = []
    for data in bpy.data.volumes:
        if not data.get("pvrt_temporary"):
            continue
        src = Path(bpy.path.abspath(data.filepath))
        dst = cache_dir_for(blend_path) / src.name
        if src.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
            data.filepath = bpy.path.relpath(str(dst), start=str(blend_path.parent))
            moved.append(dst)
        del data["pvrt_temporary"]
    return moved
