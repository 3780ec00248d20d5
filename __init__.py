"""PVRT: precomputed volume radiance transfer for Blender.

Blender loads this package as ``bl_ext.<repo>.pvrt``; the command line and the tests load
the same folder as ``pvrt``. Everything below imports relatively.
"""

from . import operators


def register():
    operators.register()


def unregister():
    operators.unregister()
