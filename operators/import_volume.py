"""Import volume: the first step of the sidebar."""

import tempfile
from pathlib import Path

import bpy
from bpy.app.handlers import persistent
from bpy_extras.io_utils import ImportHelper

from ..addon import pipeline, scene as pvrt_scene

FILE_FILTER = "*.raw;*.npy;*.nii;*.nii.gz;*.nrrd;*.nhdr;*.mha;*.mhd;*.tif;*.tiff;*.dcm"


def _vdb_path(source: str) -> Path:
    """Where the import writes its grid: next to the .blend, under a name no file there has
    (a re-import replaces the volume object, and undo brings the old one back with the grid
    it had; grids no volume uses are removed when the file is saved)."""
    stem = Path(source.rstrip("/")).name.split(".")[0] or "volume"
    if not bpy.data.filepath:
        return Path(tempfile.mkdtemp(prefix="pvrt-")) / f"{stem}.vdb"
    folder = pipeline.cache_dir_for(bpy.data.filepath)
    path, n = folder / f"{stem}.vdb", 1
    while path.exists():
        path, n = folder / f"{stem}.{n}.vdb", n + 1
    return path


def run_import(context, source: str, props) -> pipeline.Imported:
    """Import ``source`` with the sidebar's settings (shared by the operator and tests)."""
    vol = pipeline.load_volume(source)
    imported = pipeline.import_volume(
        vol, preset=None if props.preset == "AUTO" else props.preset,
        iso=props.iso if props.use_iso else None,
        max_vertices=props.max_vertices or None,
        min_component_voxels=props.min_component_voxels, refine=props.refine,
        vdb_path=_vdb_path(source))
    if not bpy.data.filepath:
        imported.volume_object.data["pvrt_temporary"] = True
    return imported


class PVRT_OT_import_volume(bpy.types.Operator, ImportHelper):
    """Import a CT, MR or density scan and extract the isosurface the bake will colour"""

    bl_idname = "pvrt.import_volume"
    bl_label = "Import Volume"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default=FILE_FILTER, options={"HIDDEN"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN"})
    # SKIP_SAVE: "Import Scan" after "Phantom" must open the file browser, not remember True
    use_phantom: bpy.props.BoolProperty(name="Built-in Phantom", default=False,
                                        options={"SKIP_SAVE"},
                                        description="Import the analytic phantom instead")

    def invoke(self, context, event):
        if self.use_phantom:
            return self.execute(context)
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        source = "phantom" if self.use_phantom else self.filepath
        if not self.use_phantom and not self.filepath and self.directory:
            source = self.directory  # a DICOM folder
        if not self.use_phantom and Path(source).is_file() and source.endswith(".dcm"):
            source = str(Path(source).parent)
        try:
            imported = run_import(context, source, context.scene.pvrt)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, " ".join(str(exc).split()))
            return {"CANCELLED"}
        except MemoryError as exc:
            self.report({"ERROR"}, "Not enough memory for this import (lower Refine or the "
                                   f"Vertex Budget): {' '.join(str(exc).split())}")
            return {"CANCELLED"}
        for obj in context.selected_objects:
            obj.select_set(False)
        imported.surface_object.select_set(True)
        context.view_layer.objects.active = imported.surface_object
        stats = imported.stats
        about = "about " if stats.get("vertices_full_estimated") else ""
        self.report({"INFO"}, f"Isosurface at {imported.iso:g}: {stats['vertices']} vertices "
                              f"(from {about}{stats['vertices_full']})")
        return {"FINISHED"}


@persistent
def adopt_vdbs_on_save(filepath="", *_args):
    path = filepath or bpy.data.filepath
    pvrt_scene.adopt_temporary_vdbs(path)
    if bpy.data.filepath and Path(path).resolve() == Path(bpy.data.filepath).resolve():
        pvrt_scene.remove_unused_grids(path)       # those of replaced imports


CLASSES = (PVRT_OT_import_volume,)


def register_extra():
    if adopt_vdbs_on_save not in bpy.app.handlers.save_pre:
        bpy.app.handlers.save_pre.append(adopt_vdbs_on_save)


def unregister_extra():
    for h in list(bpy.app.handlers.save_pre):
        if getattr(h, "__name__", "") == adopt_vdbs_on_save.__name__:
            bpy.app.handlers.save_pre.remove(h)
