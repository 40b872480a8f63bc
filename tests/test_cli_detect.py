"""``xct2kg detect`` / ``analyse`` / ``demo``: files, formats, bad input (exit 2, nothing
written)."""

import numpy as np
import pytest
import tifffile

from xct2kg.cli import main
from xct2kg.io import read_table
from xct2kg.packing import read_packing

from ._common import reference_touching


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A 64^3 uint16 stack of the LS packing at d = 16, blur 1, SNR 10, with truth."""
    from synthetic.render import Imaging, plan_render, write_stack

    pk = reference_touching()
    dmin = pk.diameter
    lo = np.array([1.3, 0.4, 2.2])
    plan = plan_render(pk, voxels_per_diameter=16.0, crop=(lo, lo + 64 * dmin / 16.0))
    path = tmp_path_factory.mktemp("stack") / "s.tif"
    write_stack(plan, path, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=5,
                progress=False)
    return path, plan


def run_cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_detect_writes_packing_table(stack, tmp_path, capsys):
    path, plan = stack
    out = tmp_path / "c.csv"
    lab = tmp_path / "labels.tif"
    rc, stdout, _ = run_cli(["detect", path, "--diameter", "16", "--out", out, "--quiet",
                             "--labels", lab], capsys)
    assert rc == 0, stdout
    pk = read_packing(out)
    labels = tifffile.imread(lab)
    assert labels.shape == (64, 64, 64) and labels.max() == pk.n
    zyx = np.rint(pk.positions[:, ::-1]).astype(int)
    np.testing.assert_array_equal(labels[tuple(zyx.T)], np.arange(1, pk.n + 1))
    assert pk.units == "voxel" and pk.domain.kind == "box"
    assert pk.diameter == pytest.approx(16.0, rel=2e-3)
    assert {"score", "flag", "residual"} <= set(pk.extras)
    # centres against the truth (x, y, z voxels) for grains well inside
    truth = plan.centres_zyx[:, ::-1]
    from scipy.spatial import cKDTree

    dd, _ = cKDTree(pk.positions).query(truth)
    inside = np.all((truth > 16) & (truth < 64 - 16 - 1), axis=1)
    assert inside.sum() > 5 and dd[inside].max() < 0.1


def test_detect_crop_and_folder(stack, tmp_path, capsys):
    path, _ = stack
    full = tmp_path / "full.csv"
    run_cli(["detect", path, "--diameter", "16", "--out", full, "--quiet"], capsys)
    # the same stack as a folder of 2-D slices
    folder = tmp_path / "slices"
    folder.mkdir()
    vol = tifffile.imread(path)
    for z in range(vol.shape[0]):
        tifffile.imwrite(folder / f"slice_{z:04d}.tif", vol[z])
    fold = tmp_path / "fold.csv"
    rc, _, err = run_cli(["detect", folder, "--diameter", "16", "--out", fold, "--quiet"], capsys)
    assert rc == 0, err
    a, b = read_table(full), read_table(fold)
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-9)
    # a crop: coordinates stay those of the full stack
    crop = tmp_path / "crop.csv"
    rc, _, err = run_cli(["detect", path, "--diameter", "16", "--crop", "0:64,0:64,8:64",
                          "--out", crop, "--quiet"], capsys)
    assert rc == 0, err
    pk = read_packing(crop)
    assert pk.domain.lower[0] == pytest.approx(7.5) and pk.positions[:, 0].min() > 7.5


def test_analyse_outputs(stack, tmp_path, capsys):
    path, _ = stack
    out = tmp_path / "an"
    rc, stdout, err = run_cli(["analyse", path, "--diameter", "auto", "--out", out, "--quiet",
                               "--margin", "1", "--bootstrap", "50"], capsys)
    assert rc == 0, err
    names = {p.name for p in out.iterdir()}
    assert {"centres.csv", "centres.json", "cells.csv", "summary.json", "volume_pdf.png",
            "collapse.png", "slices.png"} <= names
    c = read_table(out / "centres.csv")
    cells_x = np.loadtxt(out / "cells.csv", delimiter=",", skiprows=1, usecols=1,
                         dtype=np.float64)
    np.testing.assert_array_equal(c["x"], cells_x)           # same rows, same order
    assert '"k"' in stdout


def _bad_files(tmp_path):
    txt = tmp_path / "notatiff.tif"
    txt.write_text("hello, this is not a TIFF\n")
    good = tmp_path / "good.tif"
    rng = np.random.default_rng(0)
    tifffile.imwrite(good, (rng.random((40, 40, 40)) * 1000).astype(np.uint16))
    trunc = tmp_path / "trunc.tif"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    flat = tmp_path / "flat.tif"
    tifffile.imwrite(flat, (rng.random((64, 64)) * 1000).astype(np.uint16))
    const = tmp_path / "const.tif"
    tifffile.imwrite(const, np.full((40, 40, 40), 7, np.uint16))
    slab = np.zeros((48, 48, 48), np.float32)
    slab[:, :, 24:] = 1
    slab += rng.normal(0, 0.05, slab.shape).astype(np.float32)
    nograins = tmp_path / "nograins.tif"
    tifffile.imwrite(nograins, slab)
    return {"txt": txt, "good": good, "trunc": trunc, "flat": flat, "const": const,
            "nograins": nograins}


@pytest.mark.parametrize("case,diam,msg", [
    ("txt", "10", "TIFF"),
    ("trunc", "10", ""),
    ("flat", "10", "2-D"),
    ("const", "10", "constant"),
    ("good", "2", "below 3"),
    ("good", "20", "third"),
    ("good", "big", "number of voxels"),
    ("nograins", "10", "no grains"),
    ("missing", "10", "no such file"),
])
@pytest.mark.parametrize("command", ["detect", "analyse"])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, case, diam, msg, command):
    files = _bad_files(tmp_path)
    src = files.get(case, tmp_path / "missing.tif")
    out = tmp_path / ("res.csv" if command == "detect" else "resdir")
    rc, stdout, err = run_cli([command, src, "--diameter", diam, "--out", out, "--quiet"],
                              capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"xct2kg {command}: error:"), err
    assert msg in lines[0]
    assert not out.exists() and not list(tmp_path.glob(".res*"))


def test_demo_small(tmp_path, capsys):
    out = tmp_path / "demo"
    rc, stdout, err = run_cli(["demo", "--out", out, "--n", "150", "--quiet"], capsys)
    assert rc == 0, err
    assert "k = " in stdout and "centre error: 3-D RMS" in stdout
    import json

    res = json.loads((out / "demo.json").read_text())
    assert res["found"] == res["needed"] and res["false_positives"] == 0
    assert res["rms_centre_error_d"] < 0.005
    assert (out / "analysis" / "cells.csv").exists() and (out / "stack.tif").exists()
