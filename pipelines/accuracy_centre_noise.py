"""How far Gaussian centre errors bias k: k(eps) on LS packings at three packing fractions.

For each packing (LS, jammed at p = 1e12, growth rates chosen to span phi ~0.61-0.645) and
each error eps (per coordinate, in bead diameters) the true centres are perturbed with
seeded Gaussian noise, re-tessellated, and compared with the exact cells. Fits the noise
coefficient ``c`` of ``var(V)_obs = var(V)_0 + c eps^2 d^6`` per packing and checks the
correction :func:`xct2kg.kgamma.k_corrected_for_centre_noise`.

Writes ``OUT/centre_noise.csv|.md`` (one row per packing and eps), ``OUT/centre_noise_c.csv|.md``
(c per packing) and ``OUT/centre_noise.png`` (k_obs/k_0 vs eps with the model, and c vs phi).

    python -m pipelines.accuracy_centre_noise --out OUT [--full] [--cache DIR]

Default: N = 2000, 2 seeds, 3 realisations (a few minutes on 2 cores); ``--full``: N = 10000,
3 seeds, 5 realisations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines._common import (ls_packing, pipeline_parser, pyplot, save_figure,
                               write_tables)

from tqdm.auto import tqdm

from xct2kg import kgamma as kg
from xct2kg.voronoi import cell_volumes

EPS = (0.002, 0.005, 0.01, 0.02, 0.05)
GROWTH_RATES = (0.5, 0.05, 0.002)


def run(out: Path, n: int, seeds, realisations: int, cache: Path, growth_rates=GROWTH_RATES,
        eps_values=EPS) -> dict:
    rows = {k: [] for k in ("growth_rate", "seed", "phi", "eps_d", "k0", "k_obs",
                            "k_bias", "k_corrected", "c_single")}
    crow = {k: [] for k in ("growth_rate", "seed", "phi", "k0", "c", "c_stderr")}
    jobs = [(g, s) for g in growth_rates for s in seeds]
    bar = tqdm(total=len(jobs) * (1 + len(eps_values) * realisations), desc="centre noise")
    for g, s in jobs:
        bar.set_postfix_str(f"LS G={g:g} seed={s}")
        p = ls_packing(cache, n, g, s)
        v0 = cell_volumes(p, diameter=1.0).volume
        k0, var0 = kg.k_moment(v0), v0.var()
        phi = kg.VS_D3 / v0.mean()
        bar.update()
        dvar, e2 = [], []
        for eps in eps_values:
            ks, kc, cs = [], [], []
            for r in range(realisations):
                rng = np.random.default_rng([s, r, int(round(eps * 1e6))])
                q = p.replace(positions=p.positions + rng.normal(0, eps, p.positions.shape))
                v = cell_volumes(q, diameter=1.0).volume
                ks.append(kg.k_moment(v))
                kc.append(kg.k_corrected_for_centre_noise(ks[-1], v.var(), eps))
                cs.append((v.var() - var0) / eps**2)
                dvar.append(v.var() - var0)
                e2.append(eps**2)
                bar.update()
            for key, val in (("growth_rate", g), ("seed", s), ("phi", phi), ("eps_d", eps),
                             ("k0", k0), ("k_obs", np.mean(ks)),
                             ("k_bias", np.mean(ks) / k0 - 1), ("k_corrected", np.mean(kc)),
                             ("c_single", np.mean(cs))):
                rows[key].append(val)
        dvar, e2 = np.array(dvar), np.array(e2)
        # least squares through the origin, weighting each point by 1/eps^2 (relative error)
        w = 1.0 / e2
        c = np.sum(w * dvar * e2) / np.sum(w * e2**2)
        resid = dvar - c * e2
        c_err = np.sqrt(np.sum(w * resid**2) / (len(e2) - 1) / np.sum(w * e2**2))
        for key, val in (("growth_rate", g), ("seed", s), ("phi", phi), ("k0", k0), ("c", c),
                         ("c_stderr", c_err)):
            crow[key].append(val)
    bar.close()
    out.mkdir(parents=True, exist_ok=True)
    write_tables(out, "centre_noise", rows)
    write_tables(out, "centre_noise_c", crow)
    plot(out / "centre_noise.png", rows, crow)
    return {"rows": rows, "c": crow}


def fit_c_vs_phi(crow):
    """Weighted straight line c(phi); returns (slope, intercept)."""
    w = 1.0 / np.asarray(crow["c_stderr"]) ** 2
    slope, intercept = np.polyfit(crow["phi"], crow["c"], 1, w=np.sqrt(w))
    return float(slope), float(intercept)


def plot(path, rows, crow):
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    eps = np.asarray(rows["eps_d"])
    ratio = np.asarray(rows["k_obs"]) / np.asarray(rows["k0"])
    phis = np.asarray(rows["phi"])
    sc = a.scatter(eps, ratio, c=phis, cmap="viridis", s=18, label="measured")
    grid = np.geomspace(eps.min() * 0.8, eps.max() * 1.2, 100)
    c_mean = float(np.mean(crow["c"]))
    for i, (k0, phi) in enumerate(zip(crow["k0"], crow["phi"])):
        var0 = (kg.VS_D3 / phi - kg.VMIN_D3) ** 2 / k0  # in d^6
        a.plot(grid, 1 / (1 + c_mean * grid**2 / var0), "k-", lw=0.5, alpha=0.6,
               label=f"1/(1 + c eps^2/var0), c = {c_mean:.3f}" if i == 0 else None)
    a.set_xscale("log")
    a.set_xticks(sorted(set(rows["eps_d"])))
    a.set_xticklabels([f"{e:g}" for e in sorted(set(rows["eps_d"]))])
    a.minorticks_off()
    a.set_xlabel("centre error eps / d (per coordinate)")
    a.set_ylabel("k_obs / k_0")
    a.legend(fontsize=8)
    fig.colorbar(sc, ax=a, label="phi")
    b.errorbar(crow["phi"], crow["c"], yerr=crow["c_stderr"], fmt="o")
    slope, intercept = fit_c_vs_phi(crow)
    pg = np.linspace(min(crow["phi"]) - 0.005, max(crow["phi"]) + 0.005, 10)
    b.plot(pg, intercept + slope * pg, "k--", lw=0.8,
           label=f"c = {intercept + slope * 0.646:.3f} {slope:+.2f} (phi - 0.646)")
    b.legend(fontsize=8)
    b.set_xlabel("phi")
    b.set_ylabel("c  (var_obs - var_0 = c eps^2 d^6)")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    ap = pipeline_parser(__doc__, "N = 10000, 3 seeds, 5 realisations")
    args = ap.parse_args(argv)
    n, seeds, real = (10000, (1, 2, 3), 5) if args.full else (2000, (1, 2), 3)
    res = run(args.out, n, seeds, real, args.cache or args.out / "cache")
    c = res["c"]
    for g, phi, cc, ce in zip(c["growth_rate"], c["phi"], c["c"], c["c_stderr"]):
        print(f"G={g:<6g} phi={phi:.4f} c={cc:.3f} +- {ce:.3f}")
    slope, intercept = fit_c_vs_phi(c)
    print(f"c(phi) = {intercept + slope * 0.646:.3f} {slope:+.2f} (phi - 0.646); "
          f"mean c = {np.mean(c['c']):.3f}")
    rows = res["rows"]
    for eps in EPS:
        sel = np.asarray(rows["eps_d"]) == eps
        bias = np.mean(np.asarray(rows['k_bias'])[sel])
        after = np.mean(np.asarray(rows['k_corrected'])[sel] / np.asarray(rows['k0'])[sel] - 1)
        print(f"eps = {eps:<6g} k bias {bias * 100:+.1f} %, "
              f"after correction {after * 100:+.1f} %")
    print(f"wrote {args.out}/centre_noise.csv, .md, centre_noise_c.csv, .md, centre_noise.png")


if __name__ == "__main__":
    main()
