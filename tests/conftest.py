"""Shared fixtures and paths for the test suite."""

from pathlib import Path

import xct2kg

DATA = Path(xct2kg.__file__).parent / "data"
REFERENCE_XYZD = DATA / "baranau_ls_N10000.xyzd"
