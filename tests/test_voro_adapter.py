"""xct2kg._voro_adapter: the private pyvoro2 core call equals pyvoro2's public API.

The adapter is the only module that uses ``pyvoro2.api._require_core``; these tests make a
binding change that breaks it fail here, not silently in the statistics.
"""

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
import pyvoro2

from xct2kg._voro_adapter import PYVORO2_REQUIREMENT, tessellate

TOL_V = 1e-12  # relative: the same voro++ code on the same doubles (only block grids differ)


def test_pin_matches_pyproject_and_installed_version():
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    deps = tomllib.loads(pyproject.read_text())["project"]["dependencies"]
    pin = next(d for d in deps if d.startswith("pyvoro2"))
    assert pin == "pyvoro2" + PYVORO2_REQUIREMENT
    lo, hi = re.match(r">=([\d.]+),<([\d.]+)", PYVORO2_REQUIREMENT).groups()
    version = tuple(int(v) for v in pyvoro2.__version__.split(".")[:2])
    assert tuple(map(int, lo.split("."))) <= version < tuple(map(int, hi.split(".")))


def _public(pts, L, periodic, radii=None, vertices=False):
    dom = (pyvoro2.OrthorhombicCell(bounds=((0, L),) * 3, periodic=(True,) * 3) if periodic
           else pyvoro2.Box(bounds=((0, L),) * 3))
    kw = {"mode": "power", "radii": radii} if radii is not None else {}
    res = pyvoro2.compute(pts, domain=dom, return_vertices=vertices, return_adjacency=False,
                          return_faces=False, output="cells", **kw)
    return sorted(res, key=lambda c: c["id"])


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("laguerre", [False, True])
def test_volumes_equal_public_api(periodic, laguerre):
    rng = np.random.default_rng(2)
    L = 6.0
    pts = rng.random((300, 3)) * L
    radii = rng.uniform(0.1, 0.3, 300) if laguerre else None
    ours = tessellate(pts, radii, ((0, L),) * 3, (periodic,) * 3)
    theirs = _public(pts, L, periodic, radii)
    assert ours.present.all() and len(theirs) == 300
    np.testing.assert_allclose(ours.volume, [c["volume"] for c in theirs], rtol=TOL_V, atol=0)
    assert ours.volume.sum() == pytest.approx(L ** 3, rel=1e-9)


def test_vertices_equal_public_api():
    rng = np.random.default_rng(3)
    L = 5.0
    pts = rng.random((200, 3)) * L
    ours = tessellate(pts, None, ((0, L),) * 3, (False,) * 3, with_vertices=True)
    theirs = _public(pts, L, False, vertices=True)
    assert sorted(ours.block_ids.tolist()) == list(range(200))
    for cid, s, k in zip(ours.block_ids, ours.block_starts, ours.block_counts):
        mine = ours.vertices[s:s + k]
        ref = np.asarray(theirs[cid]["vertices"], float)
        assert mine.shape == ref.shape
        # same vertex set (voro++ may list them in another order with other block grids)
        np.testing.assert_allclose(np.sort(mine, axis=0), np.sort(ref, axis=0), rtol=0,
                                   atol=1e-12 * L)


@pytest.mark.parametrize("was_on", [True, False])
def test_garbage_collector_state_is_restored(was_on):
    # tessellate switches the cyclic collector off around voro++'s per-cell dicts; it must
    # hand back the caller's setting, also when the call fails
    import gc

    pts = np.random.default_rng(0).random((50, 3))
    (gc.enable if was_on else gc.disable)()
    try:
        assert tessellate(pts, None, ((0, 1),) * 3, (False,) * 3).volume.sum() == \
            pytest.approx(1.0, rel=1e-12)   # cells tile the unit box (round-off)
        assert gc.isenabled() is was_on
        with pytest.raises(Exception):
            tessellate(pts, np.ones(3), ((0, 1),) * 3, (False,) * 3)   # radii of wrong length
        assert gc.isenabled() is was_on
    finally:
        gc.enable()
