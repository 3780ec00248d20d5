"""Radiance models: the one interface shared by the SH, CPCA and interpolated modes.

All numpy. A model reconstructs ``R[v, d]`` (premultiplied RGBA, ARCHITECTURE.md) for every
vertex:

- ``evaluate(dirs)``: ``dirs`` (3,) is one direction shared by all vertices (orthographic
  view), (V, 3) one direction per vertex (perspective); returns (V, C) float32.
- ``bytes_per_vertex(dtype)``: storage per vertex counting everything stored, shared arrays
  (a CPCA basis, quantisation scales) amortised over the vertices.
- ``to_arrays()`` / ``Model.from_arrays(arrays)`` / ``modes.load_model(arrays)``: a dict of arrays
  for an ``.npz``; ``arrays['kind']`` names the class.
- ``quantized(bits)``: a copy whose per-vertex arrays are stored quantised (:func:`quantize`,
  saved as integers by ``to_arrays``) and evaluated dequantised, so the loss of storing
  them in ``bits`` bits can be measured.
- ``name``: ``'sh49'``, ``'pca49'``, ``'interp'``.
"""

from __future__ import annotations

import numpy as np

from . import sh

_KINDS: dict[str, type] = {}


#: Values per block when (de)quantising, so that a large model (the interpolated mode's
#: samples: 4.4 GB for 69k vertices) is not copied whole in float temporaries.
BLOCK_VALUES = 1 << 24


def _blocks(a: np.ndarray):
    """Slices of axis 0 of ``a`` holding about ``BLOCK_VALUES`` values each."""
    rows = max(1, BLOCK_VALUES // max(1, int(np.prod(a.shape[1:]))))
    return (slice(i, i + rows) for i in range(0, len(a), rows))


def quantize(array: np.ndarray, bits: int = 16):
    """Uniform quantisation with one scale and offset per coefficient (column).

    Parameters
    ----------
    array : (V, ...) float array; quantised along axis 0 (vertices)
    bits : 16 or 8

    Returns
    -------
    q : (V, ...) uint16 or uint8
    scale, offset : (...) float32, ``array ~= q * scale + offset``
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    a = np.asarray(array)
    if not len(a):        # nothing stored (a sparse mode that kept no sample)
        return (np.zeros(a.shape, np.uint16 if bits == 16 else np.uint8),
                np.ones(a.shape[1:], np.float32), np.zeros(a.shape[1:], np.float32))
    lo = a.min(axis=0).astype(np.float32)
    span = a.max(axis=0).astype(np.float64) - lo
    scale = np.where(span > 0, span / (2 ** bits - 1), 1.0).astype(np.float32)
    q = np.empty(a.shape, np.uint16 if bits == 16 else np.uint8)
    for part in _blocks(a):
        q[part] = np.clip(np.rint((a[part] - lo) / scale), 0, 2 ** bits - 1)
    return q, scale, lo


def dequantize(q: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantize`: ``q * scale + offset`` as float32, shape of ``q``."""
    out = np.empty(q.shape, np.float32)
    for part in _blocks(q):
        block = out[part]
        np.multiply(q[part], scale, out=block)
        block += offset
    return out


#: Shared arrays of at least this many dimensions (a CPCA model's per-cluster means and
#: bases, ``(..., C, K)`` with K SH coefficients last) are stored in a quantised model in
#: ``SHARED_MEAN_BITS`` bits a number on average, whatever the per-vertex bits: each band
#: group (:func:`shared_groups`) of each row (one channel of a cluster's mean or of one
#: basis vector) has its own bits, 0 to ``SHARED_MAX_BITS``, scale and offset
#: (:func:`quantize_shared`), in the table's principal channels with clipped levels
#: (:func:`principal_rotation`, ``CLIP_FRACTIONS``). Smaller shared arrays (directions)
#: stay float32. On the Neghip bake, 8 bits in band groups cost 0.01 dB at pca260x16sh900
#: where 8 bits per whole row cost 0.5 dB: a row's low bands are tens of times its high
#: ones. Fewer bits buy more clusters within a budget; on the 16,650-vertex Neghip mesh
#: (README, 2026-12-18 evening), the best clustered PCA within 300 B / 1.2 KB gave with
#: 5 bits 32.05 / 37.04 dB (RGBA rows, whole ranges; 32.09 at 300 B in principal channels
#: with clipped levels), and in principal channels with clipped levels with 3 bits
#: 33.23 / 37.66 (``pca80x29sh900``, ``pca256x23sh1600``), with 2.5 bits 33.35 / 37.54,
#: with 2 bits 33.23 at 300 B.
SHARED_QUANTISED_NDIM = 3
SHARED_MEAN_BITS = 3
SHARED_MAX_BITS = 8


def shared_groups(k: int) -> np.ndarray:
    """Edges of the coefficient groups of a shared row of ``k`` SH coefficients:
    0, 4, 16, 64, 256, ... (the bands of order 1, 3, 7, 15, ...), ``k`` last."""
    edges = [0]
    while edges[-1] < k:
        edges.append(min(k, max(4, 4 * edges[-1])))
    return np.array(edges)


def _rows(a: np.ndarray) -> np.ndarray:
    """(rows, K) view of a shared array: one row per trailing K coefficients."""
    return a.reshape(-1, a.shape[-1])


def _group_slices(k: int) -> list[slice]:
    """The band groups of a shared row of ``k`` coefficients as slices."""
    edges = shared_groups(k)
    return [slice(int(lo), int(hi)) for lo, hi in zip(edges[:-1], edges[1:])]


def _group_sizes(k: int) -> np.ndarray:
    """Coefficients in each band group of a shared row of ``k`` coefficients."""
    return np.diff(shared_groups(k))


#: Fractions of a band group's range (about its middle) that :func:`_quantize_groups` tries
#: for its levels; the one of least squared error is kept. A few large numbers stretch a
#: group's range: at 3 bits its step then leaves most numbers in one or two levels. On the
#: Neghip bake's ``pca256x23sh1600`` tables in 3 bits this raised held-out PSNR from 37.50 to
#: 37.64 dB (README, 2026-12-18).
CLIP_FRACTIONS = (1.0, 0.85, 0.7, 0.55, 0.4)


def _quantize_groups(group: np.ndarray, bits: np.ndarray, choice: np.ndarray | None = None):
    """Each row of ``group`` (rows, n) in its own ``bits`` (rows,) bits.

    A row's levels span one of ``CLIP_FRACTIONS`` of its range (about its middle), numbers
    outside it clipped: the fraction ``choice`` (rows,) indexes, or with ``choice`` None the
    one that quantises the row with the least squared error. A row at 0 bits is its mean.

    Returns
    -------
    q (rows, n) uint8, scale and offset (rows,), the squared error (rows,) and the index of
    each row's fraction (rows,).
    """
    levels = (1 << bits.astype(np.int64)) - 1
    low, high = group.min(axis=1), group.max(axis=1)
    fractions = np.asarray(CLIP_FRACTIONS)
    if choice is not None:
        tries = [np.asarray(choice, np.int64)]
    elif levels.any():
        tries = [np.full(len(group), i) for i in range(len(fractions))]
    else:
        tries = [np.zeros(len(group), np.int64)]      # every fraction gives the mean
    best = None
    for index in tries:
        span = (high - low) * fractions[index]
        lo = 0.5 * (low + high - span)
        scale = np.where((span > 0) & (levels > 0), span / np.maximum(levels, 1), 1.0)
        q = np.clip(np.rint((group - lo[:, None]) / scale[:, None]), 0, levels[:, None])
        offset = np.where(levels > 0, lo, group.mean(axis=1))
        scale = np.where(levels > 0, scale, 0.0)
        error = ((q * scale[:, None] + offset[:, None] - group) ** 2).sum(axis=1)
        if best is None:
            best = [q, scale, offset, error, index]
            continue
        better = error < best[3]
        for kept, new in zip(best, (q, scale, offset, error, index)):
            kept[better] = new[better]
    return best[0].astype(np.uint8), best[1], best[2], best[3], best[4]


def allocate_bits(errors: np.ndarray, sizes: np.ndarray, mean_bits: float) -> np.ndarray:
    """Bits for each item that minimise the summed error within a mean bits a number.

    Parameters
    ----------
    errors : (items, B + 1) float, item ``i``'s weighted squared error at ``b`` bits (b = 0..B)
    sizes : (items,) int, numbers in item ``i``
    mean_bits : at most this many bits a number on average over all items

    Returns
    -------
    (items,) uint8: for a Lagrange multiplier ``lam``, each item's ``b`` minimising
    ``errors[i, b] + lam * sizes[i] * b``, with the smallest ``lam`` (bisected in log scale)
    whose mean is within ``mean_bits``.
    """
    b = np.arange(errors.shape[1])
    total = sizes.sum()

    def choose(log_lam):
        return np.argmin(errors + np.exp2(log_lam) * sizes[:, None] * b, axis=1)

    lo, hi = -300.0, 300.0        # hi: every item at 0 bits, within any mean
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if (choose(mid) * sizes).sum() > mean_bits * total:
            lo = mid
        else:
            hi = mid
    return choose(hi).astype(np.uint8)


def _pack(values: np.ndarray, bits: int) -> np.ndarray:
    """``values`` (n,) of at most ``bits`` bits each as a little-endian bit stream (uint8)."""
    planes = (values[:, None].astype(np.uint8) >> np.arange(bits, dtype=np.uint8)) & 1
    return np.packbits(planes.reshape(-1), bitorder="little")


def _unpack(stream: np.ndarray, bits: int, n: int) -> np.ndarray:
    planes = np.unpackbits(stream, count=n * bits, bitorder="little").reshape(n, bits)
    return (planes << np.arange(bits, dtype=np.uint8)).sum(axis=1, dtype=np.uint8)


def _streams(bits: np.ndarray, sizes: np.ndarray):
    """(b, g, rows) of each bit stream of a packed table, in stored order: bits 1 to
    ``SHARED_MAX_BITS``, then band group, then row."""
    for b in range(1, SHARED_MAX_BITS + 1):
        for g in range(bits.shape[1]):
            rows = np.flatnonzero(bits[:, g] == b)
            if len(rows):
                yield b, g, rows


def quantize_shared(a: np.ndarray, row_weights: np.ndarray | None = None,
                    mean_bits: float | None = None,
                    channel_axis: int | None = None) -> dict[str, np.ndarray]:
    """A shared table in ``mean_bits`` bits a number on average, bits allocated where the
    model needs them.

    Each band group (:func:`shared_groups`) of each row of :func:`_rows` is quantised
    uniformly in its own bits (0 to ``SHARED_MAX_BITS``; at 0 bits it is its mean), chosen
    by :func:`allocate_bits` to minimise the squared error weighted by the row's
    ``row_weights`` (how much of the reconstruction the row carries, e.g. the summed squared
    weights of a CPCA basis vector; equal weights when None). ``mean_bits`` None:
    ``SHARED_MEAN_BITS``.

    ``channel_axis``: the axis of ``a`` (not the first or the last) that holds the colour
    channels. The table is then quantised in its principal channels
    (:func:`principal_rotation`): most of a radiance table's energy is in one of them
    (luminance), so the bits go there and the other channels' rows cost few.

    Returns
    -------
    ``{"": packed, "_bits", "_scale", "_offset", "_shape"}``: the bit streams (uint8, 1-D),
    the bits, scale and offset of each row's group (rows, groups; uint8, float32, float32)
    and ``a``'s shape (int64); with ``channel_axis`` also ``"_rotation"``, (C, C) float32
    (:func:`principal_rotation`), and ``"_axis"``, the axis (int64). :func:`dequantize_shared`
    inverts it.
    """
    a = np.asarray(a)
    mean_bits = SHARED_MEAN_BITS if mean_bits is None else mean_bits
    weights = np.ones(len(_rows(a))) if row_weights is None else np.asarray(row_weights, float)
    rotation = None
    if channel_axis is not None:
        if not 0 < channel_axis % a.ndim < a.ndim - 1:
            raise ValueError(f"channel_axis must be neither the first nor the last axis of a "
                             f"{a.ndim}-D table, got {channel_axis}")
        rotation, weights = principal_rotation(a, weights, channel_axis)
        a = _mix_axis(a, rotation.T, channel_axis)
    rows = _rows(a)
    groups = _group_slices(rows.shape[1])
    blocks = list(_blocks(rows))                 # float64 temporaries a block at a time
    errors = np.empty((len(rows), len(groups), SHARED_MAX_BITS + 1))
    choice = np.empty(errors.shape, np.int64)    # each row, group and bits' clip fraction
    for part in blocks:
        block = rows[part].astype(np.float64)
        for b in range(SHARED_MAX_BITS + 1):
            for g, group in enumerate(groups):
                _, _, _, errors[part, g, b], choice[part, g, b] = _quantize_groups(
                    block[:, group], np.full(len(block), b))
    sizes = _group_sizes(rows.shape[1])
    bits = allocate_bits((errors * weights[:, None, None]).reshape(-1, SHARED_MAX_BITS + 1),
                         np.tile(sizes, len(rows)), mean_bits).reshape(len(rows), len(groups))
    scale = np.empty(bits.shape, np.float32)
    offset = np.empty(bits.shape, np.float32)
    q = [np.empty((len(rows), n), np.uint8) for n in sizes]
    for part in blocks:
        block = rows[part].astype(np.float64)
        index = np.arange(len(rows))[part]
        for g, group in enumerate(groups):
            q[g][part], scale[part, g], offset[part, g], _, _ = _quantize_groups(
                block[:, group], bits[part, g], choice[index, g, bits[part, g]])
    packed = [_pack(q[g][rows_b].reshape(-1), b) for b, g, rows_b in _streams(bits, sizes)]
    out = {"": np.concatenate(packed) if packed else np.zeros(0, np.uint8), "_bits": bits,
           "_scale": scale, "_offset": offset, "_shape": np.array(a.shape, np.int64)}
    if rotation is not None:
        out.update(_rotation=rotation, _axis=np.array(channel_axis % a.ndim, np.int64))
    return out


def principal_rotation(a: np.ndarray, row_weights: np.ndarray, channel_axis: int):
    """The principal channels of table ``a`` along ``channel_axis``, and its rows' weights
    in them.

    Parameters
    ----------
    a : (..., K) float array, rows as :func:`_rows`; row_weights : (rows,) float

    Returns
    -------
    rotation : (C, C) float32, rows the principal channels (of the row-weighted second
        moment over every other axis), strongest first; the table in them is
        ``_mix_axis(a, rotation.T, channel_axis)``, and back ``_mix_axis(.., rotation, ..)``
    weights : (rows,) float64, each row of the rotated table weighted by the mean weight
        of the rows it mixes (equal for a CPCA table, whose channels share their weights)
    """
    c = a.shape[channel_axis]
    w = np.moveaxis(np.asarray(row_weights, np.float64).reshape(a.shape[:-1]),
                    channel_axis, -1)                                  # (..., C)
    vector_weight = w.mean(axis=-1)                                    # (...)
    x = np.moveaxis(a, channel_axis, -2)                              # (..., C, K)
    moment = np.zeros((c, c))
    for part in _blocks(x):
        block = np.array(x[part], np.float64).reshape(-1, c, a.shape[-1])   # a copy
        block *= np.sqrt(vector_weight[part].reshape(-1, 1, 1))
        flat = block.transpose(1, 0, 2).reshape(c, -1)
        moment += flat @ flat.T
    ev, vec = np.linalg.eigh(moment)
    rotation = vec[:, np.argsort(ev)[::-1]].T
    rotation *= np.sign(rotation[np.arange(c), np.abs(rotation).argmax(axis=1)])[:, None]
    weights = np.moveaxis(np.broadcast_to(vector_weight[..., None], w.shape), -1,
                          channel_axis)
    return rotation.astype(np.float32), weights.reshape(-1)


def dequantize_shared(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """Inverse of :func:`quantize_shared` (its dict) as float32."""
    bits, scale, offset = arrays["_bits"], arrays["_scale"], arrays["_offset"]
    shape = tuple(int(n) for n in arrays["_shape"])
    groups = _group_slices(shape[-1])
    sizes = _group_sizes(shape[-1])
    q = [np.zeros((len(bits), n), np.float32) for n in sizes]
    stream, at = arrays[""], 0
    for b, g, rows_b in _streams(bits, sizes):
        n = len(rows_b) * sizes[g]
        length = (n * b + 7) // 8
        q[g][rows_b] = _unpack(stream[at:at + length], b, n).reshape(len(rows_b), sizes[g])
        at += length
    out = np.concatenate([q[g] * scale[:, g:g + 1] + offset[:, g:g + 1]
                          for g in range(len(groups))], axis=1).reshape(shape)
    if "_rotation" in arrays:        # stored in its principal channels
        out = _mix_axis(out, arrays["_rotation"], int(arrays["_axis"]))
    return out


def _dequantize_shared_8bit(q: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The table of a model saved before bits were allocated: 8 bits in every group."""
    rows = _rows(q)
    out = np.empty(rows.shape, np.float32)
    for g, group in enumerate(_group_slices(rows.shape[1])):
        out[:, group] = rows[:, group] * scale[:, g:g + 1] + offset[:, g:g + 1]
    return out.reshape(q.shape)


def _itemsize_and_extra(dtype, columns: int, n_vertices: int) -> tuple[int, float]:
    """Bytes per stored number and the amortised scale/offset bytes for integer storage."""
    dt = np.dtype(dtype)
    extra = 2 * 4 * columns / n_vertices if dt.kind in "ui" else 0.0
    return dt.itemsize, extra


class Model:
    """Base class; subclasses set ``kind`` and the names of their stored arrays.

    ``per_vertex``: float arrays with the vertex axis first (quantised by :meth:`quantized`);
    ``indices``: integer per-vertex arrays (never quantised, counted at their own itemsize);
    ``shared``: float arrays stored once for all vertices.
    """

    kind = ""
    per_vertex: tuple[str, ...] = ()
    indices: tuple[str, ...] = ()
    shared: tuple[str, ...] = ()
    #: Bits of a quantised model's per-vertex arrays (None: float32).
    bits: int | None = None
    #: Quantised per-vertex arrays, ``{field: (q, scale, offset)}``; empty unless quantised.
    _packed: dict = {}
    #: ``{field: axis}`` of every array that holds the colour channels (:meth:`mix_channels`).
    channel_axes: dict[str, int] = {}

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        _KINDS[cls.kind] = cls

    @property
    def name(self) -> str:
        raise NotImplementedError

    @property
    def n_vertices(self) -> int:
        return len(getattr(self, self.per_vertex[0]))

    def evaluate(self, dirs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def evaluate_set(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance of every vertex towards each of ``dirs`` (H, 3); returns (V, H, C)."""
        return np.stack([self.evaluate(d) for d in np.asarray(dirs, np.float64)], axis=1)

    def mix_channels(self, matrix: np.ndarray) -> "Model":
        """The same model with channels ``C`` mixed into ``matrix.shape[1]`` new ones.

        Every mode is linear in its channels, so the new model evaluates to
        ``self.evaluate(d) @ matrix`` (to float32 rounding). ``matrix`` is (C, C'); the new
        model is float32 (not quantised).
        """
        matrix = np.asarray(matrix, np.float32)
        fields = {f: getattr(self, f) for f in self.per_vertex + self.indices + self.shared}
        for f, axis in self.channel_axes.items():
            fields[f] = _mix_axis(fields[f], matrix, axis)
        return type(self)(**fields)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every stored array plus ``kind``; the arrays are the model's own (not copies).

        A :meth:`quantized` model stores each per-vertex array ``f`` as its integers ``f``
        with ``f_scale`` and ``f_offset``, and each quantised shared array as the arrays of
        :func:`quantize_shared` (``f``, ``f_bits``, ...), so the saved size matches
        :meth:`bytes_per_vertex`.
        """
        out = {f: getattr(self, f) for f in self.per_vertex + self.indices + self.shared}
        for f, parts in self._packed.items():
            out.update({f + suffix: part for suffix, part in parts.items()})
        out["kind"] = np.array(self.kind)
        return out

    @classmethod
    def from_arrays(cls, arrays) -> "Model":
        """Rebuild from :meth:`to_arrays` output (e.g. an ``np.load``-ed ``.npz``)."""
        fields = {f: np.asarray(arrays[f]) for f in cls.per_vertex + cls.indices + cls.shared}
        packed = {}
        for f in cls.per_vertex + cls.shared:
            suffixes = ("", "_scale", "_offset") + tuple(
                s for s in ("_bits", "_shape", "_rotation", "_axis") if f + s in arrays)
            if f + "_scale" in arrays:
                packed[f] = {suffix: np.asarray(arrays[f + suffix]) for suffix in suffixes}
        for f, parts in packed.items():
            if "_bits" in parts:
                fields[f] = dequantize_shared(parts)
            else:
                fields[f] = (_dequantize_shared_8bit if f in cls.shared else dequantize)(
                    parts[""], parts["_scale"], parts["_offset"])
        model = cls(**fields)
        if packed:
            model._packed = packed
            model.bits = 8 * packed[cls.per_vertex[0]][""].itemsize
        return model

    def quantized(self, bits: int = 16) -> "Model":
        """Copy whose per-vertex arrays are quantised to ``bits`` bits (evaluated dequantised).

        Shared arrays of ``SHARED_QUANTISED_NDIM`` or more dimensions are stored in
        ``SHARED_MEAN_BITS`` bits a number on average whatever ``bits`` is, allocated by
        :meth:`shared_row_weights`. Quantising an already quantised model starts again from
        its dequantised values.
        """
        return type(self).from_arrays(self.quantized_arrays(bits))

    def quantized_arrays(self, bits: int = 16) -> dict[str, np.ndarray]:
        """What ``self.quantized(bits).to_arrays()`` returns, without the dequantised copy
        (for saving: an interpolated model of 70k vertices is 4.5 GB in float32)."""
        arrays = {f: getattr(self, f) for f in self.per_vertex + self.indices + self.shared}
        for f in self.per_vertex:
            q, scale, offset = quantize(arrays[f], bits)
            arrays.update({f: q, f + "_scale": scale, f + "_offset": offset})
        for f in self.shared:
            if arrays[f].ndim >= SHARED_QUANTISED_NDIM:
                arrays.update({f + suffix: part for suffix, part in self._shared_q(f).items()})
        arrays["kind"] = np.array(self.kind)
        return arrays

    def _shared_q(self, field: str) -> dict[str, np.ndarray]:
        """:func:`quantize_shared` of ``field``, kept: a model is measured at 16 and 8 bits
        with the same tables (the tables are never changed in place)."""
        kept = self.__dict__.setdefault("_shared_kept", {})
        if field not in kept:
            kept[field] = quantize_shared(getattr(self, field), self.shared_row_weights(field),
                                          channel_axis=self.channel_axes.get(field))
        return kept[field]

    def shared_row_weights(self, field: str) -> np.ndarray | None:
        """How much of the reconstruction each row of shared table ``field`` carries
        (:func:`_rows` order), to weight its quantisation error; None: all alike."""
        return None

    def bytes_per_vertex(self, dtype=None) -> float:
        """Bytes per vertex if the per-vertex arrays were stored as ``dtype``.

        ``dtype`` None means uint16/uint8 for a :meth:`quantized` model, else float32.
        Index arrays count at their own itemsize; shared arrays as float32 (as every
        stored array of :func:`quantize_shared` in a quantised model, see :meth:`quantized`)
        divided by the number of vertices; integer storage adds its
        per-column float32 scale and offset, amortised the same way.
        """
        if dtype is None:
            dtype = {None: np.float32, 16: np.uint16, 8: np.uint8}[self.bits]
        v = self.n_vertices
        total = 0.0
        for f in self.per_vertex:
            a = getattr(self, f)
            size, extra = _itemsize_and_extra(dtype, a[0].size, v)
            total += a[0].size * size + extra
        for f in self.indices:
            a = getattr(self, f)
            total += a[0].size * a.itemsize
        for f in self.shared:
            a = getattr(self, f)
            if f in self._packed:  # bit streams with their bits, scales and offsets
                total += sum(part.nbytes for part in self._packed[f].values()) / v
            else:
                total += a.size * 4 / v
        return total


def _mix_axis(a: np.ndarray, matrix: np.ndarray, axis: int) -> np.ndarray:
    """``a`` with its ``axis`` (C entries) replaced by ``a @ matrix`` along it, float32, in
    blocks of axis 0 (axis > 0)."""
    shape = list(a.shape)
    shape[axis] = matrix.shape[1]
    out = np.empty(shape, np.float32)
    for part in _blocks(a):
        block = np.moveaxis(np.asarray(a[part], np.float32), axis, -1)
        mixed = block.reshape(-1, block.shape[-1]) @ matrix
        out[part] = np.moveaxis(mixed.reshape(block.shape[:-1] + (matrix.shape[1],)), -1, axis)
    return out


def model_class(kind: str) -> type:
    """The Model subclass saved as ``kind`` (its module must be imported: :mod:`.modes`, which
    sits above every mode module, imports them all and loads saved models)."""
    if kind not in _KINDS:
        raise ValueError(f"unknown model kind {kind!r}")
    return _KINDS[kind]


def check_dirs(dirs: np.ndarray, n_vertices: int) -> np.ndarray:
    """Validate ``dirs`` as (3,) or (V, 3); returns float64 of the same shape."""
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape != (3,) and d.shape != (n_vertices, 3):
        raise ValueError(f"dirs must be (3,) or ({n_vertices}, 3), got {d.shape}")
    return d


class SHModel(Model):
    """Per-vertex SH coefficients.

    Parameters
    ----------
    coeffs : (V, C, K) float32, ``R[v, d, c] ~= sum_k coeffs[v, c, k] Y_k(d)``; channels
        before coefficients so that one view direction is a single matrix-vector product.
    """

    kind = "sh"
    per_vertex = ("coeffs",)
    channel_axes = {"coeffs": 1}

    def __init__(self, coeffs: np.ndarray):
        self.coeffs = np.ascontiguousarray(coeffs, dtype=np.float32)
        self.order = sh.sh_order(self.coeffs.shape[2])
        self.warnings: list[str] = []

    @property
    def name(self) -> str:
        return f"sh{self.coeffs.shape[2]}"

    def evaluate(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance towards ``dirs`` (3,) or (V, 3); returns (V, C) float32."""
        d = check_dirs(dirs, self.n_vertices)
        basis = sh.sh_basis(d, self.order).astype(np.float32)
        if d.ndim == 1:
            v, c, k = self.coeffs.shape
            return (self.coeffs.reshape(v * c, k) @ basis).reshape(v, c)
        return np.einsum("vck,vk->vc", self.coeffs, basis)

    def evaluate_set(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance of every vertex towards each of ``dirs`` (H, 3); returns (V, H, C)."""
        basis = sh.sh_basis(dirs, self.order).astype(np.float32)
        return np.ascontiguousarray((self.coeffs @ basis.T).transpose(0, 2, 1))
