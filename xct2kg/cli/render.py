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
