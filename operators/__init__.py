"""Operators, properties and the sidebar panel: thin wrappers over ``addon``."""

import bpy

from . import cli_command, import_volume, jobs, live, panel, preferences, properties

_MODULES = (preferences, properties, import_volume, jobs, live, panel)


def register():
    for module in _MODULES:
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
        if hasattr(module, "register_extra"):
            module.register_extra()
    cli_command.register()


def unregister():
    cli_command.unregister()
    for module in reversed(_MODULES):
        if hasattr(module, "unregister_extra"):
            module.unregister_extra()
        for cls in reversed(module.CLASSES):
            bpy.utils.unregister_class(cls)
