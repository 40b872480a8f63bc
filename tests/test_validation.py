"""Input validation that does what it says (issue 14): non-finite voxels anywhere, constant
and near-constant volumes, non-finite levels, a bad FFT backend, NaN/inf in tables and
sidecars -- each an :class:`InputError`, one line and exit 2 on the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from xct2kg.detect import detect, detect_chunked, normalise, validate_volume
from xct2kg.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def good_volume(shape=(40, 40, 40), dtype=np.float32):
    rng = np.random.default_rng(0)
    return (rng.random(shape) > 0.5).astype(dtype) + rng.normal(0, 0.05, shape).astype(dtype)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_one_non_finite_voxel_anywhere_is_refused(bad):
    vol = good_volume()
    vol[17, 33, 5] = bad       # off every strided sample (the old check looked at those only)
    with pytest.raises(InputError, match="NaN or infinite.*17, 33, 5"):
        validate_volume(vol, 8.0)
    with pytest.raises(InputError, match="NaN or infinite"):
        detect(vol, 8.0)


def test_normalise_checks_every_voxel_also_with_given_levels():
    vol = good_volume()
    vol[3, 3, 3] = np.nan
    with pytest.raises(InputError, match="NaN or infinite"):
        normalise(vol, levels=(0.0, 1.0))
    big = good_volume(dtype=np.float64)
    big[5, 6, 7] = 1e300       # finite in float64, inf once normalised to float32
    with pytest.raises(InputError, match="float32"):
        normalise(big, levels=(0.0, 1.0))
    with pytest.raises(InputError, match="finite"):
        normalise(good_volume(), levels=(0.0, np.nan))


def test_chunked_refuses_nan_before_fitting():
    vol = good_volume((256, 24, 24))
    vol[1, 5, 5] = np.nan      # off the z stride (4) of the whole-volume level sample, and
    with pytest.raises(InputError, match="NaN or infinite"):  # the slabs get given levels
        detect_chunked(vol, 8.0, chunk_slices=16, scheduler="synchronous")


def test_detect_refuses_nan_off_the_histogram_sample():
    vol = good_volume((256, 256, 256))  # 16.8 M voxels: the histogram samples every 2nd
    vol[1, 1, 1] = np.nan
    with pytest.raises(InputError, match="NaN or infinite"):
        detect(vol, 8.0)


def test_constant_and_near_constant_volumes():
    with pytest.raises(InputError, match="constant"):
        validate_volume(np.full((16, 16, 16), 7, np.uint16))
    near = np.full((16, 16, 16), 7.0, np.float32)
    near[4, 4, 4] = 8.0        # one voxel of contrast: valid input, but no two phases
    validate_volume(near)
    with pytest.raises(InputError, match="constant|two-phase"):
        normalise(near)
    with pytest.raises(InputError, match="not numeric"):
        validate_volume(np.zeros((16, 16, 16), np.complex64))


def run_cli(*args, env=None, cwd=None):
    e = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "xct2kg", *map(str, args)], env=e, cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def assert_one_line_exit_2(r, match):
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], lines


def test_bad_fft_backend_env_one_line(tmp_path):
    import tifffile

    stack = tmp_path / "s.tif"
    tifffile.imwrite(stack, (good_volume() * 1000).astype(np.uint16))
    r = run_cli("detect", stack, "--diameter", "8", "--out", tmp_path / "c.csv", "--quiet",
                env={"XCT2KG_FFT_BACKEND": "fftpack"})
    assert_one_line_exit_2(r, "XCT2KG_FFT_BACKEND")
    assert not (tmp_path / "c.csv").exists()


def write_packing_files(tmp_path, rows, domain, header="x,y,z,radius"):
    table = tmp_path / "p.csv"
    table.write_text(header + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    (tmp_path / "p.json").write_text(json.dumps({"format": "xct2kg.packing/1", "units": "mm",
                                                 "domain": domain}))
    return table


@pytest.mark.parametrize("rows, domain, match", [
    ([], {"kind": "box", "lower": [0, 0, 0], "upper": [5, 5, 5]}, "at least 2 beads"),
    ([[1, 1, "nan", 0.3], [2, 2, 2, 0.3]], {"kind": "box", "lower": [0, 0, 0],
                                            "upper": [5, 5, 5]}, "NaN or infinite"),
    ([[1, 1, 1, 0.3], [2, 2, 2, 0.3]], {"kind": "periodic_box", "lengths": [5, float("nan"),
                                                                            5]}, "lengths"),
    ([[1, 1, 1, 0.3], [2, 2, 2, 0.3]], {"kind": "sphere", "radius": 3}, "unknown domain"),
    ([[1, 1, 1, -0.3], [2, 2, 2, 0.3]], {"kind": "periodic_box", "lengths": [5, 5, 5]},
     "radius"),
])
def test_bad_tables_and_sidecars_one_line(tmp_path, rows, domain, match, capsys):
    from xct2kg.cli import main

    table = write_packing_files(tmp_path, rows, domain)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning would be a second line on the console
        rc = main(["stats", str(table), "--out", str(tmp_path / "out"), "--quiet"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and match in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_empty_table_one_line_on_the_real_console(tmp_path):
    table = write_packing_files(tmp_path, [], {"kind": "box", "lower": [0, 0, 0],
                                               "upper": [5, 5, 5]})
    r = run_cli("stats", table, "--out", tmp_path / "out", "--quiet")
    assert_one_line_exit_2(r, "at least 2 beads")  # numpy's "no data" warning held back
    assert not (tmp_path / "out").exists()
