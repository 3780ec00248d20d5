"""The PVRT pipeline. Modules documented as numpy-only never import bpy."""
