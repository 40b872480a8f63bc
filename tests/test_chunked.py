"""Chunked (dask, z slabs with halos) detection against the whole-volume detection."""

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.detect import detect_chunked, plan_slabs
from xct2kg.detect import FLAG_OUTSIDE, detect


@pytest.fixture(scope="module")
def volume():
    from synthetic.ls import lubachevsky_stillinger
    from synthetic.render import Imaging, plan_render, render

    plan = plan_render(lubachevsky_stillinger(300, 0.05, seed=3).packing, 12.0)
    vol = render(plan, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=3)
    return vol, plan.centres_zyx


def assert_agree_in_bulk(dist, centres, shape, d=12.0):
    """Chunked vs whole-volume centre differences ``dist`` (voxels) of grains at ``centres``.

    At least one diameter from every face the slab fits agree at their step tolerance
    (RMS < 0.01, max < 0.03 voxel). Nearer a face a grain's fit also depends on the slivers
    of grains centred outside the volume, which a slab may find where the whole volume
    does not, or the other way round: seen on the LS N = 300 seed 3 volume, the whole run
    found a grain centred 5 voxels outside (x = -5.4) that its slab missed, and its
    neighbour 6.9 voxels from the face moved 0.16 voxel (0.21 vs 0.06 from the truth) --
    hence a loose bound there. The caller also checks the overall error against truth.
    """
    c = np.asarray(centres, float)
    n = np.asarray(shape, float)
    face = np.min(np.minimum(c + 0.5, n - 0.5 - c), axis=1)
    bulk = face >= d
    assert bulk.sum() > 0.25 * len(c)
    assert np.sqrt(np.mean(dist[bulk] ** 2)) < 0.01 and dist[bulk].max() < 0.03
    assert dist[~bulk].max() < 0.25


def test_plan_covers_every_slice_once():
    slabs = plan_slabs(100, 30, 10, min_read=37)
    cores = [z for c0, c1, _, _ in slabs for z in range(c0, c1)]
    assert cores == list(range(100))
    for c0, c1, r0, r1 in slabs:
        assert r0 <= max(0, c0 - 10) and r1 >= min(100, c1 + 10) and r1 - r0 >= 37


@pytest.mark.parametrize("scheduler", ["threads", "synchronous"])
def test_chunked_agrees_with_whole_volume_to_fit_tolerance(volume, scheduler, tmp_path):
    volume, truth = volume
    whole = detect(volume, 12.0, blur=1.0)
    chunked = detect_chunked(volume, 12.0, chunk_slices=24, scheduler=scheduler)
    assert len(chunked.info["slabs"]) >= 3
    a = whole.centres[(whole.flag & FLAG_OUTSIDE) == 0]
    b = chunked.centres[(chunked.flag & FLAG_OUTSIDE) == 0]
    assert len(a) == len(b)  # same grains, each owned by exactly one slab
    dist, _ = cKDTree(a).query(b)
    err_whole = np.sqrt(np.mean(cKDTree(truth).query(a)[0] ** 2))
    err_chunk = np.sqrt(np.mean(cKDTree(truth).query(b)[0] ** 2))
    print(f"\n{len(a)} grains, {len(chunked.info['slabs'])} slabs: chunked - whole max "
          f"{dist.max():.2e} voxel, RMS {np.sqrt(np.mean(dist**2)):.2e}; error vs truth RMS "
          f"{err_chunk:.4f} (chunked) vs {err_whole:.4f} (whole) voxel; diameter "
          f"{chunked.diameter:.5f} vs {whole.diameter:.5f}")
    # Not bit-equal: each slab fits its own common radius, blur and levels, and the fit
    # stops at a 5e-3 voxel step tolerance; the differences must stay at that level, well
    # below the detector's own error, and not make the result worse.
    assert_agree_in_bulk(dist, b, volume.shape)
    assert err_chunk < 1.05 * err_whole
    assert chunked.diameter == pytest.approx(whole.diameter, rel=5e-4)


def test_chunked_from_a_stack_file(volume, tmp_path):
    import tifffile

    volume, _ = volume
    path = tmp_path / "v.tif"
    tifffile.imwrite(path, volume, imagej=True)
    det = detect_chunked(path, 12.0, chunk_slices=30, scheduler="synchronous")
    ref = detect_chunked(volume, 12.0, chunk_slices=30, scheduler="synchronous")
    np.testing.assert_allclose(det.centres, ref.centres, rtol=0, atol=1e-9)


def test_cli_detect_chunked_matches_whole(volume, tmp_path):
    import tifffile

    from xct2kg.cli import main
    from xct2kg.packing import read_packing

    vol, _ = volume
    path = tmp_path / "v.tif"
    tifffile.imwrite(path, vol, imagej=True)
    assert main(["detect", str(path), "--diameter", "12", "--out", str(tmp_path / "w.csv"),
                 "--quiet"]) == 0
    assert main(["detect", str(path), "--diameter", "12", "--chunk-slices", "30",
                 "--scheduler", "synchronous", "--out", str(tmp_path / "c.csv"),
                 "--quiet"]) == 0
    w, c = read_packing(tmp_path / "w.csv"), read_packing(tmp_path / "c.csv")
    assert w.n == c.n
    assert np.sqrt(np.mean(cKDTree(w.positions).query(c.positions)[0] ** 2)) < 0.01
    # the per-grain centre error and the diameter uncertainty reach the statistics
    assert "centre_error" in c.extras and np.all(c.extras["centre_error"] > 0)
    assert 0 < c.metadata["diameter_rel_uncertainty"] < 1e-2
    assert main(["detect", str(path), "--diameter", "12", "--chunk-slices", "0",
                 "--out", str(tmp_path / "x.csv"), "--quiet"]) == 2
    # planned to the memory: this small volume in one task, the same grains
    assert main(["detect", str(path), "--diameter", "12", "--chunk-slices", "auto",
                 "--out", str(tmp_path / "a.csv"), "--quiet"]) == 0
    a = read_packing(tmp_path / "a.csv")
    assert a.n == w.n
    assert np.sqrt(np.mean(cKDTree(w.positions).query(a.positions)[0] ** 2)) < 0.01
    with pytest.raises(SystemExit) as exc:
        main(["detect", str(path), "--diameter", "12", "--chunk-slices", "many",
              "--out", str(tmp_path / "m.csv"), "--quiet"])
    assert exc.value.code == 2


def test_memory_limit_picks_tiles_and_workers():
    # one slab over the limit -> tiles whose estimates fit, as many at once as fit the
    # limit; tiles cover every voxel of the cross-section once; the given 80 slices kept
    from xct2kg.detect.chunked import DETECT_SHARED_BYTES, _task_bytes, plan_tasks

    shape, d, halo = (300, 1500, 1500), 20.0, 27
    slabs, plan, tile, per_task, workers, _, cz = plan_tasks(shape, d, 80, halo, None, 4 << 30,
                                                             cpus=2)
    read_z = max(s[3] - s[2] for s in slabs)
    assert cz == 80 and _task_bytes(read_z, 1500, 1500) > (4 << 30) - DETECT_SHARED_BYTES
    assert tile is not None and DETECT_SHARED_BYTES + workers * per_task <= 4 << 30
    ys = sorted({c[1] for c, _ in plan})
    assert [v for a, b in ys for v in range(a, b)] == list(range(1500))
    assert len(plan) == len(slabs) * len(ys) ** 2
    # a quarter of the limit: smaller tiles, more of them
    small = plan_tasks(shape, d, 80, halo, None, 1 << 30, cpus=2)
    assert small.tile < tile and len(small.plan) > len(plan)
    assert DETECT_SHARED_BYTES + small.workers * small.task_bytes <= 1 << 30
    # a small volume: whole slabs, every CPU
    slabs, plan, tile, per_task, workers, _, _ = plan_tasks((100, 80, 80), 12.0, 24, 19, None,
                                                            4 << 30)
    assert tile is None and len(plan) == len(slabs) and workers == min(os.cpu_count(), 5)
    # the automatic diameter's probe: cropped about the axis to fit, whole when it fits
    from xct2kg.detect.chunked import AUTO_BYTES_PER_VOXEL, DETECT_SHARED_BYTES, _probe_window

    w = _probe_window((300, 1100, 1100), 4 << 30)
    assert [s.stop - s.start for s in w] == [128, 256, 256] and w[1].start == 422
    w = _probe_window((300, 1100, 1100), 1 << 30)
    n = np.prod([s.stop - s.start for s in w])
    assert AUTO_BYTES_PER_VOXEL * n + DETECT_SHARED_BYTES <= 1 << 30
    assert AUTO_BYTES_PER_VOXEL * n + DETECT_SHARED_BYTES > 0.9 * (1 << 30)
    assert abs(w[1].start + w[1].stop - 1100) <= 1
    assert _probe_window((100, 80, 80), 4 << 30)[1:] == (slice(0, 80), slice(0, 80))


def test_tiles_agree_with_whole_volume(volume, capsys):
    # y-x tiles (the task memory no longer grows with the cross-section): the grains and
    # their centres must agree with the whole-volume detection as the z slabs do (same
    # bounds as above), and every task reports one progress line.
    volume, truth = volume
    whole = detect(volume, 12.0, blur=1.0)
    tiled = detect_chunked(volume, 12.0, chunk_slices=38, tile=38, memory_limit=None,
                           scheduler="threads", progress=True)
    assert tiled.info["tile"] == 38 and tiled.info["halo"] == 25  # ceil(1.5 d + 4 blur + 3)
    n_tasks = len(tiled.info["slabs"])
    assert n_tasks == 2 * 2 * 2
    err = capsys.readouterr().err
    assert err.count("detect: slab ") == n_tasks and f"slab {n_tasks}/{n_tasks}" in err
    a = whole.centres[(whole.flag & FLAG_OUTSIDE) == 0]
    b = tiled.centres[(tiled.flag & FLAG_OUTSIDE) == 0]
    assert len(a) == len(b)  # each grain owned by exactly one tile
    dist, _ = cKDTree(a).query(b)
    print(f"\n{len(b)} grains, {n_tasks} tiles: tiled - whole max {dist.max():.2e} voxel, "
          f"RMS {np.sqrt(np.mean(dist**2)):.2e}")
    assert_agree_in_bulk(dist, b, volume.shape)
    err_whole = np.sqrt(np.mean(cKDTree(truth).query(a)[0] ** 2))
    err_tiled = np.sqrt(np.mean(cKDTree(truth).query(b)[0] ** 2))
    assert err_tiled < 1.05 * err_whole


def test_auto_plan_agrees_with_whole_volume(volume, capsys):
    # chunk_slices="auto" under a limit that holds one task of 0.8 of the volume (not the
    # whole): the planner's slabs or tiles, and the grains of the whole-volume detection
    # within the bounds above
    from xct2kg.detect.chunked import (BLOCK_BYTES_PER_VOXEL, DETECT_BYTES_PER_VOXEL,
                                       DETECT_FIXED_BYTES, DETECT_SHARED_BYTES)

    volume, truth = volume
    task = DETECT_FIXED_BYTES + (DETECT_BYTES_PER_VOXEL + BLOCK_BYTES_PER_VOXEL) \
        * volume.size * 0.8
    limit = DETECT_SHARED_BYTES + task
    whole = detect(volume, 12.0, blur=1.0)
    auto = detect_chunked(volume, 12.0, chunk_slices="auto", memory_limit=limit,
                          scheduler="threads", progress=True, cpus=2)
    info = auto.info
    assert DETECT_SHARED_BYTES + info["workers"] * info["task_bytes"] <= limit
    assert len(info["slabs"]) >= 2 and info["read_ratio"] > 1
    err = capsys.readouterr().err
    assert f"reads {info['read_ratio']:.2f}x the volume's voxels" in err
    a = whole.centres[(whole.flag & FLAG_OUTSIDE) == 0]
    b = auto.centres[(auto.flag & FLAG_OUTSIDE) == 0]
    assert len(a) == len(b)
    dist, _ = cKDTree(a).query(b)
    print(f"\n{len(b)} grains, {len(info['slabs'])} tasks (tile {info['tile']}, "
          f"{info['chunk_slices']} slices, reads {info['read_ratio']:.2f}x): auto - whole max "
          f"{dist.max():.2e} voxel, RMS {np.sqrt(np.mean(dist**2)):.2e}")
    assert_agree_in_bulk(dist, b, volume.shape)
    err_whole = np.sqrt(np.mean(cKDTree(truth).query(a)[0] ** 2))
    err_auto = np.sqrt(np.mean(cKDTree(truth).query(b)[0] ** 2))
    assert err_auto < 1.05 * err_whole
