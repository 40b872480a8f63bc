"""Regenerate the realistic CT test scans for the detector work (issue 12).

Pours glass-like beads into rough tubes with the DEM (``xct2kg synth dem``), scans them with
``xct2kg render --ct`` and measures on each scan what a detector has to survive: the
cupping (grain level near the tube over the grain level on the axis, on voxels deep inside
beads), the ring amplitude (the scan minus the same scan without gain errors), the noise
(the scan minus the same scan without photon noise), the effective point spread (fit of the
scan by the blurred exact phantom, per axis). Writes ``OUT/README.txt`` (every file, the
command that made it, its truth files and the measured numbers) and ``OUT/scans.json``.

Usage::

    PYTHONPATH=. python3 benchmarks/make_ct_scans.py --out /work/scratch/scans \\
        [--work DIR] [--only small_d12 pour_d12 ...]

The scans (all uint16, void 10000, grain 40000 at the beam's effective attenuation, 0 outside
the reconstruction circle; d in voxels):

- ``small_d12``  ~1000 beads (394 glued to the wall) in an 8 d tube, d = 12, parallel beam,
  two-energy beam (hardening 2.5), gain errors 0.3 %, 1e4 photons, detector blur 0.5 px,
  Hann FBP: a fast test input (161 x 124 x 124);
- ``small_d12_ideal``  the same phantom, monochromatic, no rings, no noise, ramp filter;
- ``small_d12_aniso``  as small_d12 with a ramp filter and a point spread 2 x longer in z
  (psf 2.0 / 0.8 / 0.8 voxels: with the detector blur and the FBP's own blur the fitted
  Gaussian is about 2x longer in z than in-plane, see README.txt);
- ``pour_d12``  ~6400 beads (1392 on the wall) in a 17 d tube, d = 12, as small_d12;
- ``paper_d12``  the paper's pour (9614 beads + the wall's) in a 22 d tube, d = 12, as
  pour_d12 (the case of the issue; slower: ~700 slices of 280 x 280);
- ``pour_d12_aniso``  the pour_d12 phantom with small_d12_aniso's point spread;
- ``fan_d20``  ~2200 beads in a 10 d tube, d = 20, flat-detector fan beam over 360 deg
  (rebinned to parallel for the FBP), otherwise as small_d12; ``parallel_d20`` the same
  phantom in parallel beam.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

POURS = {  # name: (loose beads, tube diameter in d)
    "small": (600, 8),
    "pour": (5000, 16),
    "d20": (1500, 10),
    "paper": (9614, 22),  # the paper's DEM pour
}
COMMON = ["--ct-hardening", "3.5", "--ct-gain-error", "0.003", "--ct-flux", "1000",
          "--ct-detector-blur", "0.5", "--seed", "1"]
SCANS = {
    "small_d12": ("small", 12, ["--margin", "2", *COMMON, "--ct-filter", "hann"]),
    "small_d12_ideal": ("small", 12, ["--margin", "2", "--ct-hardening", "1",
                                      "--ct-flux", "0", "--ct-filter", "ramp", "--seed", "1"]),
    "small_d12_aniso": ("small", 12, ["--margin", "2", *COMMON, "--ct-filter", "ramp",
                                      "--blur", "2.0", "0.8", "0.8"]),
    "pour_d12": ("pour", 12, ["--margin", "6", *COMMON, "--ct-filter", "hann"]),
    "paper_d12": ("paper", 12, ["--margin", "6", *COMMON, "--ct-filter", "hann"]),
    "pour_d12_aniso": ("pour", 12, ["--margin", "6", *COMMON, "--ct-filter", "ramp",
                                    "--blur", "2.0", "0.8", "0.8"]),
    "parallel_d20": ("d20", 20, ["--margin", "4", *COMMON, "--ct-filter", "hann"]),
    "fan_d20": ("d20", 20, ["--margin", "4", *COMMON, "--ct-filter", "hann",
                            "--ct-geometry", "fan"]),
}


USE = {
    "small_d12": "(2) the fast test scan: a small pour, every artefact",
    "small_d12_ideal": "the small_d12 phantom without hardening, rings or noise (ramp FBP)",
    "small_d12_aniso": "(4) small_d12 with a point spread 2x longer in z (fitted 2.05 / 1.05)",
    "pour_d12": "(1) the DEM pour in a plastic tube at d = 12, every artefact",
    "paper_d12": "the paper's 9614-bead pour at d = 12, every artefact",
    "pour_d12_aniso": "(4) pour_d12 with a point spread 2x longer in z",
    "parallel_d20": "the fan_d20 phantom in parallel beam (for comparison)",
    "fan_d20": "(3) d = 20, fan beam over 360 deg, every artefact",
}


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str]) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), _cpu_children()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0, _cpu_children() - c0


def pour(work: Path, name: str) -> Path:
    """The DEM pour ``name`` (made once, then reused)."""
    n, tube = POURS[name]
    out = work / f"dem_{name}.csv"
    if not out.exists():
        _run([sys.executable, "-m", "xct2kg", "synth", "dem", "--n", str(n), "--friction",
              "0.5", "--container-diameter", str(tube), "--seed", "1", "--no-progress",
              "--out", str(out)])
    return out


def _half_ring_profile(diff, mask, y):
    """RMS over the two half planes of the radial profile of ``diff`` (1-voxel bins)."""
    ny, nx = diff.shape
    yy = (np.arange(ny) - (ny - 1) / 2.0)[:, None]
    xx = (np.arange(nx) - (nx - 1) / 2.0)[None, :]
    rb = np.floor(np.hypot(yy, xx)).astype(int)
    profs = []
    for half in (y > 0, y <= 0):
        m = mask & half
        num = np.bincount(rb[m], diff[m])
        den = np.bincount(rb[m])
        profs.append(num[den > 0] / den[den > 0])
    p = np.concatenate(profs)
    return float(np.sqrt(np.mean(p ** 2))), float(np.max(np.abs(p)))


def measure(stack: Path, packing_path: Path, vpd: float, margin: float) -> dict:
    """Cupping, rings, noise, point spread and a determinism check on one scan."""
    from scipy import ndimage, optimize

    from synthetic.render import plan_render, sphere_field
    from synthetic.scanner import Scanner, reconstruction_circle, scan_block
    from xct2kg.packing import load_packing
    from xct2kg.stack import read_stack

    st = read_stack(stack)
    meta = st.metadata
    sc = Scanner.from_json(meta["imaging"])
    plan = plan_render(load_packing(packing_path), vpd, margin=margin)
    nz, ny, nx = plan.shape
    seed = int(meta["seed"])
    contrast = sc.grey["grain"] - sc.grey["void"]
    # a slab in the middle of the pile
    zc = int(np.median(plan.centres_zyx[:, 0]))
    z0, z1 = max(0, zc - 12), min(nz, zc + 12)
    data = np.asarray(st.data[z0:z1], dtype=np.float64)
    again = scan_block(plan, sc, seed, z0, z1)
    out = {"shape_zyx": [nz, ny, nx], "slab": [z0, z1],
           "file_equals_rescan": bool(np.array_equal(again, st.data[z0:z1]))}
    circle = reconstruction_circle(ny, nx)
    out["outside_circle_fraction"] = float(1 - circle.mean())
    out["outside_circle_all_zero"] = bool(np.all(np.asarray(st.data)[:, ~circle] == 0))
    # truth phantom of the slab (grain fraction) and the tube
    cyl = plan.container
    cy, cx = cyl["center_yx"] if cyl else ((ny - 1) / 2, (nx - 1) / 2)
    r_in = cyl["r_in"] if cyl else min(ny, nx) / 2
    f = sphere_field(plan.centres_zyx, plan.radii, (z1 - z0, ny, nx), offset=(z0, 0, 0))
    yy, xx = np.mgrid[:ny, :nx]
    r = np.hypot(yy - cy, xx - cx)
    deep = ndimage.binary_erosion(f >= 1.0, iterations=2)
    axis = deep & (r < 0.25 * r_in)[None]
    edge = deep & ((r > 0.75 * r_in) & (r < 0.9 * r_in))[None]
    void = ndimage.binary_erosion(f <= 0.0, iterations=2) & (r < 0.9 * r_in)[None]
    g_axis, g_edge = float(data[axis].mean()), float(data[edge].mean())
    out["grain_grey_axis"] = g_axis
    out["grain_grey_edge_0.75-0.9R"] = g_edge
    out["void_grey"] = float(data[void].mean())
    out["cupping_percent_edge_over_axis"] = 100.0 * (g_edge / g_axis - 1.0)
    out["grain_void_contrast_axis"] = g_axis - out["void_grey"]
    # rings: the same scan without gain errors (same photons) differs by the rings only
    yv = np.broadcast_to((np.arange(ny) - (ny - 1) / 2.0)[:, None], (ny, nx))
    if sc.gain_error > 0:
        plain = scan_block(plan, dataclasses.replace(sc, gain_error=0.0), seed, z0, z1)
        diff = data - plain
        rms, mx = zip(*(_half_ring_profile(d, circle & (r < r_in), yv) for d in diff))
        out["ring_profile_rms_percent_of_contrast"] = 100 * float(np.mean(rms)) / contrast
        out["ring_profile_max_percent_of_contrast"] = 100 * float(np.max(mx)) / contrast
        out["ring_image_rms_percent_of_contrast"] = 100 * float(
            np.sqrt(np.mean(diff[:, circle] ** 2))) / contrast
    # noise: the same scan without photon noise
    if sc.flux is not None:
        quiet = scan_block(plan, dataclasses.replace(sc, flux=None), seed, z0, z1)
        noise = (data - quiet)[:, circle & (r < r_in)]
        out["noise_std_percent_of_contrast"] = 100 * float(noise.std()) / contrast
        out["snr_contrast_over_noise"] = float(contrast / noise.std())
    # effective point spread: scan ~ a * gaussian(phantom, sigma) + b inside the tube
    inner = (r < r_in - plan.voxels_per_diameter / 2)[None] & np.ones((z1 - z0, 1, 1), bool)
    inner[:6] = inner[-6:] = False
    target = data[inner]

    def misfit(sig):
        sz, sxy = np.abs(sig)
        b = ndimage.gaussian_filter(f, (sz, sxy, sxy))[inner]
        coef, res, *_ = np.linalg.lstsq(np.c_[b, np.ones(b.size)], target, rcond=None)
        return float(res[0])

    fit = optimize.minimize(misfit, [1.0, 1.0], method="Nelder-Mead",
                            options={"xatol": 0.02, "fatol": 1e-6 * misfit([1.0, 1.0])})
    best = (fit.fun, *np.abs(fit.x).round(2).tolist())
    out["fitted_gaussian_psf_sigma_z_xy"] = [best[1], best[2]]
    out["fit_residual_rms_percent_of_contrast"] = 100 * np.sqrt(best[0] / inner.sum()) / contrast
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="scan folder (README.txt there)")
    ap.add_argument("--work", type=Path, help="where the DEM pours go (default OUT/pours)")
    ap.add_argument("--only", nargs="+", choices=sorted(SCANS), help="scans to make")
    ap.add_argument("--measure-only", action="store_true", help="re-measure existing scans")
    ap.add_argument("--readme-only", action="store_true",
                    help="rewrite README.txt from scans.json")
    args = ap.parse_args(argv)
    out = args.out
    work = args.work or out / "pours"
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    record_path = out / "scans.json"
    records = json.loads(record_path.read_text()) if record_path.exists() else {}
    for name in [] if args.readme_only else (args.only or SCANS):
        pour_name, vpd, extra = SCANS[name]
        packing = pour(work, pour_name)
        stack = out / f"{name}.tif"
        cmd = [sys.executable, "-m", "xct2kg", "render", str(packing), "--voxels-per-diameter",
               str(vpd), "--ct", *extra, "--quiet", "--out", str(stack)]
        rec = records.get(name, {})
        if not args.measure_only or not stack.exists():
            wall, cpu = _run(cmd)
            rec.update(wall_s=wall, cpu_s=cpu)
        margin = float(extra[extra.index("--margin") + 1])
        rec["command"] = " ".join(["python3 -m xct2kg"] + cmd[3:])
        rec["packing"] = str(packing)
        rec["files"] = [f"{name}.tif", f"{name}.json", f"{name}.truth.csv", f"{name}.truth.json"]
        rec.update(measure(stack, packing, vpd, margin))
        nz, ny, nx = rec["shape_zyx"]
        if "cpu_s" in rec:
            rec["cpu_s_per_slice"] = rec["cpu_s"] / nz
            rec["cpu_s_per_mvoxel"] = rec["cpu_s"] / (nz * ny * nx / 1e6)
        records[name] = rec
        record_path.write_text(json.dumps(records, indent=1))
        print(name, json.dumps(rec, indent=1), flush=True)
    write_readme(out, records)
    return 0


def write_readme(out: Path, records: dict) -> None:
    lines = ["Realistic CT scans for the detector work (xct2kg issue 12).",
             "Regenerate: PYTHONPATH=<repo> python3 benchmarks/make_ct_scans.py --out " + str(out),
             "",
             "Each scan NAME.tif (uint16, ImageJ, axes ZYX) comes with NAME.json (every scanner",
             "parameter: imaging.kind = ct, the beam's attenuation in 1/voxel, grey levels), ",
             "NAME.truth.csv + NAME.truth.json (one row per bead in voxel coordinates x, y, z of",
             "the stack, radius in voxels, wall = 1 for beads glued to the tube; the domain is",
             "the tube in voxels). Grey: void 10000, grain 40000 at the effective attenuation",
             "of a thin sample (thick samples reconstruct lower: beam hardening), 0 outside",
             "the reconstruction circle. Measured on a 24-slice slab in the middle of the pile:",
             "cupping = grain grey at 0.75-0.9 R_tube over grain grey at r < 0.25 R_tube",
             "(voxels >= 2 voxels inside beads); rings = scan minus the same scan without gain",
             "errors (radial profile rms per half plane: 180-deg scans draw half rings); noise",
             "= scan minus the same scan without photon noise; psf = Gaussian sigma (z, xy) that",
             "best fits the scan to the exact phantom. CPU times were measured on a shared",
             "2-core machine (load 5-20).",
             "To rescan any slab with an effect switched off (the scans are deterministic):",
             "  sc = synthetic.scanner.Scanner.from_json(read_stack(tif).metadata['imaging'])",
             "  plan = synthetic.render.plan_render(load_packing(packing), vpd, margin=m)",
             "  synthetic.scanner.scan_block(plan, dataclasses.replace(sc, flux=None), seed,",
             "                               z0, z1)",
             ""]
    lines.append("The pours (DEM, LAMMPS; beads 3 mm, friction 0.5, the wall beads glued):")
    lines += [f"  python3 -m xct2kg synth dem --n {n} --friction 0.5 --container-diameter {t} "
              f"--seed 1 --out pours/dem_{name}.csv" for name, (n, t) in POURS.items()
              if any(r.get("packing", "").endswith(f"dem_{name}.csv") for r in records.values())]
    lines.append("")
    lines.append("Which scan for what:")
    lines += [f"  {name:<16} {USE.get(name, '')}" for name in records]
    lines.append("")
    for name, rec in records.items():
        lines.append(f"== {name}: {USE.get(name, '')}")
        lines.append(f"  files:   {', '.join(rec['files'])}")
        lines.append(f"  command: {rec['command']}")
        lines.append(f"  packing: {rec['packing']}")
        keys = [k for k in rec if k not in ("files", "command", "packing")]
        for k in keys:
            v = rec[k]
            v = f"{v:.4g}" if isinstance(v, float) else v
            lines.append(f"  {k}: {v}")
        lines.append("")
    (out / "README.txt").write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
