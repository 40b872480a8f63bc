"""Shared helpers of the pipeline scripts: cached LS packings, tables, figures.

Packings are cached as xct2kg packing tables under ``CACHE/ls/``, keyed by every argument
that changes them, so a re-run only generates what is missing.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python pipelines/x.py` from anywhere
    sys.path.insert(0, str(REPO))

from xct2kg.io import atomic_path, write_table  # noqa: E402
from xct2kg.packing import Packing, read_packing, write_packing  # noqa: E402


def ls_packing(cache: Path, n: int, growth_rate: float, seed: int,
               polydispersity: float = 0.0) -> Packing:
    """A jammed LS packing (pressure 1e12), generated once and cached.

    Lengths in units of the true (mean) diameter, periodic box.
    """
    from synthetic.ls import lubachevsky_stillinger

    path = Path(cache) / "ls" / f"ls_n{n}_g{growth_rate:g}_cv{polydispersity:g}_s{seed}.csv"
    if path.exists():
        return read_packing(path)
    res = lubachevsky_stillinger(n, growth_rate, seed, polydispersity=polydispersity,
                                 pressure=1e12, progress=False)
    write_packing(res.packing, path)
    return res.packing


def as_periodic(detected, truth):
    """Detected grains of a rendered periodic box as a periodic packing.

    The renderer tiles a whole periodic box exactly (voxel ``i`` covers ``[i-0.5, i+0.5)``, so
    the box spans ``[-0.5, n-0.5)``) and draws the images of beads cut by the faces; the
    detector keeps the grains whose centre is inside, one per bead. Both files use the same
    voxel coordinates, so wrapping into the truth's periodic box ``[0, n)`` tessellates both
    chains alike, with every bead. Non-periodic truth: returned unchanged.
    """
    from xct2kg.packing import PeriodicBox

    if not isinstance(truth.domain, PeriodicBox):
        return detected
    L = np.asarray(truth.domain.lengths)
    pos = np.mod(np.asarray(detected.positions), L)
    return detected.replace(positions=pos, domain=PeriodicBox(L))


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
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
