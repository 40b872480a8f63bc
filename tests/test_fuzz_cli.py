"""Property-based fuzzing of the command line's inputs (issue 14, hypothesis).

Every generated input must end in one of two ways:

* exit 0 with sane output (a readable packing table with finite centres inside the volume's
  box, radii > 0; or ``cells.csv`` + ``summary.json`` with finite numbers), or
* exit 2 with exactly one line on stderr and nothing left behind (no output file, no
  ``.part`` temporary).

Anything else (a traceback, exit 1, two lines, a half-written file) fails the test. The
inputs: TIFF stacks for ``detect`` (dtypes, shapes, NaN/inf, constant and near-constant
volumes, tiny and huge diameters, truncated files, wrong ImageJ page counts, big-endian
data, not-a-TIFF), packing tables for ``stats`` (NaN, duplicates, overlaps, points outside
the domain, empty, negative radii) and their JSON sidecars (malformed JSON, unknown kinds,
negative or NaN lengths).

The default suite runs a bounded, derandomised number of examples (reproducible, about a
minute in all); ``-m slow`` runs many more (``FUZZ_SLOW_EXAMPLES``).
"""

from __future__ import annotations

import io
import json
import math
import tempfile
import warnings
from collections import Counter
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from xct2kg.cli import main

# derandomize: the same examples every run (reproducible CI); no deadline (a detection takes
# a second), no example database written into the repository
FAST = {"deadline": None, "derandomize": True, "database": None, "print_blob": True,
        "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large]}
FUZZ_SLOW_EXAMPLES = 300


COUNTS: Counter = Counter()  # (input kind, outcome) -> cases, printed at the end (-s)


@pytest.fixture(scope="module", autouse=True)
def _print_counts():
    yield
    print("\nfuzz cases per input kind and outcome:")
    for (kind, outcome), n in sorted(COUNTS.items()):
        print(f"  {kind:34s} {outcome:7s} {n}")


def run_cli(argv):
    """Run the CLI in-process; return (exit code, stdout, stderr). A traceback propagates.

    Warnings are added to stderr as the console would show them (one line each), so a
    warning before an error breaks the one-line contract here as it would for a user.
    """
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse errors
            rc = exc.code
    text = "".join(f"{w.filename}:{w.lineno}: {w.category.__name__}: {w.message}\n"
                   for w in caught) + err.getvalue()
    return rc, out.getvalue(), text


def leftovers(folder: Path, inputs) -> list[str]:
    """Files under ``folder`` that are not inputs (outputs or temporaries)."""
    keep = {Path(p).name for p in inputs}
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() and p.name not in keep)


def check_error_contract(rc, err, folder, inputs):
    assert rc in (0, 2), f"exit {rc}; stderr: {err}"
    if rc == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1, f"expected one error line, got {lines}"
        assert lines[0].startswith("xct2kg"), lines
        left = leftovers(folder, inputs)
        assert not left, f"exit 2 left files behind: {left}"
    return rc


# =========================================================================== TIFF stacks

DTYPES = ["u1", "u2", "<i2", "f4", "f8", ">u2", ">f4", ">i4", "c8", "?"]


def _balls(shape, d, seed):
    """Grey volume with a few balls of diameter d (a stack detection can succeed on)."""
    rng = np.random.default_rng(seed)
    z, y, x = np.indices(shape, dtype=np.float32)
    vol = np.zeros(shape, np.float32)
    n = max(1, int(np.prod(shape) / d**3 / 2))
    for c in rng.uniform(0, 1, (n, 3)) * np.array(shape):
        r2 = (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2
        vol = np.maximum(vol, np.clip(0.5 * d - np.sqrt(r2) + 0.5, 0, 1))
    return vol + rng.normal(0, 0.05, shape).astype(np.float32)


@st.composite
def stacks(draw):
    plausible = draw(st.integers(0, 2)) == 0  # a third: a stack detection can succeed on
    sizes = [24, 26] if plausible else [1, 2, 7, 8, 16, 24, 32]
    shape = tuple(draw(st.sampled_from(sizes)) for _ in range(3))
    dtype = np.dtype(draw(st.sampled_from(DTYPES[:7] if plausible else DTYPES)))
    content = draw(st.sampled_from(["balls"] if plausible else
                                   ["balls", "noise", "constant", "near_constant", "nan",
                                    "inf"]))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    if content == "balls":
        vol = _balls(shape, 8.0, seed)
    elif content == "noise":
        vol = rng.random(shape, dtype=np.float32)
    else:
        vol = np.full(shape, 0.5, np.float32)
        if content == "near_constant":
            vol.flat[rng.integers(vol.size)] = 0.75
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        lo, hi = max(info.min, 0), min(info.max, 40000)
        vol = np.round(lo + (hi - lo) * np.clip(vol, 0, 1)).astype(dtype)
    elif dtype.kind == "b":
        vol = vol > 0.5
    else:
        vol = vol.astype(dtype)
    if content in ("nan", "inf") and dtype.kind in "fc":
        idx = tuple(rng.integers(0, s) for s in shape)
        vol[idx] = np.nan if content == "nan" else -np.inf
    corrupt = draw(st.sampled_from(["none"] if plausible else
                                   ["none"] * 3 + ["truncate", "pages", "empty", "garbage"]))
    cut = draw(st.floats(0.05, 0.95))
    diameter = draw(st.sampled_from(["8", "auto"] if plausible else
                                    ["8", "auto", "3", "2.5", "1e6", "-4", "nan", "inf", "0",
                                     "eight"]))
    chunked = draw(st.booleans())
    if plausible and draw(st.booleans()) and dtype.kind == "f":  # one bad voxel, good stack
        vol.flat[rng.integers(vol.size)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        content = "balls+nonfinite"
    return {"vol": vol, "content": content, "corrupt": corrupt, "cut": cut,
            "diameter": diameter, "chunked": chunked}


def write_stack(case, path: Path):
    import tifffile

    vol = case["vol"]
    imagej = vol.dtype.kind in "uif" and vol.dtype.itemsize <= 4 and vol.dtype.kind != "i" \
        or vol.dtype == np.dtype("<i2")
    try:
        tifffile.imwrite(path, vol, imagej=imagej and vol.dtype.byteorder in "=<|")
    except (ValueError, TypeError):
        tifffile.imwrite(path, vol)
    raw = path.read_bytes()
    kind = case["corrupt"]
    if kind == "truncate":
        path.write_bytes(raw[:max(8, int(len(raw) * case["cut"]))])
    elif kind == "pages":
        # ImageJ header claims another number of slices (same digit count: offsets intact)
        text = raw.decode("latin-1")
        i = text.find("images=")
        if i >= 0:
            j = i + 7
            k = j
            while k < len(text) and text[k].isdigit():
                k += 1
            n = int(text[j:k])
            other = str(n + 1 if len(str(n + 1)) == k - j else max(n - 1, 1)).rjust(k - j, "0")
            path.write_bytes((text[:j] + other + text[k:]).encode("latin-1"))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(512))


def check_detect_case(case):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stack = tmp / "s.tif"
        write_stack(case, stack)
        out = tmp / "out" / "c.csv"
        argv = ["detect", stack, "--diameter", case["diameter"], "--out", out, "--quiet"]
        if case["chunked"]:
            argv += ["--chunk-slices", "12", "--scheduler", "synchronous"]
        rc, _, err = run_cli(argv)
        check_error_contract(rc, err, tmp, [stack])
        COUNTS[(f"stack {case['content']}/{case['corrupt']}", f"exit {rc}")] += 1
        if rc == 0:
            from xct2kg.packing import read_packing

            pk = read_packing(out)
            nz, ny, nx = case["vol"].shape
            assert np.all(np.isfinite(pk.positions)) and np.all(pk.radii > 0)
            hi = np.array([nx, ny, nz], float) - 0.5
            assert np.all((pk.positions >= -0.5) & (pk.positions <= hi))
            assert math.isfinite(pk.diameter) and pk.diameter > 0
            # a clean exit never comes from a volume that is not finite
            vol = case["vol"]
            assert vol.dtype.kind not in "fc" or np.all(np.isfinite(vol))


@settings(max_examples=30, **FAST)
@given(stacks())
def test_fuzz_detect_stacks(case):
    event(f"stack: {case['content']}, {case['corrupt']}")
    check_detect_case(case)


@pytest.mark.slow
@settings(max_examples=FUZZ_SLOW_EXAMPLES, **FAST)
@given(stacks())
def test_fuzz_detect_stacks_many(case):
    check_detect_case(case)


# =========================================================================== packing tables

@st.composite
def tables(draw):
    n = draw(st.sampled_from([0, 1, 2, 5, 40, 120]))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    L = 6.0
    kind = draw(st.sampled_from(["box", "periodic_box", "cylinder"]))
    pos = rng.uniform(0, L, (n, 3))
    if kind == "cylinder":  # inside the cylinder of radius L/2 about (L/2, L/2)
        rho, ang = 0.45 * L * np.sqrt(rng.random(n)), 2 * np.pi * rng.random(n)
        pos[:, 0], pos[:, 1] = L / 2 + rho * np.cos(ang), L / 2 + rho * np.sin(ang)
    rad = np.full(n, 0.3)
    flaw = draw(st.sampled_from(["none", "none", "nan", "inf", "duplicate", "overlap",
                                 "outside", "negative_radius", "zero_radius", "ragged",
                                 "text_cell", "no_header", "missing_column"]))
    if n and flaw in ("nan", "inf"):
        pos[rng.integers(n), rng.integers(3)] = np.nan if flaw == "nan" else np.inf
    elif n >= 2 and flaw == "duplicate":
        pos[1] = pos[0]
    elif n >= 2 and flaw == "overlap":
        pos[1] = pos[0] + 0.05
    elif n and flaw == "outside":
        pos[rng.integers(n)] = [L + 3.0, -2.0, 1.0]
    elif n and flaw == "negative_radius":
        rad[rng.integers(n)] = -0.3
    elif n and flaw == "zero_radius":
        rad[:] = 0.0
    return {"pos": pos, "rad": rad, "flaw": flaw, "kind": kind, "L": L,
            "sidecar": draw(sidecar_flaws())}


def sidecar_flaws():
    return st.sampled_from(["none", "none", "none", "malformed", "truncated", "unknown_kind",
                            "negative_length", "nan_length", "inf_length", "no_domain",
                            "wrong_format", "bad_units", "negative_diameter", "nan_diameter",
                            "list_not_object", "missing"])


def write_table_case(case, path: Path):
    pos, rad = case["pos"], case["rad"]
    flaw = case["flaw"]
    cols = ["x", "y", "z", "radius"]
    lines = [] if flaw == "no_header" else [",".join(cols if flaw != "missing_column"
                                                     else cols[:3])]
    for p, r in zip(pos, rad):
        row = [repr(float(v)) for v in p] + ([] if flaw == "missing_column"
                                             else [repr(float(r))])
        lines.append(",".join(row))
    if flaw == "ragged" and len(lines) > 1:
        lines[1] += ",7"
    if flaw == "text_cell" and len(lines) > 1:
        lines[1] = "a," + lines[1].split(",", 1)[1]
    path.write_text("\n".join(lines) + "\n")
    L = case["L"]
    if case["kind"] == "box":
        dom = {"kind": "box", "lower": [0.0, 0.0, 0.0], "upper": [L, L, L]}
    elif case["kind"] == "periodic_box":
        dom = {"kind": "periodic_box", "lengths": [L, L, L]}
    else:
        dom = {"kind": "cylinder", "center": [L / 2, L / 2], "radius": L / 2,
               "z_min": 0.0, "z_max": L}
    meta = {"format": "xct2kg.packing/1", "units": "mm", "domain": dom, "diameter": 0.6}
    s = case["sidecar"]
    key = {"box": "upper", "periodic_box": "lengths", "cylinder": "radius"}[case["kind"]]
    if s == "unknown_kind":
        dom["kind"] = "sphere"
    elif s in ("negative_length", "nan_length", "inf_length"):
        bad = {"negative_length": -L, "nan_length": float("nan"),
               "inf_length": float("inf")}[s]
        dom[key] = bad if key == "radius" else [bad, L, L]
    elif s == "no_domain":
        del meta["domain"]
    elif s == "wrong_format":
        meta["format"] = "xct2kg.packing/99"
    elif s == "bad_units":
        meta["units"] = "furlong"
    elif s == "negative_diameter":
        meta["diameter"] = -0.6
    elif s == "nan_diameter":
        meta["diameter"] = float("nan")
    side = path.with_suffix(".json")
    text = json.dumps(meta)  # writes NaN / Infinity tokens, as Python's json does
    if s == "list_not_object":
        text = json.dumps([meta])
    elif s == "malformed":
        text = text.replace(":", "=", 1)
    elif s == "truncated":
        text = text[: len(text) // 2]
    if s != "missing":
        side.write_text(text)
    return side


def check_stats_case(case):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        table = tmp / "p.csv"
        side = write_table_case(case, table)
        out = tmp / "stats"
        rc, _, err = run_cli(["stats", table, "--out", out, "--bootstrap", "20",
                                   "--quiet"])
        check_error_contract(rc, err, tmp, [table, side])
        COUNTS[(f"table {case['flaw']}", f"exit {rc}")] += 1
        COUNTS[(f"sidecar {case['sidecar']}", f"exit {rc}")] += 1
        clean = case["flaw"] in ("none", "overlap") and case["sidecar"] in ("none", "bad_units")
        if clean and len(case["pos"]) >= 40 and case["sidecar"] == "none":
            assert rc == 0, f"a clean table was refused: {err}"
        if rc == 0:
            summary = json.loads((out / "summary.json").read_text())
            assert (out / "cells.csv").exists()
            assert math.isfinite(summary["diameter"]) and summary["diameter"] > 0
            if summary["n_used"] < 2:  # a documented outcome: every cell near the boundary
                assert summary["k"] is None and "fewer than two" in summary["note"]
            else:  # k = inf (a JSON "inf") when every used cell has the same volume
                k = summary["k"]
                assert 0 < summary["phi"] < 1 and (k == "inf" or math.isfinite(k)), summary
            assert case["flaw"] not in ("nan", "inf", "negative_radius", "duplicate",
                                        "ragged", "text_cell", "no_header",
                                        "missing_column")
            assert case["sidecar"] not in ("malformed", "truncated", "unknown_kind",
                                           "negative_length", "nan_length", "inf_length",
                                           "no_domain", "wrong_format", "missing",
                                           "list_not_object", "nan_diameter",
                                           "negative_diameter")


@settings(max_examples=60, **FAST)
@given(tables())
def test_fuzz_stats_tables_and_sidecars(case):
    event(f"table: {case['flaw']}; sidecar: {case['sidecar']}")
    check_stats_case(case)


@pytest.mark.slow
@settings(max_examples=FUZZ_SLOW_EXAMPLES, **FAST)
@given(tables())
def test_fuzz_stats_tables_and_sidecars_many(case):
    check_stats_case(case)


def test_few_beads_in_a_box():
    """Found by this fuzzer: a bounded Voronoi of fewer beads than the reach kernel's
    neighbour count used to raise RuntimeError (a traceback, not exit 0/2)."""
    case = {"pos": np.array([[3.82177012, 1.61872028, 0.24584114],
                             [0.09916581, 4.87962144, 5.47653346],
                             [3.63981465, 4.37697937, 3.26174995],
                             [5.61043454, 4.89512132, 0.016431],
                             [5.14442566, 0.20151345, 4.37793268]]),
            "rad": np.full(5, 0.3), "flaw": "none", "kind": "box", "L": 6.0,
            "sidecar": "none"}
    check_stats_case(case)
