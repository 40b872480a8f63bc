"""Chunked detection on every dask scheduler: the same grains as the whole-volume run, and
bit-identical tables run after run and scheduler to scheduler (issue 14).

The race this guards against: pyFFTW plans (and their input/output buffers) were shared by
every thread transforming an array of one shape, so two slabs of the same shape on the
threaded scheduler overwrote each other's buffers and got each other's spectra; grains were
lost at random (300 == 106). ``xct2kg.fft`` now holds a per-plan lock while a plan's buffers
are in use. The threaded runs here use the pyFFTW backend explicitly, where the race lived.

Bit-identity across schedulers also needs the fit's slab-parallel partial sums not to depend
on the number of numba threads (``_kernels._nslab`` is fixed), which differs between a dask
worker process and the parent.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.detect import FLAG_OUTSIDE, detect, detect_chunked

FIELDS = ("centres", "radii", "score", "residual", "flag", "centre_std")
REPEATS_FAST = {"threads": 3, "processes": 1, "distributed": 1}
REPEATS_SLOW = 20
CHUNK = 24
MATCH_TOL = 0.03  # voxel: slab fits vs the whole-volume fit (test_chunked's bound)


@pytest.fixture(scope="module")
def volume():
    from synthetic.ls import lubachevsky_stillinger
    from synthetic.render import Imaging, plan_render, render

    plan = plan_render(lubachevsky_stillinger(150, 0.05, seed=3).packing, 12.0)
    return render(plan, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=3)


@pytest.fixture(scope="module")
def reference(volume):
    return detect_chunked(volume, 12.0, chunk_slices=CHUNK, scheduler="synchronous",
                          backend="pyfftw")


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as lc, \
            distributed.Client(lc) as client:
        yield client


def assert_identical(det, ref, label):
    for f in FIELDS:
        a, b = getattr(det, f), getattr(ref, f)
        assert a.shape == b.shape, f"{label}: {f} shape {a.shape} != {b.shape}"
        assert np.array_equal(a, b, equal_nan=True), f"{label}: {f} differs"
    assert det.diameter == ref.diameter and det.blur == ref.blur, label


def _clearly_inside(det, shape):
    """Centres at least MATCH_TOL inside the volume's faces (at -0.5 and n - 0.5 voxel): a
    grain whose centre lies closer to a face than the slab fits' own spread may be inside in
    one run and outside in the other (seen: z = 59.498 whole vs 59.503 chunked, face 59.5)."""
    c = det.centres
    n = np.asarray(shape, float)
    return np.min(np.minimum(c + 0.5, n - 0.5 - c), axis=1) > MATCH_TOL


def test_reference_has_the_whole_volume_grains(volume, reference):
    whole = detect(volume, 12.0, blur=1.0, backend="pyfftw")
    a = whole.centres[(whole.flag & FLAG_OUTSIDE) == 0]
    b = reference.centres[(reference.flag & FLAG_OUTSIDE) == 0]
    assert len(reference.info["slabs"]) >= 3
    # every grain of one run is in the other, within the slab fits' spread
    assert len(a) > 100 and len(b) > 100
    assert cKDTree(whole.centres).query(b)[0].max() < MATCH_TOL
    assert cKDTree(reference.centres).query(a)[0].max() < MATCH_TOL
    # and a grain clearly inside in one run is inside in the other (only a centre within
    # that spread of a face may be on either side)
    for x, y in ((whole, reference), (reference, whole)):
        sure = _clearly_inside(x, volume.shape)
        _, j = cKDTree(y.centres).query(x.centres[sure])
        assert sure.sum() >= len(a) - 3
        assert not (y.flag[j] & FLAG_OUTSIDE).any()


def run_many(volume, scheduler, n, ref, label, backend="pyfftw"):
    for i in range(n):
        det = detect_chunked(volume, 12.0, chunk_slices=CHUNK, scheduler=scheduler,
                             backend=backend)
        assert_identical(det, ref, f"{label} run {i}")


def test_threads_repeatedly_identical(volume, reference):
    run_many(volume, "threads", REPEATS_FAST["threads"], reference, "threads")


def test_processes_identical(volume, reference):
    run_many(volume, "processes", REPEATS_FAST["processes"], reference, "processes")


def test_local_cluster_identical(volume, reference, cluster):
    run_many(volume, cluster, REPEATS_FAST["distributed"], reference, "LocalCluster")


def test_scheduler_address_identical(volume, reference, cluster):
    """A scheduler given by its address (as `detect --scheduler tcp://HOST:PORT` passes it):
    connected for the call, closed after, the same bits as the synchronous run."""
    address = cluster.scheduler.address
    assert address.startswith("tcp://")
    run_many(volume, address, 1, reference, "address")


def test_unreachable_scheduler_address_is_one_input_error(volume):
    from xct2kg.errors import InputError

    with pytest.raises(InputError, match="cannot reach the dask scheduler"):
        detect_chunked(volume, 12.0, chunk_slices=CHUNK, scheduler="tcp://127.0.0.1:9")


def test_scipy_backend_threads_identical_to_its_synchronous_run(volume):
    ref = detect_chunked(volume, 12.0, chunk_slices=CHUNK, scheduler="synchronous",
                         backend="scipy")
    run_many(volume, "threads", 2, ref, "threads/scipy", backend="scipy")


@pytest.mark.slow
@pytest.mark.parametrize("scheduler", ["threads", "distributed", "processes"])
def test_twenty_runs_identical(volume, reference, scheduler, request):
    sched = request.getfixturevalue("cluster") if scheduler == "distributed" else scheduler
    run_many(volume, sched, REPEATS_SLOW, reference, scheduler)
