"""Least-squares SH fit of per-vertex radiance, and choice of the SH order.

All numpy. For vertex ``v`` with baked directions ``S_v`` (``mask[v]``) the coefficients
minimise ::

    w * sum_{d in S_v} |B[d] c - R[v, d]|^2 + lam * |c|^2,     w = 4 pi / D

so that with all ``D`` (near uniform) directions baked the data term approximates the L2 norm
on the sphere and ``lam`` is relative to it. With ``smooth=True`` the penalty is
``lam * sum_lm (l (l + 1) + 1) c_lm^2`` instead (:func:`penalty_weights`: the squared gradient
on the sphere plus the L2 norm), so that where a vertex has no data its fit goes on smoothly
from the edge of its faced directions instead of falling to zero there (a constant on half
the sphere: 0.92 just past its edge, against 0.33 with the ridge, and less ringing inside):
the base of the clustered PCA (:mod:`.pca`), whose clusters and components then need not
spend themselves on each vertex's edge. Vertices with the same mask row share one
matrix ``P = (w B_S^T B_S + lam W)^-1 w B_S^T`` (``W`` the penalty's diagonal weights; one
K x K solve per distinct mask; the matrix is symmetric positive definite for ``lam > 0``),
and the fit of the group is one matrix product. The penalty keeps the coefficients bounded
where a vertex has no data (the back hemisphere of ``directions.faced_mask``).
"""

from __future__ import annotations

import logging

import numpy as np

from . import metrics, sh
from .models import SHModel

log = logging.getLogger(__name__)

#: Default ridge ``lam`` (relative to the L2 norm on the sphere, see the module docstring).
DEFAULT_RIDGE = 1e-3
#: Ridge floor for a group with fewer baked directions than coefficients.
UNDERDETERMINED_RIDGE = 1e-2
#: Vertices per matrix product (bounds the temporary memory of a fit).
CHUNK = 2048
DEFAULT_ORDERS = (9, 16, 49, 100, 196, 400)
#: Largest :func:`quadrature_error` of the normal matrix over all directions for which
#: :func:`completion` takes its diagonal for it. A Fibonacci sphere of ``D`` directions at
#: ``K`` coefficients: 0.0051 for Neghip's 4,000 at SH 1,600, 0.009 for 2,000 at SH 900,
#: 0.0101 for the demo's 1,000 at SH 400 (just over: exact), 0.16-0.28 for ``D <= 1.25 K``
#: (FIGURES.md, 2026-12-21 from 16:56).
QUADRATURE_TOLERANCE = 0.01


def lanczos_sigma(L: int) -> np.ndarray:
    """Lanczos sigma factors ``sinc(l / (L+1))`` per coefficient, shape (K,), float64."""
    return np.sinc(sh.sh_degrees(L) / (L + 1.0))


def check_samples(values: np.ndarray, mask: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Validate shapes and refuse non-finite baked values.

    Parameters
    ----------
    values : (V, D, C) float32 or float64
    mask : (V, D) bool, True where baked; entries where False are never read
    dirs : (D, 3) unit directions

    Returns
    -------
    mask as (V, D) bool

    Raises
    ------
    ValueError
        on mismatched shapes, or NaN/inf in a baked entry (naming the first one).
    """
    mask = np.asarray(mask, dtype=bool)
    if values.ndim != 3 or mask.shape != values.shape[:2] or np.shape(dirs) != (
            values.shape[1], 3):
        raise ValueError(f"values (V, D, C) {values.shape}, mask (V, D) {mask.shape} and "
                         f"dirs (D, 3) {np.shape(dirs)} do not match")
    bad = mask & ~np.isfinite(values @ np.ones(values.shape[2], values.dtype))
    if bad.any():
        v, d = np.argwhere(bad)[0]
        raise ValueError(f"refusing to fit: {int(bad.sum())} baked (vertex, direction) "
                         f"entries are NaN or infinite, first at vertex {v}, direction {d}; "
                         "re-bake them or mark them missing in the mask")
    return mask


def mask_groups(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct mask rows (exact: a lexicographic sort of the rows packed into uint64 words).

    Parameters
    ----------
    mask : (V, D) bool

    Returns
    -------
    rows : (G, D) bool, the distinct rows
    inverse : (V,) int64, ``mask[v] == rows[inverse[v]]``
    """
    packed = np.packbits(mask, axis=1)
    words = np.zeros((len(mask), -(-packed.shape[1] // 8) * 8), dtype=np.uint8)
    words[:, :packed.shape[1]] = packed
    words = words.view(np.uint64)
    order = np.lexsort(words.T[::-1])
    new = np.ones(len(mask), dtype=bool)
    new[1:] = np.any(words[order[1:]] != words[order[:-1]], axis=1)
    inverse = np.empty(len(mask), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return mask[order[new]], inverse


def group_members(inverse: np.ndarray, n_groups: int) -> list[np.ndarray]:
    """Vertex indices of each of ``n_groups`` mask groups (``inverse`` from
    :func:`mask_groups`), ascending within a group."""
    sizes = np.bincount(inverse, minlength=n_groups)
    return np.split(np.argsort(inverse, kind="stable"), np.cumsum(sizes)[:-1])


def penalty_weights(L: int, smooth: bool = False) -> np.ndarray:
    """The penalty's weight on each coefficient, (K,) float64: ones (the ridge), or with
    ``smooth`` ``l (l + 1) + 1`` of the coefficient's degree ``l`` (module docstring)."""
    if not smooth:
        return np.ones((L + 1) ** 2)
    degrees = sh.sh_degrees(L).astype(np.float64)
    return degrees * (degrees + 1.0) + 1.0


def ridge_for(n: int, k: int, ridge: float, smooth: bool = False) -> float:
    """The penalty's ``lam`` for a fit of ``k`` coefficients to ``n`` baked directions:
    ``ridge``, raised when ``n < k`` to ``UNDERDETERMINED_RIDGE`` (the ridge) or to as many
    times ``ridge`` as that is times ``DEFAULT_RIDGE`` (the smoothness penalty, whose weights
    already grow with the degree: an absolute floor would be a thousand times its ``lam``)."""
    if n >= k:
        return ridge
    return ridge * UNDERDETERMINED_RIDGE / DEFAULT_RIDGE if smooth else \
        max(ridge, UNDERDETERMINED_RIDGE)


def ridge_projector(basis: np.ndarray, row: np.ndarray, ridge: float):
    """Least-squares projector of one mask row.

    Parameters
    ----------
    basis : (D, K) float64 SH basis at all directions
    row : (D,) bool, baked directions
    ridge : float, requested ``lam``

    Returns
    -------
    P : (K, n) float64 with ``n = row.sum()``; coefficients are ``P @ values[row]``
    lam : float, the ridge used (raised to ``UNDERDETERMINED_RIDGE`` if ``n < K``)
    """
    b = basis[row]
    n, k = b.shape
    lam = ridge_for(n, k, ridge)
    w = 4.0 * np.pi / len(basis)
    gram = w * (b.T @ b) + lam * np.eye(k)
    return np.linalg.inv(gram) @ (w * b.T), lam


def _fit_warnings(L, k, counts, group_sizes, lams, smooth=False):
    """Messages about groups with fewer baked directions than ``K``, or none at all."""
    out = []
    under = (counts < k) & (counts > 0)
    if under.any():
        out.append(f"SH order L={L} ({k} coefficients) is more than the baked directions "
                   f"support for {int(group_sizes[under].sum())} vertices (as few as "
                   f"{int(counts[under].min())} directions); regularised with "
                   f"{'the smoothness penalty' if smooth else 'ridge'} {lams[under].max():g}")
    if (counts == 0).any():
        out.append(f"{int(group_sizes[counts == 0].sum())} vertices have no baked "
                   "direction; their coefficients are zero")
    return out


def fit_sh(values: np.ndarray, mask: np.ndarray, dirs: np.ndarray, L: int,
           ridge: float = DEFAULT_RIDGE, window: str | None = None,
           smooth: bool = False) -> SHModel:
    """Fit SH coefficients to baked radiance.

    Parameters
    ----------
    values : (V, D, C) float32 or float64, radiance ``R[v, d]``; unbaked entries ignored
    mask : (V, D) bool, True where baked
    dirs : (D, 3) unit directions
    L : int, SH order (``K = (L+1)**2`` coefficients)
    ridge : float > 0, ridge ``lam`` (module docstring)
    window : None or ``'lanczos'``, sigma factors applied to the fitted coefficients
    smooth : bool, the smoothness penalty instead of the ridge (module docstring)

    Returns
    -------
    SHModel with coeffs (V, C, K) float32; ``model.warnings`` lists (and the module logger
    logs) vertices whose baked directions were fewer than ``K`` (the ridge then is at
    least ``UNDERDETERMINED_RIDGE``) and vertices with none (coefficients zero).

    Raises
    ------
    ValueError
        bad shapes, NaN/inf in a baked entry, a ridge <= 0 or an unknown window.
    """
    return fit_sh_orders(values, mask, dirs, [L], ridge=ridge, window=window, smooth=smooth)[L]


def fit_sh_orders(values: np.ndarray, mask: np.ndarray, dirs: np.ndarray, orders,
                  ridge: float = DEFAULT_RIDGE, window: str | None = None,
                  smooth: bool = False, normals: dict | None = None) -> dict:
    """:func:`fit_sh` at several orders at once, for little more than the cost of the highest.

    The normal matrix of order ``L'`` is the leading block of that of order ``L`` (the SH
    are ordered by band), and so is the right-hand side ``w B_S^T R``; so each mask group
    needs one Gram matrix (built from the previous group's by the directions where the masks
    differ) and one product with the baked values at the highest order, then one small solve
    per order.

    Parameters
    ----------
    values, mask, dirs, ridge, window, smooth : as :func:`fit_sh` (the penalty's weights of
        the orders' common coefficients are the same, so each is the leading block of the
        highest order's)
    orders : iterable of int, SH orders ``L``
    normals : optional dict, filled with the float32 normal matrix at the highest order of
        each mask group with a baked direction, by the group's index in
        :func:`mask_groups`: what :func:`completion` of the same mask, directions, order,
        ridge and penalty needs (``completion(..., normals=normals)``), so that the Gram
        matrices are not built twice (8 s at SH 1,600 on the Neghip bake)

    Returns
    -------
    dict ``{L: SHModel}``, each as :func:`fit_sh` would return it (warnings included).
    """
    if window not in (None, "lanczos"):
        raise ValueError(f"unknown window {window!r} (None or 'lanczos')")
    if not ridge > 0:
        raise ValueError(f"ridge must be positive, got {ridge}")
    orders = sorted({int(L) for L in orders})
    values = np.asarray(values)
    mask = check_samples(values, mask, dirs)
    basis = sh.sh_basis(dirs, orders[-1])
    weights = penalty_weights(orders[-1], smooth)
    rows, inverse = mask_groups(mask)
    sizes = np.bincount(inverse, minlength=len(rows))
    members = group_members(inverse, len(rows))
    dtype = np.float32 if values.dtype == np.float32 else np.float64
    ks = [(L + 1) ** 2 for L in orders]
    out = {k: np.zeros((values.shape[0], values.shape[2], k), dtype) for k in ks}
    lams = {k: np.zeros(len(rows)) for k in ks}
    w = 4.0 * np.pi / len(basis)
    scratch = np.empty((ks[-1], ks[-1]))
    for g, gram in _group_grams(basis, rows):
        n = int(rows[g].sum())
        for lam, group_ks in _ridge_classes(ks, n, ridge, smooth):
            normal = normal_matrix(gram, w, lam * weights, out=scratch)
            if normals is not None and ks[-1] in group_ks:
                normals[g] = normal.astype(np.float32)
            _solve_group(values, members[g], rows[g], basis, normal, group_ks, out)
            for k in group_ks:
                lams[k][g] = lam
    models = {}
    for L, k in zip(orders, ks):
        if window == "lanczos":
            out[k] *= lanczos_sigma(L)
        model = SHModel(out[k])
        model.warnings = _fit_warnings(L, k, rows.sum(axis=1), sizes, lams[k], smooth)
        for message in model.warnings:
            log.warning(message)
        models[L] = model
    return models


def _ridge_classes(ks, n: int, ridge: float, smooth: bool = False):
    """[(lam, orders' K sharing it)] for a group of ``n`` baked directions (see
    :func:`ridge_projector`: orders with more coefficients than directions get a larger
    ridge, so they cannot share the other orders' factor)."""
    classes: dict[float, list] = {}
    for k in ks:
        classes.setdefault(ridge_for(n, k, ridge, smooth), []).append(k)
    return list(classes.items())


def normal_matrix(gram: np.ndarray, w: float, penalty: np.ndarray,
                  out: np.ndarray | None = None) -> np.ndarray:
    """``w * gram + diag(penalty)``, (K, K) float64, written into ``out`` when given.

    In place: at K = 1,600 a new K x K array here took ten times its arithmetic (18.8 of
    the 70 s SH 1,600 fit of the Neghip bake, FIGURES.md, 2026-12-21 small hours)."""
    out = np.multiply(gram, w, out=out)
    diagonal = np.arange(len(out))
    out[diagonal, diagonal] += penalty
    return out


def _group_grams(basis: np.ndarray, rows: np.ndarray, max_chain: int = 4096):
    """Yield ``(g, B_g^T B_g)`` for every mask row ``g`` with a baked direction; the
    matrix is updated in place for the next row, so it is valid until the next.

    Rows are visited along a greedy nearest-neighbour path (by Hamming distance) and each
    Gram matrix is updated from the previous one by the directions that differ, when fewer
    than the row's own; with more than ``max_chain`` rows they are built directly.
    """
    baked = np.flatnonzero(rows.any(axis=1))
    path = _greedy_path(rows[baked]) if len(baked) <= max_chain else np.arange(len(baked))
    prev, gram = None, None
    for g in baked[path]:
        row = rows[g]
        if prev is not None and np.count_nonzero(row != prev) < row.sum():
            add, rem = basis[row & ~prev], basis[prev & ~row]
            gram += add.T @ add
            gram -= rem.T @ rem
        else:
            gram = basis[row].T @ basis[row]
        prev = row
        yield g, gram


def _greedy_path(rows: np.ndarray) -> np.ndarray:
    """Order of ``rows`` (G, D) bool: from row 0, always to the nearest unvisited row."""
    r = rows.astype(np.float32)
    dist = r @ (1.0 - r).T + (1.0 - r) @ r.T
    path = [0]
    dist[:, 0] = np.inf
    for _ in range(1, len(rows)):
        nxt = int(dist[path[-1]].argmin())
        dist[:, nxt] = np.inf
        path.append(nxt)
    return np.array(path, dtype=np.int64)


def _solve_group(values, idx, row, basis, normal, ks, out):
    """Coefficients of the vertices ``idx`` (sharing mask ``row``) at every order in ``ks``.

    ``normal`` is the row's normal matrix at the highest order (:func:`normal_matrix`),
    whose leading blocks are the lower orders'; ``out[k][idx]`` is written.
    numpy's LAPACK only: scipy's links its own BLAS, whose threads fight numpy's.
    """
    kmax = max(ks)
    cols = np.flatnonzero(row)
    b = basis[cols, :kmax]
    c = values.shape[2]
    for start in range(0, len(idx), CHUNK):
        ci = idx[start:start + CHUNK]
        # float64: rounding in the right-hand side is amplified up to 1 / lam by the solve;
        # gathered direction-major, so that the product is (K, n * C) as the solve takes it
        x = values[ci[None, :], cols[:, None]].astype(np.float64).reshape(len(cols), -1)
        rhs = b.T @ x
        rhs *= 4.0 * np.pi / len(basis)
        for k in ks:
            coef = np.linalg.solve(normal[:k, :k], rhs[:k])
            out[k][ci] = coef.T.reshape(len(ci), c, k)


def completion(mask: np.ndarray, dirs: np.ndarray, L: int, ridge: float = DEFAULT_RIDGE,
               smooth: bool = False, normals: dict | None = None,
               quadrature_tolerance: float = QUADRATURE_TOLERANCE):
    """The E step of fitting a model to order-``L`` coefficients on baked directions only.

    For a vertex with ridge fit ``x`` (:func:`fit_sh`) and a model's estimate ``x_hat``, the
    SH fit of the baked values where baked and of ``x_hat``'s function everywhere else is
    ``x_hat + A^-1 A_g (x - x_hat) = x - A^-1 (A - A_g) (x - x_hat)``, with
    ``A_g = w B_g^T B_g + lam W`` the normal matrix of the vertex's mask (``W`` the penalty's
    weights, :func:`penalty_weights`) and ``A`` that of all directions; ``A - A_g`` is that of
    the directions it was not baked in (but for the ridges' difference), so that a vertex
    baked in all of them comes back as its fit ``x`` whatever ``A^-1`` is taken to be.
    Alternating it with the model's fit (expectation-maximisation) makes the model fit the
    baked directions and ignore the ridge's extrapolation to directions the vertex never faces.

    Parameters
    ----------
    mask : (V, D) bool; dirs : (D, 3); L, ridge, smooth : those of the fit of ``x``
    normals : optional, the groups' normal matrices that :func:`fit_sh_orders` filled in
        fitting ``x`` (order ``L`` its highest, with the same mask, directions, ridge and
        penalty: the caller's to ensure, as they are not checked), taken over: moved out of
        the dict, which is left empty, and each turned into ``A - A_g`` in place (no second
        2.6 GB at SH 1,600 on Neghip); if None or empty, built on first use
    quadrature_tolerance : float, where ``A`` is within it of its diagonal
        (:func:`quadrature_error`: the directions are nearly a quadrature of the order's SH
        products) ``A^-1`` is taken as ``diag(A)^-1``, which changes the completion by about
        that fraction and saves a K x K product a vertex. On Neghip's 4,000 directions at
        SH 1,600 it changed the completion by 0.4 % and the 1.2 KB mode's held-out PSNR by
        4e-5 dB, and its clustered PCA's 5 rounds took 48-53 s against 69-70 s. 0: exact.

    Returns
    -------
    function ``complete(x, x_hat, rows=slice(None)) -> (n, C, K) float32`` of two (n, C, K)
    arrays, the vertices ``rows`` (a slice of the mask's) in order
    """
    mask = np.asarray(mask, dtype=bool)
    basis = sh.sh_basis(dirs, L)
    k = basis.shape[1]
    w = 4.0 * np.pi / len(basis)
    weights = penalty_weights(L, smooth)
    full = normal_matrix(basis.T @ basis, w, ridge * weights)
    diagonal = quadrature_error(full) <= quadrature_tolerance
    full_inv = (1.0 / np.diag(full) if diagonal else np.linalg.inv(full)).astype(np.float32)
    full32 = full.astype(np.float32)
    group_rows, inverse = mask_groups(mask)
    # A - A_g of each group, float32, by the group's index: the matrices given become these
    complements = dict(normals or {})
    if normals is not None:
        normals.clear()
    for normal in complements.values():
        np.subtract(full32, normal, out=normal)

    def complement(g: int) -> np.ndarray:
        if g not in complements:       # a group with no baked direction: its penalty alone
            unbaked = ridge_for(0, k, ridge, smooth) * weights
            complements[g] = full32 - np.diag(unbaked.astype(np.float32))
        return complements[g]

    def complete(x, x_hat, rows=slice(None)):
        shape = np.shape(x)
        x = np.asarray(x, np.float32)
        r = (x - np.asarray(x_hat, np.float32)).reshape(-1, k)
        if not complements:            # as from fit_sh_orders' float32 matrices
            scratch = np.empty((k, k))
            for g, gram in _group_grams(basis, group_rows):
                lam = ridge_for(group_rows[g].sum(), k, ridge, smooth)
                complements[g] = full32 - normal_matrix(gram, w, lam * weights,
                                                        scratch).astype(np.float32)
        out = np.empty_like(r)
        groups = inverse[rows]
        for g, members in enumerate(group_members(groups, len(group_rows))):
            if len(members):
                idx = (shape[1] * members[:, None] + np.arange(shape[1])).ravel()
                out[idx] = r[idx] @ complement(g)
        if diagonal:
            out *= full_inv
        else:
            out = out @ full_inv
        return x - out.reshape(shape)

    return complete


def quadrature_error(normal: np.ndarray) -> float:
    """How far a normal matrix is from its diagonal: ``|A - diag(A)|_F / |A|_F``.

    For a vector ``v`` of random direction this is about ``|(A - diag(A)) v| / |A v|``, the
    relative error of ``diag(A)^-1`` as ``A^-1``. For the normal matrix over all of a bake's
    directions it says how well they integrate the products of the order's SH (0 for an
    exact quadrature)."""
    normal = np.asarray(normal)
    off = normal - np.diag(np.diag(normal))
    return float(np.linalg.norm(off) / np.linalg.norm(normal))


def heldout_psnr(model, heldout_values: np.ndarray, heldout_mask: np.ndarray,
                 heldout_dirs: np.ndarray, mix: np.ndarray | None = None) -> float:
    """:func:`metrics.psnr` of ``model`` against held-out samples (V, H, C) / (V, H); with
    ``mix`` (C', C) the model's channels are mixed first (``Model.mix_channels``)."""
    if mix is not None:
        model = model.mix_channels(mix)
    return metrics.psnr(model.evaluate_set(heldout_dirs), heldout_values, heldout_mask)


def auto_order(values, mask, dirs, heldout_values, heldout_mask, heldout_dirs,
               tolerance_db: float, orders=DEFAULT_ORDERS, ridge: float = DEFAULT_RIDGE,
               mix: np.ndarray | None = None):
    """The fewest SH coefficients whose held-out PSNR is at least ``tolerance_db``.

    Parameters
    ----------
    values, mask, dirs : as :func:`fit_sh`, the training bake
    heldout_values : (V, H, C), heldout_mask : (V, H) bool, heldout_dirs : (H, 3)
    tolerance_db : float, required held-out PSNR in dB
    orders : coefficient counts ``K`` to try (squares), tried in increasing order
    mix : optional (C, C') channel mix applied to each fitted model before it is measured
        (editable-colours bakes: element channels to RGBA, ``heldout_values`` then RGBA)

    Returns
    -------
    model : SHModel, the first order that meets the tolerance, else the largest tried (its
        ``warnings`` then say the tolerance was not met)
    table : list of (K, psnr_db) for every order tried
    """
    table = []
    for k in sorted(orders):
        model = fit_sh(values, mask, dirs, sh.sh_order(k), ridge=ridge)
        table.append((k, heldout_psnr(model, heldout_values, heldout_mask, heldout_dirs, mix)))
        if table[-1][1] >= tolerance_db:
            return model, table
    message = (f"no SH order met {tolerance_db:g} dB on the held-out directions; best was "
               f"{max(p for _, p in table):.2f} dB; using K={table[-1][0]}")
    log.warning(message)
    model.warnings.append(message)
    return model, table
