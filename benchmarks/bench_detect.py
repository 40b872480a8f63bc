"""Benchmark of grain detection (issue 6): whole-pipeline time, ratio to one FFT, accuracy.

Renders a cube of the embedded Baranau LS packing (N = 10000, phi = 0.646) with the exact
partial-volume renderer (``synthetic.render``): ``--size`` voxels per side (default 192),
``--diameter`` voxels per bead (20), Gaussian blur ``--blur`` (1) and noise ``--snr`` (10),
about 1100 grains in the default cube. Then runs :func:`xct2kg.detect.detect` and prints, in
the same run:

- detection wall time and CPU time (the machine is shared: CPU seconds / threads is the
  idle-machine estimate), the 1-minute load average, and the ratio of the wall time to one
  forward + inverse real FFT of the volume (float32, the default backend, planned/warm);
- both FFT backends' time for that transform;
- peak RSS increase of the process during detection over the RSS before it, against the
  volume's size as float32 (the issue asks for <= 3x);
- RMS centre error against truth (units of d) for grains >= d and 0.5-1 d from the faces,
  the detection rate for grains with centres >= d/2 inside, false positives, the fitted
  diameter, and the Cramer-Rao bound.

Run: ``python benchmarks/bench_detect.py [--size 192] [--diameter 20] [--blur 1] [--snr 10]``.
Set ``XCT2KG_THREADS`` / ``NUMBA_NUM_THREADS`` to pin the thread count.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

REF = ROOT / "xct2kg" / "data" / "baranau_ls_N10000.xyzd"


def make_case(size, diameter, blur, snr, seed=1, offset=(0.37, 1.71, 2.93)):
    """Render a ``size^3`` crop of the reference LS packing; return (volume, truth z,y,x)."""
    from synthetic.render import Imaging, plan_render, render, truth_packing
    from xct2kg.packing import read_xyzd

    pk = read_xyzd(REF)
    dmin = pk.min_pair_distance()
    pk = pk.replace(radii=np.full(pk.n, 0.5 * dmin), diameter=dmin)
    side = size * dmin / diameter
    lo = np.asarray(offset, float)
    plan = plan_render(pk, voxels_per_diameter=diameter, crop=(lo, lo + side))
    vol = render(plan, imaging=Imaging(blur=blur, snr=snr, dtype="float32"), seed=seed,
                 memory_budget=4 << 30)
    tp = truth_packing(plan)
    zyx = np.asarray(tp.positions)[:, ::-1]
    near = np.all((zyx > -diameter) & (zyx < np.array(vol.shape) + diameter), axis=1)
    return vol, zyx[near]


def score(det, truth, shape, d):
    """Detection rate, false positives and RMS errors (units of d) by distance to faces."""
    from synthetic.score import score_detection

    r = score_detection(det.centres[det.inside], truth, shape, d)
    out = {"n_truth_needed": r["n_needed"], "n_found_needed": r["n_found"],
           "false_positives": r["false_pos"], "n_detected_inside": r["n_detected"]}
    for name, band in (("rms_ge_d", "inner"), ("rms_half_to_d", "band")):
        out[name] = None if np.isnan(r[f"rms3d_{band}"]) else r[f"rms3d_{band}"]
        out["n_" + name] = r[f"n_{band}"]
    return out


class _PeakRSS:
    """Sample the process RSS every 5 ms (ru_maxrss cannot be reset)."""

    def __init__(self):
        self.peak = 0
        self._stop = threading.Event()

    @staticmethod
    def rss():
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * resource.getpagesize()

    def __enter__(self):
        self.base = self.rss()
        self.peak = self.base
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            time.sleep(0.005)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.rss())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--diameter", type=float, default=20.0)
    ap.add_argument("--blur", type=float, default=1.0)
    ap.add_argument("--snr", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)

    from xct2kg import fft
    from xct2kg.detect import cramer_rao_rms, detect

    t0 = time.perf_counter()
    vol, truth = make_case(args.size, args.diameter, args.blur, args.snr, args.seed)
    t_render = time.perf_counter() - t0
    # warm-up: numba compilation (cached on disk after the first run) and FFT plans
    small, _ = make_case(64, args.diameter, args.blur, args.snr, args.seed)
    detect(small, args.diameter, blur=args.blur)
    backend = fft.default_backend()
    fft_times = fft.measure_backends(vol.shape)
    with _PeakRSS() as mem:
        t0 = time.perf_counter()
        c0 = time.process_time()
        det = detect(vol, args.diameter, blur=args.blur)
        t_det = time.perf_counter() - t0
        cpu_det = time.process_time() - c0
    res = {
        "shape": list(vol.shape), "diameter": args.diameter, "blur": args.blur, "snr": args.snr,
        "threads": fft.default_threads(), "render_s": t_render, "detect_s": t_det,
        "detect_cpu_s": cpu_det, "load_average_1min": os.getloadavg()[0],
        "fft_backend": backend, "fft_fwd_inv_s": fft_times,
        "ratio_detect_to_fft": t_det / fft_times[backend],
        "peak_rss_increase_MiB": (mem.peak - mem.base) / 2**20,
        "volume_float32_MiB": vol.size * 4 / 2**20,
        "rss_ratio_to_volume_float32": (mem.peak - mem.base) / (vol.size * 4),
        "n_grains_fitted": len(det), "fitted_diameter": det.diameter,
        "fitted_diameter_std": det.diameter_std, "fitted_blur": det.blur,
        "iterations": det.info.get("n_iter"),
        "stage_seconds": {k[8:]: v for k, v in det.info.items() if k.startswith("seconds_")},
        "cramer_rao_rms_d": cramer_rao_rms(args.diameter, args.blur, args.snr),
    }
    res.update(score(det, truth, vol.shape, args.diameter))
    if res["rms_ge_d"]:
        res["ratio_rms_to_cramer_rao"] = res["rms_ge_d"] / res["cramer_rao_rms_d"]
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
