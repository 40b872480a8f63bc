"""Benchmark: LS event-driven MD, ours (synthetic.ls) vs spheropack (C++), same process.

Run ``python benchmarks/bench_ls.py [--sizes 1000 10000 100000] [--no-reference]``.

Both codes pack N = 10^4 equal spheres in a periodic cube at the same dimensionless growth
rate and stop at reduced pressure 1e12. Ours uses ``G = 0.05`` (radius growth per unit time,
box side 1, v_rms = 1), i.e. ``(dD/dt) / v_rms = 2 G = 0.1``; spheropack's rate is defined
against the one-component thermal speed ``v_th = v_rms / sqrt(3)``, so it gets
``Gamma = (dD/dt) / v_th = 2 sqrt(3) G``. Printed: collisions and events per CPU-second for
both, their ratio, and our rate for each N in ``--sizes`` (cost per collision should be flat
in N). CPU time is process time (single-threaded codes), so a busy machine disturbs it less
than wall time; compile time of the numba kernel is excluded by a warm-up run.

spheropack is an optional benchmark dependency (``pip install xct2kg[benchmark]`` or
``pip install spheropack``); without it only our rates are printed.
"""

from __future__ import annotations

import argparse
import math
import time


def _ours(n, G, seed, events_per_cycle):
    from synthetic.ls import lubachevsky_stillinger

    t = time.process_time()
    res = lubachevsky_stillinger(n, G, seed, events_per_cycle=events_per_cycle,
                                 pressure=1e12)
    cpu = time.process_time() - t
    return dict(phi=res.phi, collisions=res.n_collisions, events=res.n_events, cpu=cpu,
                stop=res.stop_reason)


def _spheropack(n, G, seed):
    import spheropack
    from spheropack import stop

    t = time.process_time()
    p = spheropack.pack(n, density="max", growth_rate=2 * math.sqrt(3) * G,
                        stop=[stop.Pressure(1e12)], seed=seed)
    cpu = time.process_time() - t
    return dict(phi=p.density, collisions=p.n_collisions, events=p.n_events, cpu=cpu,
                stop=p.status)


def _line(name, r):
    return (f"{name:<12} phi={r['phi']:.4f} stop={r['stop']:<9} collisions={r['collisions']:>10,d}"
            f" events={r['events']:>10,d} cpu={r['cpu']:7.2f}s  "
            f"{r['collisions'] / r['cpu']:9.3g} coll/s  {r['events'] / r['cpu']:9.3g} ev/s")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000, help="N of the head-to-head run")
    ap.add_argument("--growth-rate", type=float, default=0.05, help="our G (default 0.05)")
    ap.add_argument("--events-per-cycle", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 10000, 100000],
                    help="N values for our scaling line")
    ap.add_argument("--no-reference", action="store_true", help="skip spheropack")
    args = ap.parse_args(argv)

    _ours(200, args.growth_rate, 1, args.events_per_cycle)        # numba compile / cache
    G = args.growth_rate
    print(f"N = {args.n}, G = {G} (2G = {2 * G:g} = (dD/dt)/v_rms), stop at p = 1e12")
    ours = _ours(args.n, G, args.seed, args.events_per_cycle)
    print(_line("xct2kg", ours))
    if not args.no_reference:
        try:
            ref = _spheropack(args.n, G, args.seed)
        except ImportError:
            print("spheropack not installed: pip install spheropack (benchmark extra)")
        else:
            print(_line("spheropack", ref))
            print(f"ratio ours/spheropack: collisions/s "
                  f"{(ours['collisions'] / ours['cpu']) / (ref['collisions'] / ref['cpu']):.2f}"
                  f"  events/s {(ours['events'] / ours['cpu']) / (ref['events'] / ref['cpu']):.2f}"
                  f"  (goal >= 1.5 in collisions/s)")
    print("scaling (ours):")
    for n in args.sizes:
        r = ours if n == args.n else _ours(n, G, args.seed, args.events_per_cycle)
        print(_line(f"N={n}", r) + f"  {1e6 * r['cpu'] / r['collisions']:.2f} us/collision")


if __name__ == "__main__":
    main()
