"""Tests of the scanner mode (issue 12 item 1): projections, polychromatic beam, rings,
Poisson photons, FBP, reconstruction circle, determinism, files and the command line.

Numbers are checked against known truth: the attenuation of a uniform disk, the cupping of
a uniform cylinder predicted by the inverse Abel transform of its polychromatic projections,
the positions of the detector pixels whose gains are off, and the 1/flux law of the noise.
Lengths in voxels, attenuation in 1/voxel, grey levels in float32 units (void 0, grain 1 at
the beam's effective attenuation).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate

from synthetic import render as R
from synthetic import scanner as S
from xct2kg.cli import main
from xct2kg.errors import InputError
from xct2kg.packing import Cylinder, Packing, read_packing
from xct2kg.stack import read_stack, truth_path

MU = 0.02                  # 1/voxel: a glass bead at ~20 um voxels, 40 keV
TOL_DISK = 0.005           # 0.5 %: Joseph projector + ramp FBP of an exact disk (measured 0.1 %)
TOL_ABEL = 0.006           # 0.6 % of the grain level: FBP vs the Abel prediction of cupping
NOISE_RATIO_TOL = 0.15     # 15 %: variance ratio from ~4000 correlated pixels per case
N = 96                     # slice size of the fast phantoms
R_DISK = 30.0              # disk radius (voxels)

BACKENDS = ["astra", "skimage"] if S.astra_available() else ["skimage"]
needs_astra = pytest.mark.skipif(not S.astra_available(), reason="astra-toolbox not installed")


def _radius(n=N):
    y = np.arange(n) - (n - 1) / 2.0
    return np.hypot(y[:, None], y[None, :])


def _disk(nz=2, radius=R_DISK, wall=0.0):
    return S.cylinder_phantom(nz, N, radius, wall)


def _abel_prediction(beam: S.Beam, radius: float, r: float) -> float:
    """Exact FBP of a uniform disk of grain under a polychromatic beam, at distance ``r``
    from the axis, in units of ``beam.mu_grain_eff``.

    The log projection of the disk at detector position t is ``p(t) = -ln sum_e s_e
    exp(-mu_e L)``, ``L = 2 sqrt(R^2 - t^2)``; the inverse Abel transform
    ``f(r) = -1/pi int_r^R p'(t) / sqrt(t^2 - r^2) dt`` becomes, with ``t^2 = r^2 + a^2
    sin^2(phi)`` and ``a^2 = R^2 - r^2``, ``f(r) = 2/pi int_0^{pi/2} mu_h(2 a cos phi) dphi``
    where ``mu_h(L) = sum s_e mu_e e^{-mu_e L} / sum s_e e^{-mu_e L}`` is the attenuation
    of the beam hardened by a path L.
    """
    s = np.asarray(beam.weights)
    mu = np.asarray(beam.mu_grain)
    a = np.sqrt(radius ** 2 - r ** 2)

    def mu_h(phi):
        e = s * np.exp(-mu * 2 * a * np.cos(phi))
        return float(np.dot(e, mu) / e.sum())

    return 2 / np.pi * integrate.quad(mu_h, 0, np.pi / 2)[0] / beam.mu_grain_eff


# --------------------------------------------------------------------------- reconstruction

@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("filt", ["ramp", "hann"])
def test_fbp_recovers_disk_attenuation(backend, filt):
    g, _ = _disk()
    sc = S.Scanner(S.Beam.monochromatic(MU), flux=None, filter=filt, backend=backend)
    v = S.scan_fields(g, sc)
    inner = _radius() < R_DISK - 6
    assert abs(v[:, inner].mean() - 1.0) < TOL_DISK
    assert v[:, inner].std() < 2 * TOL_DISK
    # the void around the disk reconstructs to 0 (inside the circle)
    ring = (_radius() > R_DISK + 6) & (_radius() < N / 2 - 4)
    assert abs(v[:, ring].mean()) < TOL_DISK


def test_volume_is_zero_outside_circle_and_not_inside():
    g, w = _disk(wall=3.0)
    for dtype in ("float32", "uint16"):
        sc = S.Scanner(S.Beam.two_energy(MU, 2.0), flux=1e3, gain_error=0.01, dtype=dtype,
                       psf=(1.0, 0.8, 0.8))
        v = S.scan_fields(g, sc, seed=1, wall=w)
        out = ~S.reconstruction_circle(N, N)
        # radius (N - 1) / 2: 21.5 % of a large square, 23 % of this one
        assert out.mean() == pytest.approx(1 - np.pi * (N - 1) ** 2 / (4 * N * N), abs=0.005)
        assert np.all(v[:, out] == 0)
        assert np.mean(v[:, ~out] != 0) > 0.99


def test_cupping_matches_abel_prediction_and_grows_with_hardening():
    g, _ = _disk(radius=40.0)
    r = _radius()
    centre, edge = r < 3, (r > 32) & (r < 34)  # 80-85 % of the radius
    cups = []
    for hardening in (1.0, 2.0, 4.0):
        beam = S.Beam.two_energy(MU, hardening)
        v = S.scan_fields(g, S.Scanner(beam, flux=None, filter="ramp"))[1]
        c, e = v[centre].mean(), v[edge].mean()
        assert c == pytest.approx(_abel_prediction(beam, 40.0, 0.0), abs=TOL_ABEL)
        assert e == pytest.approx(np.mean([_abel_prediction(beam, 40.0, x)
                                           for x in (32.5, 33.0, 33.5)]), abs=TOL_ABEL)
        cups.append(e / c - 1)
    assert abs(cups[0]) < TOL_ABEL           # monochromatic: no cupping
    assert 0.02 < cups[1] < cups[2]          # measured 5 % and 17 %


# --------------------------------------------------------------------------- detector

def _ring_profile(img, mask):
    """Mean of ``img`` over ``mask`` in radius bins [k, k + 1) (bin k is the radius k + 1/2
    of detector pixels at half-integer offsets t)."""
    rb = np.floor(_radius()).astype(int)
    num = np.bincount(rb[mask], img[mask], minlength=N)
    den = np.bincount(rb[mask], minlength=N)
    return num / np.maximum(den, 1)


@needs_astra
def test_rings_sit_at_the_radii_of_the_bad_detector_pixels():
    """A detector pixel at offset t with gain 1 + g adds -ln(1 + g) to every projection at
    t: in a 180 deg parallel scan it draws a half ring of radius |t| (the half where the
    rays through that pixel are tangent); the pixel at -t draws the other half."""
    g, _ = _disk()
    beam = S.Beam.monochromatic(MU)
    ideal = S.scan_fields(g, S.Scanner(beam, flux=None), seed=3)
    ringed = S.scan_fields(g, S.Scanner(beam, flux=None, gain_error=0.01), seed=3)
    y = np.arange(N) - (N - 1) / 2.0
    upper = np.broadcast_to(y[:, None] > 0, (N, N))   # astra: rays with t < 0 are tangent here
    t = np.arange(N) - (N - 1) / 2.0
    inside = _radius() < N / 2 - 1
    for k in range(2):  # each slice has its own detector row of gains
        diff = ringed[k] - ideal[k]
        gain = S._slice_rng(3, S._STREAM_CT_GAIN, k).standard_normal(N)
        for half, side in ((upper, t < 0), (~upper, t > 0)):
            prof = _ring_profile(diff, half & inside)
            r = np.abs(t[side])
            sel = (r > 3) & (r < N / 2 - 3)
            # more gain, more counts, a smaller projection: a darker ring
            corr = np.corrcoef(prof[np.floor(r).astype(int)][sel], -gain[side][sel])[0, 1]
            assert corr > 0.6  # measured 0.75-0.77
    # no gain error, no rings: the radial profile of the disk interior is flat to the FBP's
    # ripple (rms 0.003), a tenth of the rings' (rms 0.06 of the contrast at 1 % gain error)
    for half in (upper, ~upper):
        flat = _ring_profile(ideal[0], half & inside)[3:int(R_DISK) - 5]
        rings = _ring_profile(ringed[0], half & inside)[3:int(R_DISK) - 5]
        assert np.std(flat) < 0.1 * np.std(rings)


def test_noise_variance_scales_as_inverse_flux():
    g, _ = _disk(nz=2)
    beam = S.Beam.monochromatic(MU)
    ideal = S.scan_fields(g, S.Scanner(beam, flux=None))
    inner = _radius() < N / 2 - 6
    var = {}
    for flux in (2e3, 2e4):
        v = S.scan_fields(g, S.Scanner(beam, flux=flux), seed=7)
        var[flux] = np.var((v - ideal)[:, inner])
    assert var[2e3] / var[2e4] == pytest.approx(10.0, rel=NOISE_RATIO_TOL)


def test_detector_blur_smooths_noise_and_edges():
    g, _ = _disk()
    beam = S.Beam.monochromatic(MU)
    sharp = S.scan_fields(g, S.Scanner(beam, flux=2e3), seed=2)
    soft = S.scan_fields(g, S.Scanner(beam, flux=2e3, detector_blur=1.5), seed=2)
    inner = _radius() < R_DISK - 6
    assert np.std(soft[:, inner]) < 0.6 * np.std(sharp[:, inner])
    edge = np.abs(_radius() - R_DISK) < 0.5
    assert abs(soft[:, edge].mean() - 0.5) < 0.05  # the blurred edge passes half height


# --------------------------------------------------------------------------- determinism

def _plan():
    rng = np.random.default_rng(4)
    xs = [(x, y, z) for x in (-1.2, 0, 1.2) for y in (-1.2, 0, 1.2) for z in (0.6, 1.8)]
    pos = np.array(xs) + rng.uniform(-0.05, 0.05, (len(xs), 3))
    p = Packing(pos, 0.5, Cylinder((0.0, 0.0), 2.2, 0.0, 2.4), units="mm", diameter=1.0)
    return R.plan_render(p, 8, wall_thickness=0.3)


def test_same_seed_identical_and_chunks_equal_whole():
    plan = _plan()
    sc = S.Scanner(S.Beam.two_energy(MU, 2.5), flux=5e3, gain_error=0.005,
                   detector_blur=0.7, psf=(1.2, 0.6, 0.6), filter="shepp-logan")
    a = S.scan(plan, sc, seed=11)
    b = S.scan(plan, sc, seed=11)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, S.scan(plan, sc, seed=12))
    nz = plan.shape[0]
    part = S.scan_block(plan, sc, seed=11, z0=5, z1=nz - 4)
    assert np.array_equal(part, a[5:nz - 4])
    chunks = np.concatenate([blk for _, blk in S.iter_scan_chunks(plan, sc, 11, 3)])
    assert np.array_equal(chunks, a)


@needs_astra
def test_fan_beam_rebinning_matches_parallel_projection_and_recovers_disk():
    from scipy import ndimage

    rng = np.random.default_rng(0)
    img = ndimage.gaussian_filter(rng.uniform(0, 1, (N, N)) * S.reconstruction_circle(N, N),
                                  2.0)
    fan = S._Fan(N, N, 400, "ramp", 3.0, 1.0)
    par = fan.parallel
    try:
        reb = fan.rebin(fan.project(img))
        ref = par.project(img)
        assert np.abs(reb - ref).mean() < 2e-3 * np.abs(ref).mean()
    finally:
        fan.close()
    g, _ = _disk()
    v = S.scan_fields(g, S.Scanner(S.Beam.monochromatic(MU), geometry="fan", flux=None))
    assert abs(v[:, _radius() < R_DISK - 6].mean() - 1.0) < 2 * TOL_DISK


def test_beam_and_scanner_validation():
    b = S.Beam.two_energy(0.01, hardening=3.0, wall_ratio=0.5, low_weight=0.3)
    assert b.mu_grain_eff == pytest.approx(0.01, rel=1e-12)
    assert b.mu_wall_eff == pytest.approx(0.005, rel=1e-12)
    assert b.mu_grain[0] / b.mu_grain[1] == pytest.approx(3.0)
    assert b.mu_wall[0] / b.mu_wall[1] == pytest.approx(np.sqrt(3.0))
    for bad in (dict(hardening=0.5), dict(wall_ratio=-1), dict(low_weight=1.0)):
        with pytest.raises(InputError):
            S.Beam.two_energy(0.01, **bad)
    for bad in (dict(geometry="cone"), dict(filter="cosine"), dict(flux=0),
                dict(gain_error=-0.1), dict(n_angles=3), dict(psf=-1.0), dict(dtype="int8"),
                dict(grey={"void": 1.0, "grain": 1.0})):
        with pytest.raises(InputError):
            S.Scanner(b, **bad)
    with pytest.raises(InputError):
        S.scan_fields(np.zeros((1, 96, 96)), S.Scanner(b, geometry="fan", backend="skimage"))
    plan = _plan()
    tb = S.beam_for_transmission(plan, 0.3, 2.0)
    # check the scale: the longest ray of the middle slice transmits 30 % (monochromatic)
    z = int(round(plan.centres_zyx[:, 0].mean()))
    f, w = R._occupancy(plan, z, z + 1)
    longest = (tb.mu_grain_eff * f[0].sum(0, dtype=np.float64)
               + tb.mu_wall_eff * w[0].sum(0, dtype=np.float64)).max()
    assert np.exp(-longest) == pytest.approx(0.3, rel=1e-9)


# --------------------------------------------------------------------------- files and CLI

def test_cli_ct_writes_stack_truth_and_metadata(tmp_path, capsys):
    from xct2kg.packing import write_packing

    plan = _plan()
    write_packing(plan.packing, tmp_path / "p.csv")
    out = tmp_path / "ct" / "S.tif"
    args = ["render", str(tmp_path / "p.csv"), "--voxels-per-diameter", "8", "--ct",
            "--ct-hardening", "2.5", "--ct-gain-error", "0.004", "--ct-filter", "hann",
            "--ct-flux", "5000", "--blur", "1.2", "0.6", "0.6", "--seed", "3",
            "--wall-thickness", "0.3", "--quiet", "--out", str(out)]
    assert main(args) == 0
    st = read_stack(out)
    assert st.data.dtype == np.uint16 and st.metadata["imaging"]["kind"] == "ct"
    assert st.metadata["imaging"]["filter"] == "hann"
    assert st.metadata["imaging"]["psf"] == [1.2, 0.6, 0.6]
    nz, ny, nx = st.data.shape
    assert np.all(st.data[:, ~S.reconstruction_circle(ny, nx)] == 0)
    truth = read_packing(truth_path(out))
    assert truth.n == plan.packing.n
    assert np.allclose(truth.positions, plan.truth_xyz)
    # the file equals the in-memory scan of the same plan and seed
    sc = S.Scanner(S.beam_for_transmission(plan, 0.25, 2.5, 0.4), flux=5000,
                   gain_error=0.004, filter="hann", psf=(1.2, 0.6, 0.6), dtype="uint16")
    assert np.array_equal(np.asarray(st.data), S.scan(plan, sc, seed=3))
    assert S.Scanner.from_json(st.metadata["imaging"]) == sc
    for bad in (["--snr", "5"], ["--ct-transmission", "1.5"], ["--ct-hardening", "0.5"],
                ["--ct-geometry", "fan", "--ct-backend", "skimage"], ["--ct-flux", "-1"],
                ["--ct-angles", "2"], ["--ct-filter", "cosine"], ["--ct-gain-error", "0.5"],
                ["--chunk-slices", "0"], ["--memory-budget", "0.01"]):
        capsys.readouterr()
        try:
            rc = main(["render", str(tmp_path / "p.csv"), "--voxels-per-diameter", "8",
                       "--ct", *bad, "--quiet", "--out", str(tmp_path / "b.tif")])
        except SystemExit as exc:  # argparse's own checks (choices) exit from parse_args
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "error" in err, bad
        assert not (tmp_path / "b.tif").exists()


def test_without_astra_auto_falls_back_to_skimage(monkeypatch):
    monkeypatch.setattr(S, "astra_available", lambda: False)
    b = S.Beam.monochromatic(MU)
    assert S.Scanner(b).resolved_backend == "skimage"
    g, _ = _disk(nz=1)
    v = S.scan_fields(g, S.Scanner(b, flux=None))
    assert abs(v[:, _radius() < R_DISK - 6].mean() - 1.0) < TOL_DISK
    with pytest.raises(InputError, match="astra-toolbox"):
        S.scan_fields(g, S.Scanner(b, backend="astra"))
    with pytest.raises(InputError, match="fan beam needs"):
        S.scan_fields(g, S.Scanner(b, geometry="fan"))
