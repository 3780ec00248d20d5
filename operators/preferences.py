"""The extension's preferences: the Dask cluster that the sidebar's background bake targets."""

import bpy

#: The extension's module name (``pvrt`` from the CLI and tests, ``bl_ext.<repo>.pvrt`` when
#: Blender loads the installed extension): what AddonPreferences.bl_idname must be.
PACKAGE = __package__.rsplit(".", 1)[0]


class PVRT_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    cluster_address: bpy.props.StringProperty(
        name="Cluster Address", default="",
        description="Bake on a Dask cluster: tcp://HOST:PORT of a running 'dask scheduler' "
                    "(or local:N for N worker processes here); empty bakes in one process. "
                    "The .blend and its cache folder must be on a folder all workers reach")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "cluster_address")
        layout.label(text="Workers: dask worker tcp://HOST:PORT --nthreads 1, in a Python "
                          "with bpy, dask and this extension (see the README)")


def cluster_address(context=None) -> str:
    """The preferences' cluster address, or "" (also when the preferences are not registered)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(PACKAGE)
    prefs = getattr(addon, "preferences", None) if addon is not None else None
    return (getattr(prefs, "cluster_address", "") or "").strip()


def cluster_args(context=None) -> list:
    """``["--cluster", ADDRESS]`` for ``./pvrt bake`` when an address is set, else []."""
    address = cluster_address(context)
    return ["--cluster", address] if address else []


CLASSES = (PVRT_AddonPreferences,)
