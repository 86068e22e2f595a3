r"""Step 5 of the pipeline: the model ladder and the choice of model.

Models (:mod:`spherecal.fit.geometric`): sphere (:math:`d + 1` parameters), axis-aligned
(:math:`2d`) and full symmetric (:math:`d + d(d+1)/2`). Each model's starts (the algebraic starts
converted to the model, and the solution of the model below) are ordered by their biweight
objective at a common scale and refined robustly in that order until one gives a well-determined
optimum (posterior std of the offset within 2 % of the radius): one refinement per model on a
cloud that determines the calibration; every start, the best kept by its biweight objective at a
common scale, where the objective is flat enough to have several optima (partial clouds). ``model="auto"`` takes the lowest
Bayesian information criterion on the common inlier set (the richest model's inliers),

.. math:: \mathrm{BIC}_k = n\ln(\mathrm{RSS}_k/n) + p_k\ln n \qquad \text{(Schwarz 1978)}.

On more than :data:`LADDER_POINTS` x 1.5 readings the ladder runs on a well-spread subsample of
:data:`LADDER_POINTS` and only the chosen model is refined on all of them (a warm start).
"""

from __future__ import annotations

import numpy as np

from ..errors import InsufficientDataError
from . import geometric
from .geometric import distances, matrix_of, params_of, refine
from .subsample import spread_subsample

MIN_FOR = {"sphere": 7, "axis": 9, "full": 12}  # fewest readings for each model under model="auto"
LADDER_POINTS = 2000


def theta_from_ellipsoid(centre: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Full-model parameters (b, m) of the ellipsoid (x - centre)^T A (x - centre) = 1."""
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    M = (V * np.sqrt(np.maximum(w, 1e-300))) @ V.T
    return np.concatenate([centre, params_of("full", 3, M)])


def convert(theta: np.ndarray, src: str, dst: str, d: int) -> np.ndarray:
    """Start for model dst from a solution of model src."""
    M = matrix_of(src, d, theta[d:])
    return np.concatenate([theta[:d], params_of(dst, d, M)])


def pick(results, x):
    """Best of several refinements of one model: lowest objective at a common scale."""
    results = [r for r in results if r is not None and np.all(np.isfinite(r.theta))]
    if not results:
        return None
    if len(results) == 1:
        return results[0]
    sigma = min(r.sigma for r in results)
    scores = []
    for r in results:
        res = distances(r.theta, x, r.model)
        scores.append(np.sum(geometric.rho(res / sigma, "tukey")))
    return results[int(np.argmin(scores))]


WELL_DETERMINED = 0.02  # posterior std of the offset, in radii, below which one start is enough


def _determined(ref, model: str, d: int) -> bool:
    """True when the refinement's offset is pinned down (a flat objective has several optima)."""
    cov_b = ref.cov[:d, :d]
    if not np.all(np.isfinite(cov_b)):
        return False
    mbar = np.trace(matrix_of(model, d, ref.theta[d:])) / d
    return float(np.sqrt(max(np.linalg.eigvalsh(cov_b)[-1], 0.0))) * mbar <= WELL_DETERMINED


def probe(starts, x, model, prior) -> list:
    """The starts ordered by their biweight objective at a common scale (the smallest of their
    robust scales), most promising first: the ladder refines the first and the next only when that
    one fails, one robust refinement per model instead of one per start."""
    if len(starts) < 2:
        return list(starts)
    res = [distances(t, x, model) for t in starts]
    sigma = min(geometric.robust_sigma(r) for r in res)
    scores = []
    for t, r in zip(starts, res):
        q, _ = geometric.prior_residuals(t, x.shape[1], model, prior)
        scores.append(float(np.sum(geometric.rho(r / sigma, "tukey")) + 0.5 * q @ q))
    return [starts[i] for i in np.argsort(scores, kind="stable")]


def ladder(xs, model_req, full_starts, sphere_start, robust, prior, allow_axis=True, memo=None) -> dict:
    """Refine sphere -> axis -> full (as far as requested); returns {model: Refined}. ``memo`` (a
    dict) keeps the refinements of one set of readings, so a second ladder repeats none of them."""
    memo = {} if memo is None else memo
    d = xs.shape[1]
    n = len(xs)
    wanted = ["sphere", "axis", "full"] if model_req == "auto" else \
        {"sphere": ["sphere"], "axis": ["sphere", "axis"], "full": ["sphere", "axis", "full"]}[model_req]
    if not allow_axis:
        wanted = [m for m in wanted if m != "axis"]
    if model_req == "auto":
        wanted = [m for m in wanted if n >= MIN_FOR[m] + (geometric.n_params(m, d) - geometric.n_params(m, 3))]
        wanted = wanted or ["sphere"]
    for m in wanted:
        if n <= geometric.n_params(m, d):
            raise InsufficientDataError(
                f"samples: {n} readings cannot determine the {m} model ({geometric.n_params(m, d)} "
                "parameters): record more readings while rotating the device"
            )
    if model_req == "auto" and wanted[-1] == "full" and full_starts:
        fast = _fast_ladder(xs, wanted, full_starts, robust, prior, memo)
        if fast is not None:
            return fast
    return _classic_ladder(xs, wanted, full_starts, sphere_start, robust, prior, memo)


def _distinct(cands) -> list:
    tried = []
    for t in cands:
        if not any(np.max(np.abs(t - o)) < 1e-3 for o in tried) and np.all(np.isfinite(t)):
            tried.append(t)
    return tried


def _refine_model(xs, m, cands, robust, prior, memo):
    """The robust refinement of model ``m`` from the most promising of ``cands`` (all of them, the
    best kept, when the objective is flat)."""
    refined = []
    for t in probe(_distinct(cands), xs, m, prior):
        key = (m, robust, repr(prior), t.tobytes())
        if key not in memo:
            try:
                memo[key] = refine(xs, m, t, robust=robust, prior=prior)
            except np.linalg.LinAlgError:
                memo[key] = None
        if memo[key] is None:
            continue
        refined.append(memo[key])
        r = refined[-1]
        if np.all(np.isfinite(r.theta)) and _determined(r, m, xs.shape[1]):
            break  # a well-determined optimum: the other starts lie in its basin or a worse one
    return pick(refined, xs)


class FastLadder(dict):
    """The ladder's results when the lower models were fitted only for the information criterion
    (least squares on the full model's inliers, from its solution): final only if "full" wins."""


def _fast_ladder(xs, wanted, full_starts, robust, prior, memo):
    """The full model first; where it is well determined, the lower models by least squares on its
    inliers from its solution (enough for their information criterion), else None."""
    d = xs.shape[1]
    full = _refine_model(xs, "full", full_starts, robust, prior, memo)
    if full is None or not _determined(full, "full", d):
        return None
    out = FastLadder(full=full)
    kept = xs[full.inlier]
    for m in wanted[:-1]:
        try:
            out[m] = geometric.least_squares(kept, m, convert(full.theta, "full", m, d), full.sigma, prior)
        except np.linalg.LinAlgError:
            return None
    return out


def _classic_ladder(xs, wanted, full_starts, sphere_start, robust, prior, memo) -> dict:
    """sphere -> axis -> full, each from every start available for it."""
    d = xs.shape[1]
    out = {}
    starts = {"sphere": [sphere_start] if sphere_start is not None else []}
    starts["sphere"] += [convert(t, "full", "sphere", d) for t in full_starts[:1]]
    for m in wanted:
        cands = list(starts.get(m, []))
        if m == "axis":
            cands += [convert(out["sphere"].theta, "sphere", "axis", d)] if "sphere" in out else []
            cands += [convert(t, "full", "axis", d) for t in full_starts]
        if m == "full":
            cands += list(full_starts)
            prev = out.get("axis") or out.get("sphere")
            if prev is not None:
                cands.append(convert(prev.theta, prev.model, "full", d))
        best = _refine_model(xs, m, cands, robust, prior, memo)
        if best is not None:
            out[m] = best
    if not out:
        raise InsufficientDataError("samples: no model could be fitted to these readings")
    return out


def ladder_and_choice(xs, model, full_starts, sphere_start, robust, prior):
    """(results, chosen, scores): the ladder and the information criterion's choice; a lower model
    chosen from the fast ladder is fitted again the classic way (it becomes the answer)."""
    memo = {}
    results = ladder(xs, model, full_starts, sphere_start, robust, prior, memo=memo)
    chosen, scores = select(results, xs, model)
    if isinstance(results, FastLadder) and chosen != "full":
        wanted = [m for m in results]  # the same models, fitted robustly from every start
        order = [m for m in ("sphere", "axis", "full") if m in wanted]
        results = _classic_ladder(xs, order, full_starts, sphere_start, robust, prior, memo)
        chosen, scores = select(results, xs, model)
    return results, chosen, scores


def staged_ladder(xs, dirs, model, full_starts, sphere_start, robust, prior):
    """The model ladder on at most LADDER_POINTS well-spread readings, then the chosen model refined
    on all of ``xs`` from there (a warm start converges in a few iterations). Same answer as the
    ladder on everything, at a fraction of the cost for large recordings."""
    if len(xs) <= 1.5 * LADDER_POINTS:
        return ladder_and_choice(xs, model, full_starts, sphere_start, robust, prior)
    small = spread_subsample(dirs, LADDER_POINTS)
    results, chosen, scores = ladder_and_choice(xs[small], model, full_starts, sphere_start, robust, prior)
    results = dict(results)
    results[chosen] = refine(xs, chosen, results[chosen].theta, robust=robust, prior=prior)
    return results, chosen, scores


def select(results, xs, model_req):
    """Choose a model (BIC on the common inlier set) -> (name, scores)."""
    richest = results.get("full") or results.get("axis") or results["sphere"]
    inl = richest.inlier
    n = max(int(inl.sum()), 2)
    d = xs.shape[1]
    scores = {}
    X = geometric._columns(xs[inl])  # the common inlier set, as columns once for every model
    for m, r in results.items():
        res = geometric.distances_of_columns(r.theta, X, m)
        rss = max(float(res @ res), 1e-300)
        scores[m] = float(n * np.log(rss / n) + geometric.n_params(m, d) * np.log(n))
    if model_req != "auto":
        return model_req, scores
    return min(scores, key=scores.get), scores
