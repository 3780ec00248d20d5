"""Fit every requested mode from a bake, measure it, store it (numpy only).

A mode spec is ``sh<K>`` (K a square: 9, 16, 49, 100, 196, 400, ...), ``sh:auto`` (the fewest
coefficients meeting a held-out tolerance), ``auto`` (the fewest stored bytes meeting it, of
any family: :func:`fit_auto`), ``shc<K>`` (SH per decorrelated colour channel, the first
at K coefficients and the others at the orders their energy earns: :mod:`.shc`), ``pca<M>``,
``pca<M>x<Q>`` or ``pca<M>x<Q>sh<K>`` (clustered PCA with M weights per vertex and Q
clusters, over an SH fit with K coefficients, by default ``(pca.DEFAULT_SH_ORDER + 1)**2``),
``interp`` (the baked samples, interpolated), or ``<base>+r<N>`` (an SH, SH per channel or
clustered PCA spec as base, plus the N baked residual samples per vertex, on average, that
it misses most: :mod:`.sparse`, not band-limited, bytes varying per vertex).

:func:`fit_all` fits every SH order its specs need (``sh<K>``, the interpolated mode's fill)
in one :func:`fit.fit_sh_orders` call and every PCA base (fitted with the smoothness penalty,
:data:`pca.BASE_RIDGE`) in another, and the PCA modes over the same base share its k-means
features and, per cluster count, its clusters.

Error is measured one way everywhere (``metrics``): held-out directions only, over the
directions each vertex faces (the held-out mask of the bake).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from . import element_colours, fit, interp, metrics, models, pca, sh, shc, sparse

DEFAULT_CLUSTERS = 16
#: Rounds of fitting the PCA to the baked directions only (``pca.fit_pca``'s ``em_rounds``,
#: over-relaxed by ``pca.EM_RELAXATION``): on the Neghip bake 6 rounds over-relaxed 1.5
#: gained 1.1 dB over one at pca32x64sh400 (29.34 -> 30.41) and pca128x32sh900 (34.04 ->
#: 35.16), for about 3 and 8 s a round; more rounds gain less (plain EM: +0.2 dB from 8 to
#: 12 rounds). 5 rounds at 1.8 reach what 6 at 1.5 did: pca256x26sh1600 39.175 against
#: 39.176 dB, pca96x28sh900 34.727 against 34.729 (4 rounds: 39.139, 34.659; FIGURES.md,
#: 2026-12-21 small hours).
PCA_EM_ROUNDS = 5
_SPEC = re.compile(
    r"^(sh(\d+)|sh:auto|pca(\d+)(?:x(\d+))?(?:sh(\d+))?|interp|shc(\d+)|auto)$")
#: ``<base>+r<N>``: the sparse residual samples over a base spec.
_SPARSE = re.compile(r"^(?P<base>[^+]+)\+r(?P<n>\d+)$")
SPARSE_BASES = re.compile(r"^(sh\d|shc|pca)")


def split_sparse(spec: str) -> tuple[str, int] | None:
    """``('pca48x16', 100)`` for ``'pca48x16+r100'``; None for a spec of another family."""
    m = _SPARSE.match(spec)
    return (m.group("base"), int(m.group("n"))) if m else None


def base_spec(spec: str) -> str:
    """The base of a sparse spec (``'pca48x16'`` for ``'pca48x16+r100'``), else ``spec``."""
    return (split_sparse(spec) or (spec,))[0]


def parse_byte_budgets(text: str) -> list[float]:
    """``"300,1200"`` -> per-vertex byte budgets [300.0, 1200.0]; ValueError unless every one
    is a positive number."""
    try:
        budgets = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"byte budgets must be numbers of bytes per vertex, e.g. 300,1200: "
                         f"{text!r}") from None
    if not budgets or not all(np.isfinite(b) and b > 0 for b in budgets):
        raise ValueError(f"byte budgets must be positive: {text!r}")
    return budgets


def parse_modes(text) -> list[str]:
    """``"sh49,sh400,pca49"`` (or a list) -> validated list of specs."""
    specs = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for spec in (s.strip().lower() for s in specs):
        sparse_of = split_sparse(spec)
        if sparse_of:
            base, n = sparse_of
            if not SPARSE_BASES.match(base) or n < 1:
                raise ValueError(f"mode {spec}: use <base>+r<N> with N >= 1 and an sh<K>, "
                                 "shc<K> or pca<M>[x<Q>][sh<K>] base")
            parse_modes([base])
            out.append(spec)
            continue
        m = _SPEC.match(spec)
        if not m:
            raise ValueError(f"unknown mode {spec!r}: use sh<K>, sh:auto, shc<K>, "
                             "pca<M>[x<Q>][sh<K>], interp, auto or <base>+r<N>")
        for k in (m.group(2), m.group(5), m.group(6)):
            if k and (int(k) < 1 or round(np.sqrt(int(k))) ** 2 != int(k)):
                raise ValueError(f"mode {spec}: the number of SH coefficients must be a square")
        out.append(spec)
    return out


def fit_mode(spec: str, bake, tolerance_db: float = 30.0, sh_cache: dict | None = None):
    """Fit one mode from a ``bake_cache.BakeResult``.

    ``sh_cache`` (kept by :func:`fit_all` across modes) holds the SH fits by order ``L``
    (a PCA base's by ``('smooth', L)``),
    the PCA preparations by base order (``('pca', L)``), under ``'wanted'`` every order
    to fit along with the first one missing, under ``'models'`` every mode fitted (the base
    of a sparse mode is fitted once) and under ``'residuals'`` a sparse base's residual.
    """
    sh_cache = {} if sh_cache is None else sh_cache
    fitted = sh_cache.setdefault("models", {})
    if spec not in fitted:
        fitted[spec] = _fit_new(spec, bake, tolerance_db, sh_cache)
    return fitted[spec]


def _fit_new(spec: str, bake, tolerance_db: float, sh_cache: dict):
    sparse_of = split_sparse(spec)
    if sparse_of:
        base = fit_mode(sparse_of[0], bake, tolerance_db, sh_cache)
        residuals = sh_cache.setdefault("residuals", {})
        if sparse_of[0] not in residuals:
            residuals.clear()        # one at a time: each is the size of the bake's values
            residuals[sparse_of[0]] = sparse.residual(bake.values, bake.mask,
                                                      bake.directions, base)
        return sparse.fit_sparse(bake.values, bake.mask, bake.directions, base, sparse_of[1],
                                 spec, residuals[sparse_of[0]])
    m = _SPEC.match(spec)
    if m.group(2):
        return _sh(bake, sh.sh_order(int(m.group(2))), sh_cache)
    if m.group(6):
        energies, rotation = _principal_channels(bake, sh_cache)
        orders = shc.channel_orders(sh.sh_order(int(m.group(6))), energies)
        sh_cache.setdefault("wanted", set()).update(orders)
        return shc.from_sh_fits({L: _sh(bake, L, sh_cache) for L in set(orders)}, rotation,
                                orders)
    if spec == "auto":
        return fit_auto(bake, tolerance_db, sh_cache)
    if spec == "sh:auto":
        held = _held(bake)
        mix = None if bake.ramp is None else element_colours.mix_matrix(bake.ramp.colours)
        if mix is not None:
            held = (element_colours.mix(held[0], bake.ramp.colours),) + held[1:]
        model, _ = fit.auto_order(bake.values, bake.mask, bake.directions, *held,
                                  tolerance_db, mix=mix)
        return model
    if m.group(3):
        L = _pca_order(m)
        clusters = int(m.group(4) or DEFAULT_CLUSTERS)
        shared = sh_cache.setdefault(("pca", L), {})
        rounds = pca_em_rounds(L, bake)
        if "complete" not in shared:
            # the base's normal matrices, if it is fitted now, for its completion's rounds
            # (left empty, the completion builds them on first use)
            normals: dict = {}
            _sh(bake, L, sh_cache, smooth=True, normals=normals if rounds else None)
            shared["complete"] = fit.completion(bake.mask, bake.directions, L,
                                                pca.BASE_RIDGE, smooth=True, normals=normals)
        return pca.fit_pca(None, None, None, int(m.group(3)), clusters,
                           sh_model=_sh(bake, L, sh_cache, smooth=True), shared=shared,
                           complete=shared["complete"], em_rounds=rounds)
    fill = None if bake.mask.all() else _sh(bake, interp.default_fill_order(len(bake.directions)),
                                            sh_cache)
    return interp.fit_interpolated(bake.values, bake.mask, bake.directions, fill=fill)


def pca_em_rounds(L: int, bake) -> int:
    """EM rounds of a clustered PCA over order ``L``: ``PCA_EM_ROUNDS`` when the baked
    directions determine the order (at most half as many coefficients as directions, as a
    vertex faces about half), else one. Below that the completion's normal matrix over all
    directions is singular but for its ridge, and repeated rounds amplify its null space
    (a 40-direction bake at order 19 fell from 9.9 to -10 dB in 6 rounds at 1.5)."""
    return PCA_EM_ROUNDS if (L + 1) ** 2 <= len(bake.directions) // 2 else min(PCA_EM_ROUNDS, 1)


def _principal_channels(bake, cache: dict):
    """(energies, rotation) of the bake's principal colour channels, computed once."""
    if "channels" not in cache:
        cache["channels"] = shc.principal_channels(shc.channel_moments(bake.values, bake.mask))
    return cache["channels"]


def _pca_order(match) -> int:
    return sh.sh_order(int(match.group(5))) if match.group(5) else pca.DEFAULT_SH_ORDER


def bytes_per_vertex(spec: str, n_directions: int, n_vertices: int,
                     channels: int = 4, energies=None, bits: int = 16) -> float:
    """Stored bytes per vertex of mode ``spec`` before fitting it, its per-vertex numbers in
    ``bits`` bits, shared tables amortised over ``n_vertices`` (what ``measure`` reports as
    ``bytes_per_vertex_16bit`` or ``_8bit``; a sparse mode's samples are 8-bit either way).

    ``energies``: the bake's principal channel energies (:func:`.shc.principal_channels`),
    which set an ``shc`` mode's orders; without them its bytes are an upper bound (every
    channel at the first one's order)."""
    spec = parse_modes([spec])[0]
    sparse_of = split_sparse(spec)
    if sparse_of:
        base = bytes_per_vertex(sparse_of[0], n_directions, n_vertices, channels, energies,
                                bits)
        return sparse.bytes_per_vertex(base, sparse_of[1], n_directions, n_vertices, channels)
    m = _SPEC.match(spec)
    scale_offset = 2 * 4 / max(n_vertices, 1)           # float32 scale and offset per column
    each = bits / 8 + scale_offset                     # bytes of one per-vertex number
    if m.group(2):
        return channels * int(m.group(2)) * each
    if m.group(6):
        L = sh.sh_order(int(m.group(6)))
        orders = [L] * channels if energies is None else shc.channel_orders(L, energies)
        return (sum((o + 1) ** 2 for o in orders) * each
                + (channels * channels + channels) * 4 / max(n_vertices, 1))
    if spec == "auto":        # at most the interpolated mode, the largest it tries
        return bytes_per_vertex("interp", n_directions, n_vertices, channels, bits=bits)
    if spec == "sh:auto":     # at most the largest order it tries
        return bytes_per_vertex(f"sh{max(fit.DEFAULT_ORDERS)}", n_directions,
                                n_vertices, channels, bits=bits)
    if m.group(3):
        weights, clusters = int(m.group(3)), int(m.group(4) or DEFAULT_CLUSTERS)
        k = (_pca_order(m) + 1) ** 2
        rows = clusters * (weights + 1) * channels      # models.quantize_shared's rows
        # at most SHARED_MEAN_BITS a number and a float32 step a row; each of the two tables'
        # principal channels (float32), axis, a piece's length and shape (int64: 3 + 4
        # numbers; a large table has a length every models.CODING_PIECE_BYTES)
        shared = rows * (k * models.SHARED_MEAN_BITS / 8 + 4) \
            + 2 * (channels * channels * 4 + 8 + 8) + 7 * 8
        return weights * each + 2 + shared / max(n_vertices, 1)     # + the uint16 label
    cols = n_directions * channels
    return cols * each + n_directions * 3 * 8 / max(n_vertices, 1)


def sh_fits_needed(specs, n_directions: int | None = None) -> set:
    """The SH fits that fitting ``specs`` uses, by their keys in :func:`fit_mode`'s cache:
    order ``L`` for the ridge fit of an SH mode or the interpolation fill (of a bake of
    ``n_directions``: :func:`interp.default_fill_order`), ``('smooth', L)`` for a PCA base's."""
    out = set()
    for spec in parse_modes(specs):
        spec = base_spec(spec)
        m = _SPEC.match(spec)
        if m.group(2) or m.group(6):      # (shc: its first channel's; the data set the others)
            out.add(sh.sh_order(int(m.group(2) or m.group(6))))
        elif m.group(3):
            out.add(("smooth", _pca_order(m)))
        elif spec == "interp":
            out.add(interp.DEFAULT_FILL_ORDER if n_directions is None else
                    interp.default_fill_order(n_directions))
    return out


def sh_orders_needed(specs, n_directions: int | None = None) -> set[int]:
    """SH orders ``L`` that fitting ``specs`` uses (modes, PCA bases, interpolation fill, of
    a bake of ``n_directions``: :func:`sh_fits_needed`)."""
    return {key[1] if isinstance(key, tuple) else key
            for key in sh_fits_needed(specs, n_directions)}


def _sh(bake, L: int, cache: dict, smooth: bool = False, normals: dict | None = None):
    """The order-``L`` SH fit of ``bake`` (a PCA base's with ``smooth``); a miss also fits
    the other orders of its kind in ``cache['wanted']`` (keys of :func:`sh_fits_needed`).

    ``normals``: filled as :func:`fit.fit_sh_orders` fills it when this call fits ``L`` as
    its highest order (else left empty)."""
    key = ("smooth", L) if smooth else L
    if key not in cache:
        orders = {L} | {(w[1] if smooth else w) for w in cache.get("wanted", ())
                        if isinstance(w, tuple) == smooth and w not in cache}
        options = {"ridge": pca.BASE_RIDGE, "smooth": True} if smooth else {}
        if normals is not None and L == max(orders):
            options["normals"] = normals
        fits = fit.fit_sh_orders(bake.values, bake.mask, bake.directions, orders, **options)
        cache.update({(("smooth", k) if smooth else k): model for k, model in fits.items()})
    return cache[key]


def _held(bake) -> tuple:
    """(values (V, H, C), mask (V, H), directions (H, 3)) of the bake's held-out part."""
    if bake.heldout is None:
        raise ValueError("the bake has no held-out directions to measure error on; bake again "
                         "with held-out directions")
    h = bake.heldout
    return h.values, h.mask, h.directions


def measure(model, bake) -> dict:
    """Held-out PSNR over faced directions, alpha RMSE, bytes per vertex, 16/8-bit losses.

    An editable-colours model (:class:`element_colours.EditableModel`) is measured in RGBA
    at the colours it was baked with; its bytes are those of its element channels.
    """
    held = _held(bake)
    stored = _stored(model)
    truth = _truth(held, bake)
    pred = _rgba(stored, bake).evaluate_set(held[2])
    row = {"name": stored.name, "bytes_per_vertex": stored.bytes_per_vertex(np.float32),
           "psnr": metrics.psnr(pred, truth, held[1]),
           "alpha_rmse": metrics.alpha_rmse(pred, truth, held[1])}
    del pred
    distributions, vertex_errors = {}, {}
    tables = None                # a clustered PCA's tables, decoded once for every variant
    for bits in (16, 8) + ((models.CODED_BITS,) if stored.codes_per_vertex else ()):
        q = stored.quantized(bits, tables)
        if tables is None and stored.table_fields():
            tables = q
        row[f"bytes_per_vertex_{bits}bit"] = q.bytes_per_vertex()
        if hasattr(q, "bytes_each"):
            distributions[bits] = bytes_distribution(q)
        row[f"psnr_{bits}bit"], vertex_errors[bits] = _errors(q, held, truth, bake)
        del q  # before the next copy: an interpolated model's is gigabytes
    row["trimmed_loss_8bit_db"] = metrics.trimmed_loss_db(vertex_errors[8], vertex_errors[16])
    del vertex_errors
    bits = stored_bits(row)
    row.update(stored_bits=bits, bytes_per_vertex_stored=row[f"bytes_per_vertex_{bits}bit"],
               psnr_stored=row[f"psnr_{bits}bit"], **distributions.get(bits, {}))
    row["coefficients"] = _coefficients(stored)
    row["warnings"] = list(getattr(stored, "warnings", []))
    if bake.ramp is not None:
        row["editable_colours"] = bake.ramp.n_elements
    return row


def _stored(model) -> models.Model:
    """The Model that stores ``model`` (an editable-colours model's element model)."""
    return model.model if isinstance(model, element_colours.EditableModel) else model


def _rgba(model: models.Model, bake) -> models.Model:
    """``model`` in RGBA: an editable bake's element channels mixed at its ramp's colours."""
    return model if bake.ramp is None else model.mix_channels(
        element_colours.mix_matrix(bake.ramp.colours))


def _truth(held: tuple, bake) -> np.ndarray:
    """The held-out RGBA radiance (V, H, 4) of :func:`_held`'s ``held``."""
    return held[0] if bake.ramp is None else element_colours.mix(held[0], bake.ramp.colours)


def _psnr(model: models.Model, held: tuple, truth: np.ndarray, bake) -> float:
    """Held-out PSNR over faced directions of a stored ``model`` (element channels or RGBA)."""
    return metrics.psnr(_rgba(model, bake).evaluate_set(held[2]), truth, held[1])


def _errors(model: models.Model, held: tuple, truth: np.ndarray, bake) -> tuple:
    """(:func:`_psnr`, :func:`metrics.vertex_mse`) of ``model`` from one evaluation."""
    pred = _rgba(model, bake).evaluate_set(held[2])
    return metrics.psnr(pred, truth, held[1]), metrics.vertex_mse(pred, truth, held[1])


#: A mode is stored with 8-bit per-vertex numbers when that costs at most this much held-out
#: PSNR against 16 bits, both over all vertices and without the 1 % of vertices whose own
#: error is largest (:func:`metrics.trimmed_loss_db`), else with 16-bit ones. On the Neghip
#: bake 8 bits cost SH 49-400 and clustered PCA over the ridge base 0.005-0.03 dB for half
#: their per-vertex bytes (SH 400: 3,201 -> 1,601 B), the sparse and interpolated modes
#: 0.07-0.1 dB. The trimmed loss matters where a few vertices have large errors of their own:
#: one bright spot sets the 8-bit steps of every vertex and hides, in the pooled error, what
#: the others lose (tests/test_modes.py). A byte budget instead takes whichever variant of a
#: candidate (its stored bits, 8, or coded weights) is the most accurate within it, on the
#: pooled error alone (:func:`fit_within_bytes`).
MAX_8BIT_LOSS_DB = 0.05


def stored_bits(row: dict) -> int:
    """8 or 16: the bits :func:`save` stores a measured mode's per-vertex numbers in."""
    pooled = row["psnr_16bit"] - row["psnr_8bit"]
    trimmed = row.get("trimmed_loss_8bit_db", 0.0)     # rows measured before it: pooled only
    return 8 if max(pooled, trimmed) <= MAX_8BIT_LOSS_DB else 16


#: Bins of the histogram of bytes per vertex in a measured row of a variable-size mode.
BYTES_HISTOGRAM_BINS = 24


#: What :func:`bytes_distribution` adds to a measured row.
BYTES_DISTRIBUTION_KEYS = ("bytes_per_vertex_percentiles", "bytes_histogram", "bytes_split")


def bytes_distribution(model) -> dict:
    """How the stored bytes of a mode whose size varies per vertex (``model.bytes_each``)
    are spread, as stored (a quantised model at its bits): percentiles, a histogram and the
    mean's split into its parts."""
    each = model.bytes_each()
    counts, edges = np.histogram(each, bins=BYTES_HISTOGRAM_BINS)
    return {"bytes_per_vertex_percentiles": {
                f"p{p}": float(np.percentile(each, p)) for p in (0, 5, 50, 95, 100)},
            "bytes_histogram": {"edges": edges.tolist(), "counts": counts.tolist()},
            "bytes_split": {k: float(v) for k, v in model.bytes_split().items()}}


def _coefficients(model) -> float:
    own = getattr(model, "coefficients", None)
    return own if own is not None else int(getattr(model, model.per_vertex[0])[0].size)


def fit_all(specs, bake, tolerance_db: float = 30.0, progress=None,
            cache: dict | None = None) -> list[tuple]:
    """Fit and measure every spec; returns ``[(model, row), ...]`` in spec order.

    The shared SH fit of every order the specs need is done by (and counted in the
    ``fit_seconds`` of) the first mode that needs one. ``cache``: what :func:`fit_mode` keeps
    across modes, when the caller has begun it.
    """
    specs = parse_modes(specs)
    cache = {} if cache is None else cache
    cache["wanted"] = sh_fits_needed(specs, len(bake.directions))
    out = []
    for i, spec in enumerate(specs):
        started = time.perf_counter()
        model = fit_mode(spec, bake, tolerance_db, cache)
        _release(cache, specs[i + 1:], len(bake.directions))
        if bake.ramp is not None:
            model = element_colours.EditableModel(model, bake.ramp)
        seconds = time.perf_counter() - started
        row = measure(model, bake)
        row.update(spec=spec, fit_seconds=round(seconds, 3))
        out.append((model, row))
        if progress:
            progress(i + 1, len(specs), row)
    return out


def _release(cache: dict, later: list[str], n_directions: int) -> None:
    """Drop from :func:`fit_mode`'s ``cache`` what no spec in ``later`` uses: a sparse
    base's residual (the size of the bake's values), a PCA base's preparation (its k-means
    features and labels, its view of the base's coefficients, which keeps them alive, and its
    completion, whose normal matrices take 2.6 GB at SH 1,600 on Neghip) and the SH fits of
    the orders no later spec needs. Nothing when an ``auto`` or ``sh:auto`` spec
    follows (it may try any order) or an SH-per-channel one (the data set its orders). The
    fitted modes stay (``cache['models']``). ``n_directions``: the bake's (the interpolation
    fill's order follows it)."""
    later_bases = {(split_sparse(s) or (None,))[0] for s in later}
    for base in set(cache.get("residuals", {})) - later_bases:
        del cache["residuals"][base]
    if any(s in ("auto", "sh:auto") or base_spec(s).startswith("shc") for s in later):
        return
    needed = sh_fits_needed(later, n_directions)
    pca_bases = {key[1] for key in needed if isinstance(key, tuple)}
    for key in [k for k in cache if isinstance(k, tuple) and k[0] == "pca"
                and k[1] not in pca_bases]:
        del cache[key]
    for key in [k for k in cache if (isinstance(k, int) or isinstance(k, tuple) and
                                     k[0] == "smooth") and k not in needed]:
        del cache[key]
    cache["wanted"] = set(cache.get("wanted", ())) & needed


#: What ``fit_within_bytes`` chooses from: every SH order up to 30 (961 coefficients) and
#: clustered PCA with these weights over SH 400, 900 and 1,600, of the orders whose
#: coefficients are at most half the directions (a vertex faces about half of them), each
#: with as many clusters as the budget holds (:func:`pca_candidates`).
#: SH 1,600 pays where its tables amortise: with 8-bit tables, on the refined Neghip mesh
#: (70k vertices) ``pca256x32sh1600`` gave 38.45 dB at 1,031 B against 36.42 dB for the best
#: over SH 900 at 1,139 B, on the 16,650-vertex mesh ``pca80x32sh1600`` 34.9 dB at 1,188 B
#: against 35.5; with 5-bit tables there ``pca256x14sh1600`` 37.04 dB at 1,169 B against
#: 35.96 for ``pca256x25sh900``, with 3-bit tables in their principal channels
#: ``pca256x23sh1600`` 37.66 dB at 1,187 B against 35.98 for ``pca256x39sh900``.
BUDGET_SH_ORDERS = tuple(range(1, 31))
BUDGET_PCA_WEIGHTS = (8, 12, 16, 24, 32, 48, 64, 80, 96, 128, 160, 192, 256, 320)
BUDGET_PCA_BASES = (400, 900, 1600)
#: The share of a budget the per-vertex weights of the best clustered PCA take, the rest
#: its clusters' tables. On the 16,650-vertex Neghip mesh with 5-bit tables, at 300 B over
#: SH 900: 48 weights (a share of 0.16) 31.82 dB, 64 (0.21) 31.99, 80 (0.27) 32.05, 96
#: (0.32) 31.98; at 1.2 KB over SH 1,600: 192 (0.16) 36.77, 256 (0.22) 37.04, 320 (0.28)
#: 37.04, 512 (0.43, 4 clusters) 36.45, 800 (0.67, one cluster) 35.26. Each base is tried
#: at the ``BUDGET_PCA_PER_BASE`` weight counts whose shares are nearest it.
PCA_WEIGHT_SHARE = 0.25
BUDGET_PCA_PER_BASE = 2
MIN_BUDGET_CLUSTERS = 2
#: Budgets from which a sparse mode (:func:`sparse_candidates`) is tried, and the share of
#: the budget its base may take (set from ``make bench-sparse``, see FIGURES.md).
SPARSE_MIN_BUDGET = 2000.0
SPARSE_BASE_SHARE = 0.5


def candidate_bits(spec: str) -> int:
    """The bits a budget candidate's per-vertex numbers are expected to be stored in, to
    choose what to fit (:func:`stored_bits` decides from the fit): 8 for SH and SH per
    channel, 16 for the sparse and interpolated modes, as their 8-bit losses on the Neghip
    bake (``MAX_8BIT_LOSS_DB``) had it, and for clustered PCA ``models.CODED_BITS`` (its
    weights entropy coded, which a budget may choose beside 8 and 16 bits:
    :func:`fit_within_bytes`). A candidate kept in more bits may then miss its budget."""
    if spec == "interp" or split_sparse(spec):
        return 16
    return models.CODED_BITS if spec.startswith("pca") else 8


def sparse_candidates(budget: float, n_directions: int, n_vertices: int,
                      channels: int = 4) -> list[str]:
    """The sparse mode of a budget: as base the largest clustered PCA tried at
    ``SPARSE_BASE_SHARE`` of the budget, and as many samples a vertex as the rest holds."""
    def size(spec):
        return bytes_per_vertex(spec, n_directions, n_vertices, channels,
                                bits=candidate_bits(spec))

    bases = [s for s in candidates_within(SPARSE_BASE_SHARE * budget, n_directions,
                                          n_vertices, channels) if s.startswith("pca")]
    if not bases:
        return []
    base = bases[0]                                  # the most bytes: they come sorted
    sample = sparse.sample_bytes(channels)
    fixed = size(f"{base}+r1") - sample              # the base, row pointers, directions
    n = int((budget - fixed) // sample)
    return [f"{base}+r{n}"] if n >= 1 else []


def _most_clusters(budget: float, weights: int, base: int, n_directions: int,
                   n_vertices: int, channels: int) -> int:
    """The most clusters of ``weights`` weights over SH ``base`` within ``budget`` (0 if
    none), each with more vertices than weights."""
    def size(q):
        return bytes_per_vertex(f"pca{weights}x{q}sh{base}", n_directions, n_vertices,
                                channels, bits=candidate_bits("pca"))

    one, two = size(1), size(2)                  # the size is affine in the clusters
    if budget < one:
        return 0
    q = min(int((budget - one) // (two - one)) + 1, (n_vertices - 1) // weights)
    return q if size(q) <= budget else q - 1


def pca_candidates(budget: float, n_directions: int, n_vertices: int,
                   channels: int = 4) -> list[str]:
    """The clustered PCAs a budget tries: over each base of ``BUDGET_PCA_BASES`` the
    directions determine, at the ``BUDGET_PCA_PER_BASE`` weight counts whose share of the
    budget is nearest ``PCA_WEIGHT_SHARE``, with as many clusters as the rest holds (at
    least ``MIN_BUDGET_CLUSTERS``, each with more vertices than weights); bases in order."""
    out = []
    for base in (b for b in BUDGET_PCA_BASES if b <= n_directions // 2):
        fitting = []
        for m in BUDGET_PCA_WEIGHTS:
            q = _most_clusters(budget, m, base, n_directions, n_vertices, channels)
            if q >= MIN_BUDGET_CLUSTERS:
                share = m * candidate_bits("pca") / 8 / budget
                fitting.append((abs(share - PCA_WEIGHT_SHARE), f"pca{m}x{q}sh{base}"))
        out += [spec for _, spec in sorted(fitting)[:BUDGET_PCA_PER_BASE]]
    return out


def candidates_within(budget: float, n_directions: int, n_vertices: int,
                      channels: int = 4, energies=None, every_order: bool = False) -> list[str]:
    """The specs worth fitting for a budget of ``budget`` stored bytes per vertex: the
    largest SH order within it, the largest SH per decorrelated channel (its orders set by
    ``energies``, the bake's principal channel energies; not tried without them), each at
    :func:`candidate_bits` and at 16 bits, the clustered PCAs of :func:`pca_candidates`,
    and the interpolated mode if within it. ``every_order``: every SH and
    SH-per-channel order within it, not only the largest."""
    def size(spec):
        return bytes_per_vertex(spec, n_directions, n_vertices, channels, energies,
                                candidate_bits(spec))

    def fits(spec):
        return size(spec) <= budget

    supported = n_directions // 2
    out = []
    for family in ("sh", "shc") if energies is not None else ("sh",):
        within = [s for s in (f"{family}{(L + 1) ** 2}" for L in reversed(BUDGET_SH_ORDERS))
                  if int(s[len(family):]) <= supported and fits(s)]
        # and the largest within it at 16 bits, should 8 bits cost the largest too much
        # (the SH orders are fitted together: an extra one costs little)
        at_16 = [s for s in within if bytes_per_vertex(s, n_directions, n_vertices, channels,
                                                        energies, 16) <= budget][:1]
        out += list(dict.fromkeys(within[:None if every_order else 1] + at_16))
    out += pca_candidates(budget, n_directions, n_vertices, channels)
    if budget >= SPARSE_MIN_BUDGET:
        out += sparse_candidates(budget, n_directions, n_vertices, channels)
    if fits("interp"):
        out.append("interp")
    return out


#: A budget re-codes the tables of its best clustered PCA candidates (at most
#: ``FILL_CANDIDATES``, within ``FILL_WITHIN_DB`` of its most accurate) in as many more bits
#: a table number as the bytes they leave under the budget pay for (:func:`_filled`):
#: candidates are sized at ``models.SHARED_MEAN_BITS`` and their weights' full bits, so
#: the chosen one leaves some bytes unused. On the Neghip bake at 1.2 KB,
#: ``pca320x20sh1600`` gave 37.96 dB at 1,170.8 B with 3-bit tables, 38.005 dB at 1,196.8 B
#: with 3.09-bit ones (FIGURES.md, 2026-12-19).
FILL_CANDIDATES = 2
FILL_WITHIN_DB = 0.1
#: A fill of fewer more bits a table number than this is not worth its re-coding.
FILL_MIN_BITS = 0.005
#: Tries at a fill's table bits, each less by what the last overran the budget.
FILL_ROUNDS = 3


def budget_candidates(budgets, n_directions: int, n_vertices: int, channels: int = 4,
                      energies=None) -> list[str]:
    """Every spec :func:`fit_within_bytes` fits for ``budgets`` (:func:`candidates_within`
    of each, once), by base order: so :func:`fit_all` releases each base's SH fit and PCA
    preparation once its last candidate is fitted."""
    specs = list(dict.fromkeys(s for b in budgets for s in candidates_within(
        float(b), n_directions, n_vertices, channels, energies)))
    specs.sort(key=lambda s: max(sh_orders_needed([s], n_directions), default=-1))
    return specs


def fit_within_bytes(budgets, bake, progress=None) -> tuple[list[tuple], list[dict]]:
    """For each per-vertex byte budget, the most accurate mode within it.

    Every candidate of every budget (:func:`candidates_within`) is fitted once and measured
    (held-out PSNR over faced directions, in the bits it is stored in: :func:`stored_bits`);
    a budget chooses the best whose measured stored bytes, shared tables amortised, are
    within it. A candidate stored in 16 bits whose 8-bit storage is within a budget its
    16 bits are not is a candidate there in 8 bits (:func:`stored_as`), and a clustered PCA
    among the best may have its tables re-coded in more bits to fill the budget
    (``FILL_CANDIDATES``). A mode that two budgets choose in different storage is kept in
    the smaller, within both.

    Returns
    -------
    fitted : ``[(model, row), ...]`` of the chosen modes (each once, in budget order; the
        row's stored figures those of the storage chosen, with ``table_bits`` the tables'
        bits a number when filled; its ``<bits>bit`` figures are those at
        ``models.SHARED_MEAN_BITS``)
    chosen : one dict per budget: ``budget``, ``spec``, ``stored_bits``,
        ``bytes_per_vertex``, ``psnr_vertex`` (None when nothing fits it) and
        ``candidates`` (spec, stored bits, table bits, bytes, PSNR of each candidate within
        it, in its best storage)
    """
    n_vertices, n_directions = bake.mask.shape
    channels = bake.values.shape[2]     # RGBA, or an editable bake's element channels
    budgets = [float(b) for b in budgets]
    cache: dict = {}
    energies, _ = _principal_channels(bake, cache)
    specs = budget_candidates(budgets, n_directions, n_vertices, channels, energies)
    steps = len(specs) + FILL_CANDIDATES * len(budgets)
    fitted = fit_all(specs, bake, cache=cache, progress=progress and (
        lambda i, n, row: progress(i, steps, row))) if specs else []
    # a variant: (candidate, per-vertex bits, table bits or None) -> (bytes, PSNR, seconds)
    figures = {(i, bits, None): (r[f"bytes_per_vertex_{bits}bit"], r[f"psnr_{bits}bit"], 0.0)
               for i, (_, r) in enumerate(fitted)
               for bits in dict.fromkeys((r["stored_bits"], 8, models.CODED_BITS))
               if f"psnr_{bits}bit" in r}
    held = truth = None
    picks = []
    for budget in budgets:
        best_of = {}                                   # each candidate's best storage within
        for v, (size, psnr, _) in figures.items():
            if size <= budget and (v[0] not in best_of or psnr > figures[best_of[v[0]]][1]):
                best_of[v[0]] = v
        for j, v in enumerate(_fill_contenders(best_of, figures, fitted)):
            if held is None:
                held = _held(bake)
                truth = _truth(held, bake)
            filled = _filled(fitted[v[0]][0], v[1], budget, figures[v][0], held, truth, bake)
            if progress:
                progress(len(specs) + len(picks) * FILL_CANDIDATES + j + 1, steps,
                         {**fitted[v[0]][1], "psnr": filled[2] if filled else None})
            if filled and filled[2] > figures[best_of[v[0]]][1]:
                best_of[v[0]] = (v[0], v[1], filled[0])
                figures[best_of[v[0]]] = filled[1:]
        best = max(best_of.values(), key=lambda v: figures[v][1], default=None)
        picks.append((budget, best, list(best_of.values())))
    smallest: dict = {}                    # each chosen mode's smallest storage chosen
    for _, best, _ in picks:
        if best and (best[0] not in smallest
                     or figures[best][0] < figures[smallest[best[0]]][0]):
            smallest[best[0]] = best
    keep = {i: _stored_variant(*fitted[i], v, figures[v]) for i, v in smallest.items()}
    chosen = []
    for budget, best, within in picks:
        row = best and keep[best[0]][1]
        chosen.append({
            "budget": budget, "spec": row and row["spec"],
            "stored_bits": row and row["stored_bits"],
            "bytes_per_vertex": row and row["bytes_per_vertex_stored"],
            "psnr_vertex": row and row["psnr_stored"],
            "candidates": [{"spec": fitted[v[0]][1]["spec"], "stored_bits": v[1],
                            "table_bits": v[2], "bytes_per_vertex": figures[v][0],
                            "psnr_vertex": figures[v][1]} for v in within]})
    return list(keep.values()), chosen


def _fill_contenders(best_of: dict, figures: dict, fitted: list) -> list[tuple]:
    """The variants at ``models.SHARED_MEAN_BITS`` tables of the candidates of ``best_of``
    (candidate: its best variant within a budget) whose tables the budget re-codes
    (``FILL_CANDIDATES``), best first."""
    best = max((figures[v][1] for v in best_of.values()), default=None)
    tabled = [v for v in best_of.values() if _stored(fitted[v[0]][0]).table_fields()
              and figures[v][1] >= best - FILL_WITHIN_DB]
    tabled.sort(key=lambda v: -figures[v][1])
    return [(i, bits, None) for i, bits, _ in tabled[:FILL_CANDIDATES]]


def _filled(model, bits: int, budget: float, size: float, held: tuple, truth: np.ndarray,
            bake) -> tuple | None:
    """``model`` in ``bits`` with its tables re-coded in as many more bits a number as the
    bytes from ``size`` (its bytes a vertex, tables at ``models.SHARED_MEAN_BITS``) to
    ``budget`` pay for: ``(table_bits, bytes_per_vertex, psnr, seconds)``, or None when that
    is too few (``FILL_MIN_BITS``) or its bytes stay over the budget."""
    started = time.perf_counter()
    stored = _stored(model)
    numbers = sum(getattr(stored, f).size for f in stored.table_fields())
    spare = (budget - size) * stored.n_vertices               # bytes
    for _ in range(FILL_ROUNDS):
        table_bits = min(models.SHARED_MEAN_BITS + 8 * spare / numbers, models.SHARED_MAX_BITS)
        if table_bits - models.SHARED_MEAN_BITS < FILL_MIN_BITS:
            return None
        q = stored.with_table_bits(table_bits).quantized(bits)
        filled_size = q.bytes_per_vertex()
        if filled_size <= budget:
            return (table_bits, filled_size, _psnr(q, held, truth, bake),
                    time.perf_counter() - started)
        spare -= (filled_size - budget) * stored.n_vertices + 8       # (+ a plane's int64)
    return None


def _stored_variant(model, row: dict, variant: tuple, figures: tuple) -> tuple:
    """``(model, row)`` as stored in ``variant`` (:func:`fit_within_bytes`): the model at its
    table bits, the row's stored figures ``figures`` (bytes, PSNR, seconds of the fill)."""
    _, bits, table_bits = variant
    if table_bits is None:
        return model, stored_as(model, row, bits)
    model = model.with_table_bits(table_bits)
    return model, dict(stored_as(model, row, bits), table_bits=round(table_bits, 4),
                       bytes_per_vertex_stored=figures[0], psnr_stored=figures[1],
                       fill_seconds=round(figures[2], 3))


def stored_as(model, row: dict, bits: int) -> dict:
    """A copy of measured ``row`` with its stored figures (``stored_bits``,
    ``bytes_per_vertex_stored``, ``psnr_stored`` and a variable-size mode's bytes
    distribution) those of storage in ``bits`` bits; ``row`` itself if it is stored so."""
    if bits == row["stored_bits"]:
        return row
    out = dict(row, stored_bits=bits, bytes_per_vertex_stored=row[f"bytes_per_vertex_{bits}bit"],
               psnr_stored=row[f"psnr_{bits}bit"])
    stored = _stored(model)
    if hasattr(stored, "bytes_each"):     # (quantising a clustered PCA again costs seconds)
        out.update(bytes_distribution(stored.quantized(bits)))
    return out


#: The first per-vertex byte budget ``auto`` tries; it doubles until a mode meets the
#: tolerance.
AUTO_FIRST_BUDGET = 64.0


def fit_auto(bake, tolerance_db: float, cache: dict | None = None):
    """The mode of any family with the fewest stored bytes per vertex whose held-out PSNR
    (as stored, :func:`measure`) meets ``tolerance_db``.

    The candidates of a byte budget (:func:`candidates_within`, every SH order within it) are
    fitted and measured, from ``AUTO_FIRST_BUDGET`` doubling up to the interpolated mode's
    bytes; the first budget with a mode that meets the tolerance gives the smallest of those.
    If none does, the most accurate one tried, with a warning. The model's ``warnings`` say
    what was chosen and how.
    """
    cache = {} if cache is None else cache
    n_vertices, n_directions = bake.mask.shape
    channels = bake.values.shape[2]
    energies, _ = _principal_channels(bake, cache)
    largest = bytes_per_vertex("interp", n_directions, n_vertices, channels)
    tried: dict[str, tuple] = {}
    budget = AUTO_FIRST_BUDGET
    while True:
        new = [s for s in candidates_within(budget, n_directions, n_vertices, channels,
                                            energies, every_order=True) if s not in tried]
        # every SH order this round needs in one fit, not one fit per candidate
        cache.setdefault("wanted", set()).update(sh_fits_needed(new, n_directions))
        for spec in new:
            model = fit_mode(spec, bake, tolerance_db, cache)
            tried[spec] = (model, measure(model, bake))
        meeting = [(r["bytes_per_vertex_stored"], s) for s, (_, r) in tried.items()
                   if r["psnr_stored"] >= tolerance_db]
        if meeting or budget >= largest:
            break
        budget *= 2
    if meeting:
        spec = min(meeting)[1]
        how = f"the fewest bytes meeting {tolerance_db:g} dB"
    else:
        spec = max(tried, key=lambda s: tried[s][1]["psnr_stored"])
        how = f"none met {tolerance_db:g} dB: the most accurate"
    model, row = tried[spec]
    model.warnings = list(getattr(model, "warnings", [])) + [
        f"auto: {spec} ({row['bytes_per_vertex_stored']:.0f} B/vertex, "
        f"{row['psnr_stored']:.1f} dB), {how} of {len(tried)} modes tried"]
    return model


def save(fit_dir, fitted: list[tuple], inputs_hash: str = "") -> Path:
    """Each model as ``<name>.npz`` (its per-vertex numbers in its row's ``stored_bits``, see
    :func:`stored_bits`: the row's ``bytes_per_vertex_stored`` are the bytes on disk; 16 for a
    row not measured) and a ``summary.json`` of the rows."""
    fit_dir = Path(fit_dir)
    fit_dir.mkdir(parents=True, exist_ok=True)
    for model, row in fitted:
        tmp = fit_dir / f".{file_stem(row['spec'])}.tmp.npz"
        np.savez(tmp, **model.quantized_arrays(row.get("stored_bits", 16)))
        tmp.replace(fit_dir / f"{file_stem(row['spec'])}.npz")
    summary = {"inputs_hash": inputs_hash, "modes": [row for _, row in fitted]}
    (fit_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return fit_dir / "summary.json"


def file_stem(spec: str) -> str:
    return spec.replace(":", "_")


def load(fit_dir, spec: str):
    """The stored model of mode ``spec`` (e.g. ``sh49``, ``pca8x16``)."""
    path = Path(fit_dir) / f"{file_stem(spec)}.npz"
    if not path.exists():
        raise ValueError(f"{path}: no fitted mode {spec}; run ./pvrt fit first")
    with np.load(path) as arrays:
        return load_arrays(dict(arrays))


def load_model(arrays: dict) -> models.Model:
    """Rebuild whichever model :meth:`Model.to_arrays` saved, dispatching on ``kind``."""
    return models.model_class(str(np.asarray(arrays["kind"]))).from_arrays(arrays)


def load_arrays(arrays: dict):
    """The model of saved arrays: an ``EditableModel`` when they hold a ramp, else a Model."""
    model = load_model(arrays)
    ramp = element_colours.ramp_of(arrays)
    return model if ramp is None else element_colours.EditableModel(model, ramp)


def load_summary(fit_dir) -> dict:
    path = Path(fit_dir) / "summary.json"
    if not path.exists():
        raise ValueError(f"{path}: nothing fitted yet; run ./pvrt fit first")
    return json.loads(path.read_text())
