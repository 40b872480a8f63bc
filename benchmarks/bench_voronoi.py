"""Voronoi benchmark: our cell_volumes path vs a direct freud call on the same points.

Prints cells/s for 10^4 and 1.5x10^5 cells, periodic and cylinder, plain and Laguerre, and
the ratio to freud (periodic, 2 threads, float32) measured in the same run. Machines here
are noisy, so only the ratios measured in one process mean anything.

    python benchmarks/bench_voronoi.py [--sizes 10000 150000] [--repeat 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from xct2kg.packing import Cylinder, Packing, PeriodicBox
from xct2kg.voronoi import cell_volumes


def dense_points(n, seed):
    """A jammed-like density without jamming: random points at 1/<V> of phi = 0.64, d = 1."""
    rng = np.random.default_rng(seed)
    L = (n * np.pi / 6 / 0.64) ** (1 / 3)
    return rng.random((n, 3)) * L, L


def best_of(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 150_000])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    import freud

    freud.parallel.set_num_threads(2)
    print(f"{'N':>8} {'case':<22} {'s':>7} {'cells/s':>10} {'freud s':>8} {'ours/freud':>10}")
    for n in args.sizes:
        pts, L = dense_points(n, seed=n)
        box = freud.box.Box.cube(L)
        shifted = (pts - L / 2).astype(np.float32)

        def run_freud():
            v = freud.locality.Voronoi()
            v.compute((box, shifted))
            return np.asarray(v.volumes)

        t_freud = best_of(run_freud, args.repeat)
        rng = np.random.default_rng(1)
        radii = 0.5 * rng.lognormal(0, 0.05, n)
        periodic = Packing(pts, radii, PeriodicBox((L, L, L)), diameter=1.0)
        cyl = Cylinder((L / 2, L / 2), L / 2, 0.0, L)
        inside = cyl.distance_to_boundary(pts) > 0
        cylinder = Packing(pts[inside], radii[inside], cyl, diameter=1.0)
        cases = [("periodic", periodic, False), ("periodic laguerre", periodic, True),
                 ("cylinder", cylinder, False), ("cylinder laguerre", cylinder, True)]
        for name, pk, lag in cases:
            t = best_of(lambda: cell_volumes(pk, laguerre=lag), args.repeat)
            print(f"{pk.n:>8} {name:<22} {t:7.2f} {pk.n / t:10.0f} {t_freud * pk.n / n:8.2f} "
                  f"{t / (t_freud * pk.n / n):10.2f}", flush=True)


if __name__ == "__main__":
    main()
