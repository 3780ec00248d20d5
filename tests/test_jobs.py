"""The sidebar's background jobs: a real worker process baking and fitting a tiny phantom."""

import json
import time

import bpy
import numpy as np
import pytest

from pvrt.addon import bake_cache, cli, live, pipeline, scene, worker
from test_live import _FakeLayout


def _wait(job, timeout=300):
    deadline = time.monotonic() + timeout
    while job.poll():
        assert time.monotonic() < deadline, "worker timed out"
        time.sleep(0.1)


@pytest.fixture
def tiny_blend(tmp_path):
    out = tmp_path / "tiny.blend"
    assert cli.main(["import", "phantom:16", "-o", str(out), "--max-vertices", "300"]) == 0
    return out


def test_worker_bakes_then_fits_and_the_models_attach(tiny_blend):
    bake = worker.BackgroundJob(worker.worker_command(
        ["bake", str(tiny_blend), "--directions", "64", "--samples", "1", "--heldout", "16"]))
    _wait(bake)
    assert bake.error is None, bake.error
    assert bake.result["rays"] > 0 and bake.progress["done"] == bake.progress["total"]
    assert bake.fraction == 1.0 and "rays/s" in bake.describe()
    fit = worker.BackgroundJob(worker.worker_command(
        ["fit", str(tiny_blend), "--no-save", "--sh", "9,16", "--interpolated"]))
    _wait(fit)
    assert fit.error is None, fit.error
    assert [m["spec"] for m in fit.result["modes"]] == ["sh9", "sh16", "interp"]
    bpy.ops.wm.open_mainfile(filepath=str(tiny_blend))
    surface = scene.find_object("surface")
    assert live.model_names(surface) == []  # --no-save left the .blend alone
    baked = np.array(surface.matrix_world)
    np.testing.assert_allclose(bake_cache.surface_matrix(pipeline.bake_dir(tiny_blend)), baked,
                               atol=1e-6)
    surface.rotation_euler.z += 0.7                  # turned after the bake
    bpy.context.view_layer.update()
    rows = pipeline.attach_fitted(surface, tiny_blend)
    np.testing.assert_allclose(live.model_frame(surface), baked[:3, :3], atol=1e-6)
    assert set(live.model_names(surface)) == {"sh9", "sh16", "interp"}
    assert rows[0]["spec"] == live.model_name(surface) == "sh9"


def test_worker_error_is_one_line(tmp_path):
    job = worker.BackgroundJob(worker.worker_command(["bake", str(tmp_path / "none.blend")]))
    _wait(job, 60)
    assert job.result is None and "none.blend" in job.error
    assert job.process.stdout.closed and job.process.stderr.closed


def test_cancel_stops_the_worker(tiny_blend):
    job = worker.BackgroundJob(worker.worker_command(
        ["bake", str(tiny_blend), "--directions", "2000", "--samples", "64"]))
    time.sleep(1.0)
    job.cancel()
    assert job.process.returncode is not None
    assert job.error is not None


def test_sidebar_fit_step_passes_its_modes_to_the_cli():
    from types import SimpleNamespace

    from pvrt.addon import modes
    from pvrt.operators import jobs

    props = SimpleNamespace(modes="sh49,pca16x32,interp", byte_budgets="")
    args = cli.build_parser().parse_args(jobs._fit_args(props, "x.blend"))
    assert args.func is cli.cmd_fit and args.no_save
    assert modes.parse_modes(args.modes) == ["sh49", "pca16x32", "interp"]
    assert args.bytes is None
    # byte budgets, when given, choose the modes instead
    props.byte_budgets = " 300,1200 "
    args = cli.build_parser().parse_args(jobs._fit_args(props, "x.blend"))
    assert args.bytes == "300,1200" and args.modes is None


class _RowLayout(_FakeLayout):
    """Also records whether each property is drawn active (a row of its own per row())."""

    active = True

    def row(self, **kw):
        return _RowLayout(self.log)

    def prop(self, data, name, **kw):
        super().prop(data, name, **kw)
        self.log.append(("active", name, self.active))


def test_sidebar_shows_byte_budgets_and_dims_the_modes_they_replace():
    import types

    from pvrt.operators import jobs

    props = bpy.context.scene.pvrt
    ctx = types.SimpleNamespace(scene=bpy.context.scene)
    for budgets, modes_active in (("", True), ("300,1200", False)):
        props.byte_budgets = budgets
        log = []
        jobs.draw_jobs(_RowLayout(log), ctx)
        assert ("active", "modes", modes_active) in log
        assert ("active", "byte_budgets", True) in log


def test_fit_within_byte_budgets_from_the_command_line(tiny_blend, capsys):
    assert cli.main(["bake", str(tiny_blend), "--directions", "64", "--heldout", "16"]) == 0
    capsys.readouterr()
    assert cli.main(["fit", str(tiny_blend), "--bytes", "120,900", "--no-save"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [b["budget"] for b in out["budgets"]] == [120, 900]
    for b in out["budgets"]:
        assert b["bytes_per_vertex"] <= b["budget"] and np.isfinite(b["psnr_vertex"])
        assert b["mode"] in [m["spec"] for m in out["modes"]]
    assert out["budgets"][1]["psnr_vertex"] >= out["budgets"][0]["psnr_vertex"]
    # ./pvrt report keeps what the budgets chose from
    assert cli.main(["report", str(tiny_blend)]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["modes"]
    chosen = {b["mode"] for b in out["budgets"]}
    assert chosen and all(r.get("budgets") for r in rows if r["spec"] in chosen)
    assert cli.main(["fit", str(tiny_blend), "--bytes", "1", "--no-save"]) == 2
    assert "no mode fits within 1 bytes" in capsys.readouterr().err


def test_the_report_of_a_fit_shows_how_a_variable_modes_bytes_are_spread(tiny_blend, capsys,
                                                                         tmp_path):
    assert cli.main(["bake", str(tiny_blend), "--directions", "64", "--heldout", "16"]) == 0
    assert cli.main(["fit", str(tiny_blend), "--modes", "sh9,sh9+r8", "--no-save"]) == 0
    capsys.readouterr()
    assert cli.main(["report", str(tiny_blend), "-o", str(tmp_path / "rep")]) == 0
    rows = {r["spec"]: r for r in json.loads(capsys.readouterr().out.strip().splitlines()[-1])
            ["modes"]}
    spread = rows["sh9+r8"]["bytes_per_vertex_percentiles"]
    assert spread["p0"] <= spread["p50"] <= spread["p100"]
    assert "bytes_per_vertex_percentiles" not in rows["sh9"]
    assert "Bytes per vertex" in (tmp_path / "rep" / "index.html").read_text()
    assert (tmp_path / "rep" / "bytes_per_vertex.png").exists()


def test_fit_settings_that_would_fail_the_fit_are_refused_before_the_bake(tiny_blend):
    from pvrt.operators import jobs

    bpy.ops.wm.open_mainfile(filepath=str(tiny_blend))
    props = bpy.context.scene.pvrt
    for name, value, says in (("heldout", 0, "Held-out Directions"),
                              ("modes", "sh49,", "unknown mode"),
                              ("byte_budgets", "300,abc", "byte budgets must be numbers")):
        setattr(props, name, value)
        assert says in jobs.fit_settings_error(props, bakes_first=True)
        with pytest.raises(RuntimeError, match=says):
            bpy.ops.pvrt.background_job(what="BAKE_FIT")
        assert not jobs.running()
        props.property_unset(name)
    assert jobs.fit_settings_error(props, bakes_first=True) is None
    props.heldout = 0                 # a fit alone uses the held-out set already baked
    assert jobs.fit_settings_error(props, bakes_first=False) is None


def test_a_remembered_button_option_does_not_leak_into_the_next_press():
    bpy.ops.pvrt.import_volume("EXEC_DEFAULT", use_phantom=True)
    last = bpy.context.window_manager.operator_properties_last("pvrt.import_volume")
    assert last.use_phantom is False        # "Import Scan" then opens the file browser
    rna = bpy.ops.pvrt.background_job.get_rna_type().properties
    assert rna["editable_colours"].is_skip_save and rna["what"].is_skip_save


def test_opening_another_file_stops_the_background_job(tiny_blend):
    from pvrt.operators import jobs

    job = worker.BackgroundJob(worker.worker_command(
        ["bake", str(tiny_blend), "--directions", "2000", "--samples", "64"]))
    jobs._job.update(job=job, steps=[("fit", [])], label="bake")
    bpy.ops.wm.read_homefile(use_empty=True)
    assert not jobs.running() and jobs._job["steps"] == []
    assert job.process.returncode is not None


def _tick_after_finished_step(label: str, reports: list) -> set:
    """One timer tick of the background-job operator whose worker has just finished step
    ``label`` (the operator's own methods on a stand-in: operators cannot be made in tests)."""
    import types

    from pvrt.operators import jobs

    cls = jobs.PVRT_OT_background_job
    op = types.SimpleNamespace(_timer=object(), report=lambda level, msg: reports.append(msg))
    for name in ("_finish", "_step_done", "_next_step"):
        setattr(op, name, getattr(cls, name).__get__(op))
    ctx = types.SimpleNamespace(scene=bpy.context.scene, window_manager=types.SimpleNamespace(
        event_timer_remove=lambda timer: None, windows=[]))
    finished = types.SimpleNamespace(poll=lambda: False, error=None, result={}, fraction=1.0,
                                     describe=lambda: "done")
    jobs._job.update(job=finished, steps=[], label=label)
    result = cls.modal(op, ctx, types.SimpleNamespace(type="TIMER"))
    assert op._timer is None and not jobs.running()
    return result


def test_a_step_that_fails_after_the_worker_ends_the_job_with_its_reason():
    """The fit finished but the surface is gone: the job ends with an error, not a traceback
    from the timer that leaves the sidebar's job running for ever."""
    assert scene.find_object("surface") is None
    reports = []
    assert _tick_after_finished_step("fit", reports) == {"CANCELLED"}
    assert "no longer in the scene" in reports[-1]


def test_the_fitted_modes_a_job_attaches_are_one_undo_step(monkeypatch):
    """Undo after the job takes back the attach only, not also what was done before it."""
    from pvrt.operators import jobs

    bpy.ops.ed.undo_push(message="empty file")
    assert bpy.ops.pvrt.import_volume(use_phantom=True) == {"FINISHED"}
    bpy.ops.ed.undo_push(message="imported")

    def attach(surface, path):                   # what attach_fitted leaves on the surface
        surface["pvrt_live_models"] = {"sh9": ""}
        return [{"spec": "sh9", "psnr": 30.0}]

    monkeypatch.setattr(jobs.pipeline, "attach_fitted", attach)
    assert _tick_after_finished_step("fit", []) == {"FINISHED"}
    assert "sh9" in scene.find_object("surface")["pvrt_live_models"]
    bpy.ops.ed.undo()
    surface = scene.find_object("surface")
    assert surface is not None and "pvrt_live_models" not in surface
    bpy.ops.ed.redo()
    assert "sh9" in scene.find_object("surface")["pvrt_live_models"]
