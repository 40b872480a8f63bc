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

This module holds the entry points (:func:`pour`, :func:`pour_to_file`, :func:`sweep`); the
parts live in :mod:`synthetic._dem_input` (parameters, initial beads, LAMMPS commands),
:mod:`synthetic._dem_driver` (the run and its checkpoints) and :mod:`synthetic._dem_geometry`
(overlaps, interior phi), and every public name is importable from here.
"""

from __future__ import annotations

import itertools
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Sequence

from xct2kg.errors import InputError
from xct2kg.io import write_table
from xct2kg.packing import Packing, read_packing, sidecar_path, write_packing

from ._dem_driver import _pour
from ._dem_geometry import interior_phi, interior_region, max_overlap
from ._dem_input import VS, PourParams, container_beads, loose_beads
from ._dem_input import MAX_FRICTION, SORT_EVERY  # noqa: F401  (public constants, kept here)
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
