"""Bead-centre tables written by other tools, and tables without an xct2kg sidecar.

A *foreign table* is any delimited text table with one row per bead: trackpy CSV, Avizo/Amira
label analysis, Dragonfly measurements (``;`` separated, possibly with decimal commas), the
Fiji 3D Objects Counter results table, spam TSV, or an xct2kg ``x, y, z, radius`` table whose
JSON sidecar is missing. :func:`read_bead_table` turns one into a
:class:`~xct2kg.packing.Packing`:

1. the delimiter is sniffed (:func:`sniff_delimiter`: comma, semicolon, tab or blanks);
2. columns are mapped to ``x, y, z`` and one size column (``radius``, ``diameter`` or
   ``volume``, the volume turned into an equivalent-sphere radius) by a *preset* (detected
   from the header, or named) or by an explicit mapping ``x=XM,y=YM,z=ZM,radius=R``
   (:func:`parse_column_map`);
3. units come from the header (``Volume (micron^3)``, ``X (mm)``) or the user's ``units``;
   a ``voxel_size`` turns voxel coordinates into physical ones (needed for anisotropic
   voxels) and is carried in the packing;
4. the domain is the user's (``box``, ``cylinder``, ``periodic:L``) or a box inferred from the
   centres, flagged ``domain_inferred`` in the metadata.

Tables without a size column get radius 0 and ``metadata["radius_column"] = False`` (the
diameter then has to come from the pair distances or ``--diameter``).

Errors name the options a user can pass (``--columns``, ``--table-format``, ``--units``,
``--domain``, ``--voxel-size``), never internal documents.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .packing import Box, Cylinder, Packing, PeriodicBox

__all__ = [
    "PRESETS",
    "detect_preset",
    "infer_domain",
    "open_packing",
    "parse_column_map",
    "parse_domain",
    "parse_length",
    "read_bead_table",
    "read_delimited",
    "sniff_delimiter",
]

#: Length units accepted from users and headers -> (packing unit, factor to it).
_UNIT_ALIASES = {
    "voxel": ("voxel", 1.0), "voxels": ("voxel", 1.0), "pixel": ("voxel", 1.0),
    "pixels": ("voxel", 1.0), "px": ("voxel", 1.0), "vox": ("voxel", 1.0),
    "mm": ("mm", 1.0), "m": ("m", 1.0), "um": ("mm", 1e-3), "µm": ("mm", 1e-3),
    "μm": ("mm", 1e-3), "micron": ("mm", 1e-3), "microns": ("mm", 1e-3),
    "nm": ("mm", 1e-6), "cm": ("mm", 10.0), "d": ("d", 1.0),
}


@dataclass(frozen=True)
class Preset:
    """Column layout of one tool's table: aliases of each role, normalised (see ``_norm``).

    ``size`` is a list of ``(kind, aliases)`` tried in order, kind one of ``radius``,
    ``diameter``, ``volume``. ``signature`` is a set of normalised names whose presence
    identifies the tool.
    """

    name: str
    description: str
    x: tuple[str, ...]
    y: tuple[str, ...]
    z: tuple[str, ...]
    size: tuple[tuple[str, tuple[str, ...]], ...] = ()
    signature: frozenset = frozenset()


PRESETS = {
    "xct2kg": Preset("xct2kg", "plain x, y, z table, optional radius (or r, diameter, d); "
                     "the xct2kg packing table without its sidecar",
                     ("x",), ("y",), ("z",), (("radius", ("radius", "r")),
                                              ("diameter", ("diameter", "d"))),
                     frozenset({"x", "y", "z"})),
    # trackpy DataFrame.to_csv: an unnamed index column, then z, y, x, mass, size, ... .
    # ``size`` is the radius of gyration of the brightness, not a bead radius: not used.
    "trackpy": Preset("trackpy", "trackpy locate/batch DataFrame.to_csv (z, y, x, mass, size)",
                      ("x",), ("y",), ("z",), (),
                      frozenset({"x", "y", "z", "mass", "signal", "rawmass"})),
    # Avizo / Amira Label Analysis spreadsheet export.
    "avizo": Preset("avizo", "Avizo/Amira Label Analysis CSV (BaryCenterX/Y/Z, EqDiameter)",
                    ("barycenterx",), ("barycentery",), ("barycenterz",),
                    (("diameter", ("eqdiameter",)), ("volume", ("volume3d",))),
                    frozenset({"barycenterx", "barycentery", "barycenterz"})),
    # Dragonfly multi-ROI measurement export, ';' separated.
    "dragonfly": Preset("dragonfly", "Dragonfly multi-ROI measurements (';' CSV, Center of "
                        "Mass X/Y/Z, Volume)",
                        ("centerofmassx", "centroidx", "centerx"),
                        ("centerofmassy", "centroidy", "centery"),
                        ("centerofmassz", "centroidz", "centerz"),
                        (("diameter", ("equivalentdiameter", "eqdiameter",
                                       "equivalentspherediameter")),
                         ("volume", ("volume",))),
                        frozenset({"centerofmassx", "centerofmassy", "centerofmassz"})),
    # Fiji / ImageJ 3D Objects Counter "Statistics" results table.
    "fiji": Preset("fiji", "Fiji 3D Objects Counter statistics (X, Y, Z, Volume (unit^3))",
                   ("x",), ("y",), ("z",), (("volume", ("volume",)),),
                   frozenset({"volume", "surface", "nbofobjvoxels", "x", "y", "z"})),
    # spam (spam-ddic / spam-ldic) TSV: Label, Zpos, Ypos, Xpos, ... in voxels.
    "spam": Preset("spam", "spam TSV (Label, Zpos, Ypos, Xpos)",
                   ("xpos",), ("ypos",), ("zpos",), (("volume", ("volume", "volumes")),),
                   frozenset({"zpos", "ypos", "xpos"})),
}


def _norm(name: str) -> str:
    """Normalised column name: units in brackets dropped, lower case, letters and digits."""
    base = re.sub(r"[\(\[].*?[\)\]]", "", name)
    return re.sub(r"[^0-9a-z_]", "", base.lower().replace("_", ""))


def _header_unit(name: str) -> tuple[str, int] | None:
    """Unit written in a header ``Volume (micron^3)`` -> ``("micron", 3)``; None if none."""
    m = re.search(r"[\(\[]\s*([A-Za-zµμ]+)\s*(?:\^?\s*([23])|([²³]))?\s*[\)\]]", name)
    if not m:
        return None
    power = m.group(2) or {"²": "2", "³": "3"}.get(m.group(3) or "", "1")
    return m.group(1).lower(), int(power)


# --------------------------------------------------------------------------- parsing

def sniff_delimiter(lines: list[str]) -> str:
    """Delimiter of a table from its first lines: ``","``, ``";"``, ``"\\t"`` or ``" "``.

    The choice is the candidate that splits the header into the most fields (more than
    one) while at least half the sampled data lines have that many (blanks: runs of
    spaces; a ragged line is reported later, by the reader); ties go to tab, then
    semicolon, then comma (a ``;`` table with decimal commas splits consistently on ``;``
    only).
    """
    sample = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith("#")][:20]
    if not sample:
        raise InputError("the table is empty")
    best, best_n = None, 1
    for delim in ("\t", ";", ",", " "):
        counts = [len(_split(ln, delim)) for ln in sample]
        rest = counts[1:] or counts
        agree = sum(c == counts[0] for c in rest) / len(rest)
        if counts[0] > 1 and agree >= 0.5 and counts[0] > best_n:
            best, best_n = delim, counts[0]
    if best is None:
        raise InputError("cannot tell the column delimiter (tried comma, semicolon, tab and "
                         "blanks); the first line is " + repr(sample[0][:80]))
    return best


def _split(line: str, delim: str) -> list[str]:
    if delim == " ":
        return line.split()
    return next(csv.reader([line.rstrip("\r\n")], delimiter=delim, quotechar='"'))


def _to_float(cells: list[str], decimal_comma: bool) -> tuple[np.ndarray, np.ndarray]:
    """Numbers of one row and a mask of the cells that parsed (``nan`` parses)."""
    out = np.empty(len(cells))
    ok = np.ones(len(cells), bool)
    for i, c in enumerate(cells):
        c = c.strip()
        if decimal_comma:
            c = c.replace(",", ".")
        try:
            out[i] = float(c)
        except ValueError:
            out[i], ok[i] = np.nan, False
    return out, ok


def read_delimited(path: str | Path) -> tuple[list[str], dict[str, np.ndarray], dict]:
    """Read a delimited table: header names, numeric columns, and how it was read.

    Comment lines (``#``) before the header are skipped; a row right after the header with
    no number in it is taken as a units row (Avizo writes one). Columns with any
    non-numeric cell are dropped (text labels); empty header names become ``column_N``.

    Returns
    -------
    names : list of str
        Header names in file order (all columns, numeric or not).
    columns : dict of str to (N,) float64
        The numeric columns.
    info : dict
        ``delimiter``, ``decimal_comma``, ``units_row`` (dict name -> unit text or None).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        text = path.read_text(encoding="latin-1")  # decodes any byte: old Windows exports
    lines = [ln for ln in text.splitlines() if ln.strip()]
    while lines and lines[0].lstrip().startswith("#"):
        lines.pop(0)
    if len(lines) < 2:
        raise InputError(f"{path}: needs a header row and at least one data row")
    try:
        delim = sniff_delimiter(lines)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    names = [n.strip() for n in _split(lines[0], delim)]
    names = [n if n else f"column_{i}" for i, n in enumerate(names)]
    rows = [_split(ln, delim) for ln in lines[1:]]
    if any(len(r) != len(names) for r in rows):
        bad = next(i for i, r in enumerate(rows) if len(r) != len(names))
        raise InputError(f"{path}: line {bad + 2} has {len(rows[bad])} fields, the header "
                         f"{len(names)}")
    decimal_comma = delim in (";", "\t", " ") and any(
        re.fullmatch(r"\s*-?\d+,\d+([eE][-+]?\d+)?\s*", c) for r in rows[:20] for c in r)
    units_row = None
    _, first_ok = _to_float(rows[0], decimal_comma)
    if not first_ok.any() and len(rows) > 1:
        units_row = {n: (u.strip() or None) for n, u in zip(names, rows[0])}
        rows = rows[1:]
    parsed = [_to_float(r, decimal_comma) for r in rows]
    data = np.array([v for v, _ in parsed]).reshape(len(rows), len(names))
    ok = np.array([m for _, m in parsed]).reshape(len(rows), len(names))
    columns = {}
    for j, n in enumerate(names):
        if ok[:, j].all():
            columns[n] = data[:, j]
    return names, columns, {"delimiter": delim, "decimal_comma": bool(decimal_comma),
                            "units_row": units_row}


def parse_column_map(text: str) -> dict[str, str]:
    """``"x=XM,y=YM,z=ZM,radius=R"`` -> ``{"x": "XM", ...}`` (roles: x, y, z and one of
    radius, diameter, volume)."""
    out = {}
    for part in [p for p in text.split(",") if p.strip()]:
        if "=" not in part:
            raise InputError(f"--columns: {part!r} is not ROLE=COLUMN (e.g. x=XM,y=YM,z=ZM)")
        role, col = (s.strip() for s in part.split("=", 1))
        if role not in ("x", "y", "z", "radius", "diameter", "volume"):
            raise InputError(f"--columns: unknown role {role!r} (use x, y, z and one of "
                             "radius, diameter, volume)")
        out[role] = col
    missing = [r for r in ("x", "y", "z") if r not in out]
    if missing:
        raise InputError(f"--columns must map x, y and z; missing {', '.join(missing)}")
    if sum(r in out for r in ("radius", "diameter", "volume")) > 1:
        raise InputError("--columns: give only one of radius, diameter, volume")
    return out


def parse_length(text: str) -> tuple[float, str]:
    """``"12um"`` -> ``(0.012, "mm")``; a bare number is in mm. Physical units only."""
    m = re.fullmatch(r"\s*([-+0-9.eE]+)\s*([A-Za-zµμ]*)\s*", str(text))
    if not m:
        raise InputError(f"--voxel-size: cannot read {text!r} (e.g. 0.012mm or 12um)")
    try:
        value = float(m.group(1))
    except ValueError:
        raise InputError(f"--voxel-size: cannot read {text!r} (e.g. 0.012mm or 12um)") from None
    unit = (m.group(2) or "mm").lower()
    if unit not in _UNIT_ALIASES or _UNIT_ALIASES[unit][0] not in ("mm", "m"):
        raise InputError(f"--voxel-size: unit {unit!r} is not a physical length unit "
                         "(use mm, um, m)")
    if not np.isfinite(value) or value <= 0:
        raise InputError(f"--voxel-size must be positive, got {text!r}")
    base, factor = _UNIT_ALIASES[unit]
    return value * factor, base


def parse_domain(text: str):
    """``"box"``, ``"cylinder"`` (fitted to the centres) or ``"periodic:L"`` /
    ``"periodic:LX,LY,LZ"`` -> ``("box", None)``, ``("cylinder", None)``,
    ``("periodic", (LX, LY, LZ))``."""
    t = str(text).strip().lower()
    if t in ("box", "cylinder"):
        return t, None
    if t.startswith("periodic:"):
        try:
            vals = [float(v) for v in t.split(":", 1)[1].split(",")]
        except ValueError:
            vals = []
        if len(vals) == 1:
            vals = vals * 3
        if len(vals) == 3 and all(np.isfinite(v) and v > 0 for v in vals):
            return "periodic", tuple(vals)
    raise InputError(f"--domain must be box, cylinder, periodic:L or periodic:LX,LY,LZ, "
                     f"got {text!r}")


def detect_preset(names: list[str]) -> str | None:
    """The preset whose signature columns all appear in ``names`` (most specific first)."""
    normed = {_norm(n) for n in names}
    hits = [p for p in PRESETS.values() if p.signature <= normed]
    if not hits:
        return None
    return max(hits, key=lambda p: len(p.signature)).name


def _find(names, aliases):
    normed = {_norm(n): n for n in reversed(names)}
    for a in aliases:
        if a in normed:
            return normed[a]
    return None


def _resolve(names, columns, mapping, path):
    for role, col in mapping.items():
        if col not in names:
            raise InputError(f"{path}: --columns names {col!r} for {role}, but the table has "
                             f"no such column (have: {', '.join(names)})")
        if col not in columns:
            raise InputError(f"{path}: column {col!r} ({role}) is not numeric")


def infer_domain(positions: np.ndarray, kind: str = "box", lengths=None):
    """Domain from the bead centres: their bounding box, a fitted upright cylinder (axis
    through the centre of the xy range, radius the largest centre distance, z range of
    the centres), or a periodic box of the given lengths."""
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    if kind == "periodic":
        return PeriodicBox(lengths)
    if kind == "cylinder":
        c = 0.5 * (lo[:2] + hi[:2])
        rho = np.hypot(positions[:, 0] - c[0], positions[:, 1] - c[1])
        return Cylinder(tuple(c), float(rho.max()) * (1 + 1e-12), float(lo[2]), float(hi[2]))
    span = np.maximum(hi - lo, 1e-12)
    return Box(tuple(lo - 1e-12 * span), tuple(hi + 1e-12 * span))


def read_bead_table(path: str | Path, *, columns: str | dict | None = None,
                    table_format: str | None = None, units: str | None = None,
                    voxel_size: str | float | None = None, domain: str | None = None,
                    wall_column: str | None = "wall") -> Packing:
    """Read a bead table from another tool (or an xct2kg table without its sidecar).

    Parameters
    ----------
    path : path-like
        Delimited text table, one row per bead.
    columns : str or dict, optional
        Explicit mapping ``"x=XM,y=YM,z=ZM,radius=R"`` (or ``diameter=``/``volume=``);
        overrides the preset.
    table_format : str, optional
        One of :data:`PRESETS` (``trackpy``, ``avizo``, ``dragonfly``, ``fiji``, ``spam``,
        ``xct2kg``); default detected from the header.
    units : str, optional
        Length unit of the table (``voxel``/``px``, ``mm``, ``um``, ``m``, ``d``); default
        the header's unit, else ``voxel`` (flagged ``units_inferred``). Micrometres are
        converted to mm.
    voxel_size : str or float, optional
        Voxel size (``"12um"``, ``"0.012mm"``, a number in mm; one value or ``"dx,dy,dz"``)
        for a table in voxels: coordinates and sizes are converted to physical units and the
        voxel size is kept in ``Packing.voxel_size`` (as ``(dz, dy, dx)``).
    domain : str, optional
        ``box`` or ``cylinder`` (fitted to the centres) or ``periodic:L``; default a box
        inferred from the centres (``metadata["domain_inferred"] = True``).
    wall_column : str, optional
        A 0/1 column of frozen wall beads, used when present.

    Returns
    -------
    Packing
        ``metadata["source"]`` records the file, preset, column mapping, delimiter and the
        unit conversion; ``metadata["radius_column"]`` says whether sizes were read.
    """
    path = Path(path)
    names, cols, info = read_delimited(path)
    if isinstance(columns, str):
        mapping = parse_column_map(columns)
        preset = "columns"
    elif isinstance(columns, dict):
        mapping = dict(columns)
        preset = "columns"
    else:
        preset = table_format or detect_preset(names)
        if preset is None:
            raise InputError(
                f"{path}: cannot map the columns ({', '.join(names[:12])}"
                f"{', ...' if len(names) > 12 else ''}) to bead centres; pass --columns "
                f"x=NAME,y=NAME,z=NAME[,radius=NAME] or --table-format "
                f"{'|'.join(PRESETS)}")
        if preset not in PRESETS:
            raise InputError(f"--table-format must be one of {', '.join(PRESETS)}, "
                             f"got {preset!r}")
        p = PRESETS[preset]
        mapping = {}
        for role, aliases in (("x", p.x), ("y", p.y), ("z", p.z)):
            col = _find(names, aliases)
            if col is None:
                raise InputError(f"{path}: no {role} column for the {preset} layout "
                                 f"(looked for {', '.join(aliases)}; have "
                                 f"{', '.join(names)}); pass --columns x=NAME,y=NAME,z=NAME")
            mapping[role] = col
        for kind, aliases in p.size:
            col = _find(names, aliases)
            if col is not None and col in cols:
                mapping[kind] = col
                break
    _resolve(names, cols, mapping, path)
    if preset == "spam":
        # spam tables carry the background label 0 (no grain) in their first row
        lab = _find(names, ("label",))
        if lab is not None and lab in cols:
            keep = cols[lab] != 0
            cols = {k: v[keep] for k, v in cols.items()}
    pos = np.stack([cols[mapping[a]] for a in ("x", "y", "z")], axis=1)
    n = pos.shape[0]
    bad = np.flatnonzero(~np.isfinite(pos).all(axis=1))
    if bad.size:
        raise InputError(f"{path}: data row {int(bad[0]) + 1} has no finite "
                         f"{'/'.join(mapping[a] for a in ('x', 'y', 'z'))}")

    # ---- units: user > header (of the coordinate or size columns) > voxel (inferred)
    header_units = []
    for role in ("x", "y", "z", "radius", "diameter", "volume"):
        if role in mapping:
            hu = _header_unit(mapping[role])
            if hu is None and info["units_row"]:
                u = info["units_row"].get(mapping[role])
                hu = _header_unit(f"({u})") if u else None
            if hu is not None:
                header_units.append(hu[0])
    units_inferred = False
    if units is not None:
        unit_text = units.lower()
    elif header_units:
        unit_text = header_units[0]
    else:
        unit_text, units_inferred = "voxel", True
    if unit_text not in _UNIT_ALIASES:
        raise InputError(f"{path}: unknown length unit {unit_text!r}; pass --units "
                         f"voxel|mm|um|m|d")
    unit, factor = _UNIT_ALIASES[unit_text]

    # ---- sizes -> radii in table units
    radius_column = True
    if "radius" in mapping:
        radii = cols[mapping["radius"]].copy()
    elif "diameter" in mapping:
        radii = 0.5 * cols[mapping["diameter"]]
    elif "volume" in mapping:
        vol = cols[mapping["volume"]]
        if np.any(vol < 0):
            raise InputError(f"{path}: negative volume in column {mapping['volume']!r}")
        radii = np.cbrt(3.0 * vol / (4.0 * np.pi))
    else:
        radii, radius_column = np.zeros(n), False
    pos = pos * factor
    radii = radii * factor

    vsize = None
    if voxel_size is not None:
        if unit != "voxel":
            raise InputError(f"--voxel-size applies to tables in voxels; this table is in "
                             f"{unit_text} (pass --units voxel if the coordinates are voxels)")
        parts = [parse_length(v) for v in str(voxel_size).split(",")]
        if len(parts) not in (1, 3) or len({u for _, u in parts}) != 1:
            raise InputError("--voxel-size takes one value or dx,dy,dz in one unit")
        dxyz = np.array([v for v, _ in parts] * (3 if len(parts) == 1 else 1))
        pos = pos * dxyz
        # a size from an anisotropic voxel grid is taken in the geometric-mean voxel
        radii = radii * float(np.cbrt(np.prod(dxyz)))
        unit = parts[0][1]
        vsize = (float(dxyz[2]), float(dxyz[1]), float(dxyz[0]))

    wall = None
    if wall_column and wall_column in cols and preset in ("xct2kg", "columns"):
        wall = cols[wall_column] != 0
    kind, lengths = parse_domain(domain) if domain else ("box", None)
    dom = infer_domain(pos, kind, lengths)
    extras = {}
    for key in ("id", "label", "Label", "particle", "frame"):
        if key in cols and key not in mapping.values():
            v = cols[key]
            extras[key.lower()] = v.astype(np.int64) if np.all(v == np.round(v)) else v
    meta = {
        "source": {"format": preset, "path": str(path), "columns": mapping,
                   "delimiter": info["delimiter"], "decimal_comma": info["decimal_comma"],
                   "unit_in_file": unit_text, "unit_factor": factor},
        "domain_inferred": domain is None,
        "domain_kind_requested": kind,
        "units_inferred": units_inferred,
        "radius_column": radius_column,
    }
    return Packing(positions=pos, radii=radii, domain=dom, units=unit, wall=wall,
                   extras=extras, voxel_size=vsize, metadata=meta)


def open_packing(path: str | Path, *, box=None, columns: str | None = None,
                 table_format: str | None = None, units: str | None = None,
                 voxel_size: str | None = None, domain: str | None = None) -> Packing:
    """Read any packing file the command line accepts.

    ``.xyzd`` and LAMMPS dumps as :func:`xct2kg.packing.load_packing`; a ``.csv`` with its
    xct2kg sidecar as :func:`xct2kg.packing.read_packing` (unless ``columns`` or
    ``table_format`` ask for a foreign layout); every other delimited table (``.csv``,
    ``.tsv``, ``.txt``, ``.xls`` text exports, a csv without sidecar) by
    :func:`read_bead_table`. ``domain`` replaces the domain of any of them (``box`` and
    ``cylinder`` fitted to the centres, ``periodic:L``).
    """
    from .packing import load_packing, read_packing, sidecar_path

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    native = suffix in (".xyzd", ".dump", ".lammpstrj", ".lmp") or (
        suffix == ".csv" and sidecar_path(path).exists() and not columns
        and table_format in (None, "xct2kg"))
    if native:
        for opt, val in (("--units", units), ("--voxel-size", voxel_size)):
            if val is not None and suffix == ".csv":
                raise InputError(f"{opt} is for tables without a sidecar; {path.name} has "
                                 f"{sidecar_path(path).name}, which records it")
        if suffix == ".csv":
            packing = read_packing(path)
        else:
            packing = load_packing(path, box=box, units=units)
        if domain is not None:
            kind, lengths = parse_domain(domain)
            packing = packing.replace(domain=infer_domain(packing.positions, kind, lengths),
                                      metadata={**packing.metadata, "domain_from_option":
                                                domain})
        return packing
    if box is not None:
        raise InputError("--box is for .xyzd files; for a table pass --domain periodic:L")
    return read_bead_table(path, columns=columns, table_format=table_format, units=units,
                           voxel_size=voxel_size, domain=domain)
