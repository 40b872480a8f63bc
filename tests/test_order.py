"""Steinhardt q6 and crystal-like beads (xct2kg.order) against lattices, LS glass and freud."""

import numpy as np
import pytest

from xct2kg.errors import InputError
from xct2kg.order import (
    Q6_FCC,
    Q6_HCP,
    bond_order,
    crystallinity,
    fcc_lattice,
    hcp_lattice,
)
from xct2kg.packing import Packing, PeriodicBox

TOL_Q6 = 1e-4      # exact lattices: q6 is an exact number (rounding of the constants only)
TOL_FREUD = 1e-4   # freud computes in float32: ~1e-6 relative, with a margin


def test_fcc_is_all_crystal_with_q6_0575():
    pos, box = fcc_lattice(4)
    r = bond_order(pos, 1.2, box)
    assert np.all(r.n_neighbours == 12)
    assert np.allclose(r.ql, Q6_FCC, atol=TOL_Q6)
    assert abs(Q6_FCC - 0.5745) < 1e-4  # the literature value
    assert r.crystal_fraction == 1.0 and np.all(r.n_bonds == 12)


def test_hcp_q6_0485_and_crystal():
    pos, box = hcp_lattice(4, 3, 3)
    r = bond_order(pos, 1.2, box)
    assert np.all(r.n_neighbours == 12)
    assert np.allclose(r.ql, Q6_HCP, atol=TOL_Q6)
    assert abs(Q6_HCP - 0.4848) < 1e-4
    assert r.crystal_fraction == 1.0


def test_rotation_and_translation_invariance():
    pos, _ = fcc_lattice(3)
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    # an open cluster, rotated: the inner beads keep q6 = fcc
    r0 = bond_order(pos, 1.2)
    r1 = bond_order(pos @ q.T + 5.0, 1.2)
    assert np.allclose(r0.ql, r1.ql, atol=1e-10)
    assert np.array_equal(r0.n_bonds, r1.n_bonds)
    inner = r0.n_neighbours == 12
    assert inner.any() and np.allclose(r0.ql[inner], Q6_FCC, atol=TOL_Q6)


def test_thermal_fcc_stays_crystal_random_gas_does_not():
    rng = np.random.default_rng(1)
    pos, box = fcc_lattice(5)
    noisy = np.mod(pos + rng.normal(0, 0.05, pos.shape), box)
    assert bond_order(noisy, 1.4, box).crystal_fraction > 0.99
    gas = rng.random((2000, 3)) * 12.0   # ideal gas, ~9.7 neighbours within 1.4
    assert bond_order(gas, 1.4, np.full(3, 12.0)).crystal_fraction < 0.01


@pytest.fixture(scope="module")
def ls_glass():
    from synthetic.ls import lubachevsky_stillinger

    return lubachevsky_stillinger(500, 0.5, seed=2).packing


def test_fast_ls_glass_has_few_crystal_beads(ls_glass):
    r = crystallinity(ls_glass)
    # a fast-grown LS packing is amorphous: a few % of beads pass the criterion by chance
    assert r.crystal_fraction < 0.05
    assert 0.3 < r.mean_ql < 0.5
    assert 5.0 < r.n_neighbours.mean() < 15.0


def _freud(pos, box, cutoff):
    freud = pytest.importorskip("freud")
    fb = freud.box.Box(*box)
    pts = np.asarray(pos) - np.asarray(box) / 2
    st = freud.order.Steinhardt(6)
    st.compute((fb, pts), {"r_max": cutoff})
    sl = freud.order.SolidLiquid(6, 0.7, 7, normalize_q=True)
    sl.compute((fb, pts), {"r_max": cutoff})
    return np.asarray(st.particle_order), np.asarray(sl.num_connections)


@pytest.mark.parametrize("case", ["ls", "thermal_fcc"])
def test_matches_freud(case, ls_glass):
    if case == "ls":
        pos, box = ls_glass.positions, np.asarray(ls_glass.domain.lengths)
    else:
        rng = np.random.default_rng(5)
        pos, box = fcc_lattice(5)
        pos = np.mod(pos + rng.normal(0, 0.08, pos.shape), box)
    q6, nconn = _freud(pos, box, 1.4)
    r = bond_order(pos, 1.4, box)
    assert np.nanmax(np.abs(r.ql - q6)) < TOL_FREUD
    # float32 d6 right at 0.7 may flip a bond: allow 0.5 % of beads to differ by one
    diff = np.abs(r.n_bonds - nconn)
    assert diff.max() <= 1 and np.mean(diff > 0) <= 0.005


def test_crystallinity_uses_diameter_and_box():
    pos, box = fcc_lattice(4, spacing=2.0)
    pk = Packing(pos, np.full(len(pos), 1.0), PeriodicBox(box), units="d", diameter=2.0)
    r = crystallinity(pk)  # cutoff 1.4 d = 2.8 in these units
    assert np.all(r.n_neighbours == 12) and r.crystal_fraction == 1.0


def test_bad_input():
    with pytest.raises(InputError):
        bond_order(np.zeros((4, 2)), 1.0)
    with pytest.raises(InputError):
        bond_order(np.zeros((4, 3)), -1.0)
    with pytest.raises(InputError):
        bond_order(np.zeros((4, 3)), 3.0, box=(4.0, 4.0, 4.0))
