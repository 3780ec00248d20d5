"""The in-memory volume and the built-in analytic phantom (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Size in Blender units of the largest extent of an imported volume.
SCENE_SIZE = 2.0


@dataclass
class Volume:
    """A scalar volume in patient millimetres.

    Attributes
    ----------
    data : ndarray, shape (X, Y, Z), float32
        Voxel values, indexed ``[x, y, z]``, C-contiguous.
    spacing : ndarray, shape (3,), float64
        Voxel size in mm along x, y, z.
    affine : ndarray, shape (4, 4), float64
        Maps voxel index ``(i, j, k, 1)`` to LPS millimetres.
    modality : str or None
        ``"CT"``, ``"MR"``, ``"density"`` ... where the file says.
    units : str
        ``"HU"`` for CT in Hounsfield units, else ``"intensity"``.
    """

    data: np.ndarray
    spacing: np.ndarray
    affine: np.ndarray
    modality: str | None = None
    units: str = "intensity"
    source: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.data = np.ascontiguousarray(self.data, dtype=np.float32)
        self.spacing = np.asarray(self.spacing, dtype=np.float64).reshape(3)
        self.affine = np.asarray(self.affine, dtype=np.float64).reshape(4, 4)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)

    @property
    def value_range(self) -> tuple[float, float]:
        return float(self.data.min()), float(self.data.max())

    def corners_mm(self) -> np.ndarray:
        """The 8 corner voxel centres in LPS mm, shape (8, 3)."""
        n = np.array(self.shape, dtype=np.float64) - 1
        idx = np.array([[i, j, k] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])])
        return idx @ self.affine[:3, :3].T + self.affine[:3, 3]

    @property
    def centre_mm(self) -> np.ndarray:
        return self.corners_mm().mean(axis=0)

    @property
    def scene_scale(self) -> float:
        """Blender units per mm so that the largest extent is ``SCENE_SIZE``."""
        extent = np.ptp(self.corners_mm(), axis=0).max()
        return SCENE_SIZE / max(float(extent), 1e-9)

    def world_matrix(self) -> np.ndarray:
        """4x4 map from voxel index to Blender world (scaled LPS, centred at the origin)."""
        s = self.scene_scale
        m = np.eye(4)
        m[:3, :3] = s * self.affine[:3, :3]
        m[:3, 3] = s * (self.affine[:3, 3] - self.centre_mm)
        return m


def axis_affine(spacing, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """An axis-aligned affine: voxel index times spacing plus origin."""
    a = np.eye(4)
    a[:3, :3] = np.diag(np.asarray(spacing, dtype=np.float64))
    a[:3, 3] = origin
    return a


def phantom(n: int = 48, spacing=(1.0, 1.0, 1.0)) -> Volume:
    """An analytic electron-density-like phantom, values in [0, 255].

    Three Gaussian lobes inside a soft shell, so that the isosurface has a few components,
    concave parts and semi-transparent interior structure, like Neghip. Deterministic.
    """
    if n < 8:
        raise ValueError("phantom size must be at least 8")
    t = (np.arange(n, dtype=np.float64) + 0.5) / n * 2 - 1
    x, y, z = np.meshgrid(t, t, t, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    field_ = 0.32 * np.exp(-((r - 0.62) / 0.09) ** 2)  # shell
    for cx, cy, cz, w, a in [(0.3, 0.0, 0.0, 0.22, 1.0), (-0.25, 0.25, 0.1, 0.18, 0.9),
                             (-0.1, -0.3, -0.2, 0.15, 0.8)]:
        field_ += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) / (2 * w * w))
    # fine ripples give view-dependent detail
    field_ *= 1.0 + 0.15 * np.sin(9 * x) * np.sin(7 * y) * np.sin(8 * z)
    data = (255.0 * np.clip(field_, 0, 1)).astype(np.float32)
    return Volume(data, spacing, axis_affine(spacing), modality="density",
                  source=f"phantom:{n}")
