"""A plan before the work (issue 13): the estimate, the default time budget."""

import json
import re

import numpy as np
import pytest

from pvrt.addon import bake_cache, cli, directions, estimate, modes


def _plan(bake_s, fit_s, report_s, d=4000, v=100_000):
    return {"directions": d, "vertices": v,
            "seconds": {"bake": bake_s, "fit": fit_s, "report": report_s,
                        "total": bake_s + fit_s + report_s}}


def test_budget_keeps_a_run_that_fits():
    got = estimate.plan_budget(_plan(100, 50, 30), 600)
    assert got == {"directions": 4000, "vertices": 100_000, "resolution": None, "views": None,
                   "seconds": 180, "phase_seconds": {"bake": 100, "fit": 50, "report": 30},
                   "peak_rss_gb": None, "fits": True}


def test_budget_cuts_directions_first_then_vertices():
    # bake + fit 1,800 s, report 60 s; 900 s leaves 840 s: 7/15 of vertices x directions
    got = estimate.plan_budget(_plan(1500, 300, 60), 900)
    assert got["vertices"] == 100_000 and got["directions"] == int(4000 * 840 / 1800)
    assert got["seconds"] == pytest.approx(900, abs=1) and got["fits"]
    # a tenth of the directions is under the floor: directions stop there, vertices go
    got = estimate.plan_budget(_plan(15000, 3000, 60), 900)
    assert got["directions"] == estimate.MIN_DIRECTIONS
    assert got["vertices"] == int(840 / 18000 * 4000 * 100_000 / estimate.MIN_DIRECTIONS)
    assert got["seconds"] <= 900 and got["fits"]
    # the report alone is over the budget: the smallest run, said not to fit
    got = estimate.plan_budget(_plan(1500, 300, 2000), 900)
    assert got["directions"] == estimate.MIN_DIRECTIONS
    assert got["vertices"] == estimate.MIN_VERTICES and not got["fits"]


def test_budget_counts_the_held_out_bake_as_independent_of_the_directions():
    # 60 s set-up, main bake 1,000 s, fit 200 s (both scale with vertices x directions) and a
    # held-out part of 600 s, as many directions however many are baked; report 60 s
    plan = _plan(1660, 200, 60)
    plan["bake_parts"] = {"setup": 60, "main": 1000, "heldout": 600}
    got = estimate.plan_budget(plan, 900)
    # 780 s of room: the held-out part takes 600 of it, 180 of the 1,200 s are left
    assert got["directions"] == int(4000 * 180 / 1200) and got["vertices"] == 100_000
    assert got["seconds"] == pytest.approx(900, abs=1) and got["fits"]
    # a larger held-out part: directions at their floor, then the vertices, each at what
    # it costs in all (main and fit at 500 directions, held-out)
    plan["bake_parts"]["heldout"] = 700
    got = estimate.plan_budget(plan, 900)
    assert got["directions"] == estimate.MIN_DIRECTIONS
    per_vertex = (1200 * estimate.MIN_DIRECTIONS / 4000 + 700) / 100_000
    assert got["vertices"] == int(780 / per_vertex)
    assert got["seconds"] <= 900 and got["fits"]


def _costed(bake_s, fit_s, *, views=8, resolution=512, modes=7, memory=None):
    """A plan whose report is 8 views of one 60 s volume render and 7 mesh renders of 5 s at
    512^2 (all linear in pixels, no fixed part)."""
    plan = _plan(bake_s, fit_s, 0.0)
    plan["report_cost"] = {"views": views, "resolution": resolution, "modes": modes,
                           "volume_s": [0.0, 60.0 / 512 ** 2], "mesh_s": [0.0, 5.0 / 512 ** 2]}
    plan["seconds"]["report"] = estimate.report_seconds(plan, resolution, views)
    plan["seconds"]["total"] += plan["seconds"]["report"]
    if memory:
        plan["memory"] = memory
    return plan


def test_budget_cuts_the_report_before_the_surface():
    plan = _costed(300, 60)          # report 8 x 95 s = 760 s, most of the 1,120 s
    assert plan["seconds"]["report"] == pytest.approx(760)
    got = estimate.plan_budget(plan, 900)
    # a third of the budget (300 s) for the report: 8 views at the largest multiple of 16
    side = int(np.sqrt(300 / 8 / 95 * 512 ** 2) // 16 * 16)
    assert got["views"] == 8 and got["resolution"] == side
    report = estimate.report_seconds(plan, side, 8)
    assert report <= 300
    # the rest is enough for the whole surface at every direction
    assert got["vertices"] == 100_000 and got["directions"] == 4000
    assert got["seconds"] == pytest.approx(report + 360, abs=0.1) and got["fits"]
    # a budget too small for 8 views at the smallest resolution: fewer views
    got = estimate.plan_budget(plan, 180)
    assert got["resolution"] == estimate.MIN_RESOLUTION
    per_view = estimate.report_seconds(plan, estimate.MIN_RESOLUTION, 1)
    assert got["views"] == max(estimate.MIN_VIEWS, int(60 // per_view)) < 8


def test_memory_budget_cuts_vertices_even_within_the_time():
    # 1 GB fixed, 100 kB a vertex: 8 GB holds 73,400 of the 100,000 vertices
    memory = {"fixed_bytes": 2 ** 30, "per_vertex_bytes": 1e5}
    plan = _costed(30, 10, memory=memory)
    got = estimate.plan_budget(plan, 3600, memory_gb=8)
    assert got["vertices"] == int(7 * 2 ** 30 // 1e5) < 100_000
    assert got["directions"] == 4000 and got["resolution"] == 512 and got["fits"]
    assert 7.99 < got["peak_rss_gb"] <= 8
    assert estimate.plan_budget(plan, 3600)["vertices"] == 100_000    # no memory budget
    assert estimate.memory_vertices(plan, 0.5) == 0       # not even the fixed part fits
    # the process has reached 9 GB already (its import, the probe's renders): never below it
    plan["memory"]["reached_bytes"] = 9 * 2 ** 30
    assert estimate.plan_budget(plan, 3600, memory_gb=8)["peak_rss_gb"] == 9


def test_mode_bytes_match_the_fitted_models():
    rng = np.random.default_rng(0)
    v, d = 400, 120
    dirs = directions.fibonacci_sphere(d)
    mask = np.ones((v, d), bool)
    held = directions.heldout_directions(8)
    result = bake_cache.BakeResult(
        dirs, mask, rng.uniform(0, 1, (v * d, 4)).astype(np.float32), 1, 0, "ray",
        bake_cache.HeldOut(held, np.ones((v, 8), bool),
                           rng.uniform(0, 1, (v * 8, 4)).astype(np.float32), 4))
    for _, row in modes.fit_all(["sh16", "pca8x4sh49", "interp", "sh9+r10"], result):
        for bits in (16, 8):
            want = row[f"bytes_per_vertex_{bits}bit"]
            got = modes.bytes_per_vertex(row["spec"], d, v, bits=bits)
            assert got == pytest.approx(want, rel=0.02), (row["spec"], bits, got, want)


def test_estimate_prints_the_plan_and_bakes_nothing(tmp_path, capsys):
    out = tmp_path / "p.blend"
    assert cli.main(["run", "phantom:16", "-o", str(out), "--max-vertices", "400",
                     "--directions", "200", "--modes", "sh9,interp", "--resolution", "64",
                     "--views", "2", "--estimate"]) == 0
    plan = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["estimate"]
    assert 0 < plan["vertices"] <= 400 and plan["directions"] == 200
    assert plan["rays"]["main"] > 0 and plan["rays"]["heldout"] > 0
    sec = plan["seconds"]
    assert all(sec[k] > 0 for k in ("bake", "fit", "report"))
    assert sec["total"] == pytest.approx(sec["bake"] + sec["fit"] + sec["report"], abs=0.3)
    assert [m["mode"] for m in plan["modes"]] == ["sh9", "interp"]
    assert plan["peak_rss_gb"] > 0 and plan["disk_gb"]["bake_cache"] > 0
    assert plan["probe"]["ray_samples_per_s"] > 1000
    assert not (tmp_path / "p_pvrt" / "bake").exists()
    # the same for the saved .blend, as the sidebar's Estimate runs it (no report views)
    assert cli.main(["estimate", str(out), "--directions", "200", "--modes", "sh9"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["estimate"]
    assert again["seconds"]["report"] == 0 and again["rays"] == plan["rays"]
    from pvrt.operators.jobs import estimate_status

    line = estimate_status(again)
    assert line.startswith("Estimate: ") and f"{again['rays']['total']:,} rays" in line
    assert again["budget_candidates"] == [] and "candidates" not in line
    # byte budgets: the fit of every candidate ./pvrt fit --bytes tries, one row a budget
    # (200 directions support no clustered PCA base: SH and SH per channel; the clustered
    # PCAs' clusters on a probe: test_probe_fits_each_cluster_of_the_runs_size)
    assert cli.main(["estimate", str(out), "--directions", "200", "--bytes", "5,1200"]) == 0
    budgets = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["estimate"]
    fitted = budgets["budget_candidates"]
    assert any(s.startswith("shc") for s in fitted)
    # the same as the run's (SH per channel aside: its orders come from the bake's channels)
    assert [s for s in fitted if not s.startswith("shc")] == modes.budget_candidates(
        [5, 1200], 200, plan["vertices"])
    # nothing fits 5 B a vertex: said, and counted neither on disk nor in the report
    assert [(m["mode"], m["bytes_per_vertex"]) for m in budgets["modes"]] == [
        (None, 0), ("<= 1200 B", 1200)]
    assert budgets["disk_gb"]["fit"] == pytest.approx(1200 * plan["vertices"] / 2 ** 30,
                                                      abs=1e-3)
    line = estimate_status(budgets)
    assert "candidates for the byte budgets" in line and "nothing fits 5 B" in line
    assert cli.main(["estimate", str(out), "--heldout", "0", "--modes", "sh9"]) == cli.EXIT_BAD_INPUT
    assert "held-out directions" in capsys.readouterr().err


def test_probe_fits_each_cluster_of_the_runs_size():
    assert estimate.probe_spec("pca48x16", 1500, 16000) == "pca48x2"
    assert estimate.probe_spec("pca256x26sh1600", 500, 16650) == "pca256x1sh1600"
    assert estimate.probe_spec("pca8", 8000, 16000) == "pca8x8"           # 16 clusters
    assert estimate.probe_spec("pca48x16+r400", 4000, 16000) == "pca48x4+r400"
    assert estimate.probe_spec("pca48x16", 400, 400) == "pca48x16"        # the whole mesh
    assert estimate.probe_spec("sh400", 1500, 16000) == "sh400"
    assert estimate.probe_spec("interp", 1500, 16000) == "interp"
    # rounding up never leaves a cluster with fewer vertices than weights (320.2 a cluster
    # in the run; 5 clusters of 1,500 would hold 300)
    assert estimate.probe_spec("pca320x52sh400", 1500, 16650) == "pca320x4sh400"
    for spec in modes.budget_candidates([300, 1200], 4000, 16650):
        if spec.startswith("pca"):
            for probe in (500, 1500):
                weights, clusters = map(int, re.match(
                    r"pca(\d+)x(\d+)", estimate.probe_spec(spec, probe, 16650)).groups())
                assert clusters == 1 or probe / clusters > weights, (spec, probe)


def test_sidebar_estimate_asks_for_what_its_fit_will_run():
    from types import SimpleNamespace

    from pvrt.operators.jobs import _estimate_args, _fit_args

    props = SimpleNamespace(directions=500, samples=1, heldout=16, modes="sh49,pca8x4",
                            byte_budgets=" 300,1200 ", editable_colours=False)
    for args in (_estimate_args(props, "x.blend"), _fit_args(props, "x.blend")):
        assert args[args.index("--bytes") + 1] == "300,1200" and "--modes" not in args
    props.byte_budgets = ""
    for args in (_estimate_args(props, "x.blend"), _fit_args(props, "x.blend")):
        assert args[args.index("--modes") + 1] == "sh49,pca8x4" and "--bytes" not in args


def test_over_budget_stops_with_the_estimate_when_asked_for(tmp_path, capsys):
    out = tmp_path / "p.blend"
    code = cli.main(["run", "phantom:16", "-o", str(out), "--max-vertices", "300",
                     "--directions", "64", "--modes", "sh9", "--resolution", "64",
                     "--views", "1", "--budget-minutes", "0.001"])
    captured = capsys.readouterr()
    assert code == 2
    assert "over the 0.001 min, 8 GB budget" in captured.err and "--no-budget" in captured.err
    assert "estimate" in json.loads(captured.out.strip().splitlines()[-1])
    assert not (tmp_path / "p_pvrt" / "bake").exists()


@pytest.mark.slow
def test_default_run_is_cut_to_the_budget_and_says_so(tmp_path, capsys):
    out = tmp_path / "p.blend"
    assert cli.main(["run", "phantom:16", "-o", str(out), "--modes", "sh9", "--heldout", "8",
                     "--resolution", "64", "--views", "1", "--budget-minutes", "0.001"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out.strip().splitlines()[-1])
    budget = result["budget"]
    assert budget["cut"] and budget["directions"] == estimate.MIN_DIRECTIONS
    assert result["bake"]["directions"] == estimate.MIN_DIRECTIONS
    assert budget["full"]["directions"] == 1000
    assert "the full run would be" in captured.err and "instead" in captured.err
    # the report asked for is already below the smallest a budget cuts to: kept
    assert (budget["resolution"], budget["views"]) == (64, 1)
    assert "report 1 views at 64^2" in captured.err


def test_time_already_spent_counts_against_the_budget():
    from pvrt.addon import main_job

    plan = _costed(300, 60)                   # 1,120 s in all
    plan.update(rays={"total": 1}, peak_rss_gb=1.0)
    assert not main_job._apply_budget(plan, 20, False, None)["cut"]
    late = main_job._apply_budget(plan, 20, False, None, spent_s=300)
    assert late["cut"] and late["estimate_s"] <= 900
    # a cut surface is imported again: that time is taken out of the bake's share too
    big = _costed(6000, 1200)
    big.update(rays={"total": 1}, peak_rss_gb=1.0)
    cut = main_job._apply_budget(big, 20, False, None, spent_s=300)
    again = main_job._apply_budget(big, 20, False, None, spent_s=300, reimport_s=100)
    assert cut["directions"] == again["directions"] == estimate.MIN_DIRECTIONS
    assert again["vertices"] < cut["vertices"]
    planned = estimate.plan_budget(big, 1200 - 300 - 100)
    assert (again["vertices"], again["resolution"]) == (planned["vertices"], planned["resolution"])
