"""Live recolour of the PVRT surface: numpy path, viewport watcher, native scene-camera path.

State lives in ID properties of the surface object, so it is saved with the file and needs no
registered class to be read:

- ``obj["pvrt_live"]`` (0/1): live viewport recolour on;
- ``obj["pvrt_live_model"]``: the shown model's name (``sh49``, ``pca8``, ``interp``), or
  ``gpu9`` / ``gpu16`` for the GPU per-pixel material over ``sh9`` / ``sh16``;
- ``obj["pvrt_live_models"]``: ``{name: path of its .npz ('' if in memory only)}``;
- ``obj["pvrt_live_status"]``: what the panel shows (e.g. a mode that cannot fit);
- ``obj["pvrt_frame_x"]``, ``["pvrt_frame_y"]``, ``["pvrt_frame_z"]``: the model frame, the
  columns of the object's world matrix (3 x 3 part) when it was baked. The models' directions
  are world directions of that time; every path maps a view direction through the object's
  matrix now into that frame (:func:`set_model_frame`), so moving, turning or scaling the
  surface after the bake turns its colours with it, as a baked texture would.
  ``obj["pvrt_frame_anchor_ids"]``, ``["pvrt_frame_anchors"]`` and
  ``["pvrt_frame_anchor_matrix"]`` keep a few vertices' object-space positions and the
  object's matrix with it, so that a transform applied to the mesh itself (Apply Transform)
  carries the frame along (:func:`follow_mesh_transform`, on every depsgraph update of the
  object and when a file is opened);
- ``obj["pvrt_editable_colours"]`` (0/1): some attached model was fitted to an
  editable-colours bake (:mod:`.element_colours`): it is shown mixed with the current colours
  of the volume's Transfer Function ramp (:func:`display_colours`; edits are followed by
  :mod:`.live_colours`), and ``obj["pvrt_colours_stale"]`` says why when the ramp's positions
  or alphas no longer match the bake (the colours last valid are shown then).

Three ways the colour gets made:

1. Python (viewport, any model): a ``bpy.app.timers`` callback compares every 3D view's
   ``view_matrix`` and perspective flag with the last ones; when one changed, every live
   surface is recoloured for that view (a live surface that moved, for the view that moved
   last) (:func:`recolour_view`: numpy
   :class:`recolour.Recolourer`, ``foreach_set`` into colour attribute ``pvrt_color``,
   ``mesh.update()``). Idle, its interval backs off to ``MAX_INTERVAL``.
2. Native (renders, ``blender -b -a``, files opened without the add-on): a Geometry Nodes
   modifier ``PVRT Native`` that evaluates an SH model with at most ``NATIVE_MAX_K``
   coefficients for the scene camera (Active Camera + Object Info, Math nodes) from packed
   colour attributes and stores ``pvrt_color``, orthographic or perspective by the Camera
   Info node. No Python and no driver at render time.
   While the watcher drives the viewport the modifier is hidden in the viewport and shown in
   renders; the file is saved with it visible, so a copy of Blender without the add-on shows
   the scene camera's colours (else the last colours written, never black).
3. GPU per-pixel material for 9 or 16 SH coefficients (``shaders/display.py``).
"""

from __future__ import annotations

import contextlib
import os
import time
import zipfile
from collections import deque

import bpy
import numpy as np
from bpy.app.handlers import persistent

from . import compat, cores, element_colours, recolour
from .scene import find_object, replace_volume_objects, world_matrix
from ..shaders import display, volume_material

ATTR = display.COLOR_ATTRIBUTE
MODIFIER = "PVRT Native"
#: Largest SH coefficient count of the native GN path. Measured on Neghip (16k vertices,
#: bench_live.py "native_gn"): 6 ms per evaluation at 49, 15 ms at 100, 44 ms at 196 (2.6 s
#: to build), 124 ms at 400 (27 s to build: not offered).
NATIVE_MAX_K = 196
#: Recolours of models with fewer stored values than this run BLAS on one thread. Measured on
#: 2 cores with a bake running beside it: 49 coefficients x 38,750 vertices x RGBA took 2.8 ms
#: on OpenBLAS's two threads (waiting for a busy core) and 0.95 ms on one; from about 16 M
#: values (400 coefficients x 10k vertices) two threads win again.
ONE_THREAD_WORK = 16_000_000
MIN_INTERVAL = 1.0 / 100.0
MAX_INTERVAL = 0.5
BACKOFF = 1.5

_models: dict[int, dict[str, object]] = {}       # obj.session_uid -> {name: model}
_recolourers: dict[tuple[int, str], recolour.Recolourer] = {}
_positions: dict[int, tuple] = {}       # uid -> (matrix key, (3 V,) object space, (V, 3) world)
_triangles: dict[int, tuple] = {}   # uid -> (topology, triangles, closed, positions, planes+box)
_watch = {"interval": MIN_INTERVAL, "last": {}, "calls": 0, "recolours": 0, "editing": set(),
          "placed": {}, "view": None}
_stats: dict[int, dict] = {}                      # uid -> {"times": deque, "ms": float}
_editable: dict[int, dict[str, element_colours.EditableModel]] = {}   # uid -> {name: model}
_mixed: dict[tuple[int, str], tuple] = {}         # (uid, name) -> colours its model was mixed with
_last_dirs: dict[int, tuple] = {}                 # uid -> (dirs, seen) of the last recolour
_frame_maps: dict[int, tuple] = {}                # uid -> (frame and matrix, their map)
_records_before_save: dict[str, dict] = {}        # object name -> its model record before a save


# ------------------------------------------------------------------------- models
FRAME_PROPERTIES = display.FRAME_PROPERTIES


#: Vertices whose object-space positions are kept with the model frame, to see a transform
#: applied to the whole mesh (Apply Transform, or the whole mesh turned in Edit Mode).
FRAME_ANCHORS = 32
ANCHOR_PROPERTIES = ("pvrt_frame_anchor_ids", "pvrt_frame_anchors", "pvrt_frame_anchor_matrix")


def set_model_frame(obj, matrix) -> None:
    """Record that ``obj``'s models hold directions of the world frame of ``matrix`` (the
    (4, 4) or (3, 3) world matrix it had when baked; a translation does not move directions,
    so only the 3 x 3 part counts), and give it to the native modifier. The object-space
    positions of a few vertices and the object's matrix now are kept with it
    (:func:`follow_mesh_transform`)."""
    m = np.asarray(matrix, np.float64)[:3, :3]
    for axis, name in enumerate(FRAME_PROPERTIES):
        obj[name] = m[:, axis].tolist()
    co = _local_positions(obj.data).reshape(-1, 3)
    if len(co):
        ids = _anchor_ids(co)
        obj[ANCHOR_PROPERTIES[0]] = ids.tolist()
        obj[ANCHOR_PROPERTIES[1]] = co[ids].astype(np.float64).ravel().tolist()
        obj[ANCHOR_PROPERTIES[2]] = world_matrix(obj).ravel().tolist()
    mod = obj.modifiers.get(MODIFIER)
    if mod is not None and mod.node_group is not None:
        _set_native_frame(mod, m)
    obj.update_tag()            # the evaluated object's properties (the GPU material) too


def _anchor_ids(co: np.ndarray) -> np.ndarray:
    """Indices of vertices of (V, 3) positions ``co`` that span them: the extremes along each
    axis and along four diagonals, and :data:`FRAME_ANCHORS` drawn at random (seeded) over
    the whole mesh (an isosurface's inner shells as well as its outer one)."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -1, 1], [1, 1, -1],
                     [-1, 1, 1]], np.float64)
    proj = co.astype(np.float64) @ axes.T
    ids = list(dict.fromkeys(np.concatenate([proj.argmin(0), proj.argmax(0)]).tolist()))
    spread = np.random.default_rng(0).permutation(len(co))[:FRAME_ANCHORS]
    ids += [i for i in np.sort(spread).tolist() if i not in ids]
    return np.array(ids, np.int64)


def follow_mesh_transform(obj) -> bool:
    """Carry the model frame along a transform applied to the whole mesh since it was set;
    returns whether the frame changed. Any other edit only renews the anchors
    (:func:`set_model_frame`). Two cases, each to float32 rounding of the positions:

    - the anchors' world positions stayed while their object-space ones moved: the object's
      matrix went into the vertices (Apply Transform), by ``A = inv(M_now) @ M_then``;
    - the anchors moved by one affine map ``A`` in object space (the whole mesh turned in
      Edit Mode); for a flat mesh, whose anchors leave ``A`` off their plane undetermined,
      the plane's normal is taken to turn and scale with the plane.

    The frame becomes ``frame @ inv(A)``. Not in Edit Mode (the mesh's positions are not the
    edited ones)."""
    try:
        ids = np.asarray(obj[ANCHOR_PROPERTIES[0]], np.int64)
        then = np.asarray(obj[ANCHOR_PROPERTIES[1]], np.float64).reshape(-1, 3)
        then_m = np.asarray(obj[ANCHOR_PROPERTIES[2]], np.float64).reshape(4, 4)
    except (KeyError, ValueError):
        return False
    frame = model_frame(obj)
    if frame is None or obj.mode == "EDIT" or not len(ids) or len(then) != len(ids):
        return False
    co = _local_positions(obj.data).reshape(-1, 3)
    if ids.max() >= len(co):
        return False
    now = co[ids].astype(np.float64)
    now_m = world_matrix(obj)
    if np.array_equal(now.astype(np.float32), then.astype(np.float32)):
        if not np.array_equal(now_m, then_m):
            # the object moved, its mesh did not: the matrix an Apply Transform would start
            # from (no update tag: nothing evaluated reads it)
            obj[ANCHOR_PROPERTIES[2]] = now_m.ravel().tolist()
        return False
    a = _applied_transform(then, now, then_m, now_m)
    set_model_frame(obj, frame if a is None else frame @ np.linalg.inv(a))
    return a is not None


def _applied_transform(then, now, then_m, now_m) -> np.ndarray | None:
    """(3, 3) ``A`` with anchors ``now = then @ A.T + t`` (object space, (n, 3)), by the
    cases of :func:`follow_mesh_transform`; None when it is neither."""
    def tolerance(points):       # float32 positions: a few ulps of the largest coordinate
        return 1e-5 * float(np.ptp(points, axis=0).max()) + 1e-6 * float(np.abs(points).max())

    world_then = then @ then_m[:3, :3].T + then_m[:3, 3]
    world_now = now @ now_m[:3, :3].T + now_m[:3, 3]
    if np.abs(world_now - world_then).max() <= tolerance(world_then):
        try:
            return np.linalg.inv(now_m[:3, :3]) @ then_m[:3, :3]
        except np.linalg.LinAlgError:
            return None
    centred = then - then.mean(0)
    _, sv, axes = np.linalg.svd(centred, full_matrices=False)
    if len(then) < 3 or sv[1] <= 1e-6 * sv[0]:
        return None                                             # on a line: undetermined
    flat = len(then) < 4 or sv[2] <= 1e-6 * sv[0]
    # in the anchors' own axes: the map of the plane's two (flat) or of all three
    spanned = axes[:2] if flat else axes
    lhs = np.hstack([centred @ spanned.T, np.ones((len(then), 1))])
    fit, *_ = np.linalg.lstsq(lhs, now, rcond=None)
    if np.abs(lhs @ fit - now).max() > tolerance(now) + tolerance(then):
        return None
    images = fit[:-1]                                           # (2 or 3, 3): of each axis
    if flat:
        # the plane's normal turns and scales with it (a mirror through the plane moves no
        # anchor: not told from no edit)
        normal = np.cross(images[0], images[1])
        size = np.linalg.norm(normal)
        if size <= 1e-12:
            return None
        images = np.vstack([images, normal / np.sqrt(size)])
        spanned = np.vstack([spanned, np.cross(spanned[0], spanned[1])])
    a = images.T @ spanned
    return a if abs(np.linalg.det(a)) > 1e-12 else None


def _ensure_model_frame(obj) -> None:
    """Record the object's world matrix now as its model frame unless one is recorded
    (models attached by a script, or by a version that did not record one)."""
    if model_frame(obj) is None:
        set_model_frame(obj, world_matrix(obj))


def _frame_columns(obj) -> tuple | None:
    try:
        return tuple(tuple(obj[name]) for name in FRAME_PROPERTIES)
    except KeyError:
        return None


def model_frame(obj) -> np.ndarray | None:
    """(3, 3) float64 linear part of the world matrix ``obj`` had when its models were baked
    (:func:`set_model_frame`); None if none was recorded (the directions are taken as world
    directions then, as before the frame was recorded)."""
    columns = _frame_columns(obj)
    return None if columns is None else np.array(columns, np.float64).T


def _frame_map(obj, matrix=None) -> np.ndarray | None:
    """(3, 3) map of a world direction now into the model frame, ``frame @ inv(now)``; None
    (world directions as they are) when it is the identity (the surface has not moved since
    the bake) or ``now`` is singular (a surface scaled to nothing). Kept while both stay."""
    columns = _frame_columns(obj)
    if columns is None:
        return None
    now = obj.matrix_world if matrix is None else matrix
    key = (columns, tuple(v for row in now for v in row))
    cached = _frame_maps.get(_uid(obj))
    if cached is not None and cached[0] == key:
        return cached[1]
    try:
        a = np.array(columns, np.float64).T @ np.linalg.inv(np.array(now, np.float64)[:3, :3])
    except np.linalg.LinAlgError:
        a = None
    if a is not None and np.allclose(a, np.eye(3), rtol=0.0, atol=1e-6):
        a = None
    _frame_maps[_uid(obj)] = (key, a)
    return a


def _uid(obj) -> int:
    return obj.session_uid


def models_of(obj) -> dict[str, object]:
    """Models of ``obj`` loaded (or attached) in this session, ``{name: model}``."""
    return _models.setdefault(_uid(obj), {})


def _record(obj) -> dict:
    rec = obj.get("pvrt_live_models")
    return {} if rec is None else {k: str(v) for k, v in rec.items()}


def model_names(obj) -> list[str]:
    """Every model the preview of ``obj`` knows: recorded in the file or attached now."""
    names = list(_record(obj))
    return names + [n for n in models_of(obj) if n not in names]


def get_model(obj, name: str):
    """Model ``name`` of ``obj``: in memory, else loaded from its recorded .npz, else (SH)
    rebuilt from packed coefficient attributes. KeyError if none of these has it.

    An editable-colours model comes mixed into RGBA with the current ramp colours
    (:func:`display_colours`), mixed again when they changed since.
    """
    load(obj, name)
    editable = editable_model(obj, name)
    if editable is None:
        return models_of(obj)[name]
    loaded = models_of(obj)
    colours = display_colours(obj, editable)
    if name not in loaded or _mixed.get((_uid(obj), name)) != colours:
        loaded[name] = editable.mixed(colours)
        _mixed[(_uid(obj), name)] = colours
    return loaded[name]


def load(obj, name: str) -> None:
    """Bring model ``name`` into memory (an editable-colours one unmixed); KeyError if none."""
    if name in models_of(obj) or editable_model(obj, name) is not None:
        return
    from .modes import load_arrays
    path = _record(obj).get(name, "")
    if path.startswith("//"):
        path = path.replace("\\", "/")             # recorded on Windows
    full = bpy.path.abspath(path) if path else ""
    if full and os.path.isfile(full):
        try:
            with np.load(full) as f:
                model = load_arrays({k: f[k] for k in f.files})
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            # a KeyError like a missing model: the panel and the watcher show it, not raise
            raise KeyError(f"model {name!r} of {obj.name!r}: file {full} is unreadable "
                           f"({' '.join(str(exc).split())})") from None
        if isinstance(model, element_colours.EditableModel):
            _editable.setdefault(_uid(obj), {})[name] = model
        else:
            models_of(obj)[name] = model
        return
    model = _model_from_attributes(obj, name)
    if model is not None:
        models_of(obj)[name] = model
        return
    where = f"file {full} not found" if path else "not attached in this session"
    raise KeyError(f"model {name!r} of {obj.name!r}: {where} (known: {model_names(obj)})")


def last_directions(obj) -> tuple | None:
    """``(dirs, seen)`` of ``obj``'s last recolour in this session (None before): the
    arguments of :func:`recolour_direction`."""
    return _last_dirs.get(_uid(obj))


def editable_model(obj, name: str) -> element_colours.EditableModel | None:
    """The editable-colours model ``name`` of ``obj`` if it is one and is loaded."""
    return _editable.get(_uid(obj), {}).get(name)


def volume_ramp(scene=None):
    """The Transfer Function ramp node of the scene's PVRT volume, or None."""
    return volume_material.volume_ramp_node(find_object("volume", scene or bpy.context.scene))


def display_colours(obj, editable: element_colours.EditableModel) -> tuple:
    """The element colours to mix ``editable`` with: the ramp's, if its layout still matches
    the bake; else those last shown (the bake's at first), with the reason in
    ``obj["pvrt_colours_stale"]``."""
    node = volume_ramp()
    changes = ["the scene has no PVRT volume with a Transfer Function ramp"] if node is None \
        else editable.ramp.layout_changes(volume_material.read_ramp(node))
    stale = "" if not changes else (f"bake again: {'; '.join(changes)} since the bake; the "
                                    "preview shows the last colours that matched it")
    if obj.get("pvrt_colours_stale", "") != stale:   # written only when it changes
        obj["pvrt_colours_stale"] = stale
    if stale:
        saved = obj.get("pvrt_valid_colours")        # kept in the file: it may be reopened
        if saved is None:
            return editable.ramp.colours
        return tuple(tuple(float(v) for v in saved[i:i + 3]) for i in range(0, len(saved), 3))
    colours = volume_material.element_colours(node)
    flat = [float(v) for c in colours for v in c]
    if list(obj.get("pvrt_valid_colours", ())) != flat:   # written only when it changes
        obj["pvrt_valid_colours"] = flat
    return colours


def has_model(obj, name: str) -> bool:
    try:
        load(obj, name)
    except KeyError:
        return False
    return True


def _model_from_attributes(obj, name: str):
    """An SHModel rebuilt from the packed coefficient attributes of ``name`` (``shK``)."""
    if not name.startswith("sh") or not name[2:].isdigit():
        return None
    from .models import SHModel
    K = int(name[2:])
    names = recolour.packed_attribute_names(K)
    mesh = obj.data
    if any(n not in mesh.attributes for row in names for n in row):
        return None
    v = len(mesh.vertices)
    packed = np.empty((4, len(names[0]), v * 4), np.float32)
    for c, row in enumerate(names):
        for j, n in enumerate(row):
            mesh.attributes[n].data.foreach_get("color", packed[c, j])
    coeffs = packed.reshape(4, len(names[0]), v, 4).transpose(2, 0, 1, 3).reshape(v, 4, -1)
    return SHModel(coeffs[:, :, :K])


def attach_model(obj, model, path: str | os.PathLike | None = None,
                 store_attributes: bool | None = None, write: bool = True,
                 name: str | None = None) -> str:
    """Make ``model`` available to the live preview of ``obj``; returns its name.

    ``path``: write ``model.to_arrays()`` there (an .npz) and record it (relative to the
    .blend when saved), so reopening the file finds it. A first model records the object's
    matrix now as the model frame, unless one was recorded (:func:`set_model_frame`: the
    bake's). The SH model shown natively or by the
    GPU material (:func:`set_model`), or any SH model with ``store_attributes=True``, is also
    stored in the mesh as packed colour attributes: the native GN path and the GPU material
    read those, and they bring the model back without any file. ``write=False``: ``path``
    already holds this model (e.g. written by ``modes.save``); only record it. ``name``:
    the key to show it by (default ``model.name``; e.g. the mode spec ``pca49x16`` when two
    budgets share a model name). SH names must stay ``sh<K>``.
    """
    name = name or model.name
    _ensure_model_frame(obj)
    _recolourers.pop((_uid(obj), name), None)
    if isinstance(model, element_colours.EditableModel):
        _editable.setdefault(_uid(obj), {})[name] = model
        models_of(obj).pop(name, None)
        _mixed.pop((_uid(obj), name), None)
        obj["pvrt_editable_colours"] = 1
    else:
        _editable.get(_uid(obj), {}).pop(name, None)
        models_of(obj)[name] = model
    rec = _record(obj)
    if path is not None:
        path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
        if write:
            tmp = path + ".part.npz"
            np.savez(tmp, **model.to_arrays())
            os.replace(tmp, path)
        rec[name] = _relative(path) if bpy.data.filepath else path
    else:
        rec.setdefault(name, "")
    obj["pvrt_live_models"] = rec
    if store_attributes and getattr(get_model(obj, name), "kind", "") == "sh":
        write_packed_coefficients(obj, get_model(obj, name).coeffs)
    return name


def write_packed_coefficients(obj, coeffs: np.ndarray, prefix: str | None = None) -> list:
    """Store (V, C, K) coefficients as FLOAT_COLOR point attributes, 4 floats each."""
    mesh = obj.data
    v, c, K = coeffs.shape
    packed = recolour.pack_coefficients(rgba_coeffs(coeffs))
    names = recolour.packed_attribute_names(K, 4, prefix)
    for ci, row in enumerate(names):
        for j, n in enumerate(row):
            attr = _ensure_attribute(mesh, n)
            attr.data.foreach_set("color", packed[ci, j].ravel())
    mesh.update()
    return names


def remove_packed_coefficients(obj, keep=()) -> None:
    """Remove packed coefficient attributes ``pvrt_sh<K>_*`` except those of orders ``keep``."""
    mesh = obj.data
    keep_prefixes = tuple(f"pvrt_sh{k}_" for k in keep)
    for name in [a.name for a in mesh.attributes]:
        if name.startswith("pvrt_sh") and "_" in name[7:] and name[7:].split("_")[0].isdigit() \
                and not name.startswith(keep_prefixes):
            mesh.attributes.remove(mesh.attributes[name])


def rgba_coeffs(coeffs: np.ndarray) -> np.ndarray:
    """(V, C, K) -> (V, 4, K): 3 channels get an alpha of one (coefficient of Y_00 only)."""
    if coeffs.shape[1] == 4:
        return coeffs
    v, c, k = coeffs.shape
    out = np.zeros((v, 4, k), np.float32)
    out[:, :min(c, 3)] = coeffs[:, :3]
    out[:, 3, 0] = 2.0 * np.sqrt(np.pi)
    return out


def recolourer(obj, name: str | None = None):
    """The cached :class:`recolour.Recolourer` of ``obj``'s model ``name`` (default: shown);
    a :class:`recolour.MixingRecolourer` of an editable-colours model's element channels."""
    name = name or model_name(obj)
    if name.startswith("gpu"):
        name = "sh" + name[3:]
    key = (_uid(obj), name)
    if key not in _recolourers:
        load(obj, name)
        for other in [k for k in _recolourers if k[0] == key[0]]:
            del _recolourers[other]     # one per object: a PCA's cache may hold GBs
        editable = editable_model(obj, name)
        _recolourers[key] = recolour.Recolourer(get_model(obj, name)) if editable is None \
            else recolour.MixingRecolourer(editable.model, display_colours(obj, editable))
    return _recolourers[key]


def model_name(obj) -> str:
    name = obj.get("pvrt_live_model", "")
    if not name:
        name = next(iter(model_names(obj)), "")
    return str(name)


# ------------------------------------------------------------------- colour attribute
def _ensure_attribute(mesh, name: str):
    attr = mesh.attributes.get(name)
    if attr is not None and (attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT"):
        mesh.attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.attributes.new(name, "FLOAT_COLOR", "POINT")
    return attr


def colour_attribute(mesh):
    """The ``pvrt_color`` attribute (POINT, FLOAT_COLOR), created and made active if needed."""
    attr = mesh.color_attributes.get(ATTR)
    if attr is None or attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT":
        attr = _ensure_attribute(mesh, ATTR)
        mesh.color_attributes.active_color_name = ATTR
        mesh.color_attributes.render_color_index = mesh.color_attributes.find(ATTR)
    return attr


def write_colours(obj, colours: np.ndarray, update: str = "update") -> None:
    """Write (V, 4) premultiplied RGBA into ``pvrt_color`` and tag the mesh.

    ``update``: ``'update'`` (``mesh.update()``), ``'tag'`` (``mesh.update_tag()``) or ``''``.
    """
    mesh = obj.data
    attr = colour_attribute(mesh)
    attr.data.foreach_set("color", recolour.rgba(colours).ravel())
    if update == "update":
        mesh.update()
    elif update == "tag":
        mesh.update_tag()


def read_colours(obj, evaluated: bool = False, depsgraph=None) -> np.ndarray:
    """(V, 4) float32 of ``pvrt_color`` (of the evaluated mesh if ``evaluated``)."""
    if evaluated:
        depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
        mesh = obj.evaluated_get(depsgraph).data
    else:
        mesh = obj.data
    out = np.empty(len(mesh.vertices) * 4, np.float32)
    mesh.attributes[ATTR].data.foreach_get("color", out)
    return out.reshape(-1, 4)


# -------------------------------------------------------------------------- recolour
def _read_attribute(mesh, name: str, domain: str, data_type: str, field: str,
                    out: np.ndarray) -> bool:
    """Fill ``out`` from the mesh's attribute ``name`` if it has one of that domain and
    type (much faster than the per-element collections); whether it did."""
    attr = mesh.attributes.get(name)
    if attr is None or attr.domain != domain or attr.data_type != data_type:
        return False
    attr.data.foreach_get(field, out)
    return True


def _local_positions(mesh) -> np.ndarray:
    """(3 V,) float32 object-space vertex positions, from the mesh's ``position`` attribute
    where it has one (7 us on Neghip's 16,650 vertices, against 0.8 ms through
    ``mesh.vertices``; in Edit Mode it has none)."""
    co = np.empty(3 * len(mesh.vertices), np.float32)
    if not _read_attribute(mesh, "position", "POINT", "FLOAT_VECTOR", "vector", co):
        mesh.vertices.foreach_get("co", co)
    return co


def world_positions(obj, matrix=None) -> np.ndarray:
    """(V, 3) world-space vertex positions; the same array while neither the object's matrix
    nor its vertices' positions change (an edit, an undo of one, another mesh).

    ``matrix``: the object's world matrix when not its ``matrix_world`` (a render's own
    depsgraph: the original object's is not updated there)."""
    matrix = obj.matrix_world if matrix is None else matrix
    key = tuple(float(v) for row in matrix for v in row)
    co = _local_positions(obj.data)
    cached = _positions.get(_uid(obj))
    if cached is not None and cached[0] == key and np.array_equal(cached[1], co):
        return cached[2]
    m = np.array(matrix, dtype=np.float64)
    pos = co.reshape(-1, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    _positions[_uid(obj)] = (key, co, pos)
    return pos


def _blas_threads(work: int):
    """Context: BLAS on one thread when ``work`` (values multiplied) is small."""
    return contextlib.nullcontext() if work >= ONE_THREAD_WORK else cores.one_blas_thread()


def _corner_vertices(mesh) -> np.ndarray:
    """(loops,) int32: the vertex of each face corner, from the mesh's own ``.corner_vert``
    attribute where it has one (0.02 ms on Neghip's 99,900 corners, against 6.6 ms through
    ``mesh.loops``)."""
    out = np.empty(len(mesh.loops), np.int32)
    if not _read_attribute(mesh, ".corner_vert", "CORNER", "INT", "value", out):
        mesh.loops.foreach_get("vertex_index", out)
    return out


def _triangle_planes(obj, matrix=None):
    """``(triangles, (normals, corners, bounds))`` of ``obj``'s mesh in world space, with
    ``bounds`` the (2, 3) corners of its vertices' box; the planes are None when the mesh is
    not closed (:data:`recolour.MAX_OPEN_EDGE_SHARE`). The triangles and whether they close
    are kept while the mesh and its faces' corners stay (a flip or an edge rotation changes
    them), the planes while :func:`world_positions` does."""
    pos = world_positions(obj, matrix)
    mesh = obj.data
    corners = _corner_vertices(mesh)
    topology = (mesh.session_uid, len(mesh.vertices), len(mesh.polygons), corners)
    cached = _triangles.get(_uid(obj))
    if cached is not None and cached[0][:3] == topology[:3] and \
            np.array_equal(cached[0][3], corners):
        if cached[3] is pos:                             # positions unchanged since
            return cached[1], cached[4]
        tri, closed = cached[1], cached[2]
    else:
        mesh.calc_loop_triangles()
        tri = np.empty(3 * len(mesh.loop_triangles), np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri)
        tri = tri.reshape(-1, 3)
        closed = recolour.open_edge_share(tri) <= recolour.MAX_OPEN_EDGE_SHARE
    mirrored = np.linalg.det(np.array(obj.matrix_world if matrix is None else matrix)
                             [:3, :3]) < 0
    planes = (*recolour.triangle_planes(tri, pos, mirrored), np.stack([pos.min(0), pos.max(0)])
              ) if closed else None
    _triangles[_uid(obj)] = (topology, tri, closed, pos, planes)
    return tri, planes


def facing_vertices(obj, eye, matrix=None) -> np.ndarray | None:
    """(V,) bool: the vertices of ``obj``'s triangles that face ``eye`` (world space), the
    only ones a perspective view of its closed surface from outside shows
    (:func:`recolour.facing_vertices`); None (every vertex) when the mesh is not closed or
    ``eye`` is inside its bounds (from inside, back faces show)."""
    tri, planes = _triangle_planes(obj, matrix)
    eye = np.asarray(eye, np.float64)
    if planes is None or np.all((planes[2][0] <= eye) & (eye <= planes[2][1])):
        return None
    return recolour.facing_vertices(tri, planes[0], planes[1], eye, len(obj.data.vertices))


def recolour_direction(obj, dirs: np.ndarray, name: str | None = None,
                       update: str = "update", seen: np.ndarray | None = None,
                       matrix=None) -> np.ndarray:
    """Recolour ``obj`` for world directions ``dirs`` (3,) or (V, 3), mapped into the model
    frame (:func:`set_model_frame`); returns the colours written.

    ``seen``: (V,) bool, the vertices to recolour (:func:`facing_vertices`); the others keep
    the colours they have (another view may show them). ``matrix``: as
    :func:`world_positions`.
    """
    t0 = time.perf_counter()
    rec = recolourer(obj, name)
    if rec.n_vertices != len(obj.data.vertices):
        raise ValueError(f"{rec.name} was fitted to {rec.n_vertices} vertices, the mesh has "
                         f"{len(obj.data.vertices)}: undo the edit, or bake and fit again")
    a = _frame_map(obj, matrix)
    model_dirs = dirs if a is None else recolour.normalize(np.asarray(dirs, np.float64) @ a.T)
    with _blas_threads(rec.stored_values):
        colours = rec.colours(model_dirs, seen)
    if seen is not None:
        colour_attribute(obj.data)                  # made right first, to read it back
        shown = read_colours(obj)
        shown[seen] = recolour.rgba(colours[seen])
        colours = shown
    write_colours(obj, colours, update)
    _last_dirs[_uid(obj)] = (dirs, seen)
    _note(obj, time.perf_counter() - t0)
    return colours


def recolour_eye(obj, eye, name: str | None = None, matrix=None) -> np.ndarray:
    """Recolour ``obj`` for a perspective view from ``eye`` (world space): per-vertex
    directions, only the vertices that face it (:func:`facing_vertices`) where that saves
    work."""
    dirs = recolour.normalize(np.asarray(eye, np.float64)[None, :] -
                              world_positions(obj, matrix))
    seen = facing_vertices(obj, eye, matrix) if recolourer(obj, name).culls else None
    return recolour_direction(obj, dirs, name, seen=seen, matrix=matrix)


def recolour_view(obj, view_matrix, perspective: bool, name: str | None = None) -> np.ndarray:
    """Recolour for a world-to-view matrix (``RegionView3D.view_matrix``)."""
    to_world = np.linalg.inv(np.array(view_matrix, np.float64))
    if perspective:
        return recolour_eye(obj, to_world[:3, 3], name)
    return recolour_direction(obj, recolour.camera_directions(to_world, None, False), name)


def recolour_camera(obj, camera=None, scene=None, name: str | None = None,
                    matrix=None) -> np.ndarray:
    """Recolour for a camera object (default: the scene camera); ``matrix``: as
    :func:`world_positions`."""
    scene = scene or bpy.context.scene
    camera = camera or scene.camera
    if camera is None:
        raise ValueError("the scene has no camera")
    m = np.array(camera.matrix_world)
    if getattr(camera.data, "type", "PERSP") != "ORTHO":
        return recolour_eye(obj, m[:3, 3], name, matrix)
    return recolour_direction(obj, recolour.camera_directions(m, None, False), name,
                              matrix=matrix)


def _note(obj, seconds: float) -> None:
    st = _stats.setdefault(_uid(obj), {"times": deque(), "ms": 0.0})
    now = time.perf_counter()
    times = st["times"]
    times.append(now)
    while now - times[0] >= 1.0:  # the last second's only: O(1) per recolour
        times.popleft()
    st["ms"] = 1e3 * seconds


def rate(obj) -> tuple[float, float]:
    """(recolours in the last second, milliseconds of the last recolour)."""
    st = _stats.get(_uid(obj))
    if not st:
        return 0.0, 0.0
    now = time.perf_counter()
    return float(sum(1 for t in st["times"] if now - t < 1.0)), st["ms"]


# ------------------------------------------------------------------ modes and status
def available(obj) -> list[str]:
    """Model names the preview can show (``gpu9``/``gpu16`` where ``sh9``/``sh16`` exist)."""
    names = model_names(obj)
    names += ["gpu" + n[2:] for n in names if n.startswith("sh") and n[2:].isdigit()]
    return names


def set_model(obj, name: str) -> bool:
    """Show model ``name``; returns False (and sets the status) when it cannot be shown."""
    mesh = obj.data
    _ensure_model_frame(obj)
    if name.startswith("gpu"):
        K = int(name[3:])
        plan = recolour.gpu_plan(K)
        if not plan["ok"]:
            obj["pvrt_live_status"] = plan["message"]
            return False
        if not has_model(obj, f"sh{K}"):
            obj["pvrt_live_status"] = f"GPU mode needs a fitted sh{K} model"
            return False
        coeffs = get_model(obj, f"sh{K}").coeffs
        remove_packed_coefficients(obj, keep=(K,))
        write_packed_coefficients(obj, coeffs)
        mat, plan = display.build_gpu_material(K)
        _set_material(mesh, mat)
        obj["pvrt_live_model"] = name
        obj["pvrt_live_status"] = plan["message"]
        _set_native(obj, None)
        return True
    try:
        model = get_model(obj, name)
    except KeyError as exc:
        obj["pvrt_live_status"] = str(exc.args[0]) if name in model_names(obj) else \
            f"no fitted model {name!r} (have {', '.join(available(obj))})"
        return False
    n = getattr(model, "n_vertices", len(mesh.vertices))
    if n != len(mesh.vertices):
        obj["pvrt_live_status"] = (f"{name} was fitted to {n} vertices, the mesh has "
                                   f"{len(mesh.vertices)}: bake and fit it again")
        return False
    obj["pvrt_live_model"] = name
    _set_material(mesh, display.build_display_material())
    native_k = model.coeffs.shape[2] if getattr(model, "kind", "") == "sh" else None
    remove_packed_coefficients(obj, keep=(native_k,) if native_k is not None and
                               native_k <= NATIVE_MAX_K else ())
    if native_k is not None and native_k <= NATIVE_MAX_K:
        write_packed_coefficients(obj, model.coeffs)
        _set_native(obj, native_k)
        status = f"{name}: renders recolour natively for the scene camera"
    else:
        _set_native(obj, None)
        status = (f"{name}: renders use the add-on (frame change) or the last colours; "
                  f"native path only up to {NATIVE_MAX_K} SH coefficients")
    obj["pvrt_live_status"] = status
    try:
        recolour_for_scene_or_last(obj)
    except (ValueError, KeyError):
        pass
    return True


def recolour_for_scene_or_last(obj):
    """Write colours for the scene camera (or a view from +Y / the front if there is none)."""
    scene = bpy.context.scene
    if scene.camera is not None:
        return recolour_camera(obj, scene.camera, scene)
    return recolour_direction(obj, np.array([0.0, -1.0, 0.0]))


def _set_material(mesh, mat) -> None:
    if len(mesh.materials) == 0:
        mesh.materials.append(mat)
    else:
        mesh.materials[0] = mat


def _native_key(ng, name: str) -> str:
    for item in ng.interface.items_tree:
        if getattr(item, "in_out", "") == "INPUT" and item.name == name:
            return item.identifier
    raise KeyError(name)


def _set_native_frame(mod, frame: np.ndarray) -> None:
    """The native group's "Frame X/Y/Z" inputs: the model frame's columns (``frame`` None,
    a surface from before the frame was recorded: the inputs' identity, world directions;
    groups built before the frame was an input have none: they keep world directions)."""
    if frame is None:
        return
    for axis, name in enumerate(display.NATIVE_FRAME_INPUTS):
        try:
            key = _native_key(mod.node_group, name)
        except KeyError:
            return
        compat.set_modifier_input(mod, key, [float(v) for v in frame[:, axis]])


def _set_native(obj, K: int | None) -> None:
    """Put the native GN modifier for ``K`` SH coefficients on ``obj`` (None: remove it)."""
    mod = obj.modifiers.get(MODIFIER)
    _remove_native_drivers(obj)
    if K is None:
        if mod is not None:
            obj.modifiers.remove(mod)
        return
    ng = display.build_native_group(K)
    if mod is None:
        mod = obj.modifiers.new(MODIFIER, "NODES")
    if mod.node_group is not ng:
        mod.node_group = ng
    _set_native_frame(mod, model_frame(obj))
    mod.show_render = True
    mod.show_viewport = not is_live(obj)
    obj.update_tag()


def _native_fcurves(obj) -> list:
    ad = obj.animation_data
    if ad is None:
        return []
    return [fc for fc in ad.drivers if fc.data_path.startswith(f'modifiers["{MODIFIER}"]')]


def _remove_native_drivers(obj) -> None:
    """Drop the drivers of the native modifier's inputs: groups before NATIVE_VERSION 5 had
    their "Orthographic" input driven from the scene camera's type."""
    # by F-curve, not driver_remove(path): a path saved by another Blender may not resolve
    for fc in _native_fcurves(obj):
        obj.animation_data.drivers.remove(fc)


def renew_native_groups() -> list:
    """Rebuild the native groups of surfaces whose group is older than this add-on's
    (``display.NATIVE_VERSION``), dropping the driver the older ones had; returns the
    surfaces renewed."""
    renewed = []
    for obj, mod in native_surfaces():
        ng = mod.node_group
        if ng is None or obj.library or ng.get("pvrt_version", 0) >= display.NATIVE_VERSION \
                or "pvrt_K" not in ng:
            continue
        _set_native(obj, int(ng["pvrt_K"]))
        renewed.append(obj)
    return renewed


# --------------------------------------------------------------------------- watcher
def is_live(obj) -> bool:
    return bool(obj.get("pvrt_live", 0))


def native_surfaces() -> list:
    """(object, native modifier) of every PVRT surface that has one."""
    out = []
    for obj in bpy.data.objects:
        mod = obj.modifiers.get(MODIFIER) if obj.type == "MESH" else None
        if mod is not None and obj.get("pvrt_role") == "surface":
            out.append((obj, mod))
    return out


def live_surfaces() -> list:
    return [o for o in bpy.data.objects
            if o.get("pvrt_role") == "surface" and is_live(o) and o.type == "MESH"]


def set_live(obj, on: bool) -> None:
    """Turn live viewport recolour of ``obj`` on or off (the watcher starts/stops with it)."""
    obj["pvrt_live"] = int(bool(on))
    mod = obj.modifiers.get(MODIFIER)
    if mod is not None:
        mod.show_viewport = not on
    if on:
        if not obj.get("pvrt_live_model") and model_names(obj):
            set_model(obj, model_names(obj)[0])
        _watch["last"].clear()
        start_watcher()
    elif not live_surfaces():
        stop_watcher()


def _view_signatures():
    """Yield ``(key, signature, view_matrix, perspective)`` of every 3D view."""
    wm = bpy.context.window_manager
    if wm is None:
        return
    for window in wm.windows:
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type != "VIEW_3D":
                continue
            space = area.spaces.active
            r3d = getattr(space, "region_3d", None)
            if r3d is None:
                continue
            vm = r3d.view_matrix
            sig = (tuple(round(x, 7) for row in vm for x in row), bool(r3d.is_perspective))
            yield (window.as_pointer(), area.as_pointer()), sig, vm, bool(r3d.is_perspective)


def watch_tick(views=None) -> float | None:
    """The timer callback: recolour when a 3D view moved, or a surface (for the view that
    moved last); back off while nothing moves.

    ``views``: optional iterable of ``(key, signature, view_matrix, perspective)`` (tests);
    default the open 3D views. Returns the next interval, or None (timer stops) when no
    surface is live.
    """
    _watch["calls"] += 1
    surfaces = live_surfaces()
    if not surfaces:
        _forget_views()
        return None
    if render_running():
        # the render's frame handler writes the same meshes from its own thread: the views
        # are compared again once it is done
        _watch["last"].clear()
        return MAX_INTERVAL
    # in Edit Mode the mesh's data is not the edited one (and cannot be written): skipped,
    # then recoloured for the view it comes back to
    editing = {_uid(obj) for obj in surfaces if obj.mode == "EDIT"}
    if _watch["editing"] - editing:
        _watch["last"].clear()
    _watch["editing"] = editing
    moved = None
    current = {}
    for key, sig, vm, persp in (views if views is not None else _view_signatures()):
        current[key] = (vm, persp)
        if _watch["last"].get(key) != sig:
            _watch["last"][key] = sig
            moved = key
    for key in list(_watch["last"]):
        if key not in current:
            del _watch["last"][key]
    placed = {_uid(obj): tuple(v for row in obj.matrix_world for v in row) for obj in surfaces}
    targets = surfaces
    if moved is None and current:
        # a surface moved (its view directions turned): recolour it for the view that moved
        # last, or any open one if that one was closed
        targets = [obj for obj in surfaces
                   if placed[_uid(obj)] != _watch["placed"].get(_uid(obj))]
        if targets:
            moved = _watch["view"] if _watch["view"] in current else next(iter(current))
    _watch["placed"] = placed
    if moved is None:
        _watch["interval"] = min(_watch["interval"] * BACKOFF, MAX_INTERVAL)
        return _watch["interval"]
    _watch["view"] = moved
    vm, persp = current[moved]
    forget_removed_objects()
    for obj in targets:
        if _uid(obj) in editing:
            continue
        try:
            recolour_view(obj, vm, persp)
        except Exception as exc:       # noqa: BLE001 - a timer that raises is not called again
            obj["pvrt_live_status"] = str(exc.args[0]) if exc.args else type(exc).__name__
    _watch["recolours"] += 1
    _watch["interval"] = MIN_INTERVAL
    for window in bpy.context.window_manager.windows if bpy.context.window_manager else ():
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
    return _watch["interval"]


def start_watcher() -> None:
    _watch["interval"] = MIN_INTERVAL
    if not bpy.app.timers.is_registered(watch_tick):
        bpy.app.timers.register(watch_tick, first_interval=MIN_INTERVAL)


def stop_watcher() -> None:
    if bpy.app.timers.is_registered(watch_tick):
        bpy.app.timers.unregister(watch_tick)
    _forget_views()


def _forget_views() -> None:
    _watch["last"].clear()
    _watch["placed"].clear()
    _watch["view"] = None


def watcher_running() -> bool:
    return bpy.app.timers.is_registered(watch_tick)


# -------------------------------------------------------------------------- handlers
@persistent
def on_load_post(*_args):
    """Resume live recolour in a file that has live PVRT surfaces."""
    forget_models()
    _forget_views()
    for bring_forward in (renew_native_groups, replace_volume_objects, follow_mesh_transforms):
        try:
            bring_forward()
        except (RuntimeError, TypeError, AttributeError, ReferenceError) as exc:
            print(f"PVRT: {bring_forward.__name__} on load: {exc}")
    resume_live_surfaces()


def _show_native(surfaces, shown: bool) -> None:
    """Show or hide the native modifiers of ``surfaces`` in the viewport."""
    for obj in surfaces:
        mod = obj.modifiers.get(MODIFIER)
        if mod is not None:
            mod.show_viewport = shown


def resume_live_surfaces() -> None:
    """Match the session to the file's live surfaces: their native modifiers hidden in the
    viewport (numpy recolours it) and the watcher running, or stopped when none is live."""
    _watch["last"].clear()
    surfaces = live_surfaces()
    _show_native(surfaces, False)
    if surfaces:
        start_watcher()
    else:
        stop_watcher()


@persistent
def on_undo_redo_post(*_args):
    """Undo and redo can bring back a live surface (or a stopped one) that the session did
    not start: resume the watcher as a file load does."""
    forget_removed_objects()
    resume_live_surfaces()


@persistent
def on_save_pre(filepath="", *_args):
    """Save native modifiers visible in the viewport: without the add-on the file shows them.
    Model files recorded relative to the .blend are recorded relative to where it is saved
    (:func:`rebase_model_paths`)."""
    for _obj, mod in native_surfaces():
        mod.show_viewport = True
    rebase_model_paths(filepath)


@persistent
def on_save_post(filepath="", *_args):
    """After a save (or a failed one): the live surfaces' native modifiers hidden again, and
    the model records of a copy or a failed save back as they were."""
    _show_native(live_surfaces(), False)
    if not filepath or os.path.abspath(bpy.data.filepath) != os.path.abspath(filepath):
        for name, rec in _records_before_save.items():
            obj = bpy.data.objects.get(name)
            if obj is not None:
                obj["pvrt_live_models"] = rec
    _records_before_save.clear()


def _relative(path: str, start: str | None = None) -> str:
    """``path`` relative to the .blend (or ``start``) as Blender spells it (``//``), with
    forward slashes: a file saved on Windows then finds its models on Linux and macOS too."""
    return bpy.path.relpath(path, start=start).replace("\\", "/")


def rebase_model_paths(filepath: str) -> None:
    """Record every model file that is recorded relative to the open .blend (``//``)
    relative to ``filepath`` instead, the file about to be written (a Save As to another
    folder would otherwise lose them); the records before are kept for
    :func:`on_save_post`. Absolute paths stay as they are; one that no relative path reaches
    from there (another drive) is recorded absolute."""
    _records_before_save.clear()
    if not filepath or not bpy.data.filepath:
        return
    start = os.path.dirname(os.path.abspath(filepath))
    if start == os.path.dirname(os.path.abspath(bpy.data.filepath)):
        return
    for obj in bpy.data.objects:
        before = _record(obj)
        if not before or obj.library is not None:
            continue
        after = {}
        for name, path in before.items():
            if path.startswith("//"):
                full = bpy.path.abspath(path)
                try:
                    path = _relative(full, start=start)
                except ValueError:
                    path = full
            after[name] = path
        if after != before:
            _records_before_save[obj.name] = before
            obj["pvrt_live_models"] = after


def render_running() -> bool:
    """Whether a render job runs (its frame handler then runs on the render's thread)."""
    return bpy.app.is_job_running("RENDER")


def colour_sharers(obj) -> list[str]:
    """Names of the other objects that use ``obj``'s mesh (linked duplicates) while ``obj``'s
    viewport colours are written into it (the numpy path), and which show them: all of them
    show the colours of one view. The GPU material, and a native modifier shown in the
    viewport, colour each object in its own evaluated mesh."""
    if obj.data is None or obj.data.users < 2 or model_name(obj).startswith("gpu") or \
            _shows_native(obj):
        return []
    return sorted(o.name for o in bpy.data.objects if o.data is obj.data and o != obj and
                  not _shows_native(o))


def _shows_native(obj) -> bool:
    mod = obj.modifiers.get(MODIFIER)
    return mod is not None and mod.show_viewport and not is_live(obj)


def scene_camera_surfaces(scene) -> list:
    """The surfaces of ``scene`` a frame change recolours for its camera: the live ones, and
    while rendering (a render job, or Blender in the background: ``blender -b -a``) every one
    showing a model, live or not (a render follows its camera whatever the viewport does)."""
    rendering = bpy.app.background or render_running()
    return [o for o in scene.objects
            if o.get("pvrt_role") == "surface" and o.type == "MESH" and
            (is_live(o) or rendering and o.get("pvrt_live_model"))]


@persistent
def on_frame_change_post(scene, depsgraph=None, *_args):
    """Animation with the add-on: recolour non-native surfaces (:func:`scene_camera_surfaces`)
    for the scene camera.

    The camera is read from ``depsgraph`` (a render's own depsgraph during an animation
    render: the original object's matrix is not updated there).
    """
    if scene.camera is None:
        return
    camera = scene.camera
    if depsgraph is not None:
        camera = camera.evaluated_get(depsgraph)
    for obj in scene_camera_surfaces(scene):
        if obj.modifiers.get(MODIFIER) is not None or model_name(obj).startswith("gpu") or \
                obj.mode == "EDIT":
            continue
        try:
            recolour_camera(obj, camera, scene, matrix=None if depsgraph is None else
                            obj.evaluated_get(depsgraph).matrix_world)
        except (KeyError, ValueError):
            pass
        else:
            if not render_running():
                _watch["last"].clear()      # the viewport shows its view: the watcher redoes it


def follow_mesh_transforms() -> None:
    """:func:`follow_mesh_transform` for every surface with a model frame (a file opened:
    its meshes may have been transformed while the add-on was off)."""
    for obj in bpy.data.objects:
        if obj.type == "MESH" and obj.library is None and FRAME_PROPERTIES[0] in obj:
            follow_mesh_transform(obj)


@persistent
def on_depsgraph_update_post(scene, depsgraph=None, *_args):
    """A surface or its mesh changed (a move, Apply Transform, an edit): its model frame
    follows a transform of the whole mesh (:func:`follow_mesh_transform`), for the native
    modifier and the GPU material as for the numpy path."""
    if depsgraph is None:
        return
    for update in depsgraph.updates:
        obj = update.id.original if isinstance(update.id, bpy.types.Object) else None
        if obj is None or obj.type != "MESH" or obj.library is not None or \
                not (update.is_updated_geometry or update.is_updated_transform) or \
                FRAME_PROPERTIES[0] not in obj:
            continue
        try:
            follow_mesh_transform(obj)
        except (RuntimeError, ValueError, ReferenceError) as exc:
            obj["pvrt_live_status"] = f"model frame: {exc}"


_HANDLERS = (("load_post", on_load_post), ("save_pre", on_save_pre),
             ("depsgraph_update_post", on_depsgraph_update_post),
             ("save_post", on_save_post), ("save_post_fail", on_save_post),
             ("frame_change_post", on_frame_change_post),
             ("undo_post", on_undo_redo_post), ("redo_post", on_undo_redo_post))


def install_handlers(handlers) -> None:
    """Append ``(bpy.app.handlers attribute, function)`` pairs, replacing any copy left by an
    earlier load of the same module (a reloaded add-on has new function objects)."""
    remove_handlers(handlers)
    for attr, fn in handlers:
        getattr(bpy.app.handlers, attr).append(fn)


def remove_handlers(handlers) -> None:
    for attr, fn in handlers:
        lst = getattr(bpy.app.handlers, attr)
        for h in list(lst):
            if h is fn or (getattr(h, "__name__", "") == fn.__name__ and
                           getattr(h, "__module__", "") == fn.__module__):
                lst.remove(h)


def register() -> None:
    install_handlers(_HANDLERS)
    if isinstance(bpy.data, bpy.types.BlendData):
        resume_live_surfaces()
    else:
        # enabling an add-on runs its register() with bpy.data restricted (Blender's
        # RestrictBlend): the open file's surfaces are matched once it is back
        bpy.app.timers.register(_resume_after_register, first_interval=0.0)


def _resume_after_register() -> None:
    """The timer :func:`register` leaves when it could not read the file's surfaces (runs
    once)."""
    resume_live_surfaces()


def unregister() -> None:
    stop_watcher()
    _show_native(live_surfaces(), True)      # without the add-on the native path shows them
    remove_handlers(_HANDLERS)
    forget_models()
    recolour.stop_threads()


def _session_caches() -> tuple:
    """Every dict this module keeps per object, keyed by its ``session_uid`` (or a tuple
    starting with it)."""
    return (_models, _recolourers, _positions, _triangles, _stats, _editable, _mixed,
            _last_dirs, _frame_maps)


def forget_removed_objects() -> None:
    """Drop what this session keeps for objects that are no longer in the file (deleted,
    replaced by an import, or undone): a clustered PCA's recolourer alone may hold GBs."""
    present = {o.session_uid for o in bpy.data.objects}
    for cache in _session_caches():
        for key in [k for k in cache if (k[0] if isinstance(k, tuple) else k) not in present]:
            del cache[key]


def forget_models() -> None:
    """Drop every model, recolourer and cache of this session (a new file, or unregister)."""
    for cache in _session_caches():
        cache.clear()


def handlers_installed() -> list[str]:
    """Names of this module's handlers currently in ``bpy.app.handlers`` (for tests)."""
    out = []
    for attr, fn in _HANDLERS:
        for h in getattr(bpy.app.handlers, attr):
            if getattr(h, "__module__", "") == fn.__module__:
                out.append(f"{attr}:{h.__name__}")
    return out
