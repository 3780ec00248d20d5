import re

import numpy as np
import pytest

from pvrt.addon import bake_cache, directions, interp, models, modes, sh


def _synthetic_bake(n_vertices=120, n_dirs=300, n_held=40, order=3, seed=0, rank=None):
    """Radiance of SH ``order`` at random vertices (their coefficients of ``rank`` or full)."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n_vertices, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    shape = (n_vertices, 4, (order + 1) ** 2)
    coeffs = rng.normal(size=shape) * 0.1 if rank is None else (
        rng.normal(size=(n_vertices, rank)) @ rng.normal(size=(rank, shape[1] * shape[2]))
        ).reshape(shape) * 0.1
    coeffs[:, :, 0] += 1.0

    def part(dirs):
        mask = directions.faced_mask(normals, dirs)
        values = np.einsum("vck,dk->vdc", coeffs, sh.sh_basis(dirs, order)).astype(np.float32)
        return mask, values[mask]

    train = directions.fibonacci_sphere(n_dirs)
    held = directions.heldout_directions(n_held)
    mask, packed = part(train)
    hmask, hpacked = part(held)
    return bake_cache.BakeResult(train, mask, packed, 4, 0, "ray",
                                 bake_cache.HeldOut(held, hmask, hpacked, 16))


def test_parse_modes_refuses_unknown_and_non_square():
    assert modes.parse_modes("sh49, pca8x4,interp") == ["sh49", "pca8x4", "interp"]
    with pytest.raises(ValueError, match="unknown mode"):
        modes.parse_modes("wavelet")
    with pytest.raises(ValueError, match="square"):
        modes.parse_modes("sh50")


def test_fit_all_measures_every_mode_and_band_limited_signal_is_recovered():
    bake = _synthetic_bake()
    fitted = modes.fit_all("sh16,sh49,pca4x4,interp", bake)
    rows = {row["spec"]: row for _, row in fitted}
    assert set(rows) == {"sh16", "sh49", "pca4x4", "interp"}
    assert rows["sh16"]["psnr"] > 40  # the signal is exactly order 3
    assert rows["sh16"]["coefficients"] == 4 * 16
    assert rows["sh16"]["bytes_per_vertex"] == 4 * 16 * 4
    assert rows["sh16"]["psnr"] - rows["sh16"]["psnr_16bit"] < 0.1
    for row in rows.values():
        assert np.isfinite(row["alpha_rmse"]) and row["fit_seconds"] >= 0


def test_save_and_load_round_trip(tmp_path):
    bake = _synthetic_bake()
    fitted = modes.fit_all(["sh9", "pca4x2", "pca4x4"], bake)
    modes.save(tmp_path, fitted)
    summary = modes.load_summary(tmp_path)
    assert [m["spec"] for m in summary["modes"]] == ["sh9", "pca4x2", "pca4x4"]
    for model, row in fitted:
        again = modes.load(tmp_path, row["spec"])
        d = np.array([0.0, 0.6, 0.8])
        stored = model.quantized(row["stored_bits"])  # saved in its bits, as the table counts
        assert again.bits == row["stored_bits"]
        np.testing.assert_allclose(again.evaluate(d), stored.evaluate(d), rtol=1e-6, atol=1e-6)
        assert again.bytes_per_vertex() == pytest.approx(row["bytes_per_vertex_stored"])
    with pytest.raises(ValueError, match="no fitted mode"):
        modes.load(tmp_path, "sh400")


def test_a_mode_is_stored_in_8_bits_only_where_they_cost_next_to_nothing(tmp_path):
    # the signal is exactly order 3: SH 16 recovers it, and 8 bits would cost it dearly
    (_, exact), = modes.fit_all(["sh16"], _synthetic_bake())
    assert exact["psnr_16bit"] - exact["psnr_8bit"] > modes.MAX_8BIT_LOSS_DB
    assert exact["stored_bits"] == 16
    assert exact["bytes_per_vertex_stored"] == exact["bytes_per_vertex_16bit"]
    # order 6 fitted at order 3: the fit's error dwarfs 8-bit steps
    fitted = modes.fit_all(["sh16"], _synthetic_bake(order=6))
    (_, row), = fitted
    assert 0 <= row["psnr_16bit"] - row["psnr_8bit"] <= modes.MAX_8BIT_LOSS_DB
    assert row["stored_bits"] == 8 and row["psnr_stored"] == row["psnr_8bit"]
    assert row["bytes_per_vertex_stored"] == row["bytes_per_vertex_8bit"] \
        < 0.6 * row["bytes_per_vertex_16bit"]
    modes.save(tmp_path, fitted)
    with np.load(tmp_path / "sh16.npz") as arrays:
        assert arrays["coeffs"].dtype == np.uint8
    again = modes.load(tmp_path, "sh16")
    assert again.bits == 8 and again.bytes_per_vertex() == pytest.approx(
        row["bytes_per_vertex_stored"])


def test_one_bright_spot_cannot_hide_what_8_bits_cost_every_other_vertex():
    bake = _synthetic_bake(order=4)
    (_, plain), = modes.fit_all(["sh16"], bake)
    assert plain["stored_bits"] == 8 and plain["trimmed_loss_8bit_db"] < modes.MAX_8BIT_LOSS_DB
    packed = bake.packed.copy()
    packed[int(bake.mask[:7].sum()), :3] += 200.0     # vertex 7's first baked direction
    spot = bake_cache.BakeResult(bake.directions, bake.mask, packed, 4, 0, "ray", bake.heldout)
    (_, row), = modes.fit_all(["sh16"], spot)
    # the spot's vertex dominates the pooled error, which hides the loss of 8-bit steps as
    # wide as its coefficients need; the other vertices' pooled error shows it
    assert row["psnr_16bit"] - row["psnr_8bit"] < modes.MAX_8BIT_LOSS_DB
    assert row["trimmed_loss_8bit_db"] > 5 * modes.MAX_8BIT_LOSS_DB
    assert row["stored_bits"] == 16 and row["psnr_stored"] == row["psnr_16bit"]


def test_dim_vertices_do_not_cost_a_mode_its_8_bits():
    bake = _synthetic_bake(order=4)
    packed, dim = bake.packed.copy(), np.arange(120) % 5 < 3        # 60 % of the vertices
    packed[np.repeat(dim, bake.mask.sum(axis=1))] *= 0.02
    held = bake.heldout
    hpacked = held.packed.copy()
    hpacked[np.repeat(dim, held.mask.sum(axis=1))] *= 0.02
    faint = bake_cache.BakeResult(bake.directions, bake.mask, packed, 4, 0, "ray",
                                  bake_cache.HeldOut(held.directions, held.mask, hpacked, 16))
    (_, row), = modes.fit_all(["sh16"], faint)
    # 8-bit steps are far coarser than a dim vertex's own error, but far under the pool's
    assert row["trimmed_loss_8bit_db"] < modes.MAX_8BIT_LOSS_DB and row["stored_bits"] == 8


def test_a_budget_counts_a_mode_in_the_bits_it_is_stored_in():
    bake = _synthetic_bake(n_vertices=200, order=9)      # beyond every order within it
    budget = 250.0           # SH 49 in 8 bits (204 B) fits it, in 16 bits (408 B) not
    _, (chosen,) = modes.fit_within_bytes([budget], bake)
    (_, sh25), = modes.fit_all(["sh25"], bake)            # the largest SH within it at 16 bits
    assert sh25["bytes_per_vertex_16bit"] <= budget < modes.bytes_per_vertex("sh36", 300, 200)
    assert chosen["bytes_per_vertex"] <= budget
    assert chosen["psnr_vertex"] > sh25["psnr_16bit"] + 1
    assert {"spec": "sh49", "stored_bits": 8} in [
        {k: c[k] for k in ("spec", "stored_bits")} for c in chosen["candidates"]]


def test_a_budget_takes_a_16_bit_mode_in_8_bits_where_only_those_fit(tmp_path, monkeypatch):
    bake = _synthetic_bake(n_vertices=200)             # exactly order 3: SH 16 stays 16-bit
    (_, sh16), = modes.fit_all(["sh16"], bake)
    assert sh16["stored_bits"] == 16
    budget = 100.0                   # SH 16 in 8 bits (64 B) is within it, in 16 (128 B) not
    assert sh16["bytes_per_vertex_8bit"] <= budget < sh16["bytes_per_vertex_16bit"]
    fitted, (chosen,) = modes.fit_within_bytes([budget], bake)
    assert (chosen["spec"], chosen["stored_bits"]) == ("sh16", 8)
    assert chosen["psnr_vertex"] == pytest.approx(sh16["psnr_8bit"])
    assert {"spec": "sh16", "stored_bits": 8} in [
        {k: c[k] for k in ("spec", "stored_bits")} for c in chosen["candidates"]]
    (model, row), = fitted
    assert row["bytes_per_vertex_stored"] == chosen["bytes_per_vertex"] <= budget
    modes.save(tmp_path, fitted)                       # and it is saved in those 8 bits
    assert modes.load(tmp_path, "sh16").bits == 8
    # two budgets choosing it in 8 and in 16 bits (it the only candidate) keep it in 8,
    # within both
    monkeypatch.setattr(modes, "candidates_within", lambda *a, **k: ["sh16"])
    fitted, chosen = modes.fit_within_bytes([budget, sh16["bytes_per_vertex_16bit"] + 1], bake)
    assert [c["spec"] for c in chosen] == ["sh16", "sh16"]
    assert [c["stored_bits"] for c in chosen] == [8, 8] and len(fitted) == 1


def test_a_budget_fills_the_bytes_a_clustered_pca_leaves_with_table_bits(tmp_path,
                                                                          monkeypatch):
    bake = _synthetic_bake(n_vertices=400, order=6, rank=3)   # its tables' bits its error
    (_, row), = modes.fit_all(["pca4x2sh49"], bake)
    monkeypatch.setattr(modes, "candidates_within", lambda *a, **k: ["pca4x2sh49"])
    budget = row["bytes_per_vertex_stored"] + 1.0
    fitted, (chosen,) = modes.fit_within_bytes([budget], bake)
    (_, stored), = fitted
    bits = chosen["stored_bits"]
    assert models.SHARED_MEAN_BITS < stored["table_bits"] < models.SHARED_MAX_BITS
    assert row[f"bytes_per_vertex_{bits}bit"] < chosen["bytes_per_vertex"] <= budget
    assert chosen["psnr_vertex"] > row[f"psnr_{bits}bit"] + 1
    assert [c["table_bits"] for c in chosen["candidates"]] == [
        pytest.approx(stored["table_bits"], abs=1e-4)]
    # saved as chosen: its bytes on disk and its error
    modes.save(tmp_path, fitted)
    again = modes.load(tmp_path, "pca4x2sh49")
    assert again.bytes_per_vertex() == pytest.approx(chosen["bytes_per_vertex"])
    held = modes._held(bake)
    assert modes._psnr(again, held, held[0], bake) == pytest.approx(chosen["psnr_vertex"])
    # two budgets choosing it keep its smaller storage, within both
    fitted, chosen = modes.fit_within_bytes([budget, budget + 1.0], bake)
    assert len(fitted) == 1
    assert chosen[0]["bytes_per_vertex"] == chosen[1]["bytes_per_vertex"] <= budget
    # no bytes left: nothing re-coded
    fitted, (chosen,) = modes.fit_within_bytes([row["bytes_per_vertex_6bit"]], bake)
    assert "table_bits" not in fitted[0][1]
    assert chosen["psnr_vertex"] == row["psnr_6bit"]


def test_bake_without_heldout_is_refused():
    bake = _synthetic_bake()
    bake.heldout = None
    with pytest.raises(ValueError, match="held-out"):
        modes.fit_all("sh9", bake)


def test_pca_base_order_in_the_spec_and_shared_fits():
    assert modes.parse_modes("pca8x4sh100") == ["pca8x4sh100"]
    with pytest.raises(ValueError, match="square"):
        modes.parse_modes("pca8x4sh99")
    assert modes.sh_orders_needed(["sh49", "pca8x4sh100", "pca8", "interp"]) == {6, 9, 19}
    # the interpolation's fill follows the bake's directions (order 6 for 100)
    assert modes.sh_orders_needed(["interp"], 100) == {interp.default_fill_order(100)} == {6}
    bake = _synthetic_bake()
    fitted = dict((row["spec"], model) for model, row in
                  modes.fit_all(["pca4x4sh100", "pca6x4sh100", "sh16"], bake))
    assert fitted["pca4x4sh100"].means.shape[2] == 100
    # same base and cluster count: the same k-means clusters
    np.testing.assert_array_equal(fitted["pca4x4sh100"].labels, fitted["pca6x4sh100"].labels)


def test_fit_all_releases_each_base_once_no_later_mode_needs_it():
    bake = _synthetic_bake()

    def held_after_each(specs):
        cache, held = {}, []

        def progress(done, total, row):     # called once a mode is fitted and released
            held.append(sorted(str(k) for k in cache if isinstance(k, (int, tuple))))

        rows = [r for _, r in modes.fit_all(specs, bake, progress=progress, cache=cache)]
        return held, rows

    held, rows = held_after_each(["pca4x4sh16", "sh9", "pca4x4sh25", "sh25"])
    # the PCA bases of orders 3 and 4 are fitted together (smooth), as are the SH modes'
    # orders 2 and 4 (ridge); each goes with the last mode that needs it, the PCA
    # preparation of order 4 with its last PCA
    assert held == [["('smooth', 4)"], ["('smooth', 4)", "4"], ["4"], []]
    alone = modes.fit_all(["pca4x4sh25"], bake)[0][1]
    assert rows[2]["psnr"] == alone["psnr"]
    # an SH-per-channel mode later takes its orders from the data: nothing is released
    held, _ = held_after_each(["sh16", "shc16"])
    assert held[0] == ["3"] and held[1] == []


def test_budget_candidates_are_within_it_and_of_every_family():
    v, d = 20_000, 4000
    for budget in (150, 300, 1200, 40_000):
        specs = modes.candidates_within(budget, d, v)
        assert specs and all(modes.bytes_per_vertex(s, d, v, bits=modes.candidate_bits(s))
                             <= budget for s in specs)
        sh_specs = [s for s in specs if s.startswith("sh")]
        assert 1 <= len(sh_specs) <= 2       # the largest at 8 bits and the largest at 16
        for bits, spec in zip((8, 16), sh_specs + sh_specs[-1:]):
            order = modes.sh.sh_order(int(spec[2:]))
            assert modes.bytes_per_vertex(spec, d, v, bits=bits) <= budget
            assert order == max(modes.BUDGET_SH_ORDERS) or \
                modes.bytes_per_vertex(f"sh{(order + 2) ** 2}", d, v, bits=bits) > budget
        pcas = [s for s in specs if s.startswith("pca") and "+r" not in s]
        assert 1 <= len(pcas) <= len(modes.BUDGET_PCA_BASES) * modes.BUDGET_PCA_PER_BASE
        for s in pcas:                    # as many clusters as the budget holds
            m, q, base = map(int, re.match(r"pca(\d+)x(\d+)sh(\d+)", s).groups())
            assert q >= modes.MIN_BUDGET_CLUSTERS and q * m < v
            assert modes.bytes_per_vertex(f"pca{m}x{q + 1}sh{base}", d, v,
                                          bits=modes.candidate_bits(s)) > budget \
                or (q + 1) * m >= v
        # from SPARSE_MIN_BUDGET one sparse mode, its base within half the budget
        sparse_specs = [s for s in specs if "+r" in s]
        assert len(sparse_specs) == (budget >= modes.SPARSE_MIN_BUDGET)
        for s in sparse_specs:
            base, n = modes.split_sparse(s)
            assert modes.bytes_per_vertex(base, d, v, bits=modes.candidate_bits(base)) \
                <= modes.SPARSE_BASE_SHARE * budget
            assert modes.bytes_per_vertex(f"{base}+r{n + 1}", d, v) > budget   # the most
        assert ("interp" in specs) == (modes.bytes_per_vertex("interp", d, v) <= budget)
    # by base order, the interpolation at its fill's order for the bake's directions
    specs = modes.budget_candidates([1200], 100, 2000)
    orders = [max(modes.sh_orders_needed([s], 100), default=-1) for s in specs]
    assert "interp" in specs and orders == sorted(orders)
    assert modes.candidate_bits("pca48x16") == models.CODED_BITS < 8
    assert modes.candidates_within(5, d, v) == []
    # PCA over SH 1,600 where 70k vertices amortise its tables, and only where the
    # directions determine it (a vertex faces about half of them)
    assert any(s.endswith("sh1600") for s in modes.candidates_within(1200, 4000, 70_000))
    assert not any(s.endswith("sh1600") for s in modes.candidates_within(1200, 3000, 70_000))


def test_fit_within_bytes_chooses_the_most_accurate_mode_within_each_budget():
    bake = _synthetic_bake(n_vertices=200)
    fitted, chosen = modes.fit_within_bytes([1, 60, 300, 4000], bake)
    assert chosen[0]["spec"] is None and chosen[0]["candidates"] == []
    for c in chosen[1:]:
        assert c["bytes_per_vertex"] <= c["budget"]
        assert all(t["bytes_per_vertex"] <= c["budget"] for t in c["candidates"])
        assert c["psnr_vertex"] == max(t["psnr_vertex"] for t in c["candidates"])
    # a larger budget sees every smaller one's candidates: never worse
    psnrs = [c["psnr_vertex"] for c in chosen[1:]]
    assert psnrs == sorted(psnrs)
    # the signal is order 3: at 300 bytes an SH fit of order 3 or more is within reach and
    # recovers it to 16-bit storage's floor; at 60 bytes (SH 4) it cannot
    assert chosen[2]["spec"].startswith("sh") and chosen[2]["psnr_vertex"] > 45
    assert chosen[1]["psnr_vertex"] < 30
    assert [r["spec"] for _, r in fitted] == list(dict.fromkeys(c["spec"] for c in chosen[1:]))


def test_auto_picks_the_fewest_bytes_of_any_family_meeting_the_tolerance():
    bake = _synthetic_bake(n_vertices=200)
    (model, row), = modes.fit_all(["auto"], bake, tolerance_db=40.0)
    assert row["spec"] == "auto" and row["psnr_16bit"] >= 40.0
    # the signal is order 3: SH 16 meets 40 dB, so auto stores no more than it does
    (_, sh16), = modes.fit_all(["sh16"], bake)
    assert sh16["psnr_16bit"] >= 40.0
    assert row["bytes_per_vertex_16bit"] <= sh16["bytes_per_vertex_16bit"] + 1e-9
    assert any(w.startswith(f"auto: {model.name}") and "fewest bytes" in w
               for w in row["warnings"])
    # a tolerance nothing meets: the most accurate mode tried, and it says so
    (_, row), = modes.fit_all(["auto"], bake, tolerance_db=500.0)
    assert any("none met 500 dB" in w for w in row["warnings"])


def test_pca_em_rounds_only_where_the_directions_determine_the_order():
    """Too few directions for the order (40 directions, SH 400): repeated EM rounds would
    amplify the completion's null space, so the fit keeps one round and stays near the
    fit without rounds; with enough directions all the rounds run and fit closer."""
    few = _synthetic_bake(n_vertices=60, n_dirs=40, n_held=8)
    assert modes.pca_em_rounds(19, few) == 1
    many = _synthetic_bake(n_vertices=60, n_dirs=300, n_held=8)
    assert modes.pca_em_rounds(3, many) == modes.PCA_EM_ROUNDS > 1
    (_, row), = modes.fit_all(["pca4x2sh400"], few)
    saved = modes.PCA_EM_ROUNDS
    try:
        modes.PCA_EM_ROUNDS = 0
        (_, none), = modes.fit_all(["pca4x2sh400"], few)
    finally:
        modes.PCA_EM_ROUNDS = saved
    assert np.isfinite(row["psnr"]) and row["psnr"] > none["psnr"] - 0.5
