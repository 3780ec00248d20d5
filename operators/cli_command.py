"""``blender --background --command pvrt ...``: the same CLI as ``./pvrt``."""

import bpy

_handle = None


def _run(argv):
    from ..addon import cli

    return cli.main(argv)


def register():
    global _handle
    if _handle is None and hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command("pvrt", _run)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
