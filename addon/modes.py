"""Fit every requested mode from a bake, measure it, store it (numpy only).

A mode spec is ``sh<K>`` (K a square: 9, 16, 49, 100, 196, 400, ...), ``sh:auto`` (the fewest
coefficients meeting a held-out tolerance), ``pca<M>`` or ``pca<M>x<Q>`` (clustered PCA with M
weights per vertex and Q clusters), or ``interp`` (the baked samples, interpolated).

Error is measured one way everywhere (``metrics``): held-out directions only, over the
directions each vertex faces (the held-out mask of the bake).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np

from . import fit, metrics, models, sh

DEFAULT_CLUSTERS = 16
_SPEC = re.compile(r"^(sh(\d+)|sh:auto|pca(\d+)(?:x(\d+))?|interp)$")


def parse_modes(text) -> list[str]:
    """``"sh49,sh400,pca49"`` (or a list) -> validated list of specs."""
    specs = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for spec in (s.strip().lower() for s in specs):
        m = _SPEC.match(spec)
        if not m:
            raise ValueError(f"unknown mode {spec!r}: use sh<K>, sh:auto, pca<M>[x<Q>] or interp")
        if m.group(2) and round(np.sqrt(int(m.group(2)))) ** 2 != int(m.group(2)):
            raise ValueError(f"mode {spec}: the number of SH coefficients must be a square")
        out.append(spec)
    return out


def fit_mode(spec: str, bake, tolerance_db: float = 30.0, sh_cache: dict | None = None):
    """Fit one mode from a ``bake_cache.BakeResult``."""
    m = _SPEC.match(spec)
    sh_cache = {} if sh_cache is None else sh_cache
    if m.group(2):
        k = int(m.group(2))
        if k not in sh_cache:
            sh_cache[k] = fit.fit_sh(bake.values, bake.mask, bake.directions, sh.sh_order(k))
        return sh_cache[k]
    if spec == "sh:auto":
        model, _ = fit.auto_order(bake.values, bake.mask, bake.directions, *_held(bake),
                                  tolerance_db)
        return model
    if m.group(3):
        from . import pca

        base_k = (pca.DEFAULT_SH_ORDER + 1) ** 2
        if base_k not in sh_cache:
            sh_cache[base_k] = fit.fit_sh(bake.values, bake.mask, bake.directions,
                                          pca.DEFAULT_SH_ORDER)
        clusters = int(m.group(4) or DEFAULT_CLUSTERS)
        return pca.fit_pca(None, None, None, int(m.group(3)), clusters,
                           sh_model=sh_cache[base_k])
    from . import interp

    return interp.fit_interpolated(bake.values, bake.mask, bake.directions)


def _held(bake) -> tuple:
    """(values (V, H, 4), mask (V, H), directions (H, 3)) of the bake's held-out part."""
    if bake.heldout is None:
        raise ValueError("the bake has no held-out directions to measure error on; bake again "
                         "with held-out directions")
    h = bake.heldout
    return h.values, h.mask, h.directions


def measure(model, bake) -> dict:
    """Held-out PSNR over faced directions, alpha RMSE, bytes per vertex, 16/8-bit losses."""
    held = _held(bake)
    pred = model.evaluate_set(held[2])
    row = {"name": model.name, "bytes_per_vertex": model.bytes_per_vertex(np.float32),
           "psnr": metrics.psnr(pred, held[0], held[1]),
           "alpha_rmse": metrics.alpha_rmse(pred, held[0], held[1])}
    for bits in (16, 8):
        q = model.quantized(bits)
        row[f"bytes_per_vertex_{bits}bit"] = q.bytes_per_vertex()
        row[f"psnr_{bits}bit"] = metrics.psnr(q.evaluate_set(held[2]), held[0], held[1])
    row["coefficients"] = _coefficients(model)
    row["warnings"] = list(getattr(model, "warnings", []))
    return row


def _coefficients(model) -> int:
    arrays = model.to_arrays()
    first = arrays[model.per_vertex[0]]
    return int(first[0].size)


def fit_all(specs, bake, tolerance_db: float = 30.0, progress=None) -> list[tuple]:
    """Fit and measure every spec; returns ``[(model, row), ...]`` in spec order."""
    cache: dict = {}
    out = []
    specs = parse_modes(specs)
    for i, spec in enumerate(specs):
        started = time.perf_counter()
        model = fit_mode(spec, bake, tolerance_db, cache)
        seconds = time.perf_counter() - started
        row = measure(model, bake)
        row.update(spec=spec, fit_seconds=round(seconds, 3))
        out.append((model, row))
        if progress:
            progress(i + 1, len(specs), row)
    return out


def save(fit_dir, fitted: list[tuple], inputs_hash: str = "") -> Path:
    """Each model as ``<name>.npz`` and a ``summary.json`` of the measured rows."""
    fit_dir = Path(fit_dir)
    fit_dir.mkdir(parents=True, exist_ok=True)
    for model, row in fitted:
        tmp = fit_dir / f".{file_stem(row['spec'])}.tmp.npz"
        np.savez(tmp, **model.to_arrays())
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
        return models.load_model(dict(arrays))


def load_summary(fit_dir) -> dict:
    path = Path(fit_dir) / "summary.json"
    if not path.exists():
        raise ValueError(f"{path}: nothing fitted yet; run ./pvrt fit first")
    return json.loads(path.read_text())
