"""Detection on perturbed inputs (issue 12): every run either returns a converged fit with
its globals inside their bounds and a diameter near the truth, or raises InputError with one
line. Never a traceback, never a silent divergence.

Volumes are renders of the embedded LS packing (:func:`tests._common.make_case`) with one
perturbation each: a random crop with intensity scaling and offset, a constant region
outside a reconstruction circle, a constant block inside, inverted contrast, heavy noise,
NaN values, small and large beads. The fast cases cost ~30 s on 2 cores; d = 40 and 80
run under ``@pytest.mark.slow``.
"""

import numpy as np
import pytest

from xct2kg import detect as D
from xct2kg.errors import InputError

from ._common import make_case

#: a returned diameter must be within 5 % of the truth: the fitted diameter of an ideal
#: render is within 3 % down to d = 6 (partial-volume model at small d), so a larger error
#: means the fit ran off without noticing
TOL_FUZZ_DIAMETER = 0.05
#: the automatic start must be within 10 % (the fit's bounds are 0.6-1.6 times it)
TOL_AUTO_START = 0.10


def outcome(vol, diameter, d_true, **kw):
    """'ok' after checking the fit, or 'refused' after checking the one-line message."""
    try:
        det = D.detect(vol, diameter, **kw)
    except InputError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, msg
        return "refused"
    q = det.info["quality"]
    assert q["converged"] and not q["at_bounds"], q
    assert np.isfinite([det.diameter, det.diameter_std, det.blur, det.void_level,
                        det.grain_level, det.noise]).all()
    assert det.diameter_std > 0
    assert 0 <= det.blur <= 6
    assert abs(det.diameter / d_true - 1) < TOL_FUZZ_DIAMETER, (det.diameter, d_true)
    assert np.isfinite(det.centres).all() and det.inside.any()
    return "ok"


def _circle_outside(vol, value=0.0):
    nz, ny, nx = vol.shape
    yy, xx = np.mgrid[:ny, :nx]
    r = 0.5 * min(ny, nx) - 0.5
    out = (yy - 0.5 * (ny - 1)) ** 2 + (xx - 0.5 * (nx - 1)) ** 2 > r * r
    vol = vol.copy()
    vol[:, out] = value
    return vol


def test_random_crop_scaled_offset_auto():
    rng = np.random.default_rng(11)
    vol, _ = make_case(56, 6.0, 1.0, 8.0, seed=3)
    lo = rng.integers(0, 8, 3)
    hi = 56 - rng.integers(0, 8, 3)
    vol = vol[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] * 1.3e4 + 2.1e3
    assert outcome(vol, "auto", 6.0) == "ok"


def test_reconstruction_circle_is_masked():
    """Zeros outside a circle (a CT reconstruction) with void at 10000: without the field
    of view mask the zeros are taken for void; with it the levels and the fit hold."""
    vol, truth = make_case(56, 12.0, 1.0, 10.0, seed=4)
    vol = _circle_outside(10000 + 30000 * vol, 0.0).astype(np.float32)
    det = D.detect(vol, "auto")
    # the mask is exactly the zero region (float data has no other exact zeros)
    assert det.info["quality"]["outside_fov_fraction"] == pytest.approx(np.mean(vol == 0),
                                                                        abs=1e-9)
    assert det.grain_level == pytest.approx(40000, rel=0.02)
    assert det.void_level == pytest.approx(10000, abs=0.03 * 30000)
    assert outcome(vol, "auto", 12.0) == "ok"
    # no centre in the zero region is reported
    c = det.centres[det.inside]
    rr = np.hypot(c[:, 1] - 27.5, c[:, 2] - 27.5)
    assert (rr < 27.5).all()


def test_constant_block_inside():
    vol, _ = make_case(48, 8.0, 1.0, 10.0, seed=7)
    vol[10:30, 10:30, 10:30] = 0.5
    assert outcome(vol, "auto", 8.0) in ("ok", "refused")


@pytest.mark.parametrize("case", ["inverted", "heavy_noise", "pure_noise"])
def test_hostile_inputs_refuse_or_hold(case):
    if case == "inverted":
        vol, _ = make_case(48, 8.0, 1.0, 10.0, seed=5)
        vol, d = 1.0 - vol, 8.0
    elif case == "heavy_noise":
        vol, _ = make_case(48, 10.0, 1.0, 1.5, seed=6)
        d = 10.0
    else:
        vol, d = np.random.default_rng(3).normal(size=(40, 40, 40)).astype(np.float32), 8.0
    res = outcome(vol, "auto", d)
    assert res in ("ok", "refused")
    if case == "pure_noise":
        assert res == "refused"


def test_non_finite_and_constant_are_checked_everywhere():
    vol, _ = make_case(40, 8.0, 1.0, 10.0, seed=2)
    bad = vol.copy()
    bad[-1, -1, -1] = np.nan        # a single voxel the histogram's subsample misses
    with pytest.raises(InputError, match="NaN"):
        D.validate_volume(bad)
    with pytest.raises(InputError, match="NaN"):
        D.normalise(bad, levels=(0.0, 1.0))
    with pytest.raises(InputError, match="NaN"):
        D.detect(bad, 8.0)
    with pytest.raises(InputError, match="constant"):
        D.validate_volume(np.full((20, 20, 20), 3, np.uint16))
    with pytest.raises(InputError, match="finite"):
        D.normalise(vol, levels=(0.0, np.inf))


@pytest.mark.parametrize("d,size,blur", [(6.0, 56, 1.0), (12.0, 64, 1.0)])
def test_auto_start_from_autocorrelation(d, size, blur):
    vol, _ = make_case(size, d, blur, 5.0, seed=8)
    norm, _, _ = D.normalise(vol)
    assert D.autocorrelation_diameter(norm) == pytest.approx(d, rel=TOL_AUTO_START)


@pytest.mark.slow
@pytest.mark.parametrize("d,size,blur", [(4.0, 40, 1.0), (40.0, 130, 1.5), (80.0, 245, 2.0)])
def test_auto_small_and_large_beads(d, size, blur):
    vol, _ = make_case(size, d, blur, 10.0, seed=9)
    norm, _, _ = D.normalise(vol)
    assert D.autocorrelation_diameter(norm) == pytest.approx(d, rel=TOL_AUTO_START)
    assert outcome(vol, "auto", d) in ("ok", "refused")


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_fuzz_random_perturbations(seed):
    rng = np.random.default_rng(100 + seed)
    d = float(rng.choice([6.0, 8.0, 12.0]))
    vol, _ = make_case(int(6 * d) if d > 8 else 48, d, float(rng.uniform(0.6, 2.0)),
                       float(rng.uniform(2.0, 20.0)), seed=seed)
    if rng.random() < 0.5:
        vol = _circle_outside(vol, float(rng.choice([0.0, -1.0])))
    vol = vol * float(10 ** rng.uniform(-3, 4)) + float(rng.uniform(-100, 100))
    assert outcome(vol, "auto", d) in ("ok", "refused")
