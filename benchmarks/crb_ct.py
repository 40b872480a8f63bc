"""Cramer-Rao bound of a bead centre on ``render --ct`` scans (issue 12).

The scanner of :mod:`synthetic.scanner` records, per z slice, angle and detector column,
Poisson counts ``n ~ Poisson(lambda)`` with

    lambda = flux * T(P_f, P_w),   T = sum_e s_e exp(-(mu_grain[e] P_f + mu_wall[e] P_w)),

``P_f`` and ``P_w`` the projections (astra's ``linear`` projector, the scanner's own) of the
exact partial-volume grain and container fields. Everything after the Poisson draw is a
known, invertible map of the counts (detector blur: a Gaussian of sigma 0.5 px whose transfer
function stays > 0.7 at Nyquist; gain errors: known factors; flat field and log), so the
Fisher information of the recorded data is that of the counts (an invertible map of the data
neither adds nor removes information), and for independent Poisson counts

    F_jl = sum over slices, angles, columns of (d lambda / d theta_j)(d lambda / d theta_l)
           / lambda  =  flux * sum (dT_j dT_l / T),

``dT_j = dT/dP_f * P(d f / d theta_j)`` (the projection is linear). The FBP, the
reconstruction circle and the quantisation come after: any estimator that works on the
reconstruction is a function of the projections, so ``sqrt(diag F^-1)`` bounds its error
from below (an unbiased one; the bound is not reached by an estimator that only sees the
Hann-filtered reconstruction unless no information is lost there).

``F`` is proportional to the flux (``lambda`` is): the bound is computed once per bead at
flux 1 and scaled, ``sqrt(CRB) = sqrt(CRB_1 / flux)``.

Derivatives by central differences of the exact partial-volume sphere (closed form, no
sampling), ``+-h`` voxels along z, y, x; the convergence in ``h`` is printed.

Two contexts per bead: ``alone`` (the bead in the empty tube: the tube's wall projections,
no other beads) and ``pour`` (the bead among all beads of the pour, every other parameter
known: still a lower bound, larger than ``alone`` because the neighbours absorb photons).

Units: lengths in voxels inside, the bound reported in bead diameters ``d``.

Usage::

    PYTHONPATH=. python3 benchmarks/crb_ct.py --packing /work/scratch/scanwork/dem_small.csv \\
        [--vpd 12 20] [--n-beads 60] [--joint-slab 70 90] [--json OUT.json]
    # measured errors of detection tables (labels = fluxes) against the bound:
    PYTHONPATH=. python3 benchmarks/crb_ct.py --packing ... --vpd 12 --truth SCAN.truth.csv \\
        --score 0=det0.csv 1000=det1000.csv --reference 0 --crb OUT.json

Measured (session 5, the small_d12 pour: 994 beads in an 8 d tube, make_ct_scans COMMON
settings, transmission 0.25; 3-D RMS over the interior non-wall beads in d, the
``rms3d_inner`` convention; ``xct2kg detect --beam-hardening auto --psf anisotropic``):

    sqrt(CRB), 3-D     flux 1000   4000      1e4       16000    (z / in-plane at 1000)
    d 12 alone         0.00114     0.00057   0.00036   0.00028  (0.00049 / 0.00072)
    d 12 pour          0.00215     0.00108   0.00068   0.00054  (0.00094 / 0.00137)
    d 20 alone         0.00048     0.00024   0.00015   0.00012  (0.00021 / 0.00031)
    d 20 pour          0.00091     0.00045   0.00029   0.00023  (0.00040 / 0.00058)
    (d 12 joint over a 20-slice slab, 262 unknown centres: 1.05 x the pour bound)

    small_d12 rescans  flux 0      1000      4000      16000
    measured RMS       0.00115     0.00284   0.00170   0.00131
    noise part         -           0.00261   0.00128   0.00064  (run minus flux-0 run)
    noise / bound      -           1.22      1.19      1.18
    same pour, d 20    0.00043     0.00119 (noise part 0.00111 = 1.22 x the bound)
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

AXES = ("z", "y", "x")


class SliceProjector:
    """The scanner's parallel-beam projector (astra ``linear``, 1-voxel detector pixels, the
    rotation axis at the slice centre) on a whole ``(ny, nx)`` slice or on a window of it
    (the same rays through the voxels of the window only: a bead's derivative field is zero
    outside its box, and projecting the box costs ~1/8 of the slice)."""

    def __init__(self, sc, ny, nx):
        import astra

        from synthetic.scanner import _n_angles

        if sc.geometry != "parallel":
            raise ValueError("the bound is implemented for the parallel beam")
        self._astra = astra
        self.ny, self.nx = ny, nx
        self.n_det = max(ny, nx)
        self.angles = np.linspace(0.0, np.pi, _n_angles(sc, self.n_det), endpoint=False)
        self._pg = astra.create_proj_geom("parallel", 1.0, self.n_det, self.angles)

    def project(self, img, y0=0, x0=0) -> np.ndarray:
        """Line integrals ``(n_angles, n_det)`` of ``img`` placed at rows ``y0``, columns
        ``x0`` of the slice (zero elsewhere)."""
        a = self._astra
        h, w = img.shape
        ny, nx = self.ny, self.nx
        vg = a.create_vol_geom(h, w, -nx / 2 + x0, -nx / 2 + x0 + w, ny / 2 - y0 - h,
                               ny / 2 - y0)
        pid = a.create_projector("linear", self._pg, vg)
        try:
            sid, sino = a.create_sino(np.ascontiguousarray(img, np.float32), pid)
            a.data2d.delete(sid)
        finally:
            a.projector.delete(pid)
        return sino.astype(np.float64)


def _dtransmission(beam, pf, pw):
    """``T`` and ``dT/dP_f`` (per voxel of grain path) of the polychromatic beam."""
    pf = np.asarray(pf, np.float64)
    pw = np.asarray(pw, np.float64)
    t = np.zeros(np.broadcast(pf, pw).shape)
    dt = np.zeros_like(t)
    for s, g, c in zip(beam.weights, beam.mu_grain, beam.mu_wall):
        e = s * np.exp(-(g * pf + c * pw))
        t += e
        dt -= g * e
    return t, dt


def bead_box(centre_zyx, radius, shape, h=0.05, pad=2):
    """Voxel box ``(z0, z1, y0, y1, x0, x1)`` holding the bead shifted by up to ``h`` voxels,
    with ``pad`` voxels around."""
    c = np.asarray(centre_zyx, np.float64)
    lo = np.floor(c - radius - h - 0.5).astype(int) - pad
    hi = np.ceil(c + radius + h + 0.5).astype(int) + pad + 1
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, shape)
    return lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]


def bead_derivative_fields(centre_zyx, radius, box, h=0.05):
    """Central-difference derivatives of one bead's exact partial-volume field on its box.

    Parameters
    ----------
    centre_zyx : (3,) float
        Bead centre, voxels (z, y, x) of the volume.
    radius : float
        Bead radius, voxels.
    box : (z0, z1, y0, y1, x0, x1)
        The block (:func:`bead_box`).
    h : float
        Half step of the central difference, voxels.

    Returns
    -------
    (3, nz_b, ny_b, nx_b) float64: ``d f / d c_j`` (per voxel of shift), j = z, y, x.
    """
    from synthetic.render import sphere_field

    c = np.asarray(centre_zyx, np.float64)
    z0, z1, y0, y1, x0, x1 = box
    blk = (z1 - z0, y1 - y0, x1 - x0)
    out = np.empty((3,) + blk)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        plus = sphere_field([c + e], [radius], blk, offset=(z0, y0, x0), dtype=np.float64)
        minus = sphere_field([c - e], [radius], blk, offset=(z0, y0, x0), dtype=np.float64)
        out[j] = (plus - minus) / (2 * h)
    return out


def fisher_from_projections(beam, dproj, pf, pw):
    """Fisher matrix at flux 1 from projected field derivatives.

    Parameters
    ----------
    beam : synthetic.scanner.Beam
    dproj : (k, ...) array
        ``P(d f_grain / d theta_j)``: projections of the derivatives (any trailing shape:
        slices, angles, columns).
    pf, pw : arrays of the trailing shape
        Grain and wall path lengths (voxels) where F is taken.

    Returns
    -------
    (k, k) float64 array: ``sum dT_j dT_l / T`` over every bin (times the flux: photons).
    """
    t, dtdp = _dtransmission(beam, pf, pw)
    k = dproj.shape[0]
    dT = (dtdp[None] * dproj).reshape(k, -1)
    return (dT / t.reshape(1, -1)) @ dT.T


class BeadFisher:
    """Fisher matrices of bead centres of one render plan (flux 1, voxels^-2, z y x).

    The grain and wall projections of every slice are computed once (``pour`` context: all
    beads; the wall for both contexts)."""

    def __init__(self, plan, sc):
        from synthetic._phantom import _occupancy

        self.plan, self.sc = plan, sc
        nz, ny, nx = plan.shape
        self.proj = SliceProjector(sc, ny, nx)
        n_ang, n_det = len(self.proj.angles), self.proj.n_det
        self.pf = np.empty((nz, n_ang, n_det))
        self.pw = np.zeros((nz, n_ang, n_det))
        for z0 in range(0, nz, 16):
            f, w = _occupancy(plan, z0, min(nz, z0 + 16))
            for k in range(f.shape[0]):
                self.pf[z0 + k] = self.proj.project(f[k])
                if w is not None and w[k].any():
                    self.pw[z0 + k] = self.proj.project(w[k])

    def fisher(self, i, h=0.05, context="pour"):
        """3 x 3 Fisher matrix of bead ``i``'s centre at flux 1 (voxels^-2, z y x);
        ``context`` ``"pour"`` (the other beads known) or ``"alone"`` (the bead in the
        empty tube)."""
        from synthetic.render import sphere_field

        plan = self.plan
        c = plan.centres_zyx[i]
        r = float(plan.radii[i])
        box = bead_box(c, r, plan.shape, h)
        z0, z1, y0, y1, x0, x1 = box
        d = bead_derivative_fields(c, r, box, h)
        dproj = np.stack([[self.proj.project(d[j, s], y0, x0) for s in range(z1 - z0)]
                          for j in range(3)])
        if context == "pour":
            pf = self.pf[z0:z1]
        elif context == "alone":
            f = sphere_field([c], [r], d.shape[1:], offset=(z0, y0, x0))
            pf = np.stack([self.proj.project(f[s], y0, x0) for s in range(z1 - z0)])
        else:
            raise ValueError(f"context must be 'pour' or 'alone', got {context!r}")
        return fisher_from_projections(self.sc.beam, dproj, pf, self.pw[z0:z1])


#: interior beads: centre at least this many d from every face of the volume (the "inner"
#: band of synthetic.score.score_detection, which the issue-12 numbers quote; on small_d12
#: it drops the 41 non-wall beads of the bottom layer, on the tube's floor)
MIN_FACE = 1.0


def interior_beads(plan, wall, d, min_face=MIN_FACE):
    """Indices of non-wall beads whose centre is at least ``min_face * d`` from every face."""
    from xct2kg.detect import face_distance

    face = face_distance(plan.centres_zyx, plan.shape)
    return np.flatnonzero((~np.asarray(wall, bool)) & (face >= min_face * d))


def joint_fisher(bf, unknown, h=0.05, z_range=None):
    """Fisher matrix (flux 1, voxels^-2) of the centres of the beads ``unknown`` all at once
    (3 per bead, z y x, in the order of ``unknown``): the beads are estimated together, so
    the bound of each (``diag(F^-1)``) includes what its neighbours' unknown positions cost.
    Beads not in ``unknown`` are known. ``z_range=(za, zb)``: use the data of those slices
    only (they must hold every unknown bead whole, see :func:`joint_crb`).

    Each bin couples every bead its ray crosses; F is accumulated slice by slice from the
    projected derivatives of the beads crossing the slice."""
    from synthetic.render import sphere_field

    plan = bf.plan
    nz = plan.shape[0]
    unknown = np.asarray(unknown, int)
    c = plan.centres_zyx[unknown]
    r = plan.radii[unknown]
    boxes = np.array([bead_box(ci, ri, plan.shape, h) for ci, ri in zip(c, r)])
    za, zb = (0, nz) if z_range is None else z_range
    n = len(unknown)
    F = np.zeros((3 * n, 3 * n))
    for z in range(za, zb):
        beads = np.flatnonzero((boxes[:, 0] <= z) & (boxes[:, 1] > z))
        if not beads.size:
            continue
        D = []
        for b in beads:
            _, _, y0, y1, x0, x1 = boxes[b]
            blk = (1, y1 - y0, x1 - x0)
            for j in range(3):
                e = np.zeros(3)
                e[j] = h
                df = (sphere_field([c[b] + e], [r[b]], blk, offset=(z, y0, x0),
                                   dtype=np.float64)
                      - sphere_field([c[b] - e], [r[b]], blk, offset=(z, y0, x0),
                                     dtype=np.float64))[0] / (2 * h)
                D.append(bf.proj.project(df, y0, x0).ravel() if df.any()
                         else np.zeros(bf.pf[z].size))
        t, dtdp = _dtransmission(bf.sc.beam, bf.pf[z], bf.pw[z])
        D = np.array(D) * dtdp.ravel()[None]
        cols = (3 * beads[:, None] + np.arange(3)[None]).ravel()
        F[np.ix_(cols, cols)] += (D / t.ravel()[None]) @ D.T
    return F


def joint_crb(bf, report, h=0.05, z_slab=None):
    """sqrt(CRB) at flux 1 (voxels, z y x) of the beads ``report`` with every bead centre of
    the plan unknown (all estimated together).

    ``z_slab=(za, zb)``: cheaper, still a lower bound: only the beads crossing slices
    ``[za, zb)`` are unknown (the others known), with the data of every slice those beads
    cross; ``report`` must lie inside."""
    plan = bf.plan
    nz = plan.shape[0]
    boxes = np.array([bead_box(ci, ri, plan.shape, h)
                      for ci, ri in zip(plan.centres_zyx, plan.radii)])
    if z_slab is None:
        unknown, zr = np.arange(len(plan.radii)), (0, nz)
    else:
        unknown = np.flatnonzero((boxes[:, 1] > z_slab[0]) & (boxes[:, 0] < z_slab[1]))
        zr = (int(boxes[unknown, 0].min()), int(boxes[unknown, 1].max()))
    pos = {int(u): k for k, u in enumerate(unknown)}
    missing = [int(i) for i in report if int(i) not in pos]
    if missing:
        raise ValueError(f"beads {missing[:5]} are not among the unknowns of the slab")
    F = joint_fisher(bf, unknown, h, zr)
    cov = np.linalg.inv(F)
    k = np.array([pos[int(i)] for i in report])
    cols = 3 * k[:, None] + np.arange(3)[None]
    return np.sqrt(np.diag(cov)[cols]), len(unknown)


def crb_table(bf, idx, h=0.05, contexts=("alone", "pour")):
    """Per-bead sqrt(CRB) at flux 1 (voxels, z y x) for each context: ``{ctx: (n, 3)}``."""
    return {ctx: np.array([np.sqrt(np.diag(np.linalg.inv(bf.fisher(int(i), h, ctx))))
                           for i in idx]) for ctx in contexts}


def _read_xyz(path):
    import csv

    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    zyx = np.array([[float(r["z"]), float(r["y"]), float(r["x"])] for r in rows])
    wall = np.array([int(float(r.get("wall", 0) or 0)) for r in rows], bool)
    return zyx, wall


def centre_errors(det_csv, truth_csv, shape, d, match=0.25, min_face=MIN_FACE):
    """Errors (voxels, z y x) of the interior non-wall beads: truth rows with ``wall == 0``
    whose centre is at least ``min_face * d`` from every face, matched to the nearest
    detection within ``match * d``. Returns ``(errors (n, 3), truth index (n,), n_needed)``."""
    from scipy.spatial import cKDTree

    from xct2kg.detect import face_distance

    det, _ = _read_xyz(det_csv)
    truth, wall = _read_xyz(truth_csv)
    need = (~wall) & (face_distance(truth, shape) >= min_face * d)
    dist, j = cKDTree(det).query(truth[need])
    ok = dist < match * d
    ti = np.flatnonzero(need)[ok]
    return det[j[ok]] - truth[ti], ti, int(need.sum())


def score_runs(truth_csv, shape, d, runs, reference=None, min_face=MIN_FACE):
    """RMS centre errors (in d) of detection tables ``runs`` ``{label: det.csv}``; with a
    ``reference`` label (the noise-free scan), also the RMS of the per-bead difference to
    it (the error the photon noise adds)."""
    errs = {k: centre_errors(v, truth_csv, shape, d, min_face=min_face)
            for k, v in runs.items()}
    out = {}
    for k, (e, ti, need) in errs.items():
        rec = {"n_needed": need, "n_matched": int(len(ti)),
               "rms3d_d": float(np.sqrt((e ** 2).sum(axis=1).mean()) / d),
               "rms_per_axis_d_zyx": (np.sqrt((e ** 2).mean(axis=0)) / d).tolist(),
               "mean_per_axis_d_zyx": (e.mean(axis=0) / d).tolist()}
        if reference is not None and k != reference:
            e0, t0, _ = errs[reference]
            common, a, b = np.intersect1d(ti, t0, return_indices=True)
            dn = e[a] - e0[b]
            rec["noise_part_rms3d_d"] = float(np.sqrt((dn ** 2).sum(axis=1).mean()) / d)
            rec["noise_part_rms_per_axis_d_zyx"] = (np.sqrt((dn ** 2).mean(axis=0))
                                                    / d).tolist()
        out[k] = rec
    return out


def noise_against_bound(truth_csv, shape, d, runs, reference, crb_rec, centre_yx, r_tube,
                        min_face=MIN_FACE):
    """Per run ``{flux: det.csv}``: the RMS (in d) of the per-bead error the noise adds
    (run minus the noise-free ``reference`` run, same beads) against sqrt(mean CRB) of the
    same beads (``crb_rec``: a ``--json`` record with ``bead_index`` and ``pour``), overall
    and in bins of the distance from the tube axis."""
    bi = np.asarray(crb_rec["bead_index"])
    s1 = np.asarray(crb_rec["pour"]["per_bead_flux1_voxels"])
    pos = {int(k): j for j, k in enumerate(bi)}
    truth, _ = _read_xyz(truth_csv)
    rr = np.hypot(truth[:, 1] - centre_yx[0], truth[:, 2] - centre_yx[1]) / r_tube
    e0, t0, _ = centre_errors(runs[reference], truth_csv, shape, d, min_face=min_face)
    out = {}
    for flux, path in runs.items():
        if flux == reference:
            continue
        e, ti, _ = centre_errors(path, truth_csv, shape, d, min_face=min_face)
        com, a, b = np.intersect1d(ti, t0, return_indices=True)
        keep = np.array([int(k) in pos for k in com], bool)
        com, dn = com[keep], (e[a] - e0[b])[keep]
        sb = s1[[pos[int(k)] for k in com]] / np.sqrt(float(flux))
        rows = {}
        for lo, hi in ((0.0, 1.1), (0.0, 0.3), (0.3, 0.6), (0.6, 0.8), (0.8, 1.1)):
            m = (rr[com] >= lo) & (rr[com] < hi)
            rows[f"r/R {lo:.1f}-{hi:.1f}"] = {
                "n": int(m.sum()),
                "noise_rms3d_d": float(np.sqrt((dn[m] ** 2).sum(1).mean()) / d),
                "bound_rms3d_d": float(np.sqrt((sb[m] ** 2).sum(1).mean()) / d),
                "ratio_per_axis_zyx": np.sqrt((dn[m] ** 2).mean(0)
                                              / (sb[m] ** 2).mean(0)).tolist()}
            rows[f"r/R {lo:.1f}-{hi:.1f}"]["ratio"] = (
                rows[f"r/R {lo:.1f}-{hi:.1f}"]["noise_rms3d_d"]
                / rows[f"r/R {lo:.1f}-{hi:.1f}"]["bound_rms3d_d"])
        out[flux] = rows
    return out


def _plan_and_scanner(packing_path, vpd, margin=2.0, hardening=3.5, transmission=0.25,
                      wall_attenuation=0.4):
    """The make_ct_scans COMMON settings: plan and scanner (flux irrelevant here)."""
    from synthetic.render import plan_render
    from synthetic.scanner import Scanner, beam_for_transmission
    from xct2kg.packing import load_packing

    pk = load_packing(packing_path)
    plan = plan_render(pk, vpd, margin=margin)
    beam = beam_for_transmission(plan, transmission, hardening, wall_attenuation)
    sc = Scanner(beam, flux=1000.0, gain_error=0.003, detector_blur=0.5, filter="hann")
    return pk, plan, sc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packing", required=True, help="the DEM pour (dem_small.csv)")
    ap.add_argument("--vpd", type=float, nargs="+", default=[12.0, 20.0])
    ap.add_argument("--margin", type=float, default=2.0)
    ap.add_argument("--n-beads", type=int, default=60,
                    help="interior beads sampled (spread over the pour; 0: all)")
    ap.add_argument("--min-face", type=float, default=MIN_FACE,
                    help="interior: centres at least this many d from every face")
    ap.add_argument("--contexts", nargs="+", default=["alone", "pour"],
                    choices=["alone", "pour"])
    ap.add_argument("--fluxes", type=float, nargs="+", default=[1000.0, 4000.0, 1e4, 16000.0])
    ap.add_argument("--h", type=float, nargs="+", default=[0.2, 0.1, 0.05, 0.025])
    ap.add_argument("--joint-slab", type=int, nargs=2, metavar=("Z0", "Z1"),
                    help="also the joint bound (every bead crossing slices [Z0, Z1) unknown) "
                         "of up to 10 interior beads centred in the slab, against their "
                         "single-bead bound (d = 12: ~5 CPU minutes for 20 slices)")
    ap.add_argument("--json", help="write the table here")
    ap.add_argument("--score", nargs="+", metavar="LABEL=DET.csv",
                    help="score detection tables instead (interior non-wall beads)")
    ap.add_argument("--truth", help="truth csv of the scans (with --score)")
    ap.add_argument("--reference", help="label of the noise-free run (with --score)")
    ap.add_argument("--crb", help="with --score and --reference: a --json output of this "
                                  "script whose per-bead bound the noise part is set against "
                                  "(the run labels are then the fluxes: 0=det0.csv "
                                  "1000=det1000.csv ...)")
    args = ap.parse_args(argv)
    if args.score:
        _, plan, _ = _plan_and_scanner(args.packing, args.vpd[0], args.margin)
        runs = dict(a.split("=", 1) for a in args.score)
        res = score_runs(args.truth, plan.shape, args.vpd[0], runs, args.reference,
                         args.min_face)
        for k, v in res.items():
            extra = (f", noise part {v['noise_part_rms3d_d']:.5f} d (z y x "
                     + " ".join(f"{x:.5f}" for x in v["noise_part_rms_per_axis_d_zyx"]) + ")"
                     if "noise_part_rms3d_d" in v else "")
            print(f"{k:>10}: {v['n_matched']}/{v['n_needed']} beads, RMS 3-D "
                  f"{v['rms3d_d']:.5f} d (z y x "
                  + " ".join(f"{x:.5f}" for x in v["rms_per_axis_d_zyx"]) + ")" + extra)
        if args.crb and args.reference:
            with open(args.crb) as fh:
                crb_rec = json.load(fh)[f"d{args.vpd[0]:g}"]
            cyl = plan.container
            cmp = noise_against_bound(args.truth, plan.shape, args.vpd[0], runs,
                                      args.reference, crb_rec, cyl["center_yx"], cyl["r_in"],
                                      args.min_face)
            for flux, rows in cmp.items():
                print(f"flux {flux}: noise part against the bound (pour, neighbours known)")
                for name, v in rows.items():
                    print(f"   {name} n {v['n']:3d}: noise {v['noise_rms3d_d']:.5f} d, bound "
                          f"{v['bound_rms3d_d']:.5f} d, ratio {v['ratio']:.3f} (z y x "
                          + " ".join(f"{x:.3f}" for x in v["ratio_per_axis_zyx"]) + ")")
            res["noise_against_bound"] = cmp
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(res, fh, indent=1)
        return 0
    res = {}
    for vpd in args.vpd:
        t0 = time.process_time()
        pk, plan, sc = _plan_and_scanner(args.packing, vpd, args.margin)
        wall = np.asarray(plan.packing.wall if getattr(plan.packing, "wall", None) is not None
                          else np.zeros(len(plan.radii), bool))
        if wall.size != len(plan.radii):  # periodic images or a crop: match by position
            raise SystemExit("wall flags do not match the rendered beads")
        idx = interior_beads(plan, wall, vpd, args.min_face)
        n_pick = len(idx) if args.n_beads <= 0 else min(args.n_beads, len(idx))
        pick = idx[np.linspace(0, len(idx) - 1, n_pick).astype(int)]
        # convergence in h on three beads
        bf = BeadFisher(plan, sc)
        conv = {h: [np.sqrt(np.diag(np.linalg.inv(bf.fisher(int(i), h, "pour")))).tolist()
                    for i in pick[:3]] for h in args.h}
        tab = crb_table(bf, pick, 0.05, tuple(args.contexts))
        rec = {"vpd": vpd, "shape_zyx": list(plan.shape), "n_interior": int(len(idx)),
               "n_sampled": int(len(pick)), "beam": sc.beam.to_json(),
               "h_convergence_voxels_flux1": {str(k): v for k, v in conv.items()},
               "cpu_s": None}
        # radial position of the sampled beads (the info falls towards the axis)
        cyl = plan.container
        rad = np.hypot(plan.centres_zyx[pick, 1] - cyl["center_yx"][0],
                       plan.centres_zyx[pick, 2] - cyl["center_yx"][1]) / cyl["r_in"]
        rec["r_over_Rtube"] = rad.tolist()
        rec["bead_index"] = pick.tolist()  # rows of the plan's beads = rows of truth.csv
        for ctx, s1 in tab.items():
            rec[ctx] = {"per_bead_flux1_voxels": s1.tolist()}
            for flux in args.fluxes:
                s = s1 / np.sqrt(flux) / vpd  # in d
                rms_axis = np.sqrt((s ** 2).mean(axis=0))
                rec[ctx][f"flux{flux:g}"] = {
                    "rms_per_axis_d_zyx": rms_axis.tolist(),
                    "rms3d_d": float(np.sqrt((s ** 2).sum(axis=1).mean())),
                }
        if args.joint_slab:
            za, zb = args.joint_slab
            zc = plan.centres_zyx[idx, 0]
            rep = idx[(zc > za) & (zc < zb)][:10]
            joint, n_unknown = joint_crb(bf, rep, 0.05, (za, zb))
            single = np.array([np.sqrt(np.diag(np.linalg.inv(bf.fisher(int(i)))))
                               for i in rep])
            ratio = float(np.sqrt((joint ** 2).sum(1).mean() / (single ** 2).sum(1).mean()))
            rec["joint_slab"] = {"slab": [za, zb], "n_unknown": n_unknown,
                                 "beads": rep.tolist(), "joint_flux1_voxels": joint.tolist(),
                                 "single_flux1_voxels": single.tolist(),
                                 "ratio_rms3d_joint_over_single": ratio}
            print(f"  joint bound over {n_unknown} unknown beads (slab {za}-{zb}): "
                  f"{ratio:.3f} x the single-bead bound (3-D, {len(rep)} beads)")
        rec["cpu_s"] = time.process_time() - t0
        res[f"d{vpd:g}"] = rec
        print(f"\nd = {vpd:g}: {len(pick)} of {len(idx)} interior beads, shape {plan.shape}, "
              f"cpu {rec['cpu_s']:.0f} s")
        print("  h convergence (bead 0, pour, sqrt CRB at flux 1, voxels z y x):")
        for h, v in conv.items():
            print(f"    h = {h:<6g} " + " ".join(f"{x:.5f}" for x in v[0]))
        for ctx in tab:
            for flux in args.fluxes:
                q = rec[ctx][f"flux{flux:g}"]
                print(f"  {ctx:5s} flux {flux:>7g}: sqrt CRB per axis (z y x) "
                      + " ".join(f"{x:.5f}" for x in q["rms_per_axis_d_zyx"])
                      + f" d, 3-D {q['rms3d_d']:.5f} d")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
