"""How far polydispersity biases k: standard Voronoi vs Laguerre vs per-bead Vmin.

LS packings with log-normal diameters of coefficient of variation CV are analysed three ways:

- ``voronoi``: plain Voronoi cells, one ``Vmin = 0.694 <d>^3`` (what a monodisperse
  analysis of a slightly polydisperse sample does);
- ``voronoi_perbead``: plain Voronoi cells, per-bead ``Vmin_i = 0.694 d_i^3``;
- ``laguerre``: radical (Laguerre) cells with per-bead ``Vmin_i`` (free volume
  ``V_i - 0.694 d_i^3``).

Writes ``OUT/polydispersity.csv|.md`` and ``OUT/polydispersity.png`` (k vs CV), and prints
how much of the experimental k spread (11-15) polydispersity of 1-3 % can explain.

    python -m pipelines.accuracy_polydispersity --out OUT [--full] [--cache DIR]

Default: N = 2000, CV in {0, 0.01, 0.02, 0.03, 0.05, 0.10, 0.20}, 2 seeds, G = 0.002;
``--full``: N = 10000, 3 seeds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines._common import (ls_packing, pipeline_parser, pyplot, save_figure,
                               write_tables)

from tqdm.auto import tqdm

from xct2kg import kgamma as kg
from xct2kg.voronoi import cell_volumes

CVS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.10, 0.20)


def analyse(p) -> dict:
    """k three ways for one packing (lengths in units of the mean true diameter)."""
    d = 2.0 * p.radii
    dmean = d.mean()
    vor = cell_volumes(p, diameter=dmean).volume
    lag = cell_volumes(p, laguerre=True, diameter=dmean).volume
    per_bead = kg.VMIN_D3 * d**3
    return {
        "phi": float(np.sum(kg.VS_D3 * d**3) / vor.sum()),
        "cv_measured": float(d.std() / dmean),
        "k_voronoi": kg.k_moment(vor, kg.VMIN_D3 * dmean**3),
        "k_voronoi_perbead": kg.k_moment(vor, per_bead),
        "k_laguerre": kg.k_moment(lag, per_bead),
    }


def run(out: Path, n: int, seeds, cvs, growth_rate: float, cache: Path) -> dict:
    cols = {k: [] for k in ("cv", "seed", "cv_measured", "phi", "k_voronoi",
                            "k_voronoi_perbead", "k_laguerre")}
    jobs = [(cv, s) for cv in cvs for s in seeds]
    for cv, s in tqdm(jobs, desc="polydispersity"):
        p = ls_packing(cache, n, growth_rate, s, polydispersity=cv)
        r = analyse(p)
        cols["cv"].append(cv)
        cols["seed"].append(s)
        for k, v in r.items():
            cols[k].append(v)
    out.mkdir(parents=True, exist_ok=True)
    write_tables(out, "polydispersity", cols)
    plot(out / "polydispersity.png", cols)
    return cols


def plot(path, cols):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    cv = np.asarray(cols["cv"])
    for key, label in (("k_voronoi", "Voronoi, Vmin = 0.694 <d>^3"),
                       ("k_voronoi_perbead", "Voronoi, per-bead Vmin"),
                       ("k_laguerre", "Laguerre, per-bead Vmin")):
        k = np.asarray(cols[key])
        ucv = np.unique(cv)
        ax.plot(ucv, [k[cv == u].mean() for u in ucv], "o-", label=label)
    ax.axhspan(11, 15, color="0.9", label="experimental k range")
    ax.set_xlabel("polydispersity CV of d")
    ax.set_ylabel("k")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    ap = pipeline_parser(__doc__, "N = 10000, 3 seeds")
    ap.add_argument("--growth-rate", type=float, default=0.002)
    args = ap.parse_args(argv)
    n, seeds = (10000, (1, 2, 3)) if args.full else (2000, (1, 2))
    cols = run(args.out, n, seeds, CVS, args.growth_rate, args.cache or args.out / "cache")
    cv = np.asarray(cols["cv"])
    for key in ("k_voronoi", "k_voronoi_perbead", "k_laguerre"):
        k = np.asarray(cols[key])
        means = {u: k[cv == u].mean() for u in np.unique(cv)}
        line = ", ".join(f"CV {u:g}: {m:.2f}" for u, m in means.items())
        print(f"{key:>18}: {line}")
    k = np.asarray(cols["k_voronoi"])
    k0, k1, k3 = (k[cv == u].mean() for u in (0.0, 0.01, 0.03))
    print(f"monodisperse analysis: CV 1 % lowers k by {k0 - k1:.2f}, CV 3 % by {k0 - k3:.2f} "
          f"(the experimental spread 11-15 is 4)")
    print(f"wrote {args.out}/polydispersity.csv, .md, .png")


if __name__ == "__main__":
    main()
