"""Shared helpers of the pipeline scripts: cached LS packings, tables, figures.

Packings are cached as xct2kg packing tables under ``CACHE/ls/``, keyed by every argument
that changes them, so a re-run only generates what is missing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xct2kg.io import atomic_path, write_table
from xct2kg.packing import Packing, read_packing, write_packing


def ls_packing(cache: Path, n: int, growth_rate: float, seed: int,
               polydispersity: float = 0.0) -> Packing:
    """A jammed LS packing (pressure 1e12), generated once and cached.

    The run checkpoints to ``<entry>.ckpt.npz`` and resumes from it when restarted.

    Lengths in units of the true (mean) diameter, periodic box.
    """
    from synthetic.ls import lubachevsky_stillinger

    path = Path(cache) / "ls" / f"ls_n{n}_g{growth_rate:g}_cv{polydispersity:g}_s{seed}.csv"
    if path.exists():
        return read_packing(path)
    # a checkpoint beside the cache entry, so a long run (the slow growth rates of --full)
    # killed or stopped resumes where it was instead of starting again
    ckpt = path.with_suffix(".ckpt.npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    res = lubachevsky_stillinger(n, growth_rate, seed, polydispersity=polydispersity,
                                 pressure=1e12, progress=False, checkpoint=ckpt,
                                 resume=ckpt.exists())
    write_packing(res.packing, path)
    ckpt.unlink(missing_ok=True)
    return res.packing


def periodic_plan(packing: Packing, voxels_per_diameter: float, halo_d: float = 1.5):
    """Render plan of a periodic packing with a halo of its periodic images on every side.

    The volume covers ``[-halo_d, L + halo_d]`` (bead diameters) so that every bead of the
    box is seen at least ``halo_d`` diameters from a volume face, where detection is as
    accurate as in the bulk (grains cut by a face are fitted less well).
    """
    from synthetic.render import plan_render

    L = np.asarray(packing.domain.lengths)
    h = halo_d * float(packing.diameter)
    return plan_render(packing, voxels_per_diameter=voxels_per_diameter, crop=(-h + 0 * L, L + h))


def as_periodic(det, plan, packing: Packing) -> Packing:
    """Detected grains of a :func:`periodic_plan` render as the periodic packing.

    Centres are mapped back to packing units with the plan's affine map
    (``position = voxel * voxel_size + origin``); the detections centred within a quarter
    diameter of the box ``[0, L)`` are wrapped into it, and the copies of a bead on both
    sides of a face (closer than half a diameter after wrapping) are merged, keeping the
    higher ``score``. Radii and diameter come back in packing units too.
    """
    from xct2kg.detect import suppress_close
    from xct2kg.packing import PeriodicBox

    L = np.asarray(packing.domain.lengths)
    s = float(plan.voxel_size)
    pos = np.asarray(det.centres)[:, ::-1] * s + np.asarray(plan.origin_xyz)
    d = float(det.diameter) * s
    near = np.all((pos >= -0.25 * d) & (pos < L + 0.25 * d), axis=1)
    pos = np.mod(pos[near], L)
    pos = np.where(pos >= L, pos - L, pos)
    score = np.asarray(det.score, dtype=float)[near]
    keep = suppress_close(pos, 0.5 * d, order=np.argsort(-score, kind="stable"), box=L)
    return Packing(pos[keep], np.asarray(det.radii)[near][keep] * s, PeriodicBox(L),
                   units=packing.units, diameter=d,
                   extras={"score": score[keep], "flag": np.asarray(det.flag)[near][keep]},
                   metadata={"source": {"kind": "xct2kg.detect on a periodic render"},
                             "diameter_rel_uncertainty": det.diameter_std / det.diameter,
                             "merged_copies": int((~keep).sum()),
                             "radii": det.info.get("radii")})


def write_markdown(path: Path, columns: dict, floatfmt: str = "{:.4g}") -> None:
    """Write named columns as a Markdown table, atomically."""
    names = list(columns)
    rows = zip(*[columns[n] for n in names])

    def fmt(v):
        if isinstance(v, (float, np.floating)):
            return floatfmt.format(v)
        return str(v)

    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def write_tables(out: Path, stem: str, columns: dict) -> None:
    """``out/stem.csv`` and ``out/stem.md`` from the same columns."""
    write_table(out / f"{stem}.csv", columns)
    write_markdown(out / f"{stem}.md", columns)


def pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    """Write ``fig`` as a PNG atomically and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def pipeline_parser(doc: str, full_help: str):
    """The arguments every accuracy pipeline takes: ``--out``, ``--cache``, ``--full``."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--cache", type=Path, help="packing cache (default OUT/cache)")
    ap.add_argument("--full", action="store_true", help=full_help)
    return ap
