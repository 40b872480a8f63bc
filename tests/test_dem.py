"""DEM pour through LAMMPS (synthetic.dem): physics checks sized for the fast suite.

The fast pours are scaled down: 300 beads in an 8 d cylinder (mechanics, resume, Ctrl-C) and
1,200 beads in a 12 d cylinder (packing fraction, friction ordering), with the paper's contact
model, time step and stop criterion unchanged. The paper-size pour (9,614 beads, 22 d) and the
friction sweep are marked ``slow``.
"""

from __future__ import annotations

import csv
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.errors import InputError
from xct2kg.io import read_json
from xct2kg.packing import read_packing

dem = pytest.importorskip("synthetic.dem")
try:
    dem.load_lammps()
except ImportError as exc:  # pragma: no cover - CI installs lammps from pyproject
    pytest.skip(f"LAMMPS is not importable: {exc}", allow_module_level=True)

SMALL = dict(n=300, friction=0.5, seed=1, container_diameter=8.0, progress=False)
MEDIUM = dict(n=1200, container_diameter=12.0)


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("dem_small")


@pytest.fixture(scope="module")
def small(small_dir):
    """One uninterrupted small pour, with a workdir (log + checkpoints)."""
    return dem.pour(workdir=small_dir / "work", **SMALL)


@pytest.fixture(scope="module")
def medium(tmp_path_factory):
    """Two medium pours, mu = 0.01 and mu = 1, same seed, run as a two-process sweep."""
    out = tmp_path_factory.mktemp("dem_sweep")
    rows = dem.sweep(out, MEDIUM["n"], frictions=(0.01, 1.0), seeds=(3,), max_workers=2,
                     progress=False, container_diameter=MEDIUM["container_diameter"])
    return out, rows


# ------------------------------------------------------------------ mechanics of a pour

def test_small_pour_settles_by_the_ke_criterion(small):
    m = small.metadata["dem"]
    assert m["stop_reason"] == "ke" and m["settled"]
    assert m["ke_ratio"] < 1e-8
    assert m["steps"] < SMALL.get("max_steps", dem.PourParams(n=1, friction=0).max_steps)
    # The kinetic energy rose (beads fell) and then decayed by 8 decades.
    ke = np.array([a + b for _, a, b in m["ke_history"]])
    assert ke.max() == pytest.approx(m["ke_peak_J"])
    assert ke[-1] < 1e-8 * ke.max()


def test_no_bead_escapes_and_domain_holds_all(small):
    p = dem.PourParams(**{k: v for k, v in SMALL.items() if k != "progress"})
    d = small.diameter
    loose = small.positions[~small.wall]
    assert len(loose) == SMALL["n"]
    rho = np.hypot(loose[:, 0], loose[:, 1])
    tol = 0.01 * d  # contact overlaps with the wall beads and the backstop are < 1 % of d
    # Loose beads nestle into the holes between ring beads (centres up to ~0.3 d beyond
    # R_in - 0.5 d) but never pass between them: centres stay inside the rings' inner surface.
    assert rho.max() < p.inner_radius * d
    assert loose[:, 2].min() >= 0.5 * d - tol
    assert loose[:, 2].max() <= p.height * d
    small.check()  # every returned centre lies in the cylinder domain
    assert small.units == "m" and small.diameter == pytest.approx(3e-3)
    assert small.domain.radius == pytest.approx(p.ring_radius * d)


def test_largest_overlap_below_one_percent_of_d(small):
    d = small.diameter
    pos, wall = small.positions, small.wall
    pairs = cKDTree(pos).query_pairs(d, output_type="ndarray")
    pairs = pairs[~(wall[pairs[:, 0]] & wall[pairs[:, 1]])]
    dist = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    overlap = (d - dist).max() / d
    assert 0 < overlap < 0.01
    # The recorded value also covers the backstop walls, so it is at least this one.
    assert overlap - 1e-12 <= small.metadata["dem"]["max_overlap_d"] < 0.01
    # Mechanically stable: every loose bead rests on at least one contact.
    loose_idx = np.flatnonzero(~wall)
    touching = np.zeros(len(pos), int)
    np.add.at(touching, pairs.ravel(), 1)
    near_floor = pos[:, 2] < 0.5 * d * 1.01
    assert np.all((touching[loose_idx] > 0) | near_floor[loose_idx])


def test_wall_beads_flagged_and_rough(small):
    wall = small.positions[small.wall]
    d = small.diameter
    ring = np.abs(np.hypot(wall[:, 0], wall[:, 1]) - small.domain.radius) < 1e-9 * d
    floor = np.abs(wall[:, 2] - 0.5 * d) < 1e-12
    assert np.all(ring | floor) and ring.any() and floor.any()
    assert np.all(wall[:, 2] <= small.domain.z_max)
    assert small.metadata["dem"]["n_wall"] == len(wall)


def test_same_seed_same_packing_other_seed_differs():
    kw = dict(SMALL, max_steps=4000)
    a = dem.pour(**kw)
    b = dem.pour(**kw)
    c = dem.pour(**dict(kw, seed=2))
    assert a.metadata["dem"]["stop_reason"] == "max_steps" and not a.metadata["dem"]["settled"]
    assert np.array_equal(a.positions, b.positions)
    assert a.n != c.n or not np.array_equal(a.positions, c.positions)


def test_ctrl_c_leaves_no_output_and_resume_reproduces_the_uninterrupted_pour(
        small, tmp_path, monkeypatch):
    from synthetic._dem_driver import _Driver

    out = tmp_path / "p.csv"
    calls = {"n": 0}
    orig = _Driver.run

    def interrupted(self, nsteps):
        orig(self, nsteps)
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(_Driver, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        dem.pour_to_file(out, **SMALL)
    monkeypatch.setattr(_Driver, "run", orig)
    assert not out.exists() and not out.with_suffix(".json").exists()
    assert not [f for f in tmp_path.iterdir() if f.name.endswith(".part")]
    work = dem.workdir_for(out)
    state = read_json(work / "state.json")
    assert state["steps"] == 3 * dem.PourParams(n=1, friction=0).chunk
    assert (work / state["restart"]).exists() and (work / "log.lammps").exists()
    assert [f.name for f in work.glob("restart*")] == [state["restart"]]

    resumed = dem.pour_to_file(out, **SMALL)
    assert resumed.metadata["dem"]["resumes"] == 1
    # Every chunk is its own LAMMPS run, so the resumed trajectory is the same, bit for bit.
    assert np.array_equal(resumed.positions, small.positions)
    assert resumed.metadata["dem"]["steps"] == small.metadata["dem"]["steps"]
    back = read_packing(out)
    assert np.array_equal(back.positions, resumed.positions)
    assert np.array_equal(back.wall, resumed.wall)
    assert back.metadata["dem"]["stop_reason"] == "ke"


def test_checkpoint_with_other_parameters_is_refused(small, small_dir):
    with pytest.raises(InputError, match="other parameters"):
        dem.pour(workdir=small_dir / "work", **dict(SMALL, friction=0.3))


# ------------------------------------------------------------------ packing fraction

def test_interior_phi_in_the_random_packing_band_and_falls_with_friction(medium):
    out, rows = medium
    # Band: a gravity-poured packing lies between random loose packing (phi ~ 0.55, the
    # infinite-friction limit) and random close packing (phi ~ 0.64, frictionless); the
    # interior of these small pours holds ~300 beads, so we allow +-0.02 for sampling and the
    # residual wall layering 2 d from the rough surfaces.
    phi = {r["friction"]: r["phi_interior"] for r in rows}
    for r in rows:
        assert r["stop_reason"] == "ke", r
        # Beads wedged into holes of the random floor layer carry the largest forces; with the
        # paper's stiffness and heavy beads they reach ~1.1-1.2 % of d (also in the paper-size
        # pour), while the few-hundred-bead pour above stays below 1 %.
        assert r["max_overlap_d"] < 0.015, r
        assert 0.53 <= r["phi_interior"] <= 0.66, phi
    # The paper's trend (0.640 at mu = 0.01, 0.584 at mu = 1 for 9614 beads).
    assert phi[0.01] > phi[1.0] + 0.02, phi


def test_sweep_writes_one_packing_and_log_per_point_and_reuses_them(medium):
    out, rows = medium
    with open(out / "sweep.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [float(t["friction"]) for t in table] == [0.01, 1.0]
    assert [t["stop_reason"] for t in table] == ["ke", "ke"]
    for r in rows:
        pk = read_packing(out / r["file"])
        assert (~pk.wall).sum() == MEDIUM["n"]
        assert pk.metadata["dem"]["phi_interior"] == r["phi_interior"]
        assert (out / r["file"]).with_suffix(".dem").joinpath("log.lammps").exists()
    again = dem.sweep(out, MEDIUM["n"], frictions=(0.01, 1.0), seeds=(3,), max_workers=2,
                      progress=False, container_diameter=MEDIUM["container_diameter"])
    assert again == rows  # finished packings are read back, not recomputed


def test_interior_phi_matches_a_fine_grid_count():
    # Independent check of the cut-sphere quadrature: jittered lattice of non-overlapping
    # spheres, covered fraction of a 0.05 d grid of points in the region (error ~1e-3).
    from xct2kg.packing import Cylinder, Packing

    rng = np.random.default_rng(5)
    g = np.arange(-5, 6) * 1.25
    X, Y, Z = np.meshgrid(g, g, np.arange(0, 10) * 1.25, indexing="ij")
    pos = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]) + rng.uniform(-0.12, 0.12, (X.size, 3))
    pk = Packing(pos, 0.5, Cylinder((0, 0), 7.5, -1.0, 13.0), units="d", diameter=1.0)
    region = {"radius": 4.3, "z_min": 2.2, "z_max": 8.9}
    phi = dem.interior_phi(pk, region=region)
    h = 0.05
    ax = np.arange(-4.3 + h / 2, 4.3, h)
    az = np.arange(2.2 + h / 2, 8.9, h)
    GX, GY, GZ = np.meshgrid(ax, ax, az, indexing="ij")
    keep = np.hypot(GX, GY) < 4.3
    pts = np.column_stack([GX[keep], GY[keep], GZ[keep]])
    dist, _ = cKDTree(pos).query(pts)
    assert phi == pytest.approx(np.mean(dist < 0.5), abs=2e-3)


def test_stats_margin_leaves_out_wall_and_boundary_cells(small):
    voronoi = pytest.importorskip("xct2kg.voronoi")
    cells = voronoi.cell_volumes(small, margin=2.0)
    used = cells.used
    assert used.any() and not np.any(used & small.wall)
    dist = small.domain.distance_to_boundary(small.positions[used])
    assert dist.min() >= 2.0 * small.diameter


def test_xct2kg_stats_on_a_pour_uses_interior_cells_only(small, tmp_path):
    from xct2kg.cli import main
    from xct2kg.packing import write_packing

    voronoi = pytest.importorskip("xct2kg.voronoi")  # noqa: F841 - stats needs it
    write_packing(small, tmp_path / "p.csv")
    assert main(["stats", str(tmp_path / "p.csv"), "--out", str(tmp_path / "st")]) == 0
    with open(tmp_path / "st" / "cells.csv", newline="") as fh:
        cells = list(csv.DictReader(fh))
    used = np.array([c["used"] == "1" for c in cells])
    assert len(cells) == small.n and used.any()
    assert not np.any(used & small.wall)
    dist = small.domain.distance_to_boundary(small.positions[used])
    assert dist.min() >= 2.0 * small.diameter


# ------------------------------------------------------------------ bad input and CLI

@pytest.mark.parametrize("kw, match", [
    (dict(n=0, friction=0.5), "positive integer"),
    (dict(n=-5, friction=0.5), "positive integer"),
    (dict(n=100, friction=-0.1), "friction"),
    (dict(n=100, friction=2e4), "friction"),
    (dict(n=10000, friction=0.5, fill_height=20.0), "cannot hold 10000 beads"),
    (dict(n=100, friction=0.5, gravity=0.0), "gravity"),
])
def test_bad_input_is_one_clear_error(kw, match):
    with pytest.raises(InputError, match=match):
        dem.pour(progress=False, **kw)


def test_cli_writes_table_sidecar_and_log(tmp_path, capsys):
    from xct2kg.cli import main

    out = tmp_path / "p.csv"
    rc = main(["synth", "dem", "--n", "60", "--friction", "0.5", "--container-diameter", "5",
               "--max-steps", "4000", "--no-progress", "--out", str(out)])
    assert rc == 0
    pk = read_packing(out)
    assert pk.units == "m" and pk.wall.any() and (~pk.wall).sum() == 60
    assert (tmp_path / "p.dem" / "log.lammps").exists()
    assert "pair_style granular" in (tmp_path / "p.dem" / "log.lammps").read_text()
    err = capsys.readouterr().err
    assert "warning: the step budget ran out" in err


@pytest.mark.parametrize("argv, match", [
    (["--n", "0", "--friction", "1"], "positive integer"),
    (["--n", "10", "--friction", "-1"], "friction"),
    (["--n", "10000", "--friction", "1", "--fill-height", "20"], "cannot hold"),
])
def test_cli_bad_input_exit_2_one_line(tmp_path, capsys, argv, match):
    from xct2kg.cli import main

    rc = main(["synth", "dem", *argv, "--out", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and match in err and len(err.splitlines()) == 1
    assert not (tmp_path / "p.csv").exists()


def test_cli_without_lammps_says_how_to_install(tmp_path, capsys, monkeypatch):
    from synthetic import _dem_lammps
    from xct2kg.cli import main

    monkeypatch.setattr(_dem_lammps, "_MODULE", None)
    monkeypatch.setitem(sys.modules, "lammps", None)  # makes `import lammps` fail
    rc = main(["synth", "dem", "--n", "10", "--friction", "1", "--out", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "pip install 'lammps[mpi]'" in err and len(err.splitlines()) == 1


# ------------------------------------------------------------------ paper size (slow)

@pytest.mark.slow
def test_paper_size_pour_settles(tmp_path):
    pk = dem.pour(9614, 0.5, seed=0, workdir=tmp_path / "w", progress=False)
    m = pk.metadata["dem"]
    # Measured: 78,000 steps, phi 0.589 (solid) / 0.588 (Voronoi), k 13.4. The largest
    # overlap is 1.2 % of d (mean 0.2 %): force chains at the bottom of a 24 d column with the
    # paper's k_n and heavy beads; it is the spec's stiffness, not an integration error.
    assert m["settled"] and m["max_overlap_d"] < 0.015 and m["mean_overlap_d"] < 0.003
    assert 0.57 <= m["phi_interior"] <= 0.62
    assert m["time_lammps_s"] >= 0.95 * m["wall_time_s_this_call"] - 5.0


@pytest.mark.slow
def test_paper_size_friction_sweep(tmp_path):
    rows = dem.sweep(tmp_path, 9614, frictions=(0.01, 1.0), max_workers=2, progress=False)
    phi = {r["friction"]: r["phi_interior"] for r in rows}
    assert all(r["stop_reason"] == "ke" for r in rows)
    assert phi[0.01] >= 0.63 and phi[1.0] <= 0.60
    assert (tmp_path / "sweep.csv").exists()
