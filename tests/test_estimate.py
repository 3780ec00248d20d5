"""A plan before the work (issue 13): the estimate, the default time budget."""

import json

import numpy as np
import pytest

from pvrt.addon import bake_cache, cli, directions, estimate, modes


def _plan(bake_s, fit_s, report_s, d=4000, v=100_000):
    return {"directions": d, "vertices": v,
            "seconds": {"bake": bake_s, "fit": fit_s, "report": report_s,
                        "total": bake_s + fit_s + report_s}}


def test_budget_keeps_a_run_that_fits():
    got = estimate.plan_budget(_plan(100, 50, 30), 600)
    assert got == {"directions": 4000, "vertices": 100_000, "seconds": 180, "fits": True}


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
    for _, row in modes.fit_all(["sh16", "pca8x4sh49", "interp"], result):
        want = row["bytes_per_vertex_16bit"]
        got = estimate.mode_bytes_per_vertex(row["spec"], d, v)
        assert got == pytest.approx(want, rel=0.02), (row["spec"], got, want)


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


def test_over_budget_stops_with_the_estimate_when_asked_for(tmp_path, capsys):
    out = tmp_path / "p.blend"
    code = cli.main(["run", "phantom:16", "-o", str(out), "--max-vertices", "300",
                     "--directions", "64", "--modes", "sh9", "--resolution", "64",
                     "--views", "1", "--budget-minutes", "0.001"])
    captured = capsys.readouterr()
    assert code == 2
    assert "over the 0.001 min budget" in captured.err and "--no-budget" in captured.err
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
