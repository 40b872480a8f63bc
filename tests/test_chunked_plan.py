"""The out-of-core task planner (:func:`xct2kg.detect.chunked.plan_tasks`) and its memory
model: every voxel owned by one task, halos read, the memory limit kept, the least work
per unit of speed, and the per-task estimate not below a measured peak."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from xct2kg.detect.chunked import (DETECT_BYTES_PER_VOXEL, DETECT_FIXED_BYTES,
                                   DETECT_SHARED_BYTES, MEMORY_LIMIT, TASK_COST_VOXELS,
                                   TASKS_AT_ONCE_GAIN, _task_bytes, plan_tasks)
from xct2kg.errors import InputError

KERNELS = 128 << 20  # numba kernels and FFT plans a fresh process loads (98 MiB measured)
PAPER = (1421, 977, 977)  # issue 15: the 150,000-bead LS-proxy tube at d = 20


def _reads(plan, shape):
    """Voxels read by every task together."""
    total = 0
    for _, read in plan.plan:
        if len(read) == 1:
            total += (read[0][1] - read[0][0]) * shape[1] * shape[2]
        else:
            total += math.prod(b - a for a, b in read)
    return total


def _check(plan, shape, d, limit):
    nz, ny, nx = shape
    min_read = int(math.ceil(3 * d)) + 1
    owner = np.zeros(shape, np.int8)
    h = plan.halo
    for core, read in plan.plan:
        full = [(0, n) for n in shape]
        core = list(core) + full[len(core):]
        read = list(read) + full[len(read):]
        owner[tuple(slice(a, b) for a, b in core)] += 1
        for (c0, c1), (r0, r1), n in zip(core, read, shape):
            # the core plus the halo, clipped to the volume; at least 3 d + 1 (or all)
            assert r0 <= max(0, c0 - h) and r1 >= min(n, c1 + h) and 0 <= r0 and r1 <= n
            assert r1 - r0 >= min(n, min_read)
        est = _task_bytes(*[b - a for a, b in read])
        assert est <= plan.task_bytes * (1 + 1e-12)
    assert owner.min() == 1 and owner.max() == 1  # the cores partition the volume
    if limit is not None and plan.task_bytes <= limit - DETECT_SHARED_BYTES:
        assert DETECT_SHARED_BYTES + plan.workers * plan.task_bytes <= limit
    assert 1 <= plan.workers <= len(plan.plan)


@pytest.mark.parametrize("shape,d,chunk,limit", [
    ((300, 260, 240), 20.0, "auto", 1 << 30),
    ((300, 260, 240), 20.0, 80, 1 << 30),
    ((97, 80, 64), 12.0, 24, 4 << 30),
    ((97, 80, 64), 12.0, "auto", None),
    ((150, 130, 110), 8.0, "auto", 0.3 * (1 << 30)),
])
def test_plan_invariants(shape, d, chunk, limit):
    halo, tile_halo = int(math.ceil(d + 7)), int(math.ceil(1.5 * d + 7))
    p = plan_tasks(shape, d, chunk, halo, None, limit, tile_halo, cpus=2)
    _check(p, shape, d, limit)
    if chunk != "auto":  # a given slab thickness is kept
        assert p.chunk_slices == chunk
        assert all(c1 - c0 == chunk for c0, c1, _, _ in p.slabs[:-1])
    # no plan that fits has less work per unit of speed: a brute force over the z cores
    # and tiles (every 7th size) and 1 or 2 tasks at once
    def score(q, w):
        work = _reads(q, shape) + TASK_COST_VOXELS * len(q.plan)
        return work / (1 + TASKS_AT_ONCE_GAIN * (min(w, len(q.plan)) - 1))

    best = score(p, p.workers)
    zs = [p.chunk_slices] if chunk != "auto" else sorted({-(-shape[0] // k)
                                                          for k in range(1, shape[0] + 1)})
    room = math.inf if limit is None else limit - DETECT_SHARED_BYTES
    for cz in zs:
        for t in [None] + list(range(int(math.ceil(2 * d)), max(shape[1:]), 7)):
            q = plan_tasks(shape, d, cz, halo, t, None, tile_halo, cpus=1)
            for w in (1, 2):
                if q.task_bytes <= room / w:
                    assert score(q, w) >= best * (1 - 1e-12)


def test_auto_without_limit_is_one_task():
    p = plan_tasks((97, 80, 64), 12.0, "auto", 19, None, None, 25, cpus=2)
    assert len(p.plan) == 1 and p.tile is None and p.chunk_slices == 97


def test_paper_plan_reads_less():
    # the paper-size scan at the default 4 GiB, 2 CPUs: within the limit, and under 0.7x
    # the voxels of the earlier plan (80-slice slabs of 2 x 2 tiles of 631, the tile from
    # 56 B/voxel: 2.18x the scan, one task at a time)
    p = plan_tasks(PAPER, 20.0, "auto", 27, None, MEMORY_LIMIT, 37, cpus=2)
    assert DETECT_SHARED_BYTES + p.workers * p.task_bytes <= MEMORY_LIMIT
    ratio = _reads(p, PAPER) / math.prod(PAPER)
    old = plan_tasks(PAPER, 20.0, 80, 37, 631, None, cpus=1)
    old_ratio = _reads(old, PAPER) / math.prod(PAPER)
    assert len(old.plan) == 18 * 4 and old_ratio == pytest.approx(2.18, abs=0.01)
    assert ratio < 0.7 * old_ratio
    # the given 80 slices are kept, and within the limit
    fixed = plan_tasks(PAPER, 20.0, 80, 27, None, MEMORY_LIMIT, 37, cpus=2)
    assert fixed.chunk_slices == 80
    assert DETECT_SHARED_BYTES + fixed.workers * fixed.task_bytes <= MEMORY_LIMIT


def test_plan_errors():
    with pytest.raises(InputError):
        plan_tasks((50, 50, 50), 8.0, "many", 15)
    with pytest.raises(InputError):
        plan_tasks((50, 50, 50), 8.0, 0, 15)
    with pytest.raises(InputError):
        plan_tasks((50, 50, 50), 8.0, 10, 15, tile=0)


_PROBE = r'''
import json, sys
import numpy as np
from xct2kg.detect import detect

vol = np.load(sys.argv[1])  # nothing else allocated before: the increase is detect's
void, grain = json.loads(sys.argv[2])
def rss(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
before = rss("VmRSS")
with open("/proc/self/clear_refs", "w") as fh:
    fh.write("5")  # the peak (VmHWM) from here on
det = detect(vol, 20.0, blur=1.0, levels=(void, grain))
print(json.dumps({"shape": vol.shape, "increase": rss("VmHWM") - before, "n": len(det.radii)}))
'''


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux /proc")
def test_memory_estimate_covers_a_measured_task(tmp_path):
    # a small d = 20 block in a fresh process (the numba kernels loaded during the
    # measurement, as in a run's first task): the peak RSS increase of detect() with the
    # chunked path's arguments must not exceed the planner's estimate of a task plus the
    # kernels the first task loads
    from synthetic.ls import lubachevsky_stillinger
    from synthetic.render import Imaging, plan_render, render
    from xct2kg.detect.levels import normalise

    plan = plan_render(lubachevsky_stillinger(300, 0.05, seed=4).packing, 20.0)
    vol = render(plan, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=4)
    _, void, grain = normalise(vol)
    np.save(tmp_path / "v.npy", vol)
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _PROBE, str(tmp_path / "v.npy"),
                          json.dumps([float(void), float(grain)])], capture_output=True, text=True,
                         cwd=root, env={**__import__("os").environ, "PYTHONPATH": str(root)},
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    voxels = math.prod(res["shape"])
    # the kernels' part of DETECT_SHARED_BYTES (98 MiB measured), not the interpreter's
    estimate = KERNELS + DETECT_FIXED_BYTES + DETECT_BYTES_PER_VOXEL * voxels
    print(f"\n{res['shape']} ({res['n']} grains): peak RSS increase "
          f"{res['increase'] / 2**20:.0f} MiB, estimate {estimate / 2**20:.0f} MiB")
    assert res["n"] > 50
    assert res["increase"] <= estimate
