"""DEM packings poured into a rough cylinder, on LAMMPS (GRANULAR package).

The paper's DEM (DESIGN.md section 1): ``n`` equal beads of diameter ``d = 3 mm`` and mass
``0.003 kg`` are inserted loosely (packing fraction ``initial_phi = 0.25``) into a cylinder of
inner section ``container_diameter = 22 d`` with a rough boundary, and sediment under gravity
until the kinetic energy has fallen below ``ke_tol = 1e-8`` of its peak.

Contact model (``pair_style granular``, the same model for the backstop walls through
``fix wall/gran granular``):

- Hertz normal force ``F_n = k_n xi^(3/2)`` with ``k_n = 1.9e7 N m^-3/2``. LAMMPS writes the
  Hertz force as ``Kn sqrt(R_eff xi) xi``; for equal beads ``R_eff = d/4``, so
  ``Kn = k_n / sqrt(d/4)`` (and likewise ``Kt = k_t / sqrt(d/4)``, ``k_t = 5.6e6``).
- Mindlin tangential history spring (``tangential mindlin``), Coulomb limit ``mu F_n``
  (``mu = friction``, 0 .. 1e4).
- Visco-elastic normal damping ``gamma_n m_eff sqrt(R_eff xi) v_n`` (``damping viscoelastic``)
  and viscous tangential damping ``gamma_t / gamma_n`` times the normal one;
  ``limit_damping`` (no attractive normal force). With the default ``gamma_n = 3e7 /(m s)``
  a head-on collision of two beads has restitution 0.73, 0.62, 0.49 and 0.45 at impact speeds
  0.01, 0.1, 1 and 2 m/s (measured with LAMMPS 2025.7.22).
- Stokes drag on the loose beads: force ``-m * stokes * v`` (``fix viscous``) and torque
  ``-(m * stokes * d^2 / 3) * omega`` (``fix viscous/sphere``: the Stokes ratio
  ``pi eta d^3 / (3 pi eta d)``). Without the rotational drag loose beads keep spinning and the
  kinetic energy stalls near 1e-6 of its peak. ``stokes`` is a rate in 1/s; the terminal speed
  is ``gravity / stokes``.
- ``dt = 8e-6 s``. The paper's mass with d = 3 mm implies a density of 2.1e5 kg/m^3, about 85x
  glass; it is what makes this time step resolve a collision (~33 steps). The defaults keep
  the paper's values; to model another material scale ``mass``, ``kn``, ``kt`` and ``dt``
  together (the collision time goes as ``(m^2 / (k_n^2 v))^(1/5)``).

Container (all in units of d, axis along z through x = y = 0):

- a random floor layer of frozen beads with centres at ``z = 0.5`` (random sequential
  addition in the disc ``r <= R_in - 0.5``), and rings of frozen beads with centres at radius
  ``R_in + 0.5`` (``R_in = container_diameter / 2``) every 1 d in height, random phase per
  ring, from ``z = 0.5`` to above the fill height: the rough wall;
- smooth frictional backstop walls behind them (``fix wall/gran``): the plane ``z = 0`` and
  the cylinder ``r = R_in + 1``.

Units: LAMMPS runs in SI and the returned :class:`~xct2kg.packing.Packing` is in **metres**
(``units = "m"``, ``diameter = d``). Its domain is the smallest upright cylinder about the
axis that holds every returned bead centre: radius = the wall rings' centre radius
``R_in + 0.5 d``, ``z_min`` = the floor beads' centres (``0.5 d``), ``z_max`` = the top of the
highest loose bead. Wall beads above ``z_max`` are not returned. ``xct2kg stats`` with its
default 2 d margin then uses ``r < R_in - 1.5 d``, ``z > 2.5 d``, ``z < z_max - 2 d``; the
interior of :func:`interior_region` (``r < R_in - 2 d``, ``z > 3 d``, 2 d from the rough
surfaces) is ``--margin 2.5`` radially.

Restart and resume: with a ``workdir``, LAMMPS appends its log to ``workdir/log.lammps`` and a
checkpoint (``restart-STEP.bin`` + ``state.json``) is written every ``checkpoint_every``
chunks, on Ctrl-C and at the end: the LAMMPS restart goes to a new file named by its step,
then ``state.json`` (replaced atomically) names it -- that replace is the commit -- and only
then are older restart files removed, so a kill at any instant leaves a ``state.json`` and
the restart file of the same step (issue 14: with one ``restart.bin`` replaced before the
state, a kill between the two resumed with a state one checkpoint older than the atoms).
Calling :func:`pour` again with the same parameters and ``workdir`` resumes from the
checkpoint; every chunk is its own LAMMPS ``run`` (neighbour lists rebuilt at each chunk
boundary), so a resumed run reproduces the uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from xct2kg import __version__
from xct2kg.errors import InputError
from xct2kg.io import jsonable, read_json, write_json, write_table
from xct2kg.packing import Cylinder, Packing, read_packing, sidecar_path, write_packing

from ._dem_lammps import LammpsUnavailable, load_lammps

__all__ = [
    "PourParams",
    "pour",
    "pour_to_file",
    "workdir_for",
    "sweep",
    "interior_region",
    "interior_phi",
    "max_overlap",
    "container_beads",
    "loose_beads",
    "LammpsUnavailable",
    "VS",
]

#: Bead volume in units of d^3.
VS = math.pi / 6.0
#: Largest friction coefficient accepted (the limit of LAMMPS's gran pair styles).
MAX_FRICTION = 1.0e4
_WALL_GAP = 0.02  # extra clearance (d) between inserted loose beads and the container
_STATE_VERSION = 1
SORT_EVERY = 1000


@dataclass(frozen=True)
class PourParams:
    """All parameters of a pour (SI units unless said otherwise).

    Attributes
    ----------
    n : int
        Number of loose beads.
    friction : float
        Coulomb friction coefficient ``mu`` (bead-bead and bead-wall), 0 .. 1e4.
    gravity : float
        Gravitational acceleration, m/s^2.
    stokes : float
        Stokes drag rate, 1/s: force ``-m stokes v``, torque ``-(m stokes d^2/3) omega``.
    seed : int
        Seed of the container roughness and of the initial positions.
    diameter : float
        Bead diameter d, m.
    mass : float
        Bead mass, kg.
    kn, kt : float
        Hertz normal and tangential stiffness ``k_n``, ``k_t`` of ``F = k xi^(3/2)``,
        N m^-3/2 (LAMMPS's ``Kn = kn / sqrt(d/4)``).
    gamma_n, gamma_t : float
        LAMMPS hertz/history normal and tangential damping, 1/(m s).
    dt : float
        Time step, s.
    container_diameter : float
        Inner diameter of the rough wall (its beads' inner surface), in d.
    fill_height : float or None
        Top of the insertion region above the backstop floor, in d; None: the height that
        holds ``n`` beads at ``initial_phi`` above the floor layer (at least 3 d).
    initial_phi : float
        Packing fraction of the loose beads in the fill region (above the floor layer).
    ke_tol : float
        Stop when the kinetic energy (translational + rotational) of the loose beads is
        below ``ke_tol`` times its peak.
    max_steps : int
        Step budget.
    chunk : int
        Steps per LAMMPS ``run`` between checks of the stop criterion.
    checkpoint_every : int
        Chunks between checkpoints (with a ``workdir``).
    skin : float
        Neighbour skin, in d.
    """

    n: int
    friction: float
    gravity: float = 9.81
    stokes: float = 10.0
    seed: int = 0
    diameter: float = 3.0e-3
    mass: float = 3.0e-3
    kn: float = 1.9e7
    kt: float = 5.6e6
    gamma_n: float = 3.0e7
    gamma_t: float = 1.5e7
    dt: float = 8.0e-6
    container_diameter: float = 22.0
    fill_height: float | None = None
    initial_phi: float = 0.25
    ke_tol: float = 1.0e-8
    max_steps: int = 400_000
    chunk: int = 2000
    checkpoint_every: int = 10
    skin: float = 0.3

    # Parameters that may change between a checkpoint and its resumption.
    _RESUMABLE = ("ke_tol", "max_steps", "checkpoint_every")

    def __post_init__(self):
        _validate(self)

    def physics(self) -> dict:
        """Parameters that define the trajectory (all but those a resume may change)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in self._RESUMABLE}

    # -------------------------------------------------------------- derived geometry (d)
    @property
    def inner_radius(self) -> float:
        """Radius of the rough wall's inner surface, in d."""
        return 0.5 * self.container_diameter

    @property
    def ring_radius(self) -> float:
        """Centre radius of the wall-ring beads, in d."""
        return self.inner_radius + 0.5

    @property
    def backstop_radius(self) -> float:
        """Radius of the smooth backstop cylinder, in d."""
        return self.inner_radius + 1.0

    @property
    def floor_top(self) -> float:
        """Top of the floor layer (floor bead centres at 0.5 d), in d."""
        return 1.0

    @property
    def height(self) -> float:
        """Fill height in d: given, or the height holding n beads at initial_phi (>= 3 d)."""
        if self.fill_height is not None:
            return float(self.fill_height)
        h = self.floor_top + self.n * VS / (self.initial_phi * math.pi * self.inner_radius**2)
        return max(h, self.floor_top + 2.0)


def _validate(p: PourParams) -> None:
    if isinstance(p.n, bool) or not isinstance(p.n, (int, np.integer)) or p.n <= 0:
        raise InputError(f"n must be a positive integer number of beads, got {p.n!r}")
    for name in ("friction", "gravity", "stokes", "diameter", "mass", "kn", "kt", "gamma_n",
                 "gamma_t", "dt", "container_diameter", "initial_phi", "ke_tol", "skin"):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not math.isfinite(v):
            raise InputError(f"{name} must be a finite number, got {v!r}")
    if p.friction < 0 or p.friction > MAX_FRICTION:
        raise InputError(f"friction must be in 0 .. {MAX_FRICTION:g}, got {p.friction!r}")
    for name in ("gravity", "diameter", "mass", "kn", "kt", "dt", "ke_tol", "skin"):
        if getattr(p, name) <= 0:
            raise InputError(f"{name} must be positive, got {getattr(p, name)!r}")
    for name in ("stokes", "gamma_n", "gamma_t"):
        if getattr(p, name) < 0:
            raise InputError(f"{name} must be >= 0, got {getattr(p, name)!r}")
    if p.container_diameter < 3:
        raise InputError(f"container_diameter must be at least 3 bead diameters, got "
                         f"{p.container_diameter!r}")
    if not 0 < p.initial_phi <= 0.35:
        raise InputError(f"initial_phi must be in (0, 0.35] (a loose pour), got {p.initial_phi!r}")
    for name in ("max_steps", "chunk", "checkpoint_every"):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise InputError(f"{name} must be a positive integer, got {v!r}")
    if isinstance(p.seed, bool) or not isinstance(p.seed, (int, np.integer)) or p.seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {p.seed!r}")
    if p.fill_height is not None:
        h = p.fill_height
        if isinstance(h, bool) or not isinstance(h, (int, float, np.integer, np.floating)) \
                or not math.isfinite(h):
            raise InputError(f"fill_height must be a finite number of bead diameters, got {h!r}")
        cap = p.initial_phi * math.pi * p.inner_radius**2 * (h - p.floor_top) / VS
        if h < p.floor_top + 2.0 or cap < p.n:
            raise InputError(
                f"a fill height of {h:g} d cannot hold {p.n} beads at the initial packing "
                f"fraction {p.initial_phi:g} in a {p.container_diameter:g} d cylinder (holds "
                f"{max(int(cap), 0)}; needs at least "
                f"{p.floor_top + p.n * VS / (p.initial_phi * math.pi * p.inner_radius**2):.4g} d)")


# ------------------------------------------------------------------------ initial state

def _ring_count(radius: float) -> int:
    """Beads per ring at centre radius ``radius`` (d) with chord spacing >= 1 d."""
    return max(3, int(math.floor(math.pi / math.asin(min(1.0, 0.5 / radius)))))


def _rsa_disc(rng: np.random.Generator, radius: float, attempts: int) -> np.ndarray:
    """Random sequential addition of unit-diameter discs with centres in a disc (d units)."""
    cell = 1.0
    grid: dict[tuple[int, int], list[int]] = {}
    pts: list[tuple[float, float]] = []
    batch = 4096
    done = 0
    while done < attempts:
        m = min(batch, attempts - done)
        done += m
        r = radius * np.sqrt(rng.random(m))
        t = 2.0 * math.pi * rng.random(m)
        for x, y in zip((r * np.cos(t)).tolist(), (r * np.sin(t)).tolist()):
            i, j = int(math.floor(x / cell)), int(math.floor(y / cell))
            ok = True
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    for k in grid.get((i + di, j + dj), ()):
                        px, py = pts[k]
                        if (px - x) ** 2 + (py - y) ** 2 < 1.0:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                grid.setdefault((i, j), []).append(len(pts))
                pts.append((x, y))
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def container_beads(params: PourParams) -> np.ndarray:
    """Centres of the frozen wall beads, in d: floor layer then rings.

    Parameters
    ----------
    params : PourParams

    Returns
    -------
    (M, 3) float64
        Columns x, y, z in bead diameters. Deterministic for a given ``params.seed``.
    """
    rng = np.random.default_rng([params.seed, 1])
    floor_r = params.ring_radius - 1.0
    floor = _rsa_disc(rng, floor_r, attempts=int(60 * floor_r**2) + 200)
    floor = np.column_stack([floor, np.full(len(floor), 0.5)])
    R = params.ring_radius
    m = _ring_count(R)
    nrings = int(math.ceil(params.height + 1.0 - 0.5)) + 1
    rings = []
    for k in range(nrings):
        phase = 2.0 * math.pi * rng.random()
        t = phase + 2.0 * math.pi * np.arange(m) / m
        rings.append(np.column_stack([R * np.cos(t), R * np.sin(t), np.full(m, 0.5 + k)]))
    return np.concatenate([floor] + rings, axis=0)


def loose_beads(params: PourParams) -> np.ndarray:
    """Initial centres of the loose beads, in d: a jittered random subset of a cubic lattice.

    The fill region is ``r <= R_in - 0.5 - gap``, ``floor_top + 0.5 + gap <= z <= H - 0.5``;
    beads are at least 1.02 d apart, so nothing overlaps at the start.

    Returns
    -------
    (n, 3) float64
        Columns x, y, z in bead diameters, deterministic for a given ``params.seed``.

    Raises
    ------
    InputError
        The fill region cannot hold ``n`` non-overlapping beads.
    """
    rng = np.random.default_rng([params.seed, 2])
    n = params.n
    rmax = params.inner_radius - 0.5 - _WALL_GAP
    zlo = params.floor_top + 0.5 + _WALL_GAP
    zhi = params.height - 0.5
    if rmax <= 0 or zhi <= zlo:
        raise InputError("the fill region is too small for one bead")
    a = (VS / params.initial_phi) ** (1.0 / 3.0)
    amin = 1.02
    while True:
        j = 0.5 * (a - amin)
        xs = np.arange(-rmax + j, rmax - j + 1e-12, a)
        xs = xs - xs.mean()
        zs = np.arange(zlo + j, zhi - j + 1e-12, a)
        X, Y, Z = np.meshgrid(xs, xs, zs, indexing="ij")
        keep = np.hypot(X, Y) <= rmax - math.sqrt(2.0) * j
        sites = np.column_stack([X[keep], Y[keep], Z[keep]])
        if len(sites) >= n:
            break
        if a <= amin + 1e-9:
            raise InputError(f"the fill region ({params.height:g} d high, "
                             f"{params.container_diameter:g} d wide) cannot hold {n} beads")
        a = max(amin, a * 0.97)
    pick = rng.choice(len(sites), size=n, replace=False)
    pick.sort()
    pos = sites[pick] + rng.uniform(-j, j, size=(n, 3))
    # Keep the jittered point inside the region radially (the lattice already leaves room).
    return pos


def _write_data(path: Path, params: PourParams, loose: np.ndarray, wall: np.ndarray) -> None:
    d = params.diameter
    rho = params.mass / (VS * d**3)
    lo = -(params.backstop_radius + 1.0) * d
    hi = (params.backstop_radius + 1.0) * d
    ztop = (max(params.height, float(wall[:, 2].max())) + 2.0) * d
    lines = ["xct2kg DEM pour: type 1 loose beads, type 2 frozen wall beads", "",
             f"{len(loose) + len(wall)} atoms", "2 atom types", "",
             f"{lo!r} {hi!r} xlo xhi", f"{lo!r} {hi!r} ylo yhi", f"{-d!r} {ztop!r} zlo zhi", "",
             "Atoms # sphere", ""]
    k = 1
    for typ, arr in ((1, loose), (2, wall)):
        for x, y, z in (arr * d).tolist():
            lines.append(f"{k} {typ} {d!r} {rho!r} {x!r} {y!r} {z!r}")
            k += 1
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------ LAMMPS driver

def _lammps_setup_commands(p: PourParams, fresh: bool, data: Path | None) -> list[str]:
    d = p.diameter
    s = math.sqrt(d / 4.0)
    Kn, Kt = p.kn / s, p.kt / s
    xt = p.gamma_t / p.gamma_n if p.gamma_n > 0 else 0.0
    model = (f"hertz {Kn!r} {p.gamma_n!r} tangential mindlin {Kt!r} {xt!r} "
             f"{float(p.friction)!r} damping viscoelastic limit_damping")
    # An explicit contact cutoff (= d for equal beads): after read_restart LAMMPS otherwise
    # takes 0, bins the box as one cell and orders the neighbour lists differently.
    pair_model = f"{model} cutoff {d!r}"
    cmds = []
    if fresh:
        cmds += ["units si", "atom_style sphere", "atom_modify map array", "boundary f f f",
                 "comm_modify vel yes", f'read_data "{data}"',
                 "pair_style granular", f"pair_coeff * * {pair_model}",
                 "group loose type 1", "group wall type 2"]
    else:
        # pair_style and its contact history come from the restart file; the coefficients
        # (with the explicit cutoff) are given again so that a resumed run uses exactly the
        # model of a fresh one.
        cmds += ["comm_modify vel yes", f"pair_coeff * * {pair_model}"]
    cmds += [
        # Atom sorting set explicitly in both paths, so fresh and resumed runs agree.
        f"atom_modify sort {SORT_EVERY} 0.0",
        f"timestep {p.dt!r}",
        f"neighbor {p.skin * d!r} bin",
        "neigh_modify delay 0 every 1 check yes exclude type 2 2",
        "fix frz wall freeze",
        "fix integ loose nve/sphere",
        f"fix grav loose gravity {float(p.gravity)!r} vector 0 0 -1",
        f"fix floor loose wall/gran granular {model} zplane 0.0 NULL",
        f"fix side loose wall/gran granular {model} zcylinder {p.backstop_radius * d!r}",
    ]
    if p.stokes > 0:
        cmds += [f"fix drag loose viscous {p.mass * p.stokes!r}",
                 f"fix rdrag loose viscous/sphere {p.mass * p.stokes * d * d / 3.0!r}"]
    cmds += ["compute ket loose ke", "compute ker loose erotate/sphere",
             "thermo_style custom step atoms c_ket c_ker cpu",
             "thermo_modify lost error norm no flush yes", f"thermo {p.chunk}"]
    return cmds


class _Driver:
    """One LAMMPS instance for one pour (fresh, or read from a checkpoint)."""

    def __init__(self, params: PourParams, work: Path, resume: str | None):
        """``resume``: the restart file (name in ``work``) to continue from, or None."""
        lammps = load_lammps()
        self.p = params
        self.work = work
        # Serial on purpose: pair granular has no OpenMP variant in the wheel, and on 2 cores
        # one serial process per packing (see sweep) beat 2 MPI ranks (issue 4: 88 % of the
        # loop in communication).
        args = ["-nocite", "-log", "none", "-screen", "none"]
        self.lmp = lammps.lammps(cmdargs=args)
        from lammps.constants import LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR
        self._scalar = (LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR)
        self.lmp.command(f'log "{work / "log.lammps"}" append')
        if resume:
            self.lmp.command(f'read_restart "{work / resume}"')
            cmds = _lammps_setup_commands(params, fresh=False, data=None)
        else:
            data = work / "pour.data"
            _write_data(data, params, loose_beads(params), container_beads(params))
            cmds = _lammps_setup_commands(params, fresh=True, data=data)
        for c in cmds:
            self.lmp.command(c)
        self.time_lammps = 0.0

    @property
    def step(self) -> int:
        return int(self.lmp.extract_global("ntimestep"))

    def run(self, nsteps: int) -> None:
        t0 = time.perf_counter()
        try:
            self.lmp.command(f"run {int(nsteps)}")
        finally:
            self.time_lammps += time.perf_counter() - t0

    def kinetic_energy(self) -> tuple[float, float]:
        st, ty = self._scalar
        return (float(self.lmp.extract_compute("ket", st, ty)),
                float(self.lmp.extract_compute("ker", st, ty)))

    def write_restart(self) -> str:
        """Write ``restart-STEP.bin`` (via a temporary file); return its name."""
        name = f"restart-{self.step}.bin"
        tmp = self.work / f"{name}.part"
        self.lmp.command(f'write_restart "{tmp}"')
        os.replace(tmp, self.work / name)
        return name

    def atoms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ids, types, positions, radii) sorted by id (copies)."""
        nat = self.lmp.extract_setting("nlocal")
        ids = np.array(self.lmp.numpy.extract_atom("id")[:nat], dtype=np.int64)
        typ = np.array(self.lmp.numpy.extract_atom("type")[:nat], dtype=np.int64)
        x = np.array(self.lmp.numpy.extract_atom("x")[:nat], dtype=np.float64)
        r = np.array(self.lmp.numpy.extract_atom("radius")[:nat], dtype=np.float64)
        o = np.argsort(ids)
        return ids[o], typ[o], x[o], r[o]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.lmp.close()


def _ke_bar(progress, decades: float, initial_step: int):
    from tqdm.auto import tqdm

    return tqdm(total=decades, disable=(None if progress is None else not progress),
                desc="DEM pour", unit="decade",
                bar_format="{desc}: {percentage:3.0f}%|{bar}| log10 KE drop {n:.2f}/"
                           "{total:.0f} [{elapsed}<{remaining}{postfix}]")


def _save_state(work: Path, state: dict) -> None:
    write_json(work / "state.json", state)


def _checkpoint(drv: _Driver, state: dict) -> None:
    state["restart"] = drv.write_restart()
    state["steps"] = drv.step
    _save_state(drv.work, state)  # the commit: state.json now names the new restart file
    _remove_restarts(drv.work, keep=state["restart"])


def _remove_restarts(work: Path, keep: str | None = None) -> None:
    for f in work.glob("restart*.bin*"):
        if f.name != keep:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()


def pour(n: int, friction: float, gravity: float = 9.81, stokes: float = 10.0, seed: int = 0,
         *, workdir: str | os.PathLike | None = None, resume: bool = True,
         progress: bool | None = None, **kwargs) -> Packing:
    """Pour ``n`` beads into the rough cylinder and let them settle under gravity (LAMMPS).

    Parameters
    ----------
    n : int
        Number of loose beads (the paper: 9614).
    friction : float
        Coulomb friction coefficient mu, 0 .. 1e4 (bead-bead and bead-wall).
    gravity : float
        Gravitational acceleration, m/s^2 (the paper: 1 .. 10).
    stokes : float
        Stokes drag rate, 1/s (see the module docstring).
    seed : int
        Seed of the container roughness and the initial positions; LAMMPS itself draws no
        random numbers, so the same seed gives the same packing, bit for bit, with the same
        LAMMPS build.
    workdir : path-like, optional
        Directory for ``log.lammps``, the checkpoint (``restart-STEP.bin``, ``state.json``) and the
        LAMMPS data file. None: a temporary directory, removed afterwards (no resume).
    resume : bool
        Resume from a checkpoint found in ``workdir`` (its physical parameters must match);
        False: start afresh, discarding it.
    progress : bool or None
        tqdm bar on the decades of kinetic-energy decay; None: only on a terminal.
    **kwargs
        Further :class:`PourParams` fields (``diameter`` in m, ``mass`` in kg, ``kn``, ``kt``,
        ``gamma_n``, ``gamma_t``, ``dt`` in s, ``container_diameter`` and ``fill_height`` in d,
        ``initial_phi``, ``ke_tol``, ``max_steps``, ``chunk``, ``checkpoint_every``, ``skin``).

    Returns
    -------
    Packing
        In metres, cylinder domain (module docstring), loose beads first (``id`` 1..n) then
        the wall beads kept (``wall`` True). ``metadata["dem"]`` holds the stop reason
        (``"ke"`` or ``"max_steps"``), steps, kinetic energies, the largest overlap in d,
        contacts per bead, interior packing fraction (None when the pour is too shallow or
        narrow to have an interior 2 d from its boundary), and timings; ``metadata["source"]`` the
        parameters and the LAMMPS version.

    Raises
    ------
    InputError
        Bad parameters (non-positive ``n``, negative friction, a fill height that cannot hold
        ``n`` beads, ...), or a ``workdir`` checkpoint made with other parameters.
    LammpsUnavailable
        The LAMMPS Python module cannot be loaded (an :class:`InputError` too).
    KeyboardInterrupt
        Ctrl-C: takes effect at the end of the current chunk, after a checkpoint (with a
        ``workdir``); nothing else is written.
    """
    params = PourParams(n=n, friction=friction, gravity=gravity, stokes=stokes, seed=seed,
                        **kwargs)
    load_lammps()
    t_start, cpu_start = time.perf_counter(), time.process_time()
    if workdir is None:
        tmp = Path(tempfile.mkdtemp(prefix="xct2kg-dem-"))
        try:
            return _pour(params, tmp, resume=False, progress=progress,
                         t_start=t_start, cpu_start=cpu_start, keep=False)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    return _pour(params, work, resume=resume, progress=progress, t_start=t_start,
                 cpu_start=cpu_start, keep=True)


def _load_state(work: Path, params: PourParams) -> dict | None:
    sp = work / "state.json"
    if not sp.exists():
        return None
    state = read_json(sp)
    if not (work / state.get("restart", "restart.bin")).exists():
        return None
    if state.get("state_version") != _STATE_VERSION:
        raise InputError(f"{sp}: checkpoint of an unknown version; remove {work} or pass "
                         f"resume=False")
    if state.get("physics") != jsonable(params.physics()):
        diff = sorted(k for k, v in jsonable(params.physics()).items()
                      if state.get("physics", {}).get(k) != v)
        raise InputError(f"{work} holds a checkpoint of a pour with other parameters "
                         f"({', '.join(diff)}); use another directory or start afresh")
    return state


def _pour(params: PourParams, work: Path, *, resume: bool, progress, t_start: float,
          cpu_start: float, keep: bool) -> Packing:
    state = _load_state(work, params) if resume else None
    if state is None:
        _remove_restarts(work)
        for name in ("state.json", "log.lammps"):
            with contextlib.suppress(FileNotFoundError):
                (work / name).unlink()
        state = {"state_version": _STATE_VERSION, "physics": jsonable(params.physics()),
                 "steps": 0, "ke_peak": 0.0, "history": [], "reason": None, "resumes": 0,
                 "time_lammps_s": 0.0, "cpu_s": 0.0, "version": __version__}
        fresh = True
    else:
        state["resumes"] = int(state.get("resumes", 0)) + 1
        fresh = False
    cpu_before = float(state.get("cpu_s", 0.0))
    time_lammps_before = float(state.get("time_lammps_s", 0.0))
    drv = _Driver(params, work, resume=None if fresh else state.get("restart", "restart.bin"))
    decades = -math.log10(params.ke_tol)
    bar = _ke_bar(progress, decades, drv.step)
    chunks = 0
    reason = None

    def update_bar(ke):
        peak = state["ke_peak"]
        if peak > 0 and ke > 0:
            bar.n = min(decades, max(0.0, math.log10(peak / ke)))
        bar.set_postfix_str(f"step {drv.step}, KE {ke:.3g} J", refresh=False)
        bar.refresh()

    def stop_reason(ke):
        if state["ke_peak"] > 0 and ke < params.ke_tol * state["ke_peak"]:
            return "ke"
        if drv.step >= params.max_steps:
            return "max_steps"
        return None

    def record_times():
        state["time_lammps_s"] = time_lammps_before + drv.time_lammps
        state["cpu_s"] = cpu_before + (time.process_time() - cpu_start)

    try:
        if not fresh and state["history"]:
            last = state["history"][-1]
            if int(last[0]) == drv.step:
                reason = stop_reason(float(last[1]) + float(last[2]))
                update_bar(float(last[1]) + float(last[2]))
        while reason is None:
            nrun = min(params.chunk, params.max_steps - drv.step)
            if nrun <= 0:  # a checkpoint already past a smaller budget
                reason = "max_steps"
                break
            drv.run(nrun)
            chunks += 1
            ket, ker = drv.kinetic_energy()
            ke = ket + ker
            state["ke_peak"] = max(float(state["ke_peak"]), ke)
            state["history"].append([drv.step, ket, ker])
            update_bar(ke)
            reason = stop_reason(ke)
            if keep and reason is None and chunks % params.checkpoint_every == 0:
                record_times()
                _checkpoint(drv, state)
        state["reason"] = reason
        record_times()
        if keep:
            _checkpoint(drv, state)
        ids, typ, x, r = drv.atoms()
        lammps_version = int(drv.lmp.version())
    except KeyboardInterrupt:
        if keep:
            with contextlib.suppress(Exception):
                record_times()
                _checkpoint(drv, state)
        raise
    finally:
        bar.close()
        drv.close()
    return _assemble(params, state, ids, typ, x, r, lammps_version,
                     time_total=time.perf_counter() - t_start)


# ------------------------------------------------------------------------ result

def max_overlap(positions: np.ndarray, diameter: float, wall: np.ndarray | None = None,
                backstop_radius: float | None = None) -> tuple[float, float, int]:
    """Largest bead-bead (and bead-backstop) overlap, in units of ``diameter``.

    Parameters
    ----------
    positions : (N, 3) array
        Bead centres (any length unit; ``diameter`` in the same unit).
    diameter : float
        Bead diameter.
    wall : (N,) bool, optional
        Frozen beads; wall-wall pairs are ignored (they never interact).
    backstop_radius : float, optional
        Radius of the smooth cylinder about the z axis (and the floor plane z = 0) that loose
        beads also touch.

    Returns
    -------
    max_overlap : float
        Largest ``(d - distance) / d`` over contacts (0 if none).
    mean_overlap : float
        Mean overlap over contacts, in d.
    n_contacts : int
        Number of bead-bead contacts.
    """
    from scipy.spatial import cKDTree

    pos = np.asarray(positions, dtype=np.float64)
    wall = np.zeros(len(pos), bool) if wall is None else np.asarray(wall, bool)
    pairs = cKDTree(pos).query_pairs(diameter, output_type="ndarray")
    if len(pairs):
        pairs = pairs[~(wall[pairs[:, 0]] & wall[pairs[:, 1]])]
    dist = (np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1) if len(pairs)
            else np.zeros(0))
    ov = (diameter - dist) / diameter
    extra = []
    if backstop_radius is not None:
        loose = pos[~wall]
        extra.append((np.hypot(loose[:, 0], loose[:, 1]) + 0.5 * diameter - backstop_radius)
                     / diameter)
        extra.append((0.5 * diameter - loose[:, 2]) / diameter)
    mx = max([float(ov.max()) if len(ov) else 0.0] + [float(e.max()) for e in extra if len(e)])
    return max(mx, 0.0), float(ov.mean()) if len(ov) else 0.0, int(len(ov))


def _assemble(params, state, ids, typ, x, r, lammps_version, time_total) -> Packing:
    d = params.diameter
    loose = typ == 1
    if np.any(~np.isfinite(x)):
        raise RuntimeError("LAMMPS returned non-finite positions: the pour blew up")
    z_top = float(x[loose, 2].max()) + 0.5 * d
    keep = loose | (x[:, 2] <= z_top)
    ov_max, ov_mean, ncont = max_overlap(x[keep], d, wall=~loose[keep],
                                         backstop_radius=params.backstop_radius * d)
    pos = x[keep]
    rho = np.hypot(pos[:, 0], pos[:, 1])
    domain = Cylinder((0.0, 0.0), float(rho.max()), float(pos[:, 2].min()), z_top)
    hist = state["history"]
    ke_final = float(hist[-1][1] + hist[-1][2]) if hist else 0.0
    peak = float(state["ke_peak"])
    geometry = {"inner_radius": params.inner_radius * d, "ring_radius": params.ring_radius * d,
                "backstop_radius": params.backstop_radius * d, "floor_top": params.floor_top * d,
                "fill_height": params.height * d, "surface": z_top}
    loose_pos = x[loose]
    dem = {
        "stop_reason": state["reason"],
        "settled": state["reason"] == "ke",
        "steps": int(hist[-1][0]) if hist else int(state["steps"]),
        "simulated_time_s": (int(hist[-1][0]) if hist else 0) * params.dt,
        "ke_final_J": ke_final, "ke_peak_J": peak,
        "ke_ratio": ke_final / peak if peak > 0 else None,
        "ke_tol": params.ke_tol,
        "ke_history": [[int(s), float(a), float(b)] for s, a, b in hist],
        "max_overlap_d": ov_max, "mean_overlap_d": ov_mean,
        "contacts_per_loose_bead": 2.0 * ncont / max(int(loose.sum()), 1),
        "n_loose": int(loose.sum()), "n_wall": int((~loose & keep).sum()),
        "n_wall_dropped": int((~keep).sum()),
        "max_loose_radius_d": float(np.hypot(loose_pos[:, 0], loose_pos[:, 1]).max() / d),
        "geometry_m": geometry,
        "time_lammps_s": float(state["time_lammps_s"]), "cpu_s": float(state["cpu_s"]),
        "wall_time_s_this_call": float(time_total), "resumes": int(state.get("resumes", 0)),
    }
    pk = Packing(positions=pos, radii=r[keep], domain=domain, units="m", diameter=d,
                 wall=~loose[keep], extras={"id": ids[keep]},
                 metadata={"seed": int(params.seed),
                           "source": {"generator": "synthetic.dem.pour", "engine": "LAMMPS",
                                      "lammps_version": lammps_version,
                                      "pair_style": "granular hertz + tangential mindlin, "
                                                    "damping viscoelastic, limit_damping",
                                      "params": jsonable(dataclasses.asdict(params)),
                                      "Kn_lammps": params.kn / math.sqrt(d / 4),
                                      "Kt_lammps": params.kt / math.sqrt(d / 4)},
                           "dem": dem})
    try:
        region = interior_region(pk)
    except InputError:  # too shallow or too narrow for an interior 2 d from the boundary
        dem["interior"], dem["phi_interior"] = None, None
    else:
        dem["interior"] = region
        dem["phi_interior"] = float(interior_phi(pk, region=region))
    return pk


# ------------------------------------------------------------------------ interior phi

def interior_region(packing: Packing, margin: float = 2.0) -> dict:
    """Interior region of a poured packing: ``margin`` d away from the rough surfaces.

    Parameters
    ----------
    packing : Packing
        From :func:`pour` (uses ``metadata["dem"]["geometry_m"]``), or any packing with a
        :class:`~xct2kg.packing.Cylinder` domain (then its radius, ``z_min`` and ``z_max``).
    margin : float
        Distance in bead diameters from the wall's inner surface, the floor layer's top and
        the free surface (top of the highest loose bead).

    Returns
    -------
    dict
        ``radius``, ``z_min``, ``z_max`` in packing units (for the paper's pour: r < 9 d,
        z > 3 d, z < top - 2 d).
    """
    d = packing.diameter or packing.min_pair_distance()
    geo = packing.metadata.get("dem", {}).get("geometry_m")
    if geo is not None:
        scale = {"m": 1.0, "mm": 1e3}.get(packing.units, None)
        if scale is None:
            raise InputError(f"DEM geometry is in metres; packing units are {packing.units!r}")
        r_in, z0, z1 = (geo["inner_radius"] * scale, geo["floor_top"] * scale,
                        geo["surface"] * scale)
    elif isinstance(packing.domain, Cylinder):
        r_in, z0, z1 = packing.domain.radius, packing.domain.z_min, packing.domain.z_max
    else:
        raise InputError("interior_region needs a cylinder packing")
    region = {"radius": r_in - margin * d, "z_min": z0 + margin * d, "z_max": z1 - margin * d,
              "margin_d": float(margin)}
    if region["radius"] <= 0 or region["z_max"] <= region["z_min"]:
        raise InputError(f"the packing has no interior {margin:g} d away from its boundary")
    return region


def _unit_ball_points(m: int = 20) -> np.ndarray:
    h = 2.0 / m
    g = -1.0 + h * (np.arange(m) + 0.5)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    return P[np.einsum("ij,ij->i", P, P) <= 1.0]


def interior_phi(packing: Packing, margin: float = 2.0, region: dict | None = None) -> float:
    """Solid volume fraction of the interior cylinder region (spheres cut by its surface).

    Beads wholly inside count ``pi d^3/6``; beads cut by the region's surface count the
    fraction of a fixed midpoint grid of 4,224 points in the ball that lies inside (error per
    cut bead below 1e-2 of its volume, so below 1e-3 in phi for the paper's pour).

    Parameters
    ----------
    packing : Packing
    margin : float
        See :func:`interior_region` (ignored when ``region`` is given).
    region : dict, optional
        ``radius``, ``z_min``, ``z_max`` in packing units.

    Returns
    -------
    float
    """
    reg = region or interior_region(packing, margin)
    R, z0, z1 = reg["radius"], reg["z_min"], reg["z_max"]
    pos, rad = packing.positions, packing.radii
    rho = np.hypot(pos[:, 0], pos[:, 1])
    inside = (rho + rad <= R) & (pos[:, 2] - rad >= z0) & (pos[:, 2] + rad <= z1)
    outside = (rho - rad >= R) | (pos[:, 2] + rad <= z0) | (pos[:, 2] - rad >= z1)
    cut = ~inside & ~outside
    vol = float(np.sum(4.0 / 3.0 * math.pi * rad[inside] ** 3))
    if cut.any():
        P = _unit_ball_points()
        for c, rr in zip(pos[cut], rad[cut]):
            q = c + rr * P
            f = np.mean((np.hypot(q[:, 0], q[:, 1]) < R) & (q[:, 2] > z0) & (q[:, 2] < z1))
            vol += f * 4.0 / 3.0 * math.pi * rr**3
    return float(vol / (math.pi * R**2 * (z1 - z0)))


# ------------------------------------------------------------------------ files and sweeps

def workdir_for(out: str | os.PathLike) -> Path:
    """The LAMMPS working directory kept beside an output table: ``NAME.csv`` -> ``NAME.dem/``."""
    out = Path(out)
    return out.with_suffix(".dem")


def pour_to_file(out: str | os.PathLike, n: int, friction: float, *, resume: bool = True,
                 **kwargs) -> Packing:
    """Run :func:`pour` with its log and checkpoint in ``NAME.dem/`` and write ``NAME.csv``.

    Parameters
    ----------
    out : path-like
        Output packing table; its JSON sidecar is written beside it, both atomically and only
        when the pour finishes (a Ctrl-C leaves no partial output, only the checkpoint).
    n, friction, resume, **kwargs
        As for :func:`pour`.

    Returns
    -------
    Packing
    """
    out = Path(out)
    if out.suffix.lower() != ".csv":
        raise InputError(f"the output must be a .csv packing table, got {out}")
    pk = pour(n, friction, workdir=workdir_for(out), resume=resume, **kwargs)
    write_packing(pk, out)
    return pk


def _sweep_job(out: str, n: int, friction: float, kwargs: dict) -> dict:
    pk = pour_to_file(out, n, friction, progress=False, **kwargs)
    return _summary_row(out, pk)


def _summary_row(out, pk: Packing) -> dict:
    dem = pk.metadata["dem"]
    prm = pk.metadata["source"]["params"]
    return {"file": str(Path(out).name), "n": prm["n"], "friction": prm["friction"],
            "gravity": prm["gravity"], "seed": prm["seed"], "stop_reason": dem["stop_reason"],
            "steps": dem["steps"], "phi_interior": dem["phi_interior"],
            "max_overlap_d": dem["max_overlap_d"],
            "contacts_per_loose_bead": dem["contacts_per_loose_bead"],
            "cpu_s": dem["cpu_s"], "time_lammps_s": dem["time_lammps_s"]}


def sweep(out_dir: str | os.PathLike, n: int, frictions: Sequence[float],
          gravities: Sequence[float] = (9.81,), seeds: Sequence[int] = (0,), *,
          max_workers: int | None = None, progress: bool | None = None,
          **kwargs) -> list[dict]:
    """Pour one packing per (friction, gravity, seed), one process each, in parallel.

    Each packing is ``out_dir/dem_n{n}_mu{mu}_g{g}_s{seed}.csv`` with its LAMMPS log and
    checkpoint in the ``.dem/`` directory beside it; finished packings are reused, killed
    ones resume. ``out_dir/sweep.csv`` gets one row per packing.

    Parameters
    ----------
    out_dir : path-like
    n : int
        Loose beads per packing.
    frictions, gravities, seeds : sequences
        The grid (all combinations).
    max_workers : int, optional
        Processes at once; default ``os.cpu_count()``.
    progress : bool or None
        A tqdm bar over finished packings.
    **kwargs
        Further :func:`pour` parameters, common to all.

    Returns
    -------
    list of dict
        One row per packing: friction, gravity, seed, stop reason, steps, interior phi,
        largest overlap (d), contacts per bead, CPU seconds.
    """
    import concurrent.futures as cf
    import multiprocessing as mp
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    grid = list(itertools.product(frictions, gravities, seeds))
    for mu, g, s in grid:  # validate everything before starting any process
        PourParams(n=n, friction=mu, gravity=g, seed=s, **kwargs)
    load_lammps()
    rows: dict[int, dict] = {}
    jobs = {}
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=max_workers or os.cpu_count() or 1,
                                mp_context=ctx) as ex:
        try:
            for i, (mu, g, s) in enumerate(grid):
                out = out_dir / f"dem_n{n}_mu{mu:g}_g{g:g}_s{s}.csv"
                if out.exists() and sidecar_path(out).exists():
                    rows[i] = _summary_row(out, read_packing(out))
                    continue
                jobs[ex.submit(_sweep_job, str(out), n, mu,
                               dict(kwargs, gravity=g, seed=s))] = i
            with tqdm(total=len(grid), initial=len(rows), desc="DEM sweep", unit="packing",
                      disable=(None if progress is None else not progress)) as bar:
                for fut in cf.as_completed(jobs):
                    rows[jobs[fut]] = fut.result()
                    bar.update(1)
        except BaseException:
            for fut in jobs:
                fut.cancel()
            raise
    table = [rows[i] for i in range(len(grid))]
    write_table(out_dir / "sweep.csv", {k: [r[k] for r in table] for k in table[0]})
    return table
