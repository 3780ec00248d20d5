import sys
from pathlib import Path

import bpy


def test_extension_is_enabled_as_installed():
    import addon_utils
    assert "bl_ext.pvrt_test.pvrt" in {m.__name__ for m in addon_utils.modules()} or \
        "bl_ext.pvrt_test.pvrt" in bpy.context.preferences.addons
    assert sys.modules["pvrt"].__name__ == "bl_ext.pvrt_test.pvrt"


def test_extension_is_loaded_once():
    """Only the installed extension runs the repository's __init__.py: pytest does not import
    it again under the clone folder's name (tests/pytest.ini sets the rootdir)."""
    root_init = Path(__file__).resolve().parent.parent / "__init__.py"
    loaded_as = {module.__name__ for module in list(sys.modules.values())
                 if getattr(module, "__file__", None)
                 and Path(module.__file__).resolve() == root_init}
    assert loaded_as == {"bl_ext.pvrt_test.pvrt"}


def test_fresh_file_each_test_a():
    bpy.data.objects.new("leak", None)


def test_fresh_file_each_test_b():
    assert "leak" not in bpy.data.objects
    assert "bl_ext.pvrt_test.pvrt" in bpy.context.preferences.addons
