"""DEM friction sweep at the paper's size: interior phi, k and CPU time per friction.

Pours ``--n`` beads (default 9614) into the 22 d rough cylinder at each friction (default
0.01, 0.1, 0.5, 1, 10), one LAMMPS process per packing (``--workers`` at once), and writes
``OUT/dem_friction_sweep.csv`` / ``.md`` with, per packing: steps to KE < 1e-8 KE_peak, CPU
and LAMMPS seconds, the share of wall time spent outside LAMMPS, largest overlap, the interior
solid fraction ``phi_solid`` (sphere volume in r < 9 d, z > 3 d, z < top - 2 d) and, from the
Voronoi cells whose centre lies in that interior, ``phi = Vs/<V>`` and the moment estimate
``k = (<V> - Vmin)^2 / var(V)``. Packings, logs and checkpoints are kept under ``OUT/``, so a
killed sweep resumes and finished pours are reused.

Checks (issue 4): phi falls monotonically with mu, >= 0.63 at mu = 0.01, <= 0.60 at mu >= 1,
k in 11..15, time outside LAMMPS <= 5 %.

    python -m pipelines.dem_friction_sweep --out OUT [--n 9614] [--frictions ...] [--workers 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from synthetic import dem
from xct2kg.packing import read_packing

from pipelines._common import write_tables


def voronoi_interior(pk, region):
    """phi = Vs/<V> and k of the Voronoi cells centred in the interior region (units d^3)."""
    from xct2kg import kgamma
    from xct2kg.voronoi import cell_volumes

    cells = cell_volumes(pk, margin=0.0)
    d = pk.diameter
    pos = pk.positions
    rho = np.hypot(pos[:, 0], pos[:, 1])
    inside = (~pk.wall & (rho < region["radius"]) & (pos[:, 2] > region["z_min"])
              & (pos[:, 2] < region["z_max"]) & (cells.reason != "cell_reaches_boundary"))
    v = cells.volume[inside] / d**3
    return float(dem.VS / v.mean()), float(kgamma.k_moment(v)), int(inside.sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--n", type=int, default=9614)
    ap.add_argument("--frictions", type=float, nargs="+", default=[0.01, 0.1, 0.5, 1.0, 10.0])
    ap.add_argument("--gravity", type=float, default=9.81)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1,
                    help="packings poured at once (one serial LAMMPS process each)")
    args = ap.parse_args()
    rows = dem.sweep(args.out, args.n, args.frictions, gravities=(args.gravity,),
                     seeds=(args.seed,), max_workers=args.workers)
    cols: dict[str, list] = {k: [] for k in (
        "friction", "steps", "stop_reason", "cpu_s", "lammps_s", "outside_lammps",
        "max_overlap_d", "phi_solid", "phi_voronoi", "k", "n_cells", "file")}
    for r in rows:
        pk = read_packing(args.out / r["file"])
        m = pk.metadata["dem"]
        try:
            phi_v, k, nc = voronoi_interior(pk, m["interior"])
        except ImportError:  # xct2kg.voronoi not available
            phi_v, k, nc = float("nan"), float("nan"), 0
        outside = 1.0 - m["time_lammps_s"] / max(m["time_lammps_s"] + 1e-9,
                                                 m.get("wall_time_s_this_call", 0.0))
        for key, val in (("friction", r["friction"]), ("steps", m["steps"]),
                         ("stop_reason", m["stop_reason"]), ("cpu_s", round(m["cpu_s"], 1)),
                         ("lammps_s", round(m["time_lammps_s"], 1)),
                         ("outside_lammps", round(outside, 4)),
                         ("max_overlap_d", round(m["max_overlap_d"], 4)),
                         ("phi_solid", round(m["phi_interior"], 4)),
                         ("phi_voronoi", round(phi_v, 4)), ("k", round(k, 2)),
                         ("n_cells", nc), ("file", r["file"])):
            cols[key].append(val)
    write_tables(args.out, "dem_friction_sweep", cols)
    print((args.out / "dem_friction_sweep.md").read_text())
    phi = np.array(cols["phi_voronoi"])
    mu = np.array(cols["friction"])
    o = np.argsort(mu)
    checks = {
        "phi falls monotonically with mu": bool(np.all(np.diff(phi[o]) < 0)),
        "phi >= 0.63 at mu = 0.01": bool(np.all(phi[mu == 0.01] >= 0.63)),
        "phi <= 0.60 at mu >= 1": bool(np.all(phi[mu >= 1] <= 0.60)),
        "k in 11..15": bool(np.all((np.array(cols["k"]) >= 11) & (np.array(cols["k"]) <= 15))),
        "time outside LAMMPS <= 5 %": bool(np.all(np.array(cols["outside_lammps"]) <= 0.05)),
    }
    for name, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
