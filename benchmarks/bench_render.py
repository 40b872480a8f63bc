"""Benchmark of the synthetic tomogram renderer (issue 5). Not a timed test.

Cases (each in its own child process, so peak RSS is per case):

- ``clean-1k`` / ``clean-10k``: exact partial-volume field of ~1000 / 10^4 beads at d = 20
  voxels (crops of the embedded Baranau LS packing, periodic images drawn), in memory;
- ``imaging-1k`` / ``imaging-10k``: the same with blur sigma 1 voxel + Gaussian noise SNR 5,
  uint16;
- ``stack-10k``: ``write_stack`` chunk by chunk into a TIFF (blur + noise, uint16);
- ``kalisphera-1k`` / ``kalisphera-10k``: spam's kalisphera on the same spheres, when spam
  imports (``pip install spam``; or ``--spam-path DIR`` for a ``pip install --target`` dir);
- ``--full``: ``stack-150k``, 150,000 beads in a 1000^3 volume (the reference packing tiled
  periodically, d = 20.2 voxels), written chunk by chunk: time and peak RSS.

Prints voxels per second, beads per second and peak RSS; ratios against kalisphera.

Usage::

    python benchmarks/bench_render.py [--full] [--threads N] [--spam-path DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

D_VOX = 20.0


def _packing_crop(n_beads: float):
    """Crop (packing units, d = 1) of the periodic reference holding ~n_beads beads."""
    from xct2kg.packing import read_xyzd

    p = read_xyzd(ROOT / "xct2kg" / "data" / "baranau_ls_N10000.xyzd")
    density = p.n / p.domain.volume
    side = (n_beads / density) ** (1 / 3)
    return p, ((0.0, 0.0, 0.0), (side, side, side))


def _plan(n_beads: float, vpd: float = D_VOX):
    from synthetic.render import plan_render

    p, crop = _packing_crop(n_beads)
    if n_beads == 10000:
        return plan_render(p, vpd)  # the whole periodic box
    return plan_render(p, vpd, crop=crop)


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def case(name: str, spam_path: str | None) -> dict:
    from synthetic import render as R

    n = {"1k": 1000, "10k": 10000, "150k": 150000}[name.split("-")[1]]
    if name == "stack-150k":
        p, _ = _packing_crop(1)
        side = 1000 / (D_VOX * 1.0103)  # ~49.5 d: 1000 voxels at d = 20.2
        plan = R.plan_render(p, D_VOX * 1.0103, crop=((0, 0, 0), (side, side, side)))
    else:
        plan = _plan(n)
    # compile (cached on disk after the first run) outside the timing
    R.sphere_field(plan.centres_zyx[:3], plan.radii[:3], (8, 8, 8))
    rss0 = _peak_rss_mib()
    nvox = plan.n_voxels
    t = time.perf_counter()
    cpu = time.process_time()
    if name.startswith("clean"):
        R.render(plan, clean=True, memory_budget=1 << 34)
    elif name.startswith("imaging"):
        R.render(plan, imaging=R.Imaging(blur=1.0, snr=5.0, dtype="uint16"), seed=1,
                 memory_budget=1 << 34)
    elif name.startswith("stack"):
        with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
            R.write_stack(plan, Path(tmp) / "S.tif",
                          imaging=R.Imaging(blur=1.0, snr=5.0, dtype="uint16"), seed=1,
                          memory_budget=1 << 30, progress=name == "stack-150k")
            size = (Path(tmp) / "S.tif").stat().st_size
    elif name.startswith("kalisphera"):
        if spam_path:
            sys.path.insert(0, spam_path)
        try:
            import spambind.kalisphera  # noqa: F401 - spam's C kernel
        except Exception as exc:  # noqa: BLE001 - report why, do not fail the benchmark
            return {"case": name, "skipped": f"spam does not import: {exc!r}"[:200]}
        from spambind.kalisphera import kalispheraToolkit

        vol = np.zeros(plan.shape, dtype=np.float64)
        shape = np.array(plan.shape)
        t = time.perf_counter()
        cpu = time.process_time()
        # kalisphera's voxel convention is ours (centres at integers). spam's makeSphere
        # allocates a whole-volume temporary per sphere, so call its C kernel on each
        # sphere's bounding block instead (the fastest fair use of it).
        for c, r in zip(plan.centres_zyx, plan.radii):
            lo = np.floor(c - r - 4).astype(int)
            hi = np.ceil(c + r + 5).astype(int)
            blk = np.zeros(tuple(hi - lo), dtype=np.float64)  # whole sphere: no clipping
            kalispheraToolkit.kalisphera(blk, (c - lo).astype("<f8"), float(r))
            a = np.maximum(lo, 0)
            b = np.minimum(hi, shape)
            vol[a[0]:b[0], a[1]:b[1], a[2]:b[2]] += blk[a[0] - lo[0]:b[0] - lo[0],
                                                         a[1] - lo[1]:b[1] - lo[1],
                                                         a[2] - lo[2]:b[2] - lo[2]]
        dt = time.perf_counter() - t
        cpu = time.process_time() - cpu
        ours = R.sphere_field(plan.centres_zyx, plan.radii, plan.shape, dtype=np.float64)
        np.clip(vol, 0, 1, out=vol)
        return {"case": name, "seconds": dt, "cpu_seconds": cpu, "shape": list(plan.shape),
                "voxels": nvox, "spheres": int(plan.radii.size), "Mvox_per_s": nvox / dt / 1e6,
                "max_abs_diff_vs_ours": float(np.abs(vol - ours).max()),
                "peak_rss_MiB": _peak_rss_mib()}
    dt = time.perf_counter() - t
    cpu = time.process_time() - cpu
    out = {"case": name, "seconds": dt, "cpu_seconds": cpu, "shape": list(plan.shape),
           "voxels": nvox,
           "spheres": int(plan.radii.size), "Mvox_per_s": nvox / dt / 1e6,
           "beads_per_s": plan.radii.size / dt, "peak_rss_MiB": _peak_rss_mib(),
           "rss_before_MiB": rss0}
    if name.startswith("stack"):
        out["tif_MiB"] = size / 2**20
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also the 150k-bead 1000^3 stack")
    ap.add_argument("--threads", type=int, help="numba threads (default: numba's)")
    ap.add_argument("--spam-path", help="directory holding an installed spam package")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--cases", nargs="+", help="run only these cases")
    args = ap.parse_args(argv)
    if args.case:
        if args.threads:
            import numba
            numba.set_num_threads(args.threads)
        print(json.dumps(case(args.case, args.spam_path)))
        return 0
    cases = args.cases or ["clean-1k", "kalisphera-1k", "imaging-1k", "clean-10k",
                           "kalisphera-10k", "imaging-10k", "stack-10k"]
    if args.full and not args.cases:
        cases.append("stack-150k")
    import numba
    print(f"# bench_render: {os.cpu_count()} CPUs, numba threads "
          f"{args.threads or numba.get_num_threads()}, d = {D_VOX} voxels")
    results = {}
    for name in cases:
        cmd = [sys.executable, __file__, "--case", name]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        if args.spam_path:
            cmd += ["--spam-path", args.spam_path]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode:
            print(f"{name}: failed\n{proc.stderr[-2000:]}")
            continue
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        results[name] = res
        if "skipped" in res:
            print(f"{name:16s} skipped: {res['skipped']}")
            continue
        extra = ""
        if name.startswith("kalisphera"):
            extra = f"  max|kalisphera - ours| = {res['max_abs_diff_vs_ours']:.2e}"
        elif "tif_MiB" in res:
            extra = f"  tif {res['tif_MiB']:.0f} MiB"
        print(f"{name:16s} {res['seconds']:8.2f} s (cpu {res['cpu_seconds']:7.2f} s) "
              f"{res['Mvox_per_s']:8.1f} Mvox/s  "
              f"shape {'x'.join(map(str, res['shape']))}  spheres {res['spheres']}  "
              f"peak RSS {res['peak_rss_MiB']:.0f} MiB{extra}")
    for size in ("1k", "10k"):
        a, b = results.get(f"clean-{size}"), results.get(f"kalisphera-{size}")
        if a and b and "seconds" in b:
            print(f"speed-up vs kalisphera ({size}): {b['seconds'] / a['seconds']:.1f}x wall, "
                  f"{b['cpu_seconds'] / a['cpu_seconds']:.1f}x cpu")
    return 0


if __name__ == "__main__":
    sys.exit(main())
