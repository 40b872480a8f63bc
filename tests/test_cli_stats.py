"""``xct2kg stats`` end to end, and the bad-input contract (one line, exit 2, no output)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from xct2kg.cli import main
from xct2kg.io import write_json
from xct2kg.packing import Cylinder, Packing, PeriodicBox, read_xyzd, write_packing
from xct2kg.voronoi import cell_volumes
from xct2kg import kgamma as kg
from tests._common import REFERENCE_XYZD


def test_stats_example_writes_everything(tmp_path):
    out = tmp_path / "out"
    vtu = tmp_path / "beads.vtu"
    assert main(["stats", "--example", "--out", str(out), "--vtu", str(vtu), "--quiet",
                 "--bootstrap", "200"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("n_cells", "n_used", "diameter", "units", "phi", "mean_V_over_Vs",
                "sigma_V_over_Vs", "k", "k_mle", "k_ci95", "ks_statistic", "dk_dlnd",
                "tessellation"):
        assert key in summary
    assert summary["diameter_source"] == "min_pair_distance"
    assert summary["diameter"] == pytest.approx(1.0, abs=1e-12)
    assert summary["phi"] == pytest.approx(0.64648, abs=5e-6)
    assert summary["k"] == pytest.approx(14.792, abs=0.001)
    assert summary["k_ci95"][0] < summary["k"] < summary["k_ci95"][1]
    # sigma_V/Vs = sqrt((<V> - Vmin)^2 / k) / Vs, an identity of the moment estimate
    span = summary["mean_V_over_Vs"] - 1 / kg.VARPHI_MAX
    assert summary["sigma_V_over_Vs"] == pytest.approx(span / np.sqrt(summary["k"]), rel=1e-9)
    cells = np.genfromtxt(out / "cells.csv", delimiter=",", names=True, dtype=None,
                          encoding=None)
    assert cells.shape == (10000,) and cells["used"].sum() == 10000
    for png in ("volume_pdf.png", "collapse.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    import meshio

    mesh = meshio.read(vtu)
    assert mesh.points.shape == (10000, 3)
    assert mesh.cells[0].type == "vertex"
    np.testing.assert_allclose(mesh.point_data["volume"], cells["volume"], rtol=1e-12)


def test_stats_on_a_cylinder_csv_flags_boundary(tmp_path):
    ref = read_xyzd(REFERENCE_XYZD, diameter=1.0)
    L = ref.domain.lengths[0]
    pos = np.mod(ref.positions, L)
    dom = Cylinder((L / 2, L / 2), L / 2 - 0.5, 0.5, L - 0.5)
    inside = dom.distance_to_boundary(pos) > 0
    write_packing(Packing(pos[inside], 0.5, dom, units="d", diameter=1.0), tmp_path / "c.csv")
    assert main(["stats", str(tmp_path / "c.csv"), "--out", str(tmp_path / "o"), "--quiet",
                 "--bootstrap", "50", "--margin", "3"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["diameter_source"] == "sidecar"
    assert s["n_used"] + s["counts"]["near_boundary"] + s["counts"]["cell_reaches_boundary"] \
        == s["n_cells"] == inside.sum()
    periodic = cell_volumes(ref).volume[inside]
    cells = np.genfromtxt(tmp_path / "o" / "cells.csv", delimiter=",", names=True,
                          dtype=None, encoding=None)
    used = cells["used"] == 1
    np.testing.assert_allclose(cells["volume"][used], periodic[used], rtol=1e-9)


def _write(tmp_path, csv, meta):
    (tmp_path / "p.csv").write_text(csv)
    write_json(tmp_path / "p.json", meta)
    return str(tmp_path / "p.csv")


META = {"format": "xct2kg.packing/1", "units": "d",
        "domain": {"kind": "box", "lower": [0, 0, 0], "upper": [5, 5, 5]}}


@pytest.mark.parametrize("csv, meta, message", [
    ("x,y,radius\n1,1,0.5\n2,2,0.5\n", META, "missing column"),
    ("x,y,z,radius\n1,1,nan,0.5\n2,2,2,0.5\n", META, "NaN"),
    ("x,y,z,radius\n1,1,inf,0.5\n2,2,2,0.5\n", META, "infinite"),
    ("x,y,z,radius\n1,1,1,0.5\n7,2,2,0.5\n", META, "outside"),
    ("x,y,z,radius\n1,1,1,0.5\n1,1,1,0.5\n", META, "duplicate"),
    ("x,y,z,radius\n1,1,1,0.5\n", META, "at least 2"),
    ("x,y,z,radius\n1,1,1,0.5\n2,2,2,0.5\n", {**META, "format": "other/2"}, "format"),
    ("x,y,z,radius\n1,1,1,0.5\n2,2,2,0.5\n", {**META, "domain": {"kind": "sphere"}}, "kind"),
])
def test_bad_input_one_line_exit_2_no_output(tmp_path, capsys, csv, meta, message):
    path = _write(tmp_path, csv, meta)
    out = tmp_path / "out"
    assert main(["stats", path, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_console_script_exit_code_and_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "xct2kg", "stats", str(tmp_path / "nope.csv"),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "no such file" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "xct2kg", "stats", "--bogus"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_stats_on_a_lattice_reports_infinite_k(tmp_path):
    a, m = np.sqrt(2.0), 4
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    cells = np.array([[i, j, k] for i in range(m) for j in range(m) for k in range(m)])
    pos = ((cells[:, None, :] + base[None]) * a).reshape(-1, 3) + 0.05
    write_packing(Packing(pos, 0.5, PeriodicBox((m * a,) * 3), diameter=1.0),
                  tmp_path / "fcc.csv")
    assert main(["stats", str(tmp_path / "fcc.csv"), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["k"] == "inf"  # strict JSON has no infinity
    assert s["phi"] == pytest.approx(np.pi / (3 * np.sqrt(2)), rel=1e-9)  # FCC 0.74048
    assert (tmp_path / "o" / "collapse.png").exists()


def test_uncertainty_budget_terms(tmp_path):
    # A cylinder cut of the reference packing with a per-bead centre error column and a
    # stated diameter uncertainty: every term of the budget is present and consistent.
    ref = read_xyzd(REFERENCE_XYZD, diameter=1.0)
    L = ref.domain.lengths[0]
    pos = np.mod(ref.positions, L)
    dom = Cylinder((L / 2, L / 2), L / 2 - 0.5, 0.5, L - 0.5)
    inside = dom.distance_to_boundary(pos) > 0
    err = np.full(inside.sum(), 0.01)
    p = Packing(pos[inside], 0.5, dom, diameter=1.0, extras={"centre_error": err},
                metadata={"diameter_rel_uncertainty": 0.001})
    from xct2kg.report import write_stats

    s = write_stats(p, tmp_path / "o", n_boot=200, progress=False, margin=2.0)
    u = s["uncertainty"]
    assert u["centre_error"]["eps_d"] == pytest.approx(0.01)
    # +5.5 % correction at eps = 0.01 d (c = 0.5, var_0 ~ 9e-4 d^6 at phi 0.646)
    assert s["k_corrected_for_centre_error"] / s["k"] - 1 == pytest.approx(0.057, abs=0.01)
    assert u["diameter"]["contribution"] == pytest.approx(abs(s["dk_dlnd"]) * 0.001)
    assert u["margin"]["margins_d"] == [1.0, 2.0, 3.0]
    assert u["margin"]["k"][1] == pytest.approx(s["k"], rel=1e-12)
    terms = [u["statistical"], u["centre_error"]["contribution"], u["diameter"]["contribution"],
             u["margin"]["contribution"]]
    assert u["combined"] == pytest.approx(np.sqrt(np.sum(np.square(terms))), rel=1e-12)
