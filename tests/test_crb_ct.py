"""The Cramer-Rao bound of bead centres on simulated CT scans (benchmarks/crb_ct.py).

Checked against an estimator that reaches it (the maximum-likelihood shift of a disc from
Poisson counts, whose variance tends to the bound), the white-noise limit done by hand, the
projector's window trick against whole-slice projections, the convergence of the central
differences, and the joint bound of several beads against the single-bead one.
"""

import importlib.util
import types
from pathlib import Path

import numpy as np
import pytest

from synthetic.render import sphere_field
from synthetic.scanner import Beam, Scanner

_spec = importlib.util.spec_from_file_location(
    "crb_ct", Path(__file__).resolve().parents[1] / "benchmarks" / "crb_ct.py")
C = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(C)

#: MLE variance over the bound: 400 draws give the variance to +-7 % (one sigma); 0.25
#: leaves 3.5 sigma
TOL_MLE = 0.25


def _slice_case(n=40, r=6.0, c=(0.0, 19.3, 20.1), beam=None):
    sc = Scanner(beam or Beam.two_energy(0.05, 3.5), n_angles=64)
    proj = C.SliceProjector(sc, n, n)
    return sc, proj, np.array(c), r, (1, n, n)


def test_window_projection_equals_the_whole_slice():
    sc, proj, c, r, shape = _slice_case()
    box = C.bead_box(c, r, shape)
    z0, z1, y0, y1, x0, x1 = box
    f = sphere_field([c], [r], (1, y1 - y0, x1 - x0), offset=(0, y0, x0))[0]
    full = np.zeros(shape[1:])
    full[y0:y1, x0:x1] = f
    a, b = proj.project(full), proj.project(f, y0, x0)
    assert np.abs(a - b).max() < 1e-4 * np.abs(a).max()  # float32 sums in another order


def test_fisher_converges_in_h():
    sc, proj, c, r, shape = _slice_case()
    F = {}
    for h in (0.1, 0.05, 0.025):
        box = C.bead_box(c, r, shape, h)
        d = C.bead_derivative_fields(c, r, box, h)[:, 0]
        dp = np.stack([proj.project(d[j], box[2], box[4]) for j in range(3)])
        f = sphere_field([c], [r], (1,) + d.shape[1:], offset=(0, box[2], box[4]))[0]
        F[h] = C.fisher_from_projections(sc.beam, dp[1:], proj.project(f, box[2], box[4]),
                                         0.0)
    crb = {h: np.sqrt(np.diag(np.linalg.inv(v))) for h, v in F.items()}
    # the bound (voxels, y x) to 0.5 % at h = 0.05 and 2 % at h = 0.1 against h = 0.025
    assert crb[0.05] == pytest.approx(crb[0.025], rel=0.005)
    assert crb[0.1] == pytest.approx(crb[0.025], rel=0.02)


def test_white_noise_limit_by_hand():
    """A weak monochromatic beam: lambda ~ flux, the Poisson bound is the white-noise one,
    1 / (flux mu^2 sum (dP/dx)^2), with dP/dx from whole-slice projections of the shifted
    disc (no window, no derivative field)."""
    mu = 1e-5
    sc, proj, c, r, shape = _slice_case(beam=Beam.monochromatic(mu))
    box = C.bead_box(c, r, shape)
    d = C.bead_derivative_fields(c, r, box)[:, 0]
    dp = proj.project(d[2], box[2], box[4])[None]
    f = sphere_field([c], [r], (1,) + d.shape[1:], offset=(0, box[2], box[4]))[0]
    F = C.fisher_from_projections(sc.beam, dp, proj.project(f, box[2], box[4]), 0.0)[0, 0]
    h = 0.05
    e = np.array([0.0, 0.0, h])
    pp = proj.project(sphere_field([c + e], [r], shape)[0])
    pm = proj.project(sphere_field([c - e], [r], shape)[0])
    white = mu * mu * (((pp - pm) / (2 * h)) ** 2).sum()
    assert F == pytest.approx(white, rel=1e-3)


def test_maximum_likelihood_reaches_the_bound():
    """The ML shift of a disc along x from Poisson counts (likelihood on a grid of shifts,
    parabola through the best three) has a variance that tends to the bound; at this flux
    its spread is ~0.06 voxel, where the model is linear enough."""
    flux = 300.0
    sc, proj, c, r, shape = _slice_case()
    box = C.bead_box(c, r, shape)
    d = C.bead_derivative_fields(c, r, box)[:, 0]
    f0 = sphere_field([c], [r], (1,) + d.shape[1:], offset=(0, box[2], box[4]))[0]
    F = flux * C.fisher_from_projections(sc.beam, proj.project(d[2], box[2], box[4])[None],
                                         proj.project(f0, box[2], box[4]), 0.0)[0, 0]
    bound = 1.0 / F
    grid = np.linspace(-0.4, 0.4, 81)
    lam = np.array([flux * sc.beam.transmission(proj.project(
        sphere_field([c + [0.0, 0.0, s]], [r], shape)[0])).ravel() for s in grid])
    rng = np.random.default_rng(7)
    n = rng.poisson(lam[40], size=(400, lam.shape[1])).astype(np.float64)
    ll = n @ np.log(lam).T - lam.sum(axis=1)[None]  # (draws, grid)
    k = np.clip(ll.argmax(axis=1), 1, len(grid) - 2)
    rows = np.arange(len(k))
    a, b, cc = ll[rows, k - 1], ll[rows, k], ll[rows, k + 1]
    est = grid[k] + (grid[1] - grid[0]) * 0.5 * (a - cc) / (a - 2 * b + cc)
    assert np.all((k > 1) & (k < len(grid) - 2))  # no estimate at the grid's ends
    assert abs(est.var() / bound - 1.0) < TOL_MLE, (est.var(), bound)


def test_joint_bound_of_touching_beads_exceeds_the_single_one():
    """Two touching beads in one plan: alone in the joint fit, each one's bound equals the
    single-bead bound; estimated together (the other unknown), it can only grow, most along
    the contact axis (x here); flux scaling: F is per photon."""
    c = np.array([[10.0, 15.2, 11.1], [10.3, 15.0, 23.0]])
    plan = types.SimpleNamespace(centres_zyx=c, radii=np.array([6.0, 6.0]),
                                 shape=(21, 30, 34), container=None)
    sc = Scanner(Beam.two_energy(0.05, 3.5), n_angles=48)
    bf = C.BeadFisher(plan, sc)
    single = np.sqrt(np.diag(np.linalg.inv(bf.fisher(0))))
    one = np.sqrt(np.diag(np.linalg.inv(C.joint_fisher(bf, [0]))))
    assert one == pytest.approx(single, rel=1e-9)
    both, n = C.joint_crb(bf, [0, 1])
    assert n == 2
    assert np.all(both[0] >= single * (1 - 1e-9))
    assert (both[0][2] / single[2]) > (both[0][0] / single[0])
