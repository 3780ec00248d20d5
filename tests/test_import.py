import json
import os
import subprocess
import sys
from pathlib import Path

import bpy
import pytest

from pvrt.addon import cli, scene

ROOT = Path(__file__).resolve().parent.parent


def _datablock_counts():
    return (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.volumes),
            len(bpy.data.materials))


def test_import_operator_builds_volume_and_surface():
    result = bpy.ops.pvrt.import_volume(use_phantom=True)
    assert result == {"FINISHED"}
    vol = scene.find_object("volume")
    surf = scene.find_object("surface")
    assert vol.type == "VOLUME" and surf.type == "MESH"
    assert len(surf.data.vertices) == surf["pvrt_vertices"] > 100
    assert vol.data.materials[0].node_tree.nodes.get("Transfer Function") is not None
    vol.data.grids.load()
    assert vol.data.grids[0].name == "density"


def test_import_operator_bad_file_creates_nothing(tmp_path):
    before = _datablock_counts()
    with pytest.raises(RuntimeError, match="missing.nii"):
        bpy.ops.pvrt.import_volume(filepath=str(tmp_path / "missing.nii"))
    assert _datablock_counts() == before
    assert list(tmp_path.iterdir()) == []


def test_import_operator_unreachable_iso_creates_nothing():
    bpy.context.scene.pvrt.use_iso = True
    bpy.context.scene.pvrt.iso = 1e6
    before = _datablock_counts()
    with pytest.raises(RuntimeError, match="outside the volume's range"):
        bpy.ops.pvrt.import_volume(use_phantom=True)
    assert _datablock_counts() == before


def test_import_operator_is_undoable():
    assert "UNDO" in bpy.types.PVRT_OT_import_volume.bl_options


def test_cli_import_writes_a_blend_that_reopens(tmp_path, capsys):
    out = tmp_path / "demo.blend"
    assert cli.main(["import", "phantom:24", "-o", str(out), "--max-vertices", "800"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["vertices"] <= 800 < summary["vertices_full"]
    assert summary["vertices_full_estimated"] is False      # refine 1: the count is marched
    bpy.ops.wm.open_mainfile(filepath=str(out))
    vol = scene.find_object("volume")
    assert vol.data.filepath.startswith("//")
    vol.data.grids.load()
    assert vol.data.grids.is_loaded
    assert len(scene.find_object("surface").data.vertices) == summary["vertices"]


def test_cli_import_refine_gives_a_finer_mesh(tmp_path, capsys):
    counts = []
    for refine in ("1", "2"):
        out = tmp_path / f"r{refine}.blend"
        assert cli.main(["import", "phantom:16", "-o", str(out), "--refine", refine]) == 0
        counts.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["vertices"])
        bpy.ops.wm.open_mainfile(filepath=str(out))
        assert scene.find_object("surface")["pvrt_refine"] == float(refine)
    assert 3.0 < counts[1] / counts[0] < 5.0


def test_cli_bad_input_exits_2_with_one_line(tmp_path):
    out = tmp_path / "x.blend"
    proc = subprocess.run([str(ROOT / "pvrt"), "import", str(tmp_path / "nope.raw"), "-o",
                           str(out)], capture_output=True, text=True,
                          env={**os.environ, "PVRT_PYTHON": sys.executable})
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope.raw" in lines[0]
    assert not out.exists() and not (tmp_path / "x_pvrt").exists()


def test_register_unregister_leaves_nothing_behind():
    import pvrt

    for _ in range(100):
        pvrt.unregister()
        pvrt.register()
    assert hasattr(bpy.types, "PVRT_OT_import_volume")
    assert hasattr(bpy.types.Scene, "pvrt")


def test_blender_command_line_runs_the_same_cli(capsys):
    from pvrt.operators import cli_command

    assert cli_command._handle is not None  # registered as `blender --command pvrt`
    assert cli_command._run(["info", "phantom:16"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["shape"] == [16, 16, 16] and info["modality"] == "density"


def test_import_before_first_save_moves_the_grid_next_to_the_blend(tmp_path):
    assert bpy.ops.pvrt.import_volume(use_phantom=True) == {"FINISHED"}
    vol = scene.find_object("volume")
    assert vol.data.get("pvrt_temporary")
    out = tmp_path / "scan.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(out))
    assert (tmp_path / "scan_pvrt").is_dir() and list((tmp_path / "scan_pvrt").glob("*.vdb"))
    bpy.ops.wm.open_mainfile(filepath=str(out))
    vol = scene.find_object("volume")
    assert vol.data.filepath.startswith("//scan_pvrt/") and "pvrt_temporary" not in vol.data
    vol.data.grids.load()
    assert vol.data.grids.is_loaded


def test_a_new_import_replaces_the_scenes_pvrt_pair(tmp_path):
    from pvrt.addon import live

    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scan.blend"))
    props = bpy.context.scene.pvrt
    props.max_vertices = 3000
    assert bpy.ops.pvrt.import_volume(use_phantom=True) == {"FINISHED"}
    old_surface, old_volume = scene.find_object("surface"), scene.find_object("volume")
    old_vdb = Path(bpy.path.abspath(old_volume.data.filepath))
    old_uid = old_surface.session_uid
    live._models[old_uid] = {"sh9": object()}            # as the live preview would hold it
    props.max_vertices = 1000
    assert bpy.ops.pvrt.import_volume(use_phantom=True) == {"FINISHED"}
    roles = [o.get("pvrt_role") for o in bpy.context.scene.objects]
    assert sorted(roles) == ["surface", "volume"]
    surface, volume = scene.find_object("surface"), scene.find_object("volume")
    assert len(surface.data.vertices) <= 1000 < 3000 and surface.name == scene.SURFACE_NAME
    assert volume.name == scene.VOLUME_NAME
    assert len(bpy.data.meshes) == 1 and len(bpy.data.volumes) == 1
    assert old_uid not in live._models
    # the new grid does not overwrite the file the replaced volume (and its undo) shows
    new_vdb = Path(bpy.path.abspath(volume.data.filepath))
    assert new_vdb != old_vdb and old_vdb.is_file() and new_vdb.is_file()
    assert bpy.ops.pvrt.import_volume(use_phantom=True) == {"FINISHED"}
    third_vdb = Path(bpy.path.abspath(scene.find_object("volume").data.filepath))
    assert third_vdb not in (old_vdb, new_vdb) and new_vdb.is_file()
    # saving drops the grids no volume uses any more
    bpy.ops.wm.save_mainfile()
    assert not old_vdb.exists() and not new_vdb.exists() and third_vdb.is_file()


def test_cli_out_of_memory_exits_2_with_one_line(monkeypatch, capsys):
    def exhausted(args):
        raise MemoryError("Unable to allocate 4.00 GiB for an array with shape\n"
                          "(1024, 1024, 1024)")

    monkeypatch.setattr(cli, "cmd_info", exhausted)
    assert cli.main(["info", "phantom"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pvrt info: out of memory: Unable to allocate 4.00 GiB for an array with "
                   "shape (1024, 1024, 1024)"]


@pytest.mark.parametrize("argv, says", [
    (["bake", "x.blend", "--directions", "0"], "argument --directions: must be at least 1, got 0"),
    (["import", "phantom", "-o", "x.blend", "--max-vertices", "0"],
     "argument --max-vertices: must be at least 3, got 0"),
    (["bake", "x.blend", "--chunk-rays=-4"], "argument --chunk-rays: must be at least 1"),
    (["run", "phantom", "-o", "x.blend", "--budget-minutes=-1"],
     "argument --budget-minutes: must be a number above 0, got -1"),
    (["fit", "x.blend", "--tolerance", "nan"], "argument --tolerance: must be a finite number"),
    (["render", "x.blend", "--camera-direction", "0,0,1", "-o", "x.png", "--samples", "0"],
     "argument --samples: must be at least 1"),
    (["run", "phantom", "-o", "x.blend", "--resolution", "0"], "argument --resolution"),
    (["bake"], "the following arguments are required: blend"),
])
def test_cli_refuses_bad_option_values_in_one_line(argv, says, capsys, tmp_path,
                                                   monkeypatch):
    monkeypatch.chdir(tmp_path)          # what a command let through would write stays here
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and err[0].startswith("pvrt ")


def test_cli_still_takes_the_smallest_values_that_mean_something():
    args = cli.build_parser().parse_args(["import", "phantom", "-o", "x.blend",
                                          "--min-component-voxels", "0"])   # drop nothing
    assert args.min_component_voxels == 0
    args = cli.build_parser().parse_args(["run", "phantom", "-o", "x.blend", "--heldout", "0",
                                          "--views", "0"])
    assert args.heldout == 0 and args.views == 0


def test_cli_takes_vectors_that_start_with_a_minus_sign():
    argv = cli._glue_vector_values(["render", "x.blend", "--camera-direction", "-1,0,0",
                                    "-o", "x.png"])
    args = cli.build_parser().parse_args(argv)
    assert args.camera_direction == "-1,0,0" and args.output == "x.png"
    args = cli.build_parser().parse_args(cli._glue_vector_values(
        ["info", "v.raw", "--spacing", "-.5,1,1", "--shape", "2,2,2"]))
    assert args.spacing == "-.5,1,1"


def test_cli_run_refuses_an_unknown_mode_before_importing(tmp_path, capsys):
    out = tmp_path / "p.blend"
    assert cli.main(["run", "phantom:16", "-o", str(out), "--modes", "sh49,foo"]) == 2
    assert "unknown mode 'foo'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_cli_render_and_report_refuse_what_they_cannot_use(tmp_path, capsys):
    blend = tmp_path / "p.blend"
    assert cli.main(["import", "phantom:16", "-o", str(blend), "--max-vertices", "300"]) == 0
    capsys.readouterr()
    assert cli.main(["render", str(blend), "--camera-direction", "0,0,1", "-o",
                     str(tmp_path / "r.png")]) == 2
    assert "no fitted mode is attached" in capsys.readouterr().err
    bad = tmp_path / "sizes.json"
    bad.write_text('{"rows": "zz"}')
    assert cli.main(["report", str(blend), "-o", str(tmp_path / "rep"), "--scaling",
                     str(bad)]) == 2
    assert "not a bench_sizes.json" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists() and not (tmp_path / "r.png").exists()


def test_cli_import_whose_blend_cannot_be_saved_leaves_no_grid(tmp_path, capsys):
    (tmp_path / "x.blend").mkdir()                  # a folder where the file should go
    assert cli.main(["import", "phantom:16", "-o", str(tmp_path / "x.blend"),
                     "--max-vertices", "300"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "x_pvrt").exists()
