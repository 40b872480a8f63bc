"""Loading the LAMMPS Python module (the PyPI ``lammps`` wheel) without LD_LIBRARY_PATH.

The wheel's ``liblammps.so`` links ``libmpi.so.12``, which the ``mpich`` wheel installs into
the environment's ``lib/`` -- a directory the dynamic loader does not search. We preload it
with :mod:`ctypes` (``RTLD_GLOBAL``) before ``import lammps``. ``OMP_WAIT_POLICY`` defaults
to ``PASSIVE`` here because the OpenMP styles busy-wait and crawl on a loaded machine.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

from xct2kg.errors import InputError

__all__ = ["LammpsUnavailable", "load_lammps", "INSTALL_HINT"]

INSTALL_HINT = "install it with: pip install 'lammps[mpi]'"


class LammpsUnavailable(InputError, ImportError):
    """The ``lammps`` Python module cannot be imported or cannot start.

    An :class:`~xct2kg.errors.InputError` (the CLI prints one line and exits 2) and an
    :class:`ImportError` (so tests can skip on it).
    """


_MODULE = None


def _mpi_candidates() -> list[Path]:
    prefixes = [Path(sys.prefix), Path(sys.base_prefix), Path(sys.exec_prefix)]
    out = []
    for p in prefixes:
        for sub in ("lib", "lib64"):
            out.append(p / sub / "libmpi.so.12")
    return out


def load_lammps():
    """Import and return the :mod:`lammps` module, preloading ``libmpi.so.12`` if needed.

    Returns
    -------
    module
        The :mod:`lammps` package.

    Raises
    ------
    LammpsUnavailable
        The package is missing, or its shared library cannot be loaded.
    """
    global _MODULE
    if _MODULE is not None:
        return _MODULE
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for cand in _mpi_candidates():
        if cand.exists():
            try:
                ctypes.CDLL(str(cand), mode=ctypes.RTLD_GLOBAL)
            except OSError:
                continue
            break
    try:
        import lammps  # noqa: PLC0415 - heavy, optional import
    except Exception as exc:
        raise LammpsUnavailable(f"the LAMMPS Python module is not importable ({exc}); "
                                f"{INSTALL_HINT}") from None
    try:
        probe = lammps.lammps(cmdargs=["-nocite", "-log", "none", "-screen", "none"])
        missing = [p for p in ("GRANULAR",) if p not in probe.installed_packages]
        probe.close()
    except Exception as exc:
        raise LammpsUnavailable(f"the LAMMPS library cannot start ({exc}); "
                                f"{INSTALL_HINT}") from None
    if missing:
        raise LammpsUnavailable(f"this LAMMPS build lacks the {', '.join(missing)} package; "
                                f"{INSTALL_HINT}")
    _MODULE = lammps
    return lammps
