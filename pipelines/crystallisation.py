"""Crystallisation of slowly grown LS packings and its effect on k.

The paper says k "drops sharply above phi ~ 0.64 where in the LS simulations a crystalline
phase starts to nucleate". This pipeline measures it: LS packings (monodisperse, periodic,
jammed to p = 1e12) at slow growth rates down to the paper's G = 2e-5, the Voronoi/kGamma
statistics of each, and the fraction of crystal-like beads (Steinhardt q6 with the ten
Wolde/Frenkel criterion, :mod:`xct2kg.order`: neighbours within 1.4 d, d6 > 0.7, >= 7 bonds).

Outputs in ``--out``: ``crystallisation.csv/.md`` (one row per sample, with k of the whole
sample and of its amorphous and crystal-like beads separately), ``verdict.md``,
``k_phi_crystal.png`` (k vs phi coloured by the crystal fraction), ``volume_pdf_crystal.png``
(the volume distribution of the most crystalline sample, split into crystal-like and
amorphous beads, beside a glass), and ``report.html``.

Packings are cached as ``CACHE/ls/ls_n{N}_g{G}_cv0_s{seed}.csv`` (the names of
``pipelines/_common.ls_packing``); a missing one is generated only with ``--generate``
(the slow ones take CPU-hours: make them beforehand with
``python -m xct2kg synth ls --n N --growth-rate G --seed S --out CACHE/ls/...csv``).

    python -m pipelines.crystallisation --out OUT --cache CACHE [--generate]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from pipelines._common import ls_packing, pyplot, save_figure, write_tables
from xct2kg import kgamma as kg
from xct2kg.io import write_json
from xct2kg.order import BOND_THRESHOLD, CUTOFF_D, MIN_BONDS, crystallinity
from xct2kg.packing import read_packing
from xct2kg.report import write_stats

#: (N, G, seed) of the default run: G from the quick table's slowest (5e-3) to 2e-5.
DEFAULT_SAMPLES = ((2000, 0.001, 1),
                   (1000, 0.005, 1), (1000, 0.001, 1), (1000, 0.001, 2), (1000, 5e-4, 1),
                   (1000, 2e-4, 1),
                   (500, 0.005, 1), (500, 5e-4, 1), (500, 1e-4, 1), (500, 1e-4, 2),
                   (500, 2e-5, 1))
#: Crystal-like fractions below which a sample is amorphous / from which it is crystallising
#: (a fast-grown LS glass has ~0.2 %; the criterion's chance rate in a glass is a few %).
AMORPHOUS = 0.05
CRYSTALLISING = 0.10
#: Vmin in units of Vs (kGamma's minimal Voronoi cell).
VMIN_VS = 1.0 / kg.VARPHI_MAX
#: Voronoi cell of a perfect fcc/hcp crystal at contact, in units of Vs.
V_FCC_VS = 1.0 / (np.pi / np.sqrt(18.0))


def parse_samples(text: str):
    """``"N:G:SEED,N:G:SEED"`` -> tuple of (int, float, int)."""
    out = []
    for item in text.split(","):
        n, g, s = item.split(":")
        out.append((int(n), float(g), int(s)))
    return tuple(out)


def packing_path(cache: Path, n: int, g: float, seed: int) -> Path:
    return Path(cache) / "ls" / f"ls_n{n}_g{g:g}_cv0_s{seed}.csv"


def _stats(path: Path, out_dir: Path, n_boot: int, seed: int) -> dict:
    summary = out_dir / "summary.json"
    if summary.exists() and summary.stat().st_mtime >= path.stat().st_mtime:
        return json.loads(summary.read_text())
    return write_stats(read_packing(path), out_dir, n_boot=n_boot, seed=seed, progress=False)


def _cells(path: Path):
    """(index, V/Vs, used) columns of a stats ``cells.csv``."""
    import csv

    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return (np.array([int(r["index"]) for r in rows]),
            np.array([float(r["volume_over_vs"]) for r in rows]),
            np.array([r["used"] == "1" for r in rows]))


#: Fewest cells for the k of a subset (amorphous or crystal-like beads of one sample).
MIN_SUBSET = 20


def _k(v_over_vs) -> float:
    return (float(kg.k_moment(v_over_vs, VMIN_VS)) if len(v_over_vs) >= MIN_SUBSET
            else float("nan"))


def from_checkpoint(path: Path, min_pressure: float):
    """The packing of an unfinished LS run's checkpoint (``PATH.ckpt.npz``), written to
    ``PATH.ckpt.csv``, when its reduced pressure has reached ``min_pressure``; else None.

    Above p ~ 1e3 the beads rattle in cages of ~3 d / p, so positions, Voronoi volumes and
    bond order are those of the jammed packing to ~0.3 % of d; the table says which
    pressure each sample reached.
    """
    from synthetic.ls import LSSimulation
    from xct2kg.packing import write_packing

    ckpt = path.with_suffix(".ckpt.npz")
    if not ckpt.exists():
        return None
    sim = LSSimulation.load(ckpt)
    if not sim.pressure >= min_pressure:
        return None
    out = path.with_suffix(".ckpt.csv")
    write_packing(sim.to_packing(), out)
    return out


def measure(cache: Path, samples, *, n_boot=500, generate=False,
            checkpoint_pressure=None) -> list[dict]:
    """Stats + crystallinity of every sample present in the cache (or generated).

    With ``checkpoint_pressure``, a sample whose packing is missing but whose LS checkpoint
    has reached that reduced pressure is measured from the checkpoint.
    """
    rows = []
    for n, g, seed in samples:
        path = packing_path(cache, n, g, seed)
        if not path.exists() and checkpoint_pressure is not None:
            path = from_checkpoint(path, checkpoint_pressure) or path
        if not path.exists():
            if not generate:
                print(f"crystallisation: skipping N={n} G={g:g} seed={seed}: {path} is "
                      f"missing (use --generate)", file=sys.stderr)
                continue
            ls_packing(cache, n, g, seed)
        pk = read_packing(path)
        summary = _stats(path, cache / "stats" / path.stem, n_boot, seed)
        order = crystallinity(pk)
        idx, v, used = _cells(cache / "stats" / path.stem / "cells.csv")
        cryst = order.crystal[idx]
        rows.append({
            "n": n, "growth_rate": g, "seed": seed, "path": path, "summary": summary,
            "volumes": v[used], "crystal": cryst[used], "q6": order.ql,
            "crystal_fraction": order.crystal_fraction, "mean_q6": order.mean_ql,
            "k_amorphous": _k(v[used & ~cryst]), "k_crystal": _k(v[used & cryst]),
            "meta": pk.metadata})
    return rows


def table_columns(rows) -> dict:
    cols = {k: [] for k in ("N", "G", "seed", "phi", "k", "k_ci95_lo", "k_ci95_hi",
                            "crystal_fraction", "mean_q6", "k_amorphous_beads",
                            "k_crystal_beads", "sigma_V_over_Vs", "stop", "pressure", "events",
                            "ls_wall_s", "packing")}
    for r in rows:
        s, m = r["summary"], r["meta"]
        ci = s.get("k_ci95") or (np.nan, np.nan)
        cols["N"].append(r["n"])
        cols["G"].append(f"{r['growth_rate']:g}")
        cols["seed"].append(r["seed"])
        cols["phi"].append(float(s["phi"]))
        cols["k"].append(float(s["k"]))
        cols["k_ci95_lo"].append(float(ci[0]))
        cols["k_ci95_hi"].append(float(ci[1]))
        cols["crystal_fraction"].append(r["crystal_fraction"])
        cols["mean_q6"].append(r["mean_q6"])
        cols["k_amorphous_beads"].append(r["k_amorphous"])
        cols["k_crystal_beads"].append(r["k_crystal"])
        cols["sigma_V_over_Vs"].append(float(s["sigma_V_over_Vs"]))
        cols["stop"].append(str(m.get("stop_reason")))
        cols["pressure"].append(float(m.get("pressure", np.nan)))
        cols["events"].append(int(m.get("events", -1)))
        cols["ls_wall_s"].append(float(m.get("wall_seconds", np.nan)))
        cols["packing"].append(Path(r["path"]).name)
    return cols


def verdict(rows) -> list[str]:
    """The claim "k drops sharply above phi ~ 0.64 where LS packings crystallise", tested.

    Samples are amorphous below :data:`AMORPHOUS` crystal-like fraction and crystallising
    from :data:`CRYSTALLISING` on; the claim holds when the crystallising ones lie above
    phi 0.64 and every one of them has a k lower than every amorphous one by more than 1.
    """
    phi = np.array([float(r["summary"]["phi"]) for r in rows])
    k = np.array([float(r["summary"]["k"]) for r in rows])
    x = np.array([r["crystal_fraction"] for r in rows])
    glass = x < AMORPHOUS
    cryst = x >= CRYSTALLISING

    def describe(sel, name):
        return (f"{name}: {sel.sum()} samples, phi {phi[sel].min():.4f}..{phi[sel].max():.4f}, "
                f"crystal-like fraction {x[sel].min():.3f}..{x[sel].max():.3f}, "
                f"k {k[sel].min():.2f}..{k[sel].max():.2f}")

    out = []
    if glass.any():
        out.append(describe(glass, f"amorphous (crystal-like fraction < {AMORPHOUS:g})"))
    if cryst.any():
        out.append(describe(cryst, f"crystallising (fraction >= {CRYSTALLISING:g})"))
    if glass.any() and cryst.any():
        above = bool(np.all(phi[cryst] > 0.64))
        drop = bool(k[cryst].max() < k[glass].min() - 1)
        rel = 1 - np.median(k[cryst]) / np.median(k[glass])
        out.append(f"k drops above phi 0.64 where LS packings crystallise: "
                   f"{'YES' if drop and above else 'NO'} -- median k "
                   f"{np.median(k[glass]):.2f} (amorphous) -> {np.median(k[cryst]):.2f} "
                   f"(crystallising), {100 * rel:.0f} % lower; every crystallising sample "
                   f"below every amorphous one by > 1: {'yes' if drop else 'no'}; "
                   f"crystallising samples all above phi 0.64: {'yes' if above else 'no'}")
        if len(rows) > 2:
            r = float(np.corrcoef(x, k)[0, 1])
            out.append(f"k against crystal-like fraction over all {len(rows)} samples: "
                       f"Pearson r = {r:.2f}")
    else:
        out.append("k drops above phi 0.64 where LS packings crystallise: NOT TESTED -- "
                   "need both amorphous and crystallising samples")
    return out


def figure_k_phi(rows, path: Path) -> None:
    plt = pyplot()
    phi = np.array([float(r["summary"]["phi"]) for r in rows])
    k = np.array([float(r["summary"]["k"]) for r in rows])
    x = np.array([r["crystal_fraction"] for r in rows])
    ci = np.array([r["summary"].get("k_ci95") or (np.nan, np.nan) for r in rows], float)
    n = np.array([r["n"] for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.3))
    ax = axes[0]
    ax.errorbar(phi, k, yerr=np.abs(ci.T - k), fmt="none", ecolor="0.6", lw=0.8)
    for nn, mk in zip(sorted(set(n)), "os^D"):
        s = n == nn
        sc = ax.scatter(phi[s], k[s], c=x[s], cmap="viridis", vmin=0, vmax=1, marker=mk,
                        s=45, edgecolors="k", linewidths=0.5, label=f"LS N = {nn}")
    fig.colorbar(sc, ax=ax, label="crystal-like fraction")
    ax.axvline(0.64, color="r", lw=0.8, ls="--")
    ax.axhspan(11, 15, color="0.93", zorder=-1, label="paper: k in 11..15")
    ax.set_xlabel("phi")
    ax.set_ylabel("k")
    ax.legend(fontsize=7)
    ax.set_title("k vs phi, coloured by the crystal-like fraction", fontsize=9)
    ax = axes[1]
    g = np.array([r["growth_rate"] for r in rows])
    for nn, mk in zip(sorted(set(n)), "os^D"):
        s = n == nn
        sc = ax.scatter(g[s], x[s], c=phi[s], cmap="plasma", vmin=0.63, vmax=0.72, marker=mk,
                        s=45, edgecolors="k", linewidths=0.5, label=f"N = {nn}")
    fig.colorbar(sc, ax=ax, label="phi")
    ax.set_xscale("log")
    ax.set_xlabel("growth rate G (box units, v_rms = 1)")
    ax.set_ylabel("crystal-like fraction (q6: d6 > 0.7, >= 7 bonds)")
    ax.legend(fontsize=7)
    ax.set_title("crystallisation vs growth rate", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def figure_volumes(rows, path: Path) -> None:
    """p(V/Vs) split into crystal-like and amorphous beads: the most amorphous sample, a
    partly crystalline one (fraction nearest 0.3) and the most crystalline one."""
    plt = pyplot()
    xs = np.array([r["crystal_fraction"] for r in rows])
    order = [int(np.argmin(xs))]
    part = np.flatnonzero((xs >= CRYSTALLISING) & (xs < 0.9))
    if part.size:
        order.append(int(part[np.argmin(np.abs(xs[part] - 0.3))]))
    order.append(int(np.argmax(xs)))
    order = list(dict.fromkeys(order))
    allv = np.concatenate([rows[i]["volumes"] for i in order])
    bins = np.linspace(VMIN_VS, np.quantile(allv, 0.998), 36)
    fig, axes = plt.subplots(1, len(order), figsize=(4.6 * len(order), 4.2), squeeze=False,
                             sharey=True)
    for ax, i in zip(axes[0], order):
        r = rows[i]
        v, c, s = r["volumes"], r["crystal"], r["summary"]
        w = np.full(len(v), 1.0 / (len(v) * np.diff(bins)[0]))
        ax.hist([v[c], v[~c]], bins=bins, weights=[w[c], w[~c]], stacked=True,
                color=["C3", "C0"], alpha=0.75,
                label=[f"crystal-like ({100 * c.mean():.0f} %)", "amorphous"])
        grid = np.linspace(VMIN_VS + 1e-4, bins[-1], 300)
        ax.plot(grid, kg.pdf_v(grid, float(s["k"]), 1 / float(s["phi"]), VMIN_VS), "k-",
                lw=1, label=f"kGamma k = {float(s['k']):.1f} (no fit)")
        ax.axvline(V_FCC_VS, color="C3", ls=":", lw=1, label="fcc cell, 1/0.7405 Vs")
        ax.set_title(f"LS N = {r['n']}, G = {r['growth_rate']:g}, seed {r['seed']}: "
                     f"phi {float(s['phi']):.3f}", fontsize=9)
        ax.set_xlabel("V / Vs")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("p(V/Vs)")
    fig.suptitle("Voronoi volume distributions from glass to crystal (stacked by bead type)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--cache", type=Path, help="packing cache (default OUT/cache)")
    ap.add_argument("--samples", type=parse_samples, default=DEFAULT_SAMPLES,
                    help="N:G:SEED,... (default: the committed run's samples)")
    ap.add_argument("--generate", action="store_true",
                    help="generate missing packings (slow growth rates take CPU-hours)")
    ap.add_argument("--bootstrap", type=int, default=500, help="bootstrap resamples (500)")
    ap.add_argument("--checkpoint-pressure", type=float, default=None, metavar="P",
                    help="measure a sample whose LS run has not finished from its checkpoint "
                         "once its reduced pressure has reached P (e.g. 1e3)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cache = args.cache or args.out / "cache"
    rows = measure(cache, args.samples, n_boot=args.bootstrap, generate=args.generate,
                   checkpoint_pressure=args.checkpoint_pressure)
    if not rows:
        sys.exit("crystallisation: no packing found; run with --generate")
    rows.sort(key=lambda r: (r["n"], -r["growth_rate"], r["seed"]))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    cols = table_columns(rows)
    write_tables(out, "crystallisation", cols)
    lines = verdict(rows)
    crit = (f"Crystal-like bead: Steinhardt q6 bonds d6 > {BOND_THRESHOLD} to >= {MIN_BONDS} "
            f"neighbours within {CUTOFF_D} d (xct2kg.order)")
    (out / "verdict.md").write_text("\n".join(["# Crystallisation verdict", "", crit, ""]
                                              + [f"- {v}" for v in lines]) + "\n")
    figure_k_phi(rows, out / "k_phi_crystal.png")
    figure_volumes(rows, out / "volume_pdf_crystal.png")
    command = shlex.join(["python", "-m", "pipelines.crystallisation",
                          *(sys.argv[1:] if argv is None else argv)])
    from xct2kg.html_report import write_run_report

    write_run_report(out / "report.html", title="LS crystallisation and k", columns=cols,
                     verdicts=lines, command=command, notes={"criterion": crit},
                     figures=[(out / "k_phi_crystal.png", "k vs phi, crystal fraction"),
                              (out / "volume_pdf_crystal.png", "volume distribution")])
    write_json(out / "run.json", {"command": command, "seconds": time.perf_counter() - t0,
                                  "samples": [[r["n"], r["growth_rate"], r["seed"]]
                                              for r in rows]})
    print((out / "crystallisation.md").read_text())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
