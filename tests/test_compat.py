"""Files move forward between Blender lines (issue 12): a file saved by an older line keeps its
live preview, its native scene-camera colours and its volume's placement when opened here.

Two ways: each line's layout written by this Blender (every line), and a file written by an
older line's own venv (``.venv-<line>``, present when ``make test-all`` runs the older lines
first; the test of a line whose venv is absent says so and is skipped).
"""

import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest

from pvrt.addon import compat, live, recolour, scene, volume, transfer
from pvrt.shaders import display

ROOT = Path(__file__).resolve().parent.parent
LINES = ("4.5", "5.0", "5.2", "5.3")
HERE = "%d.%d" % compat.VERSION
OLDER = [line for line in LINES if tuple(map(int, line.split("."))) < compat.VERSION]

WRITER = r"""
import sys
sys.path.insert(0, {tools!r})
import load_pvrt
pvrt = load_pvrt.load()
import bpy
pvrt.register()
sys.path.insert(0, {tests!r})
import test_compat
test_compat.write_file({path!r})
from pvrt.addon import compat
print("VERSION", *compat.VERSION)
compat.exit_process(0)     # 4.5's bpy can hang or crash at exit
"""


def write_file(path):
    """A file as this Blender saves it: phantom volume, live surface showing SH 16 natively,
    an orthographic scene camera."""
    bpy.ops.wm.read_homefile(use_empty=True)
    vol = volume.phantom(12)
    tf = transfer.preset_for(vol, "electron_density")
    scene.create_volume_object(vol, tf, Path(path).with_suffix(".vdb"))
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1, radius=0.8)
    obj = bpy.context.object
    obj.name = "Surface"
    obj["pvrt_role"] = "surface"
    rng = np.random.default_rng(0)
    coeffs = rng.standard_normal((len(obj.data.vertices), 4, 16)).astype(np.float32) * 0.3
    coeffs[:, :, 0] += 1.0
    from pvrt.addon.models import SHModel

    live.attach_model(obj, SHModel(coeffs))
    assert live.set_model(obj, "sh16")
    live.set_live(obj, True)
    data = bpy.data.cameras.new("cam")
    data.type = "ORTHO"
    cam = bpy.data.objects.new("Camera", data)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    cam.location, cam.rotation_euler = (4.0, -5.0, 3.0), (1.1, 0.0, 0.6)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    live.stop_watcher()


def _input_path(identifier: str, line: tuple) -> str:
    """The data path ``line`` gives a Geometry Nodes input of the native modifier."""
    if line < (5, 2):
        return f'modifiers["{live.MODIFIER}"]["{identifier}"]'
    return f'modifiers["{live.MODIFIER}"].properties.inputs.{identifier}.value'


def _as_saved_by(line: str, path: Path) -> None:
    """Rewrite the file just saved here into the layout ``line`` saves, with the native group
    of this add-on before NATIVE_VERSION 5: older, and one of its inputs driven (the
    camera's type was, on the path ``line`` spells)."""
    bpy.ops.wm.open_mainfile(filepath=str(path))
    old = tuple(map(int, line.split(".")))
    obj = bpy.data.objects["Surface"]
    ng = obj.modifiers[live.MODIFIER].node_group
    ng["pvrt_version"] = 4
    identifier = live._native_key(ng, "Frame X")
    fc = obj.driver_add(_input_path(identifier, compat.VERSION), 0)
    fc.data_path = _input_path(identifier, old)
    vobj = scene.find_object("volume")
    shifted = old < (5, 0)
    assert vobj.data.grids.load()
    grid = np.array(vobj.data.grids[0].matrix_object)
    vobj.location = compat.volume_object_offset(grid, shifted)
    vobj["pvrt_half_voxel"] = int(shifted)
    bpy.ops.wm.save_mainfile()
    live.stop_watcher()


def _check_opened(path: Path) -> None:
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    obj = bpy.data.objects["Surface"]
    mod = obj.modifiers[live.MODIFIER]
    # the native group is this add-on's, with no driver left from an older one
    assert mod.node_group["pvrt_version"] == display.NATIVE_VERSION
    assert live._native_fcurves(obj) == []
    # native colours for the orthographic scene camera, as Cycles would render them
    mod.show_viewport = True
    bpy.context.scene.frame_set(1)
    cam = bpy.context.scene.camera
    model = live.get_model(obj, "sh16")
    pos = live.world_positions(obj)
    dirs = recolour.camera_directions(np.array(cam.matrix_world), pos, False)
    np.testing.assert_allclose(live.read_colours(obj, evaluated=True), model.evaluate(dirs),
                               rtol=1e-4, atol=1e-4)
    # the live preview is back
    assert live.watcher_running() and live.is_live(obj) and live.model_name(obj) == "sh16"
    d = recolour.normalize([0.3, -0.8, 0.2])
    live.recolour_direction(obj, d)
    np.testing.assert_allclose(live.read_colours(obj), model.evaluate(d), rtol=1e-5, atol=1e-5)
    # the volume sits where this Blender's Cycles shows voxel i at the grid's matrix @ i
    vobj = scene.find_object("volume")
    assert vobj.data.grids.load()
    grid = np.array(vobj.data.grids[0].matrix_object)
    np.testing.assert_allclose(vobj.location, compat.volume_object_offset(grid), atol=1e-7)
    assert vobj["pvrt_half_voxel"] == int(compat.CYCLES_HALF_VOXEL_SHIFT)
    live.stop_watcher()


@pytest.mark.parametrize("line", LINES)
def test_each_lines_layout_written_here_opens_with_native_colours(tmp_path, line):
    path = tmp_path / "old.blend"
    write_file(path)
    _as_saved_by(line, path)
    _check_opened(path)


@pytest.mark.parametrize("line", OLDER)
def test_file_saved_by_an_older_line_opens_with_native_colours(tmp_path, line):
    python = ROOT / f".venv-{line}" / "bin" / "python"
    if not (python.parent.parent / ".installed").is_file():
        pytest.skip(f"no venv of Blender {line} (make venv BLENDER={line}; make test-all makes it)")
    path = tmp_path / f"saved-by-{line}.blend"
    code = WRITER.format(tools=str(ROOT / "tools"), tests=str(ROOT / "tests"), path=str(path))
    proc = subprocess.run([str(python), "-c", code], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0 and path.is_file(), proc.stderr[-3000:]
    written_by = [line.split()[1:] for line in proc.stdout.splitlines()
                  if line.startswith("VERSION ")]
    assert written_by == [line.split(".")], proc.stdout[-2000:]
    _check_opened(path)


def test_volume_offset_is_minus_half_a_voxel_before_5_0_only():
    m = np.eye(4)
    m[:3, :3] = [[0.2, 0.1, 0.0], [0.0, 0.3, 0.0], [0.05, 0.0, 0.5]]  # rows: world axes
    m[:3, 3] = (1.0, 2.0, 3.0)
    got = compat.volume_object_offset(m)
    want = (-0.15, -0.15, -0.275) if compat.VERSION < (5, 0) else (0.0, 0.0, 0.0)
    np.testing.assert_allclose(got, want)
    assert compat.CYCLES_HALF_VOXEL_SHIFT == (HERE == "4.5")


def test_placing_again_keeps_the_users_transform(tmp_path):
    vol = volume.phantom(8)
    vobj = scene.create_volume_object(vol, transfer.preset_for(vol), tmp_path / "v.vdb")
    grid = vol.world_matrix()
    here = np.array(compat.volume_object_offset(grid))
    other = np.array(compat.volume_object_offset(grid, not compat.CYCLES_HALF_VOXEL_SHIFT))
    # as a file of the other kind of line has it, after the user moved the volume by (1, 2, 3)
    vobj.location = tuple(other + (1.0, 2.0, 3.0))
    vobj.scale = (2.0, 2.0, 2.0)
    vobj["pvrt_half_voxel"] = int(not compat.CYCLES_HALF_VOXEL_SHIFT)
    bpy.context.view_layer.update()
    assert scene.replace_volume_objects() == [vobj]
    np.testing.assert_allclose(vobj.location, here + (1.0, 2.0, 3.0), atol=1e-6)
    np.testing.assert_allclose(vobj.scale, (2.0, 2.0, 2.0))
    assert scene.replace_volume_objects() == []          # placed once
