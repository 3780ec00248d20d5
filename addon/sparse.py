"""Sparse residual samples: a band-limited base plus the baked samples it misses most.

All numpy. The SH and clustered PCA modes are band-limited (order 29 at most), but radiance
leaving a semi-transparent volume has edges that no low order holds. This mode keeps such a
base model and adds, per vertex, the residual ``r[v, i] = R[v, i] - base(v, i)`` at a few
baked directions ``i``, spread between directions by the hat functions of the baked
directions' spherical Delaunay triangulation (the interpolated mode's barycentric weights,
:class:`.interp.DirectionGrid`):

    R[v, d] ~= base(v, d) + sum_{kept i} r[v, i] w_i(d)

A kept sample is exact at its direction and falls to zero at the neighbouring ones, so the
correction is as sharp as the direction spacing: the mode is not band-limited.

Which samples are kept: the ``N = k V`` largest residual energies ``sum_c r[v, i, c]**2``
over every vertex's baked entries, one threshold for the whole mesh. A vertex whose radiance
the base already holds keeps none; one with sharp detail keeps hundreds; ``k`` is the
average. So the bytes per vertex vary (:meth:`SparseResidualModel.bytes_each`).

Storage (compressed sparse rows, one row per vertex, its directions ascending): ``indptr``
(V + 1) int64 (counted as 32 bits), ``dir_index`` (N,) uint16, ``values`` (N, C) (in a
quantised model at ``SAMPLE_BITS``), the baked directions (D, 3) and the base model's own
arrays. On the Neghip bake the residual's
energy is spread over the hemisphere (see FIGURES.md): this mode pays off above a few KB a
vertex, between clustered PCA and the interpolated mode.
"""

from __future__ import annotations

import numpy as np

from . import fit, interp
from .models import Model, _itemsize_and_extra, check_dirs, dequantize, model_class, quantize

#: Baked directions per block when computing the residual (the base evaluated towards them).
RESIDUAL_BLOCK = 256
#: Bits of a stored sample's channels whatever the base's: on the Neghip bake 8-bit samples
#: lost 0.001 dB against float32 (pca48x16+r400, 31.5 dB) and 0.006 dB (pca260x16sh900+r1000,
#: 40.3 dB), and take 6 bytes a sample (RGBA and the direction index) instead of 10.
SAMPLE_BITS = 8
#: Bytes counted for each vertex's row pointer (int32 suffices below 2**31 entries).
INDPTR_BYTES = 4
BASE_PREFIX = "base__"


class SparseResidualModel(Model):
    """A base model plus sparse residual samples at baked directions.

    Parameters
    ----------
    base : Model of the same vertices and channels (SH, SH per channel or clustered PCA)
    indptr : (V + 1,) int, vertex ``v``'s samples are ``indptr[v]:indptr[v + 1]``
    dir_index : (N,) int, each sample's baked direction, ascending within a vertex
    values : (N, C) float32, the residual at that direction
    dirs : (D, 3) float, the baked directions (D <= 65535)
    spec : the mode's spec (``'pca48x16+r100'``), its name; else the base's name and
        the mean samples per vertex
    """

    kind = "sparse"
    per_vertex = ("values",)
    indices = ("dir_index",)
    shared = ("dirs",)
    channel_axes = {"values": 1}

    def __init__(self, base: Model, indptr, dir_index, values, dirs, spec: str = ""):
        self.base = base
        self.indptr = np.asarray(indptr, np.int64)
        self.dir_index = np.asarray(dir_index, np.uint16)
        self.values = np.ascontiguousarray(values, np.float32)
        self.dirs = np.asarray(dirs, np.float64)
        self.spec = str(spec)
        self.warnings: list[str] = list(getattr(base, "warnings", []))
        if len(self.dirs) > np.iinfo(np.uint16).max:
            raise ValueError(f"{len(self.dirs)} directions: at most 65,535 fit 16-bit indices")
        if self.indptr[-1] != len(self.dir_index) or len(self.values) != len(self.dir_index):
            raise ValueError("indptr, dir_index and values disagree on the number of samples")
        self.grid = interp.grid_of(self.dirs)
        counts = np.diff(self.indptr)
        vertex = np.repeat(np.arange(len(counts)), counts)
        # one sorted key per sample for the per-vertex lookup ...
        self._keys = vertex * len(self.dirs) + self.dir_index
        if np.any(np.diff(self._keys) <= 0):
            raise ValueError("samples must be sorted by vertex, then direction, without repeats")
        # ... and the samples grouped by direction for one shared direction
        by_dir = np.argsort(self.dir_index, kind="stable")
        self._dir_ptr = np.searchsorted(self.dir_index[by_dir], np.arange(len(self.dirs) + 1))
        self._dir_vertex = vertex[by_dir]
        self._dir_values = self.values[by_dir]

    # ------------------------------------------------------------------ identity and size
    @property
    def name(self) -> str:
        return self.spec or f"{self.base.name}+r{self.target}"

    @property
    def n_vertices(self) -> int:
        return len(self.indptr) - 1

    @property
    def target(self) -> int:
        """Samples per vertex on average, rounded (the ``k`` of ``+r<k>``)."""
        return int(round(len(self.values) / max(self.n_vertices, 1)))

    @property
    def counts(self) -> np.ndarray:
        """(V,) int, the samples each vertex keeps."""
        return np.diff(self.indptr)

    def _dtype(self, dtype):
        return {None: np.float32, 16: np.uint16, 8: np.uint8}[self.bits] if dtype is None \
            else dtype

    def bytes_split(self, dtype=None) -> dict:
        """Mean bytes per vertex of the base, the samples (with their row pointers) and the
        tables shared by all vertices (directions, quantisation scales)."""
        dtype = self._dtype(dtype)
        v = max(self.n_vertices, 1)
        _, extra = _itemsize_and_extra(dtype, self.values.shape[1], v)
        return {"base": self.base.bytes_per_vertex(dtype),
                "samples": (len(self.values) * sample_bytes(self.values.shape[1], dtype) / v
                            + INDPTR_BYTES),
                "shared": self.dirs.size * 4 / v + extra}

    def bytes_per_vertex(self, dtype=None) -> float:
        return float(sum(self.bytes_split(dtype).values()))

    def bytes_each(self, dtype=None) -> np.ndarray:
        """(V,) float64 bytes of each vertex: the base's and shared tables' mean share plus
        its own samples."""
        dtype = self._dtype(dtype)
        split = self.bytes_split(dtype)
        return (split["base"] + split["shared"] + INDPTR_BYTES
                + self.counts * sample_bytes(self.values.shape[1], dtype))

    @property
    def coefficients(self) -> float:
        """Stored numbers per vertex on average: the base's and the samples' values."""
        base = self.base
        own = getattr(base, "coefficients", None)
        if own is None:
            own = getattr(base, base.per_vertex[0])[0].size
        return float(own + self.values.size / max(self.n_vertices, 1))

    # ------------------------------------------------------------------------ evaluation
    def correction_one(self, d: np.ndarray) -> np.ndarray:
        """The samples' part towards one direction ``d`` (3,): (V, C) float32."""
        tri, w = self.grid.locate(np.asarray(d, np.float64).reshape(1, 3))
        out = np.zeros((self.n_vertices, self.values.shape[1]), np.float32)
        for i, wi in zip(self.grid.triangles[tri[0]], w[0].astype(np.float32)):
            a, b = self._dir_ptr[i], self._dir_ptr[i + 1]
            out[self._dir_vertex[a:b]] += wi * self._dir_values[a:b]   # a vertex once per i
        return out

    def correction_per_vertex(self, d: np.ndarray) -> np.ndarray:
        """The samples' part towards one direction per vertex ``d`` (V, 3): (V, C)."""
        v, c = self.n_vertices, self.values.shape[1]
        if not len(self._keys):
            return np.zeros((v, c), np.float32)
        tri, w = self.grid.locate(np.asarray(d, np.float64))
        wanted = np.arange(v)[:, None] * len(self.dirs) + self.grid.triangles[tri]   # (V, 3)
        at = np.minimum(np.searchsorted(self._keys, wanted), len(self._keys) - 1)
        w = (w * (self._keys[at] == wanted)).astype(np.float32)
        return np.einsum("vjc,vj->vc", self.values[at], w)

    def correction(self, d: np.ndarray) -> np.ndarray:
        """The samples' part towards ``d`` (3,) or (V, 3): (V, C) float32."""
        return self.correction_one(d) if d.ndim == 1 else self.correction_per_vertex(d)

    def evaluate(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance towards ``dirs`` (3,) or (V, 3); returns (V, C) float32."""
        d = check_dirs(dirs, self.n_vertices)
        out = np.array(self.base.evaluate(d), np.float32)
        out += self.correction(d)
        return out

    def evaluate_set(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance of every vertex towards each of ``dirs`` (H, 3); returns (V, H, C)."""
        out = np.array(self.base.evaluate_set(dirs), np.float32)
        for h, d in enumerate(np.asarray(dirs, np.float64)):
            out[:, h] += self.correction_one(d)
        return out

    # --------------------------------------------------------------------------- storage
    def _fields(self, values) -> dict:
        return {"indptr": self.indptr, "dir_index": self.dir_index, "values": values,
                "dirs": self.dirs, "spec": np.array(self.spec),
                "kind": np.array(self.kind)}

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = self._fields(self.values)
        if self._packed:
            q, scale, offset = self._packed["values"]
            out.update(values=q, values_scale=scale, values_offset=offset)
        out.update({BASE_PREFIX + k: a for k, a in self.base.to_arrays().items()})
        return out

    def quantized_arrays(self, bits: int = 16) -> dict[str, np.ndarray]:
        """The base at ``bits``, the samples at ``min(bits, SAMPLE_BITS)``."""
        # one bright sample must not move every other vertex's small ones off zero
        q, scale, offset = quantize(self.values, min(bits, SAMPLE_BITS), keep_zero=True)
        out = self._fields(q)
        out.update(values_scale=scale, values_offset=offset)
        out.update({BASE_PREFIX + k: a for k, a in self.base.quantized_arrays(bits).items()})
        return out

    @classmethod
    def from_arrays(cls, arrays, decoded: dict | None = None) -> "SparseResidualModel":
        """``Model.from_arrays``; ``decoded`` is not used (the base decodes its own tables)."""
        base_arrays = {k[len(BASE_PREFIX):]: v for k, v in arrays.items()
                       if k.startswith(BASE_PREFIX)}
        base = model_class(str(np.asarray(base_arrays["kind"]))).from_arrays(base_arrays)
        values = np.asarray(arrays["values"])
        packed = None
        if "values_scale" in arrays:
            packed = (values, np.asarray(arrays["values_scale"]),
                      np.asarray(arrays["values_offset"]))
            values = dequantize(*packed)
        model = cls(base, arrays["indptr"], arrays["dir_index"], values, arrays["dirs"],
                    str(np.asarray(arrays["spec"])))
        if packed is not None:
            model._packed = {"values": packed}
            model.bits = base.bits or 8 * packed[0].itemsize     # the samples: SAMPLE_BITS
        return model

    def mix_channels(self, matrix: np.ndarray) -> "SparseResidualModel":
        matrix = np.asarray(matrix, np.float32)
        return type(self)(self.base.mix_channels(matrix), self.indptr, self.dir_index,
                          self.values @ matrix, self.dirs, self.spec)


def sample_bytes(channels: int, dtype=np.uint16) -> int:
    """Bytes of one stored sample: its channels (at ``SAMPLE_BITS`` in integer storage, as
    ``dtype`` otherwise) and its 16-bit direction index."""
    size = np.dtype(dtype).itemsize
    if np.dtype(dtype).kind in "ui":
        size = min(size, SAMPLE_BITS // 8)
    return channels * size + np.dtype(np.uint16).itemsize


def residual(values, mask, dirs, base: Model) -> np.ndarray:
    """``values - base`` at every baked entry, zero at unbaked ones: (V, D, C) float32."""
    out = np.zeros(values.shape, np.float32)
    for start in range(0, len(dirs), RESIDUAL_BLOCK):
        block = slice(start, start + RESIDUAL_BLOCK)
        diff = np.asarray(values[:, block], np.float32) - base.evaluate_set(dirs[block])
        out[:, block] = np.where(mask[:, block, None], diff, 0.0)
    return out


def fit_sparse(values, mask, dirs, base: Model, samples_per_vertex: float,
               spec: str = "", residual_of_base: np.ndarray | None = None
               ) -> SparseResidualModel:
    """Keep the ``samples_per_vertex * V`` baked entries whose residual energy over the base
    is largest (one threshold for all vertices).

    Parameters
    ----------
    values, mask, dirs : as :func:`.fit.fit_sh`; unbaked entries are never kept or read
    base : a fitted model of ``values``
    samples_per_vertex : the average number of samples a vertex keeps (> 0)
    spec : the model's name (:class:`SparseResidualModel`)
    residual_of_base : :func:`residual` of ``base``, when already computed (several sparse
        modes over one base)

    Returns
    -------
    SparseResidualModel
    """
    mask = fit.check_samples(values, mask, dirs)
    if not samples_per_vertex > 0:
        raise ValueError(f"samples per vertex must be positive, got {samples_per_vertex}")
    n_vertices, n_dirs, channels = values.shape
    r = residual(values, mask, np.asarray(dirs, np.float64), base) \
        if residual_of_base is None else residual_of_base
    energy = np.einsum("vdc,vdc->vd", r, r).ravel()
    n = min(int(round(samples_per_vertex * n_vertices)), int(np.count_nonzero(energy)))
    keep = np.sort(np.argpartition(energy, energy.size - n)[energy.size - n:]) if n else \
        np.zeros(0, np.int64)
    vertex, direction = np.divmod(keep, n_dirs)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(vertex, minlength=n_vertices))])
    return SparseResidualModel(base, indptr, direction, r.reshape(-1, channels)[keep], dirs,
                               spec)


def bytes_per_vertex(base_bytes: float, samples_per_vertex: float, n_directions: int,
                     n_vertices: int, channels: int = 4) -> float:
    """Stored bytes per vertex of a sparse mode before fitting it, its base's being
    ``base_bytes`` (in whichever bits it is stored in) and its samples ``SAMPLE_BITS``-bit."""
    v = max(n_vertices, 1)
    return (base_bytes + samples_per_vertex * sample_bytes(channels) + INDPTR_BYTES
            + n_directions * 3 * 4 / v + 2 * 4 * channels / v)
