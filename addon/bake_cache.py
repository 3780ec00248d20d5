"""The bake cache: chunked, hashed and resumable, on disk next to the .blend (numpy only).

Layout of ``<blend stem>_pvrt/bake/``::

    index.json            format, the inputs' hashes, every part's layout (written atomically)
    main.directions.npy   (D, 3) float64, the directions of part "main"
    main.mask.npy         (V, D) bool, which (vertex, direction) pairs are baked
    main.00000.npy        (n, 4) float32 premultiplied RGBA of the rays of chunk 0
    ...
    heldout.*             the same for the held-out part (higher sample count), if any
    main.p1.*, heldout.p1.*, ...   an editable-colours bake's further passes (below)

An editable-colours bake (:mod:`.element_colours`) renders every ray once per pass, each pass
with other element colours (``Part.colours``): pass 0 is part ``main`` itself, pass ``p`` part
``main.p<p>``, with the same rays and the same chunk seeds; the index's ``ramp`` holds the
ramp it was baked with, and :func:`load_result` assembles the passes into element channels.

Rays are numbered in the canonical order ``np.flatnonzero(mask.ravel())`` (vertex-major).
A chunk is either a contiguous range of rays (``kind="rays"``, the ray method) or every ray
of a contiguous range of directions (``kind="directions"``, the orthographic reference),
stored in canonical order. Every file is written to a temporary name and renamed into place
(``os.replace``), so a bake killed at any moment (SIGKILL included) loses at most the chunk in
flight, and a finished chunk is never half written.

Any input that differs from the index (volume, transfer function, mesh, directions, samples,
method, seed, chunk layout, renderer settings, Blender version) makes the cache *stale*: the
next bake says so and starts over; chunks of different inputs are never mixed.
OS errors (read-only folder, disk full) become :class:`BakeCacheError` with a one-line
message, raised before anything already in the cache is removed.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import element_colours
from .paths import cache_dir_for

FORMAT = 1
INDEX = "index.json"
PART_NAMES = ("main", "heldout")


class BakeCacheError(RuntimeError):
    """The cache cannot be read or written; ``str()`` is a one-line message for the user."""


# ----------------------------------------------------------------------------- hashing


def array_hash(*arrays) -> str:
    """SHA-256 (hex, 16 chars) of arrays' dtypes, shapes and bytes, and of plain values."""
    h = hashlib.sha256()
    for a in arrays:
        if isinstance(a, (str, bytes, int, float, bool)) or a is None:
            h.update(repr(a).encode())
            continue
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def file_hash(path) -> str:
    """SHA-256 (hex, 16 chars) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def default_cache_dir(blend_path) -> Path:
    """``<folder>/<blend stem>_pvrt/bake`` for a saved .blend file."""
    return cache_dir_for(blend_path) / "bake"


# ----------------------------------------------------------------------------- layout


@dataclass
class Part:
    """One set of rays baked at one sample count: "main" or "heldout" (or a further pass of
    an editable-colours bake, ``main.p1``, ...).

    ``bounds`` are chunk boundaries: ray offsets (kind "rays") or direction indices (kind
    "directions"), increasing, from 0 to the number of rays or directions. ``colours``: the
    (E, 3) ramp element colours this part renders with (editable-colours bakes), else None.
    """

    name: str
    directions: np.ndarray
    mask: np.ndarray
    samples: int
    seed: int
    kind: str = "rays"
    bounds: np.ndarray | None = None
    colours: np.ndarray | None = None

    def __post_init__(self):
        base, _, rest = self.name.partition(".")
        if base not in PART_NAMES or (rest and not (rest[:1] == "p" and rest[1:].isdigit()
                                                    and int(rest[1:]) > 0)):
            raise ValueError(f"part name must be one of {PART_NAMES}, with .p<N> for a pass")
        if self.colours is not None:
            self.colours = np.asarray(self.colours, np.float64).reshape(-1, 3)
        self.directions = np.asarray(self.directions, np.float64).reshape(-1, 3)
        self.mask = np.asarray(self.mask, bool)
        if self.mask.ndim != 2 or self.mask.shape[1] != len(self.directions):
            raise ValueError(f"mask {self.mask.shape} does not match {len(self.directions)} "
                             "directions")
        if self.kind not in ("rays", "directions"):
            raise ValueError("kind must be 'rays' or 'directions'")
        if self.bounds is None:
            self.bounds = np.array([0, self.n_rays if self.kind == "rays" else self.n_directions])
        self.bounds = np.asarray(self.bounds, np.int64)
        end = self.n_rays if self.kind == "rays" else self.n_directions
        if self.bounds[0] != 0 or self.bounds[-1] != end or np.any(np.diff(self.bounds) < 0):
            raise ValueError(f"chunk bounds must increase from 0 to {end}")

    @property
    def base(self) -> str:
        """"main" or "heldout": what the part measures, whichever pass it is."""
        return self.name.split(".")[0]

    @property
    def colour_pass(self) -> int:
        return int(self.name.partition(".p")[2] or 0)

    @property
    def n_vertices(self) -> int:
        return int(self.mask.shape[0])

    @property
    def n_directions(self) -> int:
        return int(self.mask.shape[1])

    @property
    def n_rays(self) -> int:
        return int(np.count_nonzero(self.mask))

    @property
    def n_chunks(self) -> int:
        return len(self.bounds) - 1

    def spec(self) -> dict:
        """What identifies this part's results (goes into the index)."""
        spec = {"directions": array_hash(self.directions), "mask": array_hash(self.mask),
                "samples": int(self.samples), "seed": int(self.seed), "kind": self.kind,
                "bounds": [int(b) for b in self.bounds], "n_vertices": self.n_vertices,
                "n_directions": self.n_directions, "n_rays": self.n_rays,
                "n_chunks": self.n_chunks}
        if self.colours is not None:
            spec["colours"] = self.colours.tolist()
        return spec

    @classmethod
    def from_spec(cls, path, name: str, spec: dict) -> "Part":
        """The part ``name`` of the cache folder ``path`` as its index ``spec`` describes it.

        Raises ValueError when the stored arrays do not match the spec, OSError when missing.
        """
        path = Path(path)
        part = cls(name, np.load(path / f"{name}.directions.npy"),
                   np.load(path / f"{name}.mask.npy"), spec["samples"], spec["seed"],
                   spec["kind"], np.asarray(spec["bounds"], np.int64), spec.get("colours"))
        if part.spec() != spec:
            raise ValueError("the index does not match the stored arrays")
        return part

    def _row_starts(self) -> np.ndarray:
        """(V + 1,) offset of each vertex's first ray in canonical order (cached)."""
        if getattr(self, "_starts", None) is None:
            self._starts = np.concatenate([[0], np.cumsum(np.count_nonzero(self.mask, axis=1))])
        return self._starts

    def chunk_pairs(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(vertex, direction) indices of chunk ``i``'s rays, in canonical order."""
        lo, hi = int(self.bounds[i]), int(self.bounds[i + 1])
        if self.kind == "rays":
            starts = self._row_starts()
            v0 = int(np.searchsorted(starts, lo, side="right")) - 1
            v1 = int(np.searchsorted(starts, hi, side="left"))
            v, d = np.nonzero(self.mask[v0:v1])
            a = lo - int(starts[v0])
            return v[a:a + hi - lo] + v0, d[a:a + hi - lo]
        v, d = np.nonzero(self.mask[:, lo:hi])
        return v, d + lo

    def chunk_size(self, i: int) -> int:
        lo, hi = int(self.bounds[i]), int(self.bounds[i + 1])
        if self.kind == "rays":
            return hi - lo
        return int(np.count_nonzero(self.mask[:, lo:hi]))

    def chunk_seed(self, i: int) -> int:
        """The Cycles seed of chunk ``i``: fixed by the bake seed, the part and the chunk (the
        same in every pass of an editable-colours bake, so the passes trace the same paths)."""
        salt = PART_NAMES.index(self.base)
        h = hashlib.sha256(f"{self.seed}:{salt}:{i}".encode()).digest()
        return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def ray_bounds(n_rays: int, chunk_rays: int) -> np.ndarray:
    """Chunk boundaries for ``n_rays`` rays in chunks of at most ``chunk_rays``, evenly sized."""
    n_chunks = max(1, -(-n_rays // max(int(chunk_rays), 1)))
    return np.linspace(0, n_rays, n_chunks + 1).round().astype(np.int64)


def direction_bounds(n_directions: int, per_chunk: int) -> np.ndarray:
    """Chunk boundaries over directions, ``per_chunk`` directions per chunk."""
    b = list(range(0, n_directions, max(int(per_chunk), 1))) + [n_directions]
    return np.array(b, np.int64)


# ----------------------------------------------------------------------------- results


@dataclass
class HeldOut:
    """Held-out directions baked at a higher sample count, for the fit's error measurement."""

    directions: np.ndarray
    mask: np.ndarray
    packed: np.ndarray
    samples: int

    @property
    def values(self) -> np.ndarray:
        return _dense(self.mask, self.packed)


@dataclass
class BakeResult:
    """A finished bake.

    Attributes
    ----------
    directions : (D, 3) float64, unit, from the surface towards the viewer
    mask : (V, D) bool, the baked (vertex, direction) pairs
    packed : (n, C) float32 (property), premultiplied RGBA (C = 4) of the baked pairs in
        canonical order ``np.flatnonzero(mask.ravel())``, or an editable-colours bake's
        element channels (C = E + 1, :mod:`.element_colours`); once ``values`` is built it
        is a new copy taken from it on every access
    values : (V, D, C) float32 (property, built on first use, after which the packed array
        is let go), zeros where not baked
    heldout : HeldOut or None
    samples, seed, method : the bake's settings
    cache_dir : Path
    stats : dict  rays, seconds, rays_per_s, chunks, chunks_reused, status, ...
    ramp : element_colours.Ramp of an editable-colours bake, else None
    """

    directions: np.ndarray
    mask: np.ndarray
    _packed: np.ndarray | None
    samples: int
    seed: int
    method: str
    heldout: HeldOut | None = None
    cache_dir: Path | None = None
    stats: dict = field(default_factory=dict)
    _values: np.ndarray | None = field(default=None, repr=False)
    ramp: element_colours.Ramp | None = None

    def __post_init__(self):
        if self._packed is None and self._values is None:
            raise ValueError("a bake result needs its packed or its dense values")

    @property
    def packed(self) -> np.ndarray:
        return self._packed if self._packed is not None else self._values[self.mask]

    @property
    def values(self) -> np.ndarray:
        if self._values is None:
            self._values = _dense(self.mask, self._packed)
            # The dense array holds the same numbers: keeping one copy saves 3 GB on a
            # 70k-vertex bake, and ``packed`` is rebuilt from it when asked for.
            self._packed = None
        return self._values


def _dense(mask: np.ndarray, packed: np.ndarray) -> np.ndarray:
    out = np.zeros(mask.shape + packed.shape[1:], np.float32)
    out[mask] = packed
    return out


# ----------------------------------------------------------------------------- the cache


def _os_message(exc: OSError, path: Path, doing: str) -> str:
    reason = exc.strerror or str(exc)
    hint = ""
    if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        hint = " (the folder is read-only: choose another cache folder or fix its permissions)"
    elif exc.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = " (the disk is full: free some space)"
    return f"cannot {doing} the bake cache in {path}: {reason}{hint}"


class BakeCache:
    """The cache folder of one bake: its index, its parts and their chunks.

    Parameters
    ----------
    path : folder, created if needed
    inputs : dict of str -> str  hashes and settings shared by all parts (volume, tf, mesh,
        method, renderer, blender ...)
    parts : list of Part
    ramp : element_colours.Ramp of an editable-colours bake (written into the index, not part
        of its key: the colours it records may change without making the cache stale)
    surface_matrix : (4, 4) world matrix of the surface when baked (written into the index,
        not part of its key), read back by :func:`surface_matrix`; a resumed bake keeps the
        one it was started with
    placement : (3,) where the surface sits against the volume (``bake.surface_offset``),
        part of the key within ``placement_tolerance`` (a float32 location moved with the
        other's rounds it), so that moving the two together keeps the cache
    earlier_inputs : ``inputs`` as an index without a ``placement`` would hold them for the
        same bake (``bake.inputs_before_placement``): such an index is taken as this key's and
        rewritten with it on opening
    """

    def __init__(self, path, inputs: dict, parts: list[Part], ramp=None, surface_matrix=None,
                 placement=None, placement_tolerance: float = 0.0, earlier_inputs=None):
        self.path = Path(path)
        self.inputs = {str(k): str(v) for k, v in inputs.items()}
        self.parts = {p.name: p for p in parts}
        self.ramp = ramp
        self.surface_matrix = surface_matrix
        self.placement = None if placement is None else np.asarray(placement, np.float64)
        self.placement_tolerance = float(placement_tolerance)
        self.earlier_inputs = None if earlier_inputs is None else \
            {str(k): str(v) for k, v in earlier_inputs.items()}
        self.status = None        # "new", "resumed", "restarted", "stale"
        self.message = ""

    # -- identity
    def key(self) -> dict:
        return {"format": FORMAT, "inputs": self.inputs,
                "parts": {name: part.spec() for name, part in self.parts.items()}}

    def read_index(self) -> dict | None:
        try:
            with open(self.path / INDEX) as f:
                return json.load(f)
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}          # unreadable or corrupt: treat as stale

    def differences(self, index: dict) -> list[str]:
        """Human-readable differences between ``index`` and this bake's key."""
        if not index:
            return ["the index is missing or unreadable"]
        key = self.key()
        # an index from before the placement: its inputs' world positions placed the surface
        earlier = "placement" not in index and self.earlier_inputs is not None
        if earlier:
            key["inputs"] = self.earlier_inputs
        diffs = []
        if index.get("format") != key["format"]:
            diffs.append(f"cache format {index.get('format')} -> {key['format']}")
        old_in = index.get("inputs", {})
        for k in sorted(set(old_in) | set(key["inputs"])):
            if old_in.get(k) != key["inputs"].get(k):
                diffs.append(f"{k} changed")
        old_parts = index.get("parts", {})
        for name in sorted(set(old_parts) | set(key["parts"])):
            a, b = old_parts.get(name), key["parts"].get(name)
            if a is None or b is None:
                diffs.append(f"part {name} {'added' if a is None else 'removed'}")
                continue
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    if k in ("samples", "seed", "n_rays", "n_chunks", "kind"):
                        diffs.append(f"{name} {k} {a.get(k)} -> {b.get(k)}")
                    else:
                        diffs.append(f"{name} {k} changed")
        if not earlier and not placed_alike(index.get("placement"), self.placement,
                                            self.placement_tolerance):
            diffs.append("the surface moved against the volume")
        return diffs

    # -- opening
    def open(self, resume: bool = False) -> str:
        """Prepare the folder for baking; returns and records the status.

        ``resume`` and an index with the same key: finished chunks are reused ("resumed").
        Same key without ``resume``: start over ("restarted"). A different key: the cache
        is stale, start over ("stale"; ``message`` says what changed).
        """
        index = self.read_index()
        diffs = None if index is None else self.differences(index)
        if index is not None and not diffs:
            if resume:
                if "placement" not in index and self.placement is not None:
                    self._check_writable()          # matched by earlier_inputs: today's key
                    self._atomic_write(INDEX, json.dumps(
                        {**index, "inputs": self.inputs, "placement": self.placement.tolist()},
                        indent=1).encode())
                self.status = "resumed"
                done = sum(len(self.done_chunks(n)) for n in self.parts)
                total = sum(p.n_chunks for p in self.parts.values())
                self.message = f"resuming the bake in {self.path}: {done} of {total} chunks done"
                if done < total:
                    self._check_writable()
                self._remove_tmp()
                return self.status
            self.status = "restarted"
            self.message = f"starting the bake over in {self.path} (resume not requested)"
        elif index is not None:
            self.status = "stale"
            self.message = (f"the bake cache in {self.path} is stale ("
                            + "; ".join(diffs[:6]) + "): starting over")
        else:
            self.status = "new"
            self.message = f"new bake cache in {self.path}"
        self._check_writable()
        self._clear()
        self._write_layout()
        return self.status

    def _check_writable(self):
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            probe = self.path / f".probe-{os.getpid()}"
            with open(probe, "wb") as f:
                f.write(b"0" * 4096)
                f.flush()
                os.fsync(f.fileno())
            probe.unlink()
        except OSError as exc:
            raise BakeCacheError(_os_message(exc, self.path, "write")) from None

    def _clear(self):
        try:
            (self.path / INDEX).unlink(missing_ok=True)
            for f in self.path.iterdir():
                if f.name.split(".")[0] in PART_NAMES or f.name.startswith(".tmp-"):
                    f.unlink()
        except OSError as exc:
            raise BakeCacheError(_os_message(exc, self.path, "clear")) from None

    def _remove_tmp(self):
        try:
            for f in self.path.glob(".tmp-*"):
                f.unlink()
        except OSError:
            pass

    def _write_layout(self):
        for name, part in self.parts.items():
            self._save(f"{name}.directions.npy", part.directions)
            self._save(f"{name}.mask.npy", part.mask)
        index = self.key()
        index["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        if self.ramp is not None:
            index["ramp"] = json.loads(self.ramp.to_json())
        if self.surface_matrix is not None:
            index["surface_matrix"] = np.asarray(self.surface_matrix, np.float64).tolist()
        if self.placement is not None:
            index["placement"] = self.placement.tolist()
        self._atomic_write(INDEX, json.dumps(index, indent=1).encode())

    # -- files
    def _atomic_write(self, name: str, data: bytes):
        tmp = self.path / f".tmp-{os.getpid()}-{name}"
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path / name)
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            raise BakeCacheError(_os_message(exc, self.path, "write")) from None

    def _save(self, name: str, array: np.ndarray):
        import io

        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(array))
        self._atomic_write(name, buf.getvalue())

    @staticmethod
    def chunk_name(part: str, i: int) -> str:
        return f"{part}.{i:05d}.npy"

    def done_chunks(self, part: str) -> list[int]:
        """Indices of the finished chunks of ``part`` whose files are complete."""
        p = self.parts[part]
        done = []
        for i in range(p.n_chunks):
            f = self.path / self.chunk_name(part, i)
            if f.is_file() and self._chunk_ok(f, p.chunk_size(i)):
                done.append(i)
        return done

    @staticmethod
    def _chunk_ok(f: Path, n: int) -> bool:
        try:
            a = np.load(f, mmap_mode="r")
            return a.shape == (n, 4) and a.dtype == np.float32
        except (OSError, ValueError):
            return False

    def write_chunk(self, part: str, i: int, values: np.ndarray):
        """Store chunk ``i`` of ``part``: (n, 4) float32 RGBA in canonical order."""
        p = self.parts[part]
        values = np.asarray(values, np.float32)
        if values.shape != (p.chunk_size(i), 4):
            raise ValueError(f"chunk {i} of {part}: expected {(p.chunk_size(i), 4)}, "
                             f"got {values.shape}")
        self._save(self.chunk_name(part, i), values)

    def read_chunk(self, part: str, i: int) -> np.ndarray:
        return np.load(self.path / self.chunk_name(part, i))

    def complete(self) -> bool:
        return all(len(self.done_chunks(n)) == p.n_chunks for n, p in self.parts.items())

    def assemble(self, part: str) -> np.ndarray:
        """(n_rays, 4) float32 of a finished part, in canonical order."""
        return _assemble(self.path, self.parts[part])


def _assemble(path: Path, part: Part) -> np.ndarray:
    out = np.empty((part.n_rays, 4), np.float32)
    if part.kind == "rays":
        for i in range(part.n_chunks):
            out[part.bounds[i]:part.bounds[i + 1]] = np.load(path / BakeCache.chunk_name(part.name, i))
        return out
    # chunks over direction ranges: scatter each into canonical (vertex-major) order
    starts = part._row_starts()
    for i in range(part.n_chunks):
        lo, hi = int(part.bounds[i]), int(part.bounds[i + 1])
        before = np.count_nonzero(part.mask[:, :lo], axis=1)
        within = np.cumsum(part.mask[:, lo:hi], axis=1) - 1
        v, d = np.nonzero(part.mask[:, lo:hi])
        out[starts[v] + before[v] + within[v, d]] = np.load(
            path / BakeCache.chunk_name(part.name, i))
    return out


def load_result(path, *, stats: dict | None = None) -> BakeResult:
    """Load a finished bake from its cache folder (no inputs needed).

    Raises BakeCacheError if the folder has no index or a chunk is missing.
    """
    path = Path(path)
    try:
        with open(path / INDEX) as f:
            index = json.load(f)
    except (OSError, ValueError) as exc:
        raise BakeCacheError(f"no finished bake in {path}: {exc}") from None
    parts = {}
    for name, spec in index.get("parts", {}).items():
        try:
            part = Part.from_spec(path, name, spec)
            parts[name] = (part, _assemble(path, part))
        except (OSError, ValueError, KeyError) as exc:
            raise BakeCacheError(f"the bake in {path} is incomplete or damaged ({name}: "
                                 f"{exc}); bake again with resume") from None
    if "main" not in parts:
        raise BakeCacheError(f"no main part in the bake in {path}")
    ramp = None
    if "ramp" in index:
        ramp = element_colours.Ramp.from_json(json.dumps(index["ramp"]))
        parts = _element_channels(parts, ramp, path)
    main, packed = parts["main"]
    heldout = None
    if "heldout" in parts:
        h, hp = parts["heldout"]
        heldout = HeldOut(h.directions, h.mask, hp, h.samples)
    return BakeResult(main.directions, main.mask, packed, main.samples, main.seed,
                      index.get("inputs", {}).get("method", ""), heldout, path,
                      dict(stats or {}), ramp=ramp)


def placed_alike(recorded, placement, tolerance: float) -> bool:
    """Whether a recorded placement (a list, or None) and ``placement`` ((3,) or None) agree
    within ``tolerance`` in every coordinate; two missing ones agree."""
    if recorded is None or placement is None:
        return recorded is None and placement is None
    try:
        return bool(np.all(np.abs(np.asarray(recorded, np.float64) - placement) <= tolerance))
    except (TypeError, ValueError):         # not three numbers: an index written by hand
        return False


def surface_matrix(path) -> np.ndarray | None:
    """(4, 4) float64 world matrix the surface had when the bake in ``path`` was made (the
    frame of its directions); None for a bake that did not record it, or no bake."""
    try:
        with open(Path(path) / INDEX) as f:
            m = json.load(f).get("surface_matrix")
    except (OSError, ValueError):
        return None
    return None if m is None else np.array(m, np.float64).reshape(4, 4)


def _element_channels(parts: dict, ramp, path) -> dict:
    """``{base: (pass 0's Part, (n, E + 1) element channels)}`` of an editable bake's passes."""
    out = {}
    n = element_colours.n_passes(ramp.n_elements)
    for base in PART_NAMES:
        if base not in parts:
            continue
        names = [base] + [f"{base}.p{p}" for p in range(1, n)]
        missing = [name for name in names if name not in parts]
        if missing:
            raise BakeCacheError(f"the editable-colours bake in {path} lacks pass "
                                 f"{', '.join(missing)}; bake again")
        out[base] = (parts[base][0], element_colours.assemble_channels(
            [parts[name][1] for name in names], ramp.n_elements, ramp.emission_per_density))
    return out
