r"""Offsets that move with current, throttle and temperature: the ellipsoid with covariates.

Motor current and throttle add a magnetic field of their own (the wires and motors near the
compass), temperature moves a sensor's zero: the hard iron is not constant in flight. With
covariates :math:`c_j(t)` (columns of the log) the offset becomes

.. math:: b(t) = b_0 + \sum_j k_j\,c_j(t), \qquad
          \text{calibrated} = M\,(x - b(t)), \qquad \lVert M(x - b(t))\rVert \approx F, \qquad (1)

with :math:`K = [k_1 \dots k_k]` a 3 x k matrix in the raw unit per unit of each covariate.

Estimation
    In the normalised coordinates of :mod:`spherecal.fit.core` (readings :math:`(x - c)/s`), each
    covariate centred and scaled, :math:`z_j = (c_j - \bar c_j)/\mathrm{sd}(c_j)`, the residual is
    the Sampson distance of :mod:`spherecal.fit.geometric` (eq. 4) of
    :math:`y = S(x_n - b - K z)`, with the isotropy prior (eq. 7) on :math:`S`; Levenberg-Marquardt
    with Huber weights (:func:`spherecal.fit.gyro.huber_lm`) from the plain fit and :math:`K = 0`.
    The parameters are identified when the covariates vary while the attitude does (a hover at
    one current cannot tell its field from the hard iron: the column is then dropped as
    explaining nothing).

Selection (the model ladder's rule)
    Forward selection by the Bayesian information criterion
    :math:`\mathrm{BIC} = n_e \log\overline{r^2} + p \log n_e`, :math:`n_e = n/\tau` (:math:`\tau` the
    correlation time, :func:`spherecal.fit.geometric.correlation_time`, of the residuals of the
    model with every candidate: those of the plain model are correlated by the very offsets the
    covariates explain): the covariate
    that lowers it most enters, until none does; those left out are reported as explaining nothing.
    Then the held-out check: the readings are cut into ten contiguous blocks, the plain and the
    selected model are fitted on eight, and the selected model is kept only if its RMS residual on
    the two held out is lower; otherwise the plain calibration is reported and says why.

Reported
    ``Calibration.offset`` is the offset at zero of every covariate (the autopilots' convention:
    ArduPilot ``field += COMPASS_MOT * current``, PX4 ``raw + CAL_MAGn_xCOMP * power``),
    ``Calibration.offset_terms`` the vectors :math:`k_j`; the metadata's ``covariates`` holds
    each source's share: the RMS spread of :math:`|\text{calibrated}|` with the model and with that
    covariate's term left out, and the compensation at the largest value seen.

Refused (InputError naming the column): a covariate that is constant, not finite in most rows,
or collinear with another (correlation above 0.999).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike

from ..calibration import Calibration
from ..errors import InputError
from ..threads import single_blas_thread
from .geometric import Prior, correlation_time, matrix_of, params_of, prior_residuals
from .gyro import huber_lm
from .options import FitOptions, options_from

COLLINEAR = 0.999
HOLDOUT_BLOCKS = 10
HOLDOUT = (3, 8)
MIN_FINITE = 0.5  # share of rows a covariate must have finite
MAX_ITER = 100


def _residuals(p, xn, Z, tau, k_used, sigma=1.0):
    """Sampson distances of eq. (1) over ``sigma`` (and the isotropy prior's rows with ``tau``)."""
    b, S = p[:3], matrix_of("full", 3, p[3:9])
    K = p[9:].reshape(3, len(k_used)) if len(k_used) else np.zeros((3, 0))
    e = xn - b - (Z[:, k_used] @ K.T if len(k_used) else 0.0)
    y = e @ S
    ny = np.linalg.norm(y, axis=1)
    g = np.linalg.norm((y / ny[:, None]) @ S, axis=1)
    r = (ny - 1.0) / g / sigma
    if tau:
        theta = np.concatenate([np.zeros(3), params_of("full", 3, S)])
        r = np.concatenate([r, prior_residuals(theta, 3, "full", Prior(tau))[0]])
    return r


def _fit(xn, Z, used, b0, S0, tau, sigma):
    K0 = np.zeros((3, len(used)))
    if used:  # linearised start: |S0 (x - b0 - db - K z)| - 1 ~ |y0| - 1 - u0' S0 (db + K z), linear in db, K
        y0 = (xn - b0) @ S0
        ny = np.linalg.norm(y0, axis=1)
        G = (y0 / ny[:, None]) @ S0
        A = np.column_stack([G] + [G * Z[:, [j]] for j in used])
        sol = np.linalg.lstsq(A, ny - 1.0, rcond=None)[0]
        b0 = b0 + sol[:3]
        K0 = sol[3:].reshape(len(used), 3).T
    p0 = np.concatenate([b0, params_of("full", 3, S0), K0.ravel()])
    p = huber_lm(_residuals, p0, (xn, Z, tau, list(used), sigma), c=3.0, max_iter=MAX_ITER)
    return p, _residuals(p, xn, Z, None, list(used))


def _bic(r, p_count, tau_corr):
    n_e = max(len(r) / tau_corr, p_count + 2.0)
    return n_e * np.log(np.mean(r**2)) + p_count * np.log(n_e)


def check_covariates(C: np.ndarray, names: list[str]) -> np.ndarray:
    """Finite-row mask after refusing constant, mostly missing or collinear covariates.

    Parameters
    ----------
    C : numpy.ndarray, shape (n, k)
        The covariates, one column each.
    names : list of str
        Their names, for the messages.

    Returns
    -------
    numpy.ndarray of bool, shape (n,)
        Rows where every covariate is finite.

    Raises
    ------
    InputError
        Naming the covariate: constant, not finite in most rows, or collinear with another.
    """
    ok = np.all(np.isfinite(C), axis=1)
    for j, name in enumerate(names):
        fin = np.isfinite(C[:, j])
        if fin.mean() < MIN_FINITE:
            raise InputError(f"covariates: {name!r} is finite in only {100 * fin.mean():.0f} % of the rows; expected a "
                             "column logged with every reading")
        v = C[fin, j]
        if np.ptp(v) <= 1e-12 * max(1.0, float(np.abs(v).max())):
            raise InputError(f"covariates: {name!r} is constant ({v[0]:.6g}) in this log: it cannot explain a change of "
                             "the offset; drop it, or record a log in which it varies")
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            r = np.corrcoef(C[ok, a], C[ok, b])[0, 1]
            if abs(r) > COLLINEAR:
                raise InputError(f"covariates: {names[a]!r} and {names[b]!r} are collinear (correlation {r:.4f}): "
                                 "their effects cannot be told apart; keep one of them")
    return ok


def fit_covariates(samples: ArrayLike, covariates: Mapping[str, ArrayLike], options: FitOptions | None = None, *,
                   metadata: dict | None = None, time: ArrayLike | None = None, rows: ArrayLike | None = None,
                   time_check: bool = True, **option_values: Any) -> Calibration:
    """Fit the ellipsoid with an offset that moves with covariates, eq. (1), selecting them by BIC.

    Parameters
    ----------
    samples : array_like, shape (n, 3)
        Raw readings.
    covariates : mapping of str to array_like, shape (n,)
        Each covariate by name (current in A, throttle 0..1, temperature in degC, ...), one value
        per reading.
    options : FitOptions, optional
        As :func:`spherecal.fit`.
    metadata : dict, optional
        Entries merged into the calibration's metadata.
    time : array_like, shape (n,), optional
        Time stamps of the readings (seconds), for the report of changes.
    rows : array_like of int, shape (n,), optional
        The readings' row numbers in the recording (a part of it), which the report gives.
    time_check : bool
        Examine the compensated readings in their order for changes of the calibration (step 9 of
        :mod:`spherecal.fit.core`): a drift the covariates explain is not a change.
    **option_values
        Any field of :class:`FitOptions`.

    Returns
    -------
    Calibration
        ``offset`` at zero of every covariate, ``offset_terms`` the raw-unit offset per unit of
        each covariate kept (None when none is: the plain fit, with the reason among the warnings).

    Raises
    ------
    InputError
        A covariate constant, mostly missing, collinear with another, or of the wrong length.
    InsufficientDataError
        As :func:`spherecal.fit`.

    Examples
    --------
    >>> from spherecal.simulate import simulate_flight
    >>> s = simulate_flight(seconds=60, fs=25, seed=1)
    >>> cal = fit_covariates(s.raw, {"current": s.current})
    >>> sorted(cal.offset_terms), bool(np.abs(cal.offset_terms["current"] - s.per_amp).max() < 0.05 * np.abs(s.per_amp).max())
    (['current'], True)
    """
    opts = options_from(options, option_values)
    with single_blas_thread():
        cal, compensated, rows = _fit_covariates(samples, covariates, opts, metadata)  # rows: positions
    from .core import check_in_time, renumbered
    from .prepare import check_rows

    given = check_rows(rows, len(np.asarray(samples)))
    if not time_check:
        return renumbered(cal, given)
    t = None if time is None else np.asarray(time, dtype=float).ravel()[rows]
    fitted = ~np.isin(rows, np.asarray(cal.quality.outliers, dtype=np.int64)) if cal.quality is not None else None
    return check_in_time(renumbered(cal, given), compensated, opts, time=t,
                         rows=rows if given is None else given[rows], fitted=fitted)


def _fit_covariates(samples, covariates, opts: FitOptions, metadata):
    """(calibration, the readings with the covariates' offsets taken out, their rows)."""
    from .core import fit

    x = np.asarray(samples, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"samples: expected shape (n, 3), found {x.shape}")
    if not isinstance(covariates, Mapping) or not covariates:
        raise InputError("covariates: expected a mapping of names to columns, found none")
    names = [str(k) for k in covariates]
    cols = []
    for name in names:
        v = np.asarray(covariates[name], dtype=float).ravel()
        if len(v) != len(x):
            raise InputError(f"covariates: {name!r} has {len(v)} values for {len(x)} readings; expected one per reading")
        cols.append(v)
    C = np.column_stack(cols)
    ok = check_covariates(C, names) & np.all(np.isfinite(x), axis=1)
    meta = dict(metadata or {})
    plain = fit(x, opts, metadata=meta, time_check=False)
    rows = np.flatnonzero(ok)
    xs, Cs = x[ok], C[ok]
    mean, sd = Cs.mean(axis=0), Cs.std(axis=0)
    Z = (Cs - mean) / sd
    c = xs.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((xs - c) ** 2, axis=1))))
    xn = (xs - c) / s
    b0 = (plain.offset - c) / s
    M0 = np.asarray(plain.matrix) * s / plain.field
    w, V = np.linalg.eigh(0.5 * (M0.T @ M0 + (M0.T @ M0).T))
    S0 = (V * np.sqrt(np.maximum(w, 0))) @ V.T
    tau = opts.prior if opts.prior and opts.prior > 0 else None
    p_plain, r_plain = _fit(xn, Z, [], b0, S0, tau, _sigma(xn, b0, S0))
    # the residuals' correlation time with every candidate in: the plain residuals are correlated
    # by the very offsets the covariates explain
    every = list(range(len(names)))
    p_all, r_all = _fit(xn, Z, every, b0, S0, tau, _sigma_r(r_plain))
    tcorr = correlation_time(r_all)
    done = {tuple(every): (p_all, r_all)}  # a fit of the same covariates is not made twice
    used: list[int] = []
    best_p, best_r = p_plain, r_plain
    best_bic = _bic(r_plain, 9, tcorr)
    bics = {"none": float(best_bic)}
    while len(used) < len(names):
        trials = []
        for j in range(len(names)):
            if j in used:
                continue
            key = tuple(sorted(used + [j]))
            if key in done and list(key) == used + [j]:
                p, r = done[key]
            else:
                p, r = _fit(xn, Z, used + [j], best_p[:3], matrix_of("full", 3, best_p[3:9]), tau, _sigma_r(best_r))
            bic = _bic(r, 9 + 3 * (len(used) + 1), tcorr)
            bics["+".join(names[i] for i in used + [j])] = float(bic)
            trials.append((bic, j, p, r))
        bic, j, p, r = min(trials, key=lambda z: z[0])
        if bic >= best_bic:
            break
        used.append(j)
        best_bic, best_p, best_r = bic, p, r
    dropped = [names[j] for j in range(len(names)) if j not in used]
    notes = [f"covariate {n!r} explains nothing (the information criterion did not improve with it): dropped"
             for n in dropped]
    info = {"bic": bics, "kept": [names[j] for j in used], "dropped": dropped}
    if not used:
        return _plain(plain, notes, info, "no covariate explains a change of the offset"), xs, rows
    # held-out check: contiguous blocks, the plain and the selected model on eight of ten
    n = len(xn)
    blocks = np.minimum((np.arange(n) * HOLDOUT_BLOCKS) // n, HOLDOUT_BLOCKS - 1)
    test = np.isin(blocks, HOLDOUT)
    pp, _ = _fit(xn[~test], Z[~test], [], b0, S0, tau, _sigma_r(r_plain))
    pc, _ = _fit(xn[~test], Z[~test], used, b0, S0, tau, _sigma_r(r_plain))
    rp = _residuals(pp, xn[test], Z[test], None, [])
    rc = _residuals(pc, xn[test], Z[test], None, used)
    held = {"plain_rms_percent": float(100 * np.sqrt(np.mean(rp**2))),
            "covariates_rms_percent": float(100 * np.sqrt(np.mean(rc**2)))}
    info["heldout"] = held
    if not held["covariates_rms_percent"] < held["plain_rms_percent"]:
        why = (f"the covariates {', '.join(info['kept'])} did not lower the residual on held-out readings "
               f"({held['covariates_rms_percent']:.3g} % against {held['plain_rms_percent']:.3g} % without): the plain "
               "fit is reported")
        return _plain(plain, notes + [why], info, why), xs, rows
    cal = _assemble(plain, best_p, xn, Z, used, names, mean, sd, c, s, opts, notes, info, x, C, ok)
    moved = sum(np.outer(Cs[:, names.index(k)], v) for k, v in cal.offset_terms.items())
    return cal, xs - moved, rows


def _sigma(xn, b, S):
    y = (xn - b) @ S
    return _sigma_r(np.linalg.norm(y, axis=1) - 1.0)


def _sigma_r(r):
    return max(1.4826 * float(np.median(np.abs(r))), 1e-9)


def _plain(plain: Calibration, notes, info, reason) -> Calibration:
    meta = dict(plain.metadata)
    meta["covariates"] = {**info, "reason": reason}
    q = plain.quality
    if q is not None:
        q = replace(q, warnings=tuple(q.warnings) + tuple(notes))
    return plain.replace(metadata=meta, quality=q)


def _assemble(plain, p, xn, Z, used, names, mean, sd, c, s, opts, notes, info, x, C, ok) -> Calibration:
    b, S = p[:3], matrix_of("full", 3, p[3:9])
    K = p[9:].reshape(3, len(used))
    # physical units: b(c) = c_norm + s (b + K (c - mean)/sd) = offset0 + sum_j per_unit_j c_j
    per_unit = {names[j]: s * K[:, i] / sd[j] for i, j in enumerate(used)}
    offset0 = c + s * b - sum(s * K[:, i] * mean[j] / sd[j] for i, j in enumerate(used))
    F = opts.field if opts.field is not None else s * abs(float(np.linalg.det(S))) ** (-1.0 / 3.0)
    matrix = F * S / s
    terms = {k: np.asarray(v) for k, v in per_unit.items()}
    cal = plain.replace(offset=offset0, matrix=matrix, field=F, method=f"{plain.method}+covariates",
                        offset_terms=terms)
    cov = {n_: C[ok, names.index(n_)] for n_ in per_unit}
    y = cal.apply(x[ok], covariates=cov)
    spread = float(np.sqrt(np.mean((np.linalg.norm(y, axis=1) / F - 1) ** 2)))
    shares = {}
    for name in per_unit:
        without = {k: v for k, v in cov.items() if k != name}
        y2 = cal.replace(offset_terms={k: v for k, v in terms.items() if k != name} or None).apply(
            x[ok], covariates=without or None)
        top = float(np.nanmax(np.abs(cov[name])))
        shares[name] = {"per_unit": per_unit[name].tolist(),
                        "field_spread_percent": 100 * spread,
                        "field_spread_without_percent": float(100 * np.sqrt(np.mean((np.linalg.norm(y2, axis=1) / F - 1)
                                                                                    ** 2))),
                        "largest_value": top, "largest_compensation": (per_unit[name] * top).tolist(),
                        "mean": float(mean[names.index(name)]), "sd": float(sd[names.index(name)])}
    meta = dict(plain.metadata)
    meta["covariates"] = {**info, "terms": shares}
    q = plain.quality
    if q is not None:
        own = ("with covariates the residual is the compensated one; the offset std, predicted errors, "
               "cross-validated residual and MotionCal figures are those of the fit without covariates")
        q = replace(q, warnings=tuple(q.warnings) + tuple(notes) + (own,), residual_rms_percent=100 * spread)
    return cal.replace(metadata=meta, quality=q)
