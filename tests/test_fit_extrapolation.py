"""The fit's extrapolation of its slow mode (issue 15, detection throughput).

On CT scans :func:`xct2kg.detect.fit.refine` converges linearly: the global parameters and
the grains trade against each other and the steps shrink by a steady ratio (~0.4 in the
final fit of pour_d12, 0.5-0.6 in the refit of small_d12). Once two plain steps in a row
show that ratio the step is extrapolated to the limit (Aitken), then a plain step follows.
Checked here: a fit whose steps never keep a steady ratio (a render's fit from the true
centres: its steps alternate in sign) is the same to the bit; and a fit with a steady slow
mode (made here by under-relaxing the global steps by 0.6, the ratio of the CT scans' fits)
stops no farther from the fixed point, in fewer iterations.
"""

import numpy as np
import pytest

from xct2kg.detect import fit as F

from ._common import make_case


@pytest.fixture(scope="module")
def case():
    """A d = 12 render (blur 1, SNR 10) and its truth."""
    return make_case(64, 12.0, 1.0, 10.0)


def _fit(vol, c0, mp, *, on=True, relax=None, tol=5e-3, max_iter=40):
    with mp.context() as m:
        if not on:
            m.setattr(F, "EXTRAP_RHO", (0.0, 0.0))
        if relax is not None:
            js = F._joint_step

            def slow(*a, **k):
                step, dglob, names = js(*a, **k)
                return step, relax * dglob, names

            m.setattr(F, "_joint_step", slow)
        return F.refine(vol, c0, 6.24, blur=1.3, levels=(0.05, 0.95), levels_first=False,
                        tol=tol, max_iter=max_iter, radius_bounds=(4.0, 9.0))


def test_no_steady_ratio_same_bits(case, monkeypatch):
    vol, truth = case
    a = _fit(vol, truth, monkeypatch)
    b = _fit(vol, truth, monkeypatch, on=False)
    assert a.n_iter == b.n_iter > 3
    assert np.array_equal(a.centres, b.centres) and a.s == b.s and a.radii[0] == b.radii[0]
    assert a.grain == b.grain and a.void == b.void
    assert np.array_equal(a.centre_std, b.centre_std, equal_nan=True)


def test_slow_mode_extrapolated_to_the_same_fixed_point(case, monkeypatch):
    vol, truth = case
    exact = _fit(vol, truth, monkeypatch, on=False, tol=1e-5, max_iter=80)
    plain = _fit(vol, truth, monkeypatch, on=False, relax=0.6)
    fast = _fit(vol, truth, monkeypatch, relax=0.6)
    assert plain.converged and fast.converged
    # the same grains as the plain iteration (a grain cut by a face may leave the volume
    # in either: the fits all drop the same one here)
    assert np.array_equal(fast.alive, plain.alive)
    ok = exact.alive & plain.alive
    assert ok.sum() >= exact.alive.sum() - 2
    sd = float(np.nanmedian(exact.centre_std))

    def off(f):
        return float(np.sqrt(np.mean((f.centres[ok] - exact.centres[ok]) ** 2)))

    print(f"\niterations: plain {plain.n_iter}, extrapolated {fast.n_iter} (to 1e-5: "
          f"{exact.n_iter}); centres off the fixed point (RMS per axis): plain "
          f"{off(plain):.1e}, extrapolated {off(fast):.1e} voxels (centre sd {sd:.3f}); "
          f"R {plain.radii[0] - exact.radii[0]:+.1e} / {fast.radii[0] - exact.radii[0]:+.1e}"
          f" (sd {exact.radius_std_model:.1e}), s {plain.s - exact.s:+.1e} / "
          f"{fast.s - exact.s:+.1e} (sd {exact.s_std:.1e})")
    assert fast.n_iter < plain.n_iter
    # no farther from the fixed point than the plain iteration stops (the under-relaxed
    # globals stop it early, several standard errors off: the tolerance is on the step):
    # within 10 % of its distance plus a twentieth of the standard errors
    assert off(fast) < 1.1 * off(plain) + 0.05 * sd
    for f_, e_, sd_ in ((lambda f: f.radii[0], exact.radii[0], exact.radius_std_model),
                        (lambda f: f.s, exact.s, exact.s_std),
                        (lambda f: f.grain, exact.grain, 1e-3),
                        (lambda f: f.void, exact.void, 1e-3)):
        assert abs(f_(fast) - e_) < 1.1 * abs(f_(plain) - e_) + 0.05 * sd_


def test_step_ratio():
    prev = np.array([1.0, -2.0, 0.5])
    assert F._step_ratio(0.4 * prev, prev) == pytest.approx((0.4, 1.0))
    assert F._step_ratio(-0.4 * prev, prev) == pytest.approx((-0.4, -1.0))
    assert F._step_ratio(np.zeros(3), prev) == (0.0, 0.0)
    rho, cosv = F._step_ratio(np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    assert rho == 0.0 and cosv == 0.0


def test_fit_take_indexes_every_per_grain_array():
    """``Fit.take``: the per-grain arrays indexed, the globals and the record kept."""
    from xct2kg.detect.fit import Fit

    n = 6
    rng = np.random.default_rng(3)
    moving = np.array([True, False, True, False, False, True])
    fit = Fit(centres=rng.normal(size=(n, 3)), radii=rng.uniform(4, 6, n), s=1.1, void=0.01,
              grain=0.98, alive=np.array([True] * 5 + [False]), noise=0.1,
              residual=rng.uniform(size=n), n_iter=7, converged=True, radius_std=0.01,
              s_std=0.02, centre_std=rng.uniform(size=(n, 3)), masked=rng.uniform(size=n),
              n_moving=3, moving=moving)
    keep = np.array([True, True, False, True, False, True])
    sub = fit.take(keep)
    assert len(sub) == 4
    for name in ("centres", "radii", "alive", "residual", "centre_std", "masked", "moving"):
        np.testing.assert_array_equal(getattr(sub, name), getattr(fit, name)[keep])
        assert not getattr(sub, name).flags.writeable
    assert (sub.s, sub.void, sub.grain, sub.noise, sub.n_iter, sub.converged) == \
        (fit.s, fit.void, fit.grain, fit.noise, fit.n_iter, fit.converged)
    assert sub.n_moving == 2
