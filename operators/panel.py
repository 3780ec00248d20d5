"""The "PVRT" tab of the 3D viewport's sidebar: the pipeline as steps."""

import bpy

from ..addon import scene as pvrt_scene
from .jobs import draw_jobs
from .live import draw_live


class PVRT_PT_main(bpy.types.Panel):
    bl_label = "PVRT"
    bl_idname = "PVRT_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "PVRT"

    def draw(self, context):
        layout = self.layout
        props = context.scene.pvrt
        box = layout.box()
        box.label(text="1. Import Volume", icon="VOLUME_DATA")
        box.prop(props, "preset")
        row = box.row(align=True)
        row.prop(props, "use_iso", text="")
        sub = row.row()
        sub.enabled = props.use_iso
        sub.prop(props, "iso")
        box.prop(props, "max_vertices")
        box.prop(props, "refine")
        box.prop(props, "min_component_voxels")
        row = box.row(align=True)
        row.operator("pvrt.import_volume", text="Import Scan", icon="FILEBROWSER")
        row.operator("pvrt.import_volume", text="Phantom", icon="MESH_UVSPHERE").use_phantom = True
        _draw_facts(box, context)
        draw_jobs(layout, context)
        draw_live(layout, context)


def _draw_facts(layout, context):
    vol = pvrt_scene.find_object("volume", context.scene)
    surf = pvrt_scene.find_object("surface", context.scene)
    if vol is None or surf is None:
        return
    col = layout.column(align=True)
    col.label(text=f"Source: {vol.get('pvrt_source', '?')}")
    col.label(text=f"Preset: {vol.get('pvrt_preset', '?')}, iso {surf.get('pvrt_iso', 0):g}")
    about = "about " if surf.get("pvrt_vertices_full_estimated") else ""
    col.label(text=f"Vertices: {surf.get('pvrt_vertices', 0):,} "
                   f"(from {about}{surf.get('pvrt_vertices_full', 0):,})")
    col.label(text=f"Scale: {vol.get('pvrt_scene_scale', 0):.4g} units/mm")


CLASSES = (PVRT_PT_main,)
