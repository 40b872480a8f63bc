"""The README's "From Python" block runs as written on a small rendered stack, and its result
agrees with an independent computation from the cells it returns."""

import re
from pathlib import Path

import numpy as np
import pytest

from xct2kg import kgamma as kg

README = Path(__file__).resolve().parents[1] / "README.md"


def _from_python_block() -> str:
    text = README.read_text()
    section = text[text.index("## From Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A uint16 stack of a 300-bead LS packing (76^3 voxels) at d = 12, blur 1, SNR 10: the
    smallest box with cells 2 d from every face."""
    from synthetic.ls import lubachevsky_stillinger
    from synthetic.render import Imaging, plan_render, write_stack

    plan = plan_render(lubachevsky_stillinger(300, 0.05, seed=3).packing, 12.0)
    path = tmp_path_factory.mktemp("readme") / "stack.tif"
    write_stack(plan, path, imaging=Imaging(blur=1.0, snr=10.0, dtype="uint16"), seed=2,
                progress=False)
    return path, plan


def test_from_python_block_runs_the_chain(stack, tmp_path, monkeypatch, capsys):
    path, plan = stack
    code = _from_python_block()
    assert len(code.strip().splitlines()) == 3          # "in three lines"
    monkeypatch.chdir(path.parent)                      # "stack.tif" and "results" live here
    namespace = {}
    exec(compile(code, str(README), "exec"), namespace)
    result = namespace["result"]
    printed = capsys.readouterr().out.split()
    assert float(printed[0]) == pytest.approx(result.summary["k"])
    # the three lines did what `xct2kg analyse` does: files written, rows in step
    out = path.parent / "results"
    assert {"centres.csv", "cells.csv", "summary.json", "slices.png"} <= {
        p.name for p in out.iterdir()}
    assert result.packing.n == int(result.detection.inside.sum()) == len(result.cells.volume)
    assert result.detection.diameter == pytest.approx(plan.voxels_per_diameter, rel=2e-3)
    # k from the returned cells by the formula, independently of the summary code
    used = result.cells.used
    assert result.summary["n_used"] == int(used.sum()) >= 2
    v = result.cells.volume[used]
    vmin = kg.VMIN_D3 * result.detection.diameter**3
    k = (v.mean() - vmin) ** 2 / v.var()
    assert result.summary["k"] == pytest.approx(k, rel=1e-9)
    with pytest.raises(AttributeError):
        result.summary = {}
    assert np.isfinite(result.summary["phi"])
