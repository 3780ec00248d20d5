"""Real orthonormal spherical harmonics, evaluated by stable three-term recurrences.

All numpy. Conventions (see ARCHITECTURE.md): index ``k = l*l + l + m``, ``K = (L+1)**2``;
``Y_00 = 1/(2 sqrt(pi))``; for ``m > 0`` ``Y_lm = sqrt(2) Pbar_l^m cos(m phi)`` and
``Y_l,-m = sqrt(2) Pbar_l^m sin(m phi)``, where ``Pbar`` is the associated Legendre function
with the SH normalisation folded in and **without** the Condon-Shortley phase, so that
``Y_1,-1, Y_10, Y_11`` are ``sqrt(3/(4 pi))`` times ``y, z, x``.

The recurrences work in Cartesian form: ``Pbar_l^m(z) = Q_l^m(z) sin(theta)^m`` and
``sin(theta)^m (cos, sin)(m phi) = (Re, Im)((x + i y)^m)``, so no trigonometry and no pole
singularity; no factorials appear, every factor is a ratio of small integers.
"""

from __future__ import annotations

import numpy as np


def sh_count(L: int) -> int:
    """Number of coefficients ``K = (L+1)**2`` of bands ``0..L``."""
    if L < 0:
        raise ValueError(f"SH order must be >= 0, got {L}")
    return (L + 1) ** 2


def sh_order(K: int) -> int:
    """Order ``L`` such that ``(L+1)**2 == K``; ValueError if ``K`` is not a square."""
    L = int(np.sqrt(K) + 0.5) - 1
    if K < 1 or (L + 1) ** 2 != K:
        raise ValueError(f"{K} is not a number of SH coefficients (a square)")
    return L


def sh_degrees(L: int) -> np.ndarray:
    """Band ``l`` of every coefficient ``k``, shape (K,), int64."""
    return np.repeat(np.arange(L + 1), 2 * np.arange(L + 1) + 1)


def sh_signed_orders(L: int) -> np.ndarray:
    """Order ``m`` (``-l..l``) of every coefficient ``k = l*l + l + m``, shape (K,), int64."""
    degrees = sh_degrees(L)
    return np.arange(sh_count(L)) - degrees * degrees - degrees


def _azimuthal(x: np.ndarray, y: np.ndarray, L: int) -> tuple[np.ndarray, np.ndarray]:
    """``Re`` and ``Im`` of ``(x + i y)**m`` for ``m = 0..L``, each (L+1, N) float64."""
    re = np.empty((L + 1, x.size))
    im = np.empty((L + 1, x.size))
    re[0], im[0] = 1.0, 0.0
    for m in range(1, L + 1):
        re[m] = x * re[m - 1] - y * im[m - 1]
        im[m] = x * im[m - 1] + y * re[m - 1]
    return re, im


def legendre_factors(l: int) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``b`` of :func:`_legendre_rows`' recurrence at band ``l`` for ``m = 0..l-1``,
    (l,) float64 each; at ``m = l - 1`` (its first step) ``b`` is 0 and ``a = sqrt(2l+1)``."""
    m = np.arange(l, dtype=np.float64)
    a = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
    b = np.sqrt(np.clip((l - 1.0) ** 2 - m * m, 0.0, None) / max(4.0 * (l - 1.0) ** 2 - 1.0, 1.0))
    return a, b


def _legendre_rows(z: np.ndarray, L: int):
    """Yield ``(l, Q)`` with ``Q`` (l+1, N): ``Q[m] = Pbar_l^m(z) / sin(theta)^m``.

    Sectoral start ``Q_m^m = sqrt((2m+1)/(2m)) Q_{m-1}^{m-1}``, first step
    ``Q_{m+1}^m = sqrt(2m+3) z Q_m^m``, then for ``l >= m+2``
    ``Q_l^m = a (z Q_{l-1}^m - b Q_{l-2}^m)`` with ``a = sqrt((4l^2-1)/(l^2-m^2))`` and
    ``b = sqrt(((l-1)^2-m^2)/(4(l-1)^2-1))``.
    """
    prev2 = np.zeros((L + 1, z.size))
    prev1 = np.zeros((L + 1, z.size))
    sectoral = 0.5 / np.sqrt(np.pi)
    for l in range(L + 1):
        cur = np.empty((l + 1, z.size))
        if l >= 2:
            a, b = (f[:l - 1, None] for f in legendre_factors(l))
            cur[:l - 1] = a * (z * prev1[:l - 1] - b * prev2[:l - 1])
        if l >= 1:
            cur[l - 1] = np.sqrt(2.0 * l + 1.0) * z * prev1[l - 1]
            sectoral *= np.sqrt((2.0 * l + 1.0) / (2.0 * l))
        cur[l] = sectoral
        yield l, cur
        prev2[:l + 1] = prev1[:l + 1]
        prev1[:l + 1] = cur


def sh_basis(dirs: np.ndarray, L: int) -> np.ndarray:
    """Real orthonormal SH of bands ``0..L`` at unit directions.

    Parameters
    ----------
    dirs : (N, 3) or (3,) array_like, unit vectors (not renormalised here)
    L : int, highest band

    Returns
    -------
    (N, K) float64, or (K,) for a single (3,) direction; ``K = (L+1)**2``.
    """
    d = np.asarray(dirs, dtype=np.float64)
    single = d.ndim == 1
    d = d.reshape(-1, 3)
    sh_count(L)
    re, im = _azimuthal(d[:, 0], d[:, 1], L)
    out = np.empty((sh_count(L), len(d)))
    for l, q in _legendre_rows(d[:, 2], L):
        centre = l * l + l
        out[centre] = q[0]
        out[centre + 1:centre + l + 1] = np.sqrt(2.0) * q[1:] * re[1:l + 1]
        out[centre - l:centre][::-1] = np.sqrt(2.0) * q[1:] * im[1:l + 1]
    out = np.ascontiguousarray(out.T)
    return out[0] if single else out
