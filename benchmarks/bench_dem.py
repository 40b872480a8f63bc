"""DEM pour benchmark: the paper's 9,614-bead pour on LAMMPS, time to settle.

Pours ``--n`` beads (default 9614, the paper) at each ``--friction`` into the 22 d rough cylinder
and prints, per pour: steps to reach KE < 1e-8 KE_peak, CPU seconds, LAMMPS seconds and the
share of the wall time spent outside LAMMPS (goal: <= 5 %), microseconds per atom-step,
largest overlap and interior phi. As a reference measured in the same run it also times the
first ``--reference-steps`` steps of the pour driven by one LAMMPS ``run`` command against the
same steps in our chunks, so the ratio shows the cost of chunking independently of load.

    python benchmarks/bench_dem.py [--n 9614] [--friction 0.5] [--reference-steps 20000]

Machines here are shared and noisy: compare only numbers from one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from synthetic import dem  # noqa: E402
from synthetic._dem_driver import _Driver  # noqa: E402


def chunking_overhead(n: int, friction: float, steps: int, work: Path) -> tuple[float, float]:
    """Seconds for the first ``steps`` steps of the pour: one LAMMPS ``run`` vs our chunks.

    Both start from the same fresh state, so the ratio isolates what running in chunks (one
    ``run`` command, setup and KE read-out per chunk) costs.
    """
    p = dem.PourParams(n=n, friction=friction)
    times = []
    for chunk in (steps, p.chunk):
        sub = work / f"chunk{chunk}"
        sub.mkdir(parents=True)
        drv = _Driver(p, sub, resume=False)
        try:
            t = time.perf_counter()
            for _ in range(steps // chunk):
                drv.run(chunk)
                drv.kinetic_energy()
            times.append(time.perf_counter() - t)
        finally:
            drv.close()
    return times[0], times[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=9614)
    ap.add_argument("--friction", type=float, nargs="+", default=[0.5])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reference-steps", type=int, default=20000,
                    help="steps of the one-run vs chunked reference (0: skip)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-dem-") as tmp:
        for mu in args.friction:
            work = Path(tmp) / f"mu{mu:g}"
            t = time.perf_counter()
            pk = dem.pour(args.n, mu, seed=args.seed, workdir=work, resume=False,
                          progress=False)
            wall = time.perf_counter() - t
            m = pk.metadata["dem"]
            natoms = m["n_loose"] + m["n_wall"] + m["n_wall_dropped"]
            row = {"n": args.n, "friction": mu, "stop": m["stop_reason"], "steps": m["steps"],
                   "cpu_s": round(m["cpu_s"], 1), "lammps_s": round(m["time_lammps_s"], 1),
                   "wall_s": round(wall, 1),
                   "outside_lammps": round(1 - m["time_lammps_s"] / wall, 4),
                   "us_per_atom_step": round(1e6 * m["time_lammps_s"] / (natoms * m["steps"]), 3),
                   "max_overlap_d": round(m["max_overlap_d"], 5),
                   "phi_interior": m["phi_interior"] and round(m["phi_interior"], 4)}
            if args.reference_steps:
                one, chunked = chunking_overhead(args.n, mu, args.reference_steps,
                                                 Path(tmp) / f"ref{mu:g}")
                row["first_steps"] = args.reference_steps
                row["one_run_s"] = round(one, 2)
                row["chunked_s"] = round(chunked, 2)
                row["chunked_over_one_run"] = round(chunked / one, 3)
            rows.append(row)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
