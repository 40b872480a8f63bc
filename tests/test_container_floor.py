"""Beads resting on the container's floor and the tube's glued wall beads (issue 12).

The renderer draws the container one bead radius beyond the domain that bounds the centres
(``synthetic._phantom.plan_render``), so beads touch the floor and the tube, as in a
scanner, and never overlap them. Here: a small noise-free CT scan of beads in a PMMA tube,
the bottom ones lowered onto the floor, against its truth: the beads on the floor are
found about as well as the rest, without a z bias of their own.

Until stop 22 the floor was drawn through the DEM floor beads' centres, so the loose bottom
beads sank up to 0.33 d into it, and a floor model (``containermodel``: the floor as a
grey phase hidden by the beads) was built for them. On this scan, beads resting on the
floor, that model moved them down by 0.0048 d (RMS 0.00487 d against 0.00184 d with the
floor masked); it was removed.
"""


import numpy as np
from scipy.spatial import cKDTree

from xct2kg.detect import detect

from ._common import random_beads_in_tube

D = 10.0


def _floor_scan():
    """Random beads (d = 10 voxels) in a PMMA tube with a floor, the bottom ones lowered onto
    the floor's top (centres 0.5 d above it, where they touch no other bead), scanned
    noise-free (parallel beam, beam hardening, detector blur, Hann FBP, zero outside the
    circle). The domain bounds the centres, so the renderer draws the tube's inner surface at
    3.2 d and the floor's top at z = 0."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing

    rng = np.random.default_rng(3)
    pos = random_beads_in_tube(rng, 3.2, 3.0)
    for i in np.flatnonzero(pos[:, 2] < 0.9):
        q = pos[i].copy()
        q[2] = 0.5
        if np.min(np.sum((np.delete(pos, i, axis=0) - q) ** 2, axis=1)) >= 1.0:
            pos[i] = q
    pk = Packing(pos, 0.5, Cylinder((0.0, 0.0), 2.7, 0.5, 3.0), units="mm", diameter=1.0)
    plan = R.plan_render(pk, D, wall_thickness=0.3, margin=8.0)
    sc = S.Scanner(S.Beam.two_energy(0.02, 3.0), flux=None, gain_error=0.0,
                   detector_blur=0.5, filter="hann")
    return S.scan(plan, sc, seed=5), np.asarray(plan.truth_xyz)[:, ::-1], plan.container


#: measured on this scan (beam hardening auto, three passes, anisotropic point spread): the
#: 16 beads on the floor 0.00184 d (z bias +0.00147 d), the 27 others (all but those
#: touching the tube) 0.00107 d, diameter -0.08 %. The bounds leave ~25 % margin; the
#: removed floor model gave 0.00487 d and a z bias of -0.00477 d.
MAX_FLOOR_OVER_REST = 2.2
MAX_FLOOR_Z_BIAS = 0.002  # d
MAX_DIAMETER_ERROR = 0.002  # relative


def test_beads_resting_on_the_floor():
    vol, truth, cont = _floor_scan()
    zin = cont["z_in"]
    cy, cx = cont["center_yx"]
    assert zin == 10.5 and cont["r_in"] == 32.0  # the container a bead radius out
    floor = truth[:, 0] - zin < 0.55 * D
    rest = ~floor & (np.hypot(truth[:, 1] - cy, truth[:, 2] - cx) < cont["r_in"] - 0.55 * D)
    assert floor.sum() >= 10 and rest.sum() >= 20
    det = detect(vol, D, beam_hardening="auto", psf="anisotropic", fbp_filter="hann")
    c = det.centres[det.inside]
    dist, j = cKDTree(c).query(truth)
    assert (dist < 0.25 * D).all() and len(c) == len(truth)  # every bead, no false grain
    e = (c[j] - truth) / D

    def rms(m):
        return float(np.sqrt((e[m] ** 2).sum(axis=1).mean()))

    print(f"\nfloor beads {rms(floor):.5f} d (z bias {e[floor, 0].mean():+.5f} d), rest "
          f"{rms(rest):.5f} d, diameter {100 * (det.diameter / D - 1):+.3f} %")
    assert det.info["beam_hardening"]["applied"]
    assert rms(floor) < MAX_FLOOR_OVER_REST * rms(rest)
    assert abs(e[floor, 0].mean()) < MAX_FLOOR_Z_BIAS
    assert abs(det.diameter / D - 1) < MAX_DIAMETER_ERROR
