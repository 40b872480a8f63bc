"""Reproduce the paper's evidence: Voronoi distributions, collapse, k(phi), sigma(phi).

One command regenerates, from our own simulations and synthetic scans:

1. LS packings over growth rates (log-spaced), DEM pours over friction (and gravity);
2. synthetic XCT: a subset rendered at realistic settings (d = 12-20 voxels, blur 1-1.5,
   SNR 5-15, 1-3 % polydispersity) and run through the whole detection chain;
3. the paper's five figures (``fig1_pV.png`` ... ``fig5_sigma_phi.png``);
4. ``table.md`` / ``table.csv``: one row per sample, and a verdict per claim of the paper.

Everything is cached under ``--cache`` (default ``OUT/cache``): packings, volumes and
per-sample statistics directories, keyed by their parameters, so a re-run only recomputes
what changed. Every row of the table names the packing file and the ``xct2kg stats`` command
that regenerates its numbers.

    python -m pipelines.reproduce_paper --quick --out OUT      # < 15 min on 2 cores
    python -m pipelines.reproduce_paper --full --out OUT       # paper size (hours)
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines._common import (as_periodic, ls_packing, periodic_plan, pyplot,
                               save_figure, write_tables)

from tqdm.auto import tqdm

from xct2kg import kgamma as kg
from xct2kg.errors import InputError
from xct2kg.io import write_json
from xct2kg.packing import read_packing, write_packing
from xct2kg.report import write_stats


#: LS packings denser than this have begun to crystallise (random close packing ~0.64).
CRYSTAL_PHI = 0.645
#: Crystal-like bead fraction (xct2kg.order) from which a sample counts as crystallising.
CRYSTALLISING = 0.10


@dataclass(frozen=True)
class Config:
    """Sizes of one run (N, growth rates, frictions, XCT subset)."""

    name: str
    n_ls: int
    growth_rates: tuple
    n_dem: int
    frictions: tuple
    gravities: tuple = (9.81,)
    xct: tuple = ()  # (growth_rate, polydispersity, voxels_per_diameter, blur, snr)
    n_xct: int = 2000
    n_boot: int = 500
    seed: int = 1
    dem_kwargs: dict = field(default_factory=dict)


PRESETS = {
    # a handful of samples, for the test suite
    "tiny": Config("tiny", n_ls=400, growth_rates=(0.5, 0.05), n_dem=300, frictions=(0.5,),
                   xct=((0.05, 0.0, 12.0, 1.0, 10.0),), n_xct=250, n_boot=100,
                   dem_kwargs={"container_diameter": 8.0}),
    "quick": Config("quick", n_ls=2000, growth_rates=(0.5, 0.15, 0.05, 0.015, 0.005),
                    n_dem=2000, frictions=(0.01, 0.5, 1e4),
                    xct=((0.5, 0.02, 14.0, 1.2, 8.0), (0.005, 0.01, 16.0, 1.0, 12.0)),
                    n_xct=1000, dem_kwargs={"container_diameter": 12.0}),
    "full": Config("full", n_ls=10000,
                   growth_rates=tuple(float(g) for g in np.geomspace(0.5, 2e-5, 9)),
                   n_dem=9614, frictions=(1e-4, 0.01, 0.1, 0.5, 1.0, 1e4),
                   gravities=(1.0, 9.81),
                   xct=((0.5, 0.01, 12.0, 1.5, 5.0), (0.05, 0.02, 16.0, 1.2, 10.0),
                        (0.002, 0.03, 20.0, 1.0, 15.0)),
                   n_xct=10000, n_boot=1000),
}


def _stats(packing_path: Path, out_dir: Path, n_boot: int, seed: int, *, margin=2.0,
           laguerre=False) -> dict:
    """Cached ``xct2kg stats`` of one packing file; returns the summary."""
    summary = out_dir / "summary.json"
    if summary.exists() and summary.stat().st_mtime >= packing_path.stat().st_mtime:
        return json.loads(summary.read_text())
    return write_stats(read_packing(packing_path), out_dir, n_boot=n_boot, seed=seed,
                       margin=margin, laguerre=laguerre, progress=False)


def _crystal_fraction(packing_path: Path) -> float:
    """Fraction of crystal-like beads (q6, ten Wolde/Frenkel criterion; xct2kg.order)."""
    from xct2kg.order import crystallinity

    return crystallinity(read_packing(packing_path)).crystal_fraction


def _command(packing_path: Path, out_dir: Path, n_boot: int, seed: int, laguerre=False):
    args = ["xct2kg", "stats", str(packing_path), "--out", str(out_dir), "--bootstrap",
            str(n_boot), "--seed", str(seed)]
    if laguerre:
        args.append("--laguerre")
    return shlex.join(args)


def ls_samples(cfg: Config, cache: Path, bar) -> list[dict]:
    rows = []
    for g in cfg.growth_rates:
        bar.set_postfix_str(f"LS G={g:g}")
        ls_packing(cache, cfg.n_ls, g, cfg.seed)
        path = cache / "ls" / f"ls_n{cfg.n_ls}_g{g:g}_cv0_s{cfg.seed}.csv"
        out = cache / "stats" / path.stem
        s = _stats(path, out, cfg.n_boot, cfg.seed)
        rows.append({"family": "LS", "params": f"G={g:g}", "packing": path, "stats": out,
                     "summary": s, "command": _command(path, out, cfg.n_boot, cfg.seed),
                     "crystal_fraction": _crystal_fraction(path)})
        bar.update()
    return rows


def dem_samples(cfg: Config, cache: Path, bar) -> list[dict]:
    rows = []
    for grav in cfg.gravities:
        for mu in cfg.frictions:
            bar.set_postfix_str(f"DEM mu={mu:g} g={grav:g}")
            path = cache / "dem" / f"dem_n{cfg.n_dem}_mu{mu:g}_g{grav:g}_s{cfg.seed}.csv"
            if not path.exists():
                from synthetic.dem import pour

                work = cache / "dem" / (path.stem + ".work")
                pk = pour(cfg.n_dem, mu, gravity=grav, seed=cfg.seed, workdir=work,
                          progress=False, **cfg.dem_kwargs)
                write_packing(pk, path)
            out = cache / "stats" / path.stem
            s = _stats(path, out, cfg.n_boot, cfg.seed)
            rows.append({"family": "DEM", "params": f"mu={mu:g} g={grav:g}", "packing": path,
                         "stats": out, "summary": s,
                         "command": _command(path, out, cfg.n_boot, cfg.seed),
                         "crystal_fraction": _crystal_fraction(path)})
            bar.update()
    return rows


def xct_samples(cfg: Config, cache: Path, bar) -> list[dict]:
    """Synthetic XCT: LS packing -> periodic render with an image halo -> detect -> stats.

    The packing's own statistics (the truth chain) are reported beside the detected ones.
    """
    from synthetic.render import Imaging, write_stack
    from xct2kg.detect import detect
    from xct2kg.stack import read_stack

    rows = []
    for g, cv, vpd, blur, snr in cfg.xct:
        bar.set_postfix_str(f"XCT G={g:g} CV={cv:g} d={vpd:g}")
        src = cache / "ls" / f"ls_n{cfg.n_xct}_g{g:g}_cv{cv:g}_s{cfg.seed}.csv"
        packing = ls_packing(cache, cfg.n_xct, g, cfg.seed, polydispersity=cv)
        stem = f"xct_n{cfg.n_xct}_g{g:g}_cv{cv:g}_d{vpd:g}_b{blur:g}_snr{snr:g}_s{cfg.seed}"
        tif = cache / "xct" / f"{stem}.tif"
        plan = periodic_plan(packing, vpd)
        centres = cache / "xct" / f"{stem}.centres.csv"
        if not centres.exists() and not tif.exists():  # the tomogram only to detect from
            write_stack(plan, tif, imaging=Imaging(blur=blur, snr=snr, dtype="uint16"),
                        seed=cfg.seed, progress=False)
        params = f"LS G={g:g} CV={cv:g}, d={vpd:g} vox, blur {blur:g}, SNR {snr:g}"
        truth_out = cache / "stats" / (src.stem + (".laguerre" if cv > 0 else ""))
        if not centres.exists():
            try:
                det = detect(np.asarray(read_stack(tif).data), vpd, blur=blur,
                             fit_radius=cv > 0)
            except InputError as exc:
                # the detector's own refusal (a fit that cannot be trusted): a row that says
                # so, not a stopped run; nothing cached, so the next run tries again
                st = _stats(src, truth_out, cfg.n_boot, cfg.seed, laguerre=cv > 0)
                rows.append(_failed_row("XCT (synthetic)", params, tif, str(exc), st))
                bar.update()
                continue
            write_packing(as_periodic(det, plan, packing), centres)
        from xct2kg.detect.radii import laguerre_decision

        radii = laguerre_decision(read_packing(centres).metadata.get("radii"), cv > 0)
        lag = radii["used"]
        out = cache / "stats" / f"{stem}.detected"
        s = _stats(centres, out, cfg.n_boot, cfg.seed, laguerre=lag)
        st = _stats(src, truth_out, cfg.n_boot, cfg.seed, laguerre=cv > 0)
        rows.append({"family": "XCT (synthetic)",
                     "params": params + (", Laguerre" if lag else ", Voronoi" if cv > 0 else ""),
                     "radii": radii,
                     "packing": centres, "stats": out, "summary": s,
                     "truth_k": st.get("k"), "truth_phi": st.get("phi"),
                     "crystal_fraction": _crystal_fraction(centres),
                     "command": _command(centres, out, cfg.n_boot, cfg.seed, laguerre=lag)})
        bar.update()
    return rows


def _failed_row(family: str, params: str, source: Path, why: str, truth: dict) -> dict:
    """A table row for a sample whose detection refused to give a result (``why``)."""
    empty = {"n_used": 0, "phi": None, "k": None, "k_ci95": None, "sigma_V_over_Vs": None,
             "ks_statistic": None}
    return {"family": family, "params": params + ", DETECTION FAILED", "failed": why,
            "packing": source, "stats": None, "summary": empty,
            "truth_k": truth.get("k"), "truth_phi": truth.get("phi"),
            "crystal_fraction": None, "command": f"xct2kg detect {source} (failed: {why})"}


def _failures(rows: list[dict]) -> list[str]:
    """One line per failed row: the sample and why its detection refused."""
    return [f"{r['family']} {r['params']}: {r['failed']}" for r in rows if r.get("failed")]


def _used_volumes(stats_dir: Path) -> np.ndarray:
    """Used cell volumes of one sample in units of Vs (from its cells.csv)."""
    import csv

    with open(stats_dir / "cells.csv") as fh:
        r = csv.DictReader(fh)
        v = [float(row["volume_over_vs"]) for row in r if row["used"] == "1"]
    return np.asarray(v)


def _num(x):
    if isinstance(x, str):
        return float(x)  # "inf"
    return np.nan if x is None else float(x)


def figures(rows: list[dict], out: Path) -> None:
    plt = pyplot()
    colours = {"LS": "C0", "DEM": "C1", "XCT (synthetic)": "C2"}
    vols = [_used_volumes(r["stats"]) for r in rows]
    phis = np.array([_num(r["summary"]["phi"]) for r in rows])
    ks = np.array([_num(r["summary"]["k"]) for r in rows])

    # (1) p(V) vs V/Vs, linear and semi-log
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for r, v in zip(rows, vols):
        h, e = np.histogram(v, bins=40, density=True)
        c = 0.5 * (e[1:] + e[:-1])
        for ax in axes:
            ax.plot(c, h, ".-", lw=0.6, ms=3, color=colours[r["family"]], alpha=0.8)
    for fam, col in colours.items():
        axes[0].plot([], [], color=col, label=fam)
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("V / Vs")
        ax.set_ylabel("p(V/Vs)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 1: Voronoi volume distributions of all samples")
    fig.tight_layout()
    save_figure(fig, out / "fig1_pV.png")

    # (2) collapse in x, kGamma k = 13 and dashed 9 / 18
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    grid = np.linspace(1e-3, 3.2, 300)
    for r, v in zip(rows, vols):
        x = (v - 1 / kg.VARPHI_MAX) / (v.mean() - 1 / kg.VARPHI_MAX)
        h, e = np.histogram(x, bins=40, density=True)
        c = 0.5 * (e[1:] + e[:-1])
        for ax in axes:
            ax.plot(c, h, ".", ms=3, color=colours[r["family"]], alpha=0.7)
    for ax in axes:
        ax.plot(grid, kg.pdf_x(grid, 13), "k-", label="k = 13")
        ax.plot(grid, kg.pdf_x(grid, 9), "k--", lw=0.8, label="k = 9, 18")
        ax.plot(grid, kg.pdf_x(grid, 18), "k--", lw=0.8)
        ax.set_xlabel("x = (V - Vmin) / (<V> - Vmin)")
        ax.set_ylabel("p(x)")
    axes[1].set_yscale("log")
    axes[1].set_ylim(1e-4, 5)
    axes[0].legend(fontsize=8)
    fig.suptitle("Fig. 2: collapse on the kGamma law")
    fig.tight_layout()
    save_figure(fig, out / "fig2_collapse.png")

    # (3) loosest and densest samples against their no-fit kGamma
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, i, label in ((axes[0], int(np.nanargmin(phis)), "loosest"),
                         (axes[1], int(np.nanargmax(phis)), "densest")):
        v = vols[i]
        h, e = np.histogram(v, bins=40, density=True)
        c = 0.5 * (e[1:] + e[:-1])
        ax.semilogy(c, h, "o", ms=4, label=f"{rows[i]['family']} {rows[i]['params']}")
        g = np.linspace(1 / kg.VARPHI_MAX, e[-1] * 1.05, 300)
        if np.isfinite(ks[i]):
            ax.semilogy(g, kg.pdf_v(g, ks[i], 1 / phis[i], 1 / kg.VARPHI_MAX), "-",
                        label=f"kGamma k = {ks[i]:.1f}, phi = {phis[i]:.3f} (no fit)")
        pos = h[h > 0]
        ax.set_ylim(pos.min() / 3, pos.max() * 3)
        ax.set_title(label)
        ax.set_xlabel("V / Vs")
        ax.set_ylabel("p(V/Vs)")
        ax.legend(fontsize=7)
    fig.suptitle("Fig. 3: single samples against their no-fit kGamma")
    fig.tight_layout()
    save_figure(fig, out / "fig3_single.png")

    # (4) k vs phi by family, crystallising LS marked
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for fam, col in colours.items():
        sel = np.array([r["family"] == fam for r in rows])
        if not sel.any():
            continue
        ci = np.array([[_num(c) for c in r["summary"].get("k_ci95") or (np.nan, np.nan)]
                       for r in np.array(rows, dtype=object)[sel]])
        yerr = np.abs(ci.T - ks[sel])
        ax.errorbar(phis[sel], ks[sel], yerr=yerr, fmt="o", color=col, label=fam, ms=5)
    xs = np.array([_num(r.get("crystal_fraction")) for r in rows])
    cryst = np.array([r["family"] == "LS" for r in rows]) & (xs >= CRYSTALLISING)
    if cryst.any():
        ax.plot(phis[cryst], ks[cryst], "s", mfc="none", mec="r", ms=11,
                label=f"LS, crystal-like fraction >= {CRYSTALLISING:g}")
    ax.axhspan(11, 15, color="0.92", label="paper: k in 11..15")
    ax.axhline(13, color="k", lw=0.6)
    ax.set_xlabel("phi")
    ax.set_ylabel("k")
    ax.legend(fontsize=7)
    fig.suptitle("Fig. 4: k vs phi")
    fig.tight_layout()
    save_figure(fig, out / "fig4_k_phi.png")

    # (5) sigma_V vs phi with (Vs/phi - Vmin)/sqrt(13)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    sig = np.array([_num(r["summary"]["sigma_V_over_Vs"]) for r in rows])
    for fam, col in colours.items():
        sel = np.array([r["family"] == fam for r in rows])
        if sel.any():
            ax.plot(phis[sel], sig[sel], "o", color=col, label=fam)
    pg = np.linspace(0.54, 0.70, 100)
    ax.plot(pg, (1 / pg - 1 / kg.VARPHI_MAX) / np.sqrt(13), "k-",
            label="(Vs/phi - Vmin)/sqrt(13), in Vs")
    ax.set_xlabel("phi")
    ax.set_ylabel("sigma_V / Vs")
    ax.legend(fontsize=8)
    fig.suptitle("Fig. 5: sigma_V vs phi")
    fig.tight_layout()
    save_figure(fig, out / "fig5_sigma_phi.png")


def verdicts(rows: list[dict]) -> list[str]:
    phis = np.array([_num(r["summary"]["phi"]) for r in rows])
    ks = np.array([_num(r["summary"]["k"]) for r in rows])
    ksd = np.array([_num(r["summary"]["ks_statistic"]) for r in rows])
    fin = np.isfinite(ks)
    amorphous = fin & (phis <= 0.64)
    out = []
    inside = np.mean((ks[amorphous] >= 11) & (ks[amorphous] <= 15)) if amorphous.any() else np.nan
    verdict = 'YES' if inside == 1 else 'PARTLY' if inside > 0 else 'NO'
    out.append(f"k in 11..15 (phi <= 0.64): {verdict}"
               f" -- {np.sum((ks[amorphous] >= 11) & (ks[amorphous] <= 15))} of "
               f"{amorphous.sum()} samples; "
               f"k range {np.nanmin(ks[fin]):.2f}..{np.nanmax(ks[fin]):.2f}")
    med = float(np.median(ks[amorphous])) if amorphous.any() else np.nan
    out.append(f"k ~ 13: median k = {med:.2f} ({'YES' if abs(med - 13) <= 1.5 else 'NO'}, "
               f"|median - 13| {'<=' if abs(med - 13) <= 1.5 else '>'} 1.5)")
    ls = np.array([r["family"] == "LS" for r in rows]) & fin
    xs = np.array([_num(r.get("crystal_fraction")) for r in rows])
    dense = ls & (phis > CRYSTAL_PHI)
    rest = ls & (phis <= 0.64)
    if dense.any() and rest.any():
        drop = ks[dense].min() < ks[rest].min() - 1
        out.append(f"k drops above phi 0.64 (LS): {'YES' if drop else 'NO'} -- min k above "
                   f"{CRYSTAL_PHI}: {ks[dense].min():.2f} vs at or below 0.64: "
                   f"{ks[rest].min():.2f}; crystal-like fraction above {CRYSTAL_PHI}: "
                   f"{np.nanmin(xs[dense]):.3f}..{np.nanmax(xs[dense]):.3f}, at or below "
                   f"0.64: {np.nanmin(xs[rest]):.3f}..{np.nanmax(xs[rest]):.3f}")
    else:
        out.append(f"k drops above phi 0.64 (LS): NOT TESTED -- no LS sample above "
                   f"{CRYSTAL_PHI}, where LS packings crystallise (LS phi "
                   f"{np.nanmin(phis[ls]) if ls.any() else np.nan:.3f}.."
                   f"{np.nanmax(phis[ls]) if ls.any() else np.nan:.3f}; --full grows down to "
                   f"G = 2e-5)")
    n = np.array([r["summary"]["n_used"] for r in rows], dtype=float)
    ratio = ksd / (1.36 / np.sqrt(n))
    # the law is claimed for the amorphous packings; the crystallising ones (LS above
    # CRYSTAL_PHI) are where the paper says it fails, so they are reported beside it
    amo = fin & (phis <= 0.64)
    sel = amo if amo.any() else fin
    small = np.nanmax(ratio[sel])
    line = (f"KS distance small (phi <= 0.64): max KS = {np.nanmax(ksd[sel]):.4f}, at most "
            f"{small:.2f}x the 5 % critical value 1.36/sqrt(N) "
            f"({'YES' if small <= 1.5 else 'NO'})")
    if dense.any():
        line += (f"; LS above {CRYSTAL_PHI}: max KS {np.nanmax(ksd[dense]):.4f}, "
                 f"{np.nanmax(ratio[dense]):.2f}x")
    out.append(line)
    return out


def table(rows: list[dict], out: Path, done: list[dict] | None = None) -> dict:
    """Write OUT/table.{csv,md,json} of every row, and the verdicts of ``done`` (the rows
    that gave a result; default all); a failed row's reason is listed under them."""
    cols = {k: [] for k in ("family", "params", "n_used", "phi", "k", "k_ci95_lo",
                            "k_ci95_hi", "sigma_V_over_Vs", "ks_statistic", "k_truth_chain",
                            "crystal_fraction", "packing", "regenerate")}
    for r in rows:
        s = r["summary"]
        ci = s.get("k_ci95") or (None, None)
        cols["family"].append(r["family"])
        cols["params"].append(r["params"].replace(",", ";"))
        cols["n_used"].append(s["n_used"])
        cols["phi"].append(_num(s["phi"]))
        cols["k"].append(_num(s["k"]))
        cols["k_ci95_lo"].append(_num(ci[0]))
        cols["k_ci95_hi"].append(_num(ci[1]))
        cols["sigma_V_over_Vs"].append(_num(s["sigma_V_over_Vs"]))
        cols["ks_statistic"].append(_num(s["ks_statistic"]))
        cols["k_truth_chain"].append(_num(r.get("truth_k")))
        cols["crystal_fraction"].append(_num(r.get("crystal_fraction")))
        cols["packing"].append(str(r["packing"]))
        cols["regenerate"].append(r["command"].replace(",", ";"))
    write_tables(out, "table", cols)
    lines = (out / "table.md").read_text().splitlines()
    lines += ["", "## Verdicts", ""] + [f"- {v}" for v in verdicts(rows if done is None else done)]
    fails = _failures(rows)
    if fails:
        lines += ["", "## Failed samples", ""] + [f"- {f}" for f in fails]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    return cols


#: The figures of a run, in report order.
FIGURES = ("fig1_pV.png", "fig2_collapse.png", "fig3_single.png", "fig4_k_phi.png",
           "fig5_sigma_phi.png")


def run(cfg: Config, out: Path, cache: Path, families=("ls", "dem", "xct"),
        command: str | None = None) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    total = (len(cfg.growth_rates) * ("ls" in families)
             + len(cfg.frictions) * len(cfg.gravities) * ("dem" in families and cfg.n_dem > 0)
             + len(cfg.xct) * ("xct" in families) + 1)
    bar = tqdm(total=total, desc=f"reproduce ({cfg.name})")
    t0 = time.perf_counter()
    rows = []
    if "ls" in families:
        rows += ls_samples(cfg, cache, bar)
    if "dem" in families and cfg.n_dem > 0:
        rows += dem_samples(cfg, cache, bar)
    if "xct" in families:
        rows += xct_samples(cfg, cache, bar)
    bar.set_postfix_str("figures and table")
    done = [r for r in rows if not r.get("failed")]
    failed = _failures(rows)
    figures(done, out)
    cols = table(rows, out, done)
    bar.update()
    bar.close()
    seconds = time.perf_counter() - t0
    write_json(out / "run.json", {"config": cfg.__dict__, "seconds": seconds,
                                  "families": list(families), "command": command})
    from xct2kg.html_report import write_run_report

    write_run_report(out / "report.html", title=f"Reproducing the paper ({cfg.name})",
                     columns=cols, verdicts=verdicts(done) + failed, command=command,
                     notes={"preset": cfg.name, "seconds": round(seconds, 1),
                            "families": ", ".join(families), "samples": len(rows)},
                     figures=[out / f for f in FIGURES])
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="N = 2000 (default)")
    size.add_argument("--full", action="store_true", help="paper size: N = 10000, 9614 DEM")
    size.add_argument("--tiny", action="store_true", help="a handful of small samples (tests)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, help="cache directory (default OUT/cache)")
    ap.add_argument("--families", default="ls,dem,xct", help="subset of ls,dem,xct")
    args = ap.parse_args(argv)
    cfg = PRESETS["full" if args.full else "tiny" if args.tiny else "quick"]
    fams = tuple(f.strip() for f in args.families.split(",") if f.strip())
    command = shlex.join(["python", "pipelines/reproduce_paper.py",
                          *(sys.argv[1:] if argv is None else argv)])
    rows = run(cfg, args.out, args.cache or args.out / "cache", fams, command=command)
    print((args.out / "table.md").read_text())
    print(f"{len(rows)} samples; figures fig1..fig5 and report.html in {args.out}")
    failed = [r for r in rows if r.get("failed")]
    if failed:
        print(f"reproduce_paper: {len(failed)} sample(s) failed (listed in {args.out}/table.md)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
