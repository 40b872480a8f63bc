"""Which scan resolution do you need? The whole chain packing -> render -> detect -> stats
against the truth chain packing -> stats.

For each imaging case (voxels per diameter d, PSF blur, SNR, polydispersity CV) a cached LS
packing is rendered (exact partial volume, seeded noise), detected with the forward-model
fit (per-grain radii when CV > 0), and tessellated in its periodic box exactly like the true
centres (Laguerre when CV > 0). Reports k_measured/k_true, phi error, the RMS centre error
and the detection rate.

Writes ``OUT/accuracy_image.csv|.md`` and ``OUT/accuracy_image.png``.

    python -m pipelines.accuracy_image --out OUT [--full] [--cache DIR]

Default: one parameter at a time around d = 16, blur 1, SNR 10, CV 0 (N = 500, a few
minutes); ``--full``: the whole grid d in {8, 12, 16, 20, 30} x blur {0.5, 1, 1.5, 2, 2.5} x
SNR {3, 5, 10, 30} x CV {0, 0.02, 0.05} on N = 2000 (hours).
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np

from pipelines._common import (as_periodic, ls_packing, periodic_plan, pipeline_parser,
                               pyplot, save_figure, write_tables)

from tqdm.auto import tqdm

from xct2kg import kgamma as kg
from xct2kg.voronoi import cell_volumes

BASE = {"d": 16.0, "blur": 1.0, "snr": 10.0, "cv": 0.0}
SCAN = {"d": (8.0, 12.0, 16.0, 20.0, 30.0), "blur": (0.5, 1.0, 1.5, 2.0, 2.5),
        "snr": (3.0, 5.0, 10.0, 30.0), "cv": (0.0, 0.02, 0.05)}


def cases(full: bool):
    if full:
        return [dict(zip(SCAN, v)) for v in itertools.product(*SCAN.values())]
    out = []
    for key, values in SCAN.items():
        for v in values:
            case = dict(BASE, **{key: v})
            if case not in out:
                out.append(case)
    return out


def k_of(packing, laguerre):
    """(k, phi) of a periodic packing in voxel units, with its own mean diameter."""
    d = 2.0 * float(np.mean(packing.radii)) if laguerre else float(packing.diameter)
    cells = cell_volumes(packing, laguerre=laguerre, diameter=d)
    v = cells.volume
    if laguerre:
        d3 = (2.0 * packing.radii) ** 3
    else:
        d3 = np.full(packing.n, d**3)
    return kg.k_moment(v, kg.VMIN_D3 * d3), float(np.sum(kg.VS_D3 * d3) / v.sum())


def one_case(packing, case, seed):
    """Render, detect and compare one case; returns a dict of measured figures.

    ``rms_axis_err_d`` is the per-coordinate RMS centre error in units of d (the 3-D RMS of
    :func:`synthetic.score.score_detection` over sqrt 3).
    """
    from synthetic.render import Imaging, render
    from synthetic.score import score_detection
    from xct2kg.detect import detect

    plan = periodic_plan(packing, case["d"])
    vol = render(plan, imaging=Imaging(blur=case["blur"], snr=case["snr"], dtype="uint16"),
                 seed=seed)
    t0 = time.perf_counter()
    laguerre = case["cv"] > 0
    det = detect(vol, case["d"], blur=case["blur"], fit_radius=laguerre)
    seconds = time.perf_counter() - t0
    found = as_periodic(det, plan, packing)
    truth = packing
    d = float(truth.diameter)
    sc = score_detection(found.positions, truth.positions, None, d,
                         box=truth.domain.lengths)
    k_true, phi_true = k_of(truth, laguerre)
    k_meas, phi_meas = k_of(found, laguerre) if found.n >= 2 else (np.nan, np.nan)
    return {**case, "n_true": truth.n, "found": sc["n_found"], "false_pos": sc["false_pos"],
            "rms_axis_err_d": sc["rms3d_all"] / np.sqrt(3.0),
            "diameter_err": float(found.diameter / d - 1) if found.diameter else
            float(2 * np.mean(found.radii) / (2 * np.mean(truth.radii)) - 1),
            "k_true": k_true, "k_measured": k_meas, "k_ratio": k_meas / k_true,
            "phi_true": phi_true, "phi_err": phi_meas - phi_true, "detect_s": seconds}


def run(out: Path, n: int, full: bool, cache: Path, seed: int = 1) -> dict:
    rows = None
    todo = cases(full)
    for case in tqdm(todo, desc="image accuracy"):
        packing = ls_packing(cache, n, 0.05, seed, polydispersity=case["cv"])
        r = one_case(packing, case, seed)
        if rows is None:
            rows = {k: [] for k in r}
        for k, v in r.items():
            rows[k].append(v)
    out.mkdir(parents=True, exist_ok=True)
    write_tables(out, "accuracy_image", rows)
    plot(out / "accuracy_image.png", rows)
    return rows


def plot(path, rows):
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6), sharey=True)
    for ax, key in zip(axes, SCAN):
        others = [k for k in SCAN if k != key]
        sel = np.all([np.asarray(rows[k]) == BASE[k] for k in others], axis=0)
        x = np.asarray(rows[key])[sel]
        y = np.asarray(rows["k_ratio"])[sel]
        order = np.argsort(x)
        ax.plot(x[order], y[order], "o-")
        ax.axhline(1, color="k", lw=0.6)
        ax.axhspan(0.985, 1.015, color="0.9")
        ax.set_xlabel({"d": "voxels per diameter", "blur": "PSF sigma (voxels)",
                       "snr": "SNR", "cv": "polydispersity CV"}[key])
        ax.set_title(", ".join(f"{k}={BASE[k]:g}" for k in others), fontsize=8)
    axes[0].set_ylabel("k_measured / k_true")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    ap = pipeline_parser(__doc__, "the whole grid on N = 2000")
    args = ap.parse_args(argv)
    run(args.out, 2000 if args.full else 500, args.full, args.cache or args.out / "cache")
    print((args.out / "accuracy_image.md").read_text())


if __name__ == "__main__":
    main()
