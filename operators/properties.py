"""Scene properties of the PVRT sidebar."""

import bpy

from ..addon import transfer


def _preset_items(self, context):
    return [("AUTO", "Automatic", "The modality's default preset")] + [
        (name, name.replace("_", " ").title(), "") for name in transfer.PRESETS]


class PVRT_SceneProperties(bpy.types.PropertyGroup):
    preset: bpy.props.EnumProperty(name="Preset", items=_preset_items,
                                   description="Transfer function preset")
    use_iso: bpy.props.BoolProperty(name="Custom Iso Value", default=False,
                                    description="Use the iso value below instead of the "
                                                "transfer function's lowest visible value")
    iso: bpy.props.FloatProperty(name="Iso Value", default=0.0)
    max_vertices: bpy.props.IntProperty(name="Vertex Budget", default=0, min=0,
                                        description="Decimate to at most this many vertices "
                                                    "(0: no limit)")
    refine: bpy.props.FloatProperty(name="Refine", default=1.0, min=1.0, max=8.0,
                                    description="Extract the isosurface on a grid this many "
                                                "times finer than the scan (about its square "
                                                "as many vertices): colours then follow "
                                                "detail smaller than a voxel")
    min_component_voxels: bpy.props.IntProperty(name="Drop Specks Under", default=27, min=0,
                                                subtype="UNSIGNED",
                                                description="Components with fewer visible "
                                                            "voxels are dropped, unless they "
                                                            "reach half the transfer "
                                                            "function's peak opacity")
    directions: bpy.props.IntProperty(name="Directions", default=1000, min=16, max=16384,
                                      description="View directions to bake (Fibonacci sphere)")
    samples: bpy.props.IntProperty(name="Samples", default=1, min=1, max=4096,
                                   description="Cycles samples per baked ray")
    heldout: bpy.props.IntProperty(name="Held-out Directions", default=64, min=0, max=1024,
                                   description="Directions baked at more samples to measure "
                                               "the fit's error (never fitted)")
    editable_colours: bpy.props.BoolProperty(
        name="Editable Colours", default=False,
        description="Bake one channel per colour of the Transfer Function ramp, so that its "
                    "colours can be edited on the preview without a new bake (the ramp's "
                    "positions and alphas stay fixed); costs ceil((colours - 1) / 3) renders "
                    "per ray")
    modes: bpy.props.StringProperty(name="Modes", default="sh49,sh100,pca16x32,interp",
                                    description="Modes to fit: sh<K>, shc<K>, pca<M>x<Q>, "
                                                "interp, auto, or <base>+r<N> (a base "
                                                "plus N sparse samples a vertex, e.g. "
                                                "pca48x16+r100)")
    byte_budgets: bpy.props.StringProperty(
        name="Byte Budgets", default="",
        description="Per-vertex byte budgets, e.g. 300,1200: fit, for each, the most accurate "
                    "mode of any family within it (as stored, shared tables amortised) "
                    "instead of the modes above; empty: fit the modes above")
    job_progress: bpy.props.FloatProperty(name="Progress", min=0.0, max=1.0, subtype="FACTOR")
    status: bpy.props.StringProperty(name="Status", default="")


CLASSES = (PVRT_SceneProperties,)


def register_extra():
    bpy.types.Scene.pvrt = bpy.props.PointerProperty(type=PVRT_SceneProperties)


def unregister_extra():
    del bpy.types.Scene.pvrt
