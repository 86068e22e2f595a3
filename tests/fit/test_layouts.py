"""The fast paths of the speed work compute what the plain formulas compute.

The inner loops read the readings as columns (d, n) and reuse what an earlier step computed; each
test here compares such a path with the direct formula on the same numbers.
"""

import numpy as np
import pytest

from spherecal.fit import algebraic, coverage, geometric, screen, subsample
from spherecal.fit.geometric import Prior
from spherecal.geometry import colnorm, rownorm


@pytest.fixture
def cloud(rng):
    x = rng.normal(size=(3000, 3)) * [1.0, 1.2, 0.8] + [0.1, -0.2, 0.05]
    x[:5] = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [0, 0, 0]]  # poles, axes, the origin
    return x


def test_row_and_column_norms(cloud):
    ref = np.linalg.norm(cloud, axis=1)
    assert np.allclose(rownorm(cloud), ref, rtol=1e-15, atol=0)
    assert np.allclose(colnorm(np.ascontiguousarray(cloud.T)), ref, rtol=1e-15, atol=0)
    assert np.allclose(rownorm(cloud[:, :2]), np.linalg.norm(cloud[:, :2], axis=1), rtol=1e-15, atol=0)
    assert rownorm(np.zeros((4, 0))).tolist() == [0.0] * 4


@pytest.mark.parametrize("prior", [0.1, None, Prior(0.1, 0.3, 0.05), Prior(None, -0.2, 0.02)])
@pytest.mark.parametrize("model", ["sphere", "axis", "full"])
def test_prior_value_is_half_the_squared_prior_rows(prior, model, rng):
    p = geometric.n_params(model, 3)
    theta = np.concatenate([rng.normal(size=3) * 0.1, 1.0 + 0.05 * rng.normal(size=p - 3)])
    q, _ = geometric.prior_residuals(theta, 3, model, prior)
    assert geometric._prior_value(theta, 3, model, prior) == pytest.approx(0.5 * float(q @ q), rel=1e-14, abs=1e-300)


@pytest.mark.parametrize("loss", ["linear", "huber", "tukey"])
def test_objective_is_the_loss_of_the_distances_plus_the_prior(loss, cloud):
    theta = np.array([0.1, -0.2, 0.05, 1.0, 0.85, 1.2, 0.01, -0.02, 0.03])
    X = np.ascontiguousarray(cloud.T)
    f, surface = geometric._objective(theta, X, "full", loss, 0.05, 0.1)
    r = geometric.distances(theta, cloud, "full")
    q, _ = geometric.prior_residuals(theta, 3, "full", 0.1)
    assert np.allclose(surface[0], r, rtol=1e-13, atol=1e-15)
    assert f == pytest.approx(float(np.sum(geometric.rho(r / 0.05, loss))) + 0.5 * float(q @ q), rel=1e-12)
    # the Jacobian from the objective's surface is the Jacobian at that theta
    _, J = geometric.distance_jacobian(theta, cloud, "full")
    assert np.allclose(geometric._jacobian_of(surface, "full").T, J, rtol=1e-13, atol=1e-14)


def test_moments_from_the_transposed_design(cloud):
    D = algebraic.design(cloud)
    assert np.allclose(algebraic.moment_matrix(cloud), D.T @ D / len(cloud), rtol=1e-13, atol=1e-15)
    assert np.allclose(algebraic.design_rows(np.ascontiguousarray(cloud.T)), D.T, rtol=0, atol=0)


def test_direction_cells_in_either_layout(cloud):
    cols = np.ascontiguousarray(cloud.T)
    assert np.array_equal(subsample.fine_cells(cloud), subsample.fine_cells(cols, columns=True))
    assert np.array_equal(subsample.fine_cells(cols, columns=True, norms=colnorm(cols)), subsample.fine_cells(cloud))
    assert np.array_equal(coverage.cell_index(cloud, rownorm(cloud)), coverage.cell_index(cloud))


def test_band_of_a_direction_on_the_band_edges():
    # the comparisons that replaced searchsorted put a direction on an edge in the band above it
    z = coverage.BAND_EDGES_Z
    v = np.column_stack([np.sqrt(np.maximum(1 - z * z, 0)), np.zeros_like(z), z])
    ref = len(coverage.BAND_CELLS) - np.searchsorted(coverage.BAND_EDGES_Z[::-1], z, side="left")
    ref = np.clip(ref, 0, len(coverage.BAND_CELLS) - 1)
    got = coverage.cell_index(v)
    offsets = np.concatenate([[0], np.cumsum(coverage.BAND_CELLS)[:-1]])
    assert np.array_equal(np.searchsorted(offsets, got, side="right") - 1, ref)


def test_screen_keeps_in_either_layout(cloud, rng):
    x = cloud.copy()
    x[::17] *= 4  # far outliers for the screen to set aside
    sc = screen.screen(x)
    assert sc.centre is not None and sc.n_rejected > 0
    cols = np.ascontiguousarray(x.T)
    shared = {}
    assert np.array_equal(sc.keeps_columns(cols, shared), sc.keeps(x))
    assert np.allclose(shared["norm"], rownorm((x - sc.centre) @ sc.matrix), rtol=1e-14)
