"""Editable colours on the live preview: follow edits of the Transfer Function's colours.

A surface whose shown model was fitted to an editable-colours bake (:mod:`.element_colours`)
is recoloured as soon as an element colour of the volume's Transfer Function ramp changes,
wherever it changed: the material's Color Ramp, the ramp in the PVRT panel, ``./pvrt
colours``, Python, an undo. A ``depsgraph_update_post`` handler (and ``undo_post`` /
``redo_post``) compares the ramp's colours with those last applied, cheaply (E colours), and
on a change:

- the viewport colours are the last view's element channels mixed with the new colours
  (``recolour.MixingRecolourer``: one (V, E + 1) @ (E + 1, 4) product, no model evaluation);
- an SH model shown natively (Geometry Nodes, renders) or per pixel gets its packed
  coefficients mixed and written again, so renders and the file show the new colours.

A change of the ramp's positions, alphas or element count cannot be mixed: the preview keeps
the last colours that matched the bake and ``obj["pvrt_colours_stale"]`` says why (the
sidebar shows it beside *Bake Again*).
"""

from __future__ import annotations

import time

import bpy
from bpy.app.handlers import persistent

from . import live

_applied: dict[int, tuple] = {}      # surface uid -> element colours last applied


def editable_surfaces() -> list:
    """Surfaces with an editable-colours model attached."""
    return [o for o in bpy.data.objects if o.type == "MESH" and
            o.get("pvrt_role") == "surface" and o.get("pvrt_editable_colours")]


def shown_editable(obj):
    """(model name, EditableModel) of the model ``obj`` shows, if it is an editable one."""
    name = live.model_name(obj)
    if name.startswith("gpu"):
        name = "sh" + name[3:]
    if not name:
        return name, None
    try:
        live.load(obj, name)
    except KeyError:
        return name, None
    return name, live.editable_model(obj, name)


def apply_colours(obj, force: bool = False) -> float | None:
    """Recolour ``obj`` if the ramp's colours changed since last applied (or ``force``).

    Returns the seconds it took, or None when nothing needed doing.
    """
    name, editable = shown_editable(obj)
    if editable is None:
        return None
    colours = live.display_colours(obj, editable)
    uid = obj.session_uid
    if not force and _applied.get(uid) == colours:
        return None
    if obj.mode == "EDIT":         # its colour attribute cannot be written: on leaving it
        return None
    t0 = time.perf_counter()
    _applied[uid] = colours            # a write that fails is said once, not at every update
    live.recolourer(obj, name).set_colours(colours)
    if obj.modifiers.get(live.MODIFIER) is not None or live.model_name(obj).startswith("gpu"):
        live.write_packed_coefficients(obj, live.get_model(obj, name).coeffs)
    last = live.last_directions(obj)
    if last is None:
        live.recolour_for_scene_or_last(obj)
    else:
        live.recolour_direction(obj, last[0], name, seen=last[1])
    return time.perf_counter() - t0


def apply_all() -> int:
    """:func:`apply_colours` on every editable surface; how many were recoloured."""
    done = 0
    for obj in editable_surfaces():
        try:
            done += apply_colours(obj) is not None
        except (KeyError, ValueError, ReferenceError, RuntimeError) as exc:
            obj["pvrt_live_status"] = f"colour edit: {exc}"
    return done


@persistent
def on_depsgraph_update_post(scene, depsgraph=None, *_args):
    if _applied or editable_surfaces():
        apply_all()


@persistent
def on_undo_redo(*_args):
    apply_all()


@persistent
def on_load_post(*_args):
    _applied.clear()


_HANDLERS = (("depsgraph_update_post", on_depsgraph_update_post), ("undo_post", on_undo_redo),
             ("redo_post", on_undo_redo), ("load_post", on_load_post))


def register() -> None:
    live.install_handlers(_HANDLERS)


def unregister() -> None:
    live.remove_handlers(_HANDLERS)
    _applied.clear()
