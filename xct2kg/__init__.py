"""xct2kg: XCT volumes of bead packings -> grain centres -> Voronoi volumes -> kGamma statistics.

The whole chain in one call, as ``xct2kg analyse`` runs it::

    from xct2kg.analyse import analyse
    result = analyse("stack.tif", diameter="auto")   # an Analysis record
    print(result.summary["k"], result.summary["phi"])

The public entry points live in small modules that say what they do:

- :mod:`xct2kg.analyse` -- the chain: :func:`read_volume`, :func:`detect_stack`, :func:`analyse`
- :mod:`xct2kg.detect` -- grain detection, one module per stage (``xct2kg.detect.detect``)
- :mod:`xct2kg.packing` -- the :class:`~xct2kg.packing.Packing` record and its file formats
- :mod:`xct2kg.voronoi` -- Voronoi / Laguerre cell volumes with boundary flags
- :mod:`xct2kg.kgamma` -- kGamma pdfs, estimators, goodness of fit, bootstrap
- :mod:`xct2kg.report` -- figures and summary tables
- :mod:`xct2kg.cli` -- the ``xct2kg`` command

The names in ``_LAZY`` are re-exported lazily (PEP 562): importing the package has no side
effects and imports no heavy dependency; ``xct2kg.read_volume`` imports
:mod:`xct2kg.analyse` on first use. The functions ``analyse`` and ``detect`` are *not*
re-exported: ``xct2kg.analyse`` and ``xct2kg.detect`` are the submodules that define them
(import the submodule and the package attribute becomes the module, whatever a lazy hook
returned before), so they are ``xct2kg.analyse.analyse`` and ``xct2kg.detect.detect``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY = {
    "Analysis": "analyse",
    "read_volume": "analyse",
    "detect_stack": "analyse",
    "Detection": "detect",
    "detect_chunked": "detect",
    "Packing": "packing",
    "load_packing": "packing",
    "read_packing": "packing",
    "write_packing": "packing",
    "cell_volumes": "voronoi",
    "compute_stats": "report",
    "write_stats": "report",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
