"""SH functions tabulated over the polar angle: one direction from a few rows of a table.

All numpy. In the conventions of :mod:`.sh`, a function with coefficients ``t`` (K,) is
``f(theta, phi) = sum_m a_m(theta) cos(m phi) + sum_{m>0} b_m(theta) sin(m phi)``, where
``a_m`` (``b_m``) is the dot of the coefficients with ``m`` (``-m``) and ``Y_lm(theta, 0)``
over the bands ``l >= m``. Those ``2L + 1`` functions of ``theta`` are smooth (trigonometric
polynomials of degree ``L``), so a table of them on a uniform grid of polar angles gives
``f`` towards any direction from the ``STENCIL`` grid rows around its ``theta``: Lagrange
interpolation in ``theta``, exact trigonometry in ``phi``.

For ``R`` functions that is ``STENCIL * (2L + 1)`` numbers read per function instead of
``K``: at SH 1,600 (L = 39) 474 against 1,600, so a direction costs under a third of the
memory traffic of the product with the coefficients, for a table about 4.2 times their size
(:func:`table_bytes`). The grid runs two steps past each pole: the basis evaluated at
``(sin theta, 0, cos theta)`` continues each ``a_m``, ``b_m`` past the poles as they are, so
the stencil never needs a special case there.
"""

from __future__ import annotations

import math

import numpy as np

from . import sh

#: Grid rows each direction interpolates between (Lagrange, degree ``STENCIL - 1``).
STENCIL = 6
#: Grid steps over ``[0, pi]`` per SH order: on the Neghip bake's ``pca256x26sh1600``
#: (L = 39) 64 steps cost 0.007 dB of held-out PSNR, 96 steps 0.0004 dB (FIGURES.md,
#: 2026-12-21, from 11:22).
STEPS_PER_ORDER = 2
#: Grid rows past each pole: as many as a stencil around a pole reaches.
PAD = STENCIL // 2 - 1


def grid_steps(L: int) -> int:
    """Steps of the polar grid over ``[0, pi]`` for order ``L``."""
    return max(STENCIL, STEPS_PER_ORDER * L)


def table_bytes(rows: int, L: int) -> int:
    """Bytes of :func:`polar_table` for ``rows`` functions of order ``L`` (float32)."""
    return (grid_steps(L) + 2 * PAD + 1) * (2 * L + 1) * rows * 4


def reads_fewer(L: int, factor: float = 3.0) -> bool:
    """Whether a direction from the table reads at least ``factor`` times fewer numbers a
    function than the product with its ``(L + 1)**2`` coefficients (from L = 35 at 3)."""
    return STENCIL * (2 * L + 1) * factor <= (L + 1) ** 2


def polar_table(coeffs: np.ndarray, L: int) -> np.ndarray:
    """``a_m``, ``b_m`` of the functions with coefficients ``coeffs`` (R, K) on the polar grid.

    Returns
    -------
    (G, 2L + 1, R) float32, G grid rows (:func:`table_bytes`); along the middle axis the
    sine parts ``b_L .. b_1``, then the cosine parts ``a_0 .. a_L``
    """
    # coefficient-major: each order's coefficients are then whole rows (gathering columns
    # reads every row's cache lines once per order: for the Neghip 1.2 KB mode's 26,728
    # rows at SH 1,600, 2.1-2.9 s against 1.1-1.6 s for a first table in a process)
    by_coefficient = np.ascontiguousarray(np.asarray(coeffs, np.float32).T)
    steps, pad = grid_steps(L), PAD
    theta = np.arange(-pad, steps + pad + 1) * (np.pi / steps)
    at_zero = sh.sh_basis(np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], 1), L)
    m = sh.sh_signed_orders(L)
    out = np.empty((len(theta), 2 * L + 1, by_coefficient.shape[1]), np.float32)
    for j, order in enumerate(range(-L, L + 1)):
        weights = at_zero[:, m == abs(order)].astype(np.float32)   # Y_l|m|(theta, 0), l >= |m|
        out[:, j] = weights @ by_coefficient[m == order]
    return out


def direction_weights(d, L: int) -> tuple[int, np.ndarray]:
    """First grid row and the (STENCIL * (2L + 1),) float32 weights of direction ``d`` (3,):
    ``table[row:row + STENCIL].reshape(-1, R)`` dotted with them is the functions towards
    ``d``."""
    x, y, z = (float(v) for v in d)
    theta = math.atan2(math.hypot(x, y), z)   # arccos(z) loses float32 precision at the poles
    phi = math.atan2(y, x)
    steps, pad = grid_steps(L), PAD
    if not math.isfinite(theta):              # NaN colours, as the SH product gives
        return pad, np.full(STENCIL * (2 * L + 1), np.nan, np.float32)
    h = np.pi / steps
    # the stencil: the grid node at or below theta and ``pad`` before it (row 0 of the table
    # is ``pad`` steps before the pole, so its first row is that node's number) to
    # ``STENCIL - pad - 1`` after it
    below = min(int(theta / h), steps - 1)
    t = theta / h - (below - pad)              # in grid steps from the stencil's first node
    lagrange = np.ones(STENCIL)
    for i in range(STENCIL):
        for j in range(STENCIL):
            if j != i:
                lagrange[i] *= (t - j) / (i - j)
    m = np.arange(1, L + 1)
    trig = np.concatenate([np.sin(m[::-1] * phi), [1.0], np.cos(m * phi)])
    return below, (lagrange[:, None] * trig[None, :]).astype(np.float32).ravel()


def evaluate(table: np.ndarray, d, L: int) -> np.ndarray:
    """The tabulated functions towards ``d`` (3,): (R,) float32."""
    row, weights = direction_weights(d, L)
    return weights @ table[row:row + STENCIL].reshape(len(weights), -1)
