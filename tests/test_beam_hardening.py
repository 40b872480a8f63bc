"""Beam-hardening correction of CT scans from the fitted grains (issue 12).

The basis images ``FBP(P^k)`` of the model's path lengths are checked against the model
itself (``FBP(P)`` is the model again: the geometry and the scale are right), the least
squares against a volume built with known coefficients, and the whole detector against the
truth of simulated scans (:mod:`synthetic.scanner`) with and without a polychromatic beam.
"""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.detect import detect
from xct2kg.detect.beamhardening import (MIN_STREAKS, basis_images, fit_beam_hardening)
from xct2kg.detect.model import render_model
from xct2kg.errors import InputError

from ._common import make_case, random_beads_in_tube

#: FBP(FP(S)) with a ramp filter against S, inside the circle, RMS in units of the
#: contrast: measured 0.021 (astra's linear projector and FBP round the edges and lose
#: 1.7 % of the scale); the same with the model shifted by one voxel gives 0.098
TOL_REPROJECT = 0.03
#: recovered coefficients of a volume built from known ones, relative: white noise of 3 %
#: of the contrast over 4 10^4 voxels
TOL_COEF = 0.05
#: the correction must cut the centre RMS of the hardened scan by at least 15 %
#: (measured with one pass 28 %: 0.0107 -> 0.0077 d, with three 44 %: -> 0.0060 d)
MIN_GAIN = 0.15


def _rms(det, truth, d):
    c = det.centres[det.inside]
    dist, idx = cKDTree(c).query(truth)
    face = np.minimum(truth + 0.5, np.array(det.shape) - 0.5 - truth).min(axis=1)
    m = (dist < 0.25 * d) & (face >= 0.5 * d)
    return float(np.sqrt(((c[idx] - truth)[m] ** 2).sum(axis=1).mean()) / d), int(m.sum())


def _disc_model(ny, nx, cy, cx, r_fov):
    """Three balls in a slab and the outside of a circle centred at (cy, cx)."""
    cen = np.array([[3.0, cy + 6.3, cx - 9.1], [4.0, cy - 8.2, cx + 2.4],
                    [3.5, cy + 1.1, cx + 12.7]])
    S = render_model((8, ny, nx), cen, 7.0, 0.6)
    yy, xx = np.mgrid[:ny, :nx]
    outside = np.broadcast_to((yy - cy) ** 2 + (xx - cx) ** 2 > r_fov ** 2, S.shape).copy()
    return S, outside


@pytest.mark.parametrize("cy, cx", [(31.5, 31.5), (29.0, 33.0)])
def test_fbp_of_the_path_is_the_model(cy, cx):
    """Power 1 with the ramp filter reconstructs the model: the circle's centre is the
    rotation axis (centred and off-centre circles) and ``P`` is in units of 2 R."""
    S, outside = _disc_model(64, 66, cy, cx, 27.0)
    B = basis_images(S, outside, filt="ramp", powers=(1,))[0]
    R = np.sqrt((~outside[0]).sum() / np.pi) + 0.5
    inside = ~outside
    err = B[inside] * (2 * R) - S[inside]
    assert np.sqrt(np.mean(err ** 2)) < TOL_REPROJECT
    assert (B[outside] == 0).all()


def _ball_slab():
    """A 12 x 64 x 64 slab of balls (R 5.5, width 0.8) on a grid inside a circle of radius
    26: the sphere sum ``S`` and the in-plane radius ``r`` of each (y, x)."""
    g = np.arange(-24.0, 25.0, 12.0)
    zz, yy, xx = np.meshgrid([3.0, 9.0], g, g, indexing="ij")
    cen = np.c_[zz.ravel(), yy.ravel() + 31.5, xx.ravel() + 31.5]
    cen = cen[np.hypot(cen[:, 1] - 31.5, cen[:, 2] - 31.5) < 26.0]
    yy, xx = np.mgrid[:64, :64]
    return render_model((12, 64, 64), cen, 5.5, 0.8), np.hypot(yy - 31.5, xx - 31.5)


def test_coefficients_recovered_from_a_known_volume():
    """A slab of balls on a grid in a circle, plus known multiples of the basis (the sizes
    measured on small_d12) and white noise: the least squares returns them."""
    S, r = _ball_slab()
    outside = np.broadcast_to(r > 31.5, S.shape).copy()
    B = basis_images(S, outside, filt="hann", powers=(2, 3))
    truth = np.array([-60.0, 15.0])
    rng = np.random.default_rng(4)
    norm = (0.02 + 0.97 * S + truth[0] * B[0] + truth[1] * B[1]
            + rng.normal(0.0, 0.03, S.shape)).astype(np.float32)
    res = fit_beam_hardening(norm, S, (0.0, 1.0), B, ~outside, n_blocks=4)
    print(f"\ncoefficients {res['coefficients']} +- {res['std']}")
    assert np.asarray(res["coefficients"]) == pytest.approx(truth, rel=TOL_COEF)
    assert res["level_terms"] == pytest.approx([0.02, -0.03], abs=0.005)
    assert min(res["significance"]) > 5


def _tube_plan(hardening: bool):
    """Random beads (d = 10 voxels) in a PMMA tube of 9 d with a floor, parallel beam, gain
    errors, Poisson photons, detector blur, Hann FBP; two-energy or monochromatic beam."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing

    rng = np.random.default_rng(3)
    Rt, H = 4.5, 3.0
    pk = Packing(random_beads_in_tube(rng, Rt, H), 0.5, Cylinder((0.0, 0.0), Rt - 0.5, 0.5, H),
                 units="mm", diameter=1.0)
    plan = R.plan_render(pk, 10, wall_thickness=0.3, margin=1.0)
    beam = S.Beam.two_energy(0.03, 3.5) if hardening else S.Beam.monochromatic(0.03, 0.012)
    return plan, S.Scanner(beam, flux=2e3, gain_error=0.003, detector_blur=0.5,
                           filter="hann")


def _tube(hardening: bool):
    from synthetic import scanner as S

    plan, sc = _tube_plan(hardening)
    return S.scan(plan, sc, seed=5), np.asarray(plan.truth_xyz)[:, ::-1]


def test_correction_on_a_hardened_scan_and_none_without_hardening():
    d = 10.0
    vol, truth = _tube(True)
    off = detect(vol, d)
    cor = detect(vol, d, beam_hardening="auto", fbp_filter="hann")
    bh = cor.info["beam_hardening"]
    rms_off, n = _rms(off, truth, d)
    rms_cor, n2 = _rms(cor, truth, d)
    print(f"\nhardened tube ({n} beads): RMS {rms_off:.5f} -> {rms_cor:.5f} d, "
          f"coefficients {bh['coefficients']}, significance {bh['significance']}, "
          f"streaks {bh['rms_streaks']:.4f}")
    print(f"diameter {off.diameter:.4f} +- {off.diameter_std:.4f} -> {cor.diameter:.4f} +- "
          f"{cor.diameter_std:.4f} (shift {bh['diameter_shift']:+.4f})")
    assert n == n2 == len(truth)
    assert bh["applied"] and bh["rms_streaks"] > 2 * MIN_STREAKS
    assert rms_cor < (1.0 - MIN_GAIN) * rms_off
    # the quoted diameter error holds the correction's systematic
    assert cor.diameter_std >= abs(bh["diameter_shift"]) > 0
    assert abs(cor.diameter - d) < 2.0 * cor.diameter_std
    # the same phantom, monochromatic beam: auto leaves it alone, the centres unchanged
    vol, truth = _tube(False)
    off = detect(vol, d)
    auto = detect(vol, d, beam_hardening="auto", fbp_filter="hann")
    bh = auto.info["beam_hardening"]
    print(f"monochromatic: streaks {bh['rms_streaks']:.4f}, coefficients "
          f"{bh['coefficients']}")
    assert not bh["applied"] and bh["rms_streaks"] < 0.7 * MIN_STREAKS
    assert np.array_equal(auto.centres, off.centres)


def test_ordinary_render_is_left_alone():
    """No reconstruction circle, no beam: the streak part stays far below the threshold."""
    d = 12.0
    vol, truth = make_case(72, d, 1.0, 10.0, seed=3)
    det = detect(vol, d, beam_hardening="auto")
    bh = det.info["beam_hardening"]
    print(f"\nrender: streaks {bh['rms_streaks']:.4f}, coefficients {bh['coefficients']}")
    assert not bh["applied"] and bh["rms_streaks"] < 0.5 * MIN_STREAKS


def test_bad_options_are_input_errors():
    vol = np.zeros((20, 20, 20), np.float32)
    vol[5:15, 5:15, 5:15] = 1.0
    with pytest.raises(InputError, match="beam hardening"):
        detect(vol, 6.0, beam_hardening="yes")
    with pytest.raises(InputError, match="FBP filter"):
        detect(vol, 6.0, beam_hardening="on", fbp_filter="cosine")


def test_cli_takes_the_filter_from_our_scanner_and_refuses_slabs(tmp_path, capsys):
    """``--fbp-filter`` defaults to the filter our scanner wrote into the stack's metadata;
    slabs are refused with one line (exit 2) and nothing written."""
    from synthetic import scanner as S
    from xct2kg.cli import main
    from xct2kg.packing import read_packing

    plan, sc = _tube_plan(True)
    tif = tmp_path / "scan.tif"
    sc = dataclasses.replace(sc, dtype="uint16", grey={"void": 10000.0, "grain": 40000.0})
    S.write_ct_stack(plan, tif, sc, seed=5,
                     progress=False)
    out = tmp_path / "c.csv"
    assert main(["detect", str(tif), "--diameter", "10", "--beam-hardening", "auto",
                 "--quiet", "--out", str(out)]) == 0
    bh = read_packing(out).metadata["detection"]["beam_hardening"]
    assert bh["filter"] == "hann" and bh["applied"]
    capsys.readouterr()
    bad = tmp_path / "d.csv"
    assert main(["detect", str(tif), "--diameter", "10", "--beam-hardening", "on",
                 "--chunk-slices", "20", "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("xct2kg detect: error: --beam-hardening") and not bad.exists()


#: d = 12 tube of 13 d, every artefact: the correction with the anisotropic point spread
#: must reach this fraction of the centre RMS without it (measured 0.51: 0.0055 -> 0.0028 d,
#: 199 beads; diameter 12.010 +- 0.020 -> 11.957 +- 0.053)
SLOW_RATIO = 0.75


@pytest.mark.slow
def test_correction_on_a_wide_tube_d12():
    """Random beads at d = 12 in a tube of 13 d (the hardening grows with the path through
    the sample), two-energy beam, rings, Poisson, detector blur, Hann FBP."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing

    d = 12.0
    rng = np.random.default_rng(11)
    Rt, H = 6.5, 3.0
    pk = Packing(random_beads_in_tube(rng, Rt, H), 0.5, Cylinder((0.0, 0.0), Rt - 0.5, 0.5, H),
                 units="mm", diameter=1.0)
    plan = R.plan_render(pk, d, wall_thickness=0.3, margin=1.0)
    sc = S.Scanner(S.Beam.two_energy(0.016, 3.5), flux=1e3, gain_error=0.003,
                   detector_blur=0.5, filter="hann")
    vol = S.scan(plan, sc, seed=2)
    truth = np.asarray(plan.truth_xyz)[:, ::-1]
    off = detect(vol, d, psf="anisotropic")
    cor = detect(vol, d, psf="anisotropic", beam_hardening="auto", fbp_filter="hann")
    rms_off, n = _rms(off, truth, d)
    rms_cor, n2 = _rms(cor, truth, d)
    bh = cor.info["beam_hardening"]
    print(f"\nwide tube {vol.shape}, {n} beads: RMS {rms_off:.5f} -> {rms_cor:.5f} d, diameter "
          f"{off.diameter:.4f} +- {off.diameter_std:.4f} -> {cor.diameter:.4f} +- "
          f"{cor.diameter_std:.4f}, streaks {bh['rms_streaks']:.4f}")
    assert n == n2 == len(truth)
    assert bh["applied"]
    assert rms_cor < SLOW_RATIO * rms_off
    assert abs(cor.diameter - d) < 2.0 * cor.diameter_std


def test_rows_term_is_the_fbp_of_the_row_differences():
    """The detector rows' basis image (``rows=True``) is ``FBP(sum (P(z) - P(z +- 1))^2)``
    slice by slice, a missing or empty neighbour counting as a zero path; the powers' images
    are the same bits with and without it."""
    import math

    from xct2kg.detect.beamhardening import _Projector

    S, outside = _disc_model(64, 66, 31.5, 31.5, 27.0)
    S[5] = 0.0  # an empty slice inside the stack
    with_rows = basis_images(S, outside, filt="hann", powers=(2, 3), rows=True)
    plain = basis_images(S, outside, filt="hann", powers=(2, 3))
    assert len(with_rows) == 3 and len(plain) == 2
    for a, b in zip(with_rows[:2], plain):
        assert np.array_equal(a, b)
    # independently: the same square, projector and path units
    R = math.sqrt((~outside[0]).sum() / math.pi) + 0.5
    m = 2 * int(math.ceil(R)) + 3
    m += (63 - (m - 1)) % 2  # the axis (31.5, 31.5) at the square's centre
    o = (63 - (m - 1)) // 2
    assert o >= 0 and o + m <= 64
    proj = _Projector(m, "hann")
    try:
        P = []
        for z in range(S.shape[0]):
            sl = np.where(outside[z], 0.0, S[z]).astype(np.float32)
            P.append(proj.project(np.ascontiguousarray(sl[o:o + m, o:o + m])) / (2.0 * R))
        for z in range(S.shape[0]):
            d = sum((P[z] - P[q]) ** 2 if 0 <= q < S.shape[0] else P[z] ** 2
                    for q in (z - 1, z + 1))
            want = np.zeros(S.shape[1:], np.float32)
            want[o:o + m, o:o + m] = proj.fbp(d)
            want[outside[z]] = 0.0
            assert np.abs(with_rows[2][z] - want).max() <= 1e-5 * np.abs(want).max()
            assert np.abs(want).max() > 0  # every slice has a neighbour with beads
    finally:
        proj.close()


def test_weighted_basis_is_the_weighted_sum_of_the_powers():
    """``basis_images(weights=w)`` gives ``FBP(sum_k w_k P^k)`` as one image, which is
    ``sum_k w_k FBP(P^k)`` (the FBP is linear), and the rows' image unchanged."""
    S, outside = _disc_model(64, 66, 31.5, 31.5, 27.0)
    w = (2.5, -1.25, 0.4)
    full = basis_images(S, outside, filt="hann", powers=(2, 3, 4), rows=True)
    comb = basis_images(S, outside, filt="hann", powers=(2, 3, 4), rows=True, weights=w)
    assert len(comb) == 2
    want = sum(np.float64(c) * b.astype(np.float64) for c, b in zip(w, full[:3]))
    assert np.abs(comb[0] - want).max() <= 1e-5 * np.abs(want).max()
    assert np.array_equal(comb[1], full[3])
    with pytest.raises(ValueError):
        basis_images(S, outside, filt="hann", powers=(2, 3), weights=(1.0,))


#: the tube of 9 d at d = 10 (flux 2e3), beam hardening auto, measured: one pass centre RMS
#: 0.00757 d, diameter +1.42 %; three passes 0.00598 d, +0.13 %
def test_later_passes_take_the_paths_from_the_corrected_fit(monkeypatch):
    """The first pass's path lengths come from grains the hardening shrank; the later passes
    (from the fit to the corrected volume) bring the diameter nearer the truth and do not
    worsen the centres."""
    from xct2kg.detect import pipeline

    d = 10.0
    vol, truth = _tube(True)
    many = detect(vol, d, beam_hardening="auto", fbp_filter="hann")
    n = pipeline.BEAM_HARDENING_PASSES
    monkeypatch.setattr(pipeline, "BEAM_HARDENING_PASSES", 1)
    one = detect(vol, d, beam_hardening="auto", fbp_filter="hann")
    r1, _ = _rms(one, truth, d)
    rn, _ = _rms(many, truth, d)
    bh = many.info["beam_hardening"]
    print(f"\none pass: RMS {r1:.5f} d, diameter {100 * (one.diameter / d - 1):+.3f} %; "
          f"{bh['passes']} passes: RMS {rn:.5f} d, diameter "
          f"{100 * (many.diameter / d - 1):+.3f} % (scale {bh['scale']:.3f})")
    assert "passes" not in one.info["beam_hardening"]
    assert bh["passes"] == n > 1
    assert abs(many.diameter - d) < abs(one.diameter - d)
    assert rn <= 1.02 * r1


def test_coefficients_come_from_the_region(monkeypatch):
    """What the basis cannot explain near the field of view's edge (there: a point spread
    applied after the reconstruction meets the circle's zeros) biases the coefficients fitted
    over every voxel; fitted over the interior region they are those put in."""
    from types import SimpleNamespace

    import xct2kg.detect.beamhardening as bhm

    monkeypatch.setattr(bhm, "POWERS", (2, 3))  # the two put in, no rows' term
    monkeypatch.setattr(bhm, "DETECTOR_ROWS", False)
    S, r = _ball_slab()
    outside = np.broadcast_to(r > 31.5, S.shape).copy()
    B = basis_images(S, outside, filt="hann", powers=(2, 3))
    truth = np.array([-60.0, 15.0])
    rng = np.random.default_rng(4)
    clean = 0.97 * S + truth[0] * B[0] + truth[1] * B[1] + rng.normal(0.0, 0.03, S.shape)
    edge = np.broadcast_to((r > 28.0) & (r <= 31.5), S.shape)
    dirty = (clean - 0.3 * edge).astype(np.float32)  # a dark rim the model lacks
    inner = np.broadcast_to(r < 26.0, S.shape).copy()
    fit = SimpleNamespace(void=0.0, grain=1.0)
    got = {}
    for name, reg in (("all", None), ("interior", inner)):
        res, _ = bhm.correct_beam_hardening(dirty.copy(), S, fit, None, outside, mode="on",
                                        filt="hann", region=reg)
        got[name] = np.asarray(res["coefficients"][:2])
    print(f"\ncoefficients: all voxels {got['all']}, interior {got['interior']}")
    assert got["interior"] == pytest.approx(truth, rel=TOL_COEF)
    assert not np.allclose(got["all"], truth, rtol=TOL_COEF)


def test_flattening_keeps_the_correction_in_its_units(monkeypatch):
    """The later beam-hardening passes add the correction back to the volume the level field
    flattened: in the flattened units. A flattening by a uniform affine map (contrast 1.7,
    as the first fit of the noise-free an16 rescan had) must leave the detection of a
    hardened scan as it was. Measured: centres within 0.0002 voxel of the unflattened run,
    the diameter within 0.0001 voxel; with the correction added back in the unflattened
    units, 0.069 voxel and the beam-hardening diameter shift 0.006 -> 0.062 voxel."""
    from xct2kg.detect import pipeline

    d = 10.0
    vol, truth = _tube(True)
    ref = detect(vol, d, beam_hardening="auto", fbp_filter="hann")
    b0, a0 = -0.4, 1.3

    def uniform(norm, model, exclude=None, **kw):
        one = np.ones((1, 1, 1))
        return {"void": b0 * one, "grain": a0 * one, "weight": one,
                "edges": [np.array([0, n]) for n in norm.shape], "mean": (b0, a0),
                "spread": {"grain": 1.0, "void": 0.0, "contrast": 1.0, "n_blocks": 1}}

    monkeypatch.setattr(pipeline, "level_field", uniform)
    flat = detect(vol, d, beam_hardening="auto", fbp_filter="hann")
    assert flat.info.get("levels_flattened") and flat.info["beam_hardening"]["applied"]
    assert flat.centres.shape == ref.centres.shape
    dc = float(np.abs(flat.centres - ref.centres).max())
    sh = (ref.info["beam_hardening"]["diameter_shift"],
          flat.info["beam_hardening"]["diameter_shift"])
    print(f"\nuniform flattening: centres moved <= {dc:.5f} voxel, diameter "
          f"{ref.diameter:.5f} -> {flat.diameter:.5f}, shift {sh[0]:+.4f} -> {sh[1]:+.4f}")
    assert dc < 0.005
    assert abs(flat.diameter - ref.diameter) < 0.001
    assert abs(sh[1] - sh[0]) < 0.005


def test_uncorrected_scan_says_it_shows_hardening(monkeypatch):
    """Left uncorrected (the default), a CT scan's residual is still looked at on a few
    slices (the decision of ``"auto"``): the hardened tube gets a warning naming the option,
    the monochromatic one none, and the centres are those of a detection without the look."""
    import xct2kg.detect.beamhardening as bhm

    d = 10.0
    vol, _ = _tube(True)
    det = detect(vol, d)
    chk = det.info["beam_hardening"]
    print(f"\nhardened: streaks {chk['rms_streaks']:.4f} on {chk['slices']} slices, "
          f"significance {chk['significance']}; warnings {det.info['quality']['warnings']}")
    assert chk["detected"] and not chk["applied"] and chk["rms_streaks"] > 2 * MIN_STREAKS
    assert any("--beam-hardening auto" in w for w in det.info["quality"]["warnings"])
    vol, _ = _tube(False)
    mono = detect(vol, d)
    chk = mono.info["beam_hardening"]
    print(f"monochromatic: streaks {chk['rms_streaks']:.4f}")
    assert not chk["detected"] and mono.info["quality"]["warnings"] == []
    monkeypatch.setattr(bhm, "check_beam_hardening",
                        lambda *a, **k: bhm.BeamHardening(detected=False))
    assert np.array_equal(detect(vol, d).centres, mono.centres)


def test_chunked_detection_passes_the_slabs_warnings_on():
    """The z slabs of a chunked detection are checked too: the hardened tube in two slabs
    warns once, saying how many slabs showed it."""
    from xct2kg.detect import detect_chunked

    vol, _ = _tube(True)
    det = detect_chunked(vol, 10.0, chunk_slices=18, scheduler="synchronous")
    warnings = det.info["quality"]["warnings"]
    print(f"\n{warnings}")
    assert len(warnings) == 1 and "--beam-hardening auto" in warnings[0]
    assert warnings[0].startswith(f"2 of {len(det.info['slabs'])} slabs: ")
