"""View directions: Fibonacci spheres, a held-out set, and which directions a vertex faces.

All numpy. A direction points from the surface towards the viewer (see ARCHITECTURE.md).
"""

from __future__ import annotations

import numpy as np

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))

#: Directions with ``n . d`` above this are baked: slightly negative so that silhouettes and
#: perspective views (which see a vertex from up to a few degrees behind its tangent plane)
#: still have data.
DEFAULT_MARGIN = -0.1


def fibonacci_sphere(n: int, offset: float = 0.5) -> np.ndarray:
    """``n`` nearly uniform unit vectors, shape (n, 3), float64.

    ``offset`` in (0, 1) shifts the spiral; 0.5 is the usual choice.
    """
    if n < 1:
        raise ValueError("need at least one direction")
    i = np.arange(n, dtype=np.float64) + offset
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = GOLDEN_ANGLE * np.arange(n)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def random_rotation(seed: int) -> np.ndarray:
    """A uniformly random 3x3 rotation (QR of a Gaussian matrix), deterministic in ``seed``."""
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def heldout_directions(n: int, seed: int = 1234) -> np.ndarray:
    """A held-out set of ``n`` directions, never used for fitting.

    A randomly rotated Fibonacci sphere: as uniform as the training set and placed at random
    relative to it, so a held-out direction lies anywhere from a fraction of a degree to
    about the training spacing from its nearest training direction (on 4,000 training
    directions: 0.2 to 3.7 degrees, as random directions would), not "between" them. None
    lies on one (:func:`nearest_angles`; tested for the sets the pipeline bakes).
    """
    return fibonacci_sphere(n) @ random_rotation(seed).T


def random_directions(n: int, seed: int) -> np.ndarray:
    """``n`` independent uniformly random unit vectors (n, 3), deterministic in ``seed``:
    the views that image PSNR is measured from."""
    d = np.random.default_rng(seed).normal(size=(int(n), 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def nearest_angles(dirs: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Angle in radians from each of ``dirs`` (N, 3) to its nearest in ``reference`` (M, 3)."""
    cos = np.asarray(dirs, np.float64) @ np.asarray(reference, np.float64).T
    return np.arccos(np.clip(cos.max(axis=1), -1.0, 1.0))


#: Normals are snapped to this many bins before deciding which directions to bake, so that
#: all vertices of a bin share one mask and the fit needs one solve per bin, not per vertex.
NORMAL_BINS = 256


def normal_bins(n: int = NORMAL_BINS) -> tuple[np.ndarray, float]:
    """Bin centres (n, 3) and their covering radius as a chord length.

    Every unit vector lies within the returned chord length of its nearest bin centre
    (measured on a dense random sample, plus 10% slack).
    """
    bins = fibonacci_sphere(n)
    probe = np.random.default_rng(0).normal(size=(20000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    cos = (probe @ bins.T).max(axis=1).clip(-1, 1)
    return bins, 1.1 * float(np.sqrt(2 - 2 * cos.min()))


def faced_mask(normals: np.ndarray, directions: np.ndarray,
               margin: float = DEFAULT_MARGIN, bins: int | None = NORMAL_BINS) -> np.ndarray:
    """Which (vertex, direction) pairs are baked: at least every pair with ``n . d > margin``.

    With ``bins``, each normal is snapped to its nearest bin centre ``b`` and the pair is
    baked when ``b . d > margin - r`` (``r`` the bins' covering chord): since
    ``|n . d - b . d| <= |n - b|``, no pair with ``n . d > margin`` is missed, and vertices
    in one bin share their mask row. ``bins=None`` uses the exact normals.

    Parameters
    ----------
    normals : (V, 3) outward unit normals
    directions : (D, 3) unit directions
    Returns
    -------
    (V, D) bool
    """
    n = np.asarray(normals, np.float64)
    d = np.asarray(directions, np.float64)
    if bins is None:
        return (n @ d.T) > margin
    centres, radius = normal_bins(bins)
    nearest = np.argmax(n @ centres.T, axis=1)
    return ((centres @ d.T) > margin - radius)[nearest]


def nearest_direction_spacing(directions: np.ndarray) -> float:
    """Median angle in radians between a direction and its nearest neighbour."""
    d = np.asarray(directions, np.float64)
    if len(d) > 4096:
        d = d[np.random.default_rng(0).choice(len(d), 4096, replace=False)]
    cos = d @ d.T
    np.fill_diagonal(cos, -1.0)
    return float(np.median(np.arccos(np.clip(cos.max(axis=1), -1, 1))))
