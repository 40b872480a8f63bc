"""``xct2kg demo``: LS packing -> synthetic tomogram -> detection -> kGamma, in about a minute."""

from __future__ import annotations


def add_parser(subparsers):
    p = subparsers.add_parser(
        "demo", help="synthesise, render, detect and analyse a small packing (~1 min)",
        description="End-to-end demonstration: a Lubachevsky-Stillinger packing of N beads "
                    "(periodic cube), rendered as a noisy, blurred uint16 XCT stack with "
                    "exact partial volume, then 'xct2kg analyse' on that stack. Prints k "
                    "with its 95 %% interval and the centre error against the known truth.")
    p.add_argument("--out", default="xct2kg-demo", help="output directory (xct2kg-demo)")
    p.add_argument("--n", type=int, default=500, help="number of beads (500)")
    p.add_argument("--voxels-per-diameter", type=float, default=14.0,
                   help="voxels across a bead (14)")
    p.add_argument("--blur", type=float, default=1.0, help="PSF sigma, voxels (1)")
    p.add_argument("--snr", type=float, default=10.0, help="contrast / noise sigma (10)")
    p.add_argument("--growth-rate", type=float, default=0.05, help="LS growth rate (0.05)")
    p.add_argument("--margin", type=float, default=1.0,
                   help="statistics: leave out cells within this many diameters of the "
                        "volume faces (default 1 for the small demo volume)")
    p.add_argument("--seed", type=int, default=1, help="seed of packing and noise (1)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import json
    import sys
    import time
    from pathlib import Path

    from ..analyse import analyse
    from ..errors import InputError
    from ..io import atomic_dir, write_json

    if not 20 <= args.n <= 20000:
        raise InputError(f"--n must be between 20 and 20000, got {args.n}")
    say = (lambda m: None) if args.quiet else (lambda m: print(f"demo: {m}", file=sys.stderr))
    t_all = time.perf_counter()
    with atomic_dir(args.out) as tmp:
        tmp = Path(tmp)
        # 1. packing
        t0 = time.perf_counter()
        from synthetic.ls import lubachevsky_stillinger

        ls = lubachevsky_stillinger(args.n, growth_rate=args.growth_rate, seed=args.seed)
        packing = ls.packing
        say(f"LS packing of {packing.n} beads, phi = {ls.phi:.4f} "
            f"({ls.stop_reason}, {time.perf_counter() - t0:.1f} s)")
        # 2. tomogram (uint16, blur, noise) with truth
        t0 = time.perf_counter()
        from synthetic.render import Imaging, plan_render, write_stack

        plan = plan_render(packing, voxels_per_diameter=args.voxels_per_diameter)
        imaging = Imaging(blur=args.blur, snr=args.snr, dtype="uint16")
        stack = tmp / "stack.tif"
        write_stack(plan, stack, imaging=imaging, seed=args.seed, progress=False)
        say(f"rendered {'x'.join(map(str, plan.shape))} voxels, d = "
            f"{plan.voxels_per_diameter:.3f} voxels, blur {args.blur}, SNR {args.snr} "
            f"({time.perf_counter() - t0:.1f} s)")
        # 3. detect + stats, exactly as 'xct2kg analyse stack.tif --diameter auto'
        result = analyse(stack, "auto", margin=args.margin, seed=args.seed,
                         out=tmp / "analysis", label=str(Path(args.out) / "stack.tif"))
        det, summary = result.detection, result.summary
        t_det = det.info["seconds"]
        volume_shape = det.shape
        # 4. compare with the truth (every rendered sphere, periodic images included)
        d = plan.voxels_per_diameter
        from synthetic.score import score_detection

        sc = score_detection(det.centres[det.inside], plan.centres_zyx, volume_shape, d)
        from ..detect import cramer_rao_rms

        res = {
            "n_beads": int(packing.n), "phi_truth": float(ls.phi),
            "stack_shape_zyx": list(plan.shape), "d_true_voxels": d,
            "d_fitted_voxels": det.diameter, "d_fitted_std": det.diameter_std,
            "d_contact_peak_voxels": det.info.get("diameter_gr"),
            "found": sc["n_found"], "needed": sc["n_needed"],
            "false_positives": sc["false_pos"],
            "rms_centre_error_d": sc["rms3d_inner"], "n_rms": sc["n_inner"],
            "cramer_rao_isolated_d": cramer_rao_rms(d, args.blur, args.snr),
            "detect_seconds": t_det,
            "k": summary.get("k"), "k_ci95": summary.get("k_ci95"),
            "k_mle": summary.get("k_mle"), "phi_detected": summary.get("phi"),
            "n_cells_used": summary.get("n_used"),
        }
        write_json(tmp / "demo.json", res)
        from ..html_report import write_report
        write_report(tmp / "analysis", command=getattr(args, "command_line", None),
                     extra_blocks=[("Detection against the known truth", res)])
    res["seconds"] = time.perf_counter() - t_all
    ci = res["k_ci95"] or [float("nan")] * 2
    print(f"xct2kg demo: {res['n_beads']} LS beads (phi {res['phi_truth']:.3f}) rendered "
          f"at d = {d:.2f} voxels, blur {args.blur}, SNR {args.snr}")
    print(f"  detection: {res['found']}/{res['needed']} grains found, "
          f"{res['false_positives']} false positives, d fitted {det.diameter:.3f} "
          f"+- {det.diameter_std:.3f} voxels (true {d:.3f}), in {t_det:.1f} s")
    print(f"  centre error: 3-D RMS {res['rms_centre_error_d']:.5f} d over {res['n_rms']} grains "
          f">= d from the faces "
          f"(Cramer-Rao bound of an isolated sphere {res['cramer_rao_isolated_d']:.5f} d)")
    k = res["k"]
    print(f"  kGamma: k = {k:.2f} (95 % bootstrap interval {ci[0]:.2f} - {ci[1]:.2f}), "
          f"k_mle = {res['k_mle']:.2f}, phi = {res['phi_detected']:.4f}, "
          f"{res['n_cells_used']} cells used (margin {args.margin} d)" if k is not None else
          "  kGamma: too few cells for statistics")
    print(f"  wrote {args.out}/ (stack.tif + truth, analysis/, demo.json) in "
          f"{res['seconds']:.0f} s")
    print(json.dumps({k_: res[k_] for k_ in ("rms_centre_error_d", "k", "k_ci95")}))
    return 0
