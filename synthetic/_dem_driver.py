"""The pour driver of :mod:`synthetic.dem`: one LAMMPS instance, the chunked run, checkpoints.

:class:`_Driver` wraps LAMMPS; :func:`_pour` runs chunks until the kinetic energy has decayed,
checkpointing (``restart-STEP.bin`` + ``state.json``, committed by the atomic replace of
``state.json``) and resuming; :func:`_assemble` turns the final atoms into the
:class:`~xct2kg.packing.Packing` (metres). See the :mod:`synthetic.dem` docstring.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from pathlib import Path

import numpy as np

from xct2kg import __version__
from xct2kg.errors import InputError
from xct2kg.io import jsonable, read_json, write_json
from xct2kg.packing import Cylinder, Packing

from ._dem_geometry import interior_phi, interior_region, max_overlap
from ._dem_input import (PourParams, _lammps_setup_commands, _write_data, container_beads,
                         loose_beads)
from ._dem_lammps import load_lammps

_STATE_VERSION = 1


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
