r"""Step 8a of the pipeline: how well the readings determine the calibration.

Parameter covariance
    :math:`\Sigma_\theta` is the posterior covariance of the geometric refinement
    (:mod:`spherecal.fit.geometric`, correlation time included). The covariance of (offset, matrix,
    field) in raw units is :math:`G\Sigma_\theta G^\top` with :math:`G` the Jacobian of that map,
    by central differences (step :math:`10^{-6}(1 + |\theta_j|)`).

Predicted errors over the sphere (or, for the planar model, the circle of the readings' plane)
    At a direction :math:`u` the point of the fitted surface is :math:`x = b + M^{-1}u`; the norm
    error's standard deviation is :math:`\sqrt{j_u^\top\Sigma_\theta j_u}` with
    :math:`j_u = \partial r/\partial\theta` (eq. 2 of :mod:`spherecal.fit.geometric`), the direction
    error's is :math:`\sqrt{\operatorname{tr}(P_u H_u\Sigma_\theta H_u^\top P_u)}` with
    :math:`H_u = \partial y/\partial\theta`, :math:`P_u = I - uu^\top`. RMS over 500 Fibonacci
    directions (360 on the circle) and the maximum; the heading error of a level device is the
    direction error's share along one tangent, :math:`/\sqrt2`.

Cross-validation
    The readings (at most 4000, evenly thinned, in time order) are cut into ``folds`` contiguous
    blocks; each block is scored (RMS of the norm residual over the main fit's inliers) by a fit on
    the others, so a part of the recording seen only once is scored by a fit that never saw it. The
    fit without block :math:`k` is one Gauss-Newton step from the solution :math:`\hat\theta` on
    the normal equations of eq. (3) of :mod:`spherecal.fit.geometric` with the block's rows removed,

    .. math:: \hat\theta_{-k} = \hat\theta - (A - J_k^\top W_k J_k/\sigma^2 + J_q^\top J_q)^{-1}
              (g - J_k^\top W_k r_k/\sigma^2 + J_q^\top q),

    the block-deletion form of the leave-one-out residuals of least squares (exact for a linear
    model; for this one, what a refit from the solution reaches in its first step). A step larger
    than 1 % of :math:`\lVert\hat\theta\rVert` means the linearisation does not hold (a poorly
    determined fit): that block is refitted by the robust refinement started at the solution.

Held by the prior
    A shape parameter whose prior information (diagonal of :math:`J_q^\top J_q`) exceeds its data
    information (diagonal of :math:`J^\top W J/\sigma^2\tau`) is named as held near isotropy.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import numpy as np

from ..geometry import fibonacci_sphere, unit_circle
from . import geometric
from .geometric import matrix_of, norm_jacobian, norm_residuals, refine

CV_POINTS = 4000
ONE_STEP_MAX = 0.01  # a block's Gauss-Newton step larger than this (relative to theta) is refitted instead
CV_MAX_ITER = 25  # a refitted fold starts at the solution: a well-posed one converges in a few iterations
SHAPE_NAMES = ("X scale", "Y scale", "Z scale", "X-Y cross term", "X-Z cross term", "Y-Z cross term")


def physical_covariance(to_physical: Callable, theta: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """13 x 13 covariance of (offset 3, matrix 9 row-major, field) from that of theta, by central
    differences; ``to_physical`` maps parameter vectors stacked as rows (k, p) to (offsets (k, 3),
    matrices (k, 3, 3), fields (k,))."""
    p = len(theta)
    h = 1e-6 * (1.0 + np.abs(theta))
    steps = np.diag(h)
    b, M, F = to_physical(np.concatenate([theta + steps, theta - steps]))
    flat = np.concatenate([b, M.reshape(2 * p, 9), F[:, None]], axis=1)  # (2p, 13)
    G = ((flat[:p] - flat[p:]) / (2 * h[:, None])).T
    return G @ cov @ G.T


@lru_cache(maxsize=None)
def _surface_directions(d: int) -> np.ndarray:
    """The directions the predicted errors are averaged over (read-only): 500 on the sphere, 360 on the circle."""
    U = fibonacci_sphere(500) if d == 3 else unit_circle(360)
    U.setflags(write=False)
    return U


def predictions(theta: np.ndarray, model: str, d: int, cov: np.ndarray) -> dict:
    """Predicted norm / direction / heading errors (relative / radians) over the sphere or circle.

    At a point of the fitted surface, x - b = e = M^-1 u (|u| = 1), the calibrated value y = M e
    moves by H dtheta with H = [-M | E_p e] (d x p); the norm error is u^T H dtheta (the norm
    Jacobian J of eq. 2 there) and the direction error (I - u u^T) H dtheta / |y|, so

        var_norm = J cov J^T,   var_dir = tr(P H cov H^T P) = tr(H cov H^T) - var_norm

    (P = I - u u^T is a projector: tr(P A P) = tr(P A) = tr(A) - u^T A u)."""
    U = _surface_directions(d)
    n, p = len(U), len(theta)
    E = geometric.basis(model, d)
    M = matrix_of(model, d, theta[d:])
    e = U @ np.linalg.inv(M).T  # x - b for points on the fitted surface
    xk = e + theta[:d]
    _, J = norm_jacobian(theta, xk, model)
    var_norm = np.einsum("ij,ij->i", J @ cov, J)
    H = np.empty((n, d, p))
    H[:, :, :d] = -M
    H[:, :, d:] = np.tensordot(e, E, axes=([1], [2])).transpose(0, 2, 1)  # (E_p e)_i
    Hf = H.reshape(n * d, p)
    trace = np.einsum("ij,ij->i", Hf @ cov, Hf).reshape(n, d).sum(axis=1)
    var_dir = trace - var_norm
    var_norm = np.maximum(var_norm, 0)
    var_dir = np.maximum(var_dir, 0)
    direction = float(np.sqrt(var_dir.mean()))
    return {
        "norm_rms": float(np.sqrt(var_norm.mean())),
        "norm_max": float(np.sqrt(var_norm.max())),
        "direction_rms": direction,
        "heading_rms": direction / np.sqrt(2.0) if d == 3 else direction,
    }


def cross_validate(xs, model, theta, inlier, robust, prior, folds, sigma) -> float:
    """RMS of held-out norm residuals over ``folds`` contiguous blocks (relative; NaN if too few).

    Each block's fit on the others is one Gauss-Newton step from the solution with the block's
    rows taken out of the normal equations (exact for least squares, first order otherwise; the
    "leave-out" residuals of the last step's hat matrix, for a block at a time)."""
    if len(xs) > CV_POINTS:  # contiguous blocks of an evenly thinned, time-ordered subset
        keep = np.linspace(0, len(xs) - 1, CV_POINTS).round().astype(int)
        xs, inlier = xs[keep], inlier[keep]
    n, d = xs.shape
    if folds < 2 or n < 5 * folds:
        return float("nan")
    r, J = geometric.distance_jacobian(theta, xs, model)
    w = geometric.weights(r / sigma, "tukey" if robust else "linear")
    Jw = J * w[:, None]
    q, Jq = geometric.prior_residuals(theta, d, model, prior)
    A_all = Jw.T @ J / sigma**2
    g_all = Jw.T @ r / sigma**2
    A_prior, g_prior = Jq.T @ Jq, Jq.T @ q
    edges = np.linspace(0, n, folds + 1).round().astype(int)
    weighted = np.cumsum(np.concatenate([[0], w > 0]))  # readings with weight before each index
    errs = []
    for k in range(folds):
        a, b = int(edges[k]), int(edges[k + 1])  # the block held out: rows a..b-1
        if int(weighted[-1] - (weighted[b] - weighted[a])) <= geometric.n_params(model, d) + 2:
            continue
        Jt, Jwt, rt = J[a:b], Jw[a:b], r[a:b]
        A = A_all - Jwt.T @ Jt / sigma**2 + A_prior
        g = g_all - Jwt.T @ rt / sigma**2 + g_prior
        try:
            step = np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            step = None
        if step is not None and np.linalg.norm(step) <= ONE_STEP_MAX * (1.0 + np.linalg.norm(theta)):
            theta_k = theta - step
        else:  # a large step: the linearisation does not hold, refit the block-less readings
            try:
                theta_k = refine(np.concatenate([xs[:a], xs[b:]]), model, theta, robust=robust, prior=prior,
                                 sigma=sigma, max_iter=CV_MAX_ITER).theta
            except np.linalg.LinAlgError:
                continue
        errs.append(norm_residuals(theta_k, xs[a:b][inlier[a:b]], model))
    if not errs:
        return float("nan")
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e * e)))


def offset_std(ref: geometric.Refined, model: str, d: int = 3) -> float:
    """Largest posterior standard deviation of the offset, in units of the radius."""
    cov_b = ref.cov[:d, :d]
    if not np.all(np.isfinite(cov_b)):
        return np.inf
    mbar = np.trace(matrix_of(model, d, ref.theta[d:])) / d
    return float(np.sqrt(max(np.linalg.eigvalsh(cov_b)[-1], 0))) * mbar


def prior_held(ref: geometric.Refined, model: str, d: int) -> tuple:
    """Sentences naming the shape parameters whose information comes mostly from the prior."""
    if model == "sphere" or ref.info_prior.size == 0 or d != 3:
        return ()
    names = SHAPE_NAMES if model == "full" else SHAPE_NAMES[:3]
    out = []
    dd = np.diag(ref.info_data)[d:]
    dp = np.diag(ref.info_prior)[d:]
    for name, a, b in zip(names, dd, dp):
        if b > a:
            out.append(f"the {name} is poorly determined by these readings and was held near an isotropic "
                       "sensor by the prior: record more orientations")
    return tuple(out)
