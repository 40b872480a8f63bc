"""Summary tables and figures of a packing's cell volumes.

:func:`summarize` turns a :class:`~xct2kg.voronoi.CellVolumes` into the ``summary.json``
record of DESIGN.md section 5 (volumes reported in units of the bead volume ``Vs``, lengths in
the packing's units); :func:`plot_volume_pdf` and :func:`plot_collapse` draw the paper's
volume histogram and collapse plots. Matplotlib is imported lazily with the ``Agg`` backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from . import kgamma as kg
from .stack import read_block
from .io import atomic_path
from .packing import Packing
from .voronoi import CellVolumes

__all__ = ["free_volume_reference", "summarize", "uncertainty_budget", "plot_volume_pdf",
           "plot_collapse", "plot_slices", "plot_boundary_profiles", "plot_margin_scan",
           "Stats", "compute_stats", "write_stats_files", "write_stats", "write_vtu"]


def free_volume_reference(packing: Packing, cells: CellVolumes):
    """Per-cell ``Vmin`` and ``Vs`` (packing units cubed) for the statistics.

    Plain Voronoi uses one diameter for every bead (``cells.diameter``); a Laguerre
    tessellation uses each bead's own diameter ``2 r_i`` (per-bead free volume
    ``V_i - 0.694 d_i^3``).

    Returns
    -------
    vmin, vs : (N,) float64
    """
    if cells.tessellation == "laguerre":
        d3 = (2.0 * packing.radii) ** 3
    else:
        d3 = np.full(packing.n, cells.diameter**3)
    return kg.VMIN_D3 * d3, kg.VS_D3 * d3


def summarize(packing: Packing, cells: CellVolumes, *, diameter_source: str,
              n_boot: int = 1000, seed: int = 0,
              diameter_rel_uncertainty: float | None = None,
              distance_d: np.ndarray | None = None) -> dict:
    """The ``summary.json`` record of the used cells.

    Parameters
    ----------
    packing : Packing
    cells : CellVolumes
        From :func:`xct2kg.voronoi.cell_volumes` on ``packing``.
    diameter_source : str
        Where ``cells.diameter`` came from (``"argument"``, ``"sidecar"``,
        ``"min_pair_distance"``), recorded so the user sees it.
    n_boot, seed : int
        Bootstrap resamples and their seed for ``k_ci95``.
    diameter_rel_uncertainty : float, optional
        Relative standard uncertainty of the diameter (e.g. from ``--diameter auto``), for
        the uncertainty budget; default ``packing.metadata["diameter_rel_uncertainty"]``.
    distance_d : (N,) array, optional
        Distance of each bead to the sample boundary in bead diameters, as the selection
        measured it (:func:`xct2kg.sample.select_sample`: wall, floor, free surface); default
        the domain's own boundary distance.

    Returns
    -------
    dict
        ``n_cells, n_used, diameter, units, phi, mean_V_over_Vs, sigma_V_over_Vs, k, k_mle,
        k_ci95, ks_statistic, dk_dlnd, tessellation`` and more (see the README).
        Volumes are in units of ``Vs``; ``k`` is ``inf`` for a lattice.
    """
    used = cells.used
    vmin_all, vs_all = free_volume_reference(packing, cells)
    out = {
        "n_cells": int(packing.n),
        "n_used": int(used.sum()),
        "counts": cells.counts(),
        "diameter": cells.diameter,
        "diameter_source": diameter_source,
        "units": packing.units,
        "tessellation": cells.tessellation,
        "margin_d": cells.margin,
        "vmin_d3": kg.VMIN_D3,
        "version": __version__,
    }
    if used.sum() < 2:
        out.update({"phi": None, "k": None, "note": "fewer than two usable cells"})
        return out
    v = cells.volume[used]
    vmin = vmin_all[used]
    vs = vs_all[used]
    vs_ref = vs.mean()
    k = kg.k_moment(v, vmin)
    free = v - vmin
    k_free, vmin_free = kg.k_mle_free_vmin(v / vs_ref) if np.ptp(vmin) == 0 else (None, None)
    ks_stat, ks_p = kg.ks_statistic(v, k, vmin)
    ci = kg.bootstrap_k(v, vmin, n_boot=n_boot, seed=seed) if np.isfinite(k) else (k, k)
    dk = kg.dk_dlnd(k, v.mean(), vmin.mean())
    out.update({
        "phi": float(vs.sum() / v.sum()),
        "phi_bead_volumes": (float(np.sum(4.0 / 3.0 * np.pi * packing.radii[used] ** 3)
                                   / v.sum()) if np.all(packing.radii[used] > 0) else None),
        "mean_V_over_Vs": float(v.mean() / vs_ref),
        "sigma_V_over_Vs": float(v.std() / vs_ref),
        "k": k,
        "k_mle": kg.k_mle(v, vmin),
        "k_ci95": list(ci),
        "bootstrap": {"n": int(n_boot), "seed": int(seed), "confidence": 0.95},
        "k_mle_free_vmin": k_free,
        "vmin_free_over_vs": vmin_free,
        "ks_statistic": ks_stat,
        "ks_pvalue_nominal": ks_p,
        "dk_dlnd": dk,
        "k_change_per_1pct_diameter": dk * 0.01 if np.isfinite(dk) else None,
        "min_free_volume_over_vs": float(free.min() / vs_ref),
    })
    if diameter_rel_uncertainty is None:
        diameter_rel_uncertainty = packing.metadata.get("diameter_rel_uncertainty")
    out["uncertainty"] = uncertainty_budget(packing, cells, k, ci, dk,
                                            diameter_rel_uncertainty, distance_d=distance_d)
    if out["uncertainty"]["centre_error"] is not None:
        out["k_corrected_for_centre_error"] = out["uncertainty"]["centre_error"]["k_corrected"]
    return out


def uncertainty_budget(packing: Packing, cells: CellVolumes, k: float, ci, dk: float,
                       diameter_rel_uncertainty: float | None,
                       distance_d: np.ndarray | None = None) -> dict:
    """Uncertainty budget of the moment estimate ``k``.

    Terms (each an absolute uncertainty of ``k``; ``None`` where it does not apply):

    - ``statistical``: half-width of the 95 % bootstrap interval;
    - ``centre_error``: from a per-bead ``centre_error`` column (per-coordinate standard
      error of the centre, packing units, as the detector writes it): its RMS ``eps`` in
      ``d`` gives the centre-noise corrected ``k`` (:func:`kgamma.k_corrected_for_centre_noise`
      with ``c`` from :func:`kgamma.centre_noise_coefficient` at the sample's phi);
      the contribution is ``|k_corrected - k|``;
    - ``diameter``: ``|dk/dlnd| * diameter_rel_uncertainty``;
    - ``margin`` (bounded samples): the largest change of ``k`` when the boundary margin
      moves by +-1 d (volumes unchanged, only the selection; distances ``distance_d`` in d,
      default the domain's boundary distance);
    - ``combined``: the quadrature sum of the terms present (a budget of independent terms;
      the centre-error term is a bias, included as its own size).
    """
    budget = {"statistical": None, "centre_error": None, "diameter": None, "margin": None}
    if np.isfinite(k):
        budget["statistical"] = 0.5 * (ci[1] - ci[0])
    used = cells.used
    vmin_all, _ = free_volume_reference(packing, cells)
    d = cells.diameter
    if "centre_error" in packing.extras and np.isfinite(k):
        err = np.asarray(packing.extras["centre_error"], dtype=np.float64)[used]
        eps = float(np.sqrt(np.mean(err**2)) / d)
        var_d6 = float(np.var(cells.volume[used] - vmin_all[used]) / d**6)
        phi = float(np.sum(kg.VS_D3 * (vmin_all[used] / kg.VMIN_D3))
                    / np.sum(cells.volume[used]))
        c = kg.centre_noise_coefficient(phi)
        k0 = kg.k_corrected_for_centre_noise(k, var_d6, eps, c=c)
        budget["centre_error"] = {"eps_d": eps, "c": c, "k_corrected": k0,
                                  "contribution": abs(k0 - k) if np.isfinite(k0) else None}
    if np.isfinite(dk):
        budget["diameter"] = {
            "rel_uncertainty": diameter_rel_uncertainty,
            "k_change_per_1pct": abs(dk) * 0.01,
            "contribution": (abs(dk) * float(diameter_rel_uncertainty)
                             if diameter_rel_uncertainty is not None else None)}
    if not packing.periodic and np.isfinite(k):
        dist = (packing.domain.distance_to_boundary(packing.positions) / d
                if distance_d is None else np.asarray(distance_d))
        other = (cells.reason != "") & (cells.reason != "near_boundary")
        ms, ks = [], []
        for m in (cells.margin - 1.0, cells.margin, cells.margin + 1.0):
            if m < 0:
                continue
            sel = ~other & (dist >= m - 1e-9)
            if sel.sum() >= 2:
                ms.append(m)
                ks.append(kg.k_moment(cells.volume[sel], vmin_all[sel]))
        if len(ks) > 1:
            budget["margin"] = {"margins_d": ms, "k": ks,
                                "contribution": float(np.max(np.abs(np.subtract(ks, k))))}
    terms = [budget["statistical"]]
    for key in ("centre_error", "diameter", "margin"):
        if budget[key] is not None:
            terms.append(budget[key].get("contribution"))
    terms = [t for t in terms if t is not None and np.isfinite(t)]
    budget["combined"] = float(np.sqrt(np.sum(np.square(terms)))) if terms else None
    return budget


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _bins(values, n):
    lo, hi = float(np.min(values)), float(np.max(values))
    if hi - lo <= 1e-12 * max(abs(hi), 1.0):
        lo, hi = lo - 0.01 * abs(lo) - 1e-3, hi + 0.01 * abs(hi) + 1e-3
    return np.linspace(lo, hi, n + 1)


def _save(fig, path):
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)


def plot_volume_pdf(v_over_vs, k, phi, path, *, title: str = "") -> None:
    """Volume histogram ``p(V/Vs)`` with its kGamma curve, linear and semi-log panels.

    Parameters
    ----------
    v_over_vs : (N,) array
        Used cell volumes in units of the bead volume.
    k, phi : float
        Sample shape parameter and packing fraction (the curve has ``<V>/Vs = 1/phi``,
        ``Vmin/Vs = 1/0.7547``; no fit).
    path : path-like
        Output PNG (written atomically).
    """
    plt = _plt()
    v = np.asarray(v_over_vs, dtype=np.float64)
    nbins = int(np.clip(np.sqrt(v.size), 10, 80))
    bins = _bins(v, nbins)
    hist, edges = np.histogram(v, bins=bins, density=True)
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    grid = np.linspace(1.0 / kg.VARPHI_MAX, edges[-1] * 1.05, 400)
    for ax, log in zip(axes, (False, True)):
        ax.plot(centres, hist, "o", ms=4, label=f"cells (N={v.size})")
        if np.isfinite(k):
            ax.plot(grid, kg.pdf_v(grid, k, 1.0 / phi, 1.0 / kg.VARPHI_MAX), "-",
                    label=f"kGamma, k={k:.2f} (no fit)")
        else:
            ax.axvline(v.mean(), color="C1", label="all cells equal (k = inf)")
        ax.set_xlabel("V / Vs")
        ax.set_ylabel("p(V/Vs)")
        if log:
            ax.set_yscale("log")
            pos = hist[hist > 0]
            if pos.size:
                ax.set_ylim(pos.min() / 3, pos.max() * 3)
        ax.legend(fontsize=8)
    fig.suptitle(title or f"Voronoi volume distribution, phi = {phi:.4f}")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_collapse(x, k, path, *, title: str = "") -> None:
    """Collapse plot: ``p(x)`` with ``x = (V - Vmin)/(<V> - Vmin)`` against kGamma curves.

    Reference curves: k = 13 (solid) with k = 9 and 18 (dashed), as in the paper, plus the
    sample's own ``k``. Linear and semi-log panels.
    """
    plt = _plt()
    x = np.asarray(x, dtype=np.float64)
    nbins = int(np.clip(np.sqrt(x.size), 10, 80))
    hist, edges = np.histogram(x, bins=_bins(x, nbins), density=True)
    centres = 0.5 * (edges[1:] + edges[:-1])
    grid = np.linspace(1e-3, max(3.0, edges[-1] * 1.05), 400)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, log in zip(axes, (False, True)):
        ax.plot(centres, hist, "o", ms=4, label=f"cells (N={x.size})")
        ax.plot(grid, kg.pdf_x(grid, 13.0), "k-", lw=1.2, label="k = 13")
        for kk, style in ((9.0, "--"), (18.0, "-.")):
            ax.plot(grid, kg.pdf_x(grid, kk), "k" + style, lw=0.8, label=f"k = {kk:g}")
        if np.isfinite(k):
            ax.plot(grid, kg.pdf_x(grid, k), "r-", lw=1, label=f"sample k = {k:.2f}")
        ax.set_xlabel("x = (V - Vmin) / (<V> - Vmin)")
        ax.set_ylabel("p(x)")
        if log:
            ax.set_yscale("log")
            ax.set_ylim(1e-4, 5)
        ax.legend(fontsize=8)
    fig.suptitle(title or "Collapse on the kGamma law")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


@dataclass(frozen=True)
class Stats:
    """The statistics of one packing: what :func:`compute_stats` returns.

    Attributes
    ----------
    cells : CellVolumes
        One cell per bead of the packing, ``used``/``reason`` after the sample selection.
    summary : dict
        The ``summary.json`` record (see :func:`summarize`).
    selection : dict
        The sample selection of :func:`xct2kg.sample.select_sample` (profiles, margin scan,
        free surface) behind ``summary["sample_selection"]``; used for the figures.
    """

    cells: CellVolumes
    summary: dict
    selection: dict


def compute_stats(packing: Packing, *, diameter: float | None = None, laguerre: bool = False,
                  margin: float | None = None, n_boot: int = 1000, seed: int = 0,
                  progress: bool = False) -> Stats:
    """Tessellate, select the sample and summarise a packing (no files written).

    Parameters
    ----------
    packing : Packing
    diameter : float, optional
        Bead diameter in packing units; overrides the data. Default chosen by
        :func:`xct2kg.diameter.choose_diameter` (sidecar, radius column, or the minimum pair
        distance of a monodisperse table when it agrees with the contact peak of g(r)); the
        summary names the source and lists the warnings.
    laguerre : bool
        See :func:`xct2kg.voronoi.cell_volumes`.
    margin : float, optional
        Bounded samples: boundary margin in bead diameters. Default chosen from the data by
        :func:`xct2kg.sample.select_sample` (the smallest margin beyond which k(margin) and
        the local-phi profiles are flat within noise); the summary says which and why.
    n_boot, seed : int
        Bootstrap resamples for ``k_ci95`` and their seed.
    progress : bool
        Show a tqdm bar over the stages on stderr.

    Returns
    -------
    Stats
        ``cells``, ``summary`` (``warnings``: list of str) and ``selection``.
    """
    from tqdm.auto import tqdm

    from .diameter import choose_diameter
    from .errors import InputError
    from .sample import select_sample
    from .voronoi import cell_volumes

    if margin is not None and not (np.isfinite(margin) and margin >= 0):
        raise InputError(f"--margin must be >= 0 bead diameters, got {margin}")
    packing.check()  # bead count, positions, duplicates: before the diameter needs them
    bar = tqdm(total=3, desc="stats", disable=not progress, leave=False)
    bar.set_postfix_str("diameter")
    dchoice = choose_diameter(packing, diameter)
    d = dchoice["diameter"]
    bar.set_postfix_str("tessellating")
    cells = cell_volumes(packing, laguerre=laguerre, margin=0.0, diameter=d)
    bar.update()
    bar.set_postfix_str("sample selection")
    vmin, vs = free_volume_reference(packing, cells)
    sel = select_sample(packing, cells, vmin, vs, margin=margin,
                        n_boot=min(n_boot, 200), seed=seed)
    cells = sel["cells"]
    bar.update()
    bar.set_postfix_str("statistics")
    summary = summarize(packing, cells, diameter_source=dchoice["source"], n_boot=n_boot,
                        seed=seed, distance_d=sel["dist_min"])
    summary["input"] = packing.metadata.get("source")
    if packing.voxel_size is not None:
        summary["voxel_size"] = list(packing.voxel_size)
    summary["radius_cv"] = dchoice["radius_cv"]
    summary["diameter_candidates"] = dchoice["candidates"]
    warnings = list(dchoice["warnings"])
    summary["sample_selection"] = _selection_record(packing, sel, d)
    if not sel["choice"].get("converged", True) and margin is None:
        warnings.append("the margin scan did not converge: " + sel["choice"]["reason"])
    for key in ("domain_inferred", "units_inferred"):
        if packing.metadata.get(key):
            summary[key] = True
    if packing.metadata.get("domain_inferred"):
        warnings.append(f"no domain given: a {packing.domain.kind} inferred from the bead "
                        "centres is used (pass --domain box|cylinder|periodic:L)")
    summary["warnings"] = warnings
    bar.update()
    bar.close()
    return Stats(cells=cells, summary=summary, selection=sel)


def write_stats_files(packing: Packing, stats: Stats, out_dir, *, vtu=None) -> None:
    """Write ``cells.csv``, ``summary.json`` and the figures of :func:`compute_stats`.

    Figures: ``volume_pdf.png``, ``collapse.png`` and, for bounded samples,
    ``sample_profiles.png`` (local phi vs distance to each boundary) and ``margin_scan.png``
    (k(margin) with its interval). ``out_dir`` is written atomically (nothing appears there on
    an error); ``vtu``, if given, is a VTU point cloud of the beads (meshio) with point data
    ``radius``, ``volume``, ``local_phi``, ``used``.
    """
    from .io import atomic_dir, write_json, write_table

    cells, summary, sel = stats.cells, stats.summary, stats.selection
    d = summary["diameter"]
    vmin, vs = free_volume_reference(packing, cells)
    with np.errstate(divide="ignore"):
        local_phi = np.where(cells.volume > 0, vs / cells.volume, 0.0)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        write_table(tmp / "cells.csv", {
            "index": np.arange(packing.n), "x": packing.positions[:, 0],
            "y": packing.positions[:, 1], "z": packing.positions[:, 2],
            "radius": packing.radii, "volume": cells.volume,
            "volume_over_vs": cells.volume / vs, "local_phi": local_phi,
            "used": cells.used.astype(np.int64), "reason": cells.reason})
        write_json(tmp / "summary.json", summary)
        if summary["n_used"] >= 2:
            used = cells.used
            v_over_vs = cells.volume[used] / vs[used].mean()
            plot_volume_pdf(v_over_vs, summary["k"], summary["phi"], tmp / "volume_pdf.png")
            free = cells.volume[used] - vmin[used]
            plot_collapse(free / free.mean(), summary["k"], tmp / "collapse.png")
        if sel["scan"] is not None and sel["scan"]["margins"].size:
            plot_boundary_profiles(sel["profiles"], sel["choice"]["margin_d"],
                                   tmp / "sample_profiles.png", surface=sel["surface"],
                                   diameter=d)
            plot_margin_scan(sel["scan"], sel["choice"], tmp / "margin_scan.png")
        if vtu is not None:
            write_vtu(packing, cells, local_phi, vtu)


def write_stats(packing: Packing, out_dir, *, diameter: float | None = None,
                laguerre: bool = False, margin: float | None = None, vtu=None,
                n_boot: int = 1000, seed: int = 0, progress: bool = True) -> dict:
    """Tessellate, summarise and write the files: :func:`compute_stats` then
    :func:`write_stats_files` (parameters as there).

    Returns
    -------
    dict
        The summary written to ``summary.json`` (``warnings``: list of str).
    """
    stats = compute_stats(packing, diameter=diameter, laguerre=laguerre, margin=margin,
                          n_boot=n_boot, seed=seed, progress=progress)
    write_stats_files(packing, stats, out_dir, vtu=vtu)
    return stats.summary


def plot_slices(volume, det, path, offset=(0, 0, 0), n=3) -> None:
    """Draw ``n`` z slices of ``volume`` with the detected grains' sections as circles.

    Parameters
    ----------
    volume : (nz, ny, nx) array
        The detected (sub-)volume.
    det : :class:`~xct2kg.detect.Detection`
        Centres z, y, x in voxels of ``volume``.
    path : path-like
        Output PNG.
    offset : (z, y, x)
        Added to the slice index in the titles (a crop's origin).
    n : int
        Number of slices, evenly spaced in z.
    """
    from matplotlib.patches import Circle

    from .detect import FLAG_CUT, FLAG_POOR_FIT

    plt = _plt()
    nz = volume.shape[0]
    zs = [int(round(nz * (i + 1) / (n + 1))) for i in range(n)]
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), squeeze=False)
    for ax, z in zip(axes[0], zs):
        sl = read_block(volume, z, np.float32)
        ax.imshow(sl, cmap="gray", origin="lower", interpolation="nearest")
        dz = det.centres[:, 0] - z
        hit = np.abs(dz) < det.radii
        for (cz, cy, cx), r, f, ddz in zip(det.centres[hit], det.radii[hit], det.flag[hit],
                                         dz[hit]):
            rho = np.sqrt(max(r * r - ddz * ddz, 0.0))
            colour = "red" if f & FLAG_POOR_FIT else ("orange" if f & FLAG_CUT else "lime")
            ax.add_patch(Circle((cx, cy), rho, fill=False, lw=0.8, color=colour))
            if abs(ddz) < 0.5:
                ax.plot(cx, cy, "+", color=colour, ms=4, mew=0.8)
        ax.set_title(f"z = {z + int(offset[0])}")
        ax.set_xlim(-0.5, sl.shape[1] - 0.5)
        ax.set_ylim(-0.5, sl.shape[0] - 0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{int(det.inside.sum())} grains, d = {det.diameter:.3f} voxels "
                 "(green: whole, orange: cut by a face, red: poor fit)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _selection_record(packing: Packing, sel: dict, d: float) -> dict:
    """The ``sample_selection`` entry of ``summary.json`` (JSON-ready)."""
    ch = sel["choice"]
    rec = {"margin_d": ch["margin_d"], "reason": ch["reason"],
           "converged": ch.get("converged"), "k_flat_from_d": ch.get("k_flat_from_d"),
           "phi_flat_from_d": ch.get("phi_flat_from_d"),
           "clipped_cells_to_d": ch.get("clipped_cells_to_d"),
           "auto_margin_d": ch.get("auto_margin_d", ch["margin_d"])}
    surf = sel["surface"]
    if surf is not None:
        rec["free_surface"] = {"z": surf["z"], "bulk_phi": surf["bulk_phi"],
                               "highest_bead_top": surf["highest_bead_top"],
                               "below_highest_bead_top_d":
                                   (surf["highest_bead_top"] - surf["z"]) / d}
    scan = sel["scan"]
    if scan is not None:
        rec["scan"] = {"margins_d": scan["margins"].tolist(), "k": scan["k"].tolist(),
                       "k_lo": scan["k_lo"].tolist(), "k_hi": scan["k_hi"].tolist(),
                       "n": scan["n"].tolist()}
    return rec


def write_vtu(packing: Packing, cells: CellVolumes, local_phi, path) -> None:
    """Write the beads as a VTU point cloud (explicit vertex cells), atomically.

    Point data: ``radius`` and ``volume`` (packing units), ``local_phi``, ``used`` (0/1).
    Opens in ParaView (Glyph filter with ``radius`` for spheres).
    """
    import meshio

    mesh = meshio.Mesh(
        points=np.asarray(packing.positions, dtype=np.float64),
        cells=[("vertex", np.arange(packing.n, dtype=np.int64)[:, None])],
        point_data={"radius": np.asarray(packing.radii), "volume": np.asarray(cells.volume),
                    "local_phi": np.asarray(local_phi, dtype=np.float64),
                    "used": cells.used.astype(np.int32)},
    )
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu")


# ------------------------------------------------------------------ sample-selection figures

_BOUNDARY_LABELS = {"side": "side wall", "floor": "floor", "top": "top / free surface"}


def plot_boundary_profiles(profiles: dict, margin: float, path, *, surface: dict | None = None,
                           diameter: float | None = None, title: str = "") -> None:
    """Local packing fraction against distance to each boundary, with the chosen margin.

    Parameters
    ----------
    profiles : dict
        From :func:`xct2kg.sample.phi_profiles` (per boundary group: ``edges`` in d,
        ``phi``, ``se``).
    margin : float
        The margin used (d), drawn as a vertical line.
    path : path-like
        Output PNG (written atomically).
    surface : dict, optional
        From :func:`xct2kg.sample.free_surface_height`: adds a panel with the slab solid
        fraction against height and the free surface found.
    diameter : float, optional
        Bead diameter in packing units (for the height axis of the surface panel, in d).
    """
    plt = _plt()
    groups = list(profiles)
    ncol = len(groups) + (1 if surface is not None else 0)
    fig, axes = plt.subplots(1, max(ncol, 1), figsize=(4.2 * max(ncol, 1), 3.6), squeeze=False)
    axes = axes[0]
    for ax, b in zip(axes, groups):
        pr = profiles[b]
        c = 0.5 * (pr["edges"][1:] + pr["edges"][:-1])
        ok = np.isfinite(pr["phi"])
        ax.errorbar(c[ok], pr["phi"][ok], yerr=pr["se"][ok], fmt="o-", ms=3, lw=1)
        ax.axvline(margin, color="C3", ls="--", label=f"margin {margin:g} d")
        ax.set_xlabel(f"distance to {_BOUNDARY_LABELS.get(b, b)} / d")
        ax.set_ylabel("local phi = sum Vs / sum V")
        ax.legend(fontsize=8)
    if surface is not None:
        ax = axes[len(groups)]
        scale = diameter or 1.0
        ax.plot(surface["phi"], surface["z_grid"] / scale, "-", lw=1)
        ax.axhline(surface["z"] / scale, color="C3", ls="--",
                   label=f"free surface z = {surface['z'] / scale:.2f} d")
        ax.axhline(surface["highest_bead_top"] / scale, color="0.5", ls=":",
                   label="highest bead top")
        ax.axvline(0.5 * surface["bulk_phi"], color="0.7", lw=0.8)
        ax.set_xlabel("solid fraction of horizontal slabs")
        ax.set_ylabel("z / d")
        ax.legend(fontsize=8)
    fig.suptitle(title or "Local packing fraction near the boundaries")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_margin_scan(scan: dict, choice: dict, path, *, title: str = "") -> None:
    """``k`` against the boundary margin with its 95 % bootstrap interval and the choice.

    Parameters
    ----------
    scan : dict
        From :func:`xct2kg.sample.margin_scan` (``margins`` in d, ``k``, ``k_lo``,
        ``k_hi``, ``n``).
    choice : dict
        From :func:`xct2kg.sample.choose_margin` (``margin_d``, ``reason``).
    path : path-like
        Output PNG (written atomically).
    """
    plt = _plt()
    m = np.asarray(scan["margins"])
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.fill_between(m, scan["k_lo"], scan["k_hi"], color="C0", alpha=0.25,
                    label="95 % bootstrap interval")
    ax.plot(m, scan["k"], "o-", ms=3, label="k(margin)")
    ax.axvline(choice["margin_d"], color="C3", ls="--",
               label=f"chosen margin {choice['margin_d']:g} d")
    ax2 = ax.twinx()
    ax2.plot(m, scan["n"], ":", color="0.5")
    ax2.set_ylabel("cells used", color="0.5")
    ax.set_xlabel("margin / d (distance to wall, floor and free surface)")
    ax.set_ylabel("k")
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or "k against the boundary margin", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
