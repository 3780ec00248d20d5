"""End to end: the main job on a tiny phantom with the real Cycles bake, then resumed."""

import json
import sys

import bpy
import pytest

from pvrt.addon import cli, live, scene


@pytest.mark.slow
# 112 s alone here (two runs, Cycles and EEVEE renders on the CPU): the suite's 300 s bound
# is for a hang, and on two cores shared with other work this test alone comes near it
@pytest.mark.timeout(900)
def test_run_end_to_end_then_resume(tmp_path, capsys):
    out = tmp_path / "job.blend"
    args = ["run", "phantom:16", "-o", str(out), "--max-vertices", "300", "--directions", "64",
            "--heldout", "16", "--modes", "sh9,sh16,sh9+r8,interp", "--resolution", "64",
            "--views", "2"]
    assert cli.main(args) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["bake"]["status"] == "new" and first["bake"]["rays"] > 0
    modes = {m["mode"]: m for m in first["modes"]}
    assert set(modes) == {"cycles", "sh9", "sh16", "sh9+r8", "interp"}
    for name in ("sh9", "sh16", "sh9+r8", "interp"):
        assert modes[name]["psnr_vertex"] > 10 and modes[name]["psnr_image"] > 10
        # two views, their squared errors pooled; the spread beside it
        assert modes[name]["psnr_image_min"] <= modes[name]["psnr_image_max"]
        assert modes[name]["psnr_image_min"] - 3 < modes[name]["psnr_image"] \
            < modes[name]["psnr_image_max"] + 3
        assert modes[name]["recolours_per_s"] > modes["cycles"]["recolours_per_s"]
    # the sparse samples over SH 9 hold detail SH 9 misses; their bytes vary per vertex
    assert modes["sh9+r8"]["psnr_vertex"] > modes["sh9"]["psnr_vertex"]
    report = tmp_path / "job_report" / "index.html"
    assert report.exists() and "Table 1" in report.read_text()
    assert "Bytes per vertex" in report.read_text()
    assert (tmp_path / "job_report" / "bytes_per_vertex.png").exists()
    data = json.loads((tmp_path / "job_report" / "report.json").read_text())
    spread = next(r for r in data["rows"] if r["mode"] == "sh9+r8")["bytes_per_vertex_percentiles"]
    assert spread["p0"] <= spread["p50"] <= spread["p100"]
    assert (tmp_path / "job_report" / "view0_sh9.png").exists()

    # run again: nothing is baked twice; this time the report measures EEVEE beside the modes
    assert cli.main(args + ["--eevee"]) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["reused_import"] is True
    assert second["bake"]["rays_rendered"] == 0
    assert second["bake"]["chunks_reused"] == second["bake"]["chunks"]
    rows = {m["mode"]: m for m in second["modes"]}
    for name in ("eevee", "eevee tuned"):
        # EEVEE's own render of the volume against the same Cycles renders: it shows the
        # volume (an empty image would score a few dB over the Cycles volume's pixels)
        assert rows[name]["bytes_per_vertex"] is None and rows[name]["psnr_vertex"] is None
        assert rows[name]["psnr_image"] > 12 and rows[name]["recolours_per_s"] > 0
        assert rows[name]["psnr_image_min"] <= rows[name]["psnr_image_max"]
    assert modes["sh9"]["psnr_image"] == pytest.approx(rows["sh9"]["psnr_image"], abs=1e-6)

    bpy.ops.wm.open_mainfile(filepath=str(out))
    surface = scene.find_object("surface")
    assert set(live.model_names(surface)) >= {"sh9", "sh16", "sh9+r8", "interp"}
    assert live.is_live(surface)


def test_report_gives_eevee_its_seconds_note_and_a_point_beside_the_modes(tmp_path):
    from pvrt.addon import report

    rows = [{"mode": "cycles", "recolours_per_s": 0.05, "render_s": 20.0, "psnr_image": None},
            {"mode": "eevee tuned", "bytes_per_vertex": None, "recolours_per_s": 0.25,
             "render_s": 4.0, "psnr_vertex": None, "psnr_image": 37.3,
             "note": "EEVEE on this machine's software rasteriser"},
            {"mode": "pca16x32", "bytes_per_vertex": 79.1, "recolours_per_s": 900.0,
             "recolours_per_s_perspective": 120.0, "psnr_vertex": 40.4, "psnr_image": 39.7}]
    page = report.write_report(tmp_path, {"vertices": 1000, "resolution": 256, "rows": rows})
    text = page.read_text()
    for shown in ("render s/frame", "software rasteriser", "perspective recolours/s",
                  "each 256x256 view", "pooled over the views"):
        assert shown in text
    assert "512x512" not in text
    bytes_panel, rate_panel, image_panel = report.speed_error_points(rows)
    assert bytes_panel == [("pca16x32", 79.1, 40.4)]
    assert rate_panel == [("pca16x32", 900.0, 40.4)]
    assert image_panel == [("eevee tuned", 0.25, 37.3), ("pca16x32", 120.0, 39.7)]
    assert (tmp_path / "speed_error.png").stat().st_size > 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_the_command_line_keeps_freed_memory_for_its_next_arrays():
    import resource

    import numpy as np

    def faults_of_a_new_array():
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        big = np.ones(2 ** 23)            # 64 MiB: by default a mapping of its own
        del big
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    if not cli.keep_freed_memory():
        pytest.skip("not glibc")
    faults_of_a_new_array()              # the first is faulted in once
    # by default every such array is faulted in afresh (544 page faults each here, with
    # transparent huge pages); kept, the next ones reuse the memory the last one freed
    assert max(faults_of_a_new_array() for _ in range(3)) < 16
