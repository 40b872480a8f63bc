"""pipelines.crystallisation on a tiny cache: a fast LS glass and a thermal fcc crystal."""

import csv

import numpy as np
import pytest

from xct2kg.order import fcc_lattice
from xct2kg.packing import Packing, PeriodicBox, write_packing


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from pipelines import crystallisation as cr
    from synthetic.ls import lubachevsky_stillinger

    cache = tmp_path_factory.mktemp("cache")
    glass = lubachevsky_stillinger(400, 0.5, seed=3).packing
    write_packing(glass, cr.packing_path(cache, 400, 0.5, 3))
    # stand-in for a crystallised LS packing: fcc at contact (phi 0.7405) with 6 % vacancies
    # (phi 0.696). A defect-free crystal would have a *narrow* volume distribution (large
    # k); the slow LS crystals' low k comes from cells next to defects, as here.
    pos, box = fcc_lattice(6, spacing=1.0)
    rng = np.random.default_rng(0)
    pos = pos[rng.permutation(len(pos))[: int(0.94 * len(pos))]]
    pos = np.mod(pos + rng.normal(0, 0.003, pos.shape), box)
    pk = Packing(pos, 0.5, PeriodicBox(box), units="d", diameter=1.0,
                 metadata={"stop_reason": "pressure", "pressure": 1e12, "events": 1})
    write_packing(pk, cr.packing_path(cache, 812, 1e-5, 1))
    out = tmp_path_factory.mktemp("out")
    cr.main(["--out", str(out), "--cache", str(cache), "--bootstrap", "50",
             "--samples", "400:0.5:3,812:1e-5:1,100:0.1:9"])   # the last one is missing
    with open(out / "crystallisation.csv") as fh:
        return out, list(csv.DictReader(fh))


def test_table_crystal_fractions_and_verdict(run):
    out, table = run
    assert len(table) == 2                                 # the missing sample is skipped
    glass = next(r for r in table if r["N"] == "400")
    cryst = next(r for r in table if r["N"] == "812")
    assert float(glass["crystal_fraction"]) < 0.05
    assert float(cryst["crystal_fraction"]) > 0.99
    assert float(cryst["phi"]) == pytest.approx(0.94 * 0.7405, abs=0.005)
    assert float(cryst["k"]) < float(glass["k"])
    verdict = (out / "verdict.md").read_text()
    assert "k drops above phi 0.64 where LS packings crystallise: YES" in verdict


def test_figures_and_report(run):
    from .test_html_report import check_page, embedded_pngs

    out, _ = run
    for name in ("k_phi_crystal.png", "volume_pdf_crystal.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    p = check_page((out / "report.html").read_text())
    assert len(embedded_pngs(p)) == 2
