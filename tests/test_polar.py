"""SH functions tabulated over the polar angle (addon/polar.py) and the clustered PCA's
one-direction recolour from them."""

import numpy as np
import pytest

from pvrt.addon import polar, recolour, sh
from pvrt.addon.pca import PCAModel

L_TABLE = 35          # the lowest order that a table pays for (polar.reads_fewer)


def _directions(n: int, seed: int) -> np.ndarray:
    """Random unit directions, the poles and directions a hair off them, and some at the
    polar grid's nodes."""
    rng = np.random.default_rng(seed)
    h = np.pi / polar.grid_steps(L_TABLE)
    theta = np.array([0.0, np.pi, 1e-9, np.pi - 1e-9, h, 7 * h, np.pi - 3 * h])
    on_grid = np.stack([np.sin(theta) * np.cos(1.1), np.sin(theta) * np.sin(1.1),
                        np.cos(theta)], 1)
    return np.concatenate([recolour.normalize(rng.standard_normal((n, 3))), on_grid])


def _decaying(rows: int, L: int, seed: int, power: float = 1.5) -> np.ndarray:
    """(rows, K) coefficients whose band ``l`` has RMS ``(1 + l) ** -power``, as baked
    radiance's fall off."""
    rng = np.random.default_rng(seed)
    scale = (1.0 + sh.sh_degrees(L)) ** -power
    return (rng.standard_normal((rows, sh.sh_count(L))) * scale).astype(np.float32)


def test_low_bands_come_back_as_the_sh_sum():
    """Bands up to 5 in a table of order 35: interpolating their smooth polar functions is
    exact to float32, so every sign, order and pole of the layout is checked."""
    coeffs = _decaying(12, L_TABLE, seed=1)
    coeffs[:, sh.sh_count(5):] = 0.0
    table = polar.polar_table(coeffs, L_TABLE)
    assert table.shape == (polar.grid_steps(L_TABLE) + 5, 2 * L_TABLE + 1, 12)
    assert table.nbytes == polar.table_bytes(12, L_TABLE)
    for d in _directions(40, seed=2):
        want = coeffs.astype(np.float64) @ sh.sh_basis(d[None], L_TABLE)[0]
        np.testing.assert_allclose(polar.evaluate(table, d, L_TABLE), want, atol=2e-6)


def test_directions_not_of_unit_length_and_nan():
    """A direction's polar angle is its own at any length (atan2, not arccos of ``z``), and a
    NaN direction gives NaN, as the SH product does."""
    coeffs = _decaying(5, L_TABLE, seed=8)
    table = polar.polar_table(coeffs, L_TABLE)
    d = recolour.normalize(np.array([0.3, -0.4, 0.5]))
    np.testing.assert_allclose(polar.evaluate(table, 2.5 * d, L_TABLE),
                               polar.evaluate(table, d, L_TABLE), rtol=1e-6, atol=1e-7)
    near_pole = np.array([1e-4, 0.0, 1.0], np.float32)          # float32, as a caller may pass
    want = coeffs.astype(np.float64) @ sh.sh_basis(
        recolour.normalize(near_pole.astype(np.float64))[None], L_TABLE)[0]
    assert np.abs(polar.evaluate(table, near_pole, L_TABLE) - want).max() < \
        1e-3 * np.sqrt(np.mean(want ** 2))
    assert np.isnan(polar.evaluate(table, [np.nan, 0.0, 1.0], L_TABLE)).all()


def test_every_band_within_interpolation_error():
    """All 36 bands at radiance's fall-off: the interpolation's error is small against the
    functions' own size (the Neghip bake's 1.2 KB mode lost 0.0014 dB to it)."""
    coeffs = _decaying(30, L_TABLE, seed=3)
    table = polar.polar_table(coeffs, L_TABLE)
    dirs = _directions(200, seed=4)
    want = sh.sh_basis(dirs, L_TABLE) @ coeffs.T.astype(np.float64)
    got = np.stack([polar.evaluate(table, d, L_TABLE) for d in dirs])
    rms = np.sqrt(np.mean(want ** 2))
    assert np.sqrt(np.mean((got - want) ** 2)) < 2e-3 * rms
    assert np.abs(got - want).max() < 2e-2 * rms


def test_the_table_pays_only_from_order_35():
    assert not polar.reads_fewer(34) and polar.reads_fewer(35) and polar.reads_fewer(39)


def _pca_model(L: int, seed: int, v: int = 200, clusters: int = 3, m: int = 4):
    rng = np.random.default_rng(seed)
    k = sh.sh_count(L)
    means = _decaying(clusters * 4, L, seed + 1).reshape(clusters, 4, k)
    means[:, :, 0] += 2.0
    bases = _decaying(clusters * m * 4, L, seed + 2).reshape(clusters, m, 4, k)
    return PCAModel(rng.standard_normal((v, m)), rng.integers(0, clusters, v), means, bases)


def test_pca_one_direction_from_the_table(monkeypatch):
    """At SH order 35 the clustered PCA's one-direction recolour reads its tabulated means
    and bases (within the interpolation's error of the model); over the memory limit it
    falls back to the exact product."""
    model = _pca_model(L_TABLE, seed=5)
    dirs = _directions(30, seed=6)
    want = np.stack([model.evaluate(d) for d in dirs])
    tabulated = recolour.Recolourer(model)
    got = np.stack([tabulated.colours(d) for d in dirs])
    assert isinstance(tabulated._polar, np.ndarray)
    rms = np.sqrt(np.mean(want ** 2))
    assert np.sqrt(np.mean((got - want) ** 2)) < 1e-3 * rms
    monkeypatch.setattr(recolour, "POLAR_TABLE_LIMIT", 0)
    exact = recolour.Recolourer(model)
    got = np.stack([exact.colours(d) for d in dirs])
    assert exact._polar is False
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("L", [34, 39])
def test_pca_uses_a_table_only_where_it_pays(L):
    model = _pca_model(L, seed=7, v=20, clusters=2, m=2)
    r = recolour.Recolourer(model)
    r.colours(recolour.normalize(np.array([0.2, 0.3, -0.9])))
    assert isinstance(r._polar, np.ndarray) == (L >= 35)
