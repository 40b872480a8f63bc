"""Lubachevsky-Stillinger event-driven MD (synthetic.ls): physics checks with stated tolerances.

Numbers in the comments were measured on the 2-core development machine (numba 0.68).
Reference jamming densities (issue 3): Skoge-Donev code, N = 1000, one seed, RSA start at
phi 0.1, 10 events per sphere per cycle, v_rms = 1, stop at p = 1e12:
G = 0.5 -> 0.529, G = 0.05 -> 0.614, G = 0.005 -> 0.641.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from synthetic.ls import (OVERLAP_TOL, LSSimulation, carnahan_starling,
                          lubachevsky_stillinger, random_start)
from xct2kg.cli import main
from xct2kg.packing import PeriodicBox, read_packing, write_packing
from tests._common import periodic_volumes_by_qhull

VMIN = 5 ** 1.25 / np.sqrt(2 * (29 + 13 * np.sqrt(5)))   # d^3, regular dodecahedron


def _k_gamma(packing):
    """Moment estimate k = (<V> - Vmin)^2 / var(V) of periodic Voronoi cells.

    Independent of the voro++ path of ``xct2kg stats``: scipy/qhull on the points plus
    their periodic images. (freud was used here first, but segfaulted in a full-suite run
    after LAMMPS had been loaded in the same process.)
    """
    L = packing.domain.lengths[0]
    vol = periodic_volumes_by_qhull(np.mod(packing.positions, L), L)
    assert vol.sum() == pytest.approx(L ** 3, rel=1e-9)
    return (vol.mean() - VMIN) ** 2 / vol.var()


@pytest.fixture(scope="module")
def jam_fast():
    """N = 1000 at G = 0.5, reference protocol (10 events per cycle); ~1 s."""
    return lubachevsky_stillinger(1000, 0.5, 1, events_per_cycle=10)


@pytest.fixture(scope="module")
def jam_mid():
    """N = 1000 at G = 0.05, reference protocol; ~2.5 s."""
    return lubachevsky_stillinger(1000, 0.05, 1, events_per_cycle=10)


@pytest.fixture(scope="module")
def jam_slow():
    """N = 1000 at G = 0.005, reference protocol; ~10 s."""
    return lubachevsky_stillinger(1000, 0.005, 1, events_per_cycle=10)


# ----------------------------------------------------------------------------- start
def test_random_start_is_seeded_and_valid():
    p1, r1, v1 = random_start(500, seed=3, phi_init=0.3)
    p2, r2, v2 = random_start(500, seed=3, phi_init=0.3)
    assert np.array_equal(p1, p2) and np.array_equal(v1, v2)
    assert 4 / 3 * np.pi * np.sum(r1 ** 3) == pytest.approx(0.3, rel=1e-12)
    assert np.all((p1 >= 0) & (p1 < 1))
    assert np.sqrt(np.mean(np.sum(v1 ** 2, axis=1))) == pytest.approx(1.0, rel=1e-12)
    assert np.abs(v1.sum(axis=0)).max() < 1e-12
    sim = LSSimulation(p1, r1, v1, 0.0)
    assert sim.min_gap_ratio() > 1.0


# ----------------------------------------------------------------------------- no overlap
def test_no_overlap_during_and_after_jamming(tmp_path):
    # overlap is checked at every checkpoint (save() raises on overlap) and at the end
    sim = LSSimulation.random(1000, 0.05, 11, events_per_cycle=20)
    ratios = []
    while sim.run(pressure=1e12, max_cycles=5, checkpoint=tmp_path / "c.npz") == "cycles":
        ratios.append(sim.min_gap_ratio())
    assert sim.stop_reason == "pressure"
    ratios.append(sim.min_gap_ratio())
    assert min(ratios) >= 1 - OVERLAP_TOL
    pk = sim.to_packing()
    # the output diameter is the true one: min pair distance == 1 d
    assert pk.min_pair_distance() == pytest.approx(1.0, abs=1e-9)
    assert pk.min_pair_distance() >= 1 - 1e-12
    assert pk.diameter == 1.0 and pk.units == "d" and isinstance(pk.domain, PeriodicBox)
    assert np.all((pk.positions >= 0) & (pk.positions < pk.domain.lengths[0]))


def test_polydisperse_no_overlap_and_size_ratios_kept():
    sim = LSSimulation.random(800, 0.05, 5, polydispersity=0.1, events_per_cycle=20)
    cv0 = sim.rad.std() / sim.rad.mean()
    ratio0 = sim.rad / sim.rad.mean()
    assert sim.run(pressure=1e10) == "pressure"
    assert sim.min_gap_ratio() >= 1 - OVERLAP_TOL
    assert np.allclose(sim.rad / sim.rad.mean(), ratio0, rtol=1e-12)   # proportional growth
    assert cv0 == pytest.approx(0.1, abs=0.015)
    pk = sim.to_packing()
    # radii scaled to touching: min over pairs of |r_ij| / (r_i + r_j) is 1
    assert LSSimulation(pk.positions / pk.domain.lengths[0], pk.radii / pk.domain.lengths[0],
                        np.zeros((pk.n, 3)), 0.0).min_gap_ratio() == pytest.approx(1, abs=1e-9)
    assert 2 * pk.radii.mean() == pytest.approx(1.0, rel=1e-12)


# ----------------------------------------------------------------------------- event queue
@pytest.mark.parametrize("n", [1, 5, 16, 37, 1000])
def test_event_queue_top_is_the_earliest_event(n):
    # the two-level queue against a brute-force argmin, over random later/earlier/equal
    # times (ties resolve to the lowest index of a block; the minimum time is exact)
    from synthetic import _ls_kernel as K
    rng = np.random.default_rng(n)
    ev_t = rng.random(n).round(2)             # coarse times: many ties
    nblk = (n + K.QB - 1) // K.QB
    barg = np.empty(nblk, np.int32)
    bkey = np.empty(nblk)
    hpos = np.empty(nblk, np.int32)
    hkey = np.empty(2 * nblk + 8)
    K._q_init(ev_t, barg, bkey, hkey, hpos)
    for _ in range(3000):
        top = barg[int(hkey[7])]
        assert ev_t[top] == ev_t.min()
        i = top if rng.random() < 0.5 else int(rng.integers(n))
        ev_t[i] = ev_t.min() + rng.choice([-0.1, 0.0, 0.3]) * rng.random()
        K._q_set(i, ev_t, barg, bkey, hkey, hpos)


# ----------------------------------------------------------------------------- conservation
def test_energy_and_momentum_conserved_without_growth():
    pos, rad, vel = random_start(500, seed=2, phi_init=0.3)
    vel[:, 0] += 0.3              # non-zero total momentum, to see it conserved
    sim = LSSimulation(pos, rad, vel, 0.0, rescale=False, events_per_cycle=50)
    e0, p0 = sim.kinetic_energy(), sim.momentum()
    scale = np.abs(sim.vel).sum()
    sim.run(pressure=None, max_collisions=1_000_000)
    assert sim.stop_reason == "collisions" and sim.n_collisions >= 1_000_000
    assert abs(sim.kinetic_energy() - e0) / e0 < 1e-10
    assert np.abs(sim.momentum() - p0).max() / scale < 1e-10
    assert sim.min_gap_ratio() >= 1 - OVERLAP_TOL
    # with no growth, radii and phi never change
    assert np.array_equal(sim.rad, rad) and sim.phi == pytest.approx(0.3, rel=1e-12)


# ----------------------------------------------------------------------------- equation of state
@pytest.mark.parametrize("phi", [0.30, 0.45])
def test_equation_of_state_carnahan_starling(phi):
    # N = 2000: grow from 0.1 to exactly phi, then fixed spheres; 5 cycles equilibration,
    # then 30 cycles (~3e5 collisions) of 20 events per sphere. Measured: +0.31 % at 0.30,
    # +0.09 % at 0.45, with a statistical error of ~0.1 %.
    sim = LSSimulation.random(2000, 0.05, 7, phi_init=0.1, events_per_cycle=20)
    assert sim.run(phi=phi, pressure=None) == "packing_fraction"
    assert sim.phi == pytest.approx(phi, rel=1e-12)
    sim.set_growth_rate(0.0)
    sim.run(pressure=None, max_cycles=5)
    skip = sim.n_cycles
    sim.run(pressure=None, max_cycles=30)
    p = sim.mean_pressure(skip_cycles=skip)
    assert p == pytest.approx(float(carnahan_starling(phi)), rel=0.015)


# ----------------------------------------------------------------------------- jamming
def test_jamming_fast_matches_reference(jam_fast):
    # measured 0.5345 (reference 0.529); the 2009 rule u' = 4a - u would give 0.572 here
    assert jam_fast.stop_reason == "pressure" and jam_fast.pressure >= 1e12
    assert jam_fast.phi == pytest.approx(0.529, abs=0.02)
    assert jam_fast.packing.min_pair_distance() >= 1 - 1e-12


def test_jamming_mid_matches_reference(jam_mid):
    # measured 0.6119 (seeds 2, 3: 0.6127, 0.6096; reference 0.614)
    assert jam_mid.stop_reason == "pressure" and jam_mid.pressure >= 1e12
    assert jam_mid.phi == pytest.approx(0.614, abs=0.01)


def test_jamming_slow_matches_reference(jam_slow):
    # measured 0.6418 (seed 2: 0.6415; reference 0.641)
    assert jam_slow.stop_reason == "pressure" and jam_slow.pressure >= 1e12
    assert jam_slow.phi == pytest.approx(0.641, abs=0.01)


def test_k_gamma_of_jammed_packings(jam_slow, tmp_path):
    # k of one N = 1000 packing scatters by about +-1 between seeds (measured at G = 0.05:
    # 14.35, 16.15, 13.50 for seeds 1-3), so the mid rate is checked at N = 10^4 (k = 14.10,
    # phi 0.6117, ~12 CPU-s) and the slow rate at N = 1000 (k = 14.10 at phi 0.6418)
    big = lubachevsky_stillinger(10000, 0.05, 1, events_per_cycle=10)
    for name, res in (("big", big), ("slow", jam_slow)):
        assert res.stop_reason == "pressure"
        assert 0.60 <= res.phi <= 0.645
        k = _k_gamma(res.packing)
        assert 11 <= k <= 15, (res.phi, k)
        # the same through `xct2kg stats` on the written packing
        write_packing(res.packing, tmp_path / f"{name}.csv")
        assert main(["stats", str(tmp_path / f"{name}.csv"), "--out",
                     str(tmp_path / name), "--quiet"]) == 0
        summary = json.loads((tmp_path / name / "summary.json").read_text())
        assert summary["n_used"] == res.packing.n and summary["diameter"] == 1.0
        assert summary["phi"] == pytest.approx(res.phi, rel=1e-9)
        assert summary["k"] == pytest.approx(k, rel=1e-3)


# ----------------------------------------------------------------------------- stop / resume
def test_resume_continues_bit_for_bit(tmp_path):
    ck = tmp_path / "ls.ckpt.npz"
    a = LSSimulation.random(300, 0.05, 4, events_per_cycle=10)
    a.run(pressure=1e6, max_cycles=7, checkpoint=ck)
    assert a.stop_reason == "cycles"
    b = LSSimulation.load(ck)
    assert b.stop_reason == "cycles" and b.n_cycles == 7
    a.run(pressure=1e6)
    b.run(pressure=1e6)
    assert a.stop_reason == b.stop_reason == "pressure"
    assert np.array_equal(a.pos, b.pos) and np.array_equal(a.vel, b.vel)
    assert a.n_events == b.n_events and a.history["pressure"].tolist() == \
        b.history["pressure"].tolist()


def test_stop_criteria_are_reported():
    sim = LSSimulation.random(300, 0.05, 4, events_per_cycle=10)
    assert sim.run(pressure=None, max_events=6000) == "events"
    assert sim.n_events >= 6000 and sim.phi < 0.5
    assert sim.run(pressure=None, phi=0.5) == "packing_fraction"
    assert sim.phi == pytest.approx(0.5, rel=1e-12)
    assert sim.run(pressure=None, max_wall=1e-9) == "wall_clock"
    assert sim.run(pressure=1e3) == "pressure" and sim.pressure >= 1e3
    assert sim.result().packing.metadata["stop_reason"] == "pressure"


# ----------------------------------------------------------------------------- command line
def test_cli_writes_periodic_packing(tmp_path, capsys):
    out = tmp_path / "p.csv"
    rc = main(["synth", "ls", "--n", "400", "--growth-rate", "0.1", "--seed", "3",
               "--pressure", "1e9", "--no-progress", "--out", str(out)])
    assert rc == 0
    pk = read_packing(out)
    assert pk.n == 400 and pk.units == "d" and pk.diameter == 1.0
    assert isinstance(pk.domain, PeriodicBox)
    assert pk.min_pair_distance() == pytest.approx(1.0, abs=1e-6)
    meta = json.loads((tmp_path / "p.json").read_text())
    assert meta["stop_reason"] == "pressure" and meta["seed"] == 3
    assert meta["pressure"] >= 1e9 and meta["growth_rate"] == 0.1
    assert 0.55 < meta["phi"] < 0.66
    assert not (tmp_path / "p.ckpt.npz").exists()


def test_cli_resume_after_wall_clock_stop(tmp_path):
    out = tmp_path / "p.csv"
    args = ["synth", "ls", "--n", "300", "--growth-rate", "0.05", "--seed", "3",
            "--pressure", "1e8", "--no-progress", "--out", str(out)]
    assert main(args + ["--max-wall", "1e-6"]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["stop_reason"] == "wall_clock"
    assert (tmp_path / "p.ckpt.npz").exists()
    assert main(args + ["--resume"]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["stop_reason"] == "pressure"


@pytest.mark.parametrize("extra, message", [
    (["--n", "1", "--growth-rate", "0.1"], "n must be"),
    (["--n", "100", "--growth-rate", "0"], "growth rate"),
    (["--n", "100", "--growth-rate", "-1"], "growth rate"),
    (["--n", "100", "--growth-rate", "0.1", "--phi-init", "0.5"], "random sequential"),
    (["--n", "100", "--growth-rate", "0.1", "--polydispersity", "0.5"], "polydispersity"),
    (["--n", "100", "--growth-rate", "0.1", "--polydispersity", "-0.1"], "polydispersity"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, extra, message):
    r = subprocess.run([sys.executable, "-m", "xct2kg", "synth", "ls", *extra,
                        "--out", str(tmp_path / "x.csv")], capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert not (tmp_path / "x.csv").exists()
