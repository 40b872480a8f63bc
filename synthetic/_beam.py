"""The polychromatic beam of :mod:`synthetic.scanner`: spectrum and attenuation per energy.

Attenuation coefficients in **1/voxel**. :class:`Beam` and :func:`beam_for_transmission`
are re-exported by :mod:`synthetic.scanner`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from xct2kg.errors import InputError

from ._phantom import RenderPlan, _occupancy


@dataclass(frozen=True)
class Beam:
    """A polychromatic beam: spectrum weights and each material's attenuation per energy.

    Attributes
    ----------
    weights : tuple of float
        Relative photon counts of the energies (normalised to sum 1).
    mu_grain, mu_wall : tuple of float
        Linear attenuation coefficients of the bead and the container material at each
        energy, in 1/voxel.
    """

    weights: tuple
    mu_grain: tuple
    mu_wall: tuple

    def __post_init__(self):
        w = np.atleast_1d(np.asarray(self.weights, dtype=np.float64))
        g = np.atleast_1d(np.asarray(self.mu_grain, dtype=np.float64))
        c = np.atleast_1d(np.asarray(self.mu_wall, dtype=np.float64))
        if not (w.ndim == g.ndim == c.ndim == 1 and w.size == g.size == c.size >= 1):
            raise InputError(f"beam: weights, mu_grain and mu_wall need one value per energy "
                             f"(got {w.size}, {g.size}, {c.size})")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
            raise InputError(f"beam: spectrum weights must be >= 0 and not all 0, got {w.tolist()}")
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(c)) and np.all(g >= 0)
                and np.all(c >= 0)):
            raise InputError("beam: attenuation coefficients must be finite and >= 0")
        object.__setattr__(self, "weights", tuple(float(v) for v in w / w.sum()))
        object.__setattr__(self, "mu_grain", tuple(float(v) for v in g))
        object.__setattr__(self, "mu_wall", tuple(float(v) for v in c))
        if not self.mu_grain_eff > 0:
            raise InputError("beam: the grain must attenuate (mu_grain > 0 at some energy)")

    @classmethod
    def monochromatic(cls, mu_grain: float, mu_wall: float = 0.0) -> Beam:
        """One energy (no beam hardening); coefficients in 1/voxel."""
        return cls((1.0,), (mu_grain,), (mu_wall,))

    @classmethod
    def two_energy(cls, mu_grain: float, hardening: float = 2.0, wall_ratio: float = 0.4,
                   wall_hardening: float | None = None, low_weight: float = 0.5) -> Beam:
        """A low and a high energy with material-dependent attenuation.

        Parameters
        ----------
        mu_grain : float
            Effective (spectrum-mean) grain attenuation, 1/voxel: the value a thin sample
            reconstructs to.
        hardening : float
            ``mu_grain(low) / mu_grain(high)`` (>= 1; 1 is a monochromatic beam). Glass
            between 30 and 60 keV: about 3.7.
        wall_ratio : float
            Effective wall attenuation over the grain's (PMMA / glass: about 0.4).
        wall_hardening : float, optional
            ``mu_wall(low) / mu_wall(high)``; default ``sqrt(hardening)`` (a light material
            hardens the beam less: PMMA between 30 and 60 keV about 1.8).
        low_weight : float
            Fraction of the photons at the low energy.
        """
        for name, v in (("hardening", hardening), ("wall hardening", wall_hardening)):
            if v is not None and not (np.isfinite(v) and v >= 1):
                raise InputError(f"{name} must be >= 1, got {v}")
        if not (np.isfinite(mu_grain) and mu_grain > 0):
            raise InputError(f"grain attenuation must be > 0, got {mu_grain}")
        if not (np.isfinite(wall_ratio) and wall_ratio >= 0):
            raise InputError(f"wall attenuation ratio must be >= 0, got {wall_ratio}")
        if not 0 < low_weight < 1:
            raise InputError(f"low-energy weight must be in (0, 1), got {low_weight}")
        hw = math.sqrt(hardening) if wall_hardening is None else float(wall_hardening)
        wl, wh = float(low_weight), 1.0 - float(low_weight)
        g_high = mu_grain / (wl * hardening + wh)
        c_high = wall_ratio * mu_grain / (wl * hw + wh)
        return cls((wl, wh), (hardening * g_high, g_high), (hw * c_high, c_high))

    @property
    def mu_grain_eff(self) -> float:
        """Spectrum-mean grain attenuation (1/voxel): the thin-sample reconstruction."""
        return float(np.dot(self.weights, self.mu_grain))

    @property
    def mu_wall_eff(self) -> float:
        """Spectrum-mean wall attenuation (1/voxel)."""
        return float(np.dot(self.weights, self.mu_wall))

    def scaled(self, factor: float) -> Beam:
        """The same spectrum with every attenuation coefficient times ``factor``."""
        return Beam(self.weights, tuple(factor * v for v in self.mu_grain),
                    tuple(factor * v for v in self.mu_wall))

    def transmission(self, p_grain, p_wall=0.0) -> np.ndarray:
        """Fraction of the beam transmitted along paths of ``p_grain`` voxels of grain and
        ``p_wall`` voxels of wall (the spectrum-weighted sum of the exponentials)."""
        pg = np.asarray(p_grain, dtype=np.float64)
        pw = np.asarray(p_wall, dtype=np.float64)
        out = np.zeros(np.broadcast(pg, pw).shape)
        for s, g, c in zip(self.weights, self.mu_grain, self.mu_wall):
            out += s * np.exp(-(g * pg + c * pw))
        return out

    def to_json(self) -> dict:
        return {"weights": list(self.weights), "mu_grain": list(self.mu_grain),
                "mu_wall": list(self.mu_wall), "mu_grain_eff": self.mu_grain_eff,
                "mu_wall_eff": self.mu_wall_eff, "units": "1/voxel"}


def beam_for_transmission(plan: RenderPlan, transmission: float, hardening: float = 2.0,
                          wall_ratio: float = 0.4, wall_hardening: float | None = None
                          ) -> Beam:
    """A two-energy beam scaled so the sample transmits ``transmission`` of it.

    The scale is set on the slice through the mean height of the beads: its most
    attenuating ray at angle 0 (along y) transmits the fraction ``transmission`` of a
    monochromatic beam at the effective energy (lab scans of glass beads in a plastic tube:
    0.1 - 0.4). See :meth:`Beam.two_energy` for the other parameters.
    """
    if not (np.isfinite(transmission) and 0 < transmission < 1):
        raise InputError(f"transmission must be in (0, 1), got {transmission}")
    nz = plan.shape[0]
    z = int(np.clip(round(float(np.mean(plan.centres_zyx[:, 0]))) if plan.radii.size else nz // 2,
                    0, nz - 1))
    f, w = _occupancy(plan, z, z + 1)
    path = f[0].sum(axis=0, dtype=np.float64)
    if w is not None:
        path = path + wall_ratio * w[0].sum(axis=0, dtype=np.float64)
    longest = float(path.max())
    if not longest > 0:
        raise InputError("the phantom's middle slice is empty: cannot scale the attenuation "
                         "to a transmission")
    return Beam.two_energy(-math.log(transmission) / longest, hardening, wall_ratio,
                           wall_hardening)
