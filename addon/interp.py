"""Interpolated mode (the paper's raw mode): keep every baked sample, interpolate at run time.

All numpy (plus ``scipy.spatial``). The baked directions are triangulated on the sphere (the
convex hull of unit vectors is their spherical Delaunay triangulation). A direction ``d`` is
located in O(1) with a latitude-longitude grid of cells: each cell lists the few triangles
whose circumscribed cap meets the cell's bounding cap, a conservative superset of the
triangles that overlap the cell (it always includes the one containing the cell centre), so
lookup is a handful of 3x3 products and never a search. Inside its triangle ``(a, b, c)`` the
weights are the barycentric coordinates of the central projection of ``d`` onto the plane
``abc`` (``d = w_a a + w_b b + w_c c`` scaled to sum to one): exact at the sample
directions, continuous across edges.

Unbaked entries (``mask`` False) are filled when the model is built with an SH
reconstruction of the same vertex (``fit.fit_sh`` at ``fill_order``, or a given SHModel), so
the stored table is complete.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from . import fit, sh
from .models import Model, SHModel, check_dirs

#: Order of the SH fill of unbaked entries. A held-out direction at the edge of a vertex's
#: baked region lies in a triangle with unbaked corners; on the Neghip bake the held-out PSNR
#: was 40.3 dB filled at order 6 and 41.0 dB at order 19 (the same 41.1 dB either way over
#: the directions with n . d > 0). Order 19 is SH 400's fit, shared with that mode when
#: both are fitted (else an extra order-19 fit: 450 MB of float32 at 70k vertices).
DEFAULT_FILL_ORDER = 19


def default_fill_order(n_directions: int) -> int:
    """The SH order of the fill of a bake of ``n_directions``: ``DEFAULT_FILL_ORDER``, lower
    where that has more coefficients than half the directions (about what a vertex faces):
    an underdetermined fill extrapolates wildly at the edge of the faced directions, which
    the samples there interpolate (on a 200-direction test bake, held out 21.6 dB with the
    fill at order 19, 34.4 dB at this order, 9)."""
    return max(1, min(DEFAULT_FILL_ORDER, math.isqrt(n_directions // 2) - 1))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0))


def _inverse_of_columns(corners: np.ndarray) -> np.ndarray:
    """Inverse of each 3x3 matrix whose columns are ``corners[t]`` (T, 3, 3): its rows are
    the cross products of the other two corners over the determinant (no LAPACK call, which
    under a busy BLAS thread pool took seconds for 8,000 triangles)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    rows = np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=1)
    return rows / (a * rows[:, 0]).sum(-1)[:, None, None]


def _latlong(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


class DirectionGrid:
    """Point location on the spherical Delaunay triangulation of a direction set.

    Parameters
    ----------
    dirs : (D, 3) unit directions surrounding the origin (e.g. a Fibonacci sphere)

    Attributes
    ----------
    triangles : (T, 3) int64, vertex indices of each spherical triangle
    corner_inverse : (T, 3, 3) float64, inverse of each triangle's corner matrix (corners as
        columns): ``corner_inverse[t] @ d`` are the unnormalised weights of ``d``
    candidates : (n_theta * n_phi, n_max) int64, triangles to test per grid cell
    """

    def __init__(self, dirs: np.ndarray):
        self.dirs = np.asarray(dirs, dtype=np.float64)
        hull = ConvexHull(self.dirs)
        if len(np.unique(hull.simplices)) != len(self.dirs) or np.any(hull.equations[:, 3] >= 0):
            raise ValueError("directions must be distinct and surround the origin "
                             "(every one a vertex of their convex hull)")
        self.triangles = hull.simplices.astype(np.int64)
        corners = self.dirs[self.triangles]
        self.corner_inverse = _inverse_of_columns(corners)
        self.n_theta = int(np.ceil(np.sqrt(len(self.triangles))))
        self.n_phi = 2 * self.n_theta
        self.candidates = self._candidates(corners)

    def _candidates(self, corners: np.ndarray) -> np.ndarray:
        """Per cell, triangles whose circumcap meets the cell's bounding cap (padded)."""
        normal = _unit(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
        normal *= np.sign((normal * corners[:, 0]).sum(-1))[:, None]
        radius = _angle(normal, corners[:, 0])
        i, j = np.meshgrid(np.arange(self.n_theta), np.arange(self.n_phi), indexing="ij")
        dt, dp = np.pi / self.n_theta, 2 * np.pi / self.n_phi
        centre = _latlong((i + 0.5) * dt, (j + 0.5) * dp).reshape(-1, 3)
        corner = np.stack([_latlong((i + a) * dt, (j + b) * dp).reshape(-1, 3)
                           for a in (0, 1) for b in (0, 1)])
        cell_radius = _angle(corner, centre[None]).max(axis=0) + 1e-9
        reach = radius.max() + cell_radius.max()
        near = cKDTree(normal).query_ball_point(centre, 2 * np.sin(min(reach, np.pi) / 2))
        lists = [np.array(n)[_angle(normal[n], c) <= radius[n] + r]
                 for n, c, r in zip(near, centre, cell_radius)]
        table = np.empty((len(lists), max(map(len, lists))), dtype=np.int64)
        for row, cand in zip(table, lists):
            row[:] = cand[np.arange(len(row)) % len(cand)]
        return table

    def cell_of(self, d: np.ndarray) -> np.ndarray:
        """Grid cell of each direction, (N,) int64 for ``d`` (N, 3)."""
        theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
        phi = np.arctan2(d[:, 1], d[:, 0]) % (2 * np.pi)
        i = np.minimum((theta * self.n_theta / np.pi).astype(np.int64), self.n_theta - 1)
        j = np.minimum((phi * self.n_phi / (2 * np.pi)).astype(np.int64), self.n_phi - 1)
        return i * self.n_phi + j

    def locate(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Containing triangle and interpolation weights.

        Parameters
        ----------
        d : (N, 3) unit directions

        Returns
        -------
        triangle : (N,) int64 index into ``triangles``
        weights : (N, 3) float64, non-negative, summing to one
        """
        d = np.asarray(d, dtype=np.float64)
        cand = self.candidates[self.cell_of(d)]
        w = np.einsum("nkij,nj->nki", self.corner_inverse[cand], d)
        best = w.min(axis=2).argmax(axis=1)
        w = np.clip(w[np.arange(len(d)), best], 0.0, None)
        return cand[np.arange(len(d)), best], w / w.sum(axis=1, keepdims=True)


#: Direction grids kept by :func:`grid_of` (a model's quantised and colour-mixed copies share
#: their directions, and building a grid of 4,000 takes about a second).
GRID_CACHE_SIZE = 4
_grids: dict[bytes, DirectionGrid] = {}


def grid_of(dirs: np.ndarray) -> DirectionGrid:
    """The :class:`DirectionGrid` of ``dirs``, built once for the same directions (grids are
    never modified after they are built, so the models that share directions share one)."""
    d = np.ascontiguousarray(dirs, dtype=np.float64)
    key = hashlib.blake2b(d.tobytes(), digest_size=16).digest() + repr(d.shape).encode()
    if key not in _grids:
        if len(_grids) >= GRID_CACHE_SIZE:
            del _grids[next(iter(_grids))]
        _grids[key] = DirectionGrid(d)
    return _grids[key]


class InterpModel(Model):
    """Every baked sample, interpolated between the corners of the Delaunay triangle of
    baked directions that contains the view direction.

    Parameters
    ----------
    samples : (V, D, C) float32, radiance at every direction (unbaked entries filled)
    dirs : (D, 3) float, the baked directions
    """

    kind = "interp"
    per_vertex = ("samples",)
    shared = ("dirs",)
    channel_axes = {"samples": 2}

    def __init__(self, samples: np.ndarray, dirs: np.ndarray):
        self.samples = np.ascontiguousarray(samples, dtype=np.float32)
        self.dirs = np.asarray(dirs, dtype=np.float64)
        self.grid = grid_of(self.dirs)

    @property
    def name(self) -> str:
        return "interp"

    def evaluate(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance towards ``dirs`` (3,) or (V, 3); returns (V, C) float32."""
        d = check_dirs(dirs, self.n_vertices)
        tri, w = self.grid.locate(d.reshape(-1, 3))
        ids = self.grid.triangles[tri]
        w = w.astype(np.float32)
        if d.ndim == 1:
            return np.einsum("vjc,j->vc", self.samples[:, ids[0]], w[0])
        rows = np.arange(self.n_vertices)[:, None]
        return np.einsum("vjc,vj->vc", self.samples[rows, ids], w)


def fit_interpolated(values, mask, dirs, fill: SHModel | None = None,
                     fill_order: int | None = None, ridge: float = fit.DEFAULT_RIDGE):
    """Interpolated model of baked radiance, unbaked entries filled by SH.

    Parameters
    ----------
    values, mask, dirs : as :func:`fit.fit_sh`
    fill : optional SHModel of the same vertices used to fill unbaked entries; else one is
        fitted at ``fill_order`` (default :func:`default_fill_order` of the directions) with
        ``ridge`` (only when some entry is unbaked)

    Returns
    -------
    InterpModel
    """
    values = np.asarray(values)
    mask = fit.check_samples(values, mask, dirs)
    samples = values.astype(np.float32)
    if not mask.all():
        if fill is None:
            order = default_fill_order(len(dirs)) if fill_order is None else fill_order
            fill = fit.fit_sh(values, mask, dirs, order, ridge=ridge)
        # Vertices of one normal bin share a mask row: evaluate the fill at their unbaked
        # directions only (a third of the entries on Neghip).
        rows, inverse = fit.mask_groups(mask)
        basis = sh.sh_basis(dirs, fill.order).astype(np.float32)
        coeffs = np.asarray(fill.coeffs, np.float32)
        members = fit.group_members(inverse, len(rows))
        for g in np.flatnonzero(~rows.all(axis=1)):
            unbaked = np.flatnonzero(~rows[g])
            for start in range(0, len(members[g]), fit.CHUNK):
                v = members[g][start:start + fit.CHUNK]
                samples[v[:, None], unbaked] = (coeffs[v] @ basis[unbaked].T).transpose(0, 2, 1)
    return InterpModel(samples, dirs)
