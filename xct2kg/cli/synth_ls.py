"""``xct2kg synth ls``: Lubachevsky-Stillinger packing (event-driven MD of growing spheres)."""

from __future__ import annotations

from ..errors import InputError


def add_parser(subparsers):
    p = subparsers.add_parser(
        "ls", help="Lubachevsky-Stillinger packing in a periodic cube",
        description="Grow N hard spheres at a constant rate from a random sequential start "
                    "until the reduced pressure reaches --pressure (jamming). Lengths of the "
                    "output are in units of the final true diameter (the minimum pair "
                    "distance); the domain is a periodic box.")
    p.add_argument("--n", type=int, required=True, help="number of spheres (>= 2)")
    p.add_argument("--growth-rate", type=float, required=True,
                   help="G: growth of the radius per unit time, box side 1, v_rms = 1 "
                        "(paper: 2e-5 .. 0.5)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--polydispersity", type=float, default=0.0, metavar="CV",
                   help="coefficient of variation of the radii, in [0, 0.5) (default 0)")
    p.add_argument("--pressure", type=float, default=1e12,
                   help="stop at this reduced pressure PV/(NkT) (default 1e12)")
    p.add_argument("--phi", type=float, default=None,
                   help="stop at this packing fraction instead, if reached first")
    p.add_argument("--phi-init", type=float, default=0.1,
                   help="packing fraction of the random sequential start (default 0.1)")
    p.add_argument("--events-per-cycle", type=int, default=20,
                   help="events per sphere between velocity rescalings (default 20)")
    p.add_argument("--max-events", type=int, default=None, help="event budget")
    p.add_argument("--max-wall", type=float, default=None, metavar="SECONDS",
                   help="wall-clock budget for this run (resume later with --resume)")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint file (default: OUT with suffix .ckpt.npz)")
    p.add_argument("--checkpoint-interval", type=float, default=300.0, metavar="SECONDS",
                   help="wall seconds between checkpoints (default 300)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint if it exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output packing table P.csv (+ P.json)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys
    from pathlib import Path

    from synthetic.ls import lubachevsky_stillinger

    from ..packing import write_packing

    out = Path(args.out)
    if out.suffix.lower() != ".csv":
        raise InputError(f"--out must name a .csv file, got {args.out!r}")
    if args.checkpoint_interval <= 0:
        raise InputError("--checkpoint-interval must be > 0")
    if args.max_wall is not None and args.max_wall <= 0:
        raise InputError("--max-wall must be > 0")
    ckpt = Path(args.checkpoint) if args.checkpoint else out.with_suffix(".ckpt.npz")
    res = lubachevsky_stillinger(
        args.n, args.growth_rate, args.seed, polydispersity=args.polydispersity,
        phi_init=args.phi_init, events_per_cycle=args.events_per_cycle,
        pressure=args.pressure, phi=args.phi, max_events=args.max_events,
        max_wall=args.max_wall, checkpoint=ckpt,
        checkpoint_interval=args.checkpoint_interval, resume=args.resume,
        progress=not args.no_progress)
    write_packing(res.packing, out)
    if res.stop_reason != "wall_clock":
        ckpt.unlink(missing_ok=True)       # finished: the checkpoint has served
    print(f"ls: N={res.packing.n} phi={res.phi:.5f} p={res.pressure:.3g} "
          f"stop={res.stop_reason} events={res.n_events} collisions={res.n_collisions} "
          f"wall={res.wall_seconds:.1f}s -> {out}", file=sys.stderr)
    if res.stop_reason == "wall_clock":
        print(f"ls: stopped on the wall clock; continue with --resume "
              f"(checkpoint {ckpt})", file=sys.stderr)
    return 0
