"""The isosurface that bounds what the transfer function makes visible (numpy + scikit-image).

Only what a scene needs: faint specks below a voxel count are dropped, cavities that no ray from
outside can reach are filled before extraction, and a vertex budget is met by extracting from
a resampled volume, which keeps the silhouette. ``refine`` extracts from a finer resampling
(trilinear, as Cycles samples the grid) for meshes whose colours must follow detail smaller
than a voxel: a vertex per 1/refine voxel, about refine**2 as many vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from skimage import measure

from .volume import Volume

#: Bumped when the same settings extract a different mesh (2: small dense components kept).
EXTRACTION = 2


@dataclass
class Surface:
    """A triangle mesh in Blender world coordinates.

    Attributes
    ----------
    vertices : (N, 3) float32
    normals : (N, 3) float32, unit, pointing out of the visible region
    faces : (F, 3) int32
    stats : dict  counts before and after each reduction step
    """

    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    stats: dict = field(default_factory=dict)


#: Most voxels a refined extraction resamples the volume to: about 4 GB in float32 before
#: marching cubes' own arrays (a 512^3 scan at refine 2 is 1.07 G). Checked before anything
#: is allocated, so a large factor is refused in a line instead of exhausting memory.
MAX_REFINED_VOXELS = 2 ** 30


class SurfaceError(ValueError):
    """The requested isosurface is empty or cannot be built."""


def _keep_reachable(mask: np.ndarray, min_voxels: int,
                    core: np.ndarray | None = None) -> tuple[np.ndarray, int, int]:
    """Drop components under ``min_voxels`` that hold no ``core`` voxel, fill enclosed
    cavities. Returns mask, counts."""
    labels, n = ndimage.label(mask)
    sizes = np.bincount(labels.ravel())[1:]
    dense = np.zeros(n + 1, bool)
    if core is not None:
        dense[labels[core & mask]] = True
    keep = np.flatnonzero((sizes >= max(min_voxels, 1)) | dense[1:]) + 1
    kept_label = np.zeros(n + 1, bool)
    kept_label[keep] = True
    kept = kept_label[labels]
    filled = fill_cavities(kept)
    return filled, int(n - len(keep)), int(np.count_nonzero(filled & ~kept))


def fill_cavities(mask: np.ndarray) -> np.ndarray:
    """``mask`` (bool, any shape) with every background region that does not reach the
    array's faces filled: ``ndimage.binary_fill_holes`` with its 6-connectivity, by one
    labelling of the background instead of dilating from the faces until nothing changes
    (on a 512 x 512 x 400 CT, 5.0 s there)."""
    background, n = ndimage.label(~mask)
    reaches_face = np.zeros(n + 1, bool)
    reaches_face[0] = True                       # label 0: the mask's own voxels
    for axis in range(mask.ndim):
        for end in (0, -1):
            reaches_face[np.take(background, end, axis=axis)] = True
    return mask | ~reaches_face[background]


def _march(data, iso, spacing):
    """Marching cubes on ``data`` padded with a border below ``iso`` (closed surfaces)."""
    low = min(float(data.min()), iso) - 1.0
    padded = np.pad(data, 1, constant_values=low)
    verts, faces, normals, _ = measure.marching_cubes(
        padded, level=iso, spacing=tuple(spacing), gradient_direction="descent",
        allow_degenerate=False)
    return verts - np.asarray(spacing), faces, normals


def _vertex_normals(verts, faces):
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def extract_isosurface(volume: Volume, iso: float, *, min_component_voxels: int = 27,
                       keep_level: float | None = None, max_vertices: int | None = None,
                       refine: float = 1.0) -> Surface:
    """Extract the outer isosurface of ``volume`` at ``iso``, in Blender world coordinates.

    Parameters
    ----------
    volume : Volume
    iso : float  level in the volume's units; the visible region is ``data >= iso``
    min_component_voxels : int  components with fewer visible voxels are dropped, unless
        one of their voxels reaches ``keep_level``: small but dense is a feature, not noise
        (Neghip's four densest blobs are 16 voxels each)
    keep_level : float, optional  in the volume's units; None (or a level at or below
        ``iso``) drops by size alone
    max_vertices : int, optional  decimate to at most this many vertices
    refine : float  >= 1; extract on a grid ``refine`` times finer than the volume's
    """
    if not 1.0 <= refine <= 8.0:
        raise SurfaceError(f"refine must be between 1 and 8, got {refine:g}")
    data = volume.data
    refined = data.size * refine ** 3
    if refine > 1.0 and refined > MAX_REFINED_VOXELS:
        most = (MAX_REFINED_VOXELS / data.size) ** (1 / 3)
        raise SurfaceError(f"refine {refine:g} would resample the {data.shape} volume to "
                           f"{refined / 1e9:.1f} G voxels, over {MAX_REFINED_VOXELS / 1e9:.1f} G "
                           f"(several GB): use a refine of at most {np.floor(most * 100) / 100:g}")
    lo, hi = volume.value_range
    if not lo < iso < hi:
        raise SurfaceError(f"iso value {iso:g} lies outside the volume's range ({lo:g}, {hi:g}): "
                           "the isosurface would be empty")
    # A level at or below iso would make every component dense: size alone decides then.
    core = None if keep_level is None or keep_level <= iso else data >= keep_level
    mask, specks, cavity_voxels = _keep_reachable(data >= iso, min_component_voxels, core)
    if not mask.any():
        dense = "" if core is None else f", and none reaching {keep_level:g}"
        raise SurfaceError(f"no component of at least {min_component_voxels} voxels above "
                           f"{iso:g}{dense}")
    # Cavity voxels are raised above iso and speck voxels lowered, so that marching cubes sees
    # only the reachable boundary while edges that cross it keep their true interpolation.
    work = np.where(mask & (data < iso), hi, np.where(~mask & (data >= iso), lo, data))
    (verts, faces, grad_normals), full, estimated = _march_within(
        work, iso, volume.spacing, refine, max_vertices)
    stats = {"vertices_full": full, "vertices_full_estimated": estimated,
             "specks_removed": specks, "cavity_voxels_filled": cavity_voxels}
    world = volume.world_matrix()
    index = verts / volume.spacing
    wverts = index @ world[:3, :3].T + world[:3, 3]
    normals = _vertex_normals(wverts, faces)
    # Orient the winding so that face normals agree with the gradient (outward) normals.
    grad_world = (grad_normals / volume.spacing) @ np.linalg.inv(world[:3, :3])
    if np.sum(normals * grad_world) < 0:
        faces = faces[:, ::-1]
        normals = -normals
    stats["vertices"] = int(len(wverts))
    stats["faces"] = int(len(faces))
    return Surface(wverts.astype(np.float32), normals.astype(np.float32),
                   np.ascontiguousarray(faces, dtype=np.int32), stats)


def extract_visible(volume: Volume, tf, iso: float | None = None, **kwargs) -> Surface:
    """:func:`extract_isosurface` at ``iso`` (default: the transfer function's lowest visible
    value), keeping small components that reach half of ``tf``'s peak opacity."""
    level = tf.lowest_visible_value() if iso is None else float(iso)
    return extract_isosurface(volume, level, keep_level=tf.opaque_value(), **kwargs)


def _march_within(work, iso, spacing, refine, max_vertices):
    """(mesh, vertices before decimation, whether that count is an estimate) of marching cubes
    on ``work`` ``refine`` times finer, decimated to ``max_vertices``. A refined mesh that the
    budget would cut back is never marched in full: its count is estimated from the volume's
    own grid (about ``refine**2`` times as many vertices), and the decimation starts there."""
    if refine == 1.0 or max_vertices is None:
        mesh = _march(work, iso, spacing) if refine == 1.0 else \
            _march_resampled(work, iso, spacing, refine)
        full = len(mesh[0])
    else:
        coarse = len(_march(work, iso, spacing)[0])
        full = coarse * refine ** 2
        if full <= max_vertices:
            mesh = _march_resampled(work, iso, spacing, refine)
            full = len(mesh[0])
        else:
            mesh, refine = None, min(refine, np.sqrt(max_vertices / max(coarse, 1)))
    estimated = mesh is None
    if mesh is None or max_vertices is not None and len(mesh[0]) > max_vertices:
        factor = refine if mesh is None else refine * np.sqrt(max_vertices / len(mesh[0]))
        mesh = _decimate(work, iso, spacing, max_vertices, factor)
    return mesh, int(round(full)), estimated


def _march_resampled(work, iso, spacing, factor):
    """Marching cubes on ``work`` resampled by ``factor`` per axis, in ``work``'s mm."""
    small = ndimage.zoom(work, factor, order=1, grid_mode=True, mode="nearest")
    step = np.asarray(spacing) * np.array(work.shape) / np.array(small.shape)
    verts, faces, grad_normals = _march(small, iso, step)
    # marching cubes ran on the grid of voxel centres of the resampled volume
    return (verts + 0.5 * step) - 0.5 * np.asarray(spacing), faces, grad_normals


def _decimate(work, iso, spacing, max_vertices, factor):
    """Extract from ``work`` resampled by ``factor`` (lowered while the vertex count exceeds
    the budget; vertex counts scale with the square of the linear factor)."""
    for _ in range(12):
        verts, faces, grad_normals = _march_resampled(work, iso, spacing, factor)
        if 0 < len(verts) <= max_vertices:
            return verts, faces, grad_normals
        factor *= 0.97 * np.sqrt(max_vertices / max(len(verts), 1))
    raise SurfaceError(f"could not decimate to {max_vertices} vertices")
