"""The fit kernels round the same way whether numba compiled them in this process or loaded
them from its on-disk cache (issue 15: deterministic SIMD).

Reassociated (``fastmath``) sums rounded differently in numba's freshly compiled and
cache-loaded copies, so the first process and a dask worker or a ``--resume``d run differed
in the last bits. The kernels now vectorise blocked partial sums in a fixed order without
``fastmath``. Here process A compiles them into an empty cache, process B loads them from
that cache (with a different thread count), and their outputs must agree bit for bit; the
global sums are also checked against numpy on the model the kernel returns.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# a small fit problem: 40 grains of radius 4.5 in a 36 x 40 x 44 volume, a masked wall,
# every kernel of a fit iteration (model + global sums, centre normal equations on the
# fast and the general path, the model alone)
SCRIPT = r"""
import sys
import numpy as np
from xct2kg.detect import _kernels as K

rng = np.random.default_rng(5)
shape = (36, 40, 44)
cen = rng.uniform([2, 2, 2], np.array(shape) - 2.0, size=(40, 3))
rad = np.full(40, 4.5)
alive = np.ones(40, np.bool_)
s = 1.1
tab = K._table_for(rad, s)
img = (0.05 + 0.9 * K._model_kernel(*shape, cen, rad, s, alive, K._nslab(shape[0]), tab,
                                    128.0)
       + 0.05 * rng.standard_normal(shape)).astype(np.float32)
wmask = np.ones(shape, np.uint8)
wmask[:, :, :3] = 0
gmask = alive.copy()
gmask[::3] = False
S, gsum = K._model_sums_kernel(img, cen, rad, s, alive, K._nslab(shape[0]), 0.95, 0.05, tab,
                               128.0, wmask, gmask)
H, g, _ = K._gn_kernel(img, S, cen, rad, s, 0.95, 0.05, alive, 2.0, tab, 128.0, False,
                       False, wmask)
H2, g2, Q2 = K._gn_kernel(img, S, cen, rad, s, 0.95, 0.05, alive, 2.0, tab, 128.0, True,
                          True, wmask)
S0 = K._model_kernel(*shape, cen, rad, s, alive, K._nslab(shape[0]), tab, 128.0)
np.savez(sys.argv[1], img=img, S=S, gsum=gsum, H=H, g=g, H2=H2, g2=g2, Q2=Q2, S0=S0,
         wmask=wmask)
"""


def _run(out, cache, threads):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), NUMBA_NUM_THREADS=str(threads),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run([sys.executable, "-c", SCRIPT, str(out)], env=env, check=True,
                   timeout=600, cwd=ROOT)
    return np.load(out)


def test_compiled_and_cache_loaded_kernels_agree_bit_for_bit(tmp_path):
    cache = tmp_path / "numba_cache"
    a = _run(tmp_path / "a.npz", cache, 2)  # compiles into the empty cache
    cached = [p for p in cache.rglob("*") if p.suffix in (".nbi", ".nbc")]
    assert any("_kernels" in p.name for p in cached), "process A wrote no kernel cache"
    b = _run(tmp_path / "b.npz", cache, 1)  # loads from it, one thread
    for k in ("S", "gsum", "H", "g", "H2", "g2", "Q2", "S0"):
        assert np.array_equal(a[k], b[k]), f"{k} differs between compiled and cached kernels"
    # the blocked sums are sums: numpy on the returned model (float64, pairwise order)
    # agrees to rounding (1e-12 relative: ~1e5 terms of float32 data summed in float64)
    w = a["wmask"].astype(np.float64)
    S = a["S"].astype(np.float64) * w
    img = a["img"].astype(np.float64) * w
    e = img - (0.05 + 0.9 * S) * w
    ref = {0: w.sum(), 1: S.sum(), 2: (S * S).sum(), 3: img.sum(), 4: (img * S).sum(),
           5: (img * img).sum(), 15: (e * e).sum()}
    for u, v in ref.items():
        assert abs(a["gsum"][u] - v) <= 1e-12 * max(abs(v), 1.0), (u, a["gsum"][u], v)
