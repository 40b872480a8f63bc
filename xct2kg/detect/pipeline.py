"""detect(): the stages in order, the quality checks, and the :class:`Detection` record.

Stages: :func:`~.levels.normalise` -> (:func:`~.diameter.estimate_diameter`) ->
:func:`~.locate.locate` -> :func:`~.fit.refine` -> a residual pass for missed grains ->
:func:`~.levels.unmodelled_mask` and a masked refit -> per-grain flags. Arrays ``(z, y, x)``,
lengths in voxels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import NoGrainsError
from .diameter import contact_peak, estimate_diameter
from .fit import refine
from .levels import normalise, unmodelled_mask, validate_volume
from .locate import locate, suppress_close
from .model import psf_sigma, render_model

__all__ = ["Detection", "detect", "face_distance", "face_flags", "FLAG_CUT", "FLAG_OUTSIDE",
           "FLAG_POOR_FIT", "FLAG_ADDED", "FLAG_UNMODELLED"]

#: flag bits
FLAG_CUT = 1        # sphere cut by a volume face (centre closer than R to a face)
FLAG_OUTSIDE = 2    # centre outside the volume (kept in the model, not in tables)
FLAG_POOR_FIT = 4   # local residual well above the noise
FLAG_ADDED = 8      # found in the residual pass, not by the first correlation
FLAG_UNMODELLED = 16  # > 2 % of the grain's near voxels masked as an unmodelled phase
                      # (a container wall or floor, or an undetected grain)


def face_distance(centres, shape) -> np.ndarray:
    """Signed distance (voxels) from each centre ``(z, y, x)`` to the nearest face of the
    volume ``[-0.5, n - 0.5]`` per axis; negative outside."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(shape, dtype=np.float64)
    return np.minimum(c + 0.5, n - 0.5 - c).min(axis=1)


def face_flags(centres, radii, shape) -> np.ndarray:
    """:data:`FLAG_CUT` for spheres a face cuts (face distance below the radius) and
    :data:`FLAG_OUTSIDE` for centres outside the volume, as an int64 bit array."""
    dist = face_distance(centres, shape)
    flag = np.zeros(dist.size, np.int64)
    flag[dist < np.asarray(radii)] |= FLAG_CUT
    flag[dist < 0] |= FLAG_OUTSIDE
    return flag


@dataclass(frozen=True, eq=False)
class Detection:
    """Detected grains of one volume (voxel units, centres z, y, x).

    Arrays are read-only.

    Attributes
    ----------
    centres : (N, 3) float64
        Fitted centres z, y, x, voxels. Includes grains whose centre lies outside the volume
        (flag :data:`FLAG_OUTSIDE`), kept because they were part of the model.
    radii : (N,) float64
        Fitted radii, voxels.
    score : (N,) float64
        Normalised correlation score of the grain's peak (an ideal isolated sphere scores 1).
    residual : (N,) float64
        RMS fit residual within ``R + 2`` of the centre over the global noise (1 = noise).
    flag : (N,) int64
        Bit mask of ``FLAG_*``.
    centre_std : (N, 3) float64
        Standard errors of the centres from the fit, voxels.
    diameter, diameter_std : float
        Fitted common diameter (twice the mean radius) and its standard error, voxels.
    blur : float
        Fitted PSF sigma, voxels (model width ``s = sqrt(blur^2 + 1/12)``).
    void_level, grain_level, noise : float
        In the input volume's grey units.
    shape : tuple
        Volume shape (z, y, x).
    info : dict
        Iterations, convergence, thresholds, timings, diameter estimates.
    """

    centres: np.ndarray
    radii: np.ndarray
    score: np.ndarray
    residual: np.ndarray
    flag: np.ndarray
    centre_std: np.ndarray
    diameter: float
    diameter_std: float
    blur: float
    void_level: float
    grain_level: float
    noise: float
    shape: tuple
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in ("centres", "radii", "score", "residual", "flag", "centre_std"):
            np.asarray(getattr(self, name)).setflags(write=False)

    def __len__(self):
        return self.centres.shape[0]

    @property
    def inside(self) -> np.ndarray:
        """Grains whose centre lies inside the volume."""
        return (self.flag & FLAG_OUTSIDE) == 0

    def to_packing(self, *, voxel_size=None, metadata=None):
        """The detected grains with centres inside the volume as a :class:`Packing`.

        Positions are x, y, z in voxels, the domain the volume's box
        ``[-0.5, n - 0.5]`` per axis, extras ``score``, ``flag``, ``residual`` and
        ``centre_error`` (per-coordinate RMS standard error of the centre, voxels: the
        statistics' uncertainty budget uses it); ``metadata["diameter_rel_uncertainty"]``.
        """
        from ..packing import Box, Packing

        m = self.inside
        nz, ny, nx = self.shape
        meta = {"source": {"kind": "xct2kg.detect", **{k: v for k, v in self.info.items()
                                                         if isinstance(v, (int, float, str))}},
                "diameter_rel_uncertainty": float(self.diameter_std / self.diameter)}
        if metadata:
            meta.update(metadata)
        return Packing(positions=self.centres[m][:, ::-1], radii=self.radii[m],
                       domain=Box((-0.5, -0.5, -0.5), (nx - 0.5, ny - 0.5, nz - 0.5)),
                       units="voxel", diameter=self.diameter,
                       extras={"score": self.score[m], "flag": self.flag[m],
                               "residual": self.residual[m],
                               "centre_error": np.sqrt(np.mean(self.centre_std[m] ** 2,
                                                               axis=1))},
                       voxel_size=voxel_size, metadata=meta)



def detect(volume, diameter, *, blur: float | None = None, fit_radius: bool = False,
           levels=None, threshold=None, max_iter: int = 30, tol: float = 5e-3,
           residual_pass: bool = True, mask_unmodelled: bool = True, backend=None,
           psf: str = "gaussian", progress: bool = False) -> Detection:
    """Find grain centres in a tomogram (the whole pipeline).

    Parameters
    ----------
    volume : (nz, ny, nx) array, any integer or float dtype (a numpy memmap is fine)
    diameter : float or "auto"
        Bead diameter, voxels; ``"auto"`` estimates it (:func:`estimate_diameter`) and fits
        it. A given diameter is the starting value; the common radius is always fitted.
    blur : float, optional
        PSF sigma in voxels (starting value; fitted). Default 1.
    fit_radius : bool
        Fit one radius per grain.
    levels : (void, grain), optional
        Known grey levels (skip the histogram).
    threshold : float, optional
        Correlation threshold (default adaptive, see :func:`find_peaks`).
    max_iter, tol :
        See :func:`refine`.
    residual_pass : bool
        Look for missed grains in the residual and refit.
    mask_unmodelled : bool
        Leave out voxels the sphere model cannot explain (a container wall or floor:
        :func:`unmodelled_mask`) and refit; grains next to them are flagged
        :data:`FLAG_UNMODELLED`.
    backend : {None, "auto", "scipy", "pyfftw"}, optional
        FFT backend (:mod:`xct2kg.fft`). ``None``/``"auto"`` has a hidden one-off cost: the
        first call on a machine times both backends (one forward + inverse real FFT of a
        160^3 float32 volume, best of 3, plus pyFFTW planning capped at 2 s per plan) before
        it correlates anything -- about 2 CPU-s, measured 18 s wall on a 2-core machine
        under load 12 -- and caches the choice per host in
        ``<cache>/fft_backend.json``. With pyFFTW every new FFT shape is also planned once
        (up to 2 s per direction; kept as FFTW wisdom). Name a backend, or set
        ``XCT2KG_FFT_BACKEND``, to skip the measurement.
    psf : {"gaussian", "auto", "anisotropic", "learned"}
        Point spread of the model (:func:`~.psf.fit_point_spread`): the isotropic Gaussian;
        ``auto`` measures the z/in-plane width ratio from the grains' edge profiles and
        refits with an anisotropic Gaussian where it differs from 1; ``anisotropic`` always
        does; ``learned`` refits with the tabulated edge profile learned from the data (FBP
        overshoot, filter blur). ``info["psf"]`` describes the result.
    progress : bool
        Print stages to stderr.

    Returns
    -------
    Detection

    Raises
    ------
    InputError
        Not a 3-D numeric volume, constant image, bad diameter, no grains found.
    """
    import sys
    import time

    t_start = time.perf_counter()
    times = {}

    def log(msg):
        if progress:
            print(f"detect: {msg} ({time.perf_counter() - t_start:.1f} s)", file=sys.stderr)

    validate_volume(volume, diameter)
    blur0 = 1.0 if blur is None else float(blur)
    t0 = time.perf_counter()
    norm, void, grain = normalise(volume, levels=levels)
    times["normalise"] = time.perf_counter() - t0
    info = {}
    if diameter == "auto":
        t0 = time.perf_counter()
        d0 = estimate_diameter(norm)
        info["diameter_initial"] = d0
        times["estimate_diameter"] = time.perf_counter() - t0
        log(f"initial diameter estimate {d0:.2f} voxels")
        validate_volume(volume, d0)
    else:
        d0 = float(diameter)
    R0 = 0.5 * d0
    t0 = time.perf_counter()
    cen, sc, thr = locate(norm, d0, blur=blur0, threshold=threshold, backend=backend)
    times["correlate_peaks"] = time.perf_counter() - t0
    info["threshold"] = thr
    log(f"{len(cen)} correlation peaks above {thr:.3f}")
    if len(cen) == 0:
        raise NoGrainsError("no grains found (no correlation peak above the threshold); "
                         "check the diameter")
    added = np.zeros(len(cen), bool)
    t0 = time.perf_counter()
    # coarse fit, then look for missed grains in the residual, then the full fit
    fit = refine(norm, cen, R0, blur=blur0, fit_radius=fit_radius, max_iter=max_iter,
                 tol=max(tol, 0.2) if residual_pass else tol, final=not residual_pass)
    log(f"fit: {fit.n_iter} iterations")
    if not fit.alive.any():
        raise NoGrainsError("no grains found (no correlation peak survived the fit); "
                         "check the diameter")
    if residual_pass:
        rmed = float(np.median(fit.radii[fit.alive]))
        # duplicates: of two live centres closer than a radius, the weaker peak goes
        keep = fit.alive.copy()
        live = np.flatnonzero(keep)
        keep[live] = suppress_close(fit.centres[live], rmed,
                                    order=np.argsort(-sc[live], kind="stable"))
        model = render_model(norm.shape, fit.centres[keep], fit.radii[keep], fit.s,
                             levels=(fit.void, fit.grain))
        np.subtract(norm, model, out=model)
        model *= np.float32(1.0 / (fit.grain - fit.void))
        new, nsc, _ = locate(model, 2 * rmed, blur=psf_sigma(fit.s, 0.01),
                             threshold=max(thr, 0.5), mean=0.0, backend=backend)
        del model
        if len(new) and keep.any():
            from scipy.spatial import cKDTree

            dist, _ = cKDTree(fit.centres[keep]).query(new)
            new, nsc = new[dist > 0.6 * d0], nsc[dist > 0.6 * d0]
        log(f"residual pass: +{len(new)} grains, -{int((~keep).sum())} duplicates/lost")
        cen = np.vstack([fit.centres[keep], new])
        sc = np.r_[sc[keep], nsc]
        added = np.r_[np.zeros(int(keep.sum()), bool), np.ones(len(new), bool)]
        rad0 = np.r_[fit.radii[keep], np.full(len(new), rmed)] if fit_radius else rmed
        fit = refine(norm, cen, rad0, blur=psf_sigma(fit.s, 0.01),
                     fit_radius=fit_radius, max_iter=max_iter, tol=tol,
                     levels=(fit.void, fit.grain), levels_first=False)
        log(f"refit: {fit.n_iter} iterations, converged={fit.converged}")
    # an unmodelled phase (container wall, floor): mask it out and refit
    bad = unmodelled_mask(norm, fit) if mask_unmodelled else None
    if bad is not None and bad.any():
        info["masked_fraction"] = float(bad.mean())
        log(f"masking {100 * info['masked_fraction']:.2f} % unmodelled voxels, refit")
        keep = fit.alive
        cen, sc, added = fit.centres[keep], sc[keep], added[keep]
        rad0 = fit.radii[keep] if fit_radius else float(np.median(fit.radii[keep]))
        fit = refine(norm, cen, rad0, blur=psf_sigma(fit.s, 0.01), fit_radius=fit_radius,
                     max_iter=max_iter, tol=tol, levels=(fit.void, fit.grain),
                     levels_first=False, exclude=bad)
        log(f"masked refit: {fit.n_iter} iterations, converged={fit.converged}")
    if psf != "gaussian" and not fit_radius:
        from .psf import fit_point_spread

        excl = bad

        def _refit(f, p):
            # every grain of the fit, in order (a dropped one drops again): the per-grain
            # arrays stay aligned
            return refine(norm, f.centres, float(np.median(f.radii[f.alive])),
                          blur=psf_sigma(f.s, 0.01), max_iter=max_iter, tol=tol,
                          levels=(f.void, f.grain), levels_first=False, exclude=excl, psf=p)

        fit, _, pinfo = fit_point_spread(norm, fit, _refit, kind=psf, exclude=excl, log=log)
        info.update(pinfo)
        del excl, _refit
    del bad
    times["refine"] = time.perf_counter() - t0
    alive = fit.alive
    if not alive.any():
        raise NoGrainsError("no grains found (no correlation peak survived the fit)")
    c = fit.centres[alive]
    r = fit.radii[alive]
    added = added[alive]
    sc = sc[alive]
    flag = face_flags(c, r, norm.shape)
    resid = fit.residual[alive]
    med = float(np.median(resid))
    flag[resid > max(1.25, 1.25 * med)] |= FLAG_POOR_FIT
    flag[added] |= FLAG_ADDED
    flag[fit.masked[alive] > 0.02] |= FLAG_UNMODELLED
    scale = grain - void
    blur_fit = fit.blur
    if fit_radius:
        # per-grain radii: the diameter from the grains not cut by a face
        whole = r[(flag & FLAG_CUT) == 0]
        whole = whole if whole.size >= 2 else r
        diameter = 2.0 * float(np.median(whole))
        diameter_std = 2.0 * 1.2533 * float(np.std(whole)) / math.sqrt(whole.size)
    else:
        diameter = 2.0 * float(np.mean(r))
        diameter_std = 2.0 * fit.radius_std
    info["diameter_gr"] = contact_peak(c, diameter)
    info.update({
        "n_iter": fit.n_iter, "converged": fit.converged, "n_found": int(len(c)),
        "n_inside": int((flag & FLAG_OUTSIDE == 0).sum()), "n_added": int(added.sum()),
        "model_width": fit.s, "blur_std": fit.s_std * fit.s / max(blur_fit, 1e-9),
        "seconds": time.perf_counter() - t_start,
        **{f"seconds_{k}": v for k, v in times.items()},
    })
    return Detection(
        centres=c, radii=r, score=sc, residual=resid, flag=flag,
        centre_std=fit.centre_std[alive], diameter=diameter, diameter_std=diameter_std,
        blur=blur_fit, void_level=void + fit.void * scale, grain_level=void + fit.grain * scale,
        noise=fit.noise * scale, shape=tuple(int(v) for v in norm.shape), info=info)
