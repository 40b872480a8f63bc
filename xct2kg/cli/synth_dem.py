"""``xct2kg synth dem``: pour beads into a rough cylinder with LAMMPS (synthetic.dem)."""

from __future__ import annotations

import sys


def add_parser(subparsers):
    p = subparsers.add_parser(
        "dem", help="DEM pour of beads into a rough cylinder (LAMMPS)",
        description="Pour N beads (d = 3 mm, mass 3 g, Hertz-Mindlin contacts, Stokes drag) "
                    "into a rough cylinder and let them settle until the kinetic energy is "
                    "below --ke-tol of its peak. Writes P.csv + P.json (units m, wall beads "
                    "flagged) and keeps the LAMMPS log and checkpoint in P.dem/; running the "
                    "same command again resumes a killed run.")
    p.add_argument("--n", type=int, required=True, help="number of loose beads (paper: 9614)")
    p.add_argument("--friction", type=float, required=True, help="Coulomb friction mu, 0 .. 1e4")
    p.add_argument("--gravity", type=float, default=9.81, help="gravity, m/s^2 (default 9.81)")
    p.add_argument("--seed", type=int, default=0, help="seed of the wall roughness and the "
                                                        "initial positions (default 0)")
    p.add_argument("--stokes", type=float, default=10.0,
                   help="Stokes drag rate, 1/s (default 10; terminal speed gravity/stokes)")
    p.add_argument("--container-diameter", type=float, default=22.0,
                   help="inner diameter of the rough wall in bead diameters (default 22)")
    p.add_argument("--fill-height", type=float, default=None,
                   help="top of the insertion region in bead diameters (default: the height "
                        "that holds N beads at --initial-phi)")
    p.add_argument("--initial-phi", type=float, default=0.25,
                   help="packing fraction of the loose initial fill (default 0.25)")
    p.add_argument("--ke-tol", type=float, default=1e-8,
                   help="stop when KE < KE_TOL * peak KE (default 1e-8)")
    p.add_argument("--max-steps", type=int, default=400_000, help="step budget (default 400000)")
    p.add_argument("--fresh", action="store_true",
                   help="discard a checkpoint in P.dem/ instead of resuming it")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output packing table P.csv")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    from synthetic import dem  # heavy: LAMMPS is loaded on first use

    pk = dem.pour_to_file(
        args.out, args.n, args.friction, gravity=args.gravity, seed=args.seed,
        stokes=args.stokes, container_diameter=args.container_diameter,
        fill_height=args.fill_height, initial_phi=args.initial_phi, ke_tol=args.ke_tol,
        max_steps=args.max_steps, resume=not args.fresh,
        progress=False if args.no_progress else None)
    m = pk.metadata["dem"]
    phi = "n/a" if m["phi_interior"] is None else f"{m['phi_interior']:.4f}"
    msg = (f"{args.out}: {m['n_loose']} beads + {m['n_wall']} wall beads, {m['steps']} steps "
           f"({m['stop_reason']}), KE/peak {m['ke_ratio']:.2g}, max overlap "
           f"{m['max_overlap_d']:.2%} d, interior phi {phi}, "
           f"{m['cpu_s']:.1f} CPU-s")
    print(msg, file=sys.stderr)
    if not m["settled"]:
        print(f"xct2kg synth dem: warning: the step budget ran out before KE < "
              f"{args.ke_tol:g} * peak; raise --max-steps (the run resumes)", file=sys.stderr)
    return 0
