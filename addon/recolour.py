"""Fast recolouring of the surface for a view: the numpy hot path of the live preview.

All numpy. A :class:`Recolourer` wraps a radiance model (``models.SHModel``,
``pca.PCAModel``, ``interp.InterpModel`` or anything with ``evaluate(dirs)``) and returns the
premultiplied RGBA of every vertex for one direction shared by all vertices (orthographic
view) or one direction per vertex (perspective), exactly what ``model.evaluate`` returns, in
less time:

- SH, one direction: the basis ``Y(d)`` (K,) is evaluated once, then one matrix-vector
  product with the coefficients laid out ``(K, V*C)`` (a copy made once; BLAS reads it
  contiguously, 0.1 ms at 49 and 6.5 ms at 400 coefficients on 16k vertices here, against 9 ms
  for the model's own ``(V, C, K)`` layout at 400). The copy is skipped above
  ``TRANSPOSED_COPY_LIMIT`` bytes.
- SH, per-vertex directions: the basis of every vertex (V, K) once, then a row-wise dot with
  ``np.einsum('vck,vk->vc')`` (no (V, C, K) temporary).
- Clustered PCA, one direction: every cluster's mean and basis projected onto ``Y(d)``
  (Q x (M+1) x C numbers), then per vertex its cluster's projected mean plus ``M`` weights
  dotted with its cluster's projected basis.
- Interpolated, one direction: the containing triangle and weights are found once; each
  vertex is a weighted sum of three stored samples.
- PCA, per-vertex directions: per-vertex SH coefficients are rebuilt from the clusters once
  (cached, ``V*C*K`` floats, laid out (C, K, V)), then one row-wise dot with the basis rows
  (K, V).
- Both per-vertex paths run one block of vertices per core on a thread pool
  (:func:`vertex_blocks`; numpy releases the GIL): on Neghip's 16,650 vertices and 2 cores,
  ``pca256x16sh900`` takes 26-30 ms against 47-53 ms in one thread, SH 400 13 against 37 ms.
- SH per-vertex basis: :func:`sh_basis_rows`, float32, in place, (K, V); the basis of one
  direction: :func:`sh_basis_one`, Python floats (no numpy call per band).
- Anything else (and interpolated with per-vertex directions) calls ``model.evaluate``.

Directions (ARCHITECTURE.md) point from the surface towards the viewer, world space:
perspective ``d_v = normalize(eye - p_v)``, orthographic ``d = `` the view's backward axis.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np

from . import sh

#: Largest transposed coefficient copy (bytes) the SH fast path keeps for one direction.
TRANSPOSED_COPY_LIMIT = 512 * 2 ** 20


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


def sh_basis32(dirs: np.ndarray, L: int) -> np.ndarray:
    """``sh.sh_basis`` as float32 (one direction (K,) or per-vertex (V, K))."""
    return sh.sh_basis(dirs, L).astype(np.float32)


@lru_cache(maxsize=None)
def _scalar_constants(L: int) -> tuple:
    """Per band ``l``: ((a, a*b) per m < l-1, sqrt(2l+1), the sectoral factor)."""
    bands = []
    for l in range(L + 1):
        ab = []
        for m in range(l - 1):
            a = math.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
            b = math.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
            ab.append((a, a * b))
        bands.append((tuple(ab), math.sqrt(2.0 * l + 1.0),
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


@lru_cache(maxsize=None)
def _recurrence_constants(L):
    """Per band ``l``: the ``a`` and ``a*b`` factors of ``sh._legendre_rows`` (float32 columns)."""
    out = []
    for l in range(L + 1):
        m = np.arange(max(l - 1, 0), dtype=np.float64)
        if l >= 2:
            a = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
            b = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
        else:
            a = b = np.zeros(0)
        out.append((a.astype(np.float32)[:, None], (a * b).astype(np.float32)[:, None]))
    return out


def sh_basis_rows(d, L):
    """Float32 SH basis of (V, 3) unit directions as rows, shape (K, V).

    The recurrences of ``sh.sh_basis`` vectorised over ``m`` and written in place in float32
    (into preallocated rows; the real basis' sqrt(2) folded into the powers of ``x + iy``):
    about 15x faster than ``sh.sh_basis(...).astype(float32)`` on 16k directions, equal to it
    within 3e-5 up to L = 29.
    """
    d = np.asarray(d, np.float32)
    V = len(d)
    x, y, z = (np.ascontiguousarray(d[:, i]) for i in range(3))
    K = (L + 1) ** 2
    out = np.empty((K, V), np.float32)
    # sqrt(2) Re and Im of (x + iy)^m, m >= 1
    re = np.empty((L + 1, V), np.float32); im = np.empty((L + 1, V), np.float32)
    re[0] = 1.0; im[0] = 0.0
    tmp = np.empty(V, np.float32)
    for m in range(1, L + 1):
        np.multiply(x, re[m - 1], out=re[m]); np.multiply(y, im[m - 1], out=tmp); re[m] -= tmp
        np.multiply(x, im[m - 1], out=im[m]); np.multiply(y, re[m - 1], out=tmp); im[m] += tmp
    re[1:] *= np.float32(np.sqrt(2.0)); im[1:] *= np.float32(np.sqrt(2.0))
    prev2, prev1, cur, scratch = (np.zeros((L + 1, V), np.float32) for _ in range(4))
    sectoral = 0.5 / np.sqrt(np.pi)
    consts = _recurrence_constants(L)
    for l in range(L + 1):
        if l >= 2:
            a, ab = consts[l]
            n = l - 1
            np.multiply(prev1[:n], z, out=cur[:n])
            cur[:n] *= a
            np.multiply(prev2[:n], ab, out=scratch[:n])
            cur[:n] -= scratch[:n]
        if l >= 1:
            np.multiply(z, np.float32(np.sqrt(2.0 * l + 1.0)) * prev1[l - 1], out=cur[l - 1])
            sectoral *= np.sqrt((2.0 * l + 1.0) / (2.0 * l))
        cur[l] = sectoral
        c = l * l + l
        out[c] = cur[0]
        if l:
            np.multiply(cur[1:l + 1], re[1:l + 1], out=out[c + 1:c + l + 1])
            np.multiply(cur[1:l + 1], im[1:l + 1], out=out[c - l:c][::-1])
        prev2, prev1, cur = prev1, cur, prev2
    return out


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
    """The fastest evaluation of ``model`` this module knows; same values as ``model.evaluate``.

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
            self._weights_sorted = np.ascontiguousarray(model.weights[self._order])
        elif self.kind == "interp":
            self.n_vertices, _, self.channels = model.samples.shape
        elif self.kind == "sparse":
            # the base by its own fastest path, the samples' correction added
            self._base = Recolourer(model.base)
            self.n_vertices, self.channels = self._base.n_vertices, model.values.shape[1]
            self.stored_values = self._base.stored_values + int(model.values.size)
        else:
            self.n_vertices = int(getattr(model, "n_vertices"))

    # ------------------------------------------------------------------ shared direction
    def _sh_one(self, d: np.ndarray) -> np.ndarray:
        y = sh_basis_one(d, self.order)
        if self._coeffs_t is not None:
            return (y @ self._coeffs_t).reshape(self.n_vertices, self.channels)
        return (self.model.coeffs.reshape(-1, self.K) @ y).reshape(self.n_vertices, self.channels)

    def _pca_one(self, d: np.ndarray) -> np.ndarray:
        m = self.model
        y = sh_basis_one(d, self.order)
        # one matrix-vector product each (a stacked matmul calls BLAS once per (C, K) slice)
        means = (m.means.reshape(-1, y.size) @ y).reshape(m.means.shape[:2])     # (Q, C)
        bases = (m.bases.reshape(-1, y.size) @ y).reshape(m.bases.shape[:3])     # (Q, M, C)
        ws = self._weights_sorted
        sorted_out = np.empty((self.n_vertices, self.channels), np.float32)
        for q in range(len(means)):
            a, b = self._bounds[q], self._bounds[q + 1]
            if b > a:
                np.matmul(ws[a:b], bases[q], out=sorted_out[a:b])
                sorted_out[a:b] += means[q]
        out = np.empty_like(sorted_out)
        out[self._order] = sorted_out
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

    # --------------------------------------------------------------- per-vertex directions
    def _sh_per_vertex(self, d: np.ndarray) -> np.ndarray:
        coeffs = self.model.coeffs
        out = np.empty((self.n_vertices, self.channels), np.float32)

        def block(_, s):
            b = np.ascontiguousarray(sh_basis_rows(d[s], self.order).T)    # (n, K)
            np.einsum("vck,vk->vc", coeffs[s], b, out=out[s])

        map_blocks(block, vertex_blocks(self.n_vertices))
        return out

    def _pca_per_vertex(self, d: np.ndarray) -> np.ndarray:
        """Per-vertex SH coefficients rebuilt once from the clusters, laid out (C, K, V) so
        that each vertex block (:func:`vertex_blocks`) meets its basis rows (K, n) without
        transposing either."""
        if self._pca_coeffs is None:
            m = self.model
            v, c, k = len(m.weights), m.means.shape[1], m.means.shape[2]
            if v * c * k * 4 > TRANSPOSED_COPY_LIMIT:
                return np.asarray(m.evaluate(d), dtype=np.float32)
            x = np.empty((c, k, v), np.float32)
            for q in range(len(m.means)):
                idx = m.members[q]
                if len(idx):
                    x[:, :, idx] = (m.means[q] + np.einsum(
                        "nm,mck->nck", m.weights[idx], m.bases[q])).transpose(1, 2, 0)
            self._pca_coeffs = x
        out = np.empty((self.channels, self.n_vertices), np.float32)

        def block(_, s):
            rows = sh_basis_rows(d[s], self.order)                     # (K, n)
            np.einsum("ckv,kv->cv", self._pca_coeffs[:, :, s], rows, out=out[:, s])

        map_blocks(block, vertex_blocks(self.n_vertices))
        return np.ascontiguousarray(out.T)

    def colours(self, dirs: np.ndarray) -> np.ndarray:
        """Premultiplied RGBA (V, C) float32 towards ``dirs`` (3,) or (V, 3) unit vectors."""
        d = np.asarray(dirs, dtype=np.float64)
        if d.shape != (3,) and d.shape != (self.n_vertices, 3):
            raise ValueError(f"dirs must be (3,) or ({self.n_vertices}, 3), got {d.shape}")
        if self.kind == "sparse":
            out = np.array(self._base.colours(d), np.float32)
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
            return self._sh_per_vertex(d)
        elif self.kind == "pca":
            return self._pca_per_vertex(d)
        return np.asarray(self.model.evaluate(d), dtype=np.float32)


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
        self._last = None                        # (dirs, channels) of the last call
        self.set_colours(colours)

    def set_colours(self, colours) -> None:
        """Mix with these element colours (E, 3) from now on."""
        from .element_colours import mix_matrix

        self.colours_now = tuple(map(tuple, np.asarray(colours, np.float64).tolist()))
        self.matrix = mix_matrix(colours)

    def channels(self, dirs: np.ndarray) -> np.ndarray:
        """(V, E + 1) element channels towards ``dirs``, kept for the same ``dirs`` again."""
        d = np.asarray(dirs, dtype=np.float64)
        if self._last is not None and self._last[0].shape == d.shape and \
                np.array_equal(self._last[0], d):
            return self._last[1]
        out = self.inner.colours(d)
        self._last = (d.copy(), out)
        return out

    def colours(self, dirs: np.ndarray) -> np.ndarray:
        """Premultiplied RGBA (V, 4) float32 towards ``dirs`` (3,) or (V, 3)."""
        return self.channels(dirs) @ self.matrix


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
