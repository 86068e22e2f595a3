"""The algebraic starts and the paper baseline."""

import numpy as np
import pytest

import spherecal
from spherecal.fit import algebraic
from spherecal.simulate import simulate
from tests.conftest import BOARD


def test_paper_baseline_equals_hand_computation():
    sim = simulate(600, noise=0.004, seed=11, scale=(1.1, 0.9, 1.05), offset=(0.4, -0.1, 0.2))
    x = sim.raw
    # the published method, by hand: centre by the mean, OLS of [x^2 y^2 z^2] theta = 1
    c = x.mean(axis=0)
    D = (x - c) ** 2
    theta = np.linalg.lstsq(D, np.ones(len(x)), rcond=None)[0]
    a = 1 / np.sqrt(theta)
    cal = spherecal.fit(x, method="paper")
    F = np.prod(a) ** (1 / 3)
    assert cal.offset == pytest.approx(c, rel=1e-12, abs=1e-12)
    assert np.diag(cal.matrix) == pytest.approx(F / a, rel=1e-9)
    assert cal.field == pytest.approx(F, rel=1e-9)
    assert np.allclose(cal.matrix - np.diag(np.diag(cal.matrix)), 0)
    with_field = spherecal.fit(x, method="paper", field=2.0)
    assert np.diag(with_field.matrix) == pytest.approx(2.0 / a, rel=1e-9)


def test_li_griffiths_exact_on_noise_free_ellipsoid():
    sim = simulate(300, noise=0.0, seed=1, **BOARD)
    cal = spherecal.fit(sim.raw, method="li-griffiths")
    assert sim.score(cal)["norm_rms"] < 1e-9


def test_als_estimates_the_noise_and_removes_the_bias():
    sim = simulate(20000, coverage="hemisphere", noise=0.03, seed=2)
    x = sim.raw
    c, s = x.mean(axis=0), np.sqrt(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1)))
    S = algebraic.moment_matrix((x - c) / s)
    s2, _ = algebraic.als_noise_variance(S)
    assert np.sqrt(s2) * s == pytest.approx(0.03, rel=0.15)
    plain = spherecal.fit(x, method="li-griffiths")
    als = spherecal.fit(x, method="algebraic")
    assert sim.score(als)["norm_rms"] < 0.5 * sim.score(plain)["norm_rms"]


def test_quadric_that_is_not_an_ellipsoid_is_rejected():
    # hyperboloid x^2 + y^2 - z^2 = 1
    v = np.array([1, 1, -1, 0, 0, 0, 0, 0, 0, -1.0])
    assert algebraic.quadric_to_ellipsoid(v) is None
    v = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, -1.0])
    centre, A = algebraic.quadric_to_ellipsoid(v)
    assert np.allclose(centre, 0) and np.allclose(A, np.eye(3))


@pytest.mark.parametrize("noise", [1e-2, 1e-4, 1e-6, 1e-7])
def test_als_noise_variance_resolves_clean_clouds(noise):
    """The ALS root is found down to noise of 1e-7 of the radius (its stopping rule is a few times
    the eigensolver's rounding; at 1e-13 it returned 0 below about 3e-7)."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=(20000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    x = v + noise * rng.normal(size=v.shape)
    c = x.mean(axis=0)
    s = np.sqrt(np.mean(np.sum((x - c) ** 2, axis=1)))
    s2, _ = algebraic.als_noise_variance(algebraic.moment_matrix((x - c) / s))
    assert np.sqrt(s2) * s == pytest.approx(noise, rel=0.05)
