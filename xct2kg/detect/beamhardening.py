"""Image-domain beam-hardening correction from the fitted grain model (streaks, cupping).

A polychromatic beam makes the measured line integral a non-linear function of the path
length ``P`` through the grains, ``p(P) = mu P - c2 P^2 + c3 P^3 - ...``; filtered back
projection (FBP) is linear, so the reconstruction is the ideal image plus
``sum_k c_k FBP(P^k)``: dark streaks between dense grains and cupping. As in the empirical
beam-hardening correction (EBHC, Kyriakou et al., Med. Phys. 37, 5179, 2010) and the
Joseph-Spital post-reconstruction correction, the basis images ``B_k = FBP(P^k)`` are built
from a segmentation -- here the detector's own fitted sphere model ``S`` (0 void, 1 grain),
forward-projected slice by slice -- and their coefficients are fitted by linear least
squares to the fit's residual (fitted, not tuned: no spectrum is needed).

What it assumes (say so to a user):

- each z slice was reconstructed on its own by FBP from parallel rays over 180 deg (parallel
  beam, or fan beam rebinned to parallel rays; not cone-beam FDK), with the rotation axis at
  the centre of the reconstruction circle (the field of view the detector found; without
  one, the centre of the slice);
- the filter is known (``ramp``, ``shepp-logan`` or ``hann``, as astra-toolbox defines them;
  our scanner writes it into the stack's metadata);
- the grains are the one strongly hardening material (a light container adds a small
  unmodelled part; its voxels are left out of the fit through ``exclude``);
- grey values are linear in the reconstructed attenuation (no windowing that clips).

Lengths in voxels; basis images in normalised grey units (void 0, grain 1) per unit
coefficient, the path ``P`` in units of the slice's field-of-view diameter.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["FILTERS", "MIN_SIGNIFICANCE", "MIN_STREAKS", "BeamHardening", "basis_images",
           "fit_beam_hardening", "correction_image", "correct_beam_hardening",
           "recorrect_beam_hardening", "check_beam_hardening"]

#: FBP filters, named as the CLI names them -> astra-toolbox's names
FILTERS = {"ramp": "ram-lak", "shepp-logan": "shepp-logan", "hann": "hann"}
#: powers of the path length in the basis (the Taylor terms of the polychromatic log
#: transmission after the linear one). The coefficients are fitted on the grains' cores and
#: the open void, where P^2 and P^3 match the hardening's value but not its slope across one
#: grain (each grain's own path on top of the others', ``g'(P_others) P_self``): on a
#: noise-free rescan of small_d12 the corrected grains' edges came out ~0.035 of the
#: contrast too dark just inside against the true hardening image, and the diameter low.
#: Measured (``psf="anisotropic"``, d = 12, noise-free small_d12 rescan without detector
#: blur): diameter -0.35 % with (2, 3), -0.29 % with (2, 3, 4), -0.19 % with (2, ..., 5),
#: -0.04 % with (2, ..., 7); the monochromatic rescan -0.01 %. On the scans: small_d12
#: -0.52 % -> -0.12 %, pour_d12 +0.21 % -> -0.03 %, centre RMS 0.00317 -> 0.00284 d and
#: 0.00386 -> 0.00369 d. The fitted correction depends on the span only (the powers'
#: coefficients are large and alternating; the correction image is not). Each power costs
#: one FBP per slice.
POWERS = (2, 3, 4, 5, 6, 7)
#: the first powers of :data:`POWERS`, whose fit decides ``"auto"`` (the hardening's
#: low-order signature): the full span also takes part of the FBP model error of a scan
#: without hardening (streak RMS 0.0136 on small_d12_ideal, 0.013 on the monochromatic tube
#: of tests/test_beam_hardening.py, against 0.005 with these two), too close to
#: MIN_STREAKS to decide on
DECISION_POWERS = 2
#: ``"auto"`` applies the correction when a coefficient is significant (over its z-block
#: jackknife standard error: 4, p < 1e-4 two-sided) and the streaks are large: their RMS
#: (the correction's part that grey levels cannot take, in units of the contrast) above
#: MIN_STREAKS, the level of drift the detector flattens (``detect(drift_min=0.015)``).
#: Measured: 0.035 on small_d12, 0.039 on pour_d12, 0.040 on fan_d20 (two-energy beam,
#: hardening 3.5); 0.005 on small_d12_ideal (monochromatic, noise-free, ramp filter: the
#: basis takes model errors of the FBP there, significant but not hardening, and applying
#: it costs 6 % in centre RMS), 0.001 on an ordinary render without a scanner
MIN_SIGNIFICANCE = 4.0
MIN_STREAKS = 0.015
#: projections over 180 deg per detector pixel of the basis: pi/4, half the count that
#: samples the edge of the circle fully (the basis images are smooth across the streaks'
#: width). Measured on small_d12: pi/2 and pi/4 give the same centres (0.00317 d), pi/8
#: 0.00321 d, pi/16 0.0044 d; the cost is linear in it
ANGLES_PER_PIXEL = math.pi / 4.0
#: the fit uses voxels where the model is flat: S above CORE (grain) or below 1 - CORE
CORE = 0.98
#: one more basis image, ``FBP(D)`` with ``D = sum_{z' = z +- 1} (P(z) - P(z'))^2``: the
#: detector's blur acts on the transmission, before the log, so to second order the line
#: integral of a row drops by half the variance of its own and its neighbour rows'
#: integrals under the blur's weights (the exponential edge-gradient effect; strongest where
#: the rows' paths change fast along z: the free surface, the floor, and every bead's caps).
#: Its coefficient is fitted with the hardening's. Measured (``psf="anisotropic"``, d = 12,
#: with the floor model of stop 22, since removed; the tube drawn through the glued beads):
#: noise-free small_d12 rescan 0.00111 -> 0.00090 d (z 0.00080 ->
#: 0.00054 d); the same term across the detector's columns changed nothing there (0.00090
#: d), and the container's path as a second material (``FBP(P Pw)``, ``FBP(Pw^2)``, Pw
#: from the masked phase) made it worse (alone 0.00111 -> 0.00117 d, with the rows' term
#: 0.00090 -> 0.00093 d), so neither is in the basis. One more FBP per slice
DETECTOR_ROWS = True
#: slices :func:`check_beam_hardening` looks at (evenly spaced): the decision's two powers
#: on them cost ~1 % of a plain detection of the pour of issue 12 (307 slices)
CHECK_SLICES = 24


class BeamHardening(dict):
    """The fitted correction (a dict, JSON-ready): ``coefficients`` of the basis images
    ``FBP(P^k)`` for ``powers`` k, their ``std`` (z-block jackknife) and ``significance``
    (``|c| / std``), ``level_terms`` (the constant and ``S`` coefficients, not subtracted),
    ``rms_streaks`` (RMS of the correction's part orthogonal to the grey levels; from
    :func:`correct_beam_hardening`, ``significance`` and ``rms_streaks`` are those of the
    ``decision_powers`` fit, ``significance_full`` and ``rms_streaks_full`` the full one's),
    ``rms_residual_before`` and ``rms_fit`` (the residual before and after the whole
    least-squares fit), all over the ``n_voxels`` fit voxels in units of the contrast;
    ``applied``, ``mode``, ``filter``."""


def _circle(outside_slice, shape):
    """Centre (y, x) and radius (voxels) of the field of view of one slice."""
    ny, nx = shape
    if outside_slice is None or not outside_slice.any():
        return (ny - 1) / 2.0, (nx - 1) / 2.0, 0.5 * math.hypot(ny, nx)
    yy, xx = np.nonzero(~outside_slice)
    if yy.size == 0:
        return (ny - 1) / 2.0, (nx - 1) / 2.0, 0.0
    return float(yy.mean()), float(xx.mean()), math.sqrt(yy.size / math.pi) + 0.5


class _Projector:
    """astra-toolbox CPU parallel-beam projector and FBP on an ``m x m`` square."""

    def __init__(self, m, filt):
        import astra

        self._a = astra
        self.m = m
        n_angles = 2 * int(math.ceil(ANGLES_PER_PIXEL / 2.0 * m))
        ang = np.linspace(0.0, np.pi, n_angles, endpoint=False)
        vg = astra.create_vol_geom(m, m)
        pg = astra.create_proj_geom("parallel", 1.0, m, ang)
        self._pid = astra.create_projector("linear", pg, vg)
        self._vol = astra.data2d.create("-vol", vg, 0.0)
        self._sino = astra.data2d.create("-sino", pg, 0.0)
        self._rec = astra.data2d.create("-vol", vg, 0.0)
        cfg = astra.astra_dict("FP")
        cfg.update(ProjectorId=self._pid, ProjectionDataId=self._sino, VolumeDataId=self._vol)
        self._fp = astra.algorithm.create(cfg)
        cfg = astra.astra_dict("FBP")
        cfg.update(ProjectorId=self._pid, ProjectionDataId=self._sino,
                   ReconstructionDataId=self._rec, FilterType=FILTERS[filt])
        self._fbp = astra.algorithm.create(cfg)

    def project(self, img):
        self._a.data2d.store(self._vol, img)
        self._a.algorithm.run(self._fp)
        return self._a.data2d.get(self._sino)

    def fbp(self, sino):
        self._a.data2d.store(self._sino, np.ascontiguousarray(sino, np.float32))
        self._a.algorithm.run(self._fbp)
        return self._a.data2d.get(self._rec)

    def close(self):
        a = self._a
        a.algorithm.delete([self._fp, self._fbp])
        a.data2d.delete([self._vol, self._sino, self._rec])
        a.projector.delete(self._pid)


def basis_images(model, outside=None, *, filt: str = "ramp", powers=None, progress=False,
                 rows: bool = False, weights=None):
    """``FBP(P^k)`` of the model's path lengths ``P``, slice by slice.

    Parameters
    ----------
    model : (nz, ny, nx) float32
        Grain indicator (the fitted sphere sum ``S``, 0 void, 1 grain).
    outside : (nz, ny, nx) bool, optional
        Outside the reconstruction circle: the model is cut to the circle before projecting
        and the basis images are 0 there. Its middle slice gives the circle (centre = the
        rotation axis); without it the axis is the slice centre and the whole slice is used.
    filt : {"ramp", "shepp-logan", "hann"}
    powers : tuple of int, optional
        Default :data:`POWERS`.
    progress : bool
        A progress bar (tqdm) on stderr.
    rows : bool
        One more image after the powers: ``FBP(D)``, ``D`` the squared differences of each
        row's path to its neighbour rows' (z +- 1; the detector blur's non-linearity,
        :data:`DETECTOR_ROWS`).
    weights : sequence of float, optional
        One weight per power: the powers' images come as one, ``FBP(sum_k w_k P^k)`` (one
        FBP per slice for all of them; the rows' image stays its own).

    Returns
    -------
    list of (nz, ny, nx) float32
        Basis images, one per power (one for all with ``weights``), then the rows' term;
        the path ``P`` is in units of the field-of-view diameter ``2 R``.
    """
    from tqdm import tqdm

    if filt not in FILTERS:
        from ..errors import InputError
        raise InputError(f"FBP filter must be one of {sorted(FILTERS)}, got {filt!r}")
    powers = POWERS if powers is None else tuple(powers)
    if weights is not None and len(weights) != len(powers):
        raise ValueError(f"{len(weights)} weights for {len(powers)} powers")
    nz, ny, nx = model.shape
    out = [np.zeros((nz, ny, nx), np.float32) for _ in (powers if weights is None else (1,))]
    cy, cx, R = _circle(None if outside is None else outside[nz // 2], (ny, nx))
    # an m x m square centred on the axis (astra's rotation axis is its centre): exact for
    # the axis at a voxel centre or corner; a y/x half-voxel mismatch is rounded in x
    m = 2 * int(math.ceil(R)) + 3
    c2y = int(round(2 * cy))
    if (c2y - (m - 1)) % 2:
        m += 1
    oy = (c2y - (m - 1)) // 2
    ox = int(round(cx - (m - 1) / 2.0))
    sy0, sy1 = max(0, oy), min(ny, oy + m)
    sx0, sx1 = max(0, ox), min(nx, ox + m)
    win = (slice(sy0 - oy, sy1 - oy), slice(sx0 - ox, sx1 - ox))
    proj = _Projector(m, filt)
    sq = np.zeros((m, m), np.float32)
    scale = np.float32(1.0 / (2.0 * R))
    if rows:
        out.append(np.zeros((nz, ny, nx), np.float32))

    def sino(z):
        if z >= nz:
            return None
        sl = np.array(model[z], np.float32)
        if outside is not None:
            sl[outside[z]] = 0.0
        if not sl.any():
            return None
        sq[win] = sl[sy0:sy1, sx0:sx1]
        return proj.project(sq) * scale

    try:
        prev, cur = None, sino(0)
        for z in tqdm(range(nz), desc="beam hardening", unit="slice", disable=not progress,
                      leave=False):
            nxt = sino(z + 1) if rows else None
            imgs = [None if cur is None else cur ** k for k in powers]
            if rows:
                near = [q for q in (cur, prev, nxt) if q is not None]
                if near:
                    p0 = cur if cur is not None else np.zeros_like(near[0])
                    dz = np.zeros_like(p0)
                    for q in (prev, nxt):
                        dz += (p0 - q) ** 2 if q is not None else p0 ** 2
                    imgs.append(dz)
            if weights is not None:
                k = len(powers)
                comb = None if imgs[0] is None else \
                    sum(np.float32(w) * q for w, q in zip(weights, imgs[:k]))
                imgs = [comb] + imgs[k:]
            for i, img in enumerate(imgs):
                if img is None:
                    continue
                out[i][z, sy0:sy1, sx0:sx1] = proj.fbp(img)[win]
                if outside is not None:
                    out[i][z][outside[z]] = 0.0
            if rows:
                prev, cur = cur, nxt
            elif z + 1 < nz:
                cur = sino(z + 1)
    finally:
        proj.close()
    return out


def fit_beam_hardening(norm, model, levels, basis, use, *, n_blocks: int = 8):
    """Coefficients of the basis images in the residual ``norm - (b + (a - b) S)``.

    Linear least squares over the voxels ``use`` of ``r ~ c0 + c1 S + sum_k c_k B_k`` (the
    constant and ``S`` take what the grey levels of the fit did not), accumulated slice by
    slice; standard errors by the jackknife over ``n_blocks`` z blocks (the residual is
    correlated within and across slices, so white-noise errors would be too small).

    Parameters
    ----------
    norm, model : (nz, ny, nx) float32
        Normalised volume and the fitted sphere sum ``S``.
    levels : (b, a)
        Void and grain levels of the fit (normalised units).
    basis : list of K (nz, ny, nx) float32
        :func:`basis_images`.
    use : (nz, ny, nx) bool
        Voxels to fit (inside the field of view, not an unmodelled phase).

    Returns
    -------
    BeamHardening
        ``coefficients`` (K,), ``std`` (K,), ``significance`` (K,) = ``|c| / std``.
    """
    b, a = levels
    K = len(basis)
    nz = norm.shape[0]
    edges = np.linspace(0, nz, n_blocks + 1).round().astype(int)
    XtX = np.zeros((n_blocks, K + 2, K + 2))
    Xty = np.zeros((n_blocks, K + 2))
    yy = np.zeros(n_blocks)
    nvox = np.zeros(n_blocks)
    for j in range(n_blocks):
        for z in range(edges[j], edges[j + 1]):
            u = use[z]
            if not u.any():
                continue
            s = model[z][u].astype(np.float64)
            r = norm[z][u].astype(np.float64) - (b + (a - b) * s)
            X = np.empty((s.size, K + 2))
            X[:, 0] = 1.0
            X[:, 1] = s
            for k in range(K):
                X[:, 2 + k] = basis[k][z][u]
            XtX[j] += X.T @ X
            Xty[j] += X.T @ r
            yy[j] += r @ r
            nvox[j] += s.size
    tot_A, tot_b = XtX.sum(0), Xty.sum(0)
    coef = np.linalg.lstsq(tot_A, tot_b, rcond=None)[0]
    live = nvox > 0
    jk = np.array([np.linalg.lstsq(tot_A - XtX[j], tot_b - Xty[j], rcond=None)[0]
                   for j in np.flatnonzero(live)])
    nb = jk.shape[0]
    std = np.sqrt((nb - 1) / nb * ((jk - jk.mean(0)) ** 2).sum(0)) if nb > 1 else \
        np.full(K + 2, np.inf)
    n = max(nvox.sum(), 1.0)
    rss_before = yy.sum()
    rss_fit = rss_before - coef @ tot_b  # after the whole least-squares fit
    # what the correction changes beyond the grey levels: its part orthogonal to (1, S)
    A_ll, A_lb, A_bb = tot_A[:2, :2], tot_A[:2, 2:], tot_A[2:, 2:]
    schur = A_bb - A_lb.T @ np.linalg.solve(A_ll, A_lb)
    streaks = math.sqrt(max(float(coef[2:] @ schur @ coef[2:]), 0.0) / n)
    sig = np.abs(coef[2:]) / np.maximum(std[2:], 1e-300)
    return BeamHardening(
        coefficients=coef[2:].tolist(), std=std[2:].tolist(), significance=sig.tolist(),
        level_terms=coef[:2].tolist(),
        rms_residual_before=math.sqrt(rss_before / n),
        rms_fit=math.sqrt(max(rss_fit, 0.0) / n), rms_streaks=streaks, n_voxels=int(n))


def correction_image(basis, coefficients):
    """``sum_k c_k B_k`` as float32, built in the first basis image's memory (which it
    overwrites); ``basis`` is a list of images."""
    out = basis[0]
    out *= np.float32(coefficients[0])
    for k in range(1, len(coefficients)):
        out += np.float32(coefficients[k]) * basis[k]
    return out


def _fit_voxels(model, exclude, region=None):
    """Grain cores and open void of ``model`` (``S`` above :data:`CORE` or below
    ``1 - CORE``), less ``exclude``: the voxels the coefficients are fitted on."""
    use = (model > CORE) | (model < 1.0 - CORE)
    if exclude is not None:
        use &= ~exclude
    if region is not None:
        use &= region
    return use


def correct_beam_hardening(norm, model, fit, exclude, outside, *, mode: str = "auto",
                           filt: str = "ramp", log=None, progress=False, region=None):
    """Fit the beam-hardening basis to the residual of a fit and subtract it from ``norm``
    (in place) when ``mode`` is ``"on"``, or ``"auto"`` and some coefficient is significant
    (:data:`MIN_SIGNIFICANCE` jackknife standard errors) and the streaks' RMS reaches
    :data:`MIN_STREAKS` of the contrast.

    The path lengths are those of the fit's own model ``S`` (the spheres at the fitted
    width). Measured on small_d12 (d = 12, Hann): sharper spheres (width 0.6 voxel, closer
    to the blur before the log) correlate better with the true hardening image (0.96 against
    0.89 after removing the grey levels) but give the same centre errors (0.0043 against
    0.0042 d), and the residual cannot tell the widths apart (within 0.5 %), so no width
    is fitted.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume (corrected in place).
    model : (nz, ny, nx) float32
        The fit's sphere sum ``S`` (levels 0, 1).
    fit : :class:`~xct2kg.detect.fit.Fit`
        The fit (centres, radii, width, levels).
    exclude : (nz, ny, nx) bool or None
        Voxels the fit leaves out (outside the field of view, unmodelled phases).
    outside : (nz, ny, nx) bool or None
        Outside the reconstruction circle.
    mode : {"auto", "on"}
    filt : {"ramp", "shepp-logan", "hann"}
        The filter the scan was reconstructed with.
    region : (nz, ny, nx) bool, optional
        Fit the coefficients on these voxels only (the detector passes the interior its
        final fits take their globals from: clear of the faces and of the field of view's
        edge by a grain's reach). Measured on small_d12 (ramp FBP, flux 1000) with an extra
        point spread after the reconstruction: there a fifth of the fit voxels lay in the
        ring between the tube and the edge of the field of view and in the end slices, where
        the point spread meets the circle's zeros and the volume's faces; the residual
        they left (0.17 of the contrast against 0.014 in the interior) hid the hardening,
        which went uncorrected. With the region: centres 0.0075 -> 0.0047 d (z blur 1.6,
        in-plane 0.8 voxels) and 0.0081 -> 0.0040 d (2.0 / 0.8); on the isotropic rescans
        the same within 6 % (pour at flux 1e4 0.00152 -> 0.00153 d).

    Returns
    -------
    info : BeamHardening
        With ``applied``.
    correction : (nz, ny, nx) float32 or None
        The image subtracted from ``norm`` (None where not applied).
    """
    levels = (fit.void, fit.grain)
    # grain cores and open void only: at the grains' edges the residual is dominated by the
    # model's point spread (FBP overshoot), which the basis must not absorb
    use = _fit_voxels(model, exclude, region)
    basis = basis_images(model, outside, filt=filt, progress=progress, rows=DETECTOR_ROWS)
    res = fit_beam_hardening(norm, model, levels, basis, use)
    # the decision from the low-order fit (significance and streaks: DECISION_POWERS)
    dec = fit_beam_hardening(norm, model, levels, basis[:DECISION_POWERS], use)
    res["significance_full"], res["rms_streaks_full"] = res["significance"], res["rms_streaks"]
    res["significance"], res["rms_streaks"] = dec["significance"], dec["rms_streaks"]
    res.update(powers=list(POWERS), decision_powers=list(POWERS[:DECISION_POWERS]),
               filter=filt, mode=mode, min_significance=MIN_SIGNIFICANCE)
    res["min_streaks"] = MIN_STREAKS
    apply = mode == "on" or (mode == "auto" and max(res["significance"]) >= MIN_SIGNIFICANCE
                             and res["rms_streaks"] >= MIN_STREAKS)
    res["applied"] = bool(apply)
    corr = None
    if apply:
        corr = correction_image(basis, res["coefficients"])
        norm -= corr
    del basis
    if log is not None:
        log("beam hardening: coefficients {} (significance {}), streaks {:.4f} of the "
            "contrast, residual RMS {:.4f} -> {:.4f}: {}".format(
                np.round(res["coefficients"], 3).tolist(),
                np.round(res["significance"], 1).tolist(), res["rms_streaks"],
                res["rms_residual_before"], res["rms_fit"],
                "corrected" if apply else "not applied"))
    return res, corr


def recorrect_beam_hardening(norm, model, fit, exclude, outside, previous, *,
                             filt: str = "ramp", log=None, progress=False, region=None):
    """Correct ``norm`` (in place, uncorrected) again with the hardening that
    :func:`correct_beam_hardening` fitted (``previous``), on the path lengths of a new
    model.

    The powers' coefficients are the beam's (its spectrum and the grains' material), so
    they are kept in their ratios: the powers come as one image, ``FBP(sum_k c_k P^k)``, and
    only its scale, the rows' term and the grey levels are fitted again (one FBP per slice
    for the powers instead of one per power). Measured on the noise-free small_d12 rescan
    (d = 12, three passes): centre RMS 0.00099 d, diameter -0.033 %, 53 CPU-s; with every
    power refitted in each pass 0.00103 d, -0.017 %, 71 CPU-s. With every coefficient of
    the powers fixed, the rows' term's too, the z error grew 0.00063 -> 0.00087 d.

    Parameters
    ----------
    norm, model, fit, exclude, outside, filt, log, progress
        As :func:`correct_beam_hardening`; ``model`` the sphere sum of ``fit``.
    previous : BeamHardening
        The first fit (its ``coefficients``: the powers', then the rows' term's).
    region : (nz, ny, nx) bool, optional
        As :func:`correct_beam_hardening`.

    Returns
    -------
    info : BeamHardening
        ``previous`` with this pass's ``scale`` of the powers' image, ``coefficients``
        (the powers' rescaled by it, then the refitted rows' term), ``rms_fit`` and
        ``passes`` (counting the first).
    correction : (nz, ny, nx) float32
        The image subtracted from ``norm``.
    """
    coef = list(previous["coefficients"])
    k = len(POWERS)
    rows = len(coef) > k
    basis = basis_images(model, outside, filt=filt, progress=progress, rows=rows,
                         weights=coef[:k])
    res = fit_beam_hardening(norm, model, (fit.void, fit.grain), basis,
                             _fit_voxels(model, exclude, region))
    lam = res["coefficients"]
    corr = correction_image(basis, lam)
    norm -= corr
    out = BeamHardening(previous)
    out["scale"] = float(lam[0])
    out["coefficients"] = [c * float(lam[0]) for c in coef[:k]] + \
        ([float(lam[1])] if rows else [])
    out["rms_fit"] = res["rms_fit"]
    out["passes"] = previous.get("passes", 1) + 1
    if log is not None:
        log("beam hardening again on the refitted model: scale {:.4f}{}, residual RMS "
            "{:.4f}".format(lam[0], f", rows {lam[1]:.4f}" if rows else "", res["rms_fit"]))
    return out, corr


def check_beam_hardening(norm, model, fit, exclude, outside, *, filt: str = "ramp",
                         region=None, n_slices: int = CHECK_SLICES):
    """Whether a scan left uncorrected (``beam_hardening="off"``) shows beam hardening: the
    decision of ``"auto"`` (:data:`MIN_SIGNIFICANCE`, :data:`MIN_STREAKS`, the first
    :data:`DECISION_POWERS` powers) on ``n_slices`` evenly spaced slices, without the
    correction. ``norm`` is not changed.

    Parameters
    ----------
    norm, model, fit, exclude, outside, filt, region
        As :func:`correct_beam_hardening`.
    n_slices : int
        Slices to look at (all of them when the volume has fewer).

    Returns
    -------
    BeamHardening
        The low-order fit on those slices, with ``detected`` (the decision ``"auto"`` would
        take), ``slices``, ``applied`` False and ``mode`` ``"off"``.
    """
    nz = norm.shape[0]
    zs = np.unique(np.linspace(0, nz - 1, min(nz, int(n_slices))).round().astype(int))
    m, ex, out, reg = (None if a is None else np.ascontiguousarray(a[zs])
                       for a in (model, exclude, outside, region))
    powers = POWERS[:DECISION_POWERS]
    basis = basis_images(m, out, filt=filt, powers=powers)
    res = fit_beam_hardening(np.ascontiguousarray(norm[zs]), m, (fit.void, fit.grain), basis,
                             _fit_voxels(m, ex, reg), n_blocks=min(8, len(zs)))
    res["detected"] = bool(max(res["significance"]) >= MIN_SIGNIFICANCE and
                           res["rms_streaks"] >= MIN_STREAKS)
    res.update(slices=int(len(zs)), applied=False, mode="off", filter=filt,
               powers=list(powers), min_significance=MIN_SIGNIFICANCE,
               min_streaks=MIN_STREAKS)
    return res
