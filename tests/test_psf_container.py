"""Point spreads that are not an isotropic Gaussian, and the container found from the image
(issue 12, items 2 and 3).

Anisotropic volumes are crops of the LS packing rendered with a Gaussian blur of 2 voxels
along z and 1 in-plane (``tests._common.make_case``). The renderer blurs with a reflecting
boundary, which no forward model of an unbounded scene reproduces within 4 sigma of a face,
so the fits here leave out the voxels within 9 (z) and 5 (y, x) voxels of the faces; the
grains themselves are all fitted.
"""

import math

import numpy as np
import pytest

from synthetic.score import score_detection
from tests._common import make_case, random_beads_in_tube
from xct2kg.detect import detect, refine, render_model
from xct2kg.detect.psf import PointSpread, fit_point_spread, learn_profile, width_ratio

D = 12.0
BLUR_ANISO = (2.0, 1.0, 1.0)
#: model widths (blur^2 + 1/12 per axis) of BLUR_ANISO: z over in-plane
RATIO_TRUE = math.sqrt(4 + 1 / 12) / math.sqrt(1 + 1 / 12)
#: the issue's target: centres within 2x the isotropic error on z-blur-2x volumes
TARGET_ANISO_OVER_ISO = 2.0
#: the anisotropic table against the renderer, noise-free, true centres (measured 0.0015 of
#: the contrast; the isotropic model's best width leaves 0.058)
TOL_MODEL_RMS = 0.004


def _face_mask(shape):
    ex = np.zeros(shape, bool)
    ex[:9] = ex[-9:] = True
    ex[:, :5] = ex[:, -5:] = True
    ex[:, :, :5] = ex[:, :, -5:] = True
    return ex


@pytest.fixture(scope="module")
def aniso_case():
    return make_case(48, D, BLUR_ANISO, 1000.0)


def test_anisotropic_table_matches_renderer(aniso_case):
    vol, truth = aniso_case
    inner = (slice(9, -9), slice(9, -9), slice(9, -9))
    s_xy = math.sqrt(1 + 1 / 12)
    m_aniso = render_model(vol.shape, truth, 0.5 * D, s_xy,
                           psf=PointSpread.anisotropic(RATIO_TRUE))
    m_iso = render_model(vol.shape, truth, 0.5 * D, math.sqrt(2.5 + 1 / 12))
    e_aniso = float(np.sqrt(((vol - m_aniso)[inner] ** 2).mean()))
    e_iso = float(np.sqrt(((vol - m_iso)[inner] ** 2).mean()))
    print(f"\nmodel rms vs renderer: anisotropic {e_aniso:.4f}, isotropic {e_iso:.4f}")
    assert e_aniso < TOL_MODEL_RMS
    assert e_iso > 10 * e_aniso


def test_table_derivatives_match_differences():
    R, s, h = 6.0, 1.04, 1e-4
    for ratio in (1.9, 0.6):
        p = PointSpread.anisotropic(ratio)
        t = p.table(R, s)
        for col, (a, b) in ((3, (p.table(R, s + h), p.table(R, s - h))),
                            (2, (p.table(R + h, s), p.table(R - h, s)))):
            m = min(a.shape[1], b.shape[1], t.shape[1]) - 2
            num = (a[:, :m, 0] - b[:, :m, 0]) / (2 * h)
            assert np.abs(num - t[:, :m, col]).max() < 1e-5 * np.abs(num).max()


def test_ratio_measured_on_isotropic_volume_is_one():
    vol, truth = make_case(48, D, 1.0, 1000.0)
    ex = _face_mask(vol.shape)
    fit = refine(vol, truth, 0.5 * D, blur=1.0, exclude=ex)
    ratio, s = width_ratio(learn_profile(vol, fit, exclude=ex), 0.5 * D)
    print(f"\nisotropic volume: measured z/in-plane ratio {ratio:.4f}, width {s:.4f}")
    assert ratio == pytest.approx(1.0, abs=0.03)  # 3 %: well inside RATIO_MIN_CHANGE


def test_anisotropic_model_fixes_the_centres(aniso_case):
    """Fast: from perturbed true centres, the anisotropic model at the true ratio recovers
    the centres of a (noise-free) z-blurred volume; the isotropic model does not."""
    vol, truth = aniso_case
    ex = _face_mask(vol.shape)
    start = truth + np.random.default_rng(1).normal(0, 0.3, truth.shape)
    rms = {}
    for name, psf in (("iso", None), ("aniso", PointSpread.anisotropic(RATIO_TRUE))):
        f = refine(vol, start, 0.5 * D, blur=1.0, exclude=ex, psf=psf)
        rms[name] = score_detection(f.centres, truth, vol.shape, D)["rms3d_inner"]
    print(f"\nnoise-free z-blur 2x: isotropic model {rms['iso']:.5f} d, anisotropic "
          f"{rms['aniso']:.5f} d")
    assert rms["aniso"] < 0.001          # measured 0.00023 d at 64^3
    assert rms["iso"] > 10 * rms["aniso"]


@pytest.mark.slow
def test_anisotropic_centres_within_2x_isotropic():
    errs = {}
    for blur in ((1.0, 1.0, 1.0), BLUR_ANISO):
        vol, truth = make_case(64, D, blur, 10.0)
        det = detect(vol, D)
        ex = _face_mask(vol.shape)
        fit = refine(vol, det.centres, 0.5 * D, blur=1.0, levels_first=False, exclude=ex)

        def refit(f, p, vol=vol, ex=ex):
            return refine(vol, f.centres, float(f.radii[0]), blur=max(f.blur, 0.1),
                          levels=(f.void, f.grain), levels_first=False, psf=p, exclude=ex)

        iso = score_detection(fit.centres, truth, vol.shape, D)["rms3d_inner"]
        f2, psf, info = fit_point_spread(vol, fit, refit, kind="auto", exclude=ex)
        auto = score_detection(f2.centres, truth, vol.shape, D)["rms3d_inner"]
        errs[blur] = (iso, auto, psf.ratio, 2 * float(f2.radii[0]))
        print(f"\nblur {blur}: isotropic model {iso:.5f} d, auto {auto:.5f} d, "
              f"ratio {psf.ratio:.3f} (true {RATIO_TRUE if blur == BLUR_ANISO else 1:.3f}), "
              f"d {2 * float(f2.radii[0]):.3f}")
    iso_ref = errs[(1.0, 1.0, 1.0)][1]
    iso_model, aniso_model, ratio, diam = errs[BLUR_ANISO]
    assert errs[(1.0, 1.0, 1.0)][2] == 1.0          # isotropic: no refit
    assert aniso_model <= TARGET_ANISO_OVER_ISO * iso_ref
    assert iso_model > TARGET_ANISO_OVER_ISO * iso_ref  # the isotropic model fails it
    assert ratio == pytest.approx(RATIO_TRUE, rel=0.1)  # 10 %: two refits from 1.0
    assert diam == pytest.approx(D, rel=0.01)


# ----------------------------------------------------------------------------- container

def _tube_scan():
    """A small DEM-free tube: random non-overlapping beads (d = 10 voxels) in a PMMA tube
    with a floor, scanned (parallel beam, beam hardening, Poisson, Hann FBP)."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing

    rng = np.random.default_rng(3)
    Rt, H = 3.2, 3.0  # tube radius and fill height, bead diameters
    pos = random_beads_in_tube(rng, Rt, H)
    pk = Packing(pos, 0.5, Cylinder((0.0, 0.0), Rt - 0.5, 0.5, H), units="mm", diameter=1.0)
    plan = R.plan_render(pk, 10, wall_thickness=0.3, margin=1.0)
    sc = S.Scanner(S.Beam.two_energy(0.02, 3.0), flux=2e3, gain_error=0.003,
                   detector_blur=0.5, filter="hann")
    vol = S.scan(plan, sc, seed=5)
    truth = np.asarray(plan.truth_xyz)[:, ::-1]
    return vol, truth, plan


#: axis within 0.5 voxel: the issue's brief; radius within 1.5 %: the glued or touching
#: beads at the wall smear the inner edge of the wall ring (measured -0.55 % here, -0.5 % on
#: pour_d12, -0.9 % on small_d12; the outer radius comes out within 0.1 %)
TOL_AXIS = 0.5
TOL_RADIUS = 0.015


@pytest.fixture(scope="module")
def tube():
    return _tube_scan()


def test_container_found_from_the_image(tube):
    from xct2kg.detect.container import find_container

    vol, truth, plan = tube
    info = plan.container
    grey = vol.astype(np.float64)
    # levels from the scan itself: void and grain medians at the true centres / far from
    # beads (what the detector's fit provides)
    zyx = np.round(truth).astype(int)
    ok = np.all((zyx >= 0) & (zyx < np.array(vol.shape)), axis=1)
    grain = float(np.median(grey[tuple(zyx[ok].T)]))
    c = find_container(vol, truth[ok], 10.0, (float(np.percentile(grey[grey > 0], 5)), grain))
    assert c is not None
    cy, cx = info["center_yx"]
    print(f"\ntube: axis ({c.center_yx[0]:.3f}, {c.center_yx[1]:.3f}) vs ({cy:.3f}, {cx:.3f}),"
          f" radius {c.radius:.3f} vs {info['r_in']:.3f}, floor {c.z_min:.2f} vs "
          f"{info['z_in']:.2f}, surface {c.z_max:.2f} (tube top {info['z_top']:.2f})")
    assert math.hypot(c.center_yx[0] - cy, c.center_yx[1] - cx) < TOL_AXIS
    assert c.radius == pytest.approx(info["r_in"], rel=TOL_RADIUS)
    assert c.z_min == pytest.approx(info["z_in"], abs=1.0)
    assert c.z_max < info["z_top"] + 0.5


def test_container_threads_same_bits(tube, monkeypatch):
    """The container's block loops on threads (issue 15): the same bits as one thread and
    one block, with small blocks (several per thread) and with more threads than blocks."""
    from xct2kg.detect import container as C

    vol, truth, _ = tube
    zyx = np.round(truth).astype(int)
    ok = np.all((zyx >= 0) & (zyx < np.array(vol.shape)), axis=1)
    grey = vol.astype(np.float64)
    levels = (float(np.percentile(grey[grey > 0], 5)), float(np.median(grey[tuple(zyx[ok].T)])))
    out = []
    for threads, chunk in ((1, 1 << 40), (2, 1 << 27), (3, 4 * vol.shape[2] * 7), (64, 1 << 27)):
        monkeypatch.setattr(C, "_threads", lambda n=threads: n)
        monkeypatch.setattr(C, "_CHUNK_BYTES", chunk)
        c = C.find_container(vol, truth[ok], 10.0, levels)
        assert c is not None
        out.append(c.to_dict())
    for d in out[1:]:
        assert d.keys() == out[0].keys()
        for k in d:
            assert np.array_equal(d[k], out[0][k], equal_nan=True), k


def test_cli_detect_writes_the_tube_as_cylinder_domain(tube, tmp_path):
    import json

    import tifffile

    from xct2kg.cli import main

    vol, truth, plan = tube
    tifffile.imwrite(tmp_path / "tube.tif", vol)
    out = tmp_path / "c.csv"
    assert main(["detect", str(tmp_path / "tube.tif"), "--diameter", "10", "--out", str(out),
                 "--quiet"]) == 0
    side = json.loads((tmp_path / "c.json").read_text())
    assert side["domain"]["kind"] == "cylinder"
    found = side["container"]
    info = plan.container
    assert math.dist(found["center_yx"], info["center_yx"]) < TOL_AXIS
    assert found["radius"] == pytest.approx(info["r_in"], rel=TOL_RADIUS)
    # the domain is where centres can lie, as the truth's: a bead radius inside the tube
    # and above the floor (the measured tube stays in "container")
    dom = side["domain"]
    d = side["detection"]["diameter"]
    assert dom["radius"] >= found["radius"] - d / 2 - 1e-9
    assert dom["radius"] == pytest.approx(info["r_in"] - 5.0, abs=0.5)
    assert dom["z_min"] == pytest.approx(info["z_in"] + 5.0, abs=1.0)


def test_no_container_in_a_box_render():
    from xct2kg.detect.container import find_container

    vol, truth = make_case(48, D, 1.0, 10.0)
    assert find_container(vol, truth, D, (0.0, 1.0)) is None


# ----------------------------------------------------------------------------- voxel size

#: centres of a stack with 2x coarser z sampling, detected after resampling, in physical
#: units: 3-D RMS against truth (measured 0.0044 d at d = 12, SNR 20, 48^3; the z sampling
#: halves the data and the interpolation blurs along z)
TOL_VOXEL_SIZE_RMS = 0.02


def test_voxel_size_resamples_and_reports_physical_units():
    from xct2kg.analyse import detect_stack
    from xct2kg.detect.voxels import parse_voxel_size
    from xct2kg.errors import InputError

    vol, truth = make_case(48, D, 1.0, 20.0)
    coarse = np.ascontiguousarray(vol[::2])        # z step 2: voxels (2, 1, 1)
    det, pk = detect_stack(coarse, D, voxel_size="2,1,1", units="mm", container=False)
    assert pk.units == "mm" and pk.voxel_size == (2.0, 1.0, 1.0)
    assert pk.diameter == pytest.approx(D, rel=0.01)
    zyx = np.asarray(pk.positions)[:, ::-1]
    shape_phys = (coarse.shape[0] * 2 - 1, vol.shape[1], vol.shape[2])
    r = score_detection(zyx, truth, shape_phys, D)
    print(f"\nvoxels (2, 1, 1): found {r['n_found']}/{r['n_needed']}, RMS "
          f"{r['rms3d_inner']:.5f} d, d {pk.diameter:.4f} mm")
    assert r["n_found"] == r["n_needed"] and r["false_pos"] == 0
    assert r["rms3d_inner"] < TOL_VOXEL_SIZE_RMS
    with pytest.raises(InputError):
        parse_voxel_size("1,0,1")
    with pytest.raises(InputError):
        parse_voxel_size("a,b")


def test_point_spread_refit_that_moves_the_diameter_is_not_trusted(monkeypatch):
    """A point-spread refit whose diameter leaves the Gaussian fit's by more than
    PSF_MAX_DIAMETER_CHANGE is dropped: the Gaussian fit is kept (the same centres as
    ``psf="gaussian"``) and the fallback says so (``psf="learned"`` gave +16 % on an
    anisotropic CT rescan)."""
    from xct2kg.detect import detect, pipeline

    vol, _ = make_case(40, 10.0, 1.0, 10.0)
    base = detect(vol, 10.0)
    kept = detect(vol, 10.0, psf="anisotropic")
    assert not any("moved the diameter" in f for f in kept.info["quality"]["fallbacks"])
    monkeypatch.setattr(pipeline, "PSF_MAX_DIAMETER_CHANGE", 0.0)
    dropped = detect(vol, 10.0, psf="anisotropic")
    assert any("moved the diameter" in f for f in dropped.info["quality"]["fallbacks"])
    assert np.array_equal(dropped.centres, base.centres)
    assert dropped.diameter == base.diameter
