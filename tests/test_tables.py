"""Foreign bead tables (trackpy, Avizo/Amira, Dragonfly, Fiji, spam), tables without a sidecar,
and their bad-input contract (one line, exit 2)."""

import json

import numpy as np
import pytest

from xct2kg.cli import main
from xct2kg.errors import InputError
from xct2kg.packing import Box, Cylinder, PeriodicBox
from xct2kg.tables import (
    detect_preset,
    open_packing,
    parse_domain,
    parse_length,
    read_bead_table,
    sniff_delimiter,
)

# Three beads, written by hand in each tool's column layout. Centres (x, y, z) and the
# equivalent-sphere radius each table encodes (its own units).
XYZ = np.array([[33.20, 40.51, 12.03], [41.87, 40.02, 12.55], [37.61, 47.30, 13.10]])
R = np.array([4.1, 3.9, 4.0])
VOL = 4.0 / 3.0 * np.pi * R**3

TRACKPY = """,z,y,x,mass,size,signal,raw_mass,ep,frame
0,12.03,40.51,33.20,5321.4,3.21,88.1,10234.0,0.012,0
1,12.55,40.02,41.87,5102.9,3.18,85.7,10011.0,0.013,0
2,13.10,47.30,37.61,5488.0,3.25,90.2,10410.0,0.011,0
"""

FIJI_HEADER = (" ,Volume (micron^3),Surface (micron^2),Nb of obj. voxels,Nb of surf. voxels,"
               "IntDen,Mean,StdDev,Median,Min,Max,X,Y,Z,Mean dist. to surf. (micron),"
               "SD dist. to surf. (micron),Median dist. to surf. (micron),XM,YM,ZM,BX,BY,BZ,"
               "B-width,B-height,B-depth")


def _fiji():
    rows = [FIJI_HEADER]
    for i, ((x, y, z), v) in enumerate(zip(XYZ, VOL)):
        rows.append(f"{i + 1},{v:.4f},{4.836 * v ** (2 / 3):.3f},{int(v)},{int(v ** 0.67)},"
                    f"{v * 200:.1f},200.0,12.5,201,150,255,{x},{y},{z},2.1,0.9,2.0,"
                    f"{x + 0.01},{y - 0.01},{z},{int(x - 4)},{int(y - 4)},{int(z - 4)},9,9,9")
    return "\n".join(rows) + "\n"


def _avizo():
    rows = [('"Label","Volume3d (mm³)","Area3d (mm²)","BaryCenterX (mm)","BaryCenterY (mm)",'
             '"BaryCenterZ (mm)","EqDiameter (mm)"')]
    for i, ((x, y, z), r) in enumerate(zip(XYZ, R)):
        rows.append(f"{i + 1},{4 / 3 * np.pi * r ** 3:.5f},{4 * np.pi * r ** 2:.4f},"
                    f"{x},{y},{z},{2 * r}")
    return "\n".join(rows) + "\n"


def _dragonfly():
    # ';' separated with decimal commas, as Dragonfly writes in a European locale
    rows = [("Label;Center of Mass X (mm);Center of Mass Y (mm);Center of Mass Z (mm);"
             "Volume (mm³);Surface Area (mm²)")]
    for i, ((x, y, z), v) in enumerate(zip(XYZ, VOL)):
        cells = [f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", f"{v:.4f}", f"{4.836 * v ** (2 / 3):.3f}"]
        rows.append(f"{i + 1};" + ";".join(c.replace(".", ",") for c in cells))
    return "\n".join(rows) + "\n"


def _spam():
    rows = ["Label\tZpos\tYpos\tXpos\tZdisp\tYdisp\tXdisp\treturnStatus\tvolume",
            "0\t0.0\t0.0\t0.0\t0.0\t0.0\t0.0\t0\t0"]  # spam's background label
    for i, ((x, y, z), v) in enumerate(zip(XYZ, VOL)):
        rows.append(f"{i + 1}\t{z}\t{y}\t{x}\t0.1\t-0.2\t0.05\t2\t{v:.3f}")
    return "\n".join(rows) + "\n"


FORMATS = {
    "trackpy": (TRACKPY, "tp.csv", None, "voxel"),
    "fiji": (_fiji(), "fiji.csv", "volume", "mm"),
    "avizo": (_avizo(), "avizo.csv", "diameter", "mm"),
    "dragonfly": (_dragonfly(), "dragonfly.csv", "volume", "mm"),
    "spam": (_spam(), "spam.tsv", "volume", "voxel"),
}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_each_format_read_from_its_real_layout(tmp_path, fmt):
    text, name, size, unit = FORMATS[fmt]
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    pk = read_bead_table(path)
    src = pk.metadata["source"]
    assert src["format"] == fmt
    assert pk.n == 3 and pk.units == unit
    scale = 1e-3 if fmt == "fiji" else 1.0  # micron -> mm
    tol = 0.006 if fmt == "dragonfly" else 1e-9  # two decimals written
    np.testing.assert_allclose(pk.positions, XYZ * scale, atol=tol * scale)
    if size is None:
        assert pk.metadata["radius_column"] is False and not pk.radii.any()
    else:
        # volumes written with 3-5 decimals: radius to 1e-4 relative
        np.testing.assert_allclose(pk.radii, R * scale, rtol=2e-4)
    assert isinstance(pk.domain, Box) and pk.metadata["domain_inferred"]


def test_help_names_every_preset():
    import argparse

    from xct2kg.cli import stats as cli_stats
    from xct2kg.tables import PRESETS

    sub = argparse.ArgumentParser().add_subparsers()
    text = cli_stats.add_parser(sub).format_help()
    assert all(name in text for name in PRESETS)


def test_sniffer_and_preset_detection():
    assert sniff_delimiter(["a;b;c", "1,5;2,5;3"]) == ";"
    assert sniff_delimiter(["a\tb", "1\t2"]) == "\t"
    assert sniff_delimiter(["x y z", "1 2  3"]) == " "
    assert sniff_delimiter(["# comment", "x,y,z", "1,2,3"]) == ","
    assert detect_preset(["", "z", "y", "x", "mass", "size", "signal", "raw_mass"]) == "trackpy"
    assert detect_preset(["x", "y", "z", "radius", "wall"]) == "xct2kg"
    assert detect_preset(["a", "b"]) is None
    assert parse_length("12um") == pytest.approx((0.012, "mm"))
    assert parse_domain("periodic:4,5,6") == ("periodic", (4.0, 5.0, 6.0))


def test_column_map_units_and_voxel_size_carried(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("XM YM ZM R\n" + "\n".join(
        f"{x} {y} {z} {r}" for (x, y, z), r in zip(XYZ, R)) + "\n")
    pk = read_bead_table(path, columns="x=XM,y=YM,z=ZM,radius=R", voxel_size="2um,2um,5um",
                         domain="cylinder")
    assert pk.units == "mm" and pk.voxel_size == pytest.approx((0.005, 0.002, 0.002))
    np.testing.assert_allclose(pk.positions, XYZ * [0.002, 0.002, 0.005])
    np.testing.assert_allclose(pk.radii, R * np.cbrt(0.002 * 0.002 * 0.005))
    assert isinstance(pk.domain, Cylinder) and not pk.metadata["domain_inferred"]
    pk = read_bead_table(path, columns="x=XM,y=YM,z=ZM,diameter=R", domain="periodic:60")
    assert isinstance(pk.domain, PeriodicBox) and pk.domain.lengths == (60.0,) * 3
    np.testing.assert_allclose(pk.radii, R / 2)


def _lattice_table(tmp_path, name="beads.csv", header="x,y,z,radius"):
    rng = np.random.default_rng(3)
    g = np.arange(6, dtype=float)
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * 1.05
    pos += 0.02 * rng.standard_normal(pos.shape)
    path = tmp_path / name
    path.write_text(header + "\n" + "\n".join(f"{x},{y},{z},0.5" for x, y, z in pos) + "\n")
    return path


def test_stats_on_a_table_without_sidecar_infers_a_box_and_says_so(tmp_path, capsys):
    path = _lattice_table(tmp_path)
    assert main(["stats", str(path), "--out", str(tmp_path / "o"), "--quiet",
                 "--bootstrap", "50"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["domain_inferred"] and s["units_inferred"]
    assert any("--domain" in w for w in s["warnings"])
    err = capsys.readouterr().err
    assert "warning" in err and "DESIGN" not in err and "sidecar" not in err
    pk = open_packing(path, domain="periodic:6.3")
    assert isinstance(pk.domain, PeriodicBox)
    # voxel size and units carried into the summary
    assert main(["stats", str(path), "--out", str(tmp_path / "o2"), "--quiet", "--bootstrap",
                 "20", "--voxel-size", "2um", "--domain", "box"]) == 0
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["units"] == "mm" and s["voxel_size"] == pytest.approx([0.002] * 3)
    assert s["diameter"] == pytest.approx(0.002, rel=1e-9)  # radius 0.5 voxel, x 2 um
    assert s["input"]["columns"]["radius"] == "radius" and not s.get("domain_inferred")


@pytest.mark.parametrize("text, argv, message", [
    ("a,b,c\n1,2,3\n4,5,6\n", [], "--columns"),
    ("a,b,c\n1,2,3\n4,5,6\n", ["--columns", "x=a,y=b,z=q"], "no such column"),
    ("a,b,c\n1,2,3\n4,5,6\n", ["--columns", "x=a,y=b"], "missing z"),
    ("a,b,c\n1,2,3\n4,5,6\n", ["--columns", "x=a,y=b,z=c", "--domain", "sphere"], "--domain"),
    ("a,b,c\n1,2,3\n4,5,6\n", ["--columns", "x=a,y=b,z=c", "--units", "furlong"], "--units"),
    ("a,b,c\n1,2,3\n4,5,6\n", ["--columns", "x=a,y=b,z=c", "--units", "mm",
                               "--voxel-size", "2um"], "--voxel-size"),
    ("a,b,c\n1,2,3\n4,5\n", ["--columns", "x=a,y=b,z=c"], "fields"),
    ("abc\n", [], "header row"),
    ("x;y;z\n1;2;x\n3;4;5\n", [], "not numeric"),
    ("x,y,z\n1,2,3\n3,4,5\n", ["--table-format", "excel"], "--table-format"),
])
def test_bad_tables_one_line_exit_2(tmp_path, capsys, text, argv, message):
    path = tmp_path / "t.csv"
    path.write_text(text)
    out = tmp_path / "o"
    assert main(["stats", str(path), "--out", str(out), "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert "DESIGN" not in err
    assert not out.exists()


def test_units_option_refused_for_a_table_with_sidecar(tmp_path):
    from xct2kg.packing import Packing, write_packing

    write_packing(Packing(XYZ, R, Box((0, 0, 0), (60, 60, 60)), units="mm"), tmp_path / "p.csv")
    with pytest.raises(InputError, match="sidecar"):
        open_packing(tmp_path / "p.csv", units="voxel")
    assert open_packing(tmp_path / "p.csv").units == "mm"
