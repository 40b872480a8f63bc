"""Lubachevsky-Stillinger packings: event-driven MD of growing hard spheres.

The protocol follows Skoge, Donev, Stillinger & Torquato (2006): N frictionless hard spheres
of unit mass in a periodic cube, started by random sequential addition at a low packing
fraction with Maxwell velocities, grown at a constant rate while the velocities are rescaled
to the r.m.s. speed ``v_rms`` once per *cycle* (``events_per_cycle`` events per sphere), and
stopped when the reduced pressure ``p = PV / (N kT)`` of a cycle reaches a target (jamming),
at a target packing fraction, or on an event, collision or wall-clock budget.

Units (DESIGN.md section 5)
---------------------------
Inside the simulation lengths are in units of the box side (``L = 1``) and velocities are
rescaled to ``v_rms = 1`` (r.m.s. of the speed ``|v|``, so ``kT = v_rms**2 / 3`` with unit
mass). The growth rate ``G`` is the growth of the (mean) sphere *radius* per unit time in these
units, as in the Skoge-Donev code; the dimensionless rate is ``(dD/dt) / v_rms = 2 G``. Each
radius grows in proportion to itself, so polydisperse size ratios are preserved.

The output :class:`xct2kg.packing.Packing` is in units of the final *true* diameter ``d``: the
largest common scale factor of the radii at which no pair overlaps, so for monodisperse spheres
``d`` is exactly the minimum pair distance (for polydisperse spheres ``d`` is the mean true
diameter). Positions lie in the periodic box ``[0, L/d)^3``.

Example
-------
>>> res = lubachevsky_stillinger(1000, growth_rate=0.05, seed=1, events_per_cycle=10)
>>> res.stop_reason, round(res.phi, 2)                                   # doctest: +SKIP
('pressure', 0.61)
"""

from __future__ import annotations

import json
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xct2kg.errors import InputError
from xct2kg.io import atomic_path
from xct2kg.packing import Packing, PeriodicBox

from . import _ls_kernel as K

__all__ = ["LSResult", "LSSimulation", "lubachevsky_stillinger", "random_start",
           "carnahan_starling", "STOP_REASONS", "RSA_PHI_MAX"]

#: Stop reason per kernel status code, plus ``"wall_clock"`` (set from Python).
STOP_REASONS = {K.ST_CHUNK: "running", K.ST_PRESSURE: "pressure",
                K.ST_PHI: "packing_fraction", K.ST_EVENTS: "events",
                K.ST_COLLISIONS: "collisions", K.ST_BOX: "box_too_small"}

#: Highest initial packing fraction accepted for random sequential addition (the RSA
#: saturation limit is 0.384; close to it addition slows down without bound).
RSA_PHI_MAX = 0.35

#: No-overlap tolerance: min pair distance >= D (1 - OVERLAP_TOL) at every check.
OVERLAP_TOL = 1e-9

_CKPT_FORMAT = "xct2kg.ls-checkpoint/1"


def carnahan_starling(phi):
    """Carnahan-Starling reduced pressure ``p = (1 + phi + phi^2 - phi^3) / (1 - phi)^3``."""
    phi = np.asarray(phi, dtype=float)
    return (1 + phi + phi ** 2 - phi ** 3) / (1 - phi) ** 3


def _validate(n, growth_rate, phi_init, polydispersity, events_per_cycle, *, jam=True):
    if int(n) != n or n < 2:
        raise InputError(f"n must be an integer >= 2, got {n!r}")
    if not np.isfinite(growth_rate) or growth_rate < 0 or (jam and growth_rate == 0):
        raise InputError(f"growth rate must be a positive number to reach a jammed state, "
                         f"got {growth_rate!r}")
    if not (0 < phi_init <= RSA_PHI_MAX):
        raise InputError(f"initial packing fraction {phi_init!r} is out of range (0, "
                         f"{RSA_PHI_MAX}] for random sequential addition")
    if not (0 <= polydispersity < 0.5):
        raise InputError(f"polydispersity CV must be in [0, 0.5), got {polydispersity!r}")
    if int(events_per_cycle) != events_per_cycle or events_per_cycle < 1:
        raise InputError(f"events per cycle must be a positive integer, got "
                         f"{events_per_cycle!r}")


def random_start(n, seed, phi_init=0.1, polydispersity=0.0, v_rms=1.0, box=1.0):
    """Random sequential addition at ``phi_init`` plus Maxwell velocities.

    Parameters
    ----------
    n : int
        Number of spheres (>= 2).
    seed : int
        Seed of the :func:`numpy.random.default_rng` stream (radii, positions, velocities).
    phi_init : float
        Initial packing fraction, at most :data:`RSA_PHI_MAX`.
    polydispersity : float
        Coefficient of variation of the radii (log-normal; 0 for equal spheres), in [0, 0.5).
    v_rms : float
        r.m.s. speed ``sqrt(<|v|^2>)`` of the velocities (zero total momentum).
    box : float
        Box side; the returned lengths are in the same unit.

    Returns
    -------
    positions : (n, 3) ndarray
        Centres in ``[0, box)``.
    radii : (n,) ndarray
        Radii (box units) giving packing fraction ``phi_init``.
    velocities : (n, 3) ndarray
    """
    _validate(n, 1.0, phi_init, polydispersity, 1)
    n = int(n)
    rng = np.random.default_rng(seed)
    if polydispersity > 0:
        s2 = np.log1p(polydispersity ** 2)
        scale = rng.lognormal(-0.5 * s2, np.sqrt(s2), n)
    else:
        scale = np.ones(n)
    # radii so that sum(4/3 pi r^3) = phi box^3
    r = scale * (phi_init * box ** 3 / (4.0 / 3.0 * np.pi * np.sum(scale ** 3))) ** (1 / 3)
    if 2 * r.max() >= box:
        raise InputError(f"n = {n} is too small for this box: a sphere would touch its own "
                         f"periodic image")
    pos = np.empty((n, 3))
    placed, tries = 0, 0
    while placed < n:
        cand = rng.random((max(4 * (n - placed), 1024), 3)) * box
        placed, used = K.rsa(cand, r, float(box), pos, placed)
        tries += used
        if tries > 1000 * n + 100000:
            raise InputError(f"random sequential addition failed at phi {phi_init}: "
                             f"placed {placed} of {n} spheres")
    vel = rng.standard_normal((n, 3))
    vel -= vel.mean(axis=0)
    vel *= v_rms / np.sqrt(np.mean(np.sum(vel ** 2, axis=1)))
    return pos, r, vel


@dataclass(frozen=True)
class LSResult:
    """Outcome of :func:`lubachevsky_stillinger`.

    Attributes
    ----------
    packing : Packing
        Final packing in units of the true diameter (periodic box, ``diameter = 1``).
    stop_reason : str
        Which criterion fired: ``"pressure"``, ``"packing_fraction"``, ``"events"``,
        ``"collisions"``, ``"wall_clock"`` or ``"box_too_small"``.
    phi : float
        Packing fraction of the output packing (true diameter).
    pressure : float
        Reduced pressure ``PV/(N kT)`` of the last cycle.
    n_events, n_collisions, n_cycles : int
    wall_seconds : float
        Wall-clock seconds spent in :meth:`LSSimulation.run` (all sessions, with resumes).
    history : dict of ndarray
        Per cycle: ``phi``, ``pressure``, ``dt``, ``virial``, ``kT``, ``collisions``, ``time``.
    """

    packing: Packing
    stop_reason: str
    phi: float
    pressure: float
    n_events: int
    n_collisions: int
    n_cycles: int
    wall_seconds: float
    history: dict = field(repr=False)


class LSSimulation:
    """Growing hard spheres in a periodic cube, advanced by the numba event loop.

    Parameters
    ----------
    positions : (N, 3) array_like
        Centres in ``[0, box)`` (box units).
    radii : (N,) array_like
        Radii now (box units); no pair may overlap.
    velocities : (N, 3) array_like
    growth_rate : float
        ``G``: growth of the mean radius per unit time (box units); 0 for fixed spheres.
        Sphere ``i`` grows at ``G r_i / <r>``.
    box : float
        Box side ``L`` (default 1, the Skoge-Donev convention that ``G`` refers to).
    events_per_cycle : int
        Events (collisions, neighbour-list updates and stale-event checks) per sphere per
        cycle.
    rescale : bool
        Rescale velocities to ``v_rms`` after every cycle (the LS thermostat). With
        ``rescale=False`` and ``growth_rate=0`` the dynamics is exactly energy conserving.
    v_rms : float
        r.m.s. speed held by the rescaling.
    metadata : dict, optional
        Provenance carried into the output packing (e.g. the seed).
    """

    def __init__(self, positions, radii, velocities, growth_rate, *, box=1.0,
                 events_per_cycle=20, rescale=True, v_rms=1.0, metadata=None):
        self.pos = np.ascontiguousarray(positions, dtype=np.float64).copy()
        self.rad = np.ascontiguousarray(radii, dtype=np.float64).copy()
        self.vel = np.ascontiguousarray(velocities, dtype=np.float64).copy()
        n = self.pos.shape[0]
        if self.pos.shape != (n, 3) or self.vel.shape != (n, 3) or self.rad.shape != (n,):
            raise InputError("positions/velocities must be (N, 3) and radii (N,)")
        if n < 2:
            raise InputError(f"need at least 2 spheres, got {n}")
        if not np.isfinite(growth_rate) or growth_rate < 0:
            raise InputError(f"growth rate must be >= 0, got {growth_rate!r}")
        self.L = float(box)
        self.pos %= self.L
        self.growth_rate = float(growth_rate)
        self.gr = self.growth_rate * self.rad / self.rad.mean()
        self.events_per_cycle = int(events_per_cycle)
        self.rescale = bool(rescale)
        self.v_rms = float(v_rms)
        self.metadata = dict(metadata or {})
        self.counters = np.zeros(K.N_COUNTERS, np.int64)
        self.clock = np.zeros(1)
        self.wall_seconds = 0.0
        self.stop_reason = "running"
        self._log = [np.empty((0, K.N_LOG))]
        ratio = self.min_gap_ratio()
        if ratio < 1 - OVERLAP_TOL:
            raise InputError(f"initial configuration overlaps (min |r_ij|/(r_i+r_j) = {ratio})")

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(cls, n, growth_rate, seed, *, phi_init=0.1, polydispersity=0.0,
               events_per_cycle=20, rescale=True, v_rms=1.0):
        """Random sequential start at ``phi_init`` (see :func:`random_start`)."""
        _validate(n, growth_rate, phi_init, polydispersity, events_per_cycle, jam=False)
        pos, rad, vel = random_start(n, seed, phi_init, polydispersity, v_rms)
        meta = {"seed": seed, "phi_init": phi_init, "polydispersity": polydispersity}
        return cls(pos, rad, vel, growth_rate, events_per_cycle=events_per_cycle,
                   rescale=rescale, v_rms=v_rms, metadata=meta)

    # ------------------------------------------------------------------ observables
    @property
    def n(self) -> int:
        """Number of spheres."""
        return self.pos.shape[0]

    @property
    def phi(self) -> float:
        """Packing fraction with the simulated (nominal) radii."""
        return float(K._phi(self.rad, self.L))

    @property
    def time(self) -> float:
        """Simulated time since the start."""
        return float(self.clock[0])

    @property
    def n_events(self) -> int:
        return int(self.counters[K.C_EVENTS])

    @property
    def n_collisions(self) -> int:
        return int(self.counters[K.C_COLL])

    @property
    def n_cycles(self) -> int:
        return int(self.counters[K.C_CYCLES])

    @property
    def history(self) -> dict:
        """Per-cycle log: phi, pressure, dt, virial, kT, collisions, time."""
        log = np.concatenate(self._log)
        names = ["phi", "pressure", "dt", "virial", "kT", "collisions", "time"]
        return {k: log[:, i].copy() for i, k in enumerate(names)}

    @property
    def pressure(self) -> float:
        """Reduced pressure of the last cycle (nan before the first)."""
        h = self._log[-1]
        return float(h[-1, K.L_P]) if len(h) else float("nan")

    def mean_pressure(self, skip_cycles=0) -> float:
        """Reduced pressure from the virial summed over cycles ``skip_cycles..`` (fixed spheres).

        ``p = 1 + sum(virial) / (3 N sum(kT dt))``: the time average over the cycles.
        """
        h = self.history
        s = slice(int(skip_cycles), None)
        return float(1 + h["virial"][s].sum() / (3 * self.n * np.sum(h["kT"][s] * h["dt"][s])))

    def kinetic_energy(self) -> float:
        """Total kinetic energy (unit masses)."""
        return float(0.5 * np.sum(self.vel ** 2))

    def momentum(self) -> np.ndarray:
        """Total momentum (unit masses)."""
        return self.vel.sum(axis=0)

    def min_gap_ratio(self) -> float:
        """``min |r_ij| / (r_i + r_j)`` over all pairs (>= 1: no overlap)."""
        return float(K.min_gap_ratio(self.pos, self.rad, self.L))

    def set_growth_rate(self, growth_rate) -> None:
        """Change ``G`` (e.g. to 0 to equilibrate at fixed diameter) between runs."""
        self.growth_rate = float(growth_rate)
        self.gr = self.growth_rate * self.rad / self.rad.mean()

    # ------------------------------------------------------------------ running
    def run(self, *, pressure=1e12, phi=None, max_events=None, max_collisions=None,
            max_wall=None, checkpoint=None, checkpoint_interval=300.0, progress=False,
            max_cycles=None) -> str:
        """Advance until a stop criterion fires; return its name (also ``self.stop_reason``).

        Parameters
        ----------
        pressure : float or None
            Stop when a cycle's reduced pressure reaches this (None: never).
        phi : float or None
            Stop exactly at this packing fraction (needs ``growth_rate > 0``).
        max_events, max_collisions : int or None
            Budgets on the totals since the start (also across resumes), checked per cycle.
        max_wall : float or None
            Wall-clock seconds for this call, checked between chunks of cycles.
        max_cycles : int or None
            Stop after this many further cycles (reason ``"cycles"``).
        checkpoint : path-like or None
            Write the state here atomically every ``checkpoint_interval`` wall seconds and
            at the end; :meth:`load` resumes from it.
        progress : bool
            Show a tqdm bar (events) with phi and log10 p.
        """
        from tqdm.auto import tqdm

        if phi is not None and not (0 < phi < 1):
            raise InputError(f"target packing fraction must be in (0, 1), got {phi!r}")
        if phi is not None and self.growth_rate == 0 and phi > self.phi:
            raise InputError("a target packing fraction needs a growth rate > 0")
        p_t = float(pressure) if pressure else -1.0
        phi_t = float(phi) if phi else -1.0
        ev_t = int(max_events) if max_events else 0
        co_t = int(max_collisions) if max_collisions else 0
        t0 = _time.perf_counter()
        last_ckpt = t0
        chunk = 1
        cycles_left = int(max_cycles) if max_cycles else None
        bar = tqdm(total=ev_t or None, unit="ev", unit_scale=True, disable=not progress,
                   desc="LS", leave=False)
        bar.update(self.n_events)
        reason = "running"
        try:
            while True:
                ncyc = chunk if cycles_left is None else min(chunk, cycles_left)
                log = np.zeros((ncyc, K.N_LOG))
                e0 = self.n_events
                tc = _time.perf_counter()
                status, k = K.run(self.pos, self.vel, self.rad, self.gr, self.L,
                                  self.events_per_cycle, ncyc, self.rescale, self.v_rms,
                                  p_t, phi_t, ev_t, co_t, self.counters, self.clock, log)
                dt_chunk = _time.perf_counter() - tc
                self._log.append(log[:k])
                now = _time.perf_counter()
                bar.update(self.n_events - e0)
                if k:
                    p = log[k - 1, K.L_P]
                    bar.set_postfix(phi=f"{log[k - 1, K.L_PHI]:.4f}",
                                    log10p=f"{np.log10(p):.2f}" if p > 0 else "nan",
                                    refresh=False)
                if cycles_left is not None:
                    cycles_left -= k
                if status != K.ST_CHUNK:
                    reason = STOP_REASONS[status]
                elif cycles_left is not None and cycles_left <= 0:
                    reason = "cycles"
                elif max_wall is not None and now - t0 >= max_wall:
                    reason = "wall_clock"
                self.stop_reason = reason
                if checkpoint is not None and (reason != "running"
                                               or now - last_ckpt >= checkpoint_interval):
                    self.wall_seconds += now - t0
                    t0 = now
                    self.save(checkpoint)
                    last_ckpt = _time.perf_counter()
                if reason != "running":
                    break
                # aim at ~0.5 s per kernel call so the bar and the clock stay responsive
                per = dt_chunk / max(k, 1)
                chunk = int(min(max(0.5 / max(per, 1e-6), 1), 100000))
        finally:
            self.wall_seconds += _time.perf_counter() - t0
            bar.close()
        self.stop_reason = reason
        return reason

    # ------------------------------------------------------------------ checkpoints
    def save(self, path) -> None:
        """Write the full state atomically to ``path`` (an ``.npz``), after an overlap check.

        Raises
        ------
        RuntimeError
            If any pair overlaps by more than :data:`OVERLAP_TOL` (a kernel bug; never
            written to disk).
        """
        ratio = self.min_gap_ratio()
        if ratio < 1 - OVERLAP_TOL:
            raise RuntimeError(f"overlap detected: min |r_ij|/(r_i+r_j) = {ratio!r}")
        params = {"format": _CKPT_FORMAT, "growth_rate": self.growth_rate, "box": self.L,
                  "events_per_cycle": self.events_per_cycle, "rescale": self.rescale,
                  "v_rms": self.v_rms, "metadata": self.metadata,
                  "wall_seconds": self.wall_seconds, "stop_reason": self.stop_reason}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, pos=self.pos, vel=self.vel, rad=self.rad, gr=self.gr,
                         counters=self.counters, clock=self.clock,
                         log=np.concatenate(self._log), params=json.dumps(params))

    @classmethod
    def load(cls, path) -> "LSSimulation":
        """Resume from a checkpoint written by :meth:`save`; continues bit for bit."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot read checkpoint ({exc})") from None
        with z:
            params = json.loads(str(z["params"]))
            if params.get("format") != _CKPT_FORMAT:
                raise InputError(f"{path}: not an LS checkpoint")
            self = cls.__new__(cls)
            self.pos = z["pos"].copy()
            self.vel = z["vel"].copy()
            self.rad = z["rad"].copy()
            self.gr = z["gr"].copy()
            self.counters = z["counters"].copy()
            self.clock = z["clock"].copy()
            self._log = [z["log"].copy()]
        self.L = float(params["box"])
        self.growth_rate = float(params["growth_rate"])
        self.events_per_cycle = int(params["events_per_cycle"])
        self.rescale = bool(params["rescale"])
        self.v_rms = float(params["v_rms"])
        self.metadata = dict(params["metadata"])
        self.wall_seconds = float(params["wall_seconds"])
        self.stop_reason = params["stop_reason"]
        return self

    # ------------------------------------------------------------------ output
    def to_packing(self) -> Packing:
        """The current configuration as a :class:`Packing` in units of the true diameter.

        The radii are scaled by ``lam = min |r_ij| / (r_i + r_j)`` (the largest factor with
        no overlap; ``1 - O(1/p)`` for a jammed packing) and lengths divided by the mean true
        diameter ``d = 2 lam <r>``.
        """
        lam = self.min_gap_ratio()
        if not np.isfinite(lam):
            lam = 1.0
        d = 2 * lam * self.rad.mean()
        Lb = self.L / d
        pos = np.mod(self.pos / d, Lb)
        pos[pos >= Lb] = 0.0
        radii = self.rad * lam / d
        phi_true = float(4 / 3 * np.pi * np.sum(radii ** 3) / Lb ** 3)
        meta = dict(self.metadata)
        meta.update({
            "generator": "synthetic.ls (Lubachevsky-Stillinger)",
            "growth_rate": self.growth_rate,
            "growth_rate_units": "mean radius per unit time, box side 1, v_rms held",
            "events_per_cycle": self.events_per_cycle, "v_rms": self.v_rms,
            "rescale": self.rescale,
            "events": self.n_events, "collisions": self.n_collisions,
            "cycles": self.n_cycles, "time": self.time,
            "pressure": self.pressure, "stop_reason": self.stop_reason,
            "phi": phi_true, "phi_nominal": self.phi, "contact_scale": lam,
            "wall_seconds": round(self.wall_seconds, 3),
        })
        return Packing(pos, radii, PeriodicBox((Lb, Lb, Lb)), units="d", diameter=1.0,
                       metadata=meta)

    def result(self) -> LSResult:
        """Bundle the packing and the run statistics."""
        pk = self.to_packing()
        return LSResult(packing=pk, stop_reason=self.stop_reason, phi=pk.metadata["phi"],
                        pressure=self.pressure, n_events=self.n_events,
                        n_collisions=self.n_collisions, n_cycles=self.n_cycles,
                        wall_seconds=self.wall_seconds, history=self.history)


def lubachevsky_stillinger(n, growth_rate, seed, *, polydispersity=0.0, phi_init=0.1,
                           events_per_cycle=20, pressure=1e12, phi=None, max_events=None,
                           max_collisions=None, max_wall=None, v_rms=1.0, checkpoint=None,
                           checkpoint_interval=300.0, resume=False,
                           progress=False) -> LSResult:
    """Make a Lubachevsky-Stillinger packing (the paper's LS protocol).

    Parameters
    ----------
    n : int
        Number of spheres (>= 2).
    growth_rate : float
        ``G`` > 0: growth of the mean radius per unit time, box side 1, ``v_rms`` held
        (DESIGN.md section 5; the paper uses 2e-5 .. 0.5). Fast growth jams loose glasses.
    seed : int
        Seed of the random start (positions, radii, velocities).
    polydispersity : float
        Coefficient of variation of the radii, in [0, 0.5).
    phi_init : float
        Packing fraction of the random sequential start (<= :data:`RSA_PHI_MAX`).
    events_per_cycle : int
        Events per sphere between velocity rescalings (paper: 20).
    pressure : float or None
        Stop at this reduced pressure (paper: 1e12).
    phi, max_events, max_collisions, max_wall :
        Other stop criteria (see :meth:`LSSimulation.run`); the result says which fired.
    v_rms : float
        Held r.m.s. speed.
    checkpoint : path-like or None
        Checkpoint file (``.npz``), written every ``checkpoint_interval`` wall seconds.
    resume : bool
        Continue from ``checkpoint`` when it exists (the other set-up arguments are then
        taken from the checkpoint).
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    LSResult
    """
    _validate(n, growth_rate, phi_init, polydispersity, events_per_cycle)
    if pressure is not None and not (pressure > 1):
        raise InputError(f"target pressure must be > 1, got {pressure!r}")
    if resume and checkpoint is not None and Path(checkpoint).exists():
        sim = LSSimulation.load(checkpoint)
    else:
        sim = LSSimulation.random(n, growth_rate, seed, phi_init=phi_init,
                                  polydispersity=polydispersity,
                                  events_per_cycle=events_per_cycle, v_rms=v_rms)
    if sim.stop_reason not in ("pressure", "packing_fraction", "box_too_small"):
        # fresh, killed, or stopped on a budget: (continue to) run with this call's criteria
        sim.run(pressure=pressure, phi=phi, max_events=max_events,
                max_collisions=max_collisions, max_wall=max_wall, checkpoint=checkpoint,
                checkpoint_interval=checkpoint_interval, progress=progress)
    return sim.result()
