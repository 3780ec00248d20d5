"""Image-quality metrics: the one definition of PSNR and alpha error used everywhere.

All numpy. Arrays are premultiplied RGBA (or RGB) with channels last.

PSNR
    ``20 log10(peak / RMSE)``, RMSE over the R, G, B channels of the selected entries, and
    ``peak`` the 99.9th percentile of the ground truth's R, G, B values over the same entries
    (robust to a few fireflies, unlike the maximum). If that percentile is not positive (an
    all-black test) ``peak`` is 1.0, the nominal white. A perfect prediction gives ``inf``.
Alpha RMSE
    Root mean square error of channel 3 (alpha) over the selected entries.
"""

from __future__ import annotations

import numpy as np

PEAK_PERCENTILE = 99.9


def _selected(pred: np.ndarray, truth: np.ndarray, mask, channels: slice):
    """Selected entries of both arrays, each (n, c) float64."""
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.shape != truth.shape:
        raise ValueError(f"prediction {pred.shape} and truth {truth.shape} differ in shape")
    if mask is None:
        mask = np.ones(truth.shape[:-1], dtype=bool)
    mask = np.broadcast_to(np.asarray(mask, dtype=bool), truth.shape[:-1])
    if not mask.any():
        raise ValueError("the mask selects no entries")
    return (pred[mask][:, channels].astype(np.float64),
            truth[mask][:, channels].astype(np.float64))


def psnr(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio in dB over RGB (definition in the module docstring).

    Parameters
    ----------
    pred, truth : (..., C) float arrays of the same shape, C >= 3 (RGB first)
    mask : (...) bool array_like broadcastable to ``truth.shape[:-1]``, or None for all

    Returns
    -------
    float, dB; ``inf`` when the selected RGB entries agree exactly.
    """
    p, t = _selected(pred, truth, mask, slice(0, 3))
    peak = float(np.percentile(t, PEAK_PERCENTILE))
    if not peak > 0.0:
        peak = 1.0
    rmse = float(np.sqrt(np.mean((p - t) ** 2)))
    return float("inf") if rmse == 0.0 else 20.0 * np.log10(peak / rmse)


def psnr_pooled(preds, truths, masks=None) -> float:
    """:func:`psnr` of several images (or sets) taken as one: the squared errors of every
    selected entry of all of them, over one peak from all their truths. Not the mean of their
    dB, which a single near-perfect view (a view that replays a baked direction) inflates.

    Parameters
    ----------
    preds, truths : sequences of (..., C) arrays, pairwise of one shape
    masks : sequence of bool arrays (or None for all entries of each)
    """
    masks = [None] * len(preds) if masks is None else masks
    pairs = [_selected(p, t, m, slice(0, 4)) for p, t, m in zip(preds, truths, masks)]
    if not pairs:
        raise ValueError("no images to pool")
    return psnr(np.concatenate([p for p, _ in pairs]), np.concatenate([t for _, t in pairs]))


def alpha_rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """RMSE of alpha (channel 3) over the selected entries.

    Parameters
    ----------
    pred, truth : (..., 4) float arrays of the same shape, premultiplied RGBA
    mask : (...) bool array_like broadcastable to ``truth.shape[:-1]``, or None for all

    Returns
    -------
    float
    """
    p, t = _selected(pred, truth, mask, slice(3, 4))
    return float(np.sqrt(np.mean((p - t) ** 2)))


def vertex_mse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mean squared RGB error of each vertex over its selected directions.

    Parameters
    ----------
    pred, truth : (V, H, C) float arrays of the same shape, C >= 3 (RGB first)
    mask : (V, H) bool, the directions that count (a vertex's faced held-out ones)

    Returns
    -------
    (V,) float64; NaN for a vertex with no selected direction
    """
    if np.shape(pred) != np.shape(truth) or np.shape(mask) != np.shape(truth)[:2]:
        raise ValueError(f"prediction {np.shape(pred)}, truth {np.shape(truth)} and mask "
                         f"{np.shape(mask)} do not match")
    mask = np.asarray(mask, dtype=bool)
    sq = np.zeros(mask.shape)
    for c in range(3):          # one channel at a time: no (V, H, 3) float64 temporary
        sq += np.square(np.asarray(pred[..., c], np.float64) - truth[..., c])
    counts = mask.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, (sq * mask).sum(axis=1) / (3 * counts), np.nan)


def trimmed_loss_db(mse: np.ndarray, reference_mse: np.ndarray, trim: float = 0.01) -> float:
    """``10 log10(sum mse / sum reference_mse)`` over the vertices, without the
    ``ceil(trim * V)`` (never all) whose reference error is largest: what the vertices lose
    against the reference, pooled like :func:`psnr`, but not hidden by a few vertices whose
    own errors dominate the pool. Vertices not measured (NaN in either) are left out; 0.0
    when both sums are 0, ``inf`` when only the reference's is.

    Parameters
    ----------
    mse, reference_mse : (V,) float, per-vertex mean squared errors (:func:`vertex_mse`)
    trim : float in [0, 1)
    """
    mse, ref = np.asarray(mse, np.float64), np.asarray(reference_mse, np.float64)
    keep = np.isfinite(mse) & np.isfinite(ref)
    mse, ref = mse[keep], ref[keep]
    if ref.size > 1:
        order = np.argsort(ref, kind="stable")
        kept = order[:ref.size - min(int(np.ceil(trim * ref.size)), ref.size - 1)]
        mse, ref = mse[kept], ref[kept]
    total, reference = float(mse.sum()), float(ref.sum())
    if reference == 0.0:
        return 0.0 if total == 0.0 else float("inf")
    return 10.0 * np.log10(total / reference)
