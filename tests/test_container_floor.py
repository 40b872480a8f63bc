"""The container's floor as a grey phase of the model (issue 12, :mod:`.containermodel`).

The DEM pours are rendered with the floor plate's top at the frozen floor beads' centres,
so the loose beads that fall between them sink into the plate (up to 0.33 d on pour_d12).
The detector masked the floor, and those beads lost their lower edge: on the noise-free
pour_d12 rescan the bottom layer's centre RMS was 0.0041 d against 0.0012 d in the bulk.
Here: the levels and the mapping against an image built from the model itself, and a small
tube scan whose bottom beads sink into the floor, against its truth.
"""


import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.detect import detect, render_model
from xct2kg.detect.container import Container
from xct2kg.detect.containermodel import (_radial, _step, apply_container_levels,
                                          container_levels)

from ._common import random_beads_in_tube

D = 10.0


def test_floor_level_and_mapping_on_the_model_image():
    """An image that is the model ``b + (a - b) S + L (1 - S)`` (floor level 0.4 in slices
    0-7 under a floor top at 7.5, beads sunk into it): the fitted levels are the true ones
    and the mapped image is the plain sphere model, to float32 rounding."""
    shape = (40, 64, 64)
    cy, cx, r_in, r_out = 31.5, 31.5, 26.0, 29.0
    rng = np.random.default_rng(2)
    cen = np.c_[rng.uniform(8.0, 12.0, 6), rng.uniform(18, 45, 6), rng.uniform(18, 45, 6)]
    s, b, a = 1.05, 0.02, 0.97
    S = render_model(shape, cen, 4.5, s)
    rho = _radial(shape[1], shape[2], cy, cx)
    prof = np.zeros(shape[0])
    prof[:8] = 0.4
    prof[8] = 0.13  # the floor's blurred step in the first slice above it
    L = prof[:, None, None] * _step(rho, r_in, s)[None]
    img = (b + (a - b) * S + L * (1.0 - S)).astype(np.float32)
    cont = Container(center_yx=(cy, cx), radius=r_in, outer_radius=r_out, z_min=7.5,
                     z_max=39.5, floor_found=True, radius_rms=0.0, n_edge_points=180)
    lev = container_levels(img, S, cont, (b, a), s)
    assert lev["floor"][:9] == pytest.approx(prof[:9], abs=2e-4)
    assert not lev["floor"][9:].any()
    apply_container_levels(img, lev, (b, a))
    assert np.abs(img - (b + (a - b) * S)).max() < 2e-4
    # no floor found: nothing to model
    no = Container(center_yx=(cy, cx), radius=r_in, outer_radius=r_out, z_min=-0.5,
                   z_max=39.5, floor_found=False, radius_rms=0.0, n_edge_points=180)
    assert container_levels(img, S, no, (b, a), s) is None


def _sunk_scan():
    """Random beads (d = 10 voxels) in a PMMA tube with a floor, the bottom ones lowered to
    centres 0.1-0.45 d above the floor's top (sunk 0.05-0.4 d into it, where they touch no
    other bead), scanned noise-free (parallel beam, beam hardening, detector blur, Hann
    FBP, zero outside the circle)."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing

    rng = np.random.default_rng(3)
    pos = random_beads_in_tube(rng, 3.2, 3.0)
    for i in np.flatnonzero(pos[:, 2] < 0.75):
        q = pos[i].copy()
        q[2] = rng.uniform(0.1, 0.45)
        if np.min(np.sum((np.delete(pos, i, axis=0) - q) ** 2, axis=1)) >= 1.0:
            pos[i] = q
    pk = Packing(pos, 0.5, Cylinder((0.0, 0.0), 3.2, 0.0, 3.0), units="mm", diameter=1.0)
    plan = R.plan_render(pk, D, wall_thickness=0.3, margin=8.0)
    sc = S.Scanner(S.Beam.two_energy(0.02, 3.0), flux=None, gain_error=0.0,
                   detector_blur=0.5, filter="hann")
    return S.scan(plan, sc, seed=5), np.asarray(plan.truth_xyz)[:, ::-1], plan.container


#: measured on this scan (container_model off -> on, with the beam-hardening basis' detector
#: rows term): sunk beads' 3-D RMS 0.00422 -> 0.00345 d, their z RMS 0.00377 -> 0.00219 d;
#: the 29 beads clear of wall and floor 0.00132 -> 0.00126 d; diameter +0.38 % -> +0.28 %
#: (without the rows term: 0.00412 -> 0.00319, 0.00368 -> 0.00187, 0.00118 -> 0.00112 d,
#: +0.25 % -> +0.13 %). The bounds leave ~10 % margin; the diameter must not get worse.
MAX_SUNK_RATIO = 0.9
MAX_SUNK_Z_RATIO = 0.7
MAX_REST_RATIO = 1.05


def test_floor_model_on_beads_sunk_into_the_floor():
    vol, truth, cont = _sunk_scan()
    zin = cont["z_in"]
    cy, cx = cont["center_yx"]
    sunk = truth[:, 0] - zin < 0.5 * D
    rest = ~sunk & (np.hypot(truth[:, 1] - cy, truth[:, 2] - cx) < cont["r_in"] - 0.55 * D)
    assert sunk.sum() >= 10 and rest.sum() >= 20
    out = {}
    for cm in (False, True):
        det = detect(vol, D, beam_hardening="auto", psf="anisotropic", fbp_filter="hann",
                     container_model=cm)
        c = det.centres[det.inside]
        dist, j = cKDTree(c).query(truth)
        assert (dist < 0.25 * D).all()
        e = c[j] - truth

        def rms(m, e=e):
            return float(np.sqrt((e[m] ** 2).sum(axis=1).mean())) / D

        out[cm] = (rms(sunk), float(np.sqrt((e[sunk, 0] ** 2).mean())) / D, rms(rest),
                   det.diameter / D - 1.0, det.info.get("container_model"))
        print(f"\ncontainer_model {cm}: sunk {out[cm][0]:.5f} d (z {out[cm][1]:.5f}), "
              f"rest {out[cm][2]:.5f} d, diameter {100 * out[cm][3]:+.3f} %")
    assert out[False][4] is None
    info = out[True][4]
    assert info["container"]["z_min"] == pytest.approx(zin, abs=0.5)
    assert 0.2 < info["floor_level"] < 0.6  # PMMA: ~0.4 of the glass contrast
    assert out[True][0] < MAX_SUNK_RATIO * out[False][0]
    assert out[True][1] < MAX_SUNK_Z_RATIO * out[False][1]
    assert out[True][2] < MAX_REST_RATIO * out[False][2]
    assert abs(out[True][3]) <= abs(out[False][3])


def test_floor_model_only_on_ct_scans():
    """Without the beam-hardening path (an ordinary render's default) nothing changes."""
    vol, _, _ = _sunk_scan()
    a = detect(vol, D)
    b = detect(vol, D, container_model=False)
    assert "container_model" not in a.info
    assert np.array_equal(a.centres, b.centres) and a.diameter == b.diameter
