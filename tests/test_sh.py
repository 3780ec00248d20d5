import numpy as np
import pytest

from pvrt.addon import directions, sh


def gauss_sphere(L):
    """Gauss-Legendre in cos(theta) x uniform phi: exact for polynomials of degree <= 2L+1."""
    x, w = np.polynomial.legendre.leggauss(L + 1)
    n_phi = 2 * L + 2
    phi = 2 * np.pi * np.arange(n_phi) / n_phi
    z, p = np.meshgrid(x, phi, indexing="ij")
    r = np.sqrt(1 - z ** 2)
    dirs = np.stack([r * np.cos(p), r * np.sin(p), z], axis=-1).reshape(-1, 3)
    return dirs, np.repeat(w, n_phi) * 2 * np.pi / n_phi


@pytest.mark.parametrize("L", [0, 1, 5, 19, 30])
def test_orthonormal_under_exact_quadrature(L):
    dirs, w = gauss_sphere(L)
    b = sh.sh_basis(dirs, L)
    assert b.shape == (len(dirs), (L + 1) ** 2) and b.dtype == np.float64
    gram = b.T @ (b * w[:, None])
    assert np.abs(gram - np.eye(len(gram))).max() < 1e-10


def test_low_bands_closed_forms():
    d = directions.fibonacci_sphere(50)
    x, y, z = d.T
    b = sh.sh_basis(d, 2)
    c1 = np.sqrt(3 / (4 * np.pi))
    np.testing.assert_allclose(b[:, 0], 0.5 / np.sqrt(np.pi), rtol=1e-14)
    np.testing.assert_allclose(b[:, 1:4], c1 * np.stack([y, z, x], axis=1), atol=1e-14)
    np.testing.assert_allclose(b[:, 4], 0.5 * np.sqrt(15 / np.pi) * x * y, atol=1e-14)
    np.testing.assert_allclose(b[:, 6], 0.25 * np.sqrt(5 / np.pi) * (3 * z * z - 1),
                               atol=1e-14)
    np.testing.assert_allclose(b[:, 8], 0.25 * np.sqrt(15 / np.pi) * (x * x - y * y),
                               atol=1e-14)


def test_band_sums_are_rotation_invariant():
    L = 25
    b = sh.sh_basis(directions.heldout_directions(300), L)
    for l in range(L + 1):
        band = b[:, l * l:(l + 1) ** 2]
        np.testing.assert_allclose((band ** 2).sum(axis=1), (2 * l + 1) / (4 * np.pi),
                                   rtol=1e-11)


def test_poles_and_single_direction():
    poles = np.array([[0, 0, 1.0], [0, 0, -1.0]])
    b = sh.sh_basis(poles, 6)
    zonal = [l * l + l for l in range(7)]
    assert np.all(np.isfinite(b))
    np.testing.assert_allclose(np.delete(b, zonal, axis=1), 0, atol=1e-15)
    np.testing.assert_allclose(b[0, zonal], np.sqrt((2 * np.arange(7) + 1) / (4 * np.pi)))
    np.testing.assert_array_equal(sh.sh_basis(poles[1], 6), b[1])


def test_order_and_count():
    assert [sh.sh_count(L) for L in (0, 6, 19)] == [1, 49, 400]
    assert [sh.sh_order(k) for k in (1, 49, 400)] == [0, 6, 19]
    with pytest.raises(ValueError):
        sh.sh_order(50)
    with pytest.raises(ValueError):
        sh.sh_count(-1)
