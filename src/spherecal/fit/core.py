r"""The estimator: from a free-hand cloud of raw 3-axis readings to a :class:`Calibration`.

Pipeline (``method="robust"``, the default); each step's maths is in the docstring of its module.

1. **Validate** the (n, 3) array (:mod:`spherecal.fit.prepare`): rows with NaN, infinite or huge
   values are ignored and counted; too few readings or non-numbers are refused.
2. **Screen and normalise** (:mod:`spherecal.fit.screen`, :mod:`spherecal.fit.prepare`): far outliers
   are set aside by a high-breakdown start; :math:`x_n = (x - c)/s` with :math:`c` the mean and
   :math:`s` the RMS distance to it, so int16 counts with an offset of 9 radii fit like unit data.
3. **Shape of the cloud**: eigenvalues :math:`\lambda_1 \ge \lambda_2 \ge \lambda_3` of the
   covariance of :math:`x_n`. :math:`\sqrt{\lambda_2/\lambda_1} < 0.05` is a line (refused); a
   thickness :math:`\sqrt{\lambda_3/\lambda_1}` below 0.05 a plane: the **planar reduced model**
   (:mod:`spherecal.fit.planar`).
4. **Starts** (:mod:`spherecal.fit.algebraic`): Kasa sphere; Li-Griffiths ellipsoid-specific fit
   on the plain moments and on the noise-adjusted (ALS) moments; the screen's robust start when it
   set readings aside; a given calibration.
5. **Model ladder** (:mod:`spherecal.fit.ladder`, :mod:`spherecal.fit.geometric`): sphere, axis,
   full, each refined robustly on a bounded, well-spread subsample (:mod:`spherecal.fit.subsample`),
   regularised towards isotropy; chosen by the Bayesian information criterion.
6. **Identifiability**: if the posterior standard deviation of the offset exceeds 10 % of the
   radius, the cloud is thin (thickness below 0.15) and the planar model explains the readings
   nearly as well (noise within 3 x), it replaces the 3-D fit.
7. **Back to physical units** (:mod:`spherecal.fit.solution`).
8. **Quality** (:mod:`spherecal.fit.uncertainty`, :mod:`spherecal.fit.quality`): residuals,
   outliers, coverage, MotionCal-style figures, cross-validation, parameter covariance and predicted
   errors.
9. **Time** (:mod:`spherecal.fit.changes`): the calibration against the readings in their recorded
   order: the short-term noise, the model error (added to the predicted errors) and the changes
   of the calibration along the recording; then the **refusal rules** (:mod:`spherecal.fit.checks`).

Other methods: ``"geometric"`` (the same without the robust loss), ``"algebraic"`` (ALS +
Li-Griffiths, no refinement), ``"li-griffiths"`` (plain Li-Griffiths), ``"paper"`` (the published
baseline: mean centre + OLS for :math:`1/a^2, 1/b^2, 1/c^2`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..profiling import stage
from ..threads import single_blas_thread
from ..version import __version__
from ..calibration import Calibration
from ..errors import InputError, InsufficientDataError
from ..units import factor, physical
from . import algebraic, changes, checks, geometric, uncertainty
from .coverage import axis_name
from .geometric import TUKEY_C, matrix_of, params_of
from .ladder import convert, staged_ladder, theta_from_ellipsoid
from .options import FitOptions, options_from
from .planar import fit_planar
from .prepare import Prepared, prepare
from .solution import Frame, Solution, assemble, positive_definite
from .subsample import fine_cells, spread_subsample_cells

PLANAR_THICKNESS = 0.05
COLLINEAR = 0.05
MIN_ROBUST = 30  # below this many readings a robust scale is meaningless: plain least squares
OFFSET_UNDETERMINED = 0.1  # posterior std of the offset, in radii, above which the planar model is tried
PLANAR_NOISE_RATIO = 3.0
PLANAR_FALLBACK_THICKNESS = 3 * PLANAR_THICKNESS  # a thicker cloud is curved: never fitted as a plane


def fit(samples: ArrayLike, options: FitOptions | None = None, *, start: Calibration | None = None,
        metadata: dict | None = None, time: ArrayLike | None = None, rows: ArrayLike | None = None,
        time_check: bool = True, **option_values: Any) -> Calibration:
    """Fit the calibration ``calibrated = matrix @ (raw - offset)`` to a cloud of raw readings.

    Parameters
    ----------
    samples : array_like, shape (n, 3)
        Raw readings of one sensor, in any unit; rows with NaN or infinite values are ignored.
    options : FitOptions, optional
        How to fit (sensor, field, model, method, prior, units, ...); see :class:`FitOptions`.
    start : Calibration, optional
        An extra starting point (a previous calibration of the same sensor).
    metadata : dict, optional
        Entries merged into the calibration's metadata (where the readings came from, ...).
    time : array_like, shape (n,), optional
        The time stamp of each row in seconds, for the report of changes (the order of the rows is
        what the changes are found along).
    rows : array_like of int, shape (n,), optional
        The row number of each reading in the recording (a part of it, say), which every report of
        rows gives (outliers, readings at a rail, changes); default 0..n-1.
    time_check : bool
        Examine the readings in their order for changes of the calibration (step 9); False when the
        caller examines them itself (the fit with covariates does, on its compensated readings).
    **option_values
        Any field of :class:`FitOptions` (``sensor="magnetometer"``, ``field=50``, ``model="full"``,
        ``checks=False`` ...), applied over ``options``.

    Returns
    -------
    Calibration
        offset, matrix and field in the raw unit, with its :class:`~spherecal.Quality` figures.

    Raises
    ------
    InputError
        Malformed input: wrong shape, not numbers, a bad option value.
    InsufficientDataError
        The readings cannot support a calibration (too few, constant, along a line, a refusal rule
        of :mod:`spherecal.fit.checks`); the message says why and what to record instead.

    Examples
    --------
    >>> import numpy as np, spherecal
    >>> u = np.random.default_rng(0).normal(size=(500, 3))
    >>> u /= np.linalg.norm(u, axis=1, keepdims=True)
    >>> raw = [10.0, -20.0, 30.0] + 50.0 * u * [1.1, 0.9, 1.0]
    >>> cal = spherecal.fit(raw)
    >>> np.round(cal.offset, 3).tolist(), cal.model
    ([10.0, -20.0, 30.0], 'axis')
    >>> bool(abs(np.linalg.norm(cal.apply(raw), axis=1) / cal.field - 1).max() < 1e-9)
    True
    """
    opts = options_from(options, option_values)
    with single_blas_thread(), stage("fit"):
        with stage("prepare (validate, screen, moments)"):
            prep = prepare(samples, robust=opts.method == "robust", seed=opts.seed, time=time, rows=rows)
        return fit_prepared(prep, opts, start=start, metadata=metadata, time_check=time_check)


@dataclass(frozen=True)
class Context:
    """What every stage of one fit needs: the prepared readings, the options and the prior."""

    prep: Prepared
    options: FitOptions
    prior: geometric.Prior
    robust: bool


def fit_prepared(prep: Prepared, options: FitOptions | None = None, *, start: Calibration | None = None,
                 metadata: dict | None = None, time_check: bool = True, **option_values) -> Calibration:
    """Steps 3-9 of the pipeline on prepared readings (:func:`spherecal.fit.prepare.prepare`, or the
    streaming fit's), then the refusal rules."""
    opts = options_from(options, option_values)
    meta = {"spherecal_version": __version__,
            "fit": {"method": opts.method, "model": opts.model, "prior": opts.prior,
                    "gain_prior": opts.gain_prior_width, "max_refine": opts.max_refine, "cv_folds": opts.cv_folds}}
    meta.update(metadata or {})
    ctx = Context(prep, opts, prior_of(prep, opts), opts.method == "robust" and len(prep.x) >= MIN_ROBUST)
    sol = solve(ctx, start)
    with stage("quality figures"):
        cal = assemble(prep, sol, field=opts.field, method=opts.method, sensor=opts.sensor, units=opts.units,
                       calibrated_units=opts.calibrated_units, metadata=meta)
    share = None
    if prep.sample is not None and ctx.robust:
        share = max(checks.outlier_share(cal.quality), sample_outlier_share(cal, prep.sample))
    if time_check:
        with stage("changes along the recording"):
            cal = with_time_check(cal, examine_prepared(prep, cal, sol.inlier))
    return judge(cal, opts.nominal_gain, opts.checks, outlier_share=share)


def renumbered(cal: Calibration, rows: np.ndarray | None) -> Calibration:
    """The calibration with the rows its quality figures name (outliers, readings at a rail) taken
    from positions in the readings to ``rows``, their row numbers in the recording (None: as they are)."""
    q = cal.quality
    if rows is None or q is None:
        return cal
    return cal.replace(quality=replace(q, outliers=tuple(int(rows[i]) for i in q.outliers),
                                       saturated_rows=tuple(int(rows[i]) for i in q.saturated_rows)))


def check_in_time(cal: Calibration, readings: np.ndarray, options: FitOptions, *, time=None, rows=None,
                  fitted=None) -> Calibration:
    """Step 9 and the refusal rules for a calibration made outside :func:`fit_prepared` (the fits with
    covariates and with a gyroscope, on their compensated readings)."""
    tc = changes.examine(readings, cal.offset, cal.matrix, cal.field, rows=rows, time=time, fitted=fitted)
    return judge(with_time_check(cal, tc), options.nominal_gain, options.checks)


def examine_prepared(prep: Prepared, cal: Calibration, inlier: np.ndarray) -> changes.TimeCheck | None:
    """Step 9 on prepared readings: every usable reading in its recorded order (those the screen set
    aside too, as not fitted); a streamed fit's uniform sample in stream order (None: a streamed fit
    without one, whose readings were not kept in order)."""
    if prep.sample is not None and prep.sample_rows is not None:  # the M-estimator's inlier band on the sample
        r = np.abs(np.linalg.norm(cal.apply(prep.sample), axis=1) / cal.field - 1.0)
        fitted = r <= TUKEY_C * cal.quality.noise_percent / 100
        return changes.examine(prep.sample, cal.offset, cal.matrix, cal.field, rows=prep.sample_rows, sparse=True,
                               fitted=fitted)
    if prep.basis.startswith("streamed"):  # a spread subsample: not consecutive readings, nothing to examine
        return None
    x, rows, fitted, t = prep.x, prep.idx, inlier, prep.time
    if prep.rejected_x is not None and len(prep.rejected_x):
        rows = np.concatenate([prep.idx, prep.rejected])
        order = np.argsort(rows, kind="stable")
        x = np.concatenate([prep.x, prep.rejected_x])[order]
        fitted = np.concatenate([inlier, np.zeros(len(prep.rejected), dtype=bool)])[order]
        t = np.concatenate([prep.time, prep.rejected_time])[order] if prep.time is not None else None
        rows = rows[order]
    return changes.examine(x, cal.offset, cal.matrix, cal.field, rows=rows, time=t, fitted=fitted)


def with_time_check(cal: Calibration, tc: changes.TimeCheck | None) -> Calibration:
    """The calibration with step 9's figures: noise, model error (added to the predicted errors, eq. (2)
    of :mod:`spherecal.fit.changes`), changes and stationary parts (None: not examined)."""
    q = cal.quality
    if tc is None or q is None:
        return cal
    me = tc.model_error if tc.ordered else float("nan")
    kw = dict(short_term_noise_percent=100 * tc.noise, model_error_percent=100 * me,
              readings_ordered=bool(tc.ordered), changes=tuple(tc.changes), segments=tuple(tc.segments))
    if tc.ordered and me > 0:
        kw.update(widened(q, me))
    return cal.replace(quality=replace(q, **kw))


def widened(q, me: float) -> dict:
    """The predicted errors with a model error ``me`` (relative) added in quadrature: an offset-like
    error of RMS ``me`` over the sphere, so its maximum is sqrt(3) ``me``, the direction error
    sqrt(2) ``me`` (radians) and the heading error ``me``."""
    def add(v, extra):
        return float(np.sqrt(v**2 + extra**2)) if np.isfinite(v) else v
    return dict(
        predicted_norm_error_percent=add(q.predicted_norm_error_percent, 100 * me),
        predicted_norm_error_max_percent=add(q.predicted_norm_error_max_percent, 100 * np.sqrt(3) * me),
        predicted_direction_error_deg=add(q.predicted_direction_error_deg, np.degrees(np.sqrt(2) * me)),
        predicted_heading_error_deg=add(q.predicted_heading_error_deg, np.degrees(me)),
    )


def sample_outlier_share(cal: Calibration, sample: np.ndarray) -> float:
    """Share of a uniform random sample of the readings outside the fit's inlier band (|norm residual|
    above TUKEY_C times the noise): a streamed fit's estimate of the share it sets aside over every
    reading (its own count covers the screen's rejections and its spread subsample only)."""
    r = np.abs(np.linalg.norm(cal.apply(sample), axis=1) / cal.field - 1.0)
    limit = TUKEY_C * cal.quality.noise_percent / 100
    return float(np.mean(~(r <= limit))) if len(r) else 0.0


def judge(cal: Calibration, nominal_gain: float | None, enforce: bool, outlier_share: float | None = None) -> Calibration:
    """Apply the refusal rules and notes of :mod:`spherecal.fit.checks` to a fitted calibration
    (``outlier_share``: the share of readings set aside, when the quality figures' count is not it)."""
    q = cal.quality
    kw = dict(quality=q, offset=cal.offset, field=cal.field)
    reasons = checks.refusals(matrix=cal.matrix, sensor=cal.sensor, units=cal.units,
                              calibrated_units=cal.calibrated_units, nominal_gain=nominal_gain,
                              outlier_share=outlier_share, **kw)
    if reasons and enforce:
        meant = checks.unit_mismatch(matrix=cal.matrix, field=cal.field, sensor=cal.sensor, units=cal.units)
        if meant is not None:
            radius = checks.raw_radius(cal.matrix, cal.field)
            target = "uT" if cal.sensor == "magnetometer" else "g"
            raise InputError(
                f"units: readings stated in {cal.units} give a "
                f"{'field' if cal.sensor == 'magnetometer' else 'gravity'} of {radius * factor(physical(cal.units), target):.3g} "
                f"{target}; read as {meant} they give {radius * factor(meant, target):.3g} {target}, as expected: "
                f"state the unit {meant} (--units {meant}, --mag-units/--acc-units {meant} in fit-pair)")
        pre = checks.prenormalised(q, cal.offset, cal.field)
        raise InsufficientDataError("samples: these readings cannot support a calibration: " + "; ".join(reasons)
                                    + (f". Note: {pre}" if pre else ""),
                                    reasons=tuple(dict.fromkeys(r.split(":", 1)[0] for r in reasons)),
                                    changes=q.changes, segments=q.segments if q.changes else ())
    extra = [f"refusal rule overridden (checks off): {r}" for r in reasons] + checks.notes(**kw)
    extra = [w for w in extra if w not in q.warnings]  # judged again (a covariate or gyro-aided fit's result)
    if not extra:
        return cal
    return cal.replace(quality=replace(q, warnings=tuple(extra) + tuple(q.warnings)))


def prior_of(prep: Prepared, opts: FitOptions) -> geometric.Prior:
    """The prior of a fit: isotropy width, and the gain prior when the raw unit is the field's."""
    g = opts.gain_prior_width
    if g and opts.field is not None:
        nominal = opts.nominal_gain or 1.0
        log_gain0 = float(np.log(opts.field / prep.s / nominal))
        if np.isfinite(log_gain0):  # (a degenerate scale is refused by the checks, not here)
            return geometric.Prior(opts.prior, log_gain0, g)
    return geometric.Prior(opts.prior)


STILL_SPREAD = 0.01  # readings within 1 % of their mean never moved (a hard iron 50 x the field would look so)


def solve(ctx: Context, start: Calibration | None) -> Solution:
    """Steps 3-7: the shape of the cloud decides between the 3-D, planar and paper fits."""
    prep, opts = ctx.prep, ctx.options
    if len(prep.x) >= 3:  # a device that never moved: a tight ball of readings far from zero (its noise)
        centre = np.mean(prep.x, axis=0)
        spread = float(np.sqrt(np.max(np.linalg.eigvalsh(np.cov(prep.x.T)))))
        size = float(np.linalg.norm(centre))
        if size > 0 and spread < STILL_SPREAD * size:
            raise InsufficientDataError(
                f"samples: the readings never moved: they stay within {100 * spread / size:.2g} % (one standard "
                f"deviation) of their mean reading, so a fit would describe their noise, and no unit or field can "
                "be judged from them; rotate the device slowly through every orientation while recording")
    lam, evecs = np.linalg.eigh(prep.covariance())
    lam = np.maximum(lam, 0)
    thickness = float(np.sqrt(lam[0] / lam[2])) if lam[2] > 0 else 0.0
    if lam[2] <= 0 or np.sqrt(lam[1] / lam[2]) < COLLINEAR:
        raise InsufficientDataError(
            f"samples: the readings lie along a line (direction {axis_name(evecs[:, 2])}): the device "
            "moved but hardly rotated; rotate it through all orientations"
        )
    planar = thickness < PLANAR_THICKNESS
    if opts.method in ("algebraic", "li-griffiths", "paper") and planar:
        raise InsufficientDataError(
            f"samples: the readings lie in a plane (thickness {100 * thickness:.1f} % of the width), "
            f"which an algebraic ellipsoid fit cannot handle; use method='robust' for a reduced "
            f"model, or tilt the device about two axes while recording"
        )
    if opts.method == "paper":
        return fit_paper(prep)
    if planar:
        return _planar(ctx, evecs, thickness)
    return fit_3d(ctx, start, evecs, thickness)


def _planar(ctx: Context, evecs, thickness, notes=None) -> Solution:
    opts = ctx.options
    sol = fit_planar(ctx.prep, evecs, thickness, model=opts.model, robust=ctx.robust, prior=ctx.prior,
                     max_refine=opts.max_refine, cv_folds=opts.cv_folds, sensor=opts.sensor, basis_text=basis_text)
    return replace(sol, notes=dict(notes or {}))


def start_from(cal: Calibration, c: np.ndarray, s: float) -> np.ndarray:
    """Full-model parameters, in the normalisation (c, s), of a calibration (its symmetric part)."""
    M = np.asarray(cal.matrix) / cal.field
    M = sqrtm_psd(M.T @ M)
    return np.concatenate([(cal.offset - c) / s, params_of("full", 3, M * s)])


def sqrtm_psd(A: np.ndarray) -> np.ndarray:
    """The symmetric square root of a positive semi-definite matrix."""
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(np.maximum(w, 0))) @ V.T


def basis_text(prep: Prepared, n_sub: int) -> str:
    """How the readings that were refined were chosen, for the report."""
    if n_sub == len(prep.x) and prep.basis == "all samples":
        return "all samples"
    if prep.basis != "all samples":
        return prep.basis
    return f"refined on a well-spread subsample of {n_sub} of {len(prep.x)} samples"


def _starts(prep: Prepared, start: Calibration | None):
    """Step 4: (full-model starts, sphere start, ALS and plain Li-Griffiths ellipsoids, ALS noise, Kasa)."""
    full_starts = []
    als_ell, s2 = algebraic.als_li_griffiths(prep.S)
    lg_ell = algebraic.li_griffiths(prep.S)
    for ell in (als_ell, lg_ell):
        if ell is not None:
            full_starts.append(theta_from_ellipsoid(*ell))
    ks = algebraic.kasa_from_moments(prep.S)
    sphere_start = np.concatenate([ks[0], [1.0 / ks[1]]]) if ks is not None else None
    if start is not None:
        full_starts.append(start_from(start, prep.c, prep.s))
    if prep.start is not None and prep.rejected_count:  # the screen's high-breakdown start (on clean
        centre, W = prep.start                            # clouds the algebraic starts are as good)
        full_starts.append(np.concatenate([(centre - prep.c) / prep.s, params_of("full", 3, W * prep.s)]))
    return full_starts, sphere_start, als_ell, lg_ell, s2, ks


def fit_3d(ctx: Context, start: Calibration | None, evecs, thickness) -> Solution:
    """Steps 4-6 in three dimensions (and the algebraic methods, which stop after step 4)."""
    prep, opts = ctx.prep, ctx.options
    with stage("algebraic starts"):
        full_starts, sphere_start, als_ell, lg_ell, s2, ks = _starts(prep, start)
    notes = {"als_noise_percent": float(np.sqrt(s2) * 100) if s2 > 0 else 0.0}
    frame = Frame(prep.c, prep.s, np.eye(3))
    if opts.method in ("algebraic", "li-griffiths"):
        return _algebraic(prep, opts, als_ell if opts.method == "algebraic" else lg_ell, frame, notes)
    centre0 = full_starts[0][:3] if full_starts else (ks[0] if ks else np.zeros(3))
    W0 = matrix_of("full", 3, full_starts[0][3:]) if full_starts else np.eye(3)
    with stage("spread subsample"):
        cells = prep.map_column_blocks(lambda X: fine_cells(W0.T @ (X - centre0[:, None]), columns=True))
        sub = spread_subsample_cells(cells, opts.max_refine)
        del cells
        xs = (prep.x[sub] - prep.c) / prep.s
    with stage("model ladder (robust refinement)"):
        results, chosen, scores = staged_ladder(xs, (xs - centre0) @ W0, opts.model, full_starts, sphere_start,
                                                ctx.robust, ctx.prior)
    ref = results[chosen]
    theta = ref.theta
    if uncertainty.offset_std(ref, chosen) > OFFSET_UNDETERMINED and thickness < PLANAR_FALLBACK_THICKNESS:
        # the offset is not pinned down: if the cloud is in fact planar (noise included), the planar
        # reduced model says so; a curved partial cloud keeps the regularised 3-D fit, whose
        # predicted error (prior included) tells the user how uncertain it is
        try:
            planar = _planar(ctx, evecs, thickness, notes)
            positive_definite(matrix_of(planar.model, 2, planar.theta[2:]))  # it must also assemble
            noise_3d = ref.sigma * np.trace(matrix_of(chosen, 3, theta[3:])) / 3
            noise_planar = planar.sigma * float(np.trace(matrix_of(planar.model, 2, planar.theta[2:]))) / 2
            if noise_planar <= PLANAR_NOISE_RATIO * noise_3d:
                return planar
        except InsufficientDataError:
            pass
    with stage("inliers and cross-validation"):
        inlier = np.abs(prep.distances(theta, chosen)) <= TUKEY_C * ref.sigma if ctx.robust \
            else np.ones(len(prep.x), dtype=bool)
        cv = uncertainty.cross_validate(xs, chosen, theta, ref.inlier, ctx.robust, ctx.prior, opts.cv_folds,
                                        ref.sigma)
    notes["iterations"] = ref.iterations
    return Solution(theta, chosen, frame, ref.cov, ref.sigma, inlier, cv, scores, (), len(sub),
                    basis_text(prep, len(sub)), uncertainty.prior_held(ref, chosen, 3), corr_time=ref.corr_time,
                    notes=notes)


def _algebraic(prep: Prepared, opts: FitOptions, ell, frame: Frame, notes: dict) -> Solution:
    if ell is None:
        raise InsufficientDataError(
            f"samples: the {opts.method} fit found no ellipsoid in these readings; use method='robust'"
        )
    theta = theta_from_ellipsoid(*ell)
    m = "full"
    if opts.model in ("sphere", "axis"):
        theta = convert(theta, "full", opts.model, 3)
        m = opts.model
    A, sigma = prep.gauss_newton_info(theta, m)
    cov = np.linalg.pinv(A / sigma**2)
    n = len(prep.x)
    return Solution(theta, m, frame, cov, sigma, np.ones(n, dtype=bool), float("nan"), {}, (), n,
                    basis_text(prep, n), notes=notes)


def fit_paper(prep: Prepared) -> Solution:
    """The published baseline, from the moment matrix: OLS normal equations for theta."""
    A = prep.S[:3, :3]  # mean of x_i^2 x_j^2 (normalised, centred on the mean)
    rhs = prep.S[:3, 9]  # mean of x_i^2
    try:
        th = np.linalg.solve(A, rhs)
    except np.linalg.LinAlgError:
        th = np.full(3, -1.0)
    if not np.all(np.isfinite(th)) or np.any(th <= 0):
        raise InsufficientDataError(
            "samples: the paper method (mean centre + least squares for 1/a^2, 1/b^2, 1/c^2) found no "
            "ellipsoid: a coefficient came out negative, which happens on partial clouds; use method='robust'"
        )
    axes = prep.s / np.sqrt(th)
    theta = np.concatenate([np.zeros(3), np.sqrt(th)])
    A, sigma = prep.gauss_newton_info(theta, "axis")
    cov = np.linalg.pinv(A / sigma**2)
    n = len(prep.x)
    return Solution(theta, "axis", Frame(prep.c, prep.s, np.eye(3)), cov, sigma, np.ones(n, dtype=bool),
                    float("nan"), {}, (), n, basis_text(prep, n), paper_axes=axes)
