import sys

import bpy


def test_extension_is_enabled_as_installed():
    import addon_utils
    assert "bl_ext.pvrt_test.pvrt" in {m.__name__ for m in addon_utils.modules()} or \
        "bl_ext.pvrt_test.pvrt" in bpy.context.preferences.addons
    assert sys.modules["pvrt"].__name__ == "bl_ext.pvrt_test.pvrt"


def test_fresh_file_each_test_a():
    bpy.data.objects.new("leak", None)


def test_fresh_file_each_test_b():
    assert "leak" not in bpy.data.objects
    assert "bl_ext.pvrt_test.pvrt" in bpy.context.preferences.addons
