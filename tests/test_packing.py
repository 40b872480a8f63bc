"""Packing record and file formats: round trips and the reference packing."""

import numpy as np
import pytest

from xct2kg.errors import InputError
from xct2kg.packing import (Box, Cylinder, Packing, PeriodicBox, read_lammps_dump,
                            read_packing, read_xyzd, write_packing)
from xct2kg.io import write_json
from tests._common import REFERENCE_XYZD


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    pos = rng.random((50, 3)) * 10
    p = Packing(pos, rng.random(50) * 0.1 + 0.4, Cylinder((5, 5), 6, 0, 10), units="mm",
                diameter=1.0, wall=rng.random(50) < 0.2, extras={"id": np.arange(50) + 7},
                metadata={"seed": 3})
    write_packing(p, tmp_path / "p.csv")
    q = read_packing(tmp_path / "p.csv")
    assert np.array_equal(q.positions, p.positions)  # %.17g round-trips float64 exactly
    assert np.array_equal(q.radii, p.radii)
    assert np.array_equal(q.wall, p.wall)
    assert np.array_equal(q.extras["id"], p.extras["id"])
    assert q.domain == p.domain and q.units == "mm" and q.diameter == 1.0
    assert q.metadata["seed"] == 3


def test_columns_read_by_name_in_any_order(tmp_path):
    (tmp_path / "p.csv").write_text("radius,z,id,y,x\n0.5,3,1,2,1\n0.5,6,2,5,4\n")
    write_json(tmp_path / "p.json", {"format": "xct2kg.packing/1", "units": "d",
                                     "domain": {"kind": "box", "lower": [0, 0, 0],
                                                "upper": [10, 10, 10]}})
    q = read_packing(tmp_path / "p.csv")
    assert q.positions.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert q.extras["id"].tolist() == [1, 2]


def test_reference_xyzd_true_diameter_is_min_pair_distance():
    p = read_xyzd(REFERENCE_XYZD)
    assert p.n == 10000
    assert p.domain.lengths[0] == pytest.approx(20.0823593086113, rel=1e-15)
    # The stored d column is stale (0.99919); the true diameter is the contact distance 1.
    assert p.radii[0] * 2 == pytest.approx(0.9991914, abs=1e-7)
    assert p.min_pair_distance() == pytest.approx(1.0, abs=1e-12)


def test_lammps_dump(tmp_path):
    text = """ITEM: TIMESTEP
0
ITEM: NUMBER OF ATOMS
2
ITEM: BOX BOUNDS ff ff ff
-1 1
-1 1
0 3
ITEM: ATOMS id type x y z radius
2 1 0.5 0.5 1.5 0.1
1 1 -0.5 -0.5 0.5 0.1
ITEM: TIMESTEP
10
ITEM: NUMBER OF ATOMS
2
ITEM: BOX BOUNDS ff ff ff
-1 1
-1 1
0 3
ITEM: ATOMS id type x y z radius
1 2 -0.25 -0.5 0.5 0.1
2 1 0.5 0.5 2.5 0.15
"""
    (tmp_path / "d.dump").write_text(text)
    p = read_lammps_dump(tmp_path / "d.dump")
    assert p.positions.tolist() == [[-0.25, -0.5, 0.5], [0.5, 0.5, 2.5]]
    assert p.radii.tolist() == [0.1, 0.15]
    assert p.extras["type"].tolist() == [2, 1]
    assert isinstance(p.domain, Box) and p.domain.upper == (1.0, 1.0, 3.0)
    first = read_lammps_dump(tmp_path / "d.dump", frame=0)
    assert first.positions[0].tolist() == [-0.5, -0.5, 0.5]  # sorted by id


@pytest.mark.parametrize("bad, msg", [
    (dict(positions=[[0, 0, np.nan]]), "NaN"),
    (dict(positions=[[0, 0, np.inf]]), "NaN or infinite"),
    (dict(units="furlong"), "units"),
])
def test_bad_records_raise_input_error(bad, msg):
    kw = dict(positions=[[0, 0, 0]], radii=[0.5], domain=PeriodicBox((2, 2, 2)))
    kw.update(bad)
    with pytest.raises(InputError, match=msg):
        Packing(**kw)


def test_check_rejects_outside_duplicates_and_too_few():
    dom = Box((0, 0, 0), (4, 4, 4))
    with pytest.raises(InputError, match="outside"):
        Packing([[1, 1, 1], [5, 1, 1]], [0.5, 0.5], dom).check()
    with pytest.raises(InputError, match="duplicate"):
        Packing([[1, 1, 1], [1, 1, 1 + 1e-9]], [0.5, 0.5], dom, diameter=1).check()
    with pytest.raises(InputError, match="at least 2"):
        Packing([[1, 1, 1]], [0.5], dom).check()


def test_atomic_outputs_get_the_usual_permissions(tmp_path):
    import os
    import stat

    from xct2kg.io import atomic_dir, atomic_path

    mask = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "f.txt") as tmp:
            tmp.write_text("x")
        with atomic_dir(tmp_path / "d") as d:
            (d / "g.txt").write_text("y")
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755


def test_centre_on_the_boundary_within_rounding_is_inside():
    """A centre written on a cylinder wall lands ~1e-14 outside it after rounding (seen on a
    renderer truth table): accepted; a real excursion (1e-6 of the domain) is refused."""
    cyl = Cylinder(center=(0.1, 0.3), radius=7.7, z_min=0.0, z_max=10.0)
    ang = 0.7
    on = [0.1 + 7.7 * np.cos(ang), 0.3 + 7.7 * np.sin(ang), 5.0]
    pos = np.array([on, [0.1, 0.3, 5.0], [1.0, 1.0, 2.0]])
    assert cyl.distance_to_boundary(pos[:1])[0] <= 1e-13  # on the wall, up to rounding
    Packing(pos, np.full(3, 0.5), cyl, diameter=1.0).check()
    out = pos.copy()
    out[0, :2] += 2e-5 * np.array([np.cos(ang), np.sin(ang)])
    with pytest.raises(InputError, match="lies outside"):
        Packing(out, np.full(3, 0.5), cyl, diameter=1.0).check()


def test_duplicate_check_finds_pairs_across_the_periodic_boundary():
    # two centres 1e-9 apart through the periodic face x = 0 / x = 4, among random others
    rng = np.random.default_rng(5)
    pos = np.vstack([rng.random((200, 3)) * 4, [[1e-10, 2, 2], [4 - 9e-10, 2, 2]]])
    with pytest.raises(InputError, match="duplicate"):
        Packing(pos, 0.5, PeriodicBox((4, 4, 4)), diameter=1.0).check()
    Packing(pos[:-1], 0.5, PeriodicBox((4, 4, 4)), diameter=1.0).check()


@pytest.mark.parametrize("periodic", [False, True])
def test_cell_list_close_pairs_equal_kdtree_pairs(periodic):
    # The numba cell-list search against scipy's k-d tree on the same points: the smallest
    # distance within r (radii from far below to above the spacing; flat and thin boxes),
    # and the Laguerre "centre outside its own cell" pairs.
    from scipy.spatial import cKDTree

    from xct2kg._close_pairs import centre_outside_cell, min_distance_within

    rng = np.random.default_rng(2)
    for n, L in ((2, (3.0, 3.0, 3.0)), (400, (5.0, 5.0, 5.0)), (400, (9.0, 2.0, 0.3)),
                 (1500, (0.02, 0.02, 9.0))):
        L = np.array(L)
        p = rng.random((n, 3)) * L
        for r in (1e-6, 0.05, 0.4, 3.0):
            tree = cKDTree(p, boxsize=L) if periodic else cKDTree(p)
            pr = tree.query_pairs(r, output_type="ndarray")
            d = p[pr[:, 0]] - p[pr[:, 1]]
            if periodic:
                d -= L * np.round(d / L)
            expect = np.sqrt((d * d).sum(axis=1)).min() if len(pr) else np.inf
            got = min_distance_within(p, r, L if periodic else None)
            assert got == pytest.approx(expect, rel=1e-15)  # the same sums, to round-off
        if not periodic:
            rad = 0.5 * rng.lognormal(0, 0.3, n)
            reach = np.sqrt(rad.max() ** 2 - rad.min() ** 2)
            pr = cKDTree(p).query_pairs(reach, output_type="ndarray")
            a, b = pr[:, 0], pr[:, 1]
            d2 = np.sum((p[a] - p[b]) ** 2, axis=1)
            expect = np.zeros(n, bool)
            expect[a[d2 < rad[b] ** 2 - rad[a] ** 2]] = True
            expect[b[d2 < rad[a] ** 2 - rad[b] ** 2]] = True
            assert expect.any() or n < 10
            np.testing.assert_array_equal(centre_outside_cell(p, rad), expect)
