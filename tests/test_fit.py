import logging

import numpy as np
import pytest

from pvrt.addon import directions, fit, metrics, models, modes, sh

DIRS = directions.fibonacci_sphere(600)
UPPER = DIRS[:, 2] > 0


def band_limited(n_vertices, L, channels=4, seed=0):
    """Random coefficients (V, C, K) with a decaying spectrum, and their samples (V, D, C)."""
    rng = np.random.default_rng(seed)
    decay = 1.0 / (1.0 + sh.sh_degrees(L))
    coeffs = rng.normal(size=(n_vertices, channels, (L + 1) ** 2)) * decay
    return coeffs, np.einsum("vck,dk->vdc", coeffs, sh.sh_basis(DIRS, L))


def lobes(n_vertices, sharpness=8.0, seed=0, dirs=DIRS):
    """Smooth positive radiance: a few Gaussian lobes per vertex, RGB + alpha 1, (V, D, 4)."""
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(n_vertices, 4, 3))
    c /= np.linalg.norm(c, axis=2, keepdims=True)
    rgb = np.exp(sharpness * (np.einsum("vjx,dx->vdj", c, dirs) - 1))[..., :3]
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=2)


def full_mask(n_vertices):
    return np.ones((n_vertices, len(DIRS)), dtype=bool)


def test_band_limited_signal_recovers_its_coefficients():
    coeffs, values = band_limited(5, 4)
    model = fit.fit_sh(values, full_mask(5), DIRS, 4, ridge=1e-12)
    np.testing.assert_allclose(model.coeffs, coeffs, atol=1e-5)
    assert model.name == "sh25" and model.warnings == []


def test_masked_out_entries_do_not_count():
    coeffs, values = band_limited(6, 3, seed=1)
    mask = np.random.default_rng(2).random((6, len(DIRS))) < 0.7
    garbage = values.copy()
    garbage[~mask] = np.nan
    garbage[~mask & (np.arange(len(DIRS)) % 2 == 0)] = 1e9
    model = fit.fit_sh(garbage, mask, DIRS, 3, ridge=1e-12)
    np.testing.assert_allclose(model.coeffs, coeffs, atol=1e-5)


def test_hemisphere_only_fit_stays_bounded_in_the_unseen_hemisphere():
    values = lobes(30)
    mask = np.broadcast_to(UPPER, (30, len(DIRS)))
    peak = np.abs(values[:, UPPER]).max()
    for L in (6, 9, 14):
        pred = fit.fit_sh(values, mask, DIRS, L).evaluate_set(DIRS)
        assert np.abs(pred[:, DIRS[:, 2] < -0.2]).max() < 1.5 * peak
        assert metrics.psnr(pred, values, mask) > 28


def test_single_bright_spike_direction():
    values = np.zeros((2, len(DIRS), 4))
    spike = 123
    values[0, spike] = [1000.0, 500.0, 0.0, 1.0]
    model = fit.fit_sh(values, full_mask(2), DIRS, 8)
    pred = model.evaluate_set(DIRS)
    assert np.all(np.isfinite(pred))
    assert np.argmax(pred[0, :, 0]) == spike
    assert np.abs(pred[0]).max() <= 1000.0
    np.testing.assert_allclose(pred[0, :, 1], pred[0, :, 0] / 2, rtol=1e-5, atol=1e-3)
    assert not pred[1].any()


def test_zero_radiance_vertex_has_zero_coefficients():
    values = lobes(3)
    values[1] = 0.0
    model = fit.fit_sh(values, full_mask(3), DIRS, 6)
    assert not model.coeffs[1].any()
    assert not model.evaluate(DIRS[7])[1].any()
    assert model.coeffs[0].any()


def test_alpha_identically_one():
    values = lobes(4)
    pred_full = fit.fit_sh(values, full_mask(4), DIRS, 6).evaluate_set(DIRS)
    np.testing.assert_allclose(pred_full[..., 3], 1.0, atol=2e-3)
    hemi = np.broadcast_to(UPPER, (4, len(DIRS)))
    pred = fit.fit_sh(values, hemi, DIRS, 6).evaluate_set(DIRS)
    assert metrics.alpha_rmse(pred, values, hemi) < 0.02


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_baked_chunk_is_refused(bad):
    values = lobes(5)
    values[3, 100:140, :] = bad
    with pytest.raises(ValueError, match=r"NaN or infinite.*vertex 3, direction 100"):
        fit.fit_sh(values, full_mask(5), DIRS, 4)


def test_missing_chunk_masked_out_is_fitted():
    values = lobes(5)
    mask = full_mask(5)
    values[3, 100:140, :] = np.nan
    mask[3, 100:140] = False
    model = fit.fit_sh(values, mask, DIRS, 4)
    assert np.all(np.isfinite(model.coeffs))


def test_float32_and_float64_inputs_agree():
    values = lobes(8)
    mask = np.broadcast_to(UPPER, (8, len(DIRS)))
    c64 = fit.fit_sh(values, mask, DIRS, 9).coeffs
    c32 = fit.fit_sh(values.astype(np.float32), mask, DIRS, 9).coeffs
    assert c32.dtype == c64.dtype == np.float32
    np.testing.assert_allclose(c32, c64, rtol=1e-4, atol=1e-5 * np.abs(c64).max())


def test_order_beyond_the_directions_is_regularised_and_said(caplog):
    few = directions.fibonacci_sphere(30)
    values = lobes(3)[:, ::20][:, :30]
    with caplog.at_level(logging.WARNING, logger=fit.log.name):
        model = fit.fit_sh(values, np.ones((3, 30), bool), few, 6)
    assert len(model.warnings) == 1 and "L=6" in model.warnings[0]
    assert "as few as 30 directions" in model.warnings[0]
    assert model.warnings[0] in caplog.text
    pred = model.evaluate_set(directions.heldout_directions(500))
    assert np.abs(pred).max() < 2 * np.abs(values).max()
    _, lam = fit.ridge_projector(sh.sh_basis(few, 6), np.ones(30, bool), 0.0)
    assert lam == fit.UNDERDETERMINED_RIDGE


def test_vertex_seen_from_only_a_few_directions():
    values = lobes(4)
    mask = np.broadcast_to(UPPER, (4, len(DIRS))).copy()
    mask[2] = False
    seen = np.flatnonzero(UPPER)[::60][:5]
    mask[2, seen] = True
    model = fit.fit_sh(values, mask, DIRS, 4)
    assert any("as few as 5 directions" in w for w in model.warnings)
    pred = model.evaluate_set(DIRS)[2]
    assert np.abs(pred[seen] - values[2, seen]).max() < 0.3 * np.abs(values[2, seen]).max()
    assert np.abs(pred).max() < 1.5 * np.abs(values[2, seen]).max()
    alone = fit.fit_sh(values[[0, 1, 3]], mask[[0, 1, 3]], DIRS, 4)
    np.testing.assert_allclose(model.coeffs[[0, 1, 3]], alone.coeffs, rtol=1e-6)


def test_vertex_with_no_baked_direction_is_said():
    mask = full_mask(3)
    mask[1] = False
    model = fit.fit_sh(lobes(3), mask, DIRS, 3)
    assert not model.coeffs[1].any()
    assert any("1 vertices have no baked direction" in w for w in model.warnings)


def test_mask_groups_share_rows():
    rng = np.random.default_rng(3)
    patterns = rng.random((5, 150)) < 0.5
    patterns[1] = patterns[0]
    patterns[1, -1] = ~patterns[0, -1]
    patterns[2] = patterns[0]
    patterns[2, 70] = ~patterns[0, 70]
    mask = patterns[rng.integers(0, 5, size=300)]
    rows, inverse = fit.mask_groups(mask)
    assert len(rows) == 5 and inverse.dtype == np.int64
    np.testing.assert_array_equal(rows[inverse], mask)


def test_lanczos_window_scales_each_band():
    values = lobes(2)
    plain = fit.fit_sh(values, full_mask(2), DIRS, 5).coeffs
    windowed = fit.fit_sh(values, full_mask(2), DIRS, 5, window="lanczos").coeffs
    sigma = fit.lanczos_sigma(5)
    assert sigma[0] == 1.0 and np.all(np.diff(sigma) <= 0) and sigma[-1] > 0
    np.testing.assert_allclose(windowed, plain * sigma, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="window"):
        fit.fit_sh(values, full_mask(2), DIRS, 5, window="hann")
    with pytest.raises(ValueError, match="ridge"):
        fit.fit_sh(values, full_mask(2), DIRS, 5, ridge=0.0)


def test_evaluate_single_and_per_vertex_match_direct_sum():
    rng = np.random.default_rng(4)
    coeffs = rng.normal(size=(7, 3, 16)).astype(np.float32)
    model = models.SHModel(coeffs)
    d = directions.heldout_directions(7)
    direct = np.einsum("vck,vk->vc", coeffs.astype(np.float64), sh.sh_basis(d, 3))
    per_vertex = model.evaluate(d)
    assert per_vertex.dtype == np.float32 and per_vertex.shape == (7, 3)
    np.testing.assert_allclose(per_vertex, direct, rtol=1e-5, atol=1e-5)
    for v in (0, 4):
        np.testing.assert_allclose(model.evaluate(d[v])[v], direct[v], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(model.evaluate_set(d)[:, 2], model.evaluate(d[2]), rtol=1e-6)
    with pytest.raises(ValueError):
        model.evaluate(d[:3])


def test_to_arrays_round_trip_through_npz(tmp_path):
    model = fit.fit_sh(lobes(3), full_mask(3), DIRS, 4)
    np.savez(tmp_path / "m.npz", **model.to_arrays())
    back = modes.load_model(np.load(tmp_path / "m.npz"))
    assert isinstance(back, models.SHModel) and back.name == "sh25"
    np.testing.assert_array_equal(back.coeffs, model.coeffs)


def test_16_bit_quantisation_loses_under_a_tenth_of_a_db():
    values = lobes(40, sharpness=4.0)
    model = fit.fit_sh(values, full_mask(40), DIRS, 6)
    held = directions.heldout_directions(200)
    exact = metrics.psnr(model.evaluate_set(DIRS), values)
    q16 = model.quantized(16)
    q8 = model.quantized(8)
    assert exact - metrics.psnr(q16.evaluate_set(DIRS), values) < 0.1
    assert metrics.psnr(q8.evaluate_set(held), model.evaluate_set(held)) < \
        metrics.psnr(q16.evaluate_set(held), model.evaluate_set(held)) - 20
    assert model.bytes_per_vertex() == 49 * 4 * 4
    assert q16.bytes_per_vertex() == pytest.approx(49 * 4 * 2 + 49 * 4 * 8 / 40)
    assert model.bytes_per_vertex(np.float16) == 49 * 4 * 2


def test_quantized_model_saves_its_integers(tmp_path):
    model = fit.fit_sh(lobes(30), full_mask(30), DIRS, 6)
    q8 = model.quantized(8)
    np.savez(tmp_path / "f.npz", **model.to_arrays())
    np.savez(tmp_path / "q.npz", **q8.to_arrays())
    saved = np.load(tmp_path / "q.npz")
    assert saved["coeffs"].dtype == np.uint8 and saved["coeffs_scale"].shape == (4, 49)
    assert (tmp_path / "q.npz").stat().st_size < 0.4 * (tmp_path / "f.npz").stat().st_size
    back = modes.load_model(saved)
    assert back.bits == 8 and back.bytes_per_vertex() == q8.bytes_per_vertex()
    np.testing.assert_array_equal(back.evaluate(DIRS[9]), q8.evaluate(DIRS[9]))
    np.testing.assert_allclose(back.quantized(8).coeffs, q8.coeffs, atol=1e-6)


def test_quantize_inverse_is_within_half_a_step():
    a = np.random.default_rng(5).normal(size=(100, 6)) * [1, 10, 100, 0, 1e-3, 5]
    q, scale, offset = models.quantize(a, 8)
    assert q.dtype == np.uint8 and scale.shape == (6,)
    err = np.abs(models.dequantize(q, scale, offset) - a)
    assert np.all(err <= 0.5 * scale * (1 + 1e-5) + 1e-6 * np.abs(a))
    with pytest.raises(ValueError):
        models.quantize(a, 12)


def test_quantize_in_blocks_matches_one_pass(monkeypatch):
    a = np.random.default_rng(6).normal(size=(37, 5, 4)).astype(np.float32)
    for bits in (16, 8):
        monkeypatch.setattr(models, "BLOCK_VALUES", 1 << 24)  # one block
        whole = models.quantize(a, bits)
        for block_values in (7, 45):  # 1 row (20 values) per block; 2 rows, 1 left over
            monkeypatch.setattr(models, "BLOCK_VALUES", block_values)
            blocks = models.quantize(a, bits)
            for x, y in zip(whole, blocks):
                np.testing.assert_array_equal(x, y)
            np.testing.assert_array_equal(models.dequantize(*blocks),
                                          whole[0].astype(np.float32) * whole[1] + whole[2])


def test_auto_order_picks_the_fewest_coefficients_that_meet_the_tolerance():
    coeffs, values = band_limited(6, 3, seed=6)
    held = directions.heldout_directions(150)
    held_values = np.einsum("vck,dk->vdc", coeffs, sh.sh_basis(held, 3))
    mask, held_mask = full_mask(6), np.ones((6, 150), bool)
    model, table = fit.auto_order(values, mask, DIRS, held_values, held_mask, held, 45.0)
    assert model.name == "sh16" and [k for k, _ in table] == [9, 16]
    assert table[0][1] < 45.0 <= table[1][1]
    model, table = fit.auto_order(values, mask, DIRS, held_values, held_mask, held, 1e3,
                                  orders=(4, 9))
    assert model.name == "sh9" and "no SH order met" in model.warnings[-1]


def test_psnr_and_alpha_rmse_definition():
    rng = np.random.default_rng(7)
    truth = rng.random((50, 40, 4))
    pred = truth + 0.01
    peak = np.percentile(truth[..., :3], 99.9)
    assert metrics.psnr(pred, truth) == pytest.approx(20 * np.log10(peak / 0.01))
    assert metrics.alpha_rmse(pred, truth) == pytest.approx(0.01)
    mask = np.ones((50, 40), bool)
    mask[:, 0] = False
    pred[:, 0] = 100.0
    assert metrics.psnr(pred, truth, mask) == pytest.approx(
        20 * np.log10(np.percentile(truth[:, 1:, :3], 99.9) / 0.01))
    assert metrics.psnr(truth, truth) == np.inf
    assert metrics.psnr(np.full((3, 4), 0.1), np.zeros((3, 4))) == pytest.approx(20.0)
    with pytest.raises(ValueError):
        metrics.psnr(pred, truth, np.zeros((50, 40), bool))


def test_pooled_psnr_pools_squared_errors_not_decibels():
    rng = np.random.default_rng(0)
    truths = [rng.uniform(0, 1, (50, 4)), rng.uniform(0, 1, (80, 4))]
    preds = [truths[0] + 1e-4, truths[1] + rng.normal(0, 0.05, (80, 4))]
    pooled = metrics.psnr_pooled(preds, truths)
    assert pooled == pytest.approx(metrics.psnr(np.concatenate(preds), np.concatenate(truths)))
    each = [metrics.psnr(p, t) for p, t in zip(preds, truths)]
    assert min(each) < pooled < np.mean(each) - 10      # the near-perfect view does not count
    masks = [np.ones(50, bool), np.arange(80) < 40]
    assert metrics.psnr_pooled(preds, truths, masks) == pytest.approx(
        metrics.psnr(np.concatenate([preds[0], preds[1][:40]]),
                     np.concatenate([truths[0], truths[1][:40]])))


def test_vertex_errors_and_the_median_vertex_loss():
    rng = np.random.default_rng(1)
    truth = rng.uniform(0, 1, (5, 6, 4))
    pred = truth + rng.normal(0, 0.1, truth.shape)
    mask = rng.random((5, 6)) < 0.7
    mask[2] = False                                     # a vertex with nothing measured
    mse = metrics.vertex_mse(pred, truth, mask)
    for v in (0, 1, 3, 4):
        assert mse[v] == pytest.approx(np.mean((pred[v, mask[v], :3] - truth[v, mask[v], :3])
                                               ** 2))
    assert np.isnan(mse[2])
    # without the vertex of the largest reference error (1 % of 4 vertices: one)
    ref = np.array([4.0, 1.0, np.nan, 1.0, 2.0])
    worse = np.array([4.0, 2.0, np.nan, 2.0, 4.0])
    assert metrics.trimmed_loss_db(worse, ref) == pytest.approx(10 * np.log10(2.0))
    assert metrics.trimmed_loss_db(worse, ref, trim=0.0) == pytest.approx(
        10 * np.log10(12 / 8))                              # none left out
    assert metrics.trimmed_loss_db(np.zeros(5), np.zeros(5)) == 0.0
    assert metrics.trimmed_loss_db(np.ones(3), np.zeros(3)) == np.inf
    with pytest.raises(ValueError):
        metrics.vertex_mse(pred, truth, mask[:4])


def test_the_smooth_penalty_carries_the_values_past_the_faced_half():
    assert np.array_equal(fit.penalty_weights(2), np.ones(9))
    assert np.array_equal(fit.penalty_weights(2, smooth=True), [1, 3, 3, 3, 7, 7, 7, 7, 7])
    values = np.ones((3, len(DIRS), 4), np.float32)
    mask = np.tile(UPPER, (3, 1))
    ridge, smooth = (fit.fit_sh(values, mask, DIRS, 9, ridge=lam, smooth=smoothly)
                     for lam, smoothly in ((fit.DEFAULT_RIDGE, False), (1e-5, True)))
    edge = (DIRS[:, 2] < 0) & (DIRS[:, 2] > -0.3)
    # the ridge falls towards zero past the baked half and rings inside it; the smooth fit
    # goes on from the edge (and on to 0.59 at the far pole)
    assert ridge.evaluate_set(DIRS[edge]).min() < 0.5
    assert smooth.evaluate_set(DIRS[edge]).min() > 0.9
    assert np.abs(smooth.evaluate_set(DIRS[UPPER]) - 1.0).max() < 2e-3 < \
        np.abs(ridge.evaluate_set(DIRS[UPPER]) - 1.0).max()
    # its completion is the smooth fit of the baked values where baked and of an estimate's
    # values elsewhere (all directions baked, so the plain smooth fit gives the reference)
    estimate = np.random.default_rng(4).normal(0, 0.3, smooth.coeffs.shape).astype(np.float32)
    completed = fit.completion(mask, DIRS, 9, 1e-5, smooth=True, quadrature_tolerance=0.0)(
        smooth.coeffs, estimate)
    filled = np.where(mask[..., None], values, models.SHModel(estimate).evaluate_set(DIRS))
    reference = fit.fit_sh(filled.astype(np.float32), np.ones_like(mask), DIRS, 9, ridge=1e-5,
                           smooth=True)
    np.testing.assert_allclose(completed, reference.coeffs, atol=1e-4)   # ridge: 4.5e-4 off
    assert np.abs(completed - estimate).max() > 0.1          # not the estimate back


def test_the_smooth_penalty_is_not_a_thousand_times_stronger_just_under_k_directions():
    pole = np.argsort(-DIRS[:, 2])
    mask = np.zeros((2, len(DIRS)), bool)
    mask[0, pole[:104]] = True                   # just over K = 100, and just under
    mask[1, pole[:98]] = True
    lobe = np.exp(4 * (DIRS @ np.array([0.3, 0.1, 0.95]) - 1)).astype(np.float32)
    values = np.tile(lobe[None, :, None], (2, 1, 4))
    model = fit.fit_sh(values, mask, DIRS, 9, ridge=1e-5, smooth=True)
    got = model.evaluate_set(DIRS)
    over, under = (np.sqrt(np.mean((got[v] - values[v])[mask[v]] ** 2)) for v in (0, 1))
    # an absolute floor of 1e-2 made the fit just under K 100 times worse (0.048 against
    # 0.0005); the floor in proportion to lam keeps it near the fit just over
    assert under < 5 * over and under < 0.003
    assert "regularised with the smoothness penalty 0.0001" in " ".join(model.warnings)


def test_orders_fitted_together_match_each_fitted_alone():
    values = lobes(12)
    mask = np.stack([UPPER if v % 3 else ~UPPER for v in range(12)])
    mask[5, ::3] = False
    together = fit.fit_sh_orders(values, mask, DIRS, [2, 6, 9], window="lanczos")
    for L, model in together.items():
        alone = fit.fit_sh(values, mask, DIRS, L, window="lanczos").coeffs
        np.testing.assert_allclose(model.coeffs, alone, rtol=1e-5, atol=1e-6 * np.abs(alone).max())


def test_orders_beyond_a_groups_directions_get_their_own_ridge():
    few = directions.fibonacci_sphere(30)
    values = lobes(2)[:, ::20][:, :30]
    together = fit.fit_sh_orders(values, np.ones((2, 30), bool), few, [3, 6])
    assert together[3].warnings == [] and "L=6" in together[6].warnings[0]
    for L in (3, 6):
        np.testing.assert_allclose(together[L].coeffs,
                                   fit.fit_sh(values, np.ones((2, 30), bool), few, L).coeffs,
                                   rtol=1e-5, atol=1e-7)


def test_completion_is_the_fit_of_baked_values_filled_by_the_estimate():
    values = lobes(6)
    mask = np.stack([UPPER if v % 2 else ~UPPER for v in range(6)])
    x = fit.fit_sh(values, mask, DIRS, 5).coeffs
    x_hat = x + np.random.default_rng(1).normal(scale=0.1, size=x.shape)
    filled = np.where(mask[..., None], values, models.SHModel(x_hat).evaluate_set(DIRS))
    direct = fit.fit_sh(filled, np.ones_like(mask), DIRS, 5).coeffs
    exact = fit.completion(mask, DIRS, 5, quadrature_tolerance=0.0)
    np.testing.assert_allclose(exact(x, x_hat), direct, rtol=1e-4,
                               atol=1e-4 * np.abs(direct).max())


def full_normal(dirs, L, ridge=1e-3, smooth=False):
    """The normal matrix over all of ``dirs`` that :func:`fit.completion` inverts."""
    basis = sh.sh_basis(dirs, L)
    return (4.0 * np.pi / len(dirs)) * basis.T @ basis + ridge * np.diag(
        fit.penalty_weights(L, smooth))


def test_quadrature_error_is_the_off_diagonal_share_of_the_matrix():
    assert fit.quadrature_error(np.diag([1.0, 2.0, 3.0])) == 0.0
    assert fit.quadrature_error([[1.0, 0.5], [0.5, 1.0]]) == pytest.approx(np.sqrt(0.5 / 2.5))
    # a Fibonacci sphere integrates the products of SH well below its size, not near it
    assert fit.quadrature_error(full_normal(DIRS, 5)) < 0.003
    assert fit.quadrature_error(full_normal(DIRS, 21)) > 0.1          # 484 coefficients


def test_a_vertex_baked_in_every_direction_completes_as_its_own_fit_on_either_path():
    values = lobes(3)
    mask = np.stack([np.ones(len(DIRS), bool), UPPER, ~UPPER])
    x = fit.fit_sh(values, mask, DIRS, 5, smooth=True).coeffs
    x_hat = x + np.random.default_rng(3).normal(size=x.shape)
    assert fit.quadrature_error(full_normal(DIRS, 5, smooth=True)) < fit.QUADRATURE_TOLERANCE
    for tolerance in (0.0, fit.QUADRATURE_TOLERANCE):           # exact, then the diagonal
        completed = fit.completion(mask, DIRS, 5, smooth=True,
                                   quadrature_tolerance=tolerance)(x, x_hat)
        np.testing.assert_allclose(completed[0], x[0], atol=1e-5)
        assert np.abs(completed[1:] - x[1:]).max() > 0.1


@pytest.mark.parametrize("n_dirs, expect_exact", [(600, False), (40, True)])
def test_completion_takes_the_diagonal_only_where_the_directions_integrate_the_order(
        n_dirs, expect_exact):
    dirs = directions.fibonacci_sphere(n_dirs)
    upper = dirs[:, 2] > 0
    values = lobes(6, dirs=dirs)
    mask = np.stack([upper if v % 2 else ~upper for v in range(6)])
    x = fit.fit_sh(values, mask, dirs, 5, smooth=True).coeffs
    x_hat = x + np.random.default_rng(1).normal(scale=0.1, size=x.shape)
    exact = fit.completion(mask, dirs, 5, smooth=True, quadrature_tolerance=0.0)(x, x_hat)
    default = fit.completion(mask, dirs, 5, smooth=True)(x, x_hat)
    error = fit.quadrature_error(full_normal(dirs, 5, smooth=True))
    assert (error > fit.QUADRATURE_TOLERANCE) == expect_exact
    if expect_exact:
        np.testing.assert_array_equal(default, exact)
    else:
        # off by about the matrix's off-diagonal share of the correction, and not equal
        change = np.linalg.norm(default - exact) / np.linalg.norm(exact - x_hat)
        assert 0 < change < 2 * error


def test_a_completion_given_the_fits_normal_matrices_completes_as_one_building_its_own():
    values = lobes(9)
    mask = np.stack([UPPER if v % 3 else ~UPPER for v in range(9)])
    mask[4, ::2] = False                                 # a third mask group
    mask[7] = False                                      # a vertex with none baked
    mask[2] = False                                      # and one whose 25 directions are
    mask[2, np.flatnonzero(UPPER)[:25]] = True           # under order 5's 36 coefficients
    normals = {}
    fits = fit.fit_sh_orders(values, mask, DIRS, [3, 5], ridge=1e-4, smooth=True,
                             normals=normals)
    x = fits[5].coeffs
    np.testing.assert_array_equal(
        x, fit.fit_sh_orders(values, mask, DIRS, [3, 5], ridge=1e-4, smooth=True)[5].coeffs)
    assert len(normals) == 4 and all(n.shape == (36, 36) and n.dtype == np.float32
                                     for n in normals.values())
    x_hat = x + np.random.default_rng(2).normal(scale=0.1, size=x.shape).astype(np.float32)
    own = fit.completion(mask, DIRS, 5, 1e-4, smooth=True)(x, x_hat)
    given = fit.completion(mask, DIRS, 5, 1e-4, smooth=True, normals=normals)(x, x_hat)
    np.testing.assert_array_equal(given, own)
    # taken over: a second completion given the same dict builds its own, and agrees
    assert normals == {}
    again = fit.completion(mask, DIRS, 5, 1e-4, smooth=True, normals=normals)(x, x_hat)
    np.testing.assert_array_equal(again, own)
    assert not np.allclose(own, x_hat)
