"""What differs between the Blender release lines the extension supports (4.5 LTS to 5.3).

Every difference the code depends on lives here, named after the first version that takes
the new branch; the test suite runs on each line (``make test-all``), so each branch is run
by the line that takes it. ARCHITECTURE.md ("Blender release lines") says how each one was
found.
"""

from __future__ import annotations

import os
import sys

import bpy

VERSION = tuple(bpy.app.version[:2])

#: 5.0: Cycles' volume rewrite. From it Cycles offers null-scattering volumes beside ray
#: marching (``cycles.volume_biased``); 4.5 ray-marches only.
CYCLES_NULL_SCATTERING = VERSION >= (5, 0)

#: Before 5.0 Cycles samples a grid half a voxel off: the value at world point p is the
#: grid interpolated at index(p) - 0.5 (measured on the phantom: 4.5's renders equal a numpy
#: integration shifted by -0.5 voxel on every axis to 3 decimals, 5.0's the unshifted one).
#: The volume object is moved by -0.5 voxel on those lines so renders show the data where the
#: isosurface is (:func:`volume_object_offset`).
CYCLES_HALF_VOXEL_SHIFT = VERSION < (5, 0)

#: 5.0 renamed EEVEE Next back to EEVEE.
EEVEE_ENGINE = "BLENDER_EEVEE" if VERSION >= (5, 0) else "BLENDER_EEVEE_NEXT"

#: 5.2 (seen on 5.2.4 and 5.3.1; 5.1.2 still reads as 5.0 does): ``texture()`` in a custom
#: OSL camera reads through Cycles' own image manager, not OpenImageIO's texture system: only
#: file names that are constants of the compiled shader are loaded (a name passed as a shader
#: parameter reads zeros), t runs up from the last scanline, and lookups are bilinear with
#: periodic wrap whatever "interp" says.
#: The bake camera then gets its texture names compiled in and reads texel centres.
OSL_CAMERA_CYCLES_IMAGES = VERSION >= (5, 2)

#: 5.2: a Geometry Nodes modifier's inputs are RNA properties
#: (``mod.properties.inputs.<identifier>.value``), no longer ID properties (``mod[id]``).
GN_INPUTS_ARE_RNA = VERSION >= (5, 2)

#: 4.5: the ``bpy`` module can hang at process exit: a static destructor of its sound module
#: destroys a condition variable its delayed-device-close thread still waits on (gdb: main
#: thread in ``GlobalState::~GlobalState`` / ``pthread_cond_destroy``, the other in
#: ``delayed_close_thread_run``). Blender's source now joins the thread in that destructor
#: (Blender #146640); 5.0.1 did not hang in any run here.
EXIT_MAY_HANG = VERSION < (5, 0)


def volume_object_offset(world_matrix, shifted: bool = CYCLES_HALF_VOXEL_SHIFT
                         ) -> tuple[float, float, float]:
    """Location for a volume object whose grid maps index to world by ``world_matrix``.

    (0, 0, 0) from 5.0; before (``shifted``), minus half a voxel (in world units) so that
    Cycles samples voxel i at ``world_matrix @ i`` as 5.0 does.
    """
    if not shifted:
        return (0.0, 0.0, 0.0)
    m = [list(row) for row in world_matrix]
    return tuple(-0.5 * sum(m[r][c] for c in range(3)) for r in range(3))


def modifier_input(mod, identifier: str):
    """The value of a Geometry Nodes modifier's input ``identifier``."""
    return getattr(mod.properties.inputs, identifier).value if GN_INPUTS_ARE_RNA \
        else mod[identifier]


def set_modifier_input(mod, identifier: str, value) -> None:
    """Set a Geometry Nodes modifier's input ``identifier`` to ``value``."""
    if GN_INPUTS_ARE_RNA:
        getattr(mod.properties.inputs, identifier).value = value
    else:
        mod[identifier] = value


def exit_process(code: int) -> None:
    """End the process with ``code`` once output is flushed, where exit may hang (4.5)."""
    if not EXIT_MAY_HANG:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(int(code))
