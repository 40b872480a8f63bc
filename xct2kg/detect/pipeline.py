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

from ..errors import InputError, NoGrainsError
from .diameter import autocorrelation_diameter, contact_peak, estimate_diameter
from .fit import refine
from .levels import (apply_level_field, field_of_view, level_field, normalise, unmodelled_mask,
                     validate_volume)
from .locate import locate, suppress_close
from .model import psf_sigma, render_model
from .noise import centre_std_inflation, neighbour_coupling
from .radii import GLOBAL_MARGIN_S, MIN_INTERIOR_FRACTION, per_grain_radii

__all__ = ["Detection", "detect", "face_distance", "face_flags", "FLAG_CUT", "FLAG_OUTSIDE",
           "FLAG_POOR_FIT", "FLAG_ADDED", "FLAG_UNMODELLED"]

#: beam-hardening passes on the CT path (``beam_hardening`` auto or on, when applied): the
#: first fits the correction on the model of the fit to the uncorrected volume, whose radii
#: the hardening biases (the cupping darkens the grains' insides: -3 % on the noise-free
#: small_d12 rescan, tube drawn at the glued beads' backs), and a basis of too-small grains
#: under-corrects; each later pass builds the paths from the fit to the corrected volume
#: (:func:`~.beamhardening.recorrect_beam_hardening`) and fits again. Measured (d = 12,
#: ``psf="anisotropic"``, centre RMS of the interior non-wall beads and diameter error),
#: passes 1 / 2 / 3: noise-free small_d12 rescan 0.00125 d +0.44 % / 0.00109 d -0.17 % /
#: 0.00099 d -0.03 % (the true spheres' paths in one pass: 0.00118 d, -0.04 %); pour at flux
#: 1e4 0.00162 d (1 pass) / 0.00152 d (3). Cost, quiet-timed, 1 -> 3 passes: 29 -> 41 CPU-s
#: there, 200 -> 343 CPU-s on the pour (16.8 Mvoxel)
BEAM_HARDENING_PASSES = 3
#: a point-spread refit (``psf`` not ``"gaussian"``) that moves the diameter by more than
#: this fraction from the Gaussian fit's is not trusted: the Gaussian fit is kept and the
#: fallback is reported. Measured: ``psf="learned"`` on an anisotropic CT rescan (small_d12,
#: ramp FBP, extra point spread 2.0 / 0.8 / 0.8 voxels) gave 13.96 for a true 12 (+16 %);
#: with it, the Gaussian fit's 12.04 (+0.32 %). It leaves the anisotropic refits of the
#: rescans of issue 12 and of the tests alone (the same digits)
PSF_MAX_DIAMETER_CHANGE = 0.05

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
    radius_std: np.ndarray | None = None  # per-grain radius std (fit_radius; .radii)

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
                                                               axis=1)),
                               **({} if self.radius_std is None else
                                  {"radius_error": self.radius_std[m]})},
                       voxel_size=voxel_size, metadata=meta)



def _fov_distance(outside, centres, bound=np.inf):
    """Signed distance (voxels) from each centre to the edge of the field of view: positive
    inside it, negative outside; inf when there is no region outside. Distances beyond
    ``bound`` come back as +-inf (a bounded nearest-edge query: the unbounded one of centres
    far from the edge costs ~100x more)."""
    from scipy.ndimage import binary_erosion
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if outside is None or not outside.any() or not len(c):
        return np.full(len(c), np.inf)
    if np.isfinite(bound):  # a scan of each centre's ball (parallel), no edge list or tree
        from ._kernels import _edge_distance

        d = _edge_distance(np.ascontiguousarray(outside, dtype=bool), c, float(bound))
    else:
        edge = np.argwhere(outside & ~binary_erosion(outside, border_value=1))
        d, _ = cKDTree(edge).query(c, distance_upper_bound=bound)
    idx = np.clip(np.rint(c).astype(np.int64), 0, np.array(outside.shape) - 1)
    idx_in = np.all((c >= -0.5) & (c <= np.array(outside.shape) - 0.5), axis=1)
    neg = np.zeros(len(c), bool)
    neg[idx_in] = outside[tuple(idx[idx_in].T)]
    d[neg] *= -1.0
    return d


def _fit_holds(fit) -> bool:
    return bool(fit.converged and not fit.diverged and fit.alive.any())


def _why(fit) -> str:
    if fit.diverged:
        return fit.diverged
    if not fit.alive.any():
        return "no grain survived the fit"
    return (f"not converged after {fit.n_iter} iterations "
            f"({fit.n_moving} grains still moving)")


def _interior(shape, outside, R, s, info):
    """The voxels the final fits take their global parameters from: at least ``R +
    GLOBAL_MARGIN_S * s`` from the faces and the field of view's edge (as for the per-grain
    radii, :data:`~.radii.GLOBAL_MARGIN_S`; :func:`~.fit.globals_region`), or None where
    that holds under MIN_INTERIOR_FRACTION of the fitted voxels (then all of them); says
    which in ``info["globals_region"]``."""
    from .fit import globals_region

    reg = globals_region(shape, outside, R + GLOBAL_MARGIN_S * s)
    n_fit = reg.size if outside is None else reg.size - int(np.count_nonzero(outside))
    frac = float(np.count_nonzero(reg)) / max(n_fit, 1)
    info["globals_region"] = {"margin": R + GLOBAL_MARGIN_S * s, "fraction": frac}
    if frac < MIN_INTERIOR_FRACTION:
        info["globals_region"]["used"] = False
        return None
    info["globals_region"]["used"] = True
    return reg


def _refine_with_fallbacks(norm, cen, rad0, *, blur, fit_radius, max_iter, tol, levels,
                           exclude, radius_bounds, blur_bounds, fallbacks, log,
                           levels_first=False, globals_region=None):
    """The final fit, then on failure the fallback ladder: freeze the blur, then freeze the
    radius too; each rung restarts from the initial values. Returns the first fit that
    holds, or raises :class:`InputError` naming what failed."""
    rungs = [("full", {}), ("freeze blur", {"fit_blur": False}),
             ("freeze radius and blur", {"fit_global": False})]
    if fit_radius:
        rungs = rungs[:2]
    tried = []
    for name, kw in rungs:
        fit = refine(norm, cen, rad0, blur=blur, fit_radius=fit_radius, max_iter=max_iter,
                     tol=tol, levels=levels, levels_first=levels_first, exclude=exclude,
                     radius_bounds=radius_bounds, blur_bounds=blur_bounds,
                     max_moving=0.01, globals_region=globals_region, **kw)
        if not fit.converged and not fit.diverged and fit.alive.any():
            # still moving, not diverging: continue from where it stopped
            fit = refine(norm, fit.centres, fit.radii if fit_radius else float(fit.radii[0]),
                         blur=psf_sigma(fit.s, 0.01), fit_radius=fit_radius,
                         max_iter=max_iter, tol=tol, levels=(fit.void, fit.grain),
                         levels_first=False, exclude=exclude, radius_bounds=radius_bounds,
                         blur_bounds=blur_bounds, max_moving=0.01,
                         globals_region=globals_region, **kw)
            if _fit_holds(fit):
                fallbacks.append(f"{name}: {max_iter} more iterations")
        if _fit_holds(fit):
            if name != "full":
                fallbacks.append(name)
            log(f"fit ({name}): {fit.n_iter} iterations, converged")
            return fit
        tried.append(f"{name}: {_why(fit)}")
        log(f"fit ({name}) failed: {_why(fit)}")
    raise InputError("the grain fit failed (" + "; ".join(tried) + "); try --blur, a "
                     "given --diameter, or --crop to the sample")


def detect(volume, diameter, *, blur: float | None = None, fit_radius: bool = False,
           levels=None, threshold=None, max_iter: int = 40, tol: float = 5e-3,
           residual_pass: bool = True, mask_unmodelled: bool = True,
           field_of_view_mask: bool = True, level_drift: bool = True,
           drift_min: float = 0.015, backend=None, psf: str = "gaussian",
           correlated_noise: bool = True, beam_hardening: str = "off",
           fbp_filter: str = "ramp", rings: str = "auto",
           progress: bool = False) -> Detection:
    """Find grain centres in a tomogram (the whole pipeline).

    Parameters
    ----------
    volume : (nz, ny, nx) array, any integer or float dtype (a numpy memmap is fine)
    diameter : float or "auto"
        Bead diameter, voxels; ``"auto"`` estimates it from the image autocorrelation
        (:func:`~xct2kg.detect.diameter.autocorrelation_diameter`; the distance transform,
        :func:`estimate_diameter`, where that finds no peak) and fits it, and refuses
        (:class:`InputError`) when the estimate, the fit and the contact peak of g(r)
        disagree. A given diameter is the starting value; the common radius
        is always fitted, within 0.7-1.4 times the start (0.6-1.6 for ``"auto"``).
    blur : float, optional
        PSF sigma in voxels (starting value; fitted within 0-6 voxels). Default 1.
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
    field_of_view_mask : bool
        Find the constant region outside the reconstruction circle
        (:func:`~xct2kg.detect.levels.field_of_view`) and leave it out of the histogram,
        the correlation (filled with the mean grey) and the fit; grains whose centre lies
        in it are flagged :data:`FLAG_OUTSIDE`, grains it cuts :data:`FLAG_CUT`.
    level_drift : bool
        Model slowly varying grey levels (cupping, drifts): after the first fits, grain
        and void levels are regressed on the model in blocks of about two diameters
        (:func:`~xct2kg.detect.levels.level_field`), the volume is flattened by them and
        refitted, when the grain levels of the blocks clear of the faces spread by more
        than ``drift_min`` of the contrast.
    drift_min : float
        See ``level_drift``.
    backend : {None, "auto", "scipy", "pyfftw"}, optional
        FFT backend (:mod:`xct2kg.fft`). ``None``/``"auto"`` has a hidden one-off cost: the
        first call on a machine times both backends (one forward + inverse real FFT of a
        160^3 float32 volume, best of 3) before
        it correlates anything -- about 2 CPU-s, measured 18 s wall on a 2-core machine
        under load 12 -- and caches the choice per host in
        ``<cache>/fft_backend.json``. Name a backend, or set
        ``XCT2KG_FFT_BACKEND``, to skip the measurement.
    psf : {"gaussian", "auto", "anisotropic", "learned"}
        Point spread of the model (:func:`~.psf.fit_point_spread`): the isotropic Gaussian;
        ``auto`` measures the z/in-plane width ratio from the grains' edge profiles and
        refits with an anisotropic Gaussian where it differs from 1; ``anisotropic`` always
        does; ``learned`` refits with the tabulated edge profile learned from the data (FBP
        overshoot, filter blur). ``info["psf"]`` describes the result.
    beam_hardening : {"off", "auto", "on"}
        Correct beam-hardening streaks and cupping of a CT scan from the fitted model
        (:mod:`~.beamhardening`: the basis images ``FBP(P^2)``, ``FBP(P^3)`` of the grains'
        path lengths, fitted to the residual, subtracted, refitted). ``auto`` applies it
        when a coefficient is significant (4 jackknife standard errors) and the streaks
        reach 1.5 % of the contrast; ``on`` always. Assumes slice-wise FBP of parallel (or
        rebinned fan) rays about the centre of the field of view. ``info["beam_hardening"]``
        holds the coefficients and ``diameter_shift`` (the diameter fitted on the corrected
        volume minus that on the uncorrected one, from the same start: a model systematic,
        included in ``diameter_std``). Applied, it runs :data:`BEAM_HARDENING_PASSES`
        times, each from the fit to the volume the pass before corrected. About triples
        the cost on a CT scan (per pass one projection and up to nine FBPs per slice, one
        more fit).
    fbp_filter : {"ramp", "shepp-logan", "hann"}
        The filter the scan was reconstructed with (for ``beam_hardening``).
    rings : {"auto", "on", "off"}
        Take ring artefacts out (:mod:`~.rings`): after the first final fit, the half-ring
        pattern of each slice is measured as the (shrunk) mean of the residual in thin
        annuli about the centre of the field of view, subtracted, and the fit repeated
        (with the beam-hardening passes where those run, measured again on each).
        ``auto`` does so on scans with a field of view when the pattern takes at least
        :data:`~.rings.MIN_RING_GAIN` of the residual's variance; ``on`` always (about
        the slice's centre without a field of view). ``info["rings"]`` says what it found.
    correlated_noise : bool
        Scale the white-noise centre errors by the effect of the residual's measured
        autocorrelation (:func:`~.noise.centre_std_inflation`; FBP noise and scanner
        artefacts are correlated); False quotes the white-noise errors.
    progress : bool
        Print stages to stderr.

    Returns
    -------
    Detection
        ``info["quality"]`` holds: ``converged``, ``iterations`` (of the final fit),
        ``fallbacks`` (rungs of the fallback ladder used), ``poor_fit_fraction``,
        ``residual_over_noise`` (RMS fit residual over the RMS residual in grain cores,
        where the model is flat: 1 = no model error), ``n_moving``,
        ``diameter_std_model`` (white noise), ``diameter_std_grains`` (from the scatter of
        the grains' own radius estimates), ``diameter_std_jackknife`` (spatial blocks; the
        quoted ``diameter_std`` is the largest of the three, and of
        ``diameter_std_beam_hardening`` where that correction was applied),
        ``outside_fov_fraction``, ``level_spread``, ``centre_std`` (the per-axis factors
        applied to the white-noise centre errors, with ``correlated_noise``).

    Raises
    ------
    InputError
        Not a 3-D numeric volume, non-finite or constant image, bad diameter, no grains
        found, a fit that diverges or does not converge through the fallbacks, or (with
        ``"auto"``) diameter estimates that disagree.
    """
    import sys
    import time

    t_start = time.perf_counter()
    times = {}

    def log(msg):
        if progress:
            print(f"detect: {msg} ({time.perf_counter() - t_start:.1f} s)", file=sys.stderr)

    validate_volume(volume, diameter)
    if beam_hardening not in ("off", "auto", "on"):
        raise InputError(f"beam hardening must be off, auto or on, got {beam_hardening!r}")
    if rings not in ("off", "auto", "on"):
        raise InputError(f"rings must be off, auto or on, got {rings!r}")
    from .beamhardening import FILTERS
    if fbp_filter not in FILTERS:
        raise InputError(f"FBP filter must be one of {sorted(FILTERS)}, got {fbp_filter!r}")
    per_grain, fit_radius = fit_radius, False  # per-grain radii after the common fit (.radii)
    auto = isinstance(diameter, str) and diameter == "auto"
    blur0 = 1.0 if blur is None else float(blur)
    if not (math.isfinite(blur0) and 0.0 <= blur0 <= 6.0):
        raise InputError(f"blur {blur} voxels is outside 0-6")
    t0 = time.perf_counter()
    outside = field_of_view(volume) if field_of_view_mask else None
    info = {}
    quality = {"outside_fov_fraction": 0.0 if outside is None else float(outside.mean())}
    if outside is not None:
        log(f"field of view: {100 * quality['outside_fov_fraction']:.1f} % of the voxels "
            "outside (constant), masked")
    norm, void, grain = normalise(volume, levels=levels, outside=outside)
    times["normalise"] = time.perf_counter() - t0
    if auto:
        t0 = time.perf_counter()
        d0 = autocorrelation_diameter(norm, outside)
        info["diameter_initial_method"] = "autocorrelation"
        if not (math.isfinite(d0) and d0 >= 3.0):
            d0 = estimate_diameter(norm, outside=outside)
            info["diameter_initial_method"] = "distance transform"
        info["diameter_initial"] = d0
        times["estimate_diameter"] = time.perf_counter() - t0
        log(f"initial diameter estimate {d0:.2f} voxels")
        if d0 > min(norm.shape) / 3.0:
            raise InputError(f"the diameter estimate {d0:.1f} voxels exceeds a third of the "
                             f"smallest volume dimension {min(norm.shape)}; pass --diameter")
        r_bounds = (0.3 * d0, 0.8 * d0)
    else:
        d0 = float(diameter)
        r_bounds = (0.35 * d0, 0.7 * d0)
    d0 = max(d0, 3.0)
    R0 = 0.5 * d0
    b_bounds = (0.0, max(6.0, 0.25 * d0))
    fallbacks = []
    warnings = []  # what the user should know about a result that holds (quality["warnings"])
    t0 = time.perf_counter()
    cen, sc, thr = locate(norm, d0, blur=blur0, threshold=threshold, backend=backend)
    times["correlate_peaks"] = time.perf_counter() - t0
    info["threshold"] = thr
    log(f"{len(cen)} correlation peaks above {thr:.3f}")
    # centres outside the field of view stay in the model when their grain reaches into
    # it (as centres outside the volume faces do); they are flagged FLAG_OUTSIDE
    reach = -max(0.0, 0.5 * d0 - 2.0)
    if outside is not None and len(cen):
        keep = _fov_distance(outside, cen, 1.0 - reach) > reach
        cen, sc = cen[keep], sc[keep]
    if len(cen) == 0:
        raise NoGrainsError("no grains found (no correlation peak above the threshold); "
                         "check the diameter")
    added = np.zeros(len(cen), bool)
    t0 = time.perf_counter()
    common = dict(fit_radius=fit_radius, max_iter=max_iter, radius_bounds=r_bounds,
                  blur_bounds=b_bounds)
    # coarse fit, then look for missed grains in the residual, then the full fit
    fit = refine(norm, cen, R0, blur=blur0, tol=max(tol, 0.2) if residual_pass else tol,
                 final=False, exclude=outside, **common)
    log(f"coarse fit: {fit.n_iter} iterations")
    if fit.diverged or not fit.alive.any():
        # a bad start for the globals: the coarse fit again with them frozen
        fallbacks.append("coarse fit with frozen radius and blur")
        fit = refine(norm, cen, R0, blur=blur0, tol=max(tol, 0.2), final=False,
                     exclude=outside, fit_global=False, **common)
        if fit.diverged or not fit.alive.any():
            raise NoGrainsError(f"no grains found: the grain fit failed from the start "
                             f"({_why(fit)}); check --diameter and --blur")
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
        if outside is not None:
            model[outside] = 0.0
        new, nsc, _ = locate(model, 2 * rmed, blur=psf_sigma(fit.s, 0.01),
                             threshold=max(thr, 0.5), mean=0.0, backend=backend)
        del model
        if len(new) and outside is not None:
            inn = _fov_distance(outside, new, 1.0 - reach) > reach
            new, nsc = new[inn], nsc[inn]
        if len(new) and keep.any():
            from scipy.spatial import cKDTree

            dist, _ = cKDTree(fit.centres[keep]).query(new)
            new, nsc = new[dist > 0.6 * d0], nsc[dist > 0.6 * d0]
        log(f"residual pass: +{len(new)} grains, -{int((~keep).sum())} duplicates/lost")
        cen = np.vstack([fit.centres[keep], new])
        sc = np.r_[sc[keep], nsc]
        added = np.r_[np.zeros(int(keep.sum()), bool), np.ones(len(new), bool)]
        rad0 = np.r_[fit.radii[keep], np.full(len(new), rmed)] if fit_radius else rmed
        prev = fit
        if len(new) == 0:
            # nothing added: the coarse fit, less the dropped grains, draws the models of the
            # unmodelled mask and the level drift, and the final fit converges from it (a
            # refit here went unused but for its start: pour_d12 4 + 3 + 4 -> 4 + 5
            # iterations, the centres' RMS error against the truth -0.1 %, the diameter
            # error +0.097 -> +0.075 %; the same within 0.01 % of the RMS on the other CT
            # scans, issue 15)
            fit = prev.take(keep)
            log("refit: skipped (no grain added)")
        else:
            # only refitted from (the final fit below reports): no quality pass
            fit = refine(norm, cen, rad0, blur=psf_sigma(prev.s, 0.01), tol=tol,
                         levels=(prev.void, prev.grain), levels_first=False, exclude=outside,
                         max_moving=0.01, quality=False, **common)
            log(f"refit: {fit.n_iter} iterations, converged={fit.converged}")
        if fit.diverged or not fit.alive.any():
            # the globals ran off (radius, blur and grain level trade against each other
            # under a point spread the model lacks, e.g. long in z): the fallback ladder
            # below must start from the last values that held, not from these
            fallbacks.append("refit with frozen radius and blur")
            fit = refine(norm, cen, rad0, blur=psf_sigma(prev.s, 0.01), tol=tol,
                         levels=(prev.void, prev.grain), levels_first=False,
                         exclude=outside, max_moving=0.01, fit_global=False, quality=False,
                         **common)
            log(f"refit (globals frozen): {fit.n_iter} iterations")
    # the beam hardening's coefficients from the interior only: clear of the faces (a point
    # spread applied after the reconstruction reflects there) and of the field of view's
    # edge (the circle's own blur), as the final fits' globals
    bh_region = None
    if outside is not None and fit.alive.any():  # for the correction, or the check when off
        bh_region = _interior(norm.shape, outside, float(np.median(fit.radii[fit.alive])),
                              fit.s, {})

    def recorrect(S_, fit_):
        """The beam hardening again from the paths of ``fit_``'s model ``S_`` (``norm``
        uncorrected; corrected in place); returns the new correction image."""
        from .beamhardening import recorrect_beam_hardening

        info["beam_hardening"], corr = recorrect_beam_hardening(
            norm, S_, fit_, excl_c, outside, info["beam_hardening"], filt=fbp_filter,
            log=log, progress=progress, region=bh_region)
        return corr
    excl = outside
    # the fit's model, drawn once for the unmodelled mask, the beam hardening and the levels
    # (without the latter two the mask draws it slab by slab: no full-volume model)
    S = None
    if (beam_hardening != "off" or level_drift) and fit.alive.any() and not fit.diverged:
        S = render_model(norm.shape, fit.centres[fit.alive], fit.radii[fit.alive], fit.s)
    # an unmodelled phase (container wall, floor): mask it out and refit
    bad = unmodelled_mask(norm, fit, outside=outside, model=S) if mask_unmodelled and not \
        fit.diverged else None
    if bad is not None and bad.any():
        excl = bad if outside is None else (bad | outside)
    # the corrections fitted over the whole volume (beam hardening, level drift) keep this
    # mask: the container's own hardening is not in their bases
    excl_c, bad_c = excl, bad
    if bad is not None and bad.any():
        info["masked_fraction"] = float(bad.mean())
        log(f"masking {100 * info['masked_fraction']:.2f} % unmodelled voxels")
    # slowly varying levels: regress them on the model block by block, flatten, refit
    quality["level_spread"] = None
    flat_b, flat_a = 0.0, 1.0  # mean levels of the flattened volume, normalised units
    bh_corr = None
    if beam_hardening != "off" and fit.alive.any() and not fit.diverged:
        from .beamhardening import correct_beam_hardening

        t0b = time.perf_counter()
        info["beam_hardening"], bh_corr = correct_beam_hardening(
            norm, S, fit, excl_c, outside, mode=beam_hardening,
            filt=fbp_filter, log=log, progress=progress, region=bh_region)
        times["beam_hardening"] = time.perf_counter() - t0b
    elif outside is not None and S is not None and not fit.diverged:
        # left uncorrected (the default: the correction costs ~12x a plain detection): say
        # so when the scan shows it. Measured, plain analyse of the pour of issue 12 at flux
        # 1000: k +2.95 % from the interior truth, with --beam-hardening auto +1.40 %
        from .beamhardening import check_beam_hardening

        info["beam_hardening"] = chk = check_beam_hardening(
            norm, S, fit, excl_c, outside, filt=fbp_filter, region=bh_region)
        if chk["detected"]:
            warnings.append(
                "the scan shows beam hardening (streaks {:.1%} of the contrast, "
                "significance {:.0f}): --beam-hardening auto corrects it (slower)".format(
                    chk["rms_streaks"], max(chk["significance"])))
            log(warnings[-1])
    if level_drift and fit.alive.any() and not fit.diverged:
        field = level_field(norm, S, excl_c, suspect=bad_c, block=max(16.0, 4.0 * float(
            np.median(fit.radii[fit.alive]))))
        if field is not None:
            quality["level_spread"] = field["spread"]
            # the grain level carries the drift (cupping scales the attenuation); the void
            # level of a dense packing is poorly determined by its small pores and picks up
            # the blur tails of a masked wall or floor, so it does not trigger
            if field["spread"]["grain"] > drift_min:
                log("grey levels drift by {grain:.3f} (grain), {void:.3f} (void) of the "
                    "contrast: flattened".format(**field["spread"]))
                apply_level_field(norm, field, outside)
                if bh_corr is not None:
                    # the passes below add the correction back to the flattened volume:
                    # in its units (a correction drawn at the unflattened contrast left
                    # 1 - 1 / (a - b) of itself in: on the noise-free an16 rescan, where
                    # the first fit's contrast was 1.74, the diameter climbed pass by pass
                    # to +1.8 %)
                    apply_level_field(bh_corr, field, outside, shift=False)
                info["levels_flattened"] = True
                flat_b, flat_a = field["mean"]
    del bad, bad_c, S
    keep = fit.alive
    cen, sc, added = fit.centres[keep], sc[keep], added[keep]
    rad0 = fit.radii[keep] if fit_radius else float(np.median(fit.radii[keep]))
    lev = (0.0, 1.0) if info.get("levels_flattened") else (fit.void, fit.grain)
    # the globals from the interior: clear of the faces and the field of view's edge by a
    # grain's reach, and of the grains the mask cuts (the model is complete there); on
    # scans with a field of view (CT) only: on an ordinary render the gain is small (the
    # demo's diameter +0.07 % -> -0.01 %) and the z slabs of a chunked run would take their
    # globals from other interiors than the whole volume (centres 0.022 voxel RMS apart
    # against 0.011, tests/test_chunked.py); and only where the beam hardening was looked
    # at (``beam_hardening`` auto or on): with hardening left in (off, the default), the
    # tube wall's pull on the radius offsets the hardening's, and the interior alone was
    # worse on pour_d12 (plain ``analyse --diameter auto``: diameter +0.096 -> +0.17 %,
    # blur 0.96 -> 0.85, poor fits 0.13 -> 1.6 %, k vs the interior truth +0.12 -> -3.6 %)
    greg = None if outside is None or beam_hardening == "off" else _interior(
        norm.shape, outside, float(np.median(fit.radii[keep])), fit.s, info)
    def final_fit(cen_, rad_, s_, lev_):
        return _refine_with_fallbacks(norm, cen_, rad_, blur=psf_sigma(s_, 0.01),
                                      fit_radius=fit_radius, max_iter=max_iter, tol=tol,
                                      levels=lev_, exclude=excl, radius_bounds=r_bounds,
                                      blur_bounds=b_bounds, fallbacks=fallbacks, log=log,
                                      globals_region=greg)

    fit = final_fit(cen, rad0, fit.s, lev)
    ring = None
    # measured once and refitted, or again in each beam-hardening pass
    ring_passes = 0 if rings == "off" or (rings == "auto" and outside is None) else \
        max(1, BEAM_HARDENING_PASSES - 1) if bh_corr is not None else 1
    for k_pass in range(max(BEAM_HARDENING_PASSES - 1, ring_passes)):
        do_bh = bh_corr is not None and k_pass < BEAM_HARDENING_PASSES - 1
        do_ring = k_pass < ring_passes
        if not (do_bh or do_ring) or not _fit_holds(fit) or not fit.alive.any():
            break
        S = render_model(norm.shape, fit.centres[fit.alive], fit.radii[fit.alive], fit.s)
        if do_bh:
            # the correction's path lengths came from the fit on the uncorrected volume,
            # whose radii the hardening biases: again from the fit on the corrected one
            norm += bh_corr
            del bh_corr
            bh_corr = recorrect(S, fit)
        if do_ring:
            ring = _correct_rings(norm, S, fit, excl_c, outside, ring, rings, info, log)
        del S
        if not do_bh and not (ring is not None and ring["applied"]):
            break
        fit = final_fit(fit.centres, fit.radii if fit_radius else
                        float(np.median(fit.radii[fit.alive])), fit.s, (fit.void, fit.grain))
    if not (per_grain and bh_corr is not None):
        del excl_c
    if bh_corr is not None:
        # the diameter's dependence on the correction (a model systematic the jackknife
        # cannot see: the correction also takes part of the point-spread mismatch): the
        # fit again from here on the uncorrected volume; quoted in diameter_std
        # (the blur held: under a point spread the model lacks, e.g. long in z, a free
        # blur runs off with the radius)
        norm += bh_corr
        f_u = refine(norm, fit.centres, float(np.median(fit.radii[fit.alive])),
                     blur=psf_sigma(fit.s, 0.01), max_iter=max_iter, tol=tol,
                     levels=(fit.void, fit.grain), levels_first=False, exclude=excl,
                     radius_bounds=r_bounds, blur_bounds=b_bounds, max_moving=0.01,
                     fit_blur=False, quality=False, globals_region=greg)
        norm -= bh_corr
        if not per_grain:
            del bh_corr
        shift = None
        if _fit_holds(f_u) and not f_u.at_bounds:
            shift = 2.0 * float(np.median(fit.radii[fit.alive]) - np.median(f_u.radii[f_u.alive]))
        else:
            why = f"at bounds: {', '.join(f_u.at_bounds)}" if _fit_holds(f_u) else _why(f_u)
            fallbacks.append(f"beam hardening: diameter shift not measured ({why})")
        info["beam_hardening"]["diameter_shift"] = shift
        del f_u
    psf_used = None
    if psf != "gaussian" and not per_grain:
        from .psf import fit_point_spread

        # the refits keep what the fallback ladder froze: a blur that ran off with the
        # isotropic model (radius, blur and grain level trade under a z-long point spread)
        # runs off again with the anisotropic one while its ratio is still being learned
        frozen_blur = any(f_.startswith("freeze blur") for f_ in fallbacks)

        def _refit(f, p):
            # every grain of the fit, in order (a dropped one drops again): the per-grain
            # arrays stay aligned
            return refine(norm, f.centres, float(np.median(f.radii[f.alive])),
                          blur=psf_sigma(f.s, 0.01), max_iter=max_iter, tol=tol,
                          levels=(f.void, f.grain), levels_first=False, exclude=excl, psf=p,
                          radius_bounds=r_bounds, blur_bounds=b_bounds, max_moving=0.01,
                          fit_blur=not frozen_blur, globals_region=greg)

        gauss = fit
        fit, psf_used, pinfo = fit_point_spread(norm, fit, _refit, kind=psf, exclude=excl,
                                                log=log)
        jump = (float(np.median(fit.radii[fit.alive])) /
                float(np.median(gauss.radii[gauss.alive])) - 1.0) if _fit_holds(fit) else 0.0
        if _fit_holds(fit) and abs(jump) > PSF_MAX_DIAMETER_CHANGE:
            psf_used = None
            log(f"point-spread refit ({psf}) moved the diameter by {100 * jump:+.1f} %: "
                f"Gaussian fit kept")
            fallbacks.append(f"psf {psf} moved the diameter by {100 * jump:+.1f} % (over "
                             f"{100 * PSF_MAX_DIAMETER_CHANGE:.0f} %): Gaussian kept")
            fit = gauss
        elif _fit_holds(fit):
            info.update(pinfo)
            info["psf_diameter_change"] = jump
        else:
            psf_used = None  # keep the Gaussian fit that held, and say so
            log(f"point-spread refit ({psf}) failed: {_why(fit)}; Gaussian fit kept")
            fallbacks.append(f"psf {psf} failed ({_why(fit)}): Gaussian kept")
            fit = gauss
    if per_grain:
        fit, radius_std, info["radii"] = per_grain_radii(norm, fit, exclude=excl,
                                                         globals_region=greg)
        if bh_corr is not None and _fit_holds(fit):
            # the correction's path lengths from the grains' own radii, and the radii
            # again: the common radius's paths are too long through the smaller grains
            # and too short through the larger. Measured on the hardened polydisperse CT
            # proxy (d = 12, CV 3 %): radius CV 3.18 -> 2.98 % (true 2.99 %), bias -0.25
            # -> -0.20 % noise-free; at flux 1000 CV 3.21 -> 2.97 %, bias -0.44 ->
            # -0.36 %, its centres' z error 0.00293 -> 0.00318 d; one more FBP per slice
            norm += bh_corr
            del bh_corr
            S = render_model(norm.shape, fit.centres[fit.alive], fit.radii[fit.alive], fit.s)
            recorrect(S, fit)
            del S, excl_c
            fit, radius_std, info["radii"] = per_grain_radii(norm, fit, exclude=excl,
                                                             globals_region=greg)
    times["refine"] = time.perf_counter() - t0
    cstd = fit.centre_std
    if fit.alive.any():
        # the fit's errors treat each grain alone: the overlap with the neighbours' models
        coupling = np.ones_like(cstd)
        coupling[fit.alive] = neighbour_coupling(fit.centres[fit.alive],
                                                 float(np.median(fit.radii[fit.alive])), fit.s)
        cstd = cstd * coupling
    if correlated_noise and fit.alive.any():
        # the white-noise centre errors times what the residual's correlation does to them
        t0 = time.perf_counter()
        quality["centre_std"] = centre_std_inflation(norm, fit, excl, psf=psf_used)
        cstd = cstd * np.asarray(quality["centre_std"]["factor"])
        times["centre_std"] = time.perf_counter() - t0
    alive = fit.alive
    if not alive.any():
        raise NoGrainsError("no grains found (no correlation peak survived the fit)")
    c = fit.centres[alive]
    r = fit.radii[alive]
    added = added[alive]
    sc = sc[alive]
    flag = face_flags(c, r, norm.shape)
    if outside is not None:
        dfov = _fov_distance(outside, c, float(r.max()) + 1.0)
        flag[dfov < r] |= FLAG_CUT
        flag[dfov < 0.0] |= FLAG_OUTSIDE
    resid = fit.residual[alive]
    med = float(np.median(resid))
    flag[resid > max(1.25, 1.25 * med)] |= FLAG_POOR_FIT
    flag[fit.moving[alive]] |= FLAG_POOR_FIT  # still moving when the fit stopped
    flag[added] |= FLAG_ADDED
    flag[fit.masked[alive] > 0.02] |= FLAG_UNMODELLED
    # back to the input's grey units (the mean levels where they were flattened)
    scale = (grain - void) * (flat_a - flat_b)
    void = void + (grain - void) * flat_b
    blur_fit = fit.blur
    if per_grain:
        # per-grain radii: the diameter from the grains not cut by a face
        whole = r[(flag & FLAG_CUT) == 0]
        whole = whole if whole.size >= 2 else r
        diameter_fit = 2.0 * float(np.median(whole))
        diameter_std = 2.0 * 1.2533 * float(np.std(whole)) / math.sqrt(whole.size)
    else:
        diameter_fit = 2.0 * float(np.mean(r))
        diameter_std = 2.0 * fit.radius_std
    shift = info.get("beam_hardening", {}).get("diameter_shift")
    if shift is not None and math.isfinite(shift):
        quality["diameter_std_beam_hardening"] = abs(shift)
        diameter_std = max(diameter_std, abs(shift))
    inside = (flag & FLAG_OUTSIDE) == 0
    d_gr = contact_peak(c[inside], diameter_fit)
    info["diameter_gr"] = d_gr
    if auto:
        _check_auto_diameter(d0, diameter_fit, d_gr, c[inside], "radius" in
                             " ".join(fallbacks))
    quality.update({
        "converged": bool(fit.converged), "iterations": int(fit.n_iter),
        "fallbacks": list(fallbacks), "n_moving": int(fit.n_moving),
        "poor_fit_fraction": float(np.mean((flag & FLAG_POOR_FIT) != 0)),
        "residual_over_noise": _residual_over_noise(norm, fit, excl, psf=psf_used),
        "diameter_std_model": 2.0 * fit.radius_std_model,
        "diameter_std_grains": 2.0 * fit.radius_std_grains,
        "diameter_std_jackknife": 2.0 * fit.radius_std_jackknife,
        "at_bounds": list(fit.at_bounds),
        "warnings": list(warnings),
    })
    info.update({
        "n_iter": fit.n_iter, "converged": fit.converged, "n_found": int(len(c)),
        "n_inside": int(inside.sum()), "n_added": int(added.sum()),
        "model_width": fit.s, "blur_std": fit.s_std * fit.s / max(blur_fit, 1e-9),
        "seconds": time.perf_counter() - t_start,
        **{f"seconds_{k}": v for k, v in times.items()},
        "quality": quality,
    })
    # levels in the input's units (the mean over the volume when they were flattened)
    return Detection(
        centres=c, radii=r, score=sc, residual=resid, flag=flag,
        centre_std=cstd[alive], diameter=diameter_fit, diameter_std=diameter_std,
        blur=blur_fit, void_level=void + fit.void * scale, grain_level=void + fit.grain * scale,
        noise=fit.noise * scale, shape=tuple(int(v) for v in norm.shape), info=info,
        radius_std=radius_std[alive] if per_grain else None)


def _correct_rings(norm, S, fit, exclude, outside, previous, mode, info, log):
    """Measure the ring pattern on the residual of ``fit`` (:func:`~.rings.ring_field`)
    and take it out of ``norm`` in place, putting back ``previous`` (the pattern measured
    on an earlier fit) first. Applied when ``mode`` is ``"on"`` or its gain reaches
    :data:`~.rings.MIN_RING_GAIN`; the result (without the field) in ``info["rings"]``."""
    from .beamhardening import _circle
    from .rings import MIN_RING_GAIN, ring_field, subtract_ring_field

    if previous is not None and previous["applied"]:
        subtract_ring_field(norm, previous, skip=outside, sign=-1.0)
    mid = None if outside is None else outside[outside.shape[0] // 2]
    cy, cx, rad = _circle(mid, norm.shape[1:])
    ring = ring_field(norm, S, (fit.void, fit.grain), centre_yx=(cy, cx), exclude=exclude,
                      radius=rad if outside is not None else None, outside=mid)
    ring["applied"] = mode == "on" or ring["gain"] >= MIN_RING_GAIN
    if ring["applied"]:
        subtract_ring_field(norm, ring, skip=outside)
    log(f"rings: {100 * ring['gain']:.2f} % of the residual's variance, RMS "
        f"{ring['rms']:.4f}; {'subtracted' if ring['applied'] else 'left'}")
    info["rings"] = {k: v for k, v in ring.items() if k != "field"}
    return ring


def _check_auto_diameter(d0, d_fit, d_gr, centres, radius_frozen):
    """Refuse an automatic diameter when its estimates disagree (InputError)."""
    if radius_frozen:
        raise InputError(f"--diameter auto: the radius could not be fitted (estimate "
                         f"{d0:.2f} voxels); pass --diameter D")
    if not 0.75 < d_fit / d0 < 1.33:
        raise InputError(f"--diameter auto: the fitted diameter {d_fit:.2f} voxels is far "
                         f"from the estimate {d0:.2f}; pass --diameter D")
    # the contact peak is a check only where the grains touch (>= 2 contacts per grain)
    if math.isfinite(d_gr) and len(centres) >= 20:
        from scipy.spatial import cKDTree

        n_pairs = len(cKDTree(centres).query_pairs(1.1 * d_fit))
        if n_pairs >= len(centres) and not 0.92 < d_gr / d_fit < 1.08:
            raise InputError(f"--diameter auto: the fitted diameter {d_fit:.2f} voxels and "
                             f"the contact peak of g(r) {d_gr:.2f} disagree; pass "
                             "--diameter D")


def _residual_over_noise(norm, fit, exclude, *, psf=None, max_slices: int = 24):
    """RMS fit residual over the RMS residual in grain cores (where the model is flat and
    only noise is left), on up to ``max_slices`` evenly spaced z slices (on numba's number
    of threads: each slice's sums are its own, added in slice order, so the same bits as
    one thread). ``psf`` is the fit's point spread (:class:`~.psf.PointSpread`; None: the
    isotropic Gaussian): the residual is that of the model the fit used (with the Gaussian
    in place of a fitted anisotropic spread, z/in-plane 0.52 on the CT scans, the ratio
    read 2.24 instead of 1.13 on a flux-1e4 rescan of small_d12)."""
    import numba

    from ._kernels import _TAB_STEP, _model_serial, _table_for

    nz = norm.shape[0]
    zs = np.unique(np.linspace(0, nz - 1, min(nz, max_slices)).round().astype(int))
    alive = fit.alive
    radii = np.asarray(fit.radii, dtype=np.float64)
    if psf is not None and psf.isotropic_gaussian:
        psf = None
    # a point spread's table once (a common radius: the stage refits with one)
    tab_psf = None if psf is None else _table_for(radii[alive], float(fit.s), psf)

    def one_slice(z):
        near = np.abs(fit.centres[:, 0] - z) < fit.radii + 6 * fit.s
        sel = alive & near
        if not sel.any():
            return None
        cen = np.ascontiguousarray(fit.centres[sel] - np.array([z, 0.0, 0.0]))
        rad = radii[sel].copy()
        # = render_model((1,) + norm.shape[1:], cen, rad, fit.s)[0], the same bits
        S = _model_serial(1, norm.shape[1], norm.shape[2], cen, rad, float(fit.s),
                          np.ones(len(cen), np.bool_),
                          _table_for(rad, float(fit.s)) if tab_psf is None else tab_psf,
                          1.0 / _TAB_STEP)[0]
        e = norm[z] - (fit.void + (fit.grain - fit.void) * S)
        use = np.ones(e.shape, bool) if exclude is None else ~exclude[z]
        core = use & (S > 0.999)
        return (float((e[use] ** 2).sum()), int(use.sum()), float((e[core] ** 2).sum()),
                int(core.sum()))

    workers = min(len(zs), max(1, numba.get_num_threads()))
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            parts = list(ex.map(one_slice, zs))
    else:
        parts = [one_slice(z) for z in zs]
    num = den = 0.0
    nn = nd = 0
    for part in parts:
        if part is None:
            continue
        num += part[0]
        nn += part[1]
        den += part[2]
        nd += part[3]
    if nn == 0 or nd < 50 or den <= 0:
        return float("nan")
    return math.sqrt((num / nn) / (den / nd))
