"""Editable transfer-function colours: radiance baked per colour-ramp element (numpy only).

The volume material (``shaders/volume_material.py``) is emission-absorption with emission =
ramp colour x ramp alpha x ``emission_scale`` and absorption density = ramp alpha x
``density_scale``. With the ramp's positions and alphas fixed, its colour is linear in the
element colours, ``c(s) = sum_i C_i h_i(s)`` (any interpolation of the RGB colour mode), and so
is the exit radiance::

    R[v, d] = sum_i C_i R_i[v, d]

where ``R_i`` is the radiance with element ``i`` white and every other black. The alpha does
not depend on the colours. One more identity saves a channel: with every element white the
emission is ``sigma * emission_scale / density_scale`` (``sigma`` the absorption density), so
the radiance is that ratio times the alpha, ``sum_i R_i = (e / s) A``; Cycles' integrator keeps
it exactly (both volume methods, checked to 2e-7). So a ramp of ``E`` elements needs ``E - 1``
baked channels: elements ``0 .. E-2``, three per render (the R, G and B of one pass, see
:func:`pass_colours`), and the last element is ``(e / s) A - sum_{i < E-1} R_i``.

Channel layout of an editable bake and of every model fitted to it: ``(..., E + 1)`` with
``R_0 .. R_{E-1}`` then the alpha ``A``. :func:`mix_matrix` turns element colours into the
``(E + 1, 4)`` matrix that maps those channels to premultiplied RGBA, so every mode (all are
linear in their data) is recoloured by mixing its channel axis (``Model.mix_channels``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

#: Colour channels one render carries (its R, G and B).
PER_PASS = 3


def baked_elements(n_elements: int) -> int:
    """Elements whose radiance is rendered (the last one follows from the alpha)."""
    return max(int(n_elements) - 1, 0)


def n_passes(n_elements: int) -> int:
    """Renders per ray of an editable bake: ``ceil((E - 1) / 3)``, at least one (the alpha)."""
    return max(1, -(-baked_elements(n_elements) // PER_PASS))


def pass_colours(n_elements: int, p: int) -> np.ndarray:
    """(E, 3) element colours of pass ``p``: elements ``3p, 3p+1, 3p+2`` (of the baked ones)
    red, green and blue, every other element black."""
    out = np.zeros((int(n_elements), 3))
    for c in range(PER_PASS):
        i = PER_PASS * p + c
        if i < baked_elements(n_elements):
            out[i, c] = 1.0
    return out


def assemble_channels(passes, n_elements: int, emission_per_density: float) -> np.ndarray:
    """Element channels from the passes' premultiplied RGBA.

    Parameters
    ----------
    passes : list of (n, 4) float32, pass ``p`` rendered with :func:`pass_colours` ``(E, p)``
        (the same rays in the same order, the same seeds)
    n_elements : int, ``E``
    emission_per_density : float, ``emission_scale / density_scale`` of the material

    Returns
    -------
    (n, E + 1) float32: ``R_0 .. R_{E-1}``, then the alpha of pass 0
    """
    e = int(n_elements)
    if len(passes) != n_passes(e):
        raise ValueError(f"{e} elements need {n_passes(e)} passes, got {len(passes)}")
    n = len(passes[0])
    out = np.empty((n, e + 1), np.float32)
    alpha = passes[0][:, 3]
    for i in range(baked_elements(e)):
        out[:, i] = passes[i // PER_PASS][:, i % PER_PASS]
    if e:
        out[:, e - 1] = emission_per_density * alpha - out[:, :e - 1].sum(axis=1)
    out[:, e] = alpha
    return out


def mix_matrix(colours) -> np.ndarray:
    """(E + 1, 4) float32 ``M`` with ``rgba = channels @ M`` for element colours (E, 3)."""
    c = np.asarray(colours, np.float64).reshape(-1, 3)
    m = np.zeros((len(c) + 1, 4), np.float32)
    m[:-1, :3] = c
    m[-1, 3] = 1.0
    return m


def mix(channels: np.ndarray, colours) -> np.ndarray:
    """Premultiplied RGBA (..., 4) of element channels (..., E + 1) for colours (E, 3)."""
    return np.asarray(channels, np.float32) @ mix_matrix(colours)


# ----------------------------------------------------------------------------- the ramp


@dataclass(frozen=True)
class Ramp:
    """What an editable bake depends on in the colour ramp, and the colours it had.

    ``positions``, ``alphas``, ``interpolation``, ``colour_mode`` and the two scales make the
    *layout*: a change there needs a new bake. ``colours`` (E, 3) are free to change.
    """

    positions: tuple
    alphas: tuple
    colours: tuple
    interpolation: str = "LINEAR"
    colour_mode: str = "RGB"
    emission_scale: float = 1.0
    density_scale: float = 1.0

    @property
    def n_elements(self) -> int:
        return len(self.positions)

    @property
    def emission_per_density(self) -> float:
        return float(self.emission_scale) / float(self.density_scale)

    def layout(self) -> tuple:
        """Everything but the colours, rounded as the bake's hash rounds positions."""
        return (tuple(round(float(p), 7) for p in self.positions),
                tuple(round(float(a), 7) for a in self.alphas), self.interpolation,
                self.colour_mode, round(float(self.emission_scale), 7),
                round(float(self.density_scale), 7))

    def layout_changes(self, other: "Ramp") -> list[str]:
        """What differs in the layout of ``other`` (empty: its colours can be mixed)."""
        if self.n_elements != other.n_elements:
            return [f"the ramp has {other.n_elements} elements, the bake {self.n_elements}"]
        names = ("positions", "alphas", "interpolation", "colour mode", "emission scale",
                 "density scale")
        return [f"{name} changed" for name, a, b in zip(names, self.layout(), other.layout())
                if a != b]

    def with_colours(self, colours) -> "Ramp":
        c = np.asarray(colours, np.float64).reshape(self.n_elements, 3)
        return Ramp(self.positions, self.alphas, tuple(map(tuple, c.tolist())),
                    self.interpolation, self.colour_mode, self.emission_scale,
                    self.density_scale)

    def to_json(self) -> str:
        return json.dumps({"positions": list(self.positions), "alphas": list(self.alphas),
                           "colours": [list(c) for c in self.colours],
                           "interpolation": self.interpolation, "colour_mode": self.colour_mode,
                           "emission_scale": self.emission_scale,
                           "density_scale": self.density_scale})

    @classmethod
    def from_json(cls, text) -> "Ramp":
        d = json.loads(str(text))
        return cls(tuple(d["positions"]), tuple(d["alphas"]),
                   tuple(tuple(c) for c in d["colours"]), d["interpolation"],
                   d["colour_mode"], d["emission_scale"], d["density_scale"])


def check_editable(ramp: Ramp) -> None:
    """Raise ValueError when the ramp's colour is not linear in its element colours."""
    if ramp.colour_mode != "RGB":
        raise ValueError(f"editable colours need the colour ramp in RGB colour mode (it is "
                         f"{ramp.colour_mode}: HSV and HSL blend colours non-linearly)")
    if ramp.n_elements < 1:
        raise ValueError("the colour ramp has no elements")
    if not ramp.density_scale > 0:
        raise ValueError("editable colours need a positive density scale")


# ----------------------------------------------------------------------------- models

#: Key of the ramp in a saved editable model's arrays.
RAMP_KEY = "element_ramp"


class EditableModel:
    """A model fitted to element channels (E + 1) and the ramp it was baked with.

    ``mixed(colours)`` is the plain RGBA model for other element colours; ``model.name`` and
    every other property of the wrapped model are the same as for a plain bake.
    """

    def __init__(self, model, ramp: Ramp):
        channels = _channels(model)
        if channels != ramp.n_elements + 1:
            raise ValueError(f"the model has {channels} channels, the ramp {ramp.n_elements} "
                             "elements (needs elements + 1)")
        self.model = model
        self.ramp = ramp

    @property
    def name(self) -> str:
        return self.model.name

    def mixed(self, colours=None):
        """The RGBA model for element colours (E, 3) (default: the baked ramp's)."""
        colours = self.ramp.colours if colours is None else colours
        return self.model.mix_channels(mix_matrix(colours))

    def with_table_bits(self, table_bits: float) -> "EditableModel":
        """The same with the element model's tables in ``table_bits`` (``Model.table_bits``)."""
        return EditableModel(self.model.with_table_bits(table_bits), self.ramp)

    def to_arrays(self) -> dict:
        return {**self.model.to_arrays(), RAMP_KEY: np.array(self.ramp.to_json())}

    def quantized_arrays(self, bits: int = 16) -> dict:
        return {**self.model.quantized_arrays(bits), RAMP_KEY: np.array(self.ramp.to_json())}


def _channels(model) -> int:
    axis_field, axis = next(iter(model.channel_axes.items()))
    return int(getattr(model, axis_field).shape[axis])


def ramp_of(arrays) -> Ramp | None:
    """The ramp saved with a model's arrays (None: a plain RGBA model)."""
    return Ramp.from_json(np.asarray(arrays[RAMP_KEY])) if RAMP_KEY in arrays else None
