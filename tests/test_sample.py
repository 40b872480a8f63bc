"""Bounded-sample selection (xct2kg.sample) and the diameter from the data (xct2kg.diameter).

Known truths used here: cuts of the embedded periodic LS packing (the periodic k of the same
beads is exact), synthetic Gamma volumes with a planted boundary bias, a polydisperse LS
packing with known phi and mean diameter, and poured packings (slow).
"""

import json

import numpy as np
import pytest

from tests._common import REFERENCE_XYZD
from xct2kg import kgamma as kg
from xct2kg.cli import main
from xct2kg.diameter import choose_diameter
from xct2kg.packing import Box, Cylinder, Packing, read_xyzd
from xct2kg.report import write_stats
from xct2kg.sample import choose_margin, free_surface_height, margin_scan
from xct2kg.voronoi import cell_volumes

TOL_K = 0.03  # 3 %: the requirement for the default k of a bounded sample
TOL_D = 0.005  # 0.5 %: the requirement for d from the radius column
TOL_PHI = 0.005  # the requirement for phi of the measured table


@pytest.fixture(scope="module")
def reference():
    ref = read_xyzd(REFERENCE_XYZD, diameter=1.0)
    L = ref.domain.lengths[0]
    k_periodic = kg.k_moment(cell_volumes(ref).volume, kg.VMIN_D3)
    return ref, np.mod(ref.positions, L), L, k_periodic


@pytest.mark.parametrize("shape", ["cylinder", "box"])
def test_cut_of_a_periodic_packing_default_k_within_3pct(reference, tmp_path, shape):
    ref, pos, L, k_periodic = reference
    dom = (Cylinder((L / 2, L / 2), L / 2 - 0.5, 0.5, L - 0.5) if shape == "cylinder"
           else Box((0.3, 0.3, 0.3), (L - 0.3, L - 0.3, L - 0.3)))
    inside = dom.distance_to_boundary(pos) > 0
    pk = Packing(pos[inside], 0.5, dom, units="d", diameter=1.0)
    s = write_stats(pk, tmp_path / "o", n_boot=100, progress=False)
    sel = s["sample_selection"]
    assert s["k"] == pytest.approx(k_periodic, rel=TOL_K)
    assert s["margin_d"] == sel["margin_d"] and f"margin {sel['margin_d']:g} d" in sel["reason"]
    # the margin is at least where no clipped cell remains: no volume-dependent selection
    assert sel["margin_d"] >= sel["clipped_cells_to_d"]
    for png in ("sample_profiles.png", "margin_scan.png"):
        assert (tmp_path / "o" / png).read_bytes()[:4] == b"\x89PNG"
    # the used cells are exactly the periodic cells of the same beads
    cells = np.genfromtxt(tmp_path / "o" / "cells.csv", delimiter=",", names=True,
                          dtype=None, encoding=None)
    used = cells["used"] == 1
    periodic = cell_volumes(ref).volume[inside]
    np.testing.assert_allclose(cells["volume"][used], periodic[used], rtol=1e-9)


def _planted(k_in, k_out, cut, n=20000, seed=0):
    """Gamma free volumes with shape k_out closer than ``cut`` d to the boundary."""
    rng = np.random.default_rng(seed)
    dist = rng.uniform(0, 8, n)
    k = np.where(dist < cut, k_out, k_in)
    y = rng.gamma(k, 0.5 / k)
    return y, dist


def test_choose_margin_finds_a_planted_boundary_bias():
    y, dist = _planted(13.0, 6.0, cut=2.0)
    scan = margin_scan(y, 0.0, dist, np.ones(y.size, bool), n_boot=200, seed=1)
    ch = choose_margin(scan, {})
    assert ch["converged"] and ch["margin_d"] == pytest.approx(2.0)
    i = int(np.searchsorted(scan["margins"], ch["margin_d"]))
    assert scan["k"][i] == pytest.approx(13.0, rel=0.05)  # 4 sigma at n ~ 15000
    # without a bias the scan is flat from the start
    y, dist = _planted(13.0, 13.0, cut=2.0)
    ch = choose_margin(margin_scan(y, 0.0, dist, np.ones(y.size, bool), n_boot=200, seed=1),
                       {})
    assert ch["margin_d"] <= 0.5


def test_free_surface_is_found_from_the_pile_not_the_highest_bead(reference):
    _, pos, L, _ = reference
    pile = pos[pos[:, 2] < 12.0]
    loose = np.array([[5.0, 5.0, 15.0], [12.0, 9.0, 14.2]])  # two beads resting on top
    allp = np.vstack([pile, loose])
    dom = Box((0, 0, 0), (L, L, 15.0 + 1e-9))
    pk = Packing(allp, 0.5, dom, diameter=1.0)
    surf = free_surface_height(pk, 1.0)
    assert surf["highest_bead_top"] == pytest.approx(15.5)
    assert surf["z"] == pytest.approx(12.0, abs=0.25)  # the cut plane of the pile
    assert 0.62 < surf["bulk_phi"] < 0.67


def test_min_pair_distance_only_when_it_agrees_with_the_contact_peak(reference):
    L = reference[2]
    mono = read_xyzd(REFERENCE_XYZD)  # stored radii 0.49960: the .xyzd trap
    ch = choose_diameter(mono)
    assert ch["source"] == "min_pair_distance" and ch["diameter"] == pytest.approx(1.0, 1e-12)
    assert ch["candidates"]["gr_contact_peak"] == pytest.approx(1.0, abs=0.005)
    assert not ch["warnings"]
    # one overlapping pair (a detection error): the minimum pair distance no longer agrees
    p = mono.positions.copy()
    _, j = __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(
        np.mod(p, L), boxsize=L).query(np.mod(p[:1], L), k=2)
    p[j[0, 1]] = p[0] + 0.9 * (np.mod(p[j[0, 1]] - p[0] + L / 2, L) - L / 2)
    ch = choose_diameter(mono.replace(positions=p))
    assert ch["source"] == "radius_column"
    assert ch["diameter"] == pytest.approx(2 * mono.radii[0])
    assert any("minimum pair distance" in w for w in ch["warnings"])


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """Polydisperse LS packing (5 % CV), centres jittered by 0.01 d, as a bare table."""
    from synthetic.ls import lubachevsky_stillinger

    res = lubachevsky_stillinger(2000, growth_rate=0.05, seed=2, polydispersity=0.05,
                                 events_per_cycle=10)
    pk = res.packing
    L = pk.domain.lengths[0]
    rng = np.random.default_rng(7)
    pos = np.mod(pk.positions, L) + 0.01 * rng.standard_normal(pk.positions.shape)
    path = tmp_path_factory.mktemp("measured") / "colloids.csv"
    path.write_text("x,y,z,radius\n" + "\n".join(
        f"{x:.6f},{y:.6f},{z:.6f},{r:.6f}" for (x, y, z), r in zip(pos, pk.radii)) + "\n")
    return path, res.phi, 2 * float(np.mean(pk.radii)), float(np.std(pk.radii) / np.mean(pk.radii))


def test_measured_table_diameter_from_radii_phi_and_warning(measured, tmp_path, capsys):
    path, phi_true, d_true, cv = measured
    assert main(["stats", str(path), "--out", str(tmp_path / "o"), "--quiet",
                 "--bootstrap", "100"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["diameter_source"] == "radius_column"
    assert s["diameter"] == pytest.approx(d_true, rel=TOL_D)
    assert s["radius_cv"] == pytest.approx(cv, rel=0.01)
    assert s["phi_bead_volumes"] == pytest.approx(phi_true, abs=TOL_PHI)
    assert s["candidates" if "candidates" in s else "diameter_candidates"][
        "min_pair_distance"] < 0.95 * d_true
    err = capsys.readouterr().err
    assert "warning" in err and "minimum pair distance" in err


# ------------------------------------------------------------------ poured packings (slow)

def _interior_k(pk, cells_csv, surface_z):
    """k of the hand-picked interior: r < R_in - 2 d, z > 3 d, z < surface - 2 d."""
    d = pk.diameter
    geo = pk.metadata["dem"]["geometry_m"]
    cells = np.genfromtxt(cells_csv, delimiter=",", names=True, dtype=None, encoding=None)
    rho = np.hypot(cells["x"], cells["y"])
    sel = (~pk.wall) & (rho < geo["inner_radius"] - 2 * d) & (cells["z"] > 3 * d) & \
        (cells["z"] < surface_z - 2 * d)
    return kg.k_moment(cells["volume"][sel], kg.VMIN_D3 * d**3), int(sel.sum())


@pytest.mark.slow
@pytest.mark.parametrize("friction", [0.01, 0.5, 1.0])
def test_poured_packing_default_k_within_3pct_of_the_interior(tmp_path, friction):
    from synthetic import dem

    pk = dem.pour_to_file(tmp_path / "p.csv", 9614, friction, progress=False)
    assert main(["stats", str(tmp_path / "p.csv"), "--out", str(tmp_path / "o"), "--quiet",
                 "--bootstrap", "200"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    sel = s["sample_selection"]
    k_int, n_int = _interior_k(pk, tmp_path / "o" / "cells.csv", sel["free_surface"]["z"])
    assert n_int > 1000
    assert s["k"] == pytest.approx(k_int, rel=TOL_K), sel["reason"]
    assert sel["converged"]
