"""The input of a :mod:`synthetic.dem` pour: parameters, initial beads, LAMMPS commands.

:class:`PourParams` (SI units unless said otherwise) and its checks, the frozen container
beads and the loose beads (positions in units of d), the LAMMPS data file and the setup
commands of the contact model (see the :mod:`synthetic.dem` docstring). The public names
are re-exported by :mod:`synthetic.dem`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xct2kg.errors import InputError


#: Bead volume in units of d^3.
VS = math.pi / 6.0
#: Largest friction coefficient accepted (the limit of LAMMPS's gran pair styles).
MAX_FRICTION = 1.0e4
_WALL_GAP = 0.02  # extra clearance (d) between inserted loose beads and the container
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
