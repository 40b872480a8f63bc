"""Paper-size out-of-core benchmark (issue 15 item 1): a poured-like tube, rendered, analysed.

For each ``--n-beads`` it

1. makes a packing in a tube with a floor (``--source``):

   - ``dem``: a LAMMPS pour (:func:`synthetic.dem.pour`, friction 0.5) into a rough tube of
     ``--tube-d`` diameters (default: the tube that gives a column about 1.4 tube diameters
     high, the paper scan's aspect); the real thing, affordable here up to a few thousand
     beads (the 9,614-bead pour took 205-389 CPU-s per friction on this 2-core machine);
   - ``ls`` (**a proxy, not a pour**): the embedded Lubachevsky-Stillinger packing
     (N = 10,000, phi = 0.646, periodic) tiled periodically and cut to an upright cylinder
     with a floor: every bead whose centre lies at least d/2 inside the tube wall and d/2
     above the floor. It has the tube, the floor, the free surface and the cell count of a
     poured sample, but not a pour's wall ordering or its phi gradient; used for the large
     sizes, where a LAMMPS pour on 2 cores is out of reach (hours);
   - ``auto``: ``dem`` up to 3,000 beads, else ``ls``;

   ``--n-beads`` counts the loose beads of a pour; the table's ``n_beads`` is every
   rendered bead, the pour's frozen wall and floor beads included;

2. renders it at ``--diameter`` voxels per bead (default 20) chunk by chunk into a TIFF
   (:func:`synthetic.render.write_stack`, blur 1 voxel, SNR 10, uint16, the tube wall and
   floor as their own grey phase);
3. runs ``python -m xct2kg analyse STACK --diameter auto --chunk-slices auto`` in a child
   process (z slabs or y-x tiles with halos, planned to the 4 GiB memory limit and read from
   the memory-mapped TIFF; per-task progress on stderr) and
   measures its wall time, CPU time (user + system, from ``wait4``) and peak RSS (``wait4``'s
   ``ru_maxrss``, cross-checked by sampling ``/proc/PID/status`` every 0.2 s);
4. scores it against the truth: found % of the true centres at least d/2 inside the volume
   (a detection within d/4), false detections, 3-D centre RMS in d, and ``k`` of the
   analysis's interior cells against the truth ``k`` of the **same beads** (the true cells,
   tessellated from the true centres in the true tube, of the truth beads matched to the
   analysis's used cells), and against the truth's own analysis at the same margin.

It prints one JSON line per size and a table, and checks that the peak RSS stays under
``--rss-limit`` (4 GiB) and does not grow with the volume (with two or more sizes: the
ratio of the peak RSS increments over the fixed interpreter cost against the volume ratio).

Run::

    python benchmarks/bench_paper_size.py                       # scaled-down: 1,500 + 6,000 beads
    python benchmarks/bench_paper_size.py --n-beads 20000 --source ls
    python benchmarks/bench_paper_size.py --paper               # 150,000 beads, ~1100x1100x1500

Machines here are shared and noisy: wall times include the load; CPU seconds do not.

Measured (2026-12-24, ``--paper``, the 2-core machine with every other job paused; the stack,
1421 x 977 x 977 voxels = 1.36 Gvoxel, 2.5 GiB, rendered in 124 CPU-s / 156 s wall): 12 tasks
of 474 slices x 489^2 voxels, one at a time; analyse 728 s wall (1.86 Mvoxel/s), 1256 CPU-s;
peak RSS 3691 MiB (anonymous 3563, file pages 600); 150,000 of 150,000 found, 0 false, RMS
0.00084 d, diameter 19.99988 voxels, k 14.769 (95 % CI 14.65-14.91) on 79,285 interior
cells against 14.770 for the truth cells of the same beads (-0.003 %). Before the FFT plan
cache was bounded (:data:`xct2kg.fft.PLAN_CACHE_BYTES`) the same run peaked at 6029 MiB
(plans of every task shape were kept) in 825 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

REF = ROOT / "xct2kg" / "data" / "baranau_ls_N10000.xyzd"
PAPER_N = 150_000
ASPECT = 1.4  # column height / tube diameter of the paper's scan (1500 / 1100 voxels)
PHI_POUR = 0.60  # packing fraction assumed when sizing a tube for n beads


def tube_for(n: int, aspect: float = ASPECT, phi: float = PHI_POUR) -> float:
    """Inner tube diameter (in d) whose column of ``n`` beads is ``aspect`` diameters high."""
    vol = n * math.pi / 6.0 / phi  # d^3
    return (4.0 * vol / (math.pi * aspect)) ** (1.0 / 3.0)


def dem_packing(n: int, tube_d: float, seed: int, workdir: Path):
    """A LAMMPS pour of ``n`` beads into a rough tube of ``tube_d`` diameters (metres)."""
    from synthetic import dem

    return dem.pour(n, 0.5, seed=seed, workdir=workdir, resume=True, progress=False,
                    container_diameter=float(tube_d))


def ls_tube_packing(n: int, tube_d: float | None, seed: int):
    """The LS proxy: the reference LS packing tiled and cut to a tube with a floor.

    Units of d; the domain a :class:`~xct2kg.packing.Cylinder` of radius ``tube_d / 2``
    from the floor (z = 0) to the top of the highest bead. Beads: centres at least d/2 from
    the wall and the floor, the lowest ``n`` by height (a flat free surface). ``seed``
    shifts the tiling's origin.
    """
    from xct2kg.packing import Cylinder, Packing, read_xyzd

    ref = read_xyzd(REF)
    d = ref.min_pair_distance()  # the jammed packing's contact distance: its diameter
    L = np.asarray(ref.domain.lengths, float) / d
    base = np.mod(np.asarray(ref.positions, float) / d, L)  # wrapped into [0, L)
    D = float(tube_d) if tube_d else tube_for(n, phi=0.64)
    R = 0.5 * D
    height = 1.6 * ASPECT * D + 2.0  # enough for n beads at phi 0.64 before the cut
    # the tiles span [-reps L / 2 - shift, reps L / 2 - shift] across: >= D + 2 L covers the tube
    reps = [int(math.ceil(D / L[0])) + 2, int(math.ceil(D / L[1])) + 2,
            int(math.ceil(height / L[2])) + 1]
    shift = np.random.default_rng(seed).uniform(0.0, 1.0, 3) * L
    grid = np.stack(np.meshgrid(*[np.arange(r) for r in reps], indexing="ij"), -1)
    pos = (base[None, :, :] + (grid.reshape(-1, 1, 3) * L)).reshape(-1, 3) - shift
    pos[:, :2] -= 0.5 * np.array(reps[:2]) * L[:2]  # tube axis at x = y = 0
    keep = (np.hypot(pos[:, 0], pos[:, 1]) <= R - 0.5) & (pos[:, 2] >= 0.5)
    pos = pos[keep]
    pos = pos[np.argsort(pos[:, 2], kind="stable")]
    if len(pos) < n:
        raise SystemExit(f"LS proxy: only {len(pos)} beads in the tube, need {n}")
    pos = pos[:n]
    top = float(pos[:, 2].max()) + 0.5
    return Packing(pos, np.full(n, 0.5), Cylinder((0.0, 0.0), R, 0.0, top), units="d",
                   diameter=1.0, metadata={"source": {
                       "kind": "bench_paper_size.ls_tube_proxy", "reference": REF.name,
                       "tube_d": D, "seed": seed,
                       "note": "periodic LS packing tiled and cut to a tube; not a pour"}})


class _RssSampler(threading.Thread):
    """Samples ``VmRSS`` of a process every ``dt`` seconds (KiB); keeps the maximum, and the
    maxima of its parts ``RssAnon`` (the process's own memory) and ``RssFile`` (pages of
    memory-mapped files it has mapped: they count in RSS but are page cache)."""

    def __init__(self, pid: int, dt: float = 0.2):
        super().__init__(daemon=True)
        self.pid, self.dt, self.peak, self.samples = pid, dt, 0, 0
        self.peak_anon = self.peak_file = 0
        self._stop = threading.Event()

    def run(self):
        path = f"/proc/{self.pid}/status"
        while not self._stop.is_set():
            try:
                with open(path) as fh:
                    for line in fh:
                        if line.startswith("VmRSS:"):
                            self.peak = max(self.peak, int(line.split()[1]))
                            self.samples += 1
                        elif line.startswith("RssAnon:"):
                            self.peak_anon = max(self.peak_anon, int(line.split()[1]))
                        elif line.startswith("RssFile:"):
                            self.peak_file = max(self.peak_file, int(line.split()[1]))
            except OSError:
                return
            self._stop.wait(self.dt)

    def stop(self):
        self._stop.set()


def run_child(cmd: list[str], env: dict, log: Path) -> dict:
    """Run ``cmd``; its stderr shown and kept in ``log``; wall, CPU and peak RSS of it."""
    t0 = time.perf_counter()
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        sampler = _RssSampler(proc.pid)
        sampler.start()

        def pump():
            for line in proc.stderr:
                fh.write(line)
                fh.flush()
                sys.stderr.buffer.write(line)
                sys.stderr.flush()

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        out = proc.stdout.read()
        _, status, ru = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        th.join()
        sampler.stop()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed with exit {proc.returncode}; see {log}")
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime,
            "peak_rss_mib": ru.ru_maxrss / 1024.0, "sampled_rss_mib": sampler.peak / 1024.0,
            "sampled_anon_mib": sampler.peak_anon / 1024.0,
            "sampled_file_mib": sampler.peak_file / 1024.0,
            "stdout": out.decode(errors="replace")}


def baseline_rss(env: dict) -> float:
    """Peak RSS (MiB) of a child that only imports what ``analyse`` imports: the fixed cost."""
    code = ("import xct2kg.analyse, xct2kg.detect, xct2kg.voronoi, xct2kg.report, dask, "
            "scipy.ndimage, matplotlib.pyplot")
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    _, _, ru = os.wait4(proc.pid, 0)
    return ru.ru_maxrss / 1024.0


def _read_cells(path: Path) -> dict:
    """``used`` and ``volume`` of an analysis's cells.csv (its ``reason`` column is text)."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {"used": np.array([int(r["used"]) for r in rows]),
            "volume": np.array([float(r["volume"]) for r in rows])}


def truth_k(out: Path, stack: Path, d: float) -> dict:
    """k of the analysis's used cells against the truth on the same beads and at the same
    margin; found %, false detections and centre RMS against the truth."""
    from scipy.spatial import cKDTree

    from synthetic.score import score_detection
    from xct2kg import kgamma as kg
    from xct2kg.io import read_json
    from xct2kg.packing import read_packing
    from xct2kg.report import compute_stats
    from xct2kg.voronoi import cell_volumes

    from synthetic.render import stack_paths

    paths = stack_paths(stack)
    meta = read_json(paths["json"])
    shape = tuple(meta["shape_zyx"])
    truth = read_packing(paths["truth_csv"])
    det = read_packing(out / "centres.csv")
    summary = read_json(out / "summary.json")
    cells = _read_cells(out / "cells.csv")
    t_zyx = np.asarray(truth.positions)[:, ::-1]
    c_zyx = np.asarray(det.positions)[:, ::-1]
    sc = score_detection(c_zyx, t_zyx, shape, d)
    # truth cells of every true bead, in the true tube (voxels), plain Voronoi
    d_true = float(truth.diameter or 2 * np.mean(truth.radii))
    tcells = cell_volumes(truth, margin=0.0, diameter=d_true)
    used = np.asarray(cells["used"]).astype(bool)
    dist, j = cKDTree(np.asarray(truth.positions)).query(np.asarray(det.positions)[used])
    same = j[dist < 0.25 * d_true]
    v_true = tcells.volume[same] / d_true**3
    v_det = np.asarray(cells["volume"])[used][dist < 0.25 * d_true] / summary["diameter"] ** 3
    k_same = kg.k_moment(v_true, kg.VMIN_D3)
    k_det_same = kg.k_moment(v_det, kg.VMIN_D3)
    margin = summary.get("sample_selection", {}).get("margin_d")
    k_truth_margin = None
    if margin is not None:
        st = compute_stats(truth, diameter=d_true, margin=float(margin), n_boot=200)
        k_truth_margin = st.summary["k"]
    return {"n_true_needed": sc["n_needed"], "found_pct": 100.0 * sc["n_found"] / sc["n_needed"],
            "false": sc["false_pos"], "rms_d": sc["rms3d_all"], "rms_inner_d": sc["rms3d_inner"],
            "n_used": int(used.sum()), "n_used_matched": int(same.size),
            "margin_d": margin, "k": summary["k"], "k_ci95": summary.get("k_ci95"),
            "k_det_matched": k_det_same, "k_truth_same_beads": k_same,
            "k_truth_same_margin": k_truth_margin,
            "k_rel_err": summary["k"] / k_same - 1.0 if np.isfinite(k_same) else None,
            "diameter_found": summary["diameter"], "phi": summary.get("phi")}


def one_size(n: int, args, work: Path, env: dict) -> dict:
    from synthetic.render import Imaging, write_stack

    source = args.source if args.source != "auto" else ("dem" if n <= 3000 else "ls")
    tube_d = args.tube_d or (tube_for(n) if source == "dem" else None)
    case = work / f"n{n}-{source}"
    case.mkdir(parents=True, exist_ok=True)
    t = time.process_time()
    t_wall = time.perf_counter()
    if source == "dem":
        pk = dem_packing(n, tube_d, args.seed, case / "pour.dem")
    else:
        pk = ls_tube_packing(n, args.tube_d, args.seed)
    t_pack = (time.process_time() - t, time.perf_counter() - t_wall)
    stack = case / "stack.tif"
    im = Imaging(blur=args.blur, snr=args.snr, dtype="uint16")
    t = time.process_time()
    t_wall = time.perf_counter()
    if not stack.exists() or args.rerender:
        meta = write_stack(pk, stack, args.diameter, imaging=im, seed=args.seed,
                           memory_budget=args.render_budget << 20, progress=True,
                           source={"kind": f"bench_paper_size.{source}", "n": n})
    else:
        from synthetic.render import stack_paths
        from xct2kg.io import read_json

        meta = read_json(stack_paths(stack)["json"])
    t_render = (time.process_time() - t, time.perf_counter() - t_wall)
    shape = tuple(meta["shape_zyx"])
    out = case / "analysis"
    cmd = [sys.executable, "-m", "xct2kg", "analyse", str(stack), "--diameter",
           args.analyse_diameter, "--chunk-slices", str(args.chunk_slices), "--out", str(out),
           "--bootstrap", "200"]
    if out.exists():
        import shutil

        shutil.rmtree(out)
    run = run_child(cmd, env, case / "analyse.log")
    acc = truth_k(out, stack, args.diameter)
    n_beads = int(pk.n)
    row = {"n_beads": n_beads, "source": source, "tube_d": tube_d, "shape_zyx": list(shape),
           "gvoxel": float(np.prod(shape)) / 1e9,
           "stack_gib": stack.stat().st_size / 2**30,
           "pack_cpu_s": t_pack[0], "pack_wall_s": t_pack[1],
           "render_cpu_s": t_render[0], "render_wall_s": t_render[1],
           "analyse_wall_s": run["wall_s"], "analyse_cpu_s": run["cpu_s"],
           "peak_rss_mib": run["peak_rss_mib"], "sampled_rss_mib": run["sampled_rss_mib"],
           "sampled_anon_mib": run["sampled_anon_mib"], "sampled_file_mib": run["sampled_file_mib"],
           "chunk_slices": args.chunk_slices, "load1": os.getloadavg()[0],
           "mvoxel_per_cpu_s": float(np.prod(shape)) / 1e6 / run["cpu_s"], **acc}
    if not args.keep:
        stack.unlink()
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-beads", type=int, nargs="+", default=[1500, 6000],
                    help="bead counts, one run each (default 1500 6000: the scaled-down run)")
    ap.add_argument("--paper", action="store_true",
                    help=f"the paper's size: {PAPER_N} beads (LS proxy), ~1100x1100x1500 voxels")
    ap.add_argument("--diameter", type=float, default=20.0, help="voxels per bead (20)")
    ap.add_argument("--source", choices=("auto", "dem", "ls"), default="auto")
    ap.add_argument("--tube-d", type=float, default=None, help="inner tube diameter in d")
    ap.add_argument("--blur", type=float, default=1.0)
    ap.add_argument("--snr", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--chunk-slices", default="auto",
                    help="core slices per slab of the analysis, or auto (default: the slabs, "
                         "tiles and tasks at once with the least work within the 4 GiB; 80 = "
                         "4 d at d = 20 was the default before)")
    ap.add_argument("--analyse-diameter", default="auto",
                    help="--diameter given to xct2kg analyse (auto)")
    ap.add_argument("--render-budget", type=int, default=1024, help="render memory, MiB")
    ap.add_argument("--rss-limit", type=float, default=4096.0, help="MiB (4 GiB)")
    ap.add_argument("--out", type=Path, default=None,
                    help="work folder (stacks, analyses, logs); default a temporary one")
    ap.add_argument("--keep", action="store_true", help="keep the rendered stacks")
    ap.add_argument("--rerender", action="store_true", help="render even if the stack exists")
    args = ap.parse_args()
    if args.paper:
        args.n_beads = [PAPER_N]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    import tempfile

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-paper-size-")
        args.out = Path(tmp.name)
    args.out.mkdir(parents=True, exist_ok=True)
    base = baseline_rss(env)
    rows = []
    for n in args.n_beads:
        row = one_size(n, args, args.out, env)
        row["baseline_rss_mib"] = base
        rows.append(row)
        print(json.dumps(row), flush=True)
    cols = ("n_beads", "source", "shape_zyx", "analyse_wall_s", "analyse_cpu_s", "peak_rss_mib",
            "found_pct", "false", "rms_d", "k", "k_truth_same_beads", "k_rel_err")
    print("\n| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{r[c]:.4g}" if isinstance(r[c], float) else
                 ("x".join(map(str, r[c])) if isinstance(r[c], list) else str(r[c]))
                 for c in cols]
        print("| " + " | ".join(cells) + " |")
    ok = all(r["peak_rss_mib"] <= args.rss_limit for r in rows)
    print(f"\nbaseline RSS (imports only) {base:.0f} MiB; peak RSS <= {args.rss_limit:.0f} MiB: "
          f"{'yes' if ok else 'NO'}")
    if len(rows) >= 2:
        a, b = min(rows, key=lambda r: r["gvoxel"]), max(rows, key=lambda r: r["gvoxel"])
        vr = b["gvoxel"] / a["gvoxel"]
        rr = (b["peak_rss_mib"] - base) / max(a["peak_rss_mib"] - base, 1.0)
        print(f"volume x{vr:.2f} -> peak RSS over the imports x{rr:.2f} "
              f"({a['peak_rss_mib']:.0f} -> {b['peak_rss_mib']:.0f} MiB)")
    if tmp is not None:
        tmp.cleanup()
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
