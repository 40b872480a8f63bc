"""xct2kg: XCT volumes of bead packings -> grain centres -> Voronoi volumes -> kGamma statistics.

The public entry points live in small modules that say what they do:

- :mod:`xct2kg.packing` -- the :class:`~xct2kg.packing.Packing` record and its file formats
- :mod:`xct2kg.voronoi` -- Voronoi / Laguerre cell volumes with boundary flags
- :mod:`xct2kg.kgamma` -- kGamma pdfs, estimators, goodness of fit, bootstrap
- :mod:`xct2kg.report` -- figures and summary tables
- :mod:`xct2kg.cli` -- the ``xct2kg`` command

Importing the package has no side effects and imports no heavy optional dependency.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
