"""The "Live preview" step of the sidebar: mode, order, on/off and the recolour rate.

The state itself lives in ID properties of the surface object (see ``addon/live.py``); the
property group ``Object.pvrt_preview`` stores nothing: its mode and order are read from the
shown model and picking one shows it.
"""

import bpy

from ..addon import live, live_colours, modes
from ..addon import scene as pvrt_scene

MODES = (
    ("SH", "Spherical Harmonics", "Per-vertex SH at a fitted order, recoloured by numpy; "
                                  "native Geometry Nodes path for renders up to "
                                  f"{live.NATIVE_MAX_K} coefficients"),
    ("SHC", "SH per Colour Channel", "SH of the decorrelated colour channels, each at the "
                                     "order its energy earns (recoloured by numpy)"),
    ("PCA", "Clustered PCA", "Clustered PCA weights over SH (recoloured by numpy)"),
    ("INTERP", "Interpolated", "Every baked sample, interpolated between the nearest three"),
    ("SPARSE", "Sparse Samples", "An SH or clustered PCA base plus, per vertex, the baked "
                                 "samples it misses most, interpolated: sharp detail, bytes "
                                 "varying per vertex (recoloured by numpy)"),
    ("GPU", "GPU Per-Pixel SH", "SH basis evaluated per pixel in the material (9 or 16 "
                                "coefficients: 14 GPU attributes at most)"),
)

_item_cache: list = []   # Blender needs the strings of dynamic enum items kept alive


def _surface(context):
    obj = context.object if context else None
    if obj is not None and obj.get("pvrt_role") == "surface":
        return obj
    return pvrt_scene.find_object("surface", context.scene) if context else None


def _names_for(obj, mode: str) -> list[tuple[str, str]]:
    """(model name, label) of the fitted models a mode can show: those :func:`mode_of` puts
    in it (GPU: the SH ones, evaluated per pixel), SH orders by their coefficients."""
    names = [n for n in live.model_names(obj) if mode_of(n) == ("SH" if mode == "GPU" else mode)]
    if mode in ("SH", "GPU"):
        counts = sorted(int(n[2:]) for n in names)
        return [(f"{'gpu' if mode == 'GPU' else 'sh'}{k}", f"{k} coefficients") for k in counts]
    if mode == "SHC":
        return [(f"shc{k}", f"{k} coefficients, first channel")
                for k in sorted(int(n[3:]) for n in names)]
    return [(n, n) for n in names]


def mode_of(name: str) -> str | None:
    """The sidebar mode that shows model ``name``: ``SH`` for ``sh<K>``, ``GPU`` for
    ``gpu<K>``, ``SHC``, ``PCA``, ``SPARSE`` (any ``<base>+r<N>``), ``INTERP``; None for a
    name of no mode (nothing shown)."""
    if modes.split_sparse(name):
        return "SPARSE"
    for prefix, mode in (("gpu", "GPU"), ("shc", "SHC"), ("sh", "SH")):
        if name.startswith(prefix) and name[len(prefix):].isdigit():
            return mode
    if name.startswith("pca"):
        return "PCA"
    return "INTERP" if name == "interp" else None


_NOT_SHOWN = "NONE"
#: ``"<mode>\t<shown model>"``: a mode picked with nothing fitted for it, and the model shown
#: then; the pick counts only while that model is still the one shown.
_MODE_PICK = "pvrt_preview_mode"


def _order_entries(obj) -> list[tuple]:
    """(identifier, label, description, number) of the shown mode's fitted models, numbered
    from 1, with item 0 first when the shown model is not one of them."""
    names = _names_for(obj, _get_mode_name(obj))
    items = [(n, label, "", i) for i, (n, label) in enumerate(names, start=1)]
    if live.model_name(obj) not in {n for n, _ in names}:
        items.insert(0, (_NOT_SHOWN, "Choose a model" if names else "Not fitted",
                         "The shown model is not of this mode" if names else
                         "No fitted model for this mode", 0))
    return items


def _order_items(self, context):
    # only here: Blender reads the strings of the items it was last given, so get and set
    # (which may run while a menu shows them) must not replace them
    _item_cache[:] = _order_entries(self.id_data)
    return _item_cache


def _get_mode_name(obj) -> str:
    """The mode picked for nothing fitted, while it still has nothing and the same model is
    shown; else the shown model's."""
    picked, _, shown = str(obj.get(_MODE_PICK, "")).partition("\t")
    if picked and shown == live.model_name(obj) and not _names_for(obj, picked):
        return picked
    return mode_of(live.model_name(obj)) or "SH"


def _get_mode(self):
    return [m[0] for m in MODES].index(_get_mode_name(self.id_data))


def _set_mode(self, value):
    """Show the mode's default model (its largest; GPU: its smallest), or note that it has
    none; picking the shown model's mode again keeps it."""
    obj = self.id_data
    mode = MODES[value][0]
    names = _names_for(obj, mode)
    if not names:
        obj[_MODE_PICK] = f"{mode}\t{live.model_name(obj)}"
        obj["pvrt_live_status"] = f"no fitted model for mode {mode}"
        return
    obj.pop(_MODE_PICK, None)
    shown = live.model_name(obj)
    _show(obj, shown if shown in {n for n, _ in names} else
          names[0][0] if mode == "GPU" else names[-1][0])


def _get_order(self):
    obj = self.id_data
    shown = live.model_name(obj)
    return next((number for n, _, _, number in _order_entries(obj) if n == shown), 0)


def _set_order(self, value):
    obj = self.id_data
    for n, _label, _desc, number in _order_entries(obj):
        if number == value and n != _NOT_SHOWN:
            obj.pop(_MODE_PICK, None)
            _show(obj, n)


def _show(obj, name: str) -> None:
    if live.set_model(obj, name) and live.is_live(obj):
        live._watch["last"].clear()
        live.start_watcher()


class PVRT_LiveProperties(bpy.types.PropertyGroup):
    """Mode and order as views of the shown model (``obj["pvrt_live_model"]``), so that a refit
    or an undo that changes the fitted models cannot leave them naming another one."""

    mode: bpy.props.EnumProperty(name="Mode", items=MODES, get=_get_mode, set=_set_mode)
    order: bpy.props.EnumProperty(name="Order", items=_order_items, get=_get_order,
                                  set=_set_order,
                                  description="Fitted model (SH: number of coefficients)")


class PVRT_OT_live_toggle(bpy.types.Operator):
    """Recolour the PVRT surface whenever the 3D view moves (on/off)"""

    bl_idname = "pvrt.live_toggle"
    bl_label = "Live Preview"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _surface(context) is not None

    def execute(self, context):
        obj = _surface(context)
        on = not live.is_live(obj)
        if on and not live.model_names(obj):
            self.report({"WARNING"}, "Fit a model first (no model attached to the surface)")
            return {"CANCELLED"}
        live.set_live(obj, on)
        return {"FINISHED"}


def draw_live(layout, context) -> None:
    """The "Live preview" box of the PVRT panel."""
    box = layout.box()
    box.label(text="Live Preview", icon="SHADING_RENDERED")
    obj = _surface(context)
    if obj is None:
        box.label(text="No PVRT surface in the scene")
        return
    props = getattr(obj, "pvrt_preview", None)
    if props is not None:
        box.prop(props, "mode")
        box.prop(props, "order")
    on = live.is_live(obj)
    box.operator(PVRT_OT_live_toggle.bl_idname, text="Stop" if on else "Start",
                 icon="PAUSE" if on else "PLAY", depress=on)
    col = box.column(align=True)
    per_s, ms = live.rate(obj)
    if ms:
        col.label(text=f"Recolour {ms:.1f} ms, {per_s:.0f}/s now")
    status = obj.get("pvrt_live_status", "")
    if status:
        col.label(text=str(status), icon="INFO")
    sharers = live.colour_sharers(obj)
    if sharers:
        warn = col.column(align=True)
        warn.alert = True
        text = (f"{', '.join(sharers[:3])}{' ...' if len(sharers) > 3 else ''} "
                f"share{'s' if len(sharers) == 1 else ''} this mesh: the viewport shows one "
                "view's colours on all (Object > Relations > Make Single User)")
        for i, line in enumerate(_wrap(text, 48)):
            warn.label(text=line, icon="ERROR" if i == 0 else "BLANK1")
    _draw_colours(box, context, obj)
    mod = obj.modifiers.get(live.MODIFIER)
    if mod is not None and mod.node_group is not None:
        col.label(text=f"Renders: native SH{mod.node_group.get('pvrt_K', '?')} "
                       "for the scene camera")
    elif str(obj.get("pvrt_live_model", "")).startswith("gpu"):
        col.label(text="Renders: per-pixel SH material")
    else:
        col.label(text="Renders: colours for the scene camera (add-on) or last colours")


def _draw_colours(layout, context, obj) -> None:
    """The Transfer Function's colour ramp, when the shown model's colours are editable."""
    _, editable = live_colours.shown_editable(obj)
    if editable is None:
        return
    node = live.volume_ramp(context.scene)
    col = layout.column()
    col.label(text="Colours (the preview follows as you edit):", icon="COLOR")
    if node is not None:
        col.template_color_ramp(node, "color_ramp", expand=True)
    stale = obj.get("pvrt_colours_stale", "")
    if stale:
        warn = col.column(align=True)
        warn.alert = True
        for i, line in enumerate(_wrap(str(stale), 48)):
            warn.label(text=line, icon="ERROR" if i == 0 else "BLANK1")
        op = col.operator("pvrt.background_job", text="Bake Again", icon="FILE_REFRESH")
        op.what = "BAKE_FIT"
        op.editable_colours = True


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) or [text]


CLASSES = (PVRT_LiveProperties, PVRT_OT_live_toggle)


def register_extra():
    bpy.types.Object.pvrt_preview = bpy.props.PointerProperty(type=PVRT_LiveProperties)
    live.register()
    live_colours.register()


def unregister_extra():
    live_colours.unregister()
    live.unregister()
    del bpy.types.Object.pvrt_preview


def register():
    """Everything this module registers (the lead calls CLASSES + register_extra instead)."""
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    register_extra()


def unregister():
    unregister_extra()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
