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

``--scan NAME.tif`` benchmarks a rendered CT scan instead (``NAME.truth.csv`` next to it, as
``benchmarks/make_ct_scans.py`` writes them; ``--diameter`` its voxels per bead), through
:func:`xct2kg.analyse.detect_stack` (the container search included). ``--stages`` (issue 15)
times every stage of the detector -- field of view, normalise, correlation (FFT, template,
peaks), each fit (its model + global sums and per-grain normal-equation kernels), the
residual pass, level drift, the unmodelled mask, FOV distances, the container, the centre
errors (neighbour coupling; residual autocorrelation with the learned edge profile, on
z slabs over 8.4 Mvoxel: ``noise.sample_slabs``),
optionally ``--labels`` (watershed) -- in CPU seconds (``time.process_time``: all threads of the
process, so a shared machine inflates it less than wall time) and prints per stage the
CPU-s, CPU-s per Mvoxel, Mvoxel per CPU-s (on 2 idle cores the wall-clock throughput of a
well-threaded stage is about twice that) and the ratio to a reference measured in the same
run: one forward + inverse real FFT of the volume (float32, CPU-s).

Measured (issue 15, 2026-12-24, 2 cores, every other job paused, two runs each alternating
with the tree before, 92710a4): pour_d12 (15.8 Mvoxel, 6392 grains) 6.84-7.77 s wall,
12.38-12.74 CPU-s = 2.04-2.31 Mvoxel/s (before 7.75-8.21 s, 14.23-15.05 CPU-s: its refit
after a residual pass that adds no grain is gone); the 192^3 cube 3.86-3.87 s, 7.03-7.05
CPU-s = 1.83 Mvoxel/s (unchanged: its residual pass adds grains, so it refits).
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


def load_scan(path):
    """A rendered CT scan and its truth: (volume, truth centres z, y, x in voxels)."""
    import tifffile

    vol = tifffile.imread(path)
    truth = Path(path).with_suffix("").as_posix() + ".truth.csv"
    tr = np.genfromtxt(truth, delimiter=",", names=True)
    return vol, np.c_[tr["z"], tr["y"], tr["x"]]


#: (module, attribute, stage label) of the detector's stages, timed by wrapping them
STAGES = [
    ("xct2kg.detect.pipeline", "field_of_view", "field of view"),
    ("xct2kg.detect.pipeline", "normalise", "normalise"),
    ("xct2kg.detect.pipeline", "autocorrelation_diameter", "diameter auto"),
    ("xct2kg.detect.pipeline", "estimate_diameter", "diameter auto"),
    ("xct2kg.detect.pipeline", "locate", "correlate+peaks"),
    ("xct2kg.fft", "rfftn", "  FFT"),
    ("xct2kg.fft", "irfftn", "  FFT"),
    ("xct2kg.detect.locate", "_local_maxima", "  peaks (local maxima)"),
    ("xct2kg.detect.pipeline", "refine", "fit"),
    ("xct2kg.detect.fit", "_model_sums_kernel", "  model + global sums"),
    ("xct2kg.detect.fit", "_gn_kernel", "  grain normal equations"),
    ("xct2kg.detect.pipeline", "render_model", "model images"),
    ("xct2kg.detect.pipeline", "unmodelled_mask", "unmodelled mask"),
    ("xct2kg.detect.pipeline", "level_field", "level drift"),
    ("xct2kg.detect.pipeline", "apply_level_field", "level drift"),
    ("xct2kg.detect.pipeline", "_fov_distance", "FOV distances"),
    ("xct2kg.detect.pipeline", "_residual_over_noise", "quality"),
    ("xct2kg.detect.container", "find_container", "container"),
    ("xct2kg.detect.pipeline", "neighbour_coupling", "neighbour coupling"),
    ("xct2kg.detect.pipeline", "centre_std_inflation", "centre errors"),
    ("xct2kg.detect.psf", "learn_profile", "  learned edge profile"),
    ("xct2kg.detect.noise", "_autocovariance_sums", "  residual autocorrelation"),
    ("xct2kg.detect.labels", "watershed_labels", "watershed labels"),
]
#: calls of these stages after the first are the residual pass (correlation): labelled by
#: call number
_CALLS = {"correlate+peaks": ("correlate+peaks", "residual pass")}


def _fit_label(kw):
    """The fit a ``refine`` call is, from its arguments: the coarse fit (``final=False``),
    a refit only refitted from (``quality=False``: after the residual pass, when it adds
    grains; the beam-hardening check) or a final fit."""
    if kw.get("final", True) is False:
        return "fit: coarse"
    return "fit: refit" if kw.get("quality", True) is False else "fit: final"


class StageTimer:
    """Wrap the detector's stage functions (:data:`STAGES`) and sum their CPU and wall
    time per stage (inclusive: a stage's sub-stages, indented, are part of it)."""

    def __init__(self):
        self.cpu, self.wall, self.calls, self._saved = {}, {}, {}, []
        self._depth = 0  # top-level stages running (one inside another counts as a sub-stage)

    def _wrap(self, f, label):
        import functools

        @functools.wraps(f)
        def timed(*a, **k):
            n = self.calls.get(label, 0)
            self.calls[label] = n + 1
            names = _CALLS.get(label)
            key = names[min(n, len(names) - 1)] if names else (
                _fit_label(k) if label == "fit" else label)
            top = not label.startswith(" ")
            if top and self._depth:
                key = "  " + key + " (in a stage)"
            self._depth += top
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                self._depth -= top
                self.cpu[key] = self.cpu.get(key, 0.0) + time.process_time() - c0
                self.wall[key] = self.wall.get(key, 0.0) + time.perf_counter() - t0
        return timed

    def __enter__(self):
        import importlib

        for mod, name, label in STAGES:
            m = importlib.import_module(mod)
            if hasattr(m, name):
                self._saved.append((m, name, getattr(m, name)))
                setattr(m, name, self._wrap(getattr(m, name), label))
        return self

    def __exit__(self, *exc):
        for m, name, f in reversed(self._saved):
            setattr(m, name, f)


def fft_reference_cpu(shape, repeat=3):
    """CPU seconds of one forward + inverse real FFT of a float32 volume (best of
    ``repeat``, default backend): the in-run reference of the stage table."""
    from xct2kg import fft

    a = np.random.default_rng(0).random(fft.fast_shape(shape), dtype=np.float32)
    fft.irfftn(fft.rfftn(a), a.shape)  # plan / warm
    best = float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        fft.irfftn(fft.rfftn(a), a.shape)
        best = min(best, time.process_time() - c0)
    return best


def stage_table(timer, nvox, cpu_total, wall_total, ref_cpu):
    """Rows (stage, CPU-s, CPU-s/Mvoxel, Mvoxel/CPU-s, wall-s, ratio to the FFT reference)
    and their text rendering."""
    mv = nvox / 1e6
    rows = []
    order = [lab for _, _, lab in STAGES]
    keys = sorted(timer.cpu, key=lambda k: min(
        [i for i, lab in enumerate(order) if lab == k or k in _CALLS.get(lab, ())
         or (lab == "fit" and k.startswith("fit: "))] or [99]))
    keys = [k for k in keys if not k.endswith("(in a stage)")] + \
        [k for k in keys if k.endswith("(in a stage)")]
    for k in keys + ["TOTAL"]:
        c = cpu_total if k == "TOTAL" else timer.cpu[k]
        w = wall_total if k == "TOTAL" else timer.wall[k]
        rows.append({"stage": k, "cpu_s": c, "cpu_s_per_mvoxel": c / mv,
                     "mvoxel_per_cpu_s": mv / c if c > 0 else float("inf"), "wall_s": w,
                     "ratio_to_fft": c / ref_cpu})
    lines = [f"{'stage':28s} {'CPU-s':>8s} {'CPU-s/Mvox':>10s} {'Mvox/CPU-s':>10s} "
             f"{'wall-s':>8s} {'x FFT':>7s}"]
    for r in rows:
        lines.append(f"{r['stage']:28s} {r['cpu_s']:8.2f} {r['cpu_s_per_mvoxel']:10.3f} "
                     f"{r['mvoxel_per_cpu_s']:10.2f} {r['wall_s']:8.2f} {r['ratio_to_fft']:7.2f}")
    top = sum(r["cpu_s"] for r in rows[:-1] if not r["stage"].startswith(" "))
    lines.append(f"reference: one forward + inverse rFFT of the volume = {ref_cpu:.3f} CPU-s; "
                 f"untimed rest = {cpu_total - top:.2f} CPU-s")
    return rows, "\n".join(lines)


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


def _threading_layer():
    """numba's threading layer after the warm-up (``omp`` is GNU OpenMP here: its idle
    worker threads spin for a while after each parallel kernel unless
    ``OMP_WAIT_POLICY=PASSIVE``, which the CPU-s of short kernels show)."""
    import numba

    try:
        return numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet
        return None


class _Nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--diameter", type=float, default=20.0)
    ap.add_argument("--blur", type=float, default=1.0)
    ap.add_argument("--snr", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scan", help="a rendered CT scan NAME.tif (NAME.truth.csv next to it) "
                    "instead of the LS cube; --diameter is its voxels per bead")
    ap.add_argument("--stages", action="store_true",
                    help="per-stage CPU time table (Mvoxel/CPU-s, ratio to one FFT)")
    ap.add_argument("--labels", action="store_true", help="with --stages: time the "
                    "watershed labels too")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)

    from xct2kg import fft
    from xct2kg.analyse import detect_stack
    from xct2kg.detect import cramer_rao_rms, detect

    t0 = time.perf_counter()
    if args.scan:
        vol, truth = load_scan(args.scan)
        small = np.ascontiguousarray(vol[:64, :96, :96])
    else:
        vol, truth = make_case(args.size, args.diameter, args.blur, args.snr, args.seed)
        small, _ = make_case(64, args.diameter, args.blur, args.snr, args.seed)
    t_render = time.perf_counter() - t0
    # warm-up: numba compilation (cached on disk after the first run) and FFT plans
    detect(small, args.diameter, blur=args.blur)
    backend = fft.default_backend()
    fft_times = fft.measure_backends(vol.shape)
    ref_cpu = fft_reference_cpu(vol.shape) if args.stages else None
    timer = StageTimer() if args.stages else None
    with _PeakRSS() as mem, (timer or _Nothing()):
        t0 = time.perf_counter()
        c0 = time.process_time()
        if args.scan:
            det, _ = detect_stack(vol, args.diameter, blur=args.blur)
        else:
            det = detect(vol, args.diameter, blur=args.blur)
        if args.labels:
            from xct2kg.detect import normalise, watershed_labels

            norm, _, _ = normalise(vol, levels=(det.void_level, det.grain_level))
            watershed_labels(norm, det.centres, det.diameter)
            del norm
        t_det = time.perf_counter() - t0
        cpu_det = time.process_time() - c0
    res = {
        "shape": list(vol.shape), "diameter": args.diameter, "blur": args.blur, "snr": args.snr,
        "threads": fft.default_threads(), "numba_threading_layer": _threading_layer(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "render_s": t_render, "detect_s": t_det,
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
    if res["rms_ge_d"] and not args.scan:
        res["ratio_rms_to_cramer_rao"] = res["rms_ge_d"] / res["cramer_rao_rms_d"]
    res["mvoxel"] = vol.size / 1e6
    res["cpu_s_per_mvoxel"] = cpu_det / res["mvoxel"]
    res["mvoxel_per_s"] = res["mvoxel"] / t_det
    table = None
    if timer is not None:
        res["fft_reference_cpu_s"] = ref_cpu
        res["stages"], table = stage_table(timer, vol.size, cpu_det, t_det, ref_cpu)
    print(json.dumps(res, indent=1))
    if table:
        print(table)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
