"""The forward model shared by every stage: the blurred partial-volume ball, its width, the
model image, and the Cramer-Rao bound of a centre.

The model of a voxelised image of balls is ``I(x) = b + (a - b) * sum_i P(|x - c_i|; R_i, s)``
with ``P`` a ball of radius ``R`` convolved with an isotropic Gaussian of width ``s``; the
unit voxel box is folded into the Gaussian, ``s^2 = sigma_psf^2 + PV_VARIANCE``
(:func:`model_width`, and back :func:`psf_sigma`). Lengths are voxels, arrays ``(z, y, x)``.
"""

from __future__ import annotations

import math

import numpy as np

from ._kernels import _SQRT2, _SQRT2PI, _TAB_STEP, _model_kernel, _nslab, _table_for

__all__ = ["PV_VARIANCE", "model_width", "psf_sigma", "sphere_profile", "render_model",
           "cramer_rao_rms"]

#: Variance (voxel^2) of the unit voxel box folded into the Gaussian width of the model.
PV_VARIANCE = 1.0 / 12.0


def model_width(blur) -> float:
    """Gaussian width ``s = sqrt(blur^2 + PV_VARIANCE)`` of the model for a PSF sigma ``blur``
    (voxels)."""
    return math.sqrt(float(blur) ** 2 + PV_VARIANCE)


def psf_sigma(s, min_variance: float = 0.0) -> float:
    """PSF sigma (voxels) of a model width ``s``: ``sqrt(max(s^2 - PV_VARIANCE, min_variance))``.

    ``min_variance`` keeps a restart value away from zero (the detector restarts its fits
    from ``min_variance = 0.01``, a blur of at least 0.1 voxel).
    """
    return math.sqrt(max(s**2 - PV_VARIANCE, min_variance))


def sphere_profile(r, radius, s):
    """Analytic profile of a ball of ``radius`` blurred by a Gaussian of width ``s``.

    Parameters
    ----------
    r : array_like
        Distance from the centre, voxels.
    radius, s : float
        Ball radius and Gaussian standard deviation, voxels. For a voxelised image use
        ``s = sqrt(sigma_psf**2 + PV_VARIANCE)``.

    Returns
    -------
    ndarray of float64 in [0, 1]
    """
    r = np.maximum(np.asarray(r, dtype=np.float64), 1e-6)
    from scipy.special import erf

    a = 1.0 / (_SQRT2 * s)
    u = (radius - r) * a
    v = (radius + r) * a
    return 0.5 * (erf(u) + erf(v)) + s / (r * _SQRT2PI) * (np.exp(-v * v) - np.exp(-u * u))


def render_model(shape, centres, radii, s, levels=(0.0, 1.0), psf=None) -> np.ndarray:
    """Evaluate the forward model ``b + (a - b) * sum_i P(|x - c_i|; R_i, s)`` on a grid.

    Parameters
    ----------
    shape : (nz, ny, nx)
    centres : (N, 3) array
        Centres, columns z, y, x, voxels (may lie outside the grid).
    radii : float or (N,) array
        Radii, voxels.
    s : float
        Gaussian width of the model, voxels (``sqrt(sigma_psf^2 + 1/12)`` for a voxelised
        image).
    levels : (b, a)
        Void and grain levels.
    psf : :class:`~xct2kg.detect.psf.PointSpread`, optional
        Anisotropic or learned point spread (``s`` its in-plane width); default the
        isotropic Gaussian.

    Returns
    -------
    (nz, ny, nx) float32
    """
    centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (centres.shape[0],)).copy()
    alive = np.ones(centres.shape[0], np.bool_)
    tab = _table_for(radii, float(s), psf)
    S = _model_kernel(int(shape[0]), int(shape[1]), int(shape[2]), centres, radii, float(s),
                      alive, _nslab(int(shape[0])), tab, 1.0 / _TAB_STEP)
    b, a = levels
    if (b, a) != (0.0, 1.0):
        S *= np.float32(a - b)
        S += np.float32(b)
    return S


def cramer_rao_rms(diameter, blur, snr) -> float:
    """Cramer-Rao bound of the 3-D RMS centre error of one isolated sphere, in units of d.

    Model: :func:`sphere_profile` with ``s = sqrt(blur^2 + 1/12)``, contrast 1, white
    Gaussian noise of standard deviation ``1 / snr`` per voxel (SNR = grain-void contrast over
    noise sigma). The centre decouples from radius, blur and levels by symmetry, so the
    bound is ``sqrt(3) / (snr * sqrt(sum_x (dP/dx)^2))`` per the 3 axes.
    """
    R = 0.5 * float(diameter)
    s = model_width(blur)
    h = int(math.ceil(R + 6 * s)) + 1
    ax = np.arange(-h, h + 1, dtype=np.float64) + 0.3  # off-grid centre (result ~independent)
    z, y, x = np.meshgrid(ax, ax - 0.1, ax + 0.17, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    eps = 1e-4
    dp = (sphere_profile(r + eps, R, s) - sphere_profile(r - eps, R, s)) / (2 * eps)
    fx = float(((dp * x / r) ** 2).sum())
    fy = float(((dp * y / r) ** 2).sum())
    fz = float(((dp * z / r) ** 2).sum())
    var = (1.0 / fx + 1.0 / fy + 1.0 / fz) / snr**2
    return math.sqrt(var) / float(diameter)
