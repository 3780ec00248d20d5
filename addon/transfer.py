"""Transfer functions: value -> premultiplied emission colour and opacity (numpy only).

A transfer function is a piecewise-linear RGBA ramp over a value domain. CT presets work in
Hounsfield units; the others on intensity normalised to the volume's value range. Emission and
absorption come from the same ramp: emission = rgb * alpha * ``emission_scale``, absorption
density = alpha * ``density_scale`` (per Blender unit).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

HU_RANGE = (-1024.0, 3071.0)


@dataclass(frozen=True)
class TransferFunction:
    """A piecewise-linear RGBA ramp.

    Attributes
    ----------
    name : str
    points : tuple of (position, (r, g, b, a))
        Positions in [0, 1] of ``domain``, increasing.
    domain : (lo, hi)
        The values that positions 0 and 1 stand for, in the volume's units.
    units : "HU" or "normalised"
    density_scale, emission_scale : float
        Absorption per Blender unit at alpha 1, and emission strength.
    """

    name: str
    points: tuple
    domain: tuple = (0.0, 1.0)
    units: str = "normalised"
    density_scale: float = 4.0
    emission_scale: float = 4.0

    def __post_init__(self):
        pos = [p for p, _ in self.points]
        if len(pos) < 2 or any(b < a for a, b in zip(pos, pos[1:])):
            raise ValueError(f"transfer function {self.name}: positions must increase")
        if not all(0.0 <= p <= 1.0 for p in pos):
            raise ValueError(f"transfer function {self.name}: positions must lie in [0, 1]")
        if self.domain[1] <= self.domain[0]:
            raise ValueError(f"transfer function {self.name}: empty domain {self.domain}")

    def normalise(self, values) -> np.ndarray:
        lo, hi = self.domain
        return (np.asarray(values, np.float64) - lo) / (hi - lo)

    def rgba(self, values) -> np.ndarray:
        """Ramp colour and alpha at ``values`` (volume units), shape ``values.shape + (4,)``."""
        t = self.normalise(values)
        pos = np.array([p for p, _ in self.points])
        col = np.array([c for _, c in self.points], dtype=np.float64)
        return np.stack([np.interp(t, pos, col[:, i]) for i in range(4)], axis=-1)

    def lowest_visible_value(self) -> float:
        """The lowest value with non-zero opacity (volume units): the isosurface level."""
        for (p0, c0), (p1, c1) in zip(self.points, self.points[1:]):
            if c0[3] > 0:
                return self.denormalise(p0)
            if c1[3] > 0:
                return self.denormalise(p0)
        raise ValueError(f"transfer function {self.name} is fully transparent")

    def opaque_value(self, fraction: float = 0.5) -> float:
        """The lowest value whose opacity reaches ``fraction`` (in (0, 1]) of the ramp's peak
        opacity."""
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must lie in (0, 1], got {fraction}")
        pos = np.array([p for p, _ in self.points])
        alpha = np.array([c[3] for _, c in self.points])
        goal = fraction * alpha.max()
        i = int(np.argmax(alpha >= goal))
        if i == 0:
            return self.denormalise(pos[0])
        t = np.interp(goal, [alpha[i - 1], alpha[i]], [pos[i - 1], pos[i]])
        return self.denormalise(float(t))

    def denormalise(self, t: float) -> float:
        lo, hi = self.domain
        return float(lo + t * (hi - lo))

    def for_volume(self, value_range) -> "TransferFunction":
        """The same TF with a normalised domain bound to a volume's value range."""
        if self.units == "HU":
            return self
        lo, hi = float(value_range[0]), float(value_range[1])
        return replace(self, domain=(lo, hi if hi > lo else lo + 1.0))


def _hu(name, points, **kw):
    lo, hi = HU_RANGE
    return TransferFunction(name, tuple(((v - lo) / (hi - lo), c) for v, c in points),
                            domain=HU_RANGE, units="HU", **kw)


PRESETS = {
    "ct_bone": _hu("ct_bone", [
        (-1024, (0, 0, 0, 0)), (150, (0.6, 0.3, 0.2, 0.0)), (300, (0.9, 0.75, 0.55, 0.25)),
        (1200, (1.0, 0.95, 0.85, 0.7)), (3071, (1, 1, 1, 0.9))]),
    "ct_soft_tissue": _hu("ct_soft_tissue", [
        (-1024, (0, 0, 0, 0)), (-400, (0.5, 0.2, 0.15, 0.0)), (-100, (0.85, 0.55, 0.45, 0.08)),
        (80, (0.9, 0.35, 0.3, 0.2)), (400, (1.0, 0.9, 0.8, 0.6)), (3071, (1, 1, 1, 0.8))]),
    "mr_default": TransferFunction("mr_default", (
        (0.0, (0, 0, 0, 0)), (0.12, (0.3, 0.3, 0.4, 0.0)), (0.35, (0.7, 0.65, 0.6, 0.12)),
        (0.7, (0.95, 0.85, 0.75, 0.35)), (1.0, (1, 1, 1, 0.6)))),
    "electron_density": TransferFunction("electron_density", (
        (0.0, (0, 0, 0, 0)), (40 / 255, (0.1, 0.2, 0.9, 0.0)), (0.3, (0.1, 0.6, 0.9, 0.15)),
        (0.5, (0.2, 0.9, 0.3, 0.35)), (0.75, (1.0, 0.8, 0.1, 0.6)), (1.0, (1.0, 0.2, 0.1, 0.9)))),
}

DEFAULT_PRESET = {"CT": "ct_bone", "MR": "mr_default"}


def preset_for(volume, name: str | None = None) -> TransferFunction:
    """The named preset (or the modality's default) bound to ``volume``'s value range."""
    if name is None:
        name = DEFAULT_PRESET.get(volume.modality or "", "electron_density")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    tf = PRESETS[name]
    if tf.units == "HU" and volume.units != "HU":
        raise ValueError(f"preset {name} works in Hounsfield units but {volume.source or 'the volume'}"
                         f" is not a CT in HU; use mr_default or electron_density")
    return tf.for_volume(volume.value_range)
