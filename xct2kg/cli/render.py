"""``xct2kg render``: packing in; ``STACK.tif`` + ``STACK.truth.csv/.json`` + ``STACK.json`` out."""

from __future__ import annotations


def add_parser(subparsers):
    p = subparsers.add_parser(
        "render", help="render a packing into a synthetic XCT stack with known truth",
        description="Render a packing (exact partial volume, optional blur, noise, cupping, "
                    "rings) chunk by chunk into STACK.tif, with STACK.truth.csv/.json (the "
                    "beads in voxel coordinates) and STACK.json (every parameter and the seed).")
    p.add_argument("packing", help="packing file: .csv (+ .json sidecar), .xyzd or LAMMPS dump")
    size = p.add_mutually_exclusive_group(required=True)
    size.add_argument("--voxels-per-diameter", type=float, metavar="V",
                      help="voxels across the nominal bead diameter (>= 2)")
    size.add_argument("--voxel-size", type=float, metavar="S",
                      help="voxel edge in packing units")
    p.add_argument("--out", required=True, help="output STACK.tif")
    p.add_argument("--blur", type=float, nargs="+", default=[0.0], metavar="SIGMA",
                   help="Gaussian PSF sigma in voxels: one value or three (z y x)")
    p.add_argument("--snr", type=float, help="Gaussian noise: grain-void contrast / noise std")
    p.add_argument("--photons", type=float, help="Poisson noise: expected photons at grain grey")
    p.add_argument("--cupping", type=float, default=0.0,
                   help="beam-hardening contrast loss on the axis, fraction (default 0)")
    p.add_argument("--rings", type=int, default=0, help="number of ring artefacts (default 0)")
    p.add_argument("--ring-amplitude", type=float, default=0.05,
                   help="ring amplitude, fraction of the contrast (default 0.05)")
    p.add_argument("--dtype", choices=("uint8", "uint16", "float32"), default="uint16",
                   help="output dtype (default uint16)")
    p.add_argument("--grey", type=float, nargs=3, metavar=("VOID", "GRAIN", "WALL"),
                   help="grey levels (default by dtype)")
    p.add_argument("--seed", type=int, default=0, help="seed of noise and rings (default 0)")
    p.add_argument("--crop", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                   help="render only this sub-box (packing units)")
    p.add_argument("--no-images", action="store_true",
                   help="periodic packings: do not draw periodic images across the faces")
    p.add_argument("--no-container", action="store_true",
                   help="cylinder packings: do not draw the container wall and floor")
    p.add_argument("--box-walls", action="store_true",
                   help="box packings: draw four side walls and a floor as the container")
    p.add_argument("--wall-thickness", type=float,
                   help="container wall thickness, packing units (default 0.25 d)")
    p.add_argument("--margin", type=float, default=2.0,
                   help="bounded packings: empty voxels around the sample (default 2)")
    p.add_argument("--chunk-slices", type=int,
                   help="slices per chunk (default: fit --memory-budget; 0 = one piece)")
    p.add_argument("--memory-budget", type=float, default=1024.0, metavar="MIB",
                   help="working-memory budget in MiB (default 1024)")
    p.add_argument("--box", type=float, nargs=3, metavar=("LX", "LY", "LZ"),
                   help=".xyzd only: periodic box lengths (default: read the .nfo)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    ct = p.add_argument_group(
        "scanner mode (--ct)",
        "simulate projections, a polychromatic beam, detector gain errors (rings), Poisson "
        "photons, flat field + log, detector blur and filtered back projection, slice by "
        "slice; --blur is then the point spread of the reconstruction (one value or z y x), "
        "--grey gives VOID GRAIN (its WALL value is ignored: the wall's grey follows from "
        "its attenuation), and --snr, --photons, --cupping, --rings do not apply")
    ct.add_argument("--ct", action="store_true", help="scanner mode")
    ct.add_argument("--ct-geometry", choices=("parallel", "fan"), default="parallel",
                    help="parallel beam over 180 deg or flat-detector fan beam over 360 deg "
                         "(default parallel)")
    ct.add_argument("--ct-angles", type=int, metavar="N",
                    help="projections over the arc (default ceil(pi/2 * width), x2 for fan)")
    ct.add_argument("--ct-source-distance", type=float, default=3.0, metavar="D",
                    help="fan beam: source to axis, field-of-view diameters (default 3)")
    ct.add_argument("--ct-detector-distance", type=float, default=1.0, metavar="D",
                    help="fan beam: axis to detector, field-of-view diameters (default 1)")
    ct.add_argument("--ct-flux", type=float, default=1e4, metavar="PHOTONS",
                    help="open-beam photons per detector pixel per projection (default 1e4; "
                         "0 = no photon noise)")
    ct.add_argument("--ct-transmission", type=float, default=0.25, metavar="T",
                    help="beam fraction transmitted by the most attenuating ray of the middle "
                         "slice, sets the attenuation scale (default 0.25)")
    ct.add_argument("--ct-hardening", type=float, default=2.0, metavar="H",
                    help="grain attenuation ratio low / high energy of a two-energy beam "
                         "(1 = monochromatic; default 2; the wall's is sqrt(H))")
    ct.add_argument("--ct-wall-attenuation", type=float, default=0.4, metavar="A",
                    help="container attenuation / grain attenuation (default 0.4, PMMA/glass)")
    ct.add_argument("--ct-gain-error", type=float, default=0.0, metavar="G",
                    help="relative std of detector-pixel gain errors after flat field "
                         "(rings; default 0)")
    ct.add_argument("--ct-detector-blur", type=float, default=0.0, metavar="SIGMA",
                    help="detector blur sigma, detector pixels (default 0)")
    ct.add_argument("--ct-filter", choices=("ramp", "shepp-logan", "hann"), default="ramp",
                    help="FBP filter (default ramp)")
    ct.add_argument("--ct-backend", choices=("auto", "astra", "skimage"), default="auto",
                    help="projector: astra-toolbox (fast, fan beam) or scikit-image "
                         "(default auto: astra when installed)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    from ..errors import InputError
    from ..packing import load_packing

    from synthetic.render import Imaging, plan_render, write_stack

    if args.memory_budget is None or not args.memory_budget > 0:
        raise InputError(f"--memory-budget must be positive, got {args.memory_budget}")
    if len(args.blur) not in (1, 3):
        raise InputError(f"--blur takes one or three values, got {len(args.blur)}")
    if any(b < 0 for b in args.blur):
        raise InputError(f"--blur must be >= 0, got {args.blur}")
    if args.snr is not None and not args.snr > 0:
        raise InputError(f"--snr must be > 0, got {args.snr}")
    if args.ct:
        return _run_ct(args)
    packing = load_packing(args.packing, box=tuple(args.box) if args.box else None)
    grey = None
    if args.grey:
        grey = dict(zip(("void", "grain", "wall"), args.grey))
    imaging = Imaging(blur=tuple(args.blur) if len(args.blur) == 3 else args.blur[0],
                      snr=args.snr, photons=args.photons, cupping=args.cupping,
                      rings=args.rings, ring_amplitude=args.ring_amplitude, dtype=args.dtype,
                      grey=grey)
    crop = (tuple(args.crop[:3]), tuple(args.crop[3:])) if args.crop else None
    plan = plan_render(packing, args.voxels_per_diameter, args.voxel_size, crop=crop,
                       periodic_images=not args.no_images, margin=args.margin,
                       container=not args.no_container, box_walls=args.box_walls,
                       wall_thickness=args.wall_thickness)
    meta = write_stack(plan, args.out, imaging=imaging, seed=args.seed,
                       chunk_slices=args.chunk_slices,
                       memory_budget=int(args.memory_budget * 2**20),
                       progress=not args.quiet,
                       source={"packing": str(args.packing)})
    nz, ny, nx = meta["shape_zyx"]
    if not args.quiet:
        print(f"wrote {args.out}: {nz}x{ny}x{nx} {meta['dtype']}, "
              f"{plan.voxels_per_diameter:.4g} voxels per diameter, "
              f"{packing.n} beads ({plan.radii.size} spheres drawn)")
    return 0


def _run_ct(args) -> int:
    """``render --ct``: the scanner mode (synthetic.scanner)."""
    from ..errors import InputError
    from ..packing import load_packing

    from synthetic.render import plan_render
    from synthetic.scanner import Scanner, beam_for_transmission, write_ct_stack

    image_only = [name for name, v in (("--snr", args.snr), ("--photons", args.photons),
                                       ("--cupping", args.cupping), ("--rings", args.rings))
                  if v]
    if image_only:
        raise InputError(f"{', '.join(image_only)}: image-domain effects, not used with --ct "
                         f"(use --ct-flux, --ct-hardening, --ct-gain-error)")
    if args.chunk_slices is not None and args.chunk_slices < 1:
        raise InputError(f"--chunk-slices must be >= 1 with --ct, got {args.chunk_slices}")
    if not args.ct_flux >= 0:
        raise InputError(f"--ct-flux must be >= 0, got {args.ct_flux}")
    packing = load_packing(args.packing, box=tuple(args.box) if args.box else None)
    crop = (tuple(args.crop[:3]), tuple(args.crop[3:])) if args.crop else None
    plan = plan_render(packing, args.voxels_per_diameter, args.voxel_size, crop=crop,
                       periodic_images=not args.no_images, margin=args.margin,
                       container=not args.no_container, box_walls=args.box_walls,
                       wall_thickness=args.wall_thickness)
    beam = beam_for_transmission(plan, args.ct_transmission, args.ct_hardening,
                                 args.ct_wall_attenuation)
    grey = dict(zip(("void", "grain"), args.grey[:2])) if args.grey else None
    scanner = Scanner(beam, geometry=args.ct_geometry, n_angles=args.ct_angles,
                      source_distance=args.ct_source_distance,
                      detector_distance=args.ct_detector_distance,
                      flux=args.ct_flux or None, gain_error=args.ct_gain_error,
                      detector_blur=args.ct_detector_blur, filter=args.ct_filter,
                      psf=tuple(args.blur) if len(args.blur) == 3 else args.blur[0],
                      backend=args.ct_backend, dtype=args.dtype, grey=grey)
    meta = write_ct_stack(plan, args.out, scanner, seed=args.seed,
                          chunk_slices=args.chunk_slices,
                          memory_budget=int(args.memory_budget * 2**20),
                          progress=not args.quiet, source={"packing": str(args.packing)})
    nz, ny, nx = meta["shape_zyx"]
    if not args.quiet:
        im = meta["imaging"]
        print(f"wrote {args.out}: {nz}x{ny}x{nx} {meta['dtype']} CT scan "
              f"({im['geometry']}, {im['n_angles_used']} angles, {im['filter']} FBP, "
              f"{im['resolved_backend']}), {plan.voxels_per_diameter:.4g} voxels per diameter, "
              f"{packing.n} beads")
    return 0
