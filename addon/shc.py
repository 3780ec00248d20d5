"""SH per decorrelated channel: each principal colour channel at the SH order its energy earns.

All numpy. A vertex's RGBA radiance is strongly correlated across channels (on the Neghip bake
the first principal channel holds 94% of the second moment, the second 5%, the last two
0.6% and 0.03%), so fitting every channel at the same order spends most coefficients on
channels that carry little. Here the channels are rotated once, for the whole model, onto
the eigenvectors of their second moment over the baked entries, ``R = U P`` (``U`` (V, D, C)
principal channels, ``P`` (C, C) orthonormal rows), and principal channel ``j`` keeps SH
order ``L_j = round(L_1 (e_j / e_1) ** (1/4))``: with a truncation error that falls as
``e_j / L_j**2`` (the +6 dB per doubling of the order measured on the bakes), that split
minimises the total error for the coefficients spent.

The SH fit is linear in the channels, so the principal channels' coefficients are the
plain fit's rotated: no second fit and no rotated copy of the bake (the SH fits are shared
with the other modes).
"""

from __future__ import annotations

import numpy as np

from . import fit, sh
from .models import Model, check_dirs

#: Vertices per block when summing the channels' second moment over the bake.
BLOCK_VERTICES = 2048


def channel_moments(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Second moment ``sum x x^T`` (C, C) float64 of the channels over the baked entries.

    Parameters
    ----------
    values : (V, D, C) float array; mask : (V, D) bool
    """
    c = values.shape[2]
    out = np.zeros((c, c))
    for start in range(0, len(values), BLOCK_VERTICES):
        x = np.asarray(values[start:start + BLOCK_VERTICES][mask[start:start + BLOCK_VERTICES]],
                       np.float64)
        out += x.T @ x
    return out


def principal_channels(moments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Energies (C,) (descending, non-negative) and rows ``P`` (C, C) of the principal
    channels of a second-moment matrix; each row's largest entry is positive (a
    deterministic sign)."""
    ev, vec = np.linalg.eigh(np.asarray(moments, np.float64))
    order = np.argsort(ev)[::-1]
    ev, rows = np.clip(ev[order], 0.0, None), vec[:, order].T
    rows *= np.sign(rows[np.arange(len(rows)), np.abs(rows).argmax(axis=1)])[:, None]
    return ev, rows


def channel_orders(L: int, energies: np.ndarray) -> list[int]:
    """SH order of each principal channel: ``L`` for the first, ``L (e_j / e_1) ** (1/4)``
    rounded for the others (0 for a channel with no energy)."""
    e = np.asarray(energies, np.float64)
    if not e[0] > 0:
        return [L] + [0] * (len(e) - 1)
    return [L] + [int(round(L * (ej / e[0]) ** 0.25)) for ej in e[1:]]


class SHChannelModel(Model):
    """Per-vertex SH of principal channels at their own orders.

    Parameters
    ----------
    coeffs : (V, sum K_j) float32, principal channel ``j``'s ``K_j`` coefficients one after
        the other
    rotation : (C', C) float32, ``R[v, d] = U[v, d] @ rotation`` (C' principal channels)
    ks : (C',) int, ``K_j = (L_j + 1)**2`` of each principal channel
    """

    kind = "shc"
    per_vertex = ("coeffs",)
    shared = ("rotation", "ks")
    channel_axes = {"rotation": 1}

    def __init__(self, coeffs, rotation, ks):
        self.coeffs = np.ascontiguousarray(coeffs, dtype=np.float32)
        self.rotation = np.ascontiguousarray(rotation, dtype=np.float32)
        self.ks = np.asarray(ks, dtype=np.int64)
        if self.coeffs.shape[1] != self.ks.sum() or len(self.ks) != len(self.rotation):
            raise ValueError(f"coefficients {self.coeffs.shape} do not match the orders "
                             f"{self.ks.tolist()} and rotation {self.rotation.shape}")
        self.offsets = np.concatenate([[0], np.cumsum(self.ks)])
        self.order = sh.sh_order(int(self.ks.max()))
        self.warnings: list[str] = []

    @property
    def name(self) -> str:
        return f"shc{int(self.ks[0])}"

    def _blocks(self):
        return [(j, slice(int(a), int(b))) for j, (a, b) in
                enumerate(zip(self.offsets[:-1], self.offsets[1:]))]

    def direction_matrix(self, d: np.ndarray) -> np.ndarray:
        """(sum K_j, C) float32: the coefficients times it are the radiance towards ``d``."""
        y = sh.sh_basis(np.asarray(d, np.float64), self.order).astype(np.float32)
        out = np.zeros((self.coeffs.shape[1], self.rotation.shape[1]), np.float32)
        for j, block in self._blocks():
            out[block] = np.outer(y[:self.ks[j]], self.rotation[j])
        return out

    def evaluate(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance towards ``dirs`` (3,) or (V, 3); returns (V, C) float32."""
        d = check_dirs(dirs, self.n_vertices)
        if d.ndim == 1:
            return self.coeffs @ self.direction_matrix(d)
        basis = sh.sh_basis(d, self.order).astype(np.float32)           # (V, K_max)
        channels = np.stack([np.einsum("vk,vk->v", self.coeffs[:, block],
                                       basis[:, :self.ks[j]])
                             for j, block in self._blocks()], axis=1)
        return channels @ self.rotation

    def evaluate_set(self, dirs: np.ndarray) -> np.ndarray:
        """Radiance of every vertex towards each of ``dirs`` (H, 3); returns (V, H, C)."""
        basis = sh.sh_basis(np.asarray(dirs, np.float64), self.order).astype(np.float32)
        channels = np.stack([self.coeffs[:, block] @ basis[:, :self.ks[j]].T
                             for j, block in self._blocks()], axis=2)   # (V, H, C')
        return channels @ self.rotation


def from_sh_fits(fits: dict, rotation: np.ndarray, orders) -> SHChannelModel:
    """The model from plain SH fits of the bake (``{L: SHModel}``, RGBA or element channels)
    at every order in ``orders``: their coefficients rotated onto the principal channels."""
    rotation = np.asarray(rotation, np.float32)
    blocks = [np.einsum("vck,c->vk", fits[L].coeffs, rotation[j])
              for j, L in enumerate(orders)]
    model = SHChannelModel(np.concatenate(blocks, axis=1), rotation,
                           [(L + 1) ** 2 for L in orders])
    model.warnings = sorted({w for L in set(orders) for w in fits[L].warnings})
    return model


def fit_shc(values, mask, dirs, L: int, ridge: float = fit.DEFAULT_RIDGE) -> SHChannelModel:
    """SH per decorrelated channel with ``(L + 1)**2`` coefficients for the first.

    Parameters
    ----------
    values, mask, dirs, ridge : as :func:`fit.fit_sh`
    L : int, the first principal channel's SH order

    Returns
    -------
    SHChannelModel
    """
    values = np.asarray(values)
    mask = fit.check_samples(values, mask, dirs)
    energies, rotation = principal_channels(channel_moments(values, mask))
    orders = channel_orders(L, energies)
    fits = fit.fit_sh_orders(values, mask, dirs, set(orders), ridge=ridge)
    return from_sh_fits(fits, rotation, orders)
