"""Kill and resume (issue 14): SIGKILL a long command at a random point, run it again with
resume, and demand the result of an uninterrupted run, bit for bit; no output file appears
before a run completes.

The kill point is drawn from a seeded generator (and printed) once
the run has written its first checkpoint, plus a random extra delay, so the kill can land
anywhere: during a step, while a checkpoint is written, or between checkpoints.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def cli(*args):
    return [sys.executable, "-m", "xct2kg", *map(str, args)]


def env():
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def kill_during(argv, started: Path, rng, max_delay: float, timeout: float = 300.0):
    """Run ``argv``; once ``started`` exists sleep U(0, max_delay) s and SIGKILL it.

    Returns True if the process was killed, False if it finished first.
    """
    proc = subprocess.Popen(argv, env=env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + timeout
    try:
        while not started.exists():
            if proc.poll() is not None:
                return False
            if time.monotonic() > t_end:
                raise TimeoutError(f"{started} never appeared")
            time.sleep(0.01)
        delay = float(rng.uniform(0.0, max_delay))
        print(f"kill after {delay:.3f} s past {started.name}")
        time.sleep(delay)
        if proc.poll() is not None:
            return False
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        return True
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def run(argv):
    r = subprocess.run(argv, env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return r


# ----------------------------------------------------------------------------- LS

# N = 2000 to p = 1e10: ~1e6 events, > 1 s of simulation after the first checkpoint even on
# an idle machine, so a kill within 0.5 s of it lands mid-run (N = 300 often finished first)
LS_ARGS = ["--n", 2000, "--growth-rate", 0.05, "--seed", 3, "--pressure", 1e10,
           "--no-progress", "--checkpoint-interval", 0.02]


def test_ls_kill_and_resume_equals_uninterrupted(tmp_path):
    ref = tmp_path / "ref" / "p.csv"
    run(cli("synth", "ls", *LS_ARGS, "--out", ref))
    out = tmp_path / "run" / "p.csv"
    out.parent.mkdir()
    ckpt = out.with_suffix(".ckpt.npz")
    rng = np.random.default_rng(14)  # explicit seed: the kill delays replay
    killed = 0
    for _ in range(2):  # two kills, each at a random point after the first checkpoint
        if not kill_during(cli("synth", "ls", *LS_ARGS, "--resume", "--out", out), ckpt, rng,
                           max_delay=0.5):
            break
        killed += 1
        if out.exists():  # killed after the table was written (while exiting): it is whole
            assert out.read_bytes() == ref.read_bytes()
            break
        assert not out.with_suffix(".json").exists()
    if not out.exists():
        run(cli("synth", "ls", *LS_ARGS, "--resume", "--out", out))
    assert killed >= 1, "the run always finished before the kill: lengthen it"
    assert out.read_bytes() == ref.read_bytes()           # the table, bit for bit
    a, b = (json.loads(p.with_suffix(".json").read_text()) for p in (ref, out))
    for key in ("events", "collisions", "cycles", "time", "pressure", "phi", "stop_reason"):
        assert a[key] == b[key], key
    assert not ckpt.exists()


# ----------------------------------------------------------------------------- DEM

DEM_ARGS = ["--n", 300, "--friction", 0.5, "--seed", 1, "--container-diameter", 8,
            "--no-progress"]


@pytest.mark.slow  # three 300-bead pours: ~25 s on an idle 2-core machine, 2 min loaded
def test_dem_kill_and_resume_equals_uninterrupted(tmp_path):
    pytest.importorskip("lammps")
    from xct2kg.packing import read_packing

    ref = tmp_path / "ref" / "p.csv"
    run(cli("synth", "dem", *DEM_ARGS, "--out", ref))
    out = tmp_path / "run" / "p.csv"
    out.parent.mkdir()
    state = out.parent / "p.dem" / "state.json"
    rng = np.random.default_rng(15)  # explicit seed: the kill delays replay
    killed = kill_during(cli("synth", "dem", *DEM_ARGS, "--out", out), state, rng,
                         max_delay=4.0)
    if killed and not out.exists():
        assert not out.with_suffix(".json").exists()
        st = json.loads(state.read_text())
        assert (state.parent / st["restart"]).exists()   # the checkpoint is consistent
    run(cli("synth", "dem", *DEM_ARGS, "--out", out))
    a, b = read_packing(ref), read_packing(out)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.wall, b.wall)
    ma, mb = a.metadata["dem"], b.metadata["dem"]
    for key in ("steps", "stop_reason", "ke_ratio", "ke_history"):
        assert ma[key] == mb[key], key
    assert mb["resumes"] <= 1


# ----------------------------------------------------------------------------- chunked detect

def test_chunked_detect_kill_and_resume_equals_uninterrupted(tmp_path):
    import tifffile

    from synthetic.ls import lubachevsky_stillinger
    from synthetic.render import Imaging, plan_render, render

    plan = plan_render(lubachevsky_stillinger(150, 0.05, seed=3).packing, 12.0)
    stack = tmp_path / "s.tif"
    tifffile.imwrite(stack, render(plan, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"),
                                   seed=3), imagej=True)
    args = ["detect", stack, "--diameter", 12, "--chunk-slices", 24, "--scheduler",
            "synchronous", "--quiet"]
    ref = tmp_path / "ref" / "c.csv"
    from xct2kg.cli import main  # the uninterrupted run in-process (saves a start-up)

    assert main([str(a) for a in args] + ["--out", str(ref)]) == 0
    out = tmp_path / "run" / "c.csv"
    slabs = out.with_name("c.csv.slabs")
    first = slabs / "slab-000000-000024.npz"
    rng = np.random.default_rng(16)  # explicit seed: the kill delays replay
    killed = kill_during(cli(*args, "--out", out), first, rng, max_delay=1.5)
    done = sorted(p.name for p in slabs.glob("slab-*.npz"))
    if killed and out.exists():  # killed after the table was written: it must be whole
        assert out.read_bytes() == ref.read_bytes() and out.with_suffix(".json").exists()
        killed = False
        out.unlink()
        out.with_suffix(".json").unlink()
    if killed:
        assert not out.with_suffix(".json").exists()
        assert done, "the first slab was written before the kill"
    run(cli(*args, "--resume", "--out", out))
    assert out.read_bytes() == ref.read_bytes()      # the table, bit for bit
    meta = json.loads(out.with_suffix(".json").read_text())["detection"]
    if killed:  # every slab finished before the kill was reused, none redone
        assert meta["slabs_from_cache"] == len(done) >= 1
    assert not slabs.exists()                        # the cache is gone with the table
    # a cache of another job is refused, not silently mixed in
    other = tmp_path / "other" / "c.csv"
    (other.parent / "c.csv.slabs").mkdir(parents=True)
    (other.parent / "c.csv.slabs" / "manifest.json").write_text('{"job": "something else"}')
    r = subprocess.run(cli(*args, "--resume", "--out", other), env=env(), capture_output=True,
                       text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "another detection" in r.stderr and not other.exists()
