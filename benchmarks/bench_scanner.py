"""Projector and FBP timings of the scanner mode: astra-toolbox (CPU) vs scikit-image.

One slice (default 318 x 318, 720 angles over 180 deg, as DESIGN.md section 7) of a
uniform disk: forward projection and Hann-filtered back projection, CPU seconds (process
time, so the load of a shared machine inflates them less than wall time), best of
``--repeat``; plus the whole per-slice scanner pipeline (two projections, polychromatic
beam, Poisson, detector blur, gains, log, FBP) and the attenuation each backend recovers.

    PYTHONPATH=. python3 benchmarks/bench_scanner.py [--n 318] [--angles 720] [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from synthetic import scanner as S


def _best(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=318)
    ap.add_argument("--angles", type=int, default=720)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    n, na = args.n, args.angles
    mu = 0.02
    g, _ = S.cylinder_phantom(1, n, 0.38 * n)
    img = g[0] * mu
    inner = np.hypot(*(np.mgrid[:n, :n] - (n - 1) / 2)) < 0.3 * n
    rows = []
    backends = ["astra", "skimage"] if S.astra_available() else ["skimage"]
    for backend in backends:
        proj = S._Parallel(n, n, na, "hann", backend)
        try:
            t_fp, sino = _best(lambda: proj.project(img), args.repeat)
            t_bp, rec = _best(lambda: proj.reconstruct(sino), args.repeat)
        finally:
            proj.close()
        sc = S.Scanner(S.Beam.two_energy(mu, 2.5), n_angles=na, flux=1e3, gain_error=0.003,
                       detector_blur=0.5, filter="hann", backend=backend)
        t_all, _ = _best(lambda: S.scan_fields(g, sc, seed=1), args.repeat)
        rows.append((backend, t_fp, t_bp, t_all, float(rec[inner].mean() / mu)))
    if S.astra_available():
        sc = S.Scanner(S.Beam.two_energy(mu, 2.5), geometry="fan", n_angles=2 * na, flux=1e3,
                       gain_error=0.003, detector_blur=0.5, filter="hann")
        t_fan, _ = _best(lambda: S.scan_fields(g, sc, seed=1), args.repeat)
        rows.append(("astra fan (360 deg, 2x angles, rebinned)", np.nan, np.nan, t_fan, np.nan))
    print(f"one {n} x {n} slice, {na} angles; CPU seconds (best of {args.repeat})")
    print(f"{'backend':<42} {'project':>8} {'FBP':>8} {'scan slice':>11} {'mu/true':>8}")
    for b, fp, bp, al, ratio in rows:
        print(f"{b:<42} {fp:8.3f} {bp:8.3f} {al:11.3f} {ratio:8.4f}")
    if len(rows) >= 2 and rows[0][0] == "astra":
        a, s = rows[0], rows[1]
        print(f"skimage / astra: project {s[1] / a[1]:.2f}x, FBP {s[2] / a[2]:.2f}x, "
              f"scan slice {s[3] / a[3]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
