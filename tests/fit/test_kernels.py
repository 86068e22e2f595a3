"""The compiled inner loop (src/spherecal/fit/_kernels.c) against the numpy path it replaces.

Both implementations run on the same problems: every model in 2 and 3 dimensions, every loss, with
and without the isotropy and gain priors, from good and bad starts, and through the whole fit. The
numpy path is the reference; the compiled one multiplies by reciprocals where numpy divides and sums
in another order, so the two agree to rounding, not bit for bit.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import spherecal
from spherecal.fit import geometric
from spherecal.simulate import simulate

kernels = geometric._kernels
REQUESTED = os.environ.get("SPHERECAL_NO_KERNELS", "").strip().lower() not in ("", "0", "false", "no")
# a skip CI accepts (tests/conftest.py): test-all runs the fit's tests a second time on the numpy path
NUMPY_PATH_REQUESTED = "the numpy path was requested (SPHERECAL_NO_KERNELS)"
# where no compiler built the extension the tests below skip, and under CI=true such a skip fails
needs_kernels = pytest.mark.skipif(kernels is None, reason=NUMPY_PATH_REQUESTED if REQUESTED else
                                   "the compiled kernels were not built (no C compiler at install)")


def test_the_compiled_kernels_are_built():
    """pip install builds src/spherecal/fit/_kernels.c where a C compiler is found (CI installs one):
    without it every figure of bench/speed.py would be the fallback's."""
    if REQUESTED:
        pytest.skip(NUMPY_PATH_REQUESTED)
    if kernels is None:
        pytest.skip("the compiled kernels were not built (no C compiler at install)")
    assert geometric.KERNELS == "compiled"


class _Paths:
    """``numpy_path(True)`` runs what follows on the numpy implementation, ``numpy_path(False)`` on the
    compiled one; ``numpy_path.both(call)`` gives ``call()`` on each: (numpy result, compiled result)."""

    def __init__(self, monkeypatch):
        self._monkeypatch = monkeypatch

    def __call__(self, on: bool):
        self._monkeypatch.setattr(geometric, "_kernels", None if on else kernels)

    def both(self, call):
        self(True)
        reference = call()
        self(False)
        return reference, call()


@pytest.fixture
def numpy_path(monkeypatch):
    return _Paths(monkeypatch)


def _problem(rng, d, model, outliers=0.0):
    n = 400
    v = rng.normal(size=(n, d))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    A = np.eye(d) + 0.05 * rng.normal(size=(d, d))
    x = v @ np.linalg.inv(0.5 * (A + A.T)).T + 0.1 * rng.normal(size=d) + 0.003 * rng.normal(size=(n, d))
    k = int(outliers * n)
    x[:k] *= 1.6
    M0 = np.eye(d) * (1.0 + 0.02 * rng.normal())
    theta0 = np.concatenate([0.02 * rng.normal(size=d), geometric.params_of(model, d, M0)])
    return x, theta0


PRIORS = [None, 0.1, geometric.Prior(tau=0.1, log_gain0=0.05, gain_sigma=0.02), geometric.Prior(tau=None, log_gain0=-0.1,
                                                                                                 gain_sigma=0.5)]


@needs_kernels
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("model", geometric.MODELS)
@pytest.mark.parametrize("loss", ["linear", "huber", "tukey"])
@pytest.mark.parametrize("prior", range(len(PRIORS)))
def test_lm_matches_numpy(d, model, loss, prior, numpy_path):
    rng = np.random.default_rng([d, len(model), len(loss), prior])
    x, theta0 = _problem(rng, d, model, outliers=0.1 if loss != "linear" else 0.0)
    sigma = 0.01
    (tn, fn, itn, cn), (tc, fc, itc, cc) = numpy_path.both(
        lambda: geometric._lm(x, model, theta0.copy(), loss, sigma, PRIORS[prior], 100, 1e-12, 1e-15))
    # theta in normalised coordinates (radius 1): the two stop within rounding of the same optimum
    # (a Huber objective is flat to 1e-15 over ~1e-9 of theta near it)
    np.testing.assert_allclose(tc, tn, rtol=0, atol=1e-7)
    assert fc == pytest.approx(fn, rel=1e-8, abs=1e-12)
    assert abs(itc - itn) <= 2
    assert cc == cn or max(itc, itn) == 100  # converging on the last allowed iteration or not: rounding


@needs_kernels
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("model", geometric.MODELS)
def test_distances_match_numpy(d, model, numpy_path):
    rng = np.random.default_rng([d, len(model)])
    x, theta0 = _problem(rng, d, model)
    X = geometric._columns(x)
    ref, got = numpy_path.both(lambda: geometric.distances_of_columns(theta0, X, model))
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-15)


@needs_kernels
@pytest.mark.parametrize("bad", ["nan", "inf", "singular"])
def test_lm_degenerate_starts_match_numpy(bad, numpy_path):
    """A start the objective cannot be evaluated at: both stop at once, with the same flags."""
    rng = np.random.default_rng(7)
    x, theta0 = _problem(rng, 3, "full")
    theta0 = theta0.copy()
    if bad == "nan":
        theta0[4] = np.nan
    elif bad == "inf":
        theta0[0] = np.inf
    else:
        theta0[3:] = 0.0  # M = 0: every distance -1/1e-12
    (tn, fn, itn, cn), (tc, fc, itc, cc) = numpy_path.both(
        lambda: geometric._lm(x, "full", theta0.copy(), "tukey", 0.01, 0.1, 100, 1e-12, 1e-15))
    np.testing.assert_array_equal(np.isfinite(tc), np.isfinite(tn))
    np.testing.assert_allclose(tc[np.isfinite(tc)], tn[np.isfinite(tn)], atol=1e-9)
    assert (itc, cc) == (itn, cn)
    assert (np.isnan(fc) and np.isnan(fn)) or fc == pytest.approx(fn, rel=1e-9)


@needs_kernels
@pytest.mark.parametrize("case", ["full sphere", "outliers", "partial", "planar"])
def test_whole_fit_matches_numpy(case, numpy_path):
    """Every stage that uses the kernels, through the public fit: the same calibration and figures."""
    kw = dict(n=1500, seed=3, scale=(1.05, 0.97, 1.01), cross=(0.02, -0.01, 0.01), offset=(0.2, -0.1, 0.05))
    kw.update({"outliers": dict(outliers=0.05), "partial": dict(coverage="cap", cap_angle=70.0),
               "planar": dict(coverage="yaw")}.get(case, {}))
    x = simulate(**kw).raw
    a, b = numpy_path.both(lambda: spherecal.fit(x, checks=False))
    assert a.model == b.model
    field = a.field
    np.testing.assert_allclose(b.offset, a.offset, atol=1e-7 * field)
    np.testing.assert_allclose(b.matrix * b.field, a.matrix * a.field, atol=1e-7)
    assert b.quality.n_outliers == a.quality.n_outliers
    assert b.quality.residual_rms_percent == pytest.approx(a.quality.residual_rms_percent, rel=1e-6)


LM_ARGS = (0.01, 0.1, np.nan, 0.0, 10, 1e-12, 1e-15)  # sigma, tau, log_gain0, gain_sigma, max_iter, tol, ftol


def _misaligned(shape):
    buf = np.zeros(int(np.prod(shape)) * 8 + 8, dtype=np.uint8)
    return np.ndarray(shape, dtype=np.float64, buffer=buf, offset=1)


@needs_kernels
@pytest.mark.parametrize("case, call, error, message", [
    ("theta too short", lambda: kernels.lm(np.zeros(4), np.zeros((3, 10)), 3, 2, 0, *LM_ARGS), ValueError,
     r"theta must be an aligned float64 array of shape \(9,\)"),
    ("d out of range", lambda: kernels.distances(np.zeros(9), np.zeros((3, 10)), 4, 2, np.empty(10)), ValueError,
     "d must be 2 or 3"),
    ("loss out of range", lambda: kernels.lm(np.zeros(9), np.zeros((3, 10)), 3, 2, 7, *LM_ARGS), ValueError,
     "loss must be"),
    ("out too short", lambda: kernels.distances(np.zeros(9), np.zeros((3, 10)), 3, 2, np.empty(3)), ValueError,
     r"out must be an aligned float64 array of shape \(10,\)"),
    ("J of the wrong shape", lambda: kernels.jacobian(np.zeros(9), np.zeros((3, 10)), 3, 2, np.empty(10),
                                                      np.empty((10, 9))), ValueError, r"shape \(9, 10\)"),
    ("readings as rows", lambda: kernels.distances(np.zeros(9), np.zeros((10, 3)), 3, 2, np.empty(10)), ValueError,
     r"X must be an aligned float64 array of shape \(3, n\)"),
    ("float32 readings", lambda: kernels.objective(np.zeros(9), np.zeros((3, 10), np.float32), 3, 2, 0, 0.01, 0.1,
                                                   np.nan, 0.0), ValueError, "X must be an aligned float64"),
    ("int64 theta", lambda: kernels.lm(np.zeros(9, np.int64), np.zeros((3, 10)), 3, 2, 0, *LM_ARGS), ValueError,
     "theta must be an aligned float64"),
    ("bytes for readings", lambda: kernels.distances(np.zeros(9), bytes(240), 3, 2, np.empty(10)), ValueError,
     "X must be an aligned float64"),
    ("not C-contiguous", lambda: kernels.lm(np.zeros(9), np.zeros((10, 3)).T, 3, 2, 0, *LM_ARGS), TypeError,
     "X must be a C-contiguous float64 array"),
    ("read-only theta", lambda: kernels.lm(np.zeros(9).setflags(write=False) or np.frombuffer(bytes(72)),
                                           np.zeros((3, 10)), 3, 2, 0, *LM_ARGS), TypeError,
     "theta must be a writable C-contiguous"),
    ("misaligned readings", lambda: kernels.distances(np.zeros(9), _misaligned((3, 10)), 3, 2, np.empty(10)),
     ValueError, "X must be an aligned float64"),
])
def test_kernels_refuse_bad_buffers(case, call, error, message):
    """The raw entry points check every array (dtype, shape, layout, alignment, writability) before
    touching a reading: garbage in raises, it is never read as readings."""
    with pytest.raises(error, match=message):
        call()


@needs_kernels
def test_negative_iteration_budget_is_none(numpy_path):
    x, theta0 = _problem(np.random.default_rng(3), 3, "full")
    for on in (True, False):
        numpy_path(on)
        theta, f, it, ok = geometric._lm(x, "full", theta0.copy(), "tukey", 0.01, 0.1, max_iter=-3)
        assert it == 0 and not ok
        np.testing.assert_array_equal(theta, theta0)


def test_a_gain_prior_is_finite_or_off():
    with pytest.raises(ValueError, match="Prior.log_gain0: expected a finite number or None"):
        geometric.Prior(tau=0.1, log_gain0=np.nan, gain_sigma=0.1)
    with pytest.raises(ValueError, match="Prior.gain_sigma"):
        geometric.Prior(tau=0.1, log_gain0=0.0, gain_sigma=np.inf)
    assert geometric.Prior(tau=np.nan).tau != geometric.Prior(tau=np.nan).tau  # a NaN tau stays "off"


@needs_kernels
def test_a_start_the_objective_cannot_be_evaluated_at_is_not_converged(numpy_path):
    """A NaN reading (or least squares at sigma = 0) makes the objective NaN or infinite at the start:
    no step is taken, and neither path calls that a convergence."""
    x, theta0 = _problem(np.random.default_rng(5), 3, "full")
    bad = x.copy()
    bad[7, 1] = np.nan
    for on in (True, False):
        numpy_path(on)
        for xs, loss, sigma in ((bad, "tukey", 0.01), (x, "linear", 0.0)):
            with np.errstate(all="ignore"):
                theta, f, it, ok = geometric._lm(xs, "full", theta0.copy(), loss, sigma, 0.1)
            assert not np.isfinite(f) and not ok
            np.testing.assert_array_equal(theta, theta0)


def test_numpy_path_on_request(tmp_path):
    """SPHERECAL_NO_KERNELS=1 selects the numpy path (the reference the benchmarks compare with)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "from spherecal.fit import geometric; print(geometric.KERNELS)"],
                       capture_output=True, text=True, env={**os.environ, "SPHERECAL_NO_KERNELS": "1"})
    assert r.stdout.strip() == "numpy"


def test_median_is_numpys():
    """geometric.median (robust_sigma's) returns numpy.median's value, NaN included."""
    rng = np.random.default_rng(0)
    for n in [*range(1, 30), 1499, 1500]:
        for t in range(8):
            a = rng.normal(size=n)
            if t == 1:
                a = np.round(a, 1)  # ties
            if t == 2:
                a[rng.integers(n, size=2)] = np.nan
            if t == 3:
                a[:] = np.inf
            want, got = float(np.median(a)), geometric.median(a)
            assert (np.isnan(want) and np.isnan(got)) or want == got, (n, t, want, got)
    assert np.isnan(geometric.median(np.zeros(0)))


@needs_kernels
def test_lm_beyond_the_kept_surface_store(numpy_path):
    """More readings than the kernel keeps surface quantities for between steps (65 536): it
    recomputes them per block, with the same answer."""
    rng = np.random.default_rng(11)
    v = rng.normal(size=(70000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    x = v * np.array([1.05, 0.97, 1.0]) + np.array([0.1, -0.05, 0.02]) + 0.003 * rng.normal(size=(70000, 3))
    theta0 = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    ref, got = numpy_path.both(lambda: geometric._lm(x, "full", theta0.copy(), "tukey", 0.003, 0.1, 100, 1e-12, 1e-15))
    np.testing.assert_allclose(got[0], ref[0], atol=1e-9)
    assert got[3] == ref[3]
