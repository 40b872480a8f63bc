"""DEM pour benchmark: the paper's 9,614-bead pour on LAMMPS, time to settle.

Pours ``--n`` beads (default 9614, the paper) at each ``--friction`` into the 22 d rough cylinder
and prints, per pour: steps to reach KE < 1e-8 KE_peak, CPU seconds, LAMMPS seconds and the
share of the wall time spent outside LAMMPS (goal: <= 5 %), microseconds per atom-step,
largest overlap and interior phi. As a reference measured in the same run it also times the
same number of steps of a plain LAMMPS input driven in one ``run`` command (no chunks, no
Python in the loop), so the ratio shows our overhead independently of machine load.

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


def reference(n: int, friction: float, steps: int, work: Path) -> float:
    """Seconds for ``steps`` steps of the same system in one plain LAMMPS ``run``."""
    p = dem.PourParams(n=n, friction=friction, chunk=steps)
    drv = dem._Driver(p, work, resume=False)
    try:
        t = time.perf_counter()
        drv.run(steps)
        return time.perf_counter() - t
    finally:
        drv.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=9614)
    ap.add_argument("--friction", type=float, nargs="+", default=[0.5])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reference-steps", type=int, default=20000,
                    help="steps of the single-run reference (0: skip)")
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
                refdir = Path(tmp) / f"ref{mu:g}"
                refdir.mkdir()
                ref = reference(args.n, mu, args.reference_steps, refdir)
                ours = m["time_lammps_s"] / m["steps"] * args.reference_steps
                row["ref_s_per_1e4_steps"] = round(ref / args.reference_steps * 1e4, 2)
                row["ours_over_ref"] = round(ours / ref, 3)
            rows.append(row)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
