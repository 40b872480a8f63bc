"""Voronoi benchmark: our cell_volumes path vs a direct freud call on the same points.

Prints cells/s for 10^4 and 1.5x10^5 cells, periodic and cylinder, plain and Laguerre, and
the ratio to freud (periodic, 2 threads, float32) measured in the same run, both in wall time
and in CPU time (this process and its children: freud's threads, our slab processes), per
cell. For the bounded (cylinder) cases a ``workers=2`` row times the z-slab processes
(``cell_volumes(..., workers=2)``, CPU time including the children's), and a ``voro++ only``
row gives the floor: the bare tessellation call, without the input check and the
boundary-reach flags. Machines here are
noisy and shared, so only the ratios measured in one process mean anything: freud is timed
again beside every row (freud, ours, freud, ours, ...; best of each), so that a change of
load during the run moves both sides of a ratio. On a loaded machine the CPU-time ratio is
the steadier one; the wall-time ratio is the one that shows the second thread at work
(freud's, and ours for the boundary reach, which runs beside voro++).

    python benchmarks/bench_voronoi.py [--sizes 10000 150000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from xct2kg._voro_adapter import tessellate
from xct2kg.packing import Cylinder, Packing, PeriodicBox
from xct2kg.voronoi import cell_volumes


def dense_points(n, seed):
    """A jammed-like density without jamming: random points at 1/<V> of phi = 0.64, d = 1."""
    rng = np.random.default_rng(seed)
    L = (n * np.pi / 6 / 0.64) ** (1 / 3)
    return rng.random((n, 3)) * L, L


def _cpu():
    own = time.process_time()
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own + ch.ru_utime + ch.ru_stime


def _timed(fn):
    t, c = time.perf_counter(), _cpu()
    fn()
    return time.perf_counter() - t, _cpu() - c


def best_of_pair(ref, fn, repeat):
    """Best (wall, cpu) seconds of ``ref`` and of ``fn``, called alternately ``repeat``
    times each (a pause after ``ref``: freud's TBB workers spin a while after it, and their
    CPU time would count as ours)."""
    best = np.full((2, 2), np.inf)
    for _ in range(repeat):
        for row, f in enumerate((ref, fn)):
            best[row] = np.minimum(best[row], _timed(f))
            if row == 0:
                time.sleep(1.0)
    return tuple(best[0]), tuple(best[1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 150_000])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    import freud

    freud.parallel.set_num_threads(2)
    print(f"{'N':>8} {'case':<29} {'wall s':>7} {'cells/s':>9} {'freud s':>8} "
          f"{'wall ratio':>10} {'cpu s':>7} {'freud cpu':>9} {'cpu ratio':>9}")
    for n in args.sizes:
        pts, L = dense_points(n, seed=n)
        box = freud.box.Box.cube(L)
        shifted = (pts - L / 2).astype(np.float32)

        def run_freud():
            v = freud.locality.Voronoi()
            v.compute((box, shifted))
            return np.asarray(v.volumes)

        run_freud()    # warm-up (thread pool, caches)
        time.sleep(1.0)
        rng = np.random.default_rng(1)
        radii = 0.5 * rng.lognormal(0, 0.05, n)
        periodic = Packing(pts, radii, PeriodicBox((L, L, L)), diameter=1.0)
        cyl = Cylinder((L / 2, L / 2), L / 2, 0.0, L)
        inside = cyl.distance_to_boundary(pts) > 0
        cylinder = Packing(pts[inside], radii[inside], cyl, diameter=1.0)
        cases = [("periodic", periodic, False), ("periodic laguerre", periodic, True),
                 ("cylinder", cylinder, False), ("cylinder laguerre", cylinder, True)]
        for name, pk, lag in cases:
            runs = [(name, lambda: cell_volumes(pk, laguerre=lag))]
            if not pk.periodic:
                rr = pk.radii if lag else None
                runs.append((name + " workers=2", lambda: cell_volumes(pk, laguerre=lag,
                                                                       workers=2)))
                runs.append((name + " voro++ only", lambda: tessellate(
                    pk.positions, rr, pk.domain.bounds(), (False,) * 3)))
            for label, fn in runs:
                fn()       # warm-up (numba caches, the first-call thread start)
                (t_freud, c_freud), (t, c) = best_of_pair(run_freud, fn, args.repeat)
                tf, cf = t_freud * pk.n / n, c_freud * pk.n / n   # freud, same cell count
                print(f"{pk.n:>8} {label:<29} {t:7.2f} {pk.n / t:9.0f} {tf:8.2f} "
                      f"{t / tf:10.2f} {c:7.2f} {cf:9.2f} {c / cf:9.2f}", flush=True)


if __name__ == "__main__":
    main()
