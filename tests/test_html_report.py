"""report.html (xct2kg.html_report): well-formed, self-contained, holds k and the figures."""

import base64
import io
import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from xct2kg.cli import main
from xct2kg.html_report import write_report, write_run_report
from xct2kg.io import write_json
from xct2kg.packing import Box, Packing, read_xyzd, write_packing

from ._common import REFERENCE_XYZD, reference_touching

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta",
        "source", "track", "wbr"}


class _WellFormed(HTMLParser):
    """Every non-void element closed in order; collects attributes and images."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.errors, self.attrs, self.tags = [], [], [], []
        self.decl = None

    def handle_decl(self, decl):
        self.decl = decl

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.attrs += [(tag, k, v) for k, v in attrs]
        if tag not in VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.tags.append(tag)
        self.attrs += [(tag, k, v) for k, v in attrs]

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


def check_page(text):
    """Parse ``text``; assert well-formed and self-contained; return the parser."""
    p = _WellFormed()
    p.feed(text)
    p.close()
    assert p.decl is not None and p.decl.lower() == "doctype html"
    assert not p.errors, p.errors[:5]
    assert not p.stack, f"unclosed: {p.stack}"
    for tag in ("html", "head", "body", "title"):
        assert p.tags.count(tag) == 1, tag
    # no network: every src/href is an embedded data URI, no URL anywhere, no scripts
    for tag, k, v in p.attrs:
        if k in ("src", "href"):
            assert v.startswith("data:image/png;base64,"), (tag, k, v[:40])
    assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text, re.IGNORECASE)
    assert "script" not in p.tags and "link" not in p.tags
    return p


def embedded_pngs(p):
    import matplotlib.image as mpimg

    imgs = []
    for tag, k, v in p.attrs:
        if tag == "img" and k == "src":
            png = base64.b64decode(v.split(",", 1)[1], validate=True)
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
            imgs.append(mpimg.imread(io.BytesIO(png), format="png"))
    return imgs


def _k_text(k):
    return f"{k:.5g}"


@pytest.fixture(scope="module")
def bounded_packing(tmp_path_factory):
    """The reference LS packing cut to an 8 d box (~600 beads): a bounded sample."""
    ref = read_xyzd(REFERENCE_XYZD, diameter=1.0)
    pos = np.mod(ref.positions, ref.domain.lengths[0])
    lo, hi = np.full(3, 2.0), np.full(3, 10.0)
    inside = np.all((pos > lo + 0.5) & (pos < hi - 0.5), axis=1)
    path = tmp_path_factory.mktemp("pk") / "box.csv"
    write_packing(Packing(pos[inside], 0.5, Box(lo, hi), units="d", diameter=1.0), path)
    return path


def test_stats_writes_a_self_contained_report(bounded_packing, tmp_path):
    out = tmp_path / "st"
    argv = ["stats", str(bounded_packing), "--out", str(out), "--quiet", "--bootstrap", "50",
            "--margin", "1.5"]
    assert main(argv) == 0
    text = (out / "report.html").read_text()
    p = check_page(text)
    s = json.loads((out / "summary.json").read_text())
    assert f"<b>{_k_text(s['k'])}</b>" in text          # the headline k
    assert _k_text(s["uncertainty"]["combined"]) in text  # the budget
    # volume_pdf + collapse + the k(margin) plot of this bounded sample
    imgs = embedded_pngs(p)
    assert len(imgs) == 3 and all(im.shape[0] > 100 and im.shape[1] > 100 for im in imgs)
    assert "k(margin)" in text
    for m, k in zip(s["uncertainty"]["margin"]["margins_d"], s["uncertainty"]["margin"]["k"]):
        assert _k_text(k) in text
    assert "xct2kg stats" in text and "--margin 1.5" in text   # the command


def test_analyse_report_has_slices_and_detection_block(tmp_path):
    from synthetic.render import Imaging, plan_render, write_stack

    ref = reference_touching()
    d = ref.diameter
    lo = np.array([1.3, 0.4, 2.2])
    plan = plan_render(ref, voxels_per_diameter=14.0, crop=(lo, lo + 56 * d / 14.0))
    stack = tmp_path / "s.tif"
    write_stack(plan, stack, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=5,
                progress=False)
    out = tmp_path / "an"
    assert main(["analyse", str(stack), "--diameter", "auto", "--out", str(out), "--quiet",
                 "--margin", "1", "--bootstrap", "50"]) == 0
    text = (out / "report.html").read_text()
    p = check_page(text)
    assert len(embedded_pngs(p)) >= 3                      # slices, volume pdf, collapse
    assert "Slices of the scan" in text and "Detection quality" in text
    meta = json.loads((out / "centres.json").read_text())["detection"]
    assert _k_text(meta["diameter"]) in text
    s = json.loads((out / "summary.json").read_text())
    assert f"<b>{_k_text(s['k'])}</b>" in text
    assert "xct2kg analyse" in text


def test_boundary_profiles_from_summary_are_drawn(tmp_path):
    """Profile keys (as a bounded-sample summary may hold them) become plots and tables."""
    prof = {"distance_d": [0.5, 1.5, 2.5, 3.5], "phi": [0.45, 0.6, 0.63, 0.64]}
    summary = {"k": 12.5, "k_ci95": [11.0, 14.0], "phi": 0.63, "n_used": 300, "n_cells": 500,
               "boundary_profile": prof,
               "k_vs_margin": [{"margin_d": 1.0, "k": 11.0}, {"margin_d": 2.0, "k": 12.5},
                               {"margin_d": 3.0, "k": 12.9}],
               "note": "a <b>tag</b> & an ampersand"}
    write_json(tmp_path / "summary.json", summary)
    text = write_report(tmp_path, command="xct2kg stats p.csv --out x").read_text()
    p = check_page(text)
    assert len(embedded_pngs(p)) == 2
    assert "boundary_profile" in text and "k_vs_margin" in text and "12.9" in text
    assert "a &lt;b&gt;tag&lt;/b&gt; &amp; an ampersand" in text    # escaped


def test_run_report_with_claims(tmp_path):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "f.png")
    plt.close(fig)
    verdicts = ["k in 11..15: YES -- 5 of 5", "k drops above 0.64: NO -- min 12.1",
                "other: NOT TESTED -- <none>"]
    path = write_run_report(tmp_path / "report.html", title="run <1>",
                            columns={"family": ["LS", "DEM"], "k": [13.1, 12.4]},
                            verdicts=verdicts, figures=[(tmp_path / "f.png", "fig")],
                            command="python pipelines/reproduce_paper.py --tiny",
                            notes={"seconds": 12.0})
    text = path.read_text()
    p = check_page(text)
    assert len(embedded_pngs(p)) == 1
    assert 'class="verdict-yes"' in text and 'class="verdict-no"' in text
    assert 'class="verdict-other">other: NOT TESTED -- &lt;none&gt;' in text
    assert "<td class=\"num\">13.1</td>" in text and "run &lt;1&gt;" in text
