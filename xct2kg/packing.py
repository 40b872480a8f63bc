"""The Packing record: bead centres, radii, domain, units -- and its file formats.

A :class:`Packing` is a frozen, read-only record. Positions are an ``(N, 3)`` float64 array
whose columns are **x, y, z** (for image-derived tables: x is the image's fastest axis, all
in voxels), in the length unit named by ``units`` (``"d"``, ``"voxel"``, ``"mm"`` or ``"m"``).
The domain is one of :class:`PeriodicBox`, :class:`Box` or :class:`Cylinder`, in the same units.

File formats (DESIGN.md section 5):

- ``NAME.csv`` + ``NAME.json``: the xct2kg packing table and its sidecar
  (:func:`read_packing`, :func:`write_packing`);
- Baranau ``.xyzd``: raw little-endian float64 ``x, y, z, d`` per sphere, box from an
  argument or the ``.nfo`` beside it (:func:`read_xyzd`);
- LAMMPS text dumps with ``ITEM: ATOMS id type x y z radius`` (:func:`read_lammps_dump`).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Union

import numpy as np

from . import __version__
from .errors import InputError
from .io import read_json, read_table, write_json, write_table

__all__ = [
    "PeriodicBox",
    "Box",
    "Cylinder",
    "Domain",
    "Packing",
    "FORMAT",
    "UNITS",
    "read_packing",
    "write_packing",
    "read_xyzd",
    "read_lammps_dump",
    "sidecar_path",
    "load_packing",
]

FORMAT = "xct2kg.packing/1"
UNITS = ("d", "voxel", "mm", "m")


def _vec(values, n, name) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be {n} finite numbers, got {values!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class PeriodicBox:
    """Periodic box ``[0, Lx) x [0, Ly) x [0, Lz)`` (origin at 0), lengths in packing units."""

    lengths: tuple[float, float, float]
    kind = "periodic_box"

    def __post_init__(self):
        object.__setattr__(self, "lengths", _vec(self.lengths, 3, "periodic_box lengths"))
        if min(self.lengths) <= 0:
            raise InputError(f"periodic_box lengths must be positive, got {self.lengths}")

    @property
    def volume(self) -> float:
        """Box volume in packing units cubed."""
        return float(np.prod(self.lengths))

    def to_json(self) -> dict:
        return {"kind": self.kind, "lengths": list(self.lengths)}


@dataclass(frozen=True)
class Box:
    """Bounded (non-periodic) box ``[lower, upper]`` per axis x, y, z, in packing units."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    kind = "box"

    def __post_init__(self):
        object.__setattr__(self, "lower", _vec(self.lower, 3, "box lower"))
        object.__setattr__(self, "upper", _vec(self.upper, 3, "box upper"))
        if any(u <= lo for lo, u in zip(self.lower, self.upper)):
            raise InputError(f"box upper {self.upper} must exceed lower {self.lower}")

    @property
    def volume(self) -> float:
        return float(np.prod(np.subtract(self.upper, self.lower)))

    def distance_to_boundary(self, xyz: np.ndarray) -> np.ndarray:
        """Distance of each point (columns x, y, z) to the nearest face; negative outside."""
        xyz = np.asarray(xyz, dtype=np.float64)
        return np.minimum(xyz - np.asarray(self.lower), np.asarray(self.upper) - xyz).min(axis=1)

    def bounds(self) -> tuple[tuple[float, float], ...]:
        """Axis-aligned bounding box ``((x0, x1), (y0, y1), (z0, z1))``."""
        return tuple(zip(self.lower, self.upper))

    def to_json(self) -> dict:
        return {"kind": self.kind, "lower": list(self.lower), "upper": list(self.upper)}


@dataclass(frozen=True)
class Cylinder:
    """Upright cylinder: axis parallel to z through ``center = (cx, cy)``, packing units."""

    center: tuple[float, float]
    radius: float
    z_min: float
    z_max: float
    kind = "cylinder"

    def __post_init__(self):
        object.__setattr__(self, "center", _vec(self.center, 2, "cylinder center"))
        r, z0, z1 = _vec((self.radius, self.z_min, self.z_max), 3, "cylinder radius/z_min/z_max")
        if r <= 0 or z1 <= z0:
            raise InputError(f"cylinder needs radius > 0 and z_max > z_min, got {r}, {z0}, {z1}")
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "z_min", z0)
        object.__setattr__(self, "z_max", z1)

    @property
    def volume(self) -> float:
        return float(np.pi * self.radius**2 * (self.z_max - self.z_min))

    def distance_to_boundary(self, xyz: np.ndarray) -> np.ndarray:
        """Distance of each point to the nearest of wall, floor and top; negative outside."""
        xyz = np.asarray(xyz, dtype=np.float64)
        rho = np.hypot(xyz[:, 0] - self.center[0], xyz[:, 1] - self.center[1])
        return np.minimum.reduce([self.radius - rho, xyz[:, 2] - self.z_min,
                                  self.z_max - xyz[:, 2]])

    def bounds(self) -> tuple[tuple[float, float], ...]:
        cx, cy = self.center
        r = self.radius
        return ((cx - r, cx + r), (cy - r, cy + r), (self.z_min, self.z_max))

    def to_json(self) -> dict:
        return {"kind": self.kind, "center": list(self.center), "radius": self.radius,
                "z_min": self.z_min, "z_max": self.z_max}


Domain = Union[PeriodicBox, Box, Cylinder]


def domain_from_json(obj: Mapping) -> Domain:
    """Build a domain from its sidecar dict; malformed input raises :class:`InputError`."""
    if not isinstance(obj, Mapping) or "kind" not in obj:
        raise InputError(f"domain must be an object with a 'kind', got {obj!r}")
    kind = obj["kind"]
    try:
        if kind == "periodic_box":
            return PeriodicBox(obj["lengths"])
        if kind == "box":
            return Box(obj["lower"], obj["upper"])
        if kind == "cylinder":
            return Cylinder(obj["center"], obj["radius"], obj["z_min"], obj["z_max"])
    except KeyError as exc:
        raise InputError(f"domain of kind {kind!r} lacks the field {exc}") from None
    except TypeError as exc:
        raise InputError(f"domain of kind {kind!r} is malformed: {exc}") from None
    raise InputError(f"unknown domain kind {kind!r} (expected periodic_box, box or cylinder)")


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Packing:
    """A sphere packing: centres, radii, domain, units and provenance.

    Parameters
    ----------
    positions : (N, 3) array_like
        Bead centres, columns **x, y, z**, in ``units``.
    radii : (N,) array_like
        Bead radii in ``units``.
    domain : PeriodicBox, Box or Cylinder
        The region the beads fill, in ``units``.
    units : {"d", "voxel", "mm", "m"}
        Length unit of positions, radii and domain.
    diameter : float, optional
        Nominal bead diameter in ``units`` (None: unknown; statistics then take the minimum
        pair distance and say so).
    wall : (N,) array_like of bool, optional
        True for frozen container beads: tessellated as neighbours, never analysed.
    extras : mapping of str to (N,) arrays, optional
        Further per-bead columns carried through files unchanged (``id``, ``score``, ``flag``).
    voxel_size : (dz, dy, dx), optional
        Physical voxel size, only where the table came from an image.
    metadata : mapping, optional
        ``source``, ``seed``, ``version`` and anything else worth keeping.

    Notes
    -----
    Arrays are copied and made read-only; use :func:`dataclasses.replace` to derive a
    modified packing.
    """

    positions: np.ndarray
    radii: np.ndarray
    domain: Domain
    units: str = "d"
    diameter: float | None = None
    wall: np.ndarray | None = None
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)
    voxel_size: tuple[float, float, float] | None = None
    metadata: Mapping = field(default_factory=dict)

    def __post_init__(self):
        pos = np.asarray(self.positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise InputError(f"positions must have shape (N, 3), got {pos.shape}")
        n = pos.shape[0]
        rad = np.asarray(self.radii, dtype=np.float64)
        if rad.ndim == 0:
            rad = np.full(n, float(rad))
        if rad.shape != (n,):
            raise InputError(f"radii must have shape ({n},), got {rad.shape}")
        if not np.all(np.isfinite(pos)):
            bad = int(np.flatnonzero(~np.isfinite(pos).all(axis=1))[0])
            raise InputError(f"bead {bad} has a NaN or infinite coordinate {pos[bad].tolist()}")
        if not np.all(np.isfinite(rad)) or np.any(rad < 0):
            bad = int(np.flatnonzero(~(np.isfinite(rad) & (rad >= 0)))[0])
            raise InputError(f"bead {bad} has an invalid radius {rad[bad]}")
        if self.units not in UNITS:
            raise InputError(f"units must be one of {UNITS}, got {self.units!r}")
        if not isinstance(self.domain, (PeriodicBox, Box, Cylinder)):
            raise InputError(f"domain must be PeriodicBox, Box or Cylinder, got {self.domain!r}")
        if self.diameter is not None:
            d = float(self.diameter)
            if not np.isfinite(d) or d <= 0:
                raise InputError(f"diameter must be a positive number, got {self.diameter!r}")
            object.__setattr__(self, "diameter", d)
        wall = np.zeros(n, bool) if self.wall is None else np.asarray(self.wall).astype(bool)
        if wall.shape != (n,):
            raise InputError(f"wall must have shape ({n},), got {wall.shape}")
        extras = {}
        for k, v in dict(self.extras).items():
            v = np.asarray(v)
            if v.shape != (n,):
                raise InputError(f"extra column {k!r} must have shape ({n},), got {v.shape}")
            extras[k] = _readonly(v)
        if self.voxel_size is not None:
            object.__setattr__(self, "voxel_size", _vec(self.voxel_size, 3, "voxel_size"))
        object.__setattr__(self, "positions", _readonly(pos))
        object.__setattr__(self, "radii", _readonly(rad))
        object.__setattr__(self, "wall", _readonly(wall))
        object.__setattr__(self, "extras", extras)
        object.__setattr__(self, "metadata", dict(self.metadata))

    def __len__(self) -> int:
        return self.positions.shape[0]

    @property
    def n(self) -> int:
        """Number of beads (wall beads included)."""
        return self.positions.shape[0]

    @property
    def periodic(self) -> bool:
        """True for a periodic box."""
        return isinstance(self.domain, PeriodicBox)

    def replace(self, **changes) -> "Packing":
        """Return a copy with some fields replaced (see :func:`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    def min_pair_distance(self) -> float:
        """Smallest centre-to-centre distance, with periodic images for a periodic box.

        Returns
        -------
        float
            In packing units; ``inf`` for fewer than two beads.
        """
        from scipy.spatial import cKDTree

        if self.n < 2:
            return float("inf")
        pos = self.positions
        if self.periodic:
            lengths = np.asarray(self.domain.lengths)
            tree = cKDTree(np.mod(pos, lengths), boxsize=lengths)
            dist, _ = tree.query(np.mod(pos, lengths), k=2)
        else:
            tree = cKDTree(pos)
            dist, _ = tree.query(pos, k=2)
        return float(dist[:, 1].min())

    def check(self, duplicate_tol: float = 1e-6) -> None:
        """Validate the packing for analysis; raise :class:`InputError` on the first problem.

        Checks: at least two beads; bounded domains contain every bead centre; no two
        centres closer than ``duplicate_tol`` times the diameter (or, without a diameter,
        the mean radius times two).
        """
        if self.n < 2:
            raise InputError(f"a packing needs at least 2 beads, got {self.n}")
        if not self.periodic:
            dist = self.domain.distance_to_boundary(self.positions)
            # rounding: a centre written on the boundary may land 1e-14 outside it
            lo, hi = (np.array(b, float) for b in zip(*self.domain.bounds()))
            if np.any(dist < -1e-9 * float(np.max(hi - lo))):
                bad = int(np.argmin(dist))
                raise InputError(
                    f"bead {bad} at {self.positions[bad].tolist()} lies outside the "
                    f"{self.domain.kind} domain by {-dist[bad]:.6g} {self.units}")
        scale = self.diameter if self.diameter else 2.0 * float(np.mean(self.radii))
        if not scale > 0:
            scale = 1.0
        dmin = self._min_close_pair(duplicate_tol * scale)
        if dmin < duplicate_tol * scale:
            raise InputError(f"duplicate bead centres: two beads are {dmin:.3g} {self.units} "
                             f"apart (< {duplicate_tol:g} d)")

    def _min_close_pair(self, r: float) -> float:
        """Smallest centre distance below ``r`` (periodic images included), else ``inf``:
        the pairs within ``r`` only, by a cell list (no k-d tree: ~5 ms at 117,661 beads
        against 65 ms for a tree build and ``query_pairs``)."""
        from ._close_pairs import min_distance_within

        pos = self.positions
        if not self.periodic:
            return min_distance_within(pos, r)
        lengths = np.asarray(self.domain.lengths)
        pos = np.mod(pos, lengths)
        pos = np.where(pos >= lengths, pos - lengths, pos)
        return min_distance_within(pos, r, lengths)


# --------------------------------------------------------------------------- file formats

def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar beside a table: ``NAME.csv`` -> ``NAME.json``."""
    path = Path(path)
    return path.with_suffix(".json")


_RESERVED = ("x", "y", "z", "radius", "wall")


def read_packing(path: str | Path, sidecar: str | Path | None = None) -> Packing:
    """Read an xct2kg packing table (``NAME.csv``) and its sidecar (``NAME.json``).

    Parameters
    ----------
    path : path-like
        The CSV table: header row, columns ``x, y, z, radius`` read by name in any order,
        optional ``wall`` and any further numeric columns (kept as ``extras``).
    sidecar : path-like, optional
        JSON sidecar; default ``NAME.json`` beside the table.

    Returns
    -------
    Packing

    Raises
    ------
    InputError
        Missing file or columns, wrong sidecar format, NaN or infinite values.
    """
    path = Path(path)
    side = Path(sidecar) if sidecar is not None else sidecar_path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not side.exists():
        raise InputError(f"{path}: the JSON sidecar {side.name} is missing; read the table "
                         "with xct2kg.tables.read_bead_table (on the command line: xct2kg "
                         "stats TABLE --domain ... --units ...)")
    meta = read_json(side)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise InputError(f"{side}: format must be {FORMAT!r}, got {got!r}")
    if "domain" not in meta:
        raise InputError(f"{side}: no 'domain' entry")
    cols = read_table(path)
    missing = [c for c in ("x", "y", "z", "radius") if c not in cols]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)} (have {', '.join(cols)})")
    pos = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    extras = {k: v for k, v in cols.items() if k not in _RESERVED}
    for k, v in extras.items():
        if np.all(v == np.round(v)) and np.all(np.abs(v) < 2**53):
            extras[k] = v.astype(np.int64)
    vs = meta.get("voxel_size")
    known = {"format", "units", "domain", "diameter", "voxel_size"}
    return Packing(
        positions=pos,
        radii=cols["radius"],
        domain=domain_from_json(meta["domain"]),
        units=meta.get("units", "d"),
        diameter=meta.get("diameter"),
        wall=cols.get("wall"),
        extras=extras,
        voxel_size=tuple(vs) if vs is not None else None,
        metadata={k: v for k, v in meta.items() if k not in known},
    )


def packing_sidecar(packing: Packing) -> dict:
    """The sidecar dict of a packing (format, units, domain, diameter, provenance)."""
    meta = {"format": FORMAT, "units": packing.units, "domain": packing.domain.to_json(),
            "diameter": packing.diameter}
    if packing.voxel_size is not None:
        meta["voxel_size"] = list(packing.voxel_size)
    for k, v in packing.metadata.items():
        if k not in meta:
            meta[k] = v
    meta.setdefault("version", __version__)
    return meta


def write_packing(packing: Packing, path: str | Path) -> None:
    """Write ``NAME.csv`` and ``NAME.json`` atomically (each via a temporary file).

    Columns: ``x, y, z, radius`` (full float64 precision), ``wall`` when any bead is a wall
    bead, then the extras in their order.
    """
    path = Path(path)
    cols = {"x": packing.positions[:, 0], "y": packing.positions[:, 1],
            "z": packing.positions[:, 2], "radius": packing.radii}
    if packing.wall.any():
        cols["wall"] = packing.wall.astype(np.int64)
    cols.update(packing.extras)
    write_table(path, cols)
    write_json(sidecar_path(path), packing_sidecar(packing))


def _read_nfo_box(nfo: Path) -> tuple[float, float, float]:
    try:
        text = nfo.read_text()
    except FileNotFoundError:
        raise InputError(f"{nfo}: no such .nfo file; give the box lengths explicitly") from None
    m = re.search(r"Dimensions:\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)", text)
    if not m:
        raise InputError(f"{nfo}: no 'Dimensions:' line")
    return tuple(float(g) for g in m.groups())


def read_xyzd(path: str | Path, box: tuple[float, float, float] | None = None,
              diameter: float | None = None, units: str = "d") -> Packing:
    """Read a Baranau packing-generation ``.xyzd`` file (periodic box).

    Parameters
    ----------
    path : path-like
        Raw little-endian float64, four numbers per sphere: x, y, z, d.
    box : (Lx, Ly, Lz), optional
        Periodic box lengths; default read from the ``.nfo`` beside the file
        (``Dimensions:`` line).
    diameter : float, optional
        Nominal diameter. **Trap:** the stored ``d`` column of packing-generation output is
        not rescaled to the final state (e.g. 0.99919 where the true diameter, the minimum
        pair distance, is 1.0000). Pass the true diameter, or leave None and let statistics
        use the minimum pair distance. The radii are kept as stored (half the ``d`` column).
    units : str
        Length unit of the file (default ``"d"``).

    Returns
    -------
    Packing
        With a :class:`PeriodicBox` domain.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype="<f8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    if raw.size == 0 or raw.size % 4:
        raise InputError(f"{path}: size {raw.size * 8} bytes is not a whole number of "
                         "(x, y, z, d) float64 records")
    data = raw.reshape(-1, 4)
    if box is None:
        box = _read_nfo_box(path.with_suffix(".nfo"))
    return Packing(positions=data[:, :3], radii=data[:, 3] / 2.0, domain=PeriodicBox(box),
                   units=units, diameter=diameter,
                   metadata={"source": {"format": "xyzd", "path": str(path)}})


def read_lammps_dump(path: str | Path, frame: int = -1, units: str = "m",
                     diameter: float | None = None, domain: Domain | None = None) -> Packing:
    """Read one frame of a LAMMPS text dump with ``ITEM: ATOMS ... x y z radius`` columns.

    Parameters
    ----------
    path : path-like
        Text dump (``dump custom`` style); the ATOMS header must name ``x y z`` (or
        ``xu yu zu``) and ``radius``; ``id`` and ``type`` are kept as extras.
    frame : int
        Which frame (Python indexing, default the last).
    units : str
        Length unit of the dump (default ``"m"``, LAMMPS ``units si``).
    diameter : float, optional
        Nominal diameter in ``units``.
    domain : Domain, optional
        Override the domain. Default: a :class:`PeriodicBox` when the ``BOX BOUNDS`` line
        says ``pp pp pp`` with a zero lower corner, else a :class:`Box` from the bounds.

    Returns
    -------
    Packing
        Atoms sorted by ``id``.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    starts = [i for i, ln in enumerate(lines) if ln.startswith("ITEM: TIMESTEP")]
    if not starts:
        raise InputError(f"{path}: not a LAMMPS text dump (no 'ITEM: TIMESTEP')")
    try:
        start = starts[frame]
    except IndexError:
        raise InputError(f"{path}: frame {frame} requested, dump has {len(starts)}") from None
    end = starts[starts.index(start) + 1] if start != starts[-1] else len(lines)
    block = lines[start:end]
    try:
        i_n = block.index("ITEM: NUMBER OF ATOMS")
        n = int(block[i_n + 1])
        i_box = next(i for i, ln in enumerate(block) if ln.startswith("ITEM: BOX BOUNDS"))
        flags = block[i_box].split()[3:]
        bounds = np.array([[float(v) for v in block[i_box + 1 + a].split()[:2]] for a in range(3)])
        i_at = next(i for i, ln in enumerate(block) if ln.startswith("ITEM: ATOMS"))
    except (ValueError, StopIteration, IndexError):
        raise InputError(f"{path}: malformed LAMMPS dump header") from None
    names = block[i_at].split()[2:]
    pick = {}
    for want, alts in (("x", ("x", "xu")), ("y", ("y", "yu")), ("z", ("z", "zu")),
                       ("radius", ("radius",))):
        found = [a for a in alts if a in names]
        if not found:
            raise InputError(f"{path}: ATOMS columns {names} lack {want!r}")
        pick[want] = names.index(found[0])
    rows = block[i_at + 1:i_at + 1 + n]
    if len(rows) != n:
        raise InputError(f"{path}: expected {n} atom rows, found {len(rows)}")
    try:
        data = np.array([r.split() for r in rows], dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: non-numeric or ragged atom rows") from None
    if "id" in names:
        data = data[np.argsort(data[:, names.index("id")], kind="stable")]
    pos = data[:, [pick["x"], pick["y"], pick["z"]]]
    extras = {k: data[:, names.index(k)].astype(np.int64) for k in ("id", "type") if k in names}
    if domain is None:
        if flags == ["pp", "pp", "pp"] and np.allclose(bounds[:, 0], 0.0):
            domain = PeriodicBox(bounds[:, 1])
        else:
            domain = Box(bounds[:, 0], bounds[:, 1])
    return Packing(positions=pos, radii=data[:, pick["radius"]], domain=domain, units=units,
                   diameter=diameter, extras=extras,
                   metadata={"source": {"format": "lammps_dump", "path": str(path),
                                        "frame": frame}})


def load_packing(path: str | Path, *, box: tuple[float, float, float] | None = None,
                 units: str | None = None) -> Packing:
    """Read a packing from any supported file, chosen by its suffix.

    ``.csv`` -> :func:`read_packing`; ``.xyzd`` -> :func:`read_xyzd` (``box`` or the
    ``.nfo``); ``.dump``, ``.lammpstrj``, ``.lmp`` -> :func:`read_lammps_dump`. ``units``
    applies to the formats that do not record it (default ``"d"`` for xyzd, ``"m"`` for
    LAMMPS dumps).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return read_packing(path)
    if suffix == ".xyzd":
        return read_xyzd(path, box=box, units=units or "d")
    if suffix in (".dump", ".lammpstrj", ".lmp"):
        return read_lammps_dump(path, units=units or "m")
    raise InputError(f"{path}: unknown packing format {suffix!r} "
                     "(expected .csv, .xyzd, .dump or .lammpstrj)")
