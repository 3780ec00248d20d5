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
    min_component_voxels: bpy.props.IntProperty(name="Drop Specks Under", default=27, min=0,
                                                subtype="UNSIGNED",
                                                description="Components with fewer visible "
                                                            "voxels are dropped")
    status: bpy.props.StringProperty(name="Status", default="")


CLASSES = (PVRT_SceneProperties,)


def register_extra():
    bpy.types.Scene.pvrt = bpy.props.PointerProperty(type=PVRT_SceneProperties)


def unregister_extra():
    del bpy.types.Scene.pvrt
