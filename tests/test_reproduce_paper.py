"""reproduce_paper in its tiny form: every stage runs, and the table regenerates with stats."""

import csv
import json
import shlex

import numpy as np
import pytest

from xct2kg.cli import main


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from pipelines import reproduce_paper as rp

    out = tmp_path_factory.mktemp("paper")
    rows = rp.run(rp.PRESETS["tiny"], out, out / "cache")
    return out, rows


def test_figures_table_and_verdicts(tiny_run):
    out, rows = tiny_run
    assert {r["family"] for r in rows} == {"LS", "DEM", "XCT (synthetic)"}
    for i, name in enumerate(("pV", "collapse", "single", "k_phi", "sigma_phi"), start=1):
        assert (out / f"fig{i}_{name}.png").read_bytes()[:4] == b"\x89PNG"
    md = (out / "table.md").read_text()
    for claim in ("k in 11..15", "k ~ 13", "k drops above phi 0.64", "KS distance small"):
        assert claim in md
    with open(out / "table.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) == 4
    for r in table:
        phi = float(r["phi"])
        assert 0.5 < phi < 0.7, r  # every family is a dense random packing
        assert float(r["k_ci95_lo"]) <= float(r["k"]) <= float(r["k_ci95_hi"])


def test_xct_chain_agrees_with_its_truth_chain(tiny_run):
    # 250 beads at d = 12 voxels, blur 1, SNR 10, rendered with a 1.5 d halo of periodic
    # images: the detected centres (RMS ~0.0015 d here) must give k within 3 % of the true
    # centres on the same periodic tessellation (c-law: ~0.1 % from centre noise; the fitted
    # diameter's ~0.02 % error moves k by ~0.7 %; sampling of one noise realisation ~1 %).
    _, rows = tiny_run
    xct = [r for r in rows if r["family"].startswith("XCT")][0]
    k = float(xct["summary"]["k"])
    print(f"\nXCT chain k = {k:.3f}, truth chain k = {xct['truth_k']:.3f}")
    assert k == pytest.approx(xct["truth_k"], rel=0.03)
    assert xct["summary"]["n_used"] == 250


def test_every_row_regenerates_with_xct2kg_stats(tiny_run, tmp_path):
    _, rows = tiny_run
    for r in rows:
        args = shlex.split(r["command"])
        out = tmp_path / r["stats"].name
        i = args.index("--out")
        args[i + 1] = str(out)
        assert main(args[1:] + ["--quiet"]) == 0
        again = json.loads((out / "summary.json").read_text())
        for key in ("phi", "k", "sigma_V_over_Vs", "ks_statistic"):
            assert again[key] == pytest.approx(r["summary"][key], rel=1e-12), key
        assert np.allclose(again["k_ci95"], r["summary"]["k_ci95"], rtol=1e-12)


def test_run_report_html(tiny_run):
    from .test_html_report import check_page, embedded_pngs

    out, rows = tiny_run
    text = (out / "report.html").read_text()
    p = check_page(text)
    assert len(embedded_pngs(p)) == 5                      # fig1..fig5
    md = (out / "table.md").read_text()
    import html

    for line in md.split("## Verdicts", 1)[1].strip().splitlines():
        assert html.escape(line[2:]) in text               # every claim and its verdict
    for r in rows:
        assert f"{r['summary']['k']:.5g}" in text
    # crystal-like fractions: fast LS glasses and DEM pours are amorphous
    assert all(0 <= r["crystal_fraction"] < 0.05 for r in rows if r["family"] == "LS")


def test_a_refused_detection_is_a_row_not_a_traceback(tiny_run, tmp_path, monkeypatch):
    # the detector's InputError (a fit it cannot trust) becomes a table row that says so;
    # the other samples, the figures and the report are still made, nothing is cached for
    # the failed one, and the command exits 1
    import shutil

    from pipelines import reproduce_paper as rp
    from xct2kg.errors import InputError

    out0, _ = tiny_run
    cache = tmp_path / "cache"
    shutil.copytree(out0 / "cache", cache)
    for f in (cache / "xct").glob("*.centres.*"):
        f.unlink()

    def refuse(*args, **kwargs):
        raise InputError("the grain fit failed (refused in a test)")

    monkeypatch.setattr("xct2kg.detect.detect", refuse)
    out = tmp_path / "out"
    assert rp.main(["--tiny", "--families", "ls,xct", "--out", str(out),
                    "--cache", str(cache)]) == 1
    with open(out / "table.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 3
    bad = [r for r in table if "DETECTION FAILED" in r["params"]]
    assert len(bad) == 1 and bad[0]["n_used"] == "0" and bad[0]["k"] in ("", "nan")
    assert float(bad[0]["k_truth_chain"]) > 5          # the truth chain is still reported
    md = (out / "table.md").read_text()
    assert "## Failed samples" in md and "refused in a test" in md
    assert "refused in a test" in (out / "report.html").read_text()
    assert not list((cache / "xct").glob("*.centres.csv"))
    assert (out / "fig4_k_phi.png").read_bytes()[:4] == b"\x89PNG"
