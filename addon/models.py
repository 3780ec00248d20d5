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

import copy
import lzma

import numpy as np

from . import cores, sh

_KINDS: dict[str, type] = {}


#: Values per block when (de)quantising, so that a large model (the interpolated mode's
#: samples: 4.4 GB for 69k vertices) is not copied whole in float temporaries.
BLOCK_VALUES = 1 << 24


def _blocks(a: np.ndarray):
    """Slices of axis 0 of ``a`` holding about ``BLOCK_VALUES`` values each."""
    rows = max(1, BLOCK_VALUES // max(1, int(np.prod(a.shape[1:]))))
    return (slice(i, i + rows) for i in range(0, len(a), rows))


def quantize(array: np.ndarray, bits: int = 16, keep_zero: bool = False):
    """Uniform quantisation with one scale and offset per coefficient (column).

    Parameters
    ----------
    array : (V, ...) float array; quantised along axis 0 (vertices)
    bits : 16 or 8
    keep_zero : a column with values of both signs gets a level at exactly 0 (one level of
        its range given up for it): where most values are near 0 and a few large (sparse
        residual samples), those near 0 then come back no farther from it than they were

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
    if keep_zero:
        both = (lo < 0) & (lo + span > 0)
        wide = np.where(both, span / (2 ** bits - 2), scale).astype(np.float32)
        # offset -k * scale at or below lo, k whole: level k is 0, and the top level reaches
        # the maximum (one level was given up for the shift)
        zeroed = (-np.ceil(-lo.astype(np.float64) / wide) * wide).astype(np.float32)
        scale, lo = np.where(both, wide, scale), np.where(both, zeroed, lo)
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
#: ``SHARED_MEAN_BITS`` bits a number on average, whatever the per-vertex bits, entropy
#: coded (:func:`quantize_shared`) in the table's principal channels
#: (:func:`principal_rotation`). Smaller shared arrays (directions) stay float32. On the
#: 16,650-vertex Neghip mesh's ``pca256x23sh1600`` (FIGURES.md, 2026-12-19) tables coded in
#: 3.25 bits a number gave 37.86 dB held-out in 1,148 B a vertex, against 37.66 dB in
#: 1,187 B with the fixed-rate 3 bits per band group they replace, whose bits, scale and
#: offset per band group cost 77 B a vertex beside their numbers (a step a row: 6 B). Those
#: tables still load (:func:`_decode_fixed_rate`).
SHARED_QUANTISED_NDIM = 3
SHARED_MEAN_BITS = 3
SHARED_MAX_BITS = 8

#: A table number ``x`` of a row with step ``s`` is stored as the integer
#: ``sign(x) floor(|x| / s + SHARED_ROUNDING)``: below 0.5 the zero cell widens (a dead
#: zone), which costs fewer bits than it adds error. On the Neghip tables above at equal
#: entropy: 0.5 gave 37.82 dB, 0.4 37.86, 0.33 37.85.
SHARED_ROUNDING = 0.4

#: The bits a number of the entropy-coded per-vertex storage (:meth:`Model.quantized`)
#: that a byte budget tries. On the Neghip bake's ``pca256x23sh1600`` the weights coded in
#: 6 bits a weight on average (195 B a vertex) erred as the 8-bit ones (256 B): 37.98 against
#: 37.97 dB; in 5 bits (163 B) 37.87 dB, in 4 bits (131 B) 37.49 dB.
CODED_BITS = 6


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
    """A shared table in at most ``mean_bits`` bits a number, entropy coded, with the least
    error the steps below allow.

    Every row ``r`` of :func:`_rows` is quantised uniformly with step ``c / sqrt(w_r)``
    (``SHARED_ROUNDING``), ``w_r`` its ``row_weights`` (how much of the reconstruction
    the row carries, e.g. the summed squared weights of a CPCA basis vector; equal weights
    when None): equal steps in the weighted error, what minimises it for a given entropy.
    The integers are LZMA-coded (:func:`_code`); ``c`` is about the smallest whose coded
    stream fits ``mean_bits`` a number (None: ``SHARED_MEAN_BITS``), found on the integers'
    entropy, then on the coder's bytes (a table of zeros may take the coder's few bytes
    more). Rows of weight 0 are stored as zeros.

    ``channel_axis``: the axis of ``a`` (not the first or the last) that holds the colour
    channels. The table is then quantised in its principal channels
    (:func:`principal_rotation`): most of a radiance table's energy is in one of them
    (luminance), so the bits go there and the other channels' rows cost few.

    Returns
    -------
    ``{"": coded, "_step", "_pieces", "_shape"}``: the coded stream (uint8, 1-D, :func:`_code`),
    each row's step (rows,) float32 (0 for a row of zeros; (1,) when every row's is the same,
    as with equal weights), the coded bytes of each piece of the stream (int64) and ``a``'s
    shape (int64); with ``channel_axis`` also ``"_rotation"``, (C, C)
    float32 (:func:`principal_rotation`), and ``"_axis"``, the axis (int64).
    :func:`dequantize_shared` inverts it.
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
    budget = mean_bits * rows.size / 8
    root = np.sqrt(np.maximum(weights, 0.0))
    # finer steps than 2^-20 of a row's largest number only code float32 rounding (and
    # would overflow the integers)
    least = np.abs(rows).max(axis=1, initial=0.0) * 2.0 ** -20
    sample = _sample_rows(*rows.shape)
    sampled = rows[sample], root[sample], least[sample]
    start = _log_rms(rows, root) + 2.0 - mean_bits
    aim = (1 - CODING_MARGIN) * budget
    log_c = _bisect_log_step(
        lambda lc: _entropy_bytes(_table_integers(*sampled, lc)[1], len(rows)) > aim, start)
    best, tried = None, []
    over_budget = None                     # the smallest coding tried that is over it
    fits, over = np.inf, -np.inf           # the finest step that fits, the coarsest over
    for _ in range(CODING_ROUNDS * (1 if rows.size > CHEAP_CODING_NUMBERS else 4)):
        step, coded, pieces, empty = _code_at(rows, root, least, log_c)
        if coded.size <= budget and (best is None or coded.size > best[1].size):
            best = step, coded, pieces
        elif coded.size > budget and not empty and (over_budget is None or
                                                    coded.size < over_budget[1].size):
            over_budget = step, coded, pieces
        if (1 - 5 * CODING_MARGIN) * budget <= coded.size <= budget or empty:
            break
        if coded.size <= budget:
            fits = min(fits, log_c)
        else:
            over = max(over, log_c)
        tried.append((log_c, np.log(max(coded.size, 1))))
        log_c = _next_log_step(tried, np.log(aim))
        if np.isfinite(fits - over) and not over < log_c < fits:
            # the secant left the bracket (a small table's bytes are the coder's jumps)
            log_c = 0.5 * (fits + over)
    while best is None:                # the rare table the coder does worse on: coarser
        log_c += 1.0 / 32
        step, coded, pieces, empty = _code_at(rows, root, least, log_c)
        if empty and over_budget is not None:
            # a table so small that the coder's own bytes exceed its budget: over the budget
            # by a few bytes, rather than coded as zeros
            best = over_budget
        elif coded.size <= budget or empty:
            best = step, coded, pieces
        elif over_budget is None or coded.size < over_budget[1].size:
            over_budget = step, coded, pieces
    step, coded, pieces = best
    if len(step) and np.all(step == step[0]):
        step = step[:1]              # equal weights: one step for every row
    out = {"": coded, "_step": step, "_pieces": pieces, "_shape": np.array(a.shape, np.int64)}
    if rotation is not None:
        out.update(_rotation=rotation, _axis=np.array(channel_axis % a.ndim, np.int64))
    return out


def _next_log_step(tried: list, log_aim: float) -> float:
    """The log2 step scale whose coded bytes should be ``exp(log_aim)``: from the last two
    ``(log_c, log bytes)`` tried, by the secant; from one, at a bit a number less per
    doubling of the step (the slope of a uniform quantiser's entropy)."""
    (c1, b1), slope = tried[-1], None
    if len(tried) > 1 and tried[-2][0] != c1 and tried[-2][1] != b1:
        slope = (b1 - tried[-2][1]) / (c1 - tried[-2][0])
    if slope is None or slope >= 0:
        slope = -1.0 / 3.0         # -1 bit of about 3 a number per doubling
    return c1 + float(np.clip((log_aim - b1) / slope, -4.0, 4.0))   # at most 16 times


def _log_rms(rows: np.ndarray, root: np.ndarray) -> float:
    """log2 of the weighted numbers' root mean square, where the step search starts."""
    ms = float(np.mean([np.mean(np.square(rows[p] * root[p, None], dtype=np.float64))
                        for p in _blocks(rows)]))
    return 0.5 * np.log2(ms) if ms > 0 else 0.0


def _bisect_log_step(too_big, start: float, width: float = 16.0, rounds: int = 20) -> float:
    """The smallest log2 step scale within ``width`` of ``start`` (to 2^-19 of ``width``)
    for which ``too_big`` is False (``too_big`` falls as the step grows). ``start``: about
    the step of a Gaussian's uniform quantiser at the mean bits."""
    lo, hi = start - width, start + width
    for _ in range(rounds):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if too_big(mid) else (lo, mid)
    return hi


def _table_integers(rows: np.ndarray, root: np.ndarray, least: np.ndarray, log_c: float):
    """(step (rows,) float32, zigzag integers (rows, K) int64) of :func:`quantize_shared`:
    steps ``2^log_c / root``, each at least its ``least`` (0 where ``root`` is)."""
    step = np.where(root > 0, np.exp2(log_c) / np.where(root > 0, root, 1.0), 0.0)
    step = np.where(step > 0, np.maximum(step, least), 0.0).astype(np.float32)
    inverse = np.where(step > 0, 1.0 / np.where(step > 0, step, 1.0), 0.0).astype(np.float32)
    z = np.empty(rows.shape, np.int64)
    for p in _blocks(rows):
        x = np.asarray(rows[p], np.float32)
        mag = np.floor(np.abs(x) * inverse[p, None] + np.float32(SHARED_ROUNDING))
        z[p] = 2 * mag.astype(np.int64) - ((x < 0) & (mag > 0))
    return step, z


def _code_at(rows, root, least, log_c: float):
    """(step, coded stream, its pieces' bytes, whether every integer is 0) of the table at
    ``log_c`` (:func:`_table_integers`, :func:`_code`)."""
    step, z = _table_integers(rows, root, least, log_c)
    coded, pieces = _code(z)
    return step, coded, pieces, not z.any()


#: Numbers (whole rows, a seeded sample) whose entropy :func:`quantize_shared`'s step search
#: estimates a table's from.
ENTROPY_SAMPLE_VALUES = 1 << 22


def _sample_rows(n_rows: int, k: int) -> np.ndarray:
    """At most about ``ENTROPY_SAMPLE_VALUES / k`` of ``n_rows`` rows, seeded and sorted (not
    a stride: one would keep a single channel of a table's interleaved channels)."""
    count = min(n_rows, max(1, ENTROPY_SAMPLE_VALUES // max(k, 1)))
    return np.sort(np.random.default_rng(0).choice(n_rows, count, replace=False))


def _entropy_bytes(z: np.ndarray, n_rows: int) -> float:
    """Order-0 entropy in bytes of a table of ``n_rows`` rows estimated from the zigzag
    integers ``z`` of some of them, a histogram per band group (:func:`shared_groups`);
    the integers stay below 2^22 (the steps' least)."""
    bits = 0.0
    for g in _group_slices(z.shape[1]):
        counts = np.bincount(z[:, g].ravel())
        counts = counts[counts > 0]
        bits -= float((counts * np.log2(counts / counts.sum())).sum())
    return bits / 8 * n_rows / max(len(z), 1)


#: Most codings of :func:`quantize_shared`'s step search (the first at the entropy's
#: estimate, then by the secant on the coder's bytes), and the share of the budget it aims
#: under (on the Neghip bases a coding aimed at the whole budget came 0.03 % over it); it
#: stops within 5 margins under the budget.
CODING_ROUNDS = 5
CODING_MARGIN = 0.002
#: Tables of at most this many numbers code in a millisecond and may take four times
#: ``CODING_ROUNDS``: the coder's bytes jump with the step on a small table (a 392-number
#: table of means filled 25 of its 202 bytes after five rounds, 201 after more).
CHEAP_CODING_NUMBERS = 1 << 16

#: The shared tables' coder: raw LZMA2 (no container: a small table's header would cost more
#: than its numbers), optimal parsing with a short match search, no literal or position
#: context (each saves a little at every size here, most on small tables, whose contexts
#: the coder would have to learn): on Laplacian integers
#: within 1 % of preset 6's bytes at 8 times its speed (12 against 1.5 MB/s here). On the
#: Neghip bases preset 6 took 5 % under their entropy per band group, bz2 1 % over it, zlib
#: 10 % over.
#: Saved models decode with it: a change needs a new key beside ``"_step"``.
LZMA_FILTERS = ({"id": lzma.FILTER_LZMA2, "preset": 6, "mf": lzma.MF_HC3, "nice_len": 8,
                 "depth": 4, "dict_size": 1 << 22, "lc": 0, "lp": 0, "pb": 0},)


#: A coded table's integers take a byte each; one of ``ESCAPE`` or more is stored as
#: ``ESCAPE`` and its excess as a little-endian uint32 after the bytes. On the Neghip bases at
#: 3 bits 3e-5 of the integers are that large; before, they made every number two bytes.
ESCAPE = 255
#: Bytes of a coded table's stream each coded on its own, on every core (the last piece
#: shorter). Fixed, so that a table's bytes do not depend on the machine. On the Neghip bases
#: (37.7 M numbers at 3 bits) ten pieces coded on 2 cores in 4.7-4.9 s against 7.3-9.1 s as
#: one stream of two byte planes, 0.7 % smaller: each piece's coder adapts to its own rows.
CODING_PIECE_BYTES = 1 << 22


def _code(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(coded stream (n,) uint8, coded bytes of each piece (pieces,) int64) of the zigzag
    integers ``z`` (rows, K): one byte a number (``ESCAPE`` for the larger ones), then the
    larger ones' excess as little-endian uint32, cut into ``CODING_PIECE_BYTES`` pieces."""
    large = z >= ESCAPE
    small = z.astype(np.uint8)
    small[large] = ESCAPE
    raw = memoryview(small.tobytes() + (z[large] - ESCAPE).astype("<u4").tobytes())
    pieces = [raw[i:i + CODING_PIECE_BYTES]
              for i in range(0, len(raw), CODING_PIECE_BYTES)] or [raw]
    coded = cores.map_on_cores(_compress, pieces)
    return (np.frombuffer(b"".join(coded), np.uint8),
            np.array([len(c) for c in coded], np.int64))


def _compress(data) -> bytes:
    return lzma.compress(data, format=lzma.FORMAT_RAW, filters=LZMA_FILTERS)


def _decompress(data) -> bytes:
    return lzma.decompress(data, format=lzma.FORMAT_RAW, filters=LZMA_FILTERS)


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
    """Inverse of :func:`quantize_shared` (its dict) as float32; also the fixed-rate tables
    of models saved before it (``"_bits"``, ``"_scale"``, ``"_offset"``)."""
    shape = tuple(int(n) for n in arrays["_shape"])
    out = (_decode_entropy_coded if "_step" in arrays else _decode_fixed_rate)(arrays, shape)
    out = out.reshape(shape)
    if "_rotation" in arrays:        # stored in its principal channels
        out = _mix_axis(out, arrays["_rotation"], int(arrays["_axis"]))
    return out


def _decode_entropy_coded(arrays: dict, shape: tuple) -> np.ndarray:
    rows = int(np.prod(shape[:-1]))
    step = np.broadcast_to(np.asarray(arrays["_step"], np.float32), (rows,))
    stream = np.asarray(arrays[""], np.uint8)
    if "_planes" in arrays:               # saved before the pieces: one stream of byte planes
        return _decode_planes(_decompress(stream.tobytes()), int(arrays["_planes"]),
                              (rows, shape[-1]), step)
    pieces = np.split(stream, np.cumsum(arrays["_pieces"])[:-1])
    raw = b"".join(cores.map_on_cores(_decompress, [piece.tobytes() for piece in pieces]))
    small = np.frombuffer(raw, np.uint8, count=rows * shape[-1]).reshape(rows, shape[-1])
    over = np.frombuffer(raw, "<u4", offset=small.size)
    out = np.empty(small.shape, np.float32)
    at = 0
    for p in _blocks(out):
        z = small[p].astype(np.int64)
        escaped = z == ESCAPE
        n = int(np.count_nonzero(escaped))
        z[escaped] += over[at:at + n]
        at += n
        out[p] = _from_zigzag(z) * step[p, None]
    return out


def _decode_planes(raw: bytes, planes: int, shape: tuple, step: np.ndarray) -> np.ndarray:
    data = np.frombuffer(raw, np.uint8).reshape(planes, *shape)
    out = np.empty(shape, np.float32)
    for p in _blocks(out):
        z = np.zeros(out[p].shape, np.int64)
        for b in range(planes):
            z |= data[b, p].astype(np.int64) << (8 * b)
        out[p] = _from_zigzag(z) * step[p, None]
    return out


def _from_zigzag(z: np.ndarray) -> np.ndarray:
    mag = ((z + 1) >> 1).astype(np.float32)
    return np.where(z & 1, -mag, mag)


def _decode_fixed_rate(arrays: dict, shape: tuple) -> np.ndarray:
    bits, scale, offset = arrays["_bits"], arrays["_scale"], arrays["_offset"]
    groups = _group_slices(shape[-1])
    sizes = _group_sizes(shape[-1])
    q = [np.zeros((len(bits), n), np.float32) for n in sizes]
    stream, at = arrays[""], 0
    for b, g, rows_b in _streams(bits, sizes):
        n = len(rows_b) * sizes[g]
        length = (n * b + 7) // 8
        q[g][rows_b] = _unpack(stream[at:at + length], b, n).reshape(len(rows_b), sizes[g])
        at += length
    return np.concatenate([q[g] * scale[:, g:g + 1] + offset[:, g:g + 1]
                           for g in range(len(groups))], axis=1)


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
    #: Bits of a quantised model's per-vertex arrays (None: float32); below 8 (``CODED_BITS``)
    #: entropy coded within that many a number on average (:attr:`codes_per_vertex`).
    bits: int | None = None
    #: Whether :meth:`quantized` may entropy-code the per-vertex arrays (bits below 8):
    #: with one step for every number, as :func:`quantize_shared` codes a table of equal
    #: weights. That is what minimises the error for their entropy when every number
    #: weighs alike in the radiance (weights of an orthonormal basis).
    codes_per_vertex = False
    #: Bits a number of the quantised shared tables on average (None: ``SHARED_MEAN_BITS``);
    #: a byte budget raises it to fill the bytes the rest leaves (:meth:`with_table_bits`).
    table_bits: float | None = None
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
    def from_arrays(cls, arrays, decoded: dict | None = None) -> "Model":
        """Rebuild from :meth:`to_arrays` output (e.g. an ``np.load``-ed ``.npz``);
        ``decoded``: ``{field: array}`` of packed fields already decoded from these arrays."""
        fields = {f: np.asarray(arrays[f]) for f in cls.per_vertex + cls.indices + cls.shared}
        packed = {}
        for f in cls.per_vertex + cls.shared:
            suffixes = ("",) + tuple(
                s for s in ("_scale", "_offset", "_bits", "_step", "_pieces", "_planes", "_shape",
                            "_rotation", "_axis", "_coded_bits") if f + s in arrays)
            if f + "_scale" in arrays or f + "_step" in arrays:
                packed[f] = {suffix: np.asarray(arrays[f + suffix]) for suffix in suffixes}
        for f, parts in packed.items():
            if decoded and f in decoded:
                fields[f] = decoded[f]
            elif "_bits" in parts or "_step" in parts:
                fields[f] = dequantize_shared(parts)
            else:
                fields[f] = (_dequantize_shared_8bit if f in cls.shared else dequantize)(
                    parts[""], parts["_scale"], parts["_offset"])
        model = cls(**fields)
        if packed:
            model._packed = packed
            first = packed[cls.per_vertex[0]]
            model.bits = (int(first["_coded_bits"]) if "_coded_bits" in first
                          else 8 * first[""].itemsize)
        return model

    def quantized(self, bits: int = 16, tables: "Model | None" = None) -> "Model":
        """Copy whose per-vertex arrays are quantised to ``bits`` bits (evaluated dequantised).

        Shared arrays of ``SHARED_QUANTISED_NDIM`` or more dimensions (:meth:`table_fields`)
        are stored in :attr:`table_bits` bits a number on average whatever ``bits`` is,
        allocated by :meth:`shared_row_weights`; ``tables``: a ``quantized`` copy of this
        model at the same :attr:`table_bits`, whose decoded tables the new copy shares
        (decoding the Neghip 1.2 KB mode's takes a second or two). Quantising an already
        quantised model starts again from its dequantised values.
        """
        decoded = tables and {f: getattr(tables, f) for f in self.table_fields()}
        return type(self).from_arrays(self.quantized_arrays(bits), decoded=decoded)

    def quantized_arrays(self, bits: int = 16) -> dict[str, np.ndarray]:
        """What ``self.quantized(bits).to_arrays()`` returns, without the dequantised copy
        (for saving: an interpolated model of 70k vertices is 4.5 GB in float32)."""
        arrays = {f: getattr(self, f) for f in self.per_vertex + self.indices + self.shared}
        if bits < 8 and not self.codes_per_vertex:
            raise ValueError(f"a {self.kind!r} model stores its per-vertex numbers in 8 or 16 "
                             f"bits, not {bits}")
        for f in self.per_vertex:
            if bits < 8:
                arrays.update({f + suffix: part for suffix, part in self._coded(f, bits).items()})
                arrays[f + "_coded_bits"] = np.array(bits, np.int64)
                continue
            q, scale, offset = quantize(arrays[f], bits)
            arrays.update({f: q, f + "_scale": scale, f + "_offset": offset})
        for f in self.table_fields():
            arrays.update({f + suffix: part for suffix, part in self._coded(f).items()})
        arrays["kind"] = np.array(self.kind)
        return arrays

    def table_fields(self) -> list[str]:
        """The shared arrays a quantised model entropy-codes (``SHARED_QUANTISED_NDIM``)."""
        return [f for f in self.shared if getattr(self, f).ndim >= SHARED_QUANTISED_NDIM]

    def with_table_bits(self, table_bits: float) -> "Model":
        """The same model (its arrays shared, not copied) whose quantised tables take
        ``table_bits`` bits a number on average (:attr:`table_bits`)."""
        self.__dict__.setdefault("_kept", {})         # shared with the copy
        out = copy.copy(self)
        out.table_bits = float(table_bits)
        return out

    def _coded(self, field: str, bits: int | None = None) -> dict[str, np.ndarray]:
        """:func:`quantize_shared` of ``field``, kept: a table at :attr:`table_bits`
        (``bits`` None), per-vertex numbers at ``bits`` bits a number. A model is measured at
        16, 8 and ``CODED_BITS`` bits with the same tables, and a budget re-codes its tables
        in more bits with the same weights (the arrays are never changed in place;
        :meth:`with_table_bits` copies share what is kept)."""
        if bits is None:
            key = field, SHARED_MEAN_BITS if self.table_bits is None else self.table_bits
        else:
            key = field, "per vertex", bits
        kept = self.__dict__.setdefault("_kept", {})
        if key not in kept:
            kept[key] = (quantize_shared(getattr(self, field), None, mean_bits=bits)
                         if bits is not None else quantize_shared(
                             getattr(self, field), self.shared_row_weights(field), key[1],
                             channel_axis=self.channel_axes.get(field)))
        return kept[key]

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
        coded = dtype is None and self.bits is not None and self.bits < 8
        if dtype is None and not coded:
            dtype = {None: np.float32, 16: np.uint16, 8: np.uint8}[self.bits]
        v = self.n_vertices
        total = 0.0
        for f in self.per_vertex:
            if coded:               # the coded stream with its step, pieces and shape
                total += sum(part.nbytes for part in self._packed[f].values()) / v
                continue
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
