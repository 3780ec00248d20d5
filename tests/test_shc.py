"""SH per decorrelated colour channel (addon/shc.py): the channels' rotation, their orders,
the evaluation paths, storage and the hard cases."""

import numpy as np
import pytest

from pvrt.addon import directions, fit, metrics, models, modes, sh, shc

DIRS = directions.fibonacci_sphere(600)
UPPER = DIRS[:, 2] > 0.1


def two_channel_signal(n_vertices=30, seed=0):
    """RGBA (V, D, 4) made of two principal channels: order 4 along ``a``, order 1 along
    ``b``; returns (values, a, b)."""
    rng = np.random.default_rng(seed)
    a = np.array([0.6, 0.5, 0.3, 0.55])
    a /= np.linalg.norm(a)
    b = np.array([0.5, -0.6, 0.1, 0.0])
    b -= (b @ a) * a
    b /= np.linalg.norm(b)
    ca = rng.normal(size=(n_vertices, 25)) / (1 + sh.sh_degrees(4))
    ca[:, 0] += 3.0
    cb = 0.3 * rng.normal(size=(n_vertices, 4))
    u = ca @ sh.sh_basis(DIRS, 4).T, cb @ sh.sh_basis(DIRS, 1).T       # (V, D) each
    return u[0][..., None] * a + u[1][..., None] * b, a, b


def test_principal_channels_are_orthonormal_sorted_and_signed():
    values, a, b = two_channel_signal()
    energies, rows = shc.principal_channels(shc.channel_moments(values, np.ones(values.shape[:2],
                                                                                 bool)))
    assert np.all(np.diff(energies) <= 0) and energies[2:].max() < 1e-9 * energies[0]
    np.testing.assert_allclose(rows @ rows.T, np.eye(4), atol=1e-12)
    assert rows[0] @ a > 0.999                                # the dominant channel
    for v in (a, b):                                          # the two span the signal
        assert np.linalg.norm(rows[:2] @ v) == pytest.approx(1.0, abs=1e-9)
    assert all(r[np.abs(r).argmax()] > 0 for r in rows)


def test_channel_orders_follow_the_energy():
    assert shc.channel_orders(19, [1.0, 0.0625, 1e-4, 0.0]) == [19, 10, 2, 0]
    assert shc.channel_orders(8, [0.0, 0.0, 0.0, 0.0]) == [8, 0, 0, 0]    # all-zero radiance


def test_a_two_channel_signal_is_recovered_with_a_third_of_the_coefficients():
    values, _, _ = two_channel_signal()
    mask = np.ones(values.shape[:2], bool)
    model = shc.fit_shc(values, mask, DIRS, 4)
    assert model.ks[0] == 25 and model.ks[1] >= 4 and model.ks.sum() < 25 + 3 * 25 / 2
    plain = fit.fit_sh(values, mask, DIRS, 4)
    # within 2 dB of the plain fit of every channel at order 4 (67.1 against 68.9 dB: the
    # fitted channels mix the generating ones a little), for under half its bytes
    got, want = (metrics.psnr(m.evaluate_set(DIRS), values) for m in (model, plain))
    assert got > 60 and got > want - 2
    assert model.bytes_per_vertex() < 0.5 * plain.bytes_per_vertex()


def test_evaluation_paths_agree_with_direct_numpy():
    values, _, _ = two_channel_signal(12)
    model = shc.fit_shc(values, np.broadcast_to(UPPER, values.shape[:2]), DIRS, 5)
    y = sh.sh_basis(DIRS, model.order)
    direct = np.stack([model.coeffs[:, a:b] @ y[:, :b - a].T for a, b in
                       zip(model.offsets[:-1], model.offsets[1:])], axis=2) @ model.rotation
    np.testing.assert_allclose(model.evaluate_set(DIRS), direct, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(model.evaluate(DIRS[9]), direct[:, 9], rtol=1e-4, atol=1e-5)
    rng = np.random.default_rng(1)
    pick = rng.integers(0, len(DIRS), 12)
    np.testing.assert_allclose(model.evaluate(DIRS[pick]), direct[np.arange(12), pick],
                               rtol=1e-4, atol=1e-5)


def test_channels_mix_linearly_and_the_model_round_trips(tmp_path):
    values, _, _ = two_channel_signal(10)
    model = shc.fit_shc(values, np.ones(values.shape[:2], bool), DIRS, 3)
    mix = np.random.default_rng(2).normal(size=(4, 5)).astype(np.float32)
    np.testing.assert_allclose(model.mix_channels(mix).evaluate(DIRS[3]),
                               model.evaluate(DIRS[3]) @ mix, rtol=1e-4, atol=1e-5)
    np.savez(tmp_path / "m.npz", **model.quantized_arrays(16))
    with np.load(tmp_path / "m.npz") as arrays:
        back = modes.load_model(dict(arrays))
    assert back.name == model.name == "shc16" and back.bits == 16
    assert back.coeffs.dtype == np.float32 and np.array_equal(back.ks, model.ks)
    assert metrics.psnr(back.evaluate_set(DIRS), model.evaluate_set(DIRS)) > 70
    energies, _ = shc.principal_channels(shc.channel_moments(values,
                                                             np.ones(values.shape[:2], bool)))
    assert modes.bytes_per_vertex("shc16", len(DIRS), 10, energies=energies) == \
        pytest.approx(back.bytes_per_vertex(), rel=1e-6)


def test_all_zero_radiance_and_alpha_identically_one():
    zero = np.zeros((4, len(DIRS), 4))
    model = shc.fit_shc(zero, np.ones(zero.shape[:2], bool), DIRS, 4)
    assert np.all(np.isfinite(model.rotation)) and not model.evaluate_set(DIRS).any()
    assert model.ks.tolist() == [25, 1, 1, 1]
    alpha = zero.copy()
    alpha[..., 3] = 1.0
    hemi = np.broadcast_to(UPPER, alpha.shape[:2])
    model = shc.fit_shc(alpha, hemi, DIRS, 4)
    assert model.ks.tolist() == [25, 1, 1, 1]          # one channel carries all of it
    pred = model.evaluate_set(DIRS)
    plain = fit.fit_sh(alpha, hemi, DIRS, 4).evaluate_set(DIRS)
    np.testing.assert_allclose(pred, plain, atol=1e-6)
    assert metrics.alpha_rmse(pred, alpha, hemi) < 0.02
    assert np.abs(pred[..., :3]).max() < 1e-6


def test_one_bright_spot_stays_bounded_and_finite():
    values = np.zeros((3, len(DIRS), 4))
    values[0, 77] = [1000.0, 400.0, 0.0, 1.0]
    model = shc.fit_shc(values, np.ones(values.shape[:2], bool), DIRS, 8)
    pred = model.evaluate_set(DIRS)
    assert np.all(np.isfinite(pred)) and np.abs(pred).max() <= 1000.0
    assert np.argmax(pred[0, :, 0]) == 77 and not pred[1:].any()


def test_float32_and_float64_fits_agree():
    values, _, _ = two_channel_signal(8)
    mask = np.broadcast_to(UPPER, values.shape[:2])
    m64 = shc.fit_shc(values, mask, DIRS, 4)
    m32 = shc.fit_shc(values.astype(np.float32), mask, DIRS, 4)
    assert np.array_equal(m32.ks, m64.ks)
    np.testing.assert_allclose(m32.evaluate_set(DIRS), m64.evaluate_set(DIRS), rtol=1e-4,
                               atol=1e-5 * np.abs(values).max())


def test_fitted_through_modes_sharing_the_plain_sh_fits():
    from test_modes import _synthetic_bake

    bake = _synthetic_bake()
    (plain, plain_row), (model, row) = modes.fit_all(["sh16", "shc16"], bake)
    # this bake's channels vary independently: the low orders of the weaker channels cost
    # accuracy, never gain it
    assert row["spec"] == "shc16" and row["psnr"] <= plain_row["psnr"] + 0.1
    assert row["bytes_per_vertex_16bit"] < plain.quantized(16).bytes_per_vertex()
    assert isinstance(model, shc.SHChannelModel) and isinstance(model, models.Model)
    # the same first-channel coefficients as the plain fit, rotated
    np.testing.assert_allclose(model.coeffs[:, :16],
                               np.einsum("vck,c->vk", plain.coeffs, model.rotation[0]),
                               rtol=1e-5, atol=1e-6)
