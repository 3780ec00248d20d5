"""Fast recolouring of the surface for a view: the numpy hot path of the live preview.

All numpy. A :class:`Recolourer` wraps a radiance model (``models.SHModel``,
``pca.PCAModel``, ``interp.InterpModel`` or anything with ``evaluate(dirs)``) and returns the
premultiplied RGBA of every vertex for one direction shared by all vertices (orthographic
view) or one direction per vertex (perspective), what ``model.evaluate`` returns (exactly, but
for the tabulated path below), in less time:

- SH, one direction: the basis ``Y(d)`` (K,) is evaluated once, then one matrix-vector
  product with the coefficients laid out ``(K, V*C)`` (a copy made once; BLAS reads it
  contiguously, 0.1 ms at 49 and 6.5 ms at 400 coefficients on 16k vertices here, against 9 ms
  for the model's own ``(V, C, K)`` layout at 400). The copy is skipped above
  ``TRANSPOSED_COPY_LIMIT`` bytes.
- SH, per-vertex directions: the basis of every vertex (V, K) once, then a row-wise dot with
  ``np.einsum('vck,vk->vc')`` (no (V, C, K) temporary). From ``CULL_MIN_COEFFICIENTS`` on,
  only the vertices of the triangles that face the eye (:func:`facing_vertices`): the only
  ones a closed surface shows.
- Clustered PCA, one direction: every cluster's mean and basis projected onto ``Y(d)``
  (Q x (M+1) x C numbers), then per vertex its cluster's projected mean plus ``M`` weights
  dotted with its cluster's projected basis, one matrix-vector product a cluster and
  channel. From SH order 35 the projection reads the means and bases tabulated over the
  polar angle (:mod:`.polar`, up to ``POLAR_TABLE_LIMIT`` bytes): not ``model.evaluate``'s
  values exactly but within its interpolation error (on the Neghip bake's ``pca256x26sh1600``
  0.0014 dB of held-out PSNR), at about a third of the memory traffic.
- Interpolated, one direction: the containing triangle and weights are found once; each
  vertex is a weighted sum of three stored samples.
- PCA, per-vertex directions: per-vertex SH coefficients are rebuilt from the clusters once
  (cached up to ``PCA_CACHE_LIMIT`` bytes, ``V*C*K`` floats with the vertices in cluster
  order, laid out (K, C, n) a block of vertices (:func:`vertex_blocks`), the rows of each
  band reordered and scaled (:func:`scaled_layout`) so that its basis takes fewer numpy
  calls, a few matrix products a cluster), then dotted with the basis one band at a time
  (:func:`sh_dot_rows`, no (K, V) basis in memory).
- Both per-vertex paths run one block of vertices per core on a thread pool
  (:func:`vertex_blocks`; numpy releases the GIL): on Neghip's 16,650 vertices and 2 cores,
  ``pca256x16sh900`` takes 26-30 ms against 47-53 ms in one thread, SH 400 13 against 37 ms.
- SH per-vertex basis: :func:`sh_basis_rows`, float32, in place, (K, V); the basis of one
  direction: :func:`sh_basis_one`, Python floats (no numpy call per band).
- Interpolated, per-vertex directions: each seen vertex's direction located on the grid, its
  three samples blended.
- Anything else calls ``model.evaluate``.

Directions (ARCHITECTURE.md) point from the surface towards the viewer, world space:
perspective ``d_v = normalize(eye - p_v)``, orthographic ``d = `` the view's backward axis.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np

from . import polar, sh

#: Largest transposed coefficient copy (bytes) the SH fast path keeps for one direction.
TRANSPOSED_COPY_LIMIT = 512 * 2 ** 20
#: Largest cache of rebuilt coefficients (bytes) the clustered PCA's per-vertex path keeps:
#: the refined Neghip mesh's ``pca256x60sh1600`` (70,165 vertices) needs 1.8 GB, and
#: without it each perspective recolour calls ``model.evaluate`` (FIGURES.md, 2026-12-18).
PCA_CACHE_LIMIT = 2 * 2 ** 30
#: Largest table of a clustered PCA's bases over the polar angle (bytes) its one-direction
#: path keeps (:mod:`.polar`): the Neghip ``pca256x26sh1600``'s takes 701 MB, the refined
#: mesh's ``pca256x60sh1600`` would take 1.62 GB.
POLAR_TABLE_LIMIT = 1 * 2 ** 30


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def camera_directions(camera_to_world: np.ndarray, positions: np.ndarray | None,
                      perspective: bool) -> np.ndarray:
    """View directions of a camera (or viewport) for every vertex.

    Parameters
    ----------
    camera_to_world : (4, 4) matrix of the camera (columns: right, up, backward, eye)
    positions : (V, 3) world-space vertex positions (needed for perspective)
    perspective : bool

    Returns
    -------
    (V, 3) float64 ``normalize(eye - p_v)`` for perspective, else (3,) the backward axis.
    """
    m = np.asarray(camera_to_world, dtype=np.float64)
    if not perspective:
        return normalize(m[:3, 2])
    eye = m[:3, 3]
    return normalize(eye[None, :] - np.asarray(positions, dtype=np.float64))


def view_directions(view_matrix: np.ndarray, positions: np.ndarray | None,
                    perspective: bool) -> np.ndarray:
    """Same as :func:`camera_directions` for a world-to-view matrix (``RegionView3D.view_matrix``)."""
    return camera_directions(np.linalg.inv(np.asarray(view_matrix, np.float64)), positions,
                             perspective)


def triangle_planes(triangles: np.ndarray, positions: np.ndarray,
                    mirrored: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Front normals (T, 3), unnormalised, and first corners (T, 3) of ``triangles``.

    ``triangles``: (T, 3) vertex indices, counter-clockwise seen from their front (as Blender
    winds them); ``positions``: (V, 3) world space; ``mirrored``: the object's matrix has a
    negative determinant (Blender then draws the other winding as front).
    """
    tri = np.asarray(triangles, dtype=np.intp)
    p = np.asarray(positions, dtype=np.float64)
    corners = p[tri[:, 0]]
    normals = np.cross(p[tri[:, 1]] - corners, p[tri[:, 2]] - corners)
    return (-normals if mirrored else normals), corners


#: Largest share of open edges (:func:`open_edge_share`) of a surface that the perspective
#: recolour treats as closed: marching cubes leaves a few (18 of Neghip's 99,864 directed
#: edges, 0.02 %), through which a back face may show stale colours over a few pixels.
MAX_OPEN_EDGE_SHARE = 1e-3


def open_edge_share(triangles: np.ndarray) -> float:
    """Share of the directed edges of ``triangles`` (T, 3) not met exactly once in each
    direction: 0 for a closed, consistently wound surface (every point of it seen from
    outside lies behind a front face first), 1 for no triangles."""
    tri = np.asarray(triangles, dtype=np.int64)
    if not len(tri):
        return 1.0
    a, b = tri.ravel(), np.roll(tri, -1, axis=1).ravel()
    n = int(tri.max()) + 1
    forward, backward = np.sort(a * n + b), np.sort(b * n + a)
    repeated = np.zeros(len(forward), dtype=bool)
    repeated[1:] = forward[1:] == forward[:-1]
    repeated[:-1] |= repeated[1:]
    at = np.minimum(np.searchsorted(backward, forward), len(backward) - 1)
    open_ = repeated | (backward[at] != forward)
    return float(np.count_nonzero(open_)) / len(forward)


def facing_vertices(triangles: np.ndarray, normals: np.ndarray, corners: np.ndarray,
                    eye: np.ndarray, n_vertices: int) -> np.ndarray:
    """(V,) bool: the vertices of the triangles whose front faces ``eye`` (world space).

    On a closed surface (:func:`open_edge_share`) seen from outside, drawn with back faces culled
    (the display material) or only its front-most layer (Cycles' first hit), no other
    vertex touches a pixel: the per-vertex recolour may skip them.
    ``normals``, ``corners``: :func:`triangle_planes`.
    """
    to_eye = np.asarray(eye, dtype=np.float64)[None, :] - corners
    front = np.einsum("ti,ti->t", normals, to_eye) > 0.0
    seen = np.zeros(n_vertices, dtype=bool)
    seen[np.asarray(triangles)[front].ravel()] = True
    return seen


def sh_basis32(dirs: np.ndarray, L: int) -> np.ndarray:
    """``sh.sh_basis`` as float32 (one direction (K,) or per-vertex (V, K))."""
    return sh.sh_basis(dirs, L).astype(np.float32)


@lru_cache(maxsize=None)
def _scalar_constants(L: int) -> tuple:
    """Per band ``l``: ((a, a*b) per m < l-1, sqrt(2l+1), the sectoral factor)."""
    bands = []
    for l in range(L + 1):
        a, b = (f[:max(l - 1, 0)] for f in sh.legendre_factors(l))
        bands.append((tuple(zip(a.tolist(), (a * b).tolist())), math.sqrt(2.0 * l + 1.0),
                      math.sqrt((2.0 * l + 1.0) / (2.0 * l)) if l else 1.0))
    return tuple(bands)


def sh_basis_one(d, L: int) -> np.ndarray:
    """``sh.sh_basis`` of one unit direction as float32 (K,), in Python floats.

    The same recurrences as ``sh.sh_basis``; one recolour needs one basis, and numpy's
    per-call cost made it the largest fixed cost of a recolour: 9 us against 127 us at L = 6,
    51 against 413 us at L = 19 (equal within 6e-8 up to L = 29).
    """
    x, y, z = float(d[0]), float(d[1]), float(d[2])
    re, im = [1.0], [0.0]
    for _ in range(L):
        r, i = re[-1], im[-1]
        re.append(x * r - y * i)
        im.append(x * i + y * r)
    out = [0.0] * ((L + 1) ** 2)
    prev2, prev1 = [], []
    sectoral = 0.5 / math.sqrt(math.pi)
    s2 = math.sqrt(2.0)
    for l, (ab, root, sectoral_step) in enumerate(_scalar_constants(L)):
        cur = [a * z * prev1[m] - a_b * prev2[m] for m, (a, a_b) in enumerate(ab)]
        if l >= 1:
            cur.append(z * root * prev1[l - 1])
            sectoral *= sectoral_step
        cur.append(sectoral)
        c = l * l + l
        out[c] = cur[0]
        for m in range(1, l + 1):
            q = cur[m] * s2
            out[c + m] = q * re[m]
            out[c - m] = q * im[m]
        prev2, prev1 = prev1, cur
    return np.array(out, np.float32)


def _azimuthal_powers(x: np.ndarray, y: np.ndarray, L: int) -> np.ndarray:
    """(2, L + 1, V) float32: ``sqrt(2)`` times the real, then the imaginary parts of
    ``(x + iy)^m`` (1 and 0 at ``m = 0``), for (V,) float32 ``x``, ``y``.

    By doubling in complex64 (powers ``k+1..2k`` from ``1..k`` times the ``k``-th): 7 numpy
    calls at L = 39 instead of 234, 0.46 against 0.85 ms on 8,325 directions here.
    """
    w = np.empty((L + 1, len(x)), np.complex64)
    w[0] = 1.0
    if L:
        w[1].real, w[1].imag = x, y
    k = 1
    while k < L:
        n = min(k, L - k)
        np.multiply(w[1:1 + n], w[k], out=w[k + 1:k + 1 + n])
        k += n
    out = np.empty((2, L + 1, len(x)), np.float32)
    out[0, 0], out[1, 0] = 1.0, 0.0
    s = np.float32(np.sqrt(2.0))
    np.multiply(w.real[1:], s, out=out[0, 1:])
    np.multiply(w.imag[1:], s, out=out[1, 1:])
    return out


#: Highest SH order of :func:`scaled_layout`: its scales reach 2.9e29 there (float32 ends at
#: 3.4e38, near L = 130) and the scaled basis stays above float32's smallest normal numbers.
SCALED_MAX_ORDER = 100


@lru_cache(maxsize=None)
def scaled_layout(L: int) -> tuple[np.ndarray, np.ndarray, list]:
    """The row layout of :func:`sh_dot_rows`' coefficients: ``(order, scale, betas)``.

    With ``P_lm = c_lm Q_lm`` (``c_mm`` the sectoral factor, ``c_lm = a_lm c_(l-1)m``) the
    Legendre recurrence loses a product a step, ``Q_lm = z Q_(l-1)m - beta_lm Q_(l-2)m``, and
    ``Q_mm = 1`` needs none. Band ``l`` holds ``m = 0``, then ``m = 1..l`` (cosines), then
    ``m = -1..-l`` (sines), so that both azimuthal products are one.

    Returns
    -------
    order : (K,) int, the standard SH index of each row
    scale : (K,) float64, ``c_l|m|`` of each row (up to 1.2e11 at L = 39: float32 holds it)
    betas : per band ``l``, (l, 1) float32 ``beta_lm`` for ``m < l`` (0 at ``m = l - 1``)

    Raises
    ------
    ValueError
        above ``SCALED_MAX_ORDER``.
    """
    if L > SCALED_MAX_ORDER:
        raise ValueError(f"SH order {L} is above the scaled layout's {SCALED_MAX_ORDER}")
    c = np.zeros((L + 1, L + 1))
    sectoral = 0.5 / np.sqrt(np.pi)
    order, scale, betas = [], [], []
    for l in range(L + 1):
        a, b = sh.legendre_factors(l)
        if l:
            sectoral *= np.sqrt((2.0 * l + 1.0) / (2.0 * l))
            c[l, :l] = a * c[l - 1, :l]
        c[l, l] = sectoral
        m = np.arange(1, l + 1)
        order += [l * l + l, *(l * l + l + m), *(l * l + l - m)]
        scale += [c[l, 0], *c[l, 1:l + 1], *c[l, 1:l + 1]]
        beta = b * c[l - 2, :l] / c[l - 1, :l] if l >= 2 else np.zeros(l)
        betas.append(beta.astype(np.float32)[:, None])
    return np.array(order), np.array(scale), betas


def to_scaled_layout(coeffs: np.ndarray, L: int) -> np.ndarray:
    """Coefficients with SH index first (K, ...), in :func:`scaled_layout`'s rows (float32)."""
    order, scale, _ = scaled_layout(L)
    return (coeffs[order] * scale.reshape((-1,) + (1,) * (coeffs.ndim - 1))).astype(np.float32)


def _scaled_bands(d, L):
    """Yield ``(l, rows)``: band ``l`` of the SH basis of (V, 3) unit directions in
    :func:`scaled_layout`'s rows divided by its scale, (2l + 1, V) float32, l = 0..L in turn;
    one buffer is reused, so a band is valid until the next.

    Five numpy calls a band, against eight for the standard rows it replaced (on Neghip's
    ``pca256x26sh1600`` 24.8-26.2 against 26.5-27.8 ms a perspective recolour).
    """
    d = np.asarray(d, np.float32)
    V = len(d)
    x, y, z = (np.ascontiguousarray(d[:, i]) for i in range(3))
    powers = _azimuthal_powers(x, y, L)
    # ones: row l of band l's buffer (Q_ll = 1) is never written before band l, and the
    # recurrence reads row l - 1 of band l - 2's (times beta = 0)
    prev2, prev1, cur = (np.ones((L + 1, V), np.float32) for _ in range(3))
    scratch = np.empty((L, V), np.float32)
    buffer = np.empty((2 * L + 1, V), np.float32)
    betas = scaled_layout(L)[2]
    for l in range(L + 1):
        if l:
            np.multiply(prev1[:l], z, out=cur[:l])
            np.multiply(prev2[:l], betas[l], out=scratch[:l])
            cur[:l] -= scratch[:l]
        rows = buffer[:2 * l + 1]
        rows[0] = cur[0]
        if l:
            np.multiply(cur[1:l + 1], powers[:, 1:l + 1], out=rows[1:].reshape(2, l, V))
        yield l, rows
        prev2, prev1, cur = prev1, cur, prev2


def sh_basis_rows(d, L):
    """Float32 SH basis of (V, 3) unit directions as rows, shape (K, V).

    The recurrences of ``sh.sh_basis`` vectorised over ``m`` in float32 (:func:`_scaled_bands`,
    the real basis' sqrt(2) folded into the powers of ``x + iy``), each band scaled back into
    the standard rows: about 15x faster than ``sh.sh_basis(...).astype(float32)`` on 16k
    directions, equal to it within 3e-5 up to L = 39. Above ``SCALED_MAX_ORDER``:
    ``sh.sh_basis`` in float32.
    """
    if L > SCALED_MAX_ORDER:
        return np.ascontiguousarray(sh_basis32(d, L).T)
    scale = scaled_layout(L)[1].astype(np.float32)[:, None]
    out = np.empty(((L + 1) ** 2, len(d)), np.float32)
    for l, rows in _scaled_bands(d, L):
        band = out[l * l:(l + 1) ** 2]              # standard: m = -l..l
        s = scale[l * l:(l + 1) ** 2]
        np.multiply(rows[:l + 1], s[:l + 1], out=band[l:])
        np.multiply(rows[l + 1:], s[l + 1:], out=band[:l][::-1])
    return out


def sh_dot_rows(coeffs: np.ndarray, d, L: int, out: np.ndarray | None = None) -> np.ndarray:
    """``sum_k coeffs[k, :, v] * Y_k(d_v)``, (C, V) float32, for coefficients ``coeffs``
    (K, C, V) in :func:`scaled_layout`'s rows (:func:`to_scaled_layout`) and (V, 3) unit
    directions, one band at a time.

    Same as ``np.einsum('kcv,kv->cv', standard, sh_basis_rows(d, L))`` for the standard
    coefficients, without writing the (K, V) basis and reading it back: at SH 1,600 on
    Neghip's 16,650 vertices (2 cores) 49 against 74 ms a frame (medians of 12).
    """
    out = np.empty((coeffs.shape[1], len(d)), np.float32) if out is None else out
    out[...] = 0.0
    part = np.empty_like(out)
    for l, rows in _scaled_bands(d, L):
        np.einsum("kcv,kv->cv", coeffs[l * l:(l + 1) ** 2], rows, out=part)
        out += part
    return out


#: Fewest SH coefficients a vertex for which the per-vertex path skips the vertices no view
#: shows (:func:`facing_vertices`): below it finding them costs about what it saves (on
#: Neghip's 16,650 vertices about 1 ms; SH 400 then runs at 63-68 against 40-47 frames a
#: second, SH 900 at 22 against 14-16, SH 100-256 level).
CULL_MIN_COEFFICIENTS = 400

#: Bytes of coefficients the SH per-vertex path gathers at a time for the seen vertices
#: (they stay in cache for their dot with the basis).
GATHER_BYTES = 2 ** 20

#: Bytes of rebuilt coefficients the clustered PCA's cache (:meth:`Recolourer._pca_cache`)
#: computes in one matrix product (the product's temporary).
CACHE_PRODUCT_BYTES = 16 * 2 ** 20

#: Fewest vertices in a block of the per-vertex (perspective) paths, which run one block per
#: core (numpy releases the GIL in its loops): below it numpy's per-call cost (the basis
#: recurrence makes about 500 calls at SH 900) outweighs a block's work.
MIN_BLOCK_VERTICES = 4096


def vertex_blocks(n: int) -> list[slice]:
    """Slices covering ``range(n)``: one per core, each of at least ``MIN_BLOCK_VERTICES``
    (one slice for fewer vertices)."""
    count = max(1, min(os.cpu_count() or 1, n // MIN_BLOCK_VERTICES))
    step = -(-n // count) if n else 1
    return [slice(a, min(a + step, n)) for a in range(0, n, step)] or [slice(0, 0)]


@lru_cache(maxsize=1)
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=os.cpu_count() or 1,
                              thread_name_prefix="pvrt-recolour")


def stop_threads() -> None:
    """Shut the per-vertex paths' thread pool down (unregister); the next use starts one."""
    if _pool.cache_info().currsize:
        _pool().shutdown()
        _pool.cache_clear()


def map_blocks(fn, blocks: list[slice]) -> None:
    """Call ``fn(i, blocks[i])`` for every block on the thread pool (in this thread when
    there is one), re-raising the first error."""
    if len(blocks) == 1:
        fn(0, blocks[0])
        return
    for _ in _pool().map(fn, range(len(blocks)), blocks):
        pass


class Recolourer:
    """The fastest evaluation of ``model`` this module knows; the values of ``model.evaluate``
    (a clustered PCA's one direction from SH order 35: within the error of :mod:`.polar`).

    Parameters
    ----------
    model : a radiance model (``kind`` 'sh', 'pca', 'interp', 'sparse' (its base's path
        plus its samples), or any with ``evaluate``)

    Attributes
    ----------
    n_vertices : int
    name : the model's name
    stored_values : int, the model's coefficient, mean, basis and weight values
    """

    def __init__(self, model):
        self.model = model
        self.kind = getattr(model, "kind", "")
        self.name = getattr(model, "name", type(model).__name__)
        self.stored_values = sum(int(np.size(getattr(model, a)))
                                 for a in ("coeffs", "means", "bases", "weights")
                                 if getattr(model, a, None) is not None)
        self._coeffs_t = None
        self._pca_coeffs = None
        self._polar = None                 # False: no table (see _pca_polar_table)
        if self.kind == "sh":
            v, c, k = model.coeffs.shape
            self.n_vertices, self.channels, self.K = v, c, k
            self.order = sh.sh_order(k)
            if v * c * k * 4 <= TRANSPOSED_COPY_LIMIT:
                self._coeffs_t = np.ascontiguousarray(
                    model.coeffs.reshape(v * c, k).T)  # (K, V*C)
        elif self.kind == "pca":
            self.n_vertices = len(model.weights)
            self.channels = model.means.shape[1]
            self.order = model.order
            labels = np.asarray(model.labels, dtype=np.intp)
            # vertices sorted by cluster: each cluster is one contiguous (n, M) @ (M, C)
            self._order = np.argsort(labels, kind="stable")
            self._bounds = np.concatenate(
                [[0], np.cumsum(np.bincount(labels, minlength=len(model.means)))])
            # in cluster order, and a column of ones last (for the cluster's mean)
            v, n_weights = model.weights.shape
            self._weights_sorted = np.ones((v, n_weights + 1), np.float32)
            self._weights_sorted[:, :n_weights] = model.weights[self._order]
            self._unsorted = np.argsort(self._order)       # sorted row of each vertex
        elif self.kind == "interp":
            self.n_vertices, _, self.channels = model.samples.shape
        elif self.kind == "sparse":
            # the base by its own fastest path, the samples' correction added
            self._base = Recolourer(model.base)
            self.n_vertices, self.channels = self._base.n_vertices, model.values.shape[1]
            self.stored_values = self._base.stored_values + int(model.values.size)
        else:
            self.n_vertices = int(getattr(model, "n_vertices"))
        #: Whether per-vertex recolours save work on vertices outside ``seen``.
        self.culls = (self._base.culls if self.kind == "sparse" else self.kind == "interp" or
                      self.kind == "sh" and self.K >= CULL_MIN_COEFFICIENTS)

    # ------------------------------------------------------------------ shared direction
    def _sh_one(self, d: np.ndarray) -> np.ndarray:
        y = sh_basis_one(d, self.order)
        if self._coeffs_t is not None:
            return (y @ self._coeffs_t).reshape(self.n_vertices, self.channels)
        return (self.model.coeffs.reshape(-1, self.K) @ y).reshape(self.n_vertices, self.channels)

    def _pca_one(self, d: np.ndarray) -> np.ndarray:
        m = self.model
        q_count, n_weights, c, k = m.bases.shape
        table = self._pca_polar_table()
        if table is None:
            # one matrix-vector product each (a stacked matmul calls BLAS once per (C, K) slice)
            y = sh_basis_one(d, self.order)
            projected = np.concatenate([m.means.reshape(-1, k) @ y, m.bases.reshape(-1, k) @ y])
        else:
            projected = polar.evaluate(table, d, self.order)
        # each cluster's projected basis and, last, its mean: the weights' column of ones
        bases = np.empty((q_count, c, n_weights + 1), np.float32)
        bases[:, :, :n_weights] = projected[q_count * c:].reshape(
            q_count, n_weights, c).transpose(0, 2, 1)
        bases[:, :, n_weights] = projected[:q_count * c].reshape(q_count, c)
        ws = self._weights_sorted
        sorted_out = np.empty((c, self.n_vertices), np.float32)
        for q in range(q_count):
            a, b = self._bounds[q], self._bounds[q + 1]
            # one product a channel: C matrix-vector products over the same rows (in cache
            # after the first) beat one (n, M) @ (M, C) (Neghip's 1.2 KB mode: 2.6 against
            # 3.3 ms a recolour)
            for channel in range(c):
                np.matmul(ws[a:b], bases[q, channel], out=sorted_out[channel, a:b])
        out = np.empty((self.n_vertices, c), np.float32)
        for channel in range(c):               # gathered from contiguous rows
            out[:, channel] = sorted_out[channel, self._unsorted]
        return out

    def _interp_one(self, d: np.ndarray) -> np.ndarray:
        m = self.model
        tri, w = m.grid.locate(np.asarray(d, np.float64).reshape(1, 3))
        ids = m.grid.triangles[tri[0]]
        w = w[0].astype(np.float32)
        s = m.samples
        out = s[:, ids[0]] * w[0]
        out += s[:, ids[1]] * w[1]
        out += s[:, ids[2]] * w[2]
        return out

    def _pca_polar_table(self) -> np.ndarray | None:
        """The clusters' means (Q * C rows), then their bases (Q * M * C rows), tabulated over
        the polar angle (:mod:`.polar`), built on the first one-direction recolour; None
        below SH order 35 (where a direction from it would not read a third as many numbers
        or fewer, :func:`polar.reads_fewer`) or above ``POLAR_TABLE_LIMIT`` bytes."""
        if self._polar is None:
            m = self.model
            k = m.bases.shape[-1]
            rows = (m.means.size + m.bases.size) // k
            self._polar = False
            if polar.reads_fewer(self.order) and \
                    polar.table_bytes(rows, self.order) <= POLAR_TABLE_LIMIT:
                self._polar = polar.polar_table(
                    np.concatenate([m.means.reshape(-1, k), m.bases.reshape(-1, k)]), self.order)
        return self._polar if self._polar is not False else None

    # --------------------------------------------------------------- per-vertex directions
    def _pca_cache(self) -> tuple[list[slice], list[np.ndarray]] | None:
        """Per-vertex SH coefficients rebuilt once from the clusters, with the vertices in
        cluster order (``_order``): the blocks of :func:`vertex_blocks` and each block's
        coefficients, (K, C, n) float32 (K in :func:`scaled_layout`'s rows), so that a
        band of a block is one contiguous run (at ``pca256x26sh1600``'s size on Neghip
        23-24 against 27-28 ms a product over a (C, K, V) array's columns, FIGURES.md);
        None above ``PCA_CACHE_LIMIT`` bytes or ``SCALED_MAX_ORDER``.

        Every vertex, seen or not: gathering the seen vertices' columns reads as many cache
        lines as all of them (FIGURES.md: in cluster order 84 % of the 16-vertex runs hold a
        seen vertex on Neghip), and the vertex-major layout of :meth:`_sh_per_vertex` needs
        the basis transposed, which costs more than the product (SH 1,600 on Neghip: 7.9
        against 20 recolours a second)."""
        if self._pca_coeffs is None:
            m = self.model
            q_count, n_weights, c, k = m.bases.shape
            v = self.n_vertices
            if v * c * k * 4 > PCA_CACHE_LIMIT or self.order > SCALED_MAX_ORDER:
                return None
            blocks = vertex_blocks(v)
            caches = [np.empty((k * c, s.stop - s.start), np.float32) for s in blocks]
            step = max(1, CACHE_PRODUCT_BYTES // (c * k * 4))
            for q in range(q_count):                 # rows (k, c), k in sh_dot_rows' layout
                basis = to_scaled_layout(m.bases[q].transpose(2, 1, 0), self.order).reshape(
                    k * c, n_weights)
                mean = to_scaled_layout(m.means[q].T, self.order).reshape(k * c, 1)
                for a in range(self._bounds[q], self._bounds[q + 1], step):
                    b = min(a + step, self._bounds[q + 1])
                    for s, x in zip(blocks, caches):          # the run's part in each block
                        lo, hi = max(a, s.start), min(b, s.stop)
                        if lo < hi:
                            part = x[:, lo - s.start:hi - s.start]
                            part[...] = basis @ self._weights_sorted[lo:hi, :n_weights].T
                            part += mean
            self._pca_coeffs = blocks, [x.reshape(k, c, -1) for x in caches]
        return self._pca_coeffs

    def _pca_per_vertex(self, d: np.ndarray) -> np.ndarray | None:
        """Colours (V, C) towards ``d`` (V, 3) from :meth:`_pca_cache` (None without it)."""
        cache = self._pca_cache()
        if cache is None:
            return None
        blocks, coeffs = cache
        d_sorted = d[self._order]
        out = np.empty((self.channels, self.n_vertices), np.float32)

        def block(i, s):
            sh_dot_rows(coeffs[i], d_sorted[s], self.order, out=out[:, s])

        map_blocks(block, blocks)
        colours = np.empty((self.n_vertices, self.channels), np.float32)
        colours[self._order] = out.T
        return colours

    def _sh_per_vertex(self, d: np.ndarray, seen) -> np.ndarray:
        """Colours (V, C) towards ``d`` (V, 3), only for the ``seen`` vertices (all without
        it; the others unset, :meth:`_spread`).

        One block of vertices per core (:func:`vertex_blocks`): its basis (n, K), then a
        row-wise dot with the coefficients; seen ones are gathered ``GATHER_BYTES`` at a
        time, which stay in cache for the dot (the model's (V, C, K) layout keeps each
        vertex's coefficients together: only the seen ones are read).
        """
        coeffs = self.model.coeffs
        ids = None if seen is None else np.flatnonzero(seen)
        n = self.n_vertices if ids is None else len(ids)
        done = np.empty((n, self.channels), np.float32)
        step = max(1, GATHER_BYTES // (coeffs[0].size * coeffs.itemsize))

        def block(_, s):
            rows = sh_basis_rows(d[s] if ids is None else d[ids[s]], self.order)
            b = np.ascontiguousarray(rows.T)                                   # (n, K)
            if ids is None:
                np.einsum("vck,vk->vc", coeffs[s], b, out=done[s])
                return
            for a in range(s.start, s.stop, step):
                z = min(a + step, s.stop)
                np.einsum("vck,vk->vc", coeffs[ids[a:z]], b[a - s.start:z - s.start],
                          out=done[a:z])

        map_blocks(block, vertex_blocks(n))
        return self._spread(done, ids)

    def _interp_per_vertex(self, d: np.ndarray, seen) -> np.ndarray:
        """Colours (V, C) towards ``d`` (V, 3) of the ``seen`` vertices (all without it; the
        others unset, :meth:`_spread`): each located on the direction grid, its three samples blended."""
        m = self.model
        ids = np.arange(self.n_vertices) if seen is None else np.flatnonzero(seen)
        tri, w = m.grid.locate(d[ids])
        done = np.einsum("vjc,vj->vc", m.samples[ids[:, None], m.grid.triangles[tri]],
                         w.astype(np.float32))
        return self._spread(done, None if seen is None else ids)

    def _spread(self, done: np.ndarray, ids) -> np.ndarray:
        """(V, C): the rows ``done`` of vertices ``ids`` (every vertex if None); the other rows
        are left unset, for :meth:`colours` zeroes every row outside ``seen`` once."""
        if ids is None:
            return done
        out = np.empty((self.n_vertices, self.channels), np.float32)
        out[ids] = done
        return out

    def colours(self, dirs: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
        """Premultiplied RGBA (V, C) float32 towards ``dirs`` (3,) or (V, 3) unit vectors.

        ``seen``: (V,) bool, the vertices whose colours are needed (:func:`facing_vertices`);
        the others come back zero. It saves work where :attr:`culls` (per-vertex directions).
        """
        d = np.asarray(dirs, dtype=np.float64)
        if d.shape != (3,) and d.shape != (self.n_vertices, 3):
            raise ValueError(f"dirs must be (3,) or ({self.n_vertices}, 3), got {d.shape}")
        if seen is not None:
            seen = np.asarray(seen, dtype=bool)
            if seen.shape != (self.n_vertices,):
                raise ValueError(f"seen must be ({self.n_vertices},), got {seen.shape}")
        out = self._colours(d, seen)       # a new array each call, whichever the path
        if seen is not None:
            out[~seen] = 0.0                # unset, or computed anyway by the path
        return out

    def _colours(self, d: np.ndarray, seen) -> np.ndarray:
        if self.kind == "sparse":
            out = self._base.colours(d, seen)
            out += self.model.correction(d)
            return out
        if d.ndim == 1:
            if self.kind == "sh":
                return self._sh_one(d)
            if self.kind == "pca":
                return self._pca_one(d)
            if self.kind == "interp":
                return self._interp_one(d)
        elif self.kind == "sh":
            return self._sh_per_vertex(d, seen)
        elif self.kind == "interp":
            return self._interp_per_vertex(d, seen)
        elif self.kind == "pca":
            out = self._pca_per_vertex(d)
            if out is not None:
                return out
        return np.array(self.model.evaluate(d), dtype=np.float32)     # owned: zeroed above


class MixingRecolourer:
    """A :class:`Recolourer` of an editable-colours model's element channels (E + 1), mixed
    into RGBA with the current element colours (:mod:`.element_colours`).

    A camera move costs the element channels' recolour plus one (V, E + 1) @ (E + 1, 4)
    product; a colour change for the last directions only that product (the channels of the
    last call are kept).
    """

    def __init__(self, model, colours):
        self.inner = Recolourer(model)
        self.name = self.inner.name
        self.n_vertices = self.inner.n_vertices
        self.stored_values = self.inner.stored_values
        self.culls = self.inner.culls
        self._last = None                  # (dirs, seen, channels) of the last call
        self.set_colours(colours)

    def set_colours(self, colours) -> None:
        """Mix with these element colours (E, 3) from now on."""
        from .element_colours import mix_matrix

        self.colours_now = tuple(map(tuple, np.asarray(colours, np.float64).tolist()))
        self.matrix = mix_matrix(colours)

    def channels(self, dirs: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
        """(V, E + 1) element channels towards ``dirs`` (of the ``seen`` vertices, as
        :meth:`Recolourer.colours`), kept for the same arguments again."""
        d = np.asarray(dirs, dtype=np.float64)
        if self._last is not None and _same(self._last[0], d) and _same(self._last[1], seen):
            return self._last[2]
        out = self.inner.colours(d, seen)
        self._last = (d.copy(), None if seen is None else np.array(seen, bool), out)
        return out

    def colours(self, dirs: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
        """Premultiplied RGBA (V, 4) float32 towards ``dirs`` (3,) or (V, 3)."""
        return self.channels(dirs, seen) @ self.matrix


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return a.shape == np.shape(b) and np.array_equal(a, b)


def rgba(colours: np.ndarray) -> np.ndarray:
    """(V, 4) C-contiguous float32 from (V, C) colours (C = 3 gets alpha 1, C = 1 grey)."""
    c = np.asarray(colours, dtype=np.float32)
    if c.shape[1] == 4:
        return np.ascontiguousarray(c)
    out = np.ones((len(c), 4), np.float32)
    out[:, :3] = c[:, :3] if c.shape[1] >= 3 else c[:, :1]
    return out


# ------------------------------------------------------------------ packed coefficients
CHANNELS = "rgba"


def packed_attribute_names(K: int, channels: int = 4, prefix: str | None = None) -> list[list[str]]:
    """Names of the colour attributes holding SH coefficients, ``[channel][chunk]``.

    Coefficients are packed channel-major, four per colour attribute:
    ``<prefix>_<c><j>`` holds ``coeffs[:, c, 4j:4j+4]`` (zero-padded).
    """
    prefix = prefix or f"pvrt_sh{K}"
    chunks = -(-K // 4)
    return [[f"{prefix}_{CHANNELS[c]}{j:02d}" for j in range(chunks)] for c in range(channels)]


def pack_coefficients(coeffs: np.ndarray) -> np.ndarray:
    """(V, C, K) coefficients -> (C, chunks, V, 4) float32 for the packed attributes."""
    v, c, k = coeffs.shape
    chunks = -(-k // 4)
    padded = np.zeros((v, c, chunks * 4), np.float32)
    padded[:, :, :k] = coeffs
    return np.ascontiguousarray(padded.reshape(v, c, chunks, 4).transpose(1, 2, 0, 3))


#: Generic attributes a GPU (EEVEE / viewport) material can read. Blender's ``GPU_MAX_ATTR``
#: is 15, but EEVEE 5.0 refuses a material with 15 ("uses too many attributes", magenta);
#: 14 render correctly (measured here, one colour attribute per Attribute node).
GPU_MAX_ATTRIBUTES = 14


def gpu_plan(K: int, channels: int = 4) -> dict:
    """How the GPU per-pixel material fits ``K`` SH coefficients into ``GPU_MAX_ATTRIBUTES``.

    RGB always uses all ``K`` coefficients (``ceil(K/4)`` attributes per channel); alpha
    gets the attributes left over (at most ``ceil(K/4)``) and uses the first
    ``4 * n`` coefficients: the SH basis is orthonormal, so dropping the last coefficients is
    the L2-best truncation of a projection. 9 coefficients: 3+3+3+3 = 12 attributes, alpha
    complete. 16 coefficients: 4+4+4 = 12 for RGB, 2 for alpha (coefficients 0..7: bands 0-1
    and 4 of band 2's 5), 14 in all. Beyond that RGB alone does not fit.

    Returns
    -------
    dict with ``ok`` (bool), ``rgb_chunks``, ``alpha_chunks``, ``alpha_coefficients``,
    ``attributes`` (total), ``message`` (status text for the panel).
    """
    chunks = -(-K // 4)
    rgb = 3 * chunks
    if rgb > GPU_MAX_ATTRIBUTES:
        return {"ok": False, "rgb_chunks": chunks, "alpha_chunks": 0, "alpha_coefficients": 0,
                "attributes": rgb + chunks,
                "message": f"GPU per-pixel mode cannot fit {K} SH coefficients: RGB alone needs "
                           f"{rgb} colour attributes, GPU materials read at most "
                           f"{GPU_MAX_ATTRIBUTES} (use 9 or 16, or the per-vertex SH mode)"}
    alpha = min(chunks, GPU_MAX_ATTRIBUTES - rgb) if channels >= 4 else 0
    alpha_k = min(K, 4 * alpha)
    msg = f"GPU per-pixel SH{K}: {rgb + alpha} of {GPU_MAX_ATTRIBUTES} attributes"
    if channels >= 4 and alpha_k < K:
        msg += f", alpha from {alpha_k} of {K} coefficients"
    return {"ok": True, "rgb_chunks": chunks, "alpha_chunks": alpha, "alpha_coefficients": alpha_k,
            "attributes": rgb + alpha, "message": msg}


def gpu_reference(coeffs: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """What the GPU material computes at ``dirs`` (N, 3) for vertex coefficients (N, C, K)."""
    K = coeffs.shape[2]
    plan = gpu_plan(K, coeffs.shape[1])
    if not plan["ok"]:
        raise ValueError(plan["message"])
    b = sh_basis32(dirs, sh.sh_order(K))
    out = np.einsum("vck,vk->vc", coeffs, b)
    if coeffs.shape[1] >= 4:
        ka = plan["alpha_coefficients"]
        out[:, 3] = np.einsum("vk,vk->v", coeffs[:, 3, :ka], b[:, :ka])
    return out
