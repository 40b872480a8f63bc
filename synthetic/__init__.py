"""synthetic: packings and tomograms with known truth (LS, DEM, renderer).

May import :mod:`xct2kg.packing` and :mod:`xct2kg.io`; :mod:`xct2kg` never imports this package
(except its command line).
"""
