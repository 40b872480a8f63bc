"""Shared test helpers: reference data, independent computations, synthetic detection cases
and their scoring (fixtures stay in ``conftest.py``).

Tolerances used by several test files are named here with the reason they are what they are.
"""

from pathlib import Path

import numpy as np

import xct2kg

DATA = Path(xct2kg.__file__).parent / "data"
REFERENCE_XYZD = DATA / "baranau_ls_N10000.xyzd"

# ----------------------------------------------------------------------------- tolerances
#: 3-D RMS centre error (d) for grains >= d inside, d = 20, blur 1, SNR 10: the README row
#: (0.00088 d at 192^3) and 1.2x the isolated-sphere Cramer-Rao bound (0.00082 d).
TOL_RMS_D20_BLUR1_SNR10 = 0.0010
#: the same for grains 0.5 - 1 d from a face: fewer neighbours constrain them (~1.5x the bulk).
TOL_RMS_BAND_D20_BLUR1_SNR10 = 0.003
#: d = 20, blur 2, SNR 3: the README row 0.0054 d (1.4x the Cramer-Rao bound 0.0039 d).
TOL_RMS_D20_BLUR2_SNR3 = 0.0060
#: d = 10, blur 1, SNR 10: the README row 0.0054 d (1.6x the Cramer-Rao bound 0.0034 d).
TOL_RMS_D10_BLUR1_SNR10 = 0.0060
#: fitted diameter, relative: the README's "within 0.03 %" at d = 20, with a 3x margin.
TOL_DIAMETER_D20 = 1e-3


def periodic_volumes_by_qhull(pos, L, pad=3.0):
    """Independent periodic Voronoi volumes: scipy/qhull on the points plus their images."""
    from scipy.spatial import ConvexHull, Voronoi

    n = len(pos)
    shifts = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1)
                       for k in (-1, 0, 1)]) * L
    allp = (pos[None] + shifts[:, None]).reshape(-1, 3)
    keep = np.flatnonzero(np.all((allp > -pad) & (allp < L + pad), axis=1))
    vor = Voronoi(allp[keep])
    where = {g: i for i, g in enumerate(keep)}
    centre = int(np.flatnonzero((shifts == 0).all(axis=1))[0]) * n
    out = np.empty(n)
    for i in range(n):
        region = vor.regions[vor.point_region[where[centre + i]]]
        out[i] = ConvexHull(vor.vertices[region]).volume
    return out


def reference_touching(pk=None):
    """The embedded Baranau LS packing with every radius set to half the minimum pair
    distance (touching spheres), diameter that distance."""
    from xct2kg.packing import read_xyzd

    pk = read_xyzd(REFERENCE_XYZD) if pk is None else pk
    dmin = pk.min_pair_distance()
    return pk.replace(radii=np.full(pk.n, 0.5 * dmin), diameter=dmin)


def make_case(size, diameter, blur, snr, seed=1, offset=(0.37, 1.71, 2.93)):
    """Render a size^3 crop of the LS packing; return (volume float32, truth z, y, x).

    Truth holds every rendered sphere within a diameter of the volume (cut ones included).
    """
    from synthetic.render import Imaging, plan_render, render, truth_packing

    pk = reference_touching()
    dmin = float(pk.diameter)
    lo = np.asarray(offset, float)
    plan = plan_render(pk, voxels_per_diameter=diameter,
                       crop=(lo, lo + size * dmin / diameter))
    vol = render(plan, imaging=Imaging(blur=blur, snr=snr, dtype="float32"), seed=seed)
    zyx = np.asarray(truth_packing(plan).positions)[:, ::-1]
    near = np.all((zyx > -diameter) & (zyx < np.array(vol.shape) + diameter), axis=1)
    return vol, zyx[near]


def evaluate(det, truth, shape, d):
    """Score a detection with :func:`synthetic.score.score_detection`: missed grains (of
    those >= d/2 inside), false positives and the 3-D RMS errors (d) by band."""
    from synthetic.score import score_detection

    r = score_detection(det.centres[det.inside], truth, shape, d)
    return {"missed": r["n_needed"] - r["n_found"], "n_needed": r["n_needed"],
            "false_pos": r["false_pos"], "inner": r["rms3d_inner"], "n_inner": r["n_inner"],
            "band": r["rms3d_band"], "n_band": r["n_band"]}


def random_beads_in_tube(rng, radius, height, tries=20000):
    """Random sequential placement of unit-diameter beads in an upright tube.

    Up to ``tries`` candidate centres, uniform in the tube of ``radius`` (bead diameters)
    and ``height`` above its floor at z = 0, each kept if it lies a radius inside the wall,
    floor and top and touches no bead already kept. Returns centres ``(n, 3)`` as
    (x, y, z) in bead diameters. A small DEM-free bounded packing for scanner tests.
    """
    pts = []
    for _ in range(tries):
        p = np.r_[rng.uniform(-radius + 0.5, radius - 0.5, 2), rng.uniform(0.5, height - 0.5)]
        if np.hypot(p[0], p[1]) > radius - 0.5:
            continue
        if all(np.sum((p - q) ** 2) >= 1.0 for q in pts):
            pts.append(p)
    return np.array(pts)
