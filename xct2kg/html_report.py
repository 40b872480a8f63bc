"""One self-contained HTML page per result: ``DIR/report.html``.

The page needs no network: figures are embedded as base64 PNG ``data:`` URIs, the style is
inline, and there are no scripts. It is built with the standard library only
(:func:`html.escape` and string formatting).

- :func:`write_report` for an ``xct2kg stats`` / ``xct2kg analyse`` directory: the summary
  (k, its interval, phi, ...), the uncertainty budget, the detection quality block (from the
  ``centres.json`` sidecar's ``detection`` record, when the directory holds one), any extra
  blocks the caller passes (e.g. the demo's comparison with the truth), boundary profiles and
  k(margin) when the summary holds them, every figure of the directory, and the command.
- :func:`write_run_report` for a pipeline run: a table, the claims with their verdicts,
  figures and the command (``pipelines/reproduce_paper.py``).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .io import atomic_path

__all__ = ["command_line", "render_page", "write_report", "write_run_report"]

#: Figures of a stats/analyse directory, in page order (others follow alphabetically).
FIGURE_ORDER = ("slices.png", "volume_pdf.png", "collapse.png", "sample_profiles.png",
                "margin_scan.png")
FIGURE_CAPTIONS = {
    "slices.png": "Slices of the scan with the detected grains drawn (green: whole, orange: "
                  "cut by a face, red: poor fit).",
    "volume_pdf.png": "Voronoi volume distribution p(V/Vs) with the kGamma curve (no fit).",
    "collapse.png": "Collapse: p(x), x = (V - Vmin)/(<V> - Vmin), against kGamma curves.",
    "sample_profiles.png": "Bounded sample: local phi against the distance to each boundary.",
    "margin_scan.png": "Bounded sample: k against the boundary margin (the chosen margin "
                       "marked).",
}

_STYLE = """
body{font-family:sans-serif;max-width:1100px;margin:1em auto;padding:0 1em;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:left;vertical-align:top}
th{background:#f2f2f2}td.num{text-align:right;font-family:monospace}
.key{font-size:1.3em}.verdict-yes{color:#070}.verdict-no{color:#b00}.verdict-other{color:#a60}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.85em;color:#555}code,pre{background:#f6f6f6;padding:2px 4px}
pre{white-space:pre-wrap;word-break:break-all}
"""


def command_line(argv=None) -> str:
    """The shell-quoted command ``xct2kg ARGS`` (``argv`` default: ``sys.argv[1:]``)."""
    return shlex.join(["xct2kg", *(sys.argv[1:] if argv is None else argv)])


# ------------------------------------------------------------------ formatting helpers
def _esc(x) -> str:
    return html.escape(str(x), quote=True)


def _fmt(v) -> str:
    """A value as short text: floats to 4-5 significant digits, lists of numbers inline."""
    if v is None:
        return "&ndash;"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return _esc(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            return _esc(f)
        return _esc(f"{f:.5g}")
    if isinstance(v, (list, tuple, np.ndarray)) and all(
            isinstance(x, (int, float, np.number)) or x is None for x in v):
        if len(v) > 12:
            shown = ", ".join(_fmt(x) for x in list(v)[:12])
            return f"[{shown}, &hellip; ({len(v)} values)]"
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return _esc(v)


def _num_class(v) -> str:
    return ' class="num"' if isinstance(v, (int, float, np.number)) and not isinstance(
        v, bool) else ""


def kv_table(pairs) -> str:
    """Two-column table of ``(name, value)``; dict values become nested tables."""
    rows = []
    for k, v in pairs:
        if isinstance(v, dict):
            cell = kv_table(v.items()) if v else "&ndash;"
            rows.append(f"<tr><th>{_esc(k)}</th><td>{cell}</td></tr>")
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            cell = "".join(kv_table(x.items()) for x in v)
            rows.append(f"<tr><th>{_esc(k)}</th><td>{cell}</td></tr>")
        else:
            rows.append(f"<tr><th>{_esc(k)}</th><td{_num_class(v)}>{_fmt(v)}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


def columns_table(columns: dict, max_rows: int = 500) -> str:
    """Table of named, equal-length columns (the first ``max_rows`` rows)."""
    names = list(columns)
    n = min((len(columns[c]) for c in names), default=0)
    head = "".join(f"<th>{_esc(c)}</th>" for c in names)
    body = []
    for i in range(min(n, max_rows)):
        cells = "".join(f"<td{_num_class(columns[c][i])}>{_fmt(columns[c][i])}</td>"
                        for c in names)
        body.append(f"<tr>{cells}</tr>")
    more = f"<p>({n - max_rows} more rows not shown)</p>" if n > max_rows else ""
    return f"<table><tr>{head}</tr>{''.join(body)}</table>{more}"


def png_data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def figure_html(png, caption: str = "", alt: str = "figure") -> str:
    """A ``<figure>`` with the PNG (bytes or a path) embedded as a data URI."""
    data = Path(png).read_bytes() if isinstance(png, (str, Path)) else bytes(png)
    cap = f"<figcaption>{_esc(caption)}</figcaption>" if caption else ""
    return f'<figure><img src="{png_data_uri(data)}" alt="{_esc(alt)}">{cap}</figure>'


def render_page(title: str, sections, command: str | None = None) -> str:
    """The whole page: ``sections`` is a list of ``(heading, html_body)``."""
    parts = [f"<h1>{_esc(title)}</h1>"]
    for heading, body in sections:
        if body:
            parts.append(f"<h2>{_esc(heading)}</h2>\n{body}")
    if command:
        parts.append(f"<h2>Command</h2>\n<pre>{_esc(command)}</pre>")
    parts.append(f"<p><small>xct2kg {_esc(__version__)}</small></p>")
    body = "\n".join(parts)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{_esc(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n"
            f"{body}\n</body>\n</html>\n")


def _write(path: Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return path


# ------------------------------------------------------------------ profiles
def _as_columns(obj):
    """``{name: list}`` of equal-length numeric lists from a dict of lists or a list of
    dicts, or None."""
    if isinstance(obj, list) and obj and all(isinstance(r, dict) for r in obj):
        keys = [k for k in obj[0] if all(isinstance(r.get(k), (int, float)) for r in obj)]
        obj = {k: [r[k] for r in obj] for k in keys}
    if not isinstance(obj, dict):
        return None
    cols = {k: v for k, v in obj.items() if isinstance(v, list) and len(v) >= 2
            and all(isinstance(x, (int, float)) or x is None for x in v)}
    lengths = {len(v) for v in cols.values()}
    if len(cols) < 2 or len(lengths) != 1:
        return None
    return cols


def _line_plot(cols: dict, title: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    names = list(cols)
    x = np.array([np.nan if v is None else v for v in cols[names[0]]], float)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for name in names[1:]:
        y = np.array([np.nan if v is None else v for v in cols[name]], float)
        ax.plot(x, y, "o-", ms=4, label=name)
    ax.set_xlabel(names[0])
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def profile_sections(summary: dict, draw: bool = True) -> list:
    """Boundary profiles and k(margin) in ``summary`` as (heading, html) sections.

    Any top-level key naming a boundary profile, a margin scan or the sample selection
    (``*boundary*``, ``*profile*``, ``*margin*``, ``*selection*`` holding columns, directly
    or one level down, e.g. ``sample_selection.scan``), and the uncertainty budget's
    ``margin`` term (k at the margins tried), become a table, with a line plot when
    ``draw`` (the caller passes False when the directory holds its own figures of them).
    """
    found = []
    for key, val in summary.items():
        if any(w in key for w in ("boundary", "profile", "margin", "selection")):
            cols = _as_columns(val)
            if cols is None and isinstance(val, dict):
                for sub, sv in val.items():
                    c = _as_columns(sv)
                    if c is not None:
                        found.append((f"{key}: {sub}", c))
            elif cols is not None:
                found.append((key, cols))
    marg = (summary.get("uncertainty") or {}).get("margin")
    if isinstance(marg, dict) and marg.get("margins_d") and marg.get("k"):
        found.append(("k(margin) from the uncertainty budget",
                      {"margin_d": marg["margins_d"], "k": marg["k"]}))
    out = []
    sel = summary.get("sample_selection")
    if isinstance(sel, dict):
        scalars = {k: v for k, v in sel.items() if not isinstance(v, (dict, list))}
        if isinstance(sel.get("free_surface"), dict):
            scalars["free_surface"] = sel["free_surface"]
        out.append(("Boundary: sample selection", kv_table(scalars.items())))
    for name, cols in found:
        body = (figure_html(_line_plot(cols, name), name, alt=name) if draw else "")
        out.append((f"Boundary: {name}", body + columns_table(cols)))
    return out


# ------------------------------------------------------------------ stats/analyse page
SUMMARY_KEYS = ("k", "k_ci95", "k_mle", "k_corrected_for_centre_error", "phi", "n_used",
                "n_cells", "mean_V_over_Vs", "sigma_V_over_Vs", "ks_statistic",
                "k_mle_free_vmin", "diameter", "diameter_source", "units", "tessellation",
                "margin_d", "dk_dlnd", "k_change_per_1pct_diameter", "note")


def _budget_table(budget: dict) -> str:
    rows = []
    for term in ("statistical", "centre_error", "diameter", "margin"):
        v = budget.get(term)
        if isinstance(v, dict):
            contrib = v.get("contribution")
            detail = ", ".join(f"{_esc(k)} = {_fmt(x)}" for k, x in v.items()
                               if k != "contribution")
        else:
            contrib, detail = v, ("half-width of the 95 % bootstrap interval"
                                  if term == "statistical" and v is not None else "")
        rows.append(f"<tr><th>{_esc(term)}</th><td class=\"num\">{_fmt(contrib)}</td>"
                    f"<td>{detail or '&ndash;'}</td></tr>")
    rows.append(f"<tr><th>combined</th><td class=\"num\">{_fmt(budget.get('combined'))}"
                "</td><td>quadrature sum of the terms present</td></tr>")
    return ("<table><tr><th>term</th><th>&Delta;k</th><th>details</th></tr>"
            + "".join(rows) + "</table>")


def _headline(summary: dict) -> str:
    k, ci, phi = summary.get("k"), summary.get("k_ci95"), summary.get("phi")
    if k is None:
        return f"<p class=\"key\">No statistics: {_esc(summary.get('note', ''))}</p>"
    ci_txt = (f" (95 % interval {_fmt(ci[0])} &ndash; {_fmt(ci[1])})"
              if isinstance(ci, (list, tuple)) and len(ci) == 2 else "")
    return (f"<p class=\"key\">k = <b>{_fmt(k)}</b>{ci_txt}, phi = <b>{_fmt(phi)}</b>, "
            f"{_fmt(summary.get('n_used'))} of {_fmt(summary.get('n_cells'))} cells used</p>")


def write_report(out_dir, *, command: str | None = None, title: str | None = None,
                 extra_blocks=None) -> Path:
    """Write ``out_dir/report.html`` for an ``xct2kg stats`` or ``analyse`` directory.

    Parameters
    ----------
    out_dir : path-like
        Directory holding ``summary.json`` (required), optionally ``centres.json`` (the
        detection sidecar) and PNG figures.
    command : str, optional
        The command that made the directory (shown verbatim).
    title : str, optional
        Page title (default: ``xct2kg report: <input>``).
    extra_blocks : list of (heading, dict), optional
        More key/value blocks (e.g. the demo's detection-against-truth numbers).

    Returns
    -------
    Path
        The written page.
    """
    out_dir = Path(out_dir)
    summary = json.loads((out_dir / "summary.json").read_text())
    src = summary.get("input") or {}
    label = src.get("stack") or src.get("path") if isinstance(src, dict) else None
    title = title or f"xct2kg report: {label or out_dir.name}"
    sections = [("Summary", _headline(summary) + kv_table(
        (k, summary.get(k)) for k in SUMMARY_KEYS if k in summary))]
    if isinstance(summary.get("uncertainty"), dict):
        sections.append(("Uncertainty budget of k", _budget_table(summary["uncertainty"])))
    sidecar = out_dir / "centres.json"
    if sidecar.exists():
        try:
            meta = json.loads(sidecar.read_text())  # packing sidecar: metadata at top level
        except (OSError, ValueError):
            meta = {}
        det = meta.get("detection")
        if det:
            sections.append(("Detection quality", kv_table(det.items())))
        if isinstance(meta.get("source"), dict):
            sections.append(("Detection input", kv_table(meta["source"].items())))
    for heading, block in extra_blocks or ():
        sections.append((heading, kv_table(block.items())))
    own_figures = any((out_dir / f).exists() for f in ("sample_profiles.png",
                                                         "margin_scan.png"))
    sections += profile_sections(summary, draw=not own_figures)
    pngs = sorted(out_dir.glob("*.png"),
                  key=lambda p: (FIGURE_ORDER.index(p.name) if p.name in FIGURE_ORDER
                                 else len(FIGURE_ORDER), p.name))
    sections.append(("Figures", "".join(
        figure_html(p, FIGURE_CAPTIONS.get(p.name, p.name), alt=p.stem) for p in pngs)))
    sections.append(("All summary fields", "<details><summary>summary.json</summary>"
                     + kv_table(summary.items()) + "</details>"))
    return _write(out_dir / "report.html", render_page(title, sections, command))


# ------------------------------------------------------------------ pipeline page
def _verdict_class(text: str) -> str:
    t = text.split(":", 1)[-1].strip().upper()
    if t.startswith("YES"):
        return "verdict-yes"
    if t.startswith("NO") and not t.startswith("NOT"):
        return "verdict-no"
    return "verdict-other"


def write_run_report(path, *, title: str, columns: dict, verdicts=(), figures=(),
                     command: str | None = None, notes: dict | None = None) -> Path:
    """Write a pipeline run's page: claims and verdicts, the table, figures, command.

    Parameters
    ----------
    path : path-like
        The ``.html`` file.
    title : str
    columns : dict
        Table columns ``{name: list}`` (one row per sample).
    verdicts : sequence of str
        One line per claim, ``"claim: VERDICT -- numbers"``.
    figures : sequence of path-like or (path, caption)
        PNGs to embed.
    command : str, optional
    notes : dict, optional
        Run facts (time taken, configuration) shown as a key/value block.
    """
    items = "".join(f'<li class="{_verdict_class(v)}">{_esc(v)}</li>' for v in verdicts)
    sections = [("Claims of the paper and verdicts", f"<ul>{items}</ul>" if items else "")]
    if notes:
        sections.append(("Run", kv_table(notes.items())))
    sections.append(("Samples", columns_table(columns)))
    figs = []
    for f in figures:
        p, cap = (f if isinstance(f, tuple) else (f, Path(f).stem))
        if Path(p).exists():
            figs.append(figure_html(p, cap, alt=Path(p).stem))
    sections.append(("Figures", "".join(figs)))
    return _write(Path(path), render_page(title, sections, command))
