r"""Quality figures that tell the truth, and the plain-language warnings drawn from them.

Residuals
    :math:`e_i = \lVert M(x_i - b)\rVert - F`, reported as RMS in % of the field :math:`F` over the
    inliers, in-sample and cross-validated (k contiguous blocks in time: each block is scored by a
    fit on the others, so a region visited only once is scored by a fit that never saw it).
    "Before" is the RMS of :math:`\lVert x_i\rVert/F - 1` (the error of the uncorrected readings),
    or, when ``field`` was given (the raw unit may then differ from the field's), the coefficient
    of variation of :math:`\lVert x_i\rVert`.

Coverage
    Share of the 100 equal-area cells of :mod:`spherecal.fit.coverage` that hold at least one
    calibrated direction, and the empty regions.

MotionCal-style figures (PJRC MotionCal, ``quality.c``; all in %, 0 is perfect)
    gaps: :math:`\sum_\text{cells} g(n_c)` with :math:`g(0)=1, g(1)=0.2, g(2)=0.01, g(\ge3)=0`;
    variance: :math:`\mathrm{std}\lVert h\rVert / \mathrm{mean}\lVert h\rVert`;
    wobble: :math:`\lVert \mathrm{mean}_c(\bar h_c - R\,\hat c_c)\rVert / R` over occupied cells,
    with :math:`\bar h_c` the mean calibrated vector of cell :math:`c`, :math:`\hat c_c` its centre
    direction and :math:`R` the mean magnitude; fit error: the in-sample residual RMS.
    MotionCal's thresholds for a good calibration: gaps < 15, variance < 4.5, wobble < 4, fit < 5.

Uncertainty
    The standard deviation of every parameter is :math:`\sqrt{\operatorname{diag}(G\Sigma_\theta G^\top)}`
    where :math:`\Sigma_\theta` is the fit's covariance (:mod:`spherecal.fit.geometric`) and
    :math:`G` the Jacobian of (offset, matrix, field) with respect to the fitted parameters.
    The predicted norm error at a direction :math:`u` of the *whole* sphere is
    :math:`\sqrt{j_u^\top\Sigma_\theta j_u}` with :math:`j_u = \partial r/\partial\theta` at the point
    :math:`b + M^{-1}u` of the fitted ellipsoid; the predicted direction error is
    :math:`\sqrt{\operatorname{tr}(P_u H_u \Sigma_\theta H_u^\top P_u)}` with
    :math:`H_u = \partial y/\partial\theta` and :math:`P_u = I - uu^\top`. The heading error of a
    level device in a horizontal field is the share of it along one tangent: direction/:math:`\sqrt2`
    (divide by :math:`\cos I` for a field of inclination :math:`I`). We report the RMS over 500
    directions spread evenly over the sphere (Fibonacci lattice) and the maximum. For the planar
    reduced model the directions are 360 points of the unit circle in the plane of the readings
    (``prediction_domain = "plane"``): the predictions hold inside the attitudes seen, and outside
    them the calibration is undetermined, so no figure is given for the rest of the sphere.
    These figures cover the offset and the symmetric part of the matrix only: a rotation of the
    sensor frame cannot be seen by an ellipsoid fit (see the joint alignment of the sensors layer).
"""

from __future__ import annotations

import numpy as np

from ..quality import GOOD, Quality
from ..geometry import colnorm
from . import coverage as cov_mod

def predicted_norm_error(offset, matrix, field, covariance, directions) -> np.ndarray:
    """Predicted standard deviation of |calibrated|/field - 1 at calibrated unit directions, from the
    13 x 13 covariance of (offset, matrix, field) by first-order propagation (central differences)."""
    C = np.asarray(covariance, dtype=float)
    u = np.asarray(directions, dtype=float)
    o, M, F = np.asarray(offset, float), np.asarray(matrix, float), float(field)
    x = o + (u * F) @ np.linalg.inv(M).T  # the raw readings that calibrate to F u
    p0 = np.concatenate([o, M.ravel(), [F]])

    def err(p):
        return np.linalg.norm((x - p[:3]) @ p[3:12].reshape(3, 3).T, axis=1) / p[12] - 1.0

    G = np.empty((len(u), 13))
    for j in range(13):
        h = 1e-7 * max(abs(p0[j]), np.abs(p0).max() * 1e-3, 1e-12)
        pp, pm = p0.copy(), p0.copy()
        pp[j] += h
        pm[j] -= h
        G[:, j] = (err(pp) - err(pm)) / (2 * h)
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", G, C, G), 0.0))


def motioncal_figures(counts: np.ndarray, cell_sums: np.ndarray, mag_sum: float, mag_sumsq: float,
                      n: int) -> dict:
    """gaps, variance and wobble (in %) from per-cell counts and sums of the calibrated vectors and
    the sum and sum of squares of their magnitudes (see the module docstring)."""
    penalty = np.select([counts == 0, counts == 1, counts == 2], [1.0, 0.2, 0.01], 0.0)
    if n == 0:
        return {"gaps_percent": float(penalty.sum()), "variance_percent": float("nan"), "wobble_percent": float("nan")}
    R = mag_sum / n
    variance = float(np.sqrt(max(mag_sumsq / n - R * R, 0.0)) / R * 100)
    occupied = np.flatnonzero(counts)
    means = cell_sums[occupied] / counts[occupied, None]
    off = (means - R * cov_mod.CELL_CENTRES[occupied]).mean(axis=0)
    return {"gaps_percent": float(penalty.sum()), "variance_percent": variance,
            "wobble_percent": float(np.linalg.norm(off) / R * 100)}


class _CloudStats:
    """Everything the report needs from the calibrated readings, accumulated block by block so
    that memory stays bounded whatever the number of readings."""

    def __init__(self, F):
        self.F = F
        self.n = self.n_in = 0
        self.e2_in = 0.0
        self.raw_sum = self.raw_sumsq = self.raw_rel2 = 0.0
        self.counts = np.zeros(cov_mod.N_CELLS)
        self.cell_sums = np.zeros((cov_mod.N_CELLS, 3))
        self.mag_sum = self.mag_sumsq = 0.0
        self.dir_sum = np.zeros(3)

    def add(self, R, H, HP, inlier):
        """One block given as columns: raw readings R, calibrated H and projected HP, each (3, k)."""
        F = self.F
        mag_raw = colnorm(R)
        self.raw_sum += float(mag_raw.sum())
        self.raw_sumsq += float(mag_raw @ mag_raw)
        rel = mag_raw / F - 1.0
        self.raw_rel2 += float(rel @ rel)
        self.n += R.shape[1]
        every = bool(inlier.all())
        hi = H if every else H[:, inlier]
        if not hi.shape[1]:
            return
        nh = colnorm(hi)
        m = nh if HP is H else colnorm(HP if every else HP[:, inlier])
        e = m - F
        self.e2_in += float(e @ e)
        self.n_in += hi.shape[1]
        self.mag_sum += float(m.sum())
        self.mag_sumsq += float(m @ m)
        cells = cov_mod.cell_index(hi, nh, columns=True)
        self.counts += np.bincount(cells, minlength=cov_mod.N_CELLS)
        for k in range(3):
            self.cell_sums[:, k] += np.bincount(cells, weights=hi[k], minlength=cov_mod.N_CELLS)
        inv = 1.0 / np.maximum(nh, 1e-300)
        self.dir_sum += hi @ inv


def build_warnings(q: dict, sensor: str | None, planar_note: str | None) -> list[str]:
    """Plain-language warnings, most important first."""
    w = []
    if planar_note:
        w.append(planar_note)
    cov = q["coverage_percent"]
    if cov < 85 and not planar_note:
        tail = f"; {q['advice']}" if q.get("advice") else ""
        w.append(f"only {cov:.0f} % of directions are covered{tail}")
    n_out, n = q["n_outliers"], max(q["n_fitted_total"], 1)
    if n_out > 0 and n_out >= 0.005 * n:
        src = "magnetic disturbances (motors, vehicles, steel, cables), " if sensor != "accelerometer" else ""
        w.append(
            f"{n_out} samples ({100 * n_out / n:.1f} %) were set aside as outliers: check for {src}"
            "bursts of motion or glitches during the recording (their indices are in quality.outliers)"
        )
    if q["n_dropped"]:
        w.append(f"{q['n_dropped']} readings with NaN, infinite or out-of-range (beyond 1e100) values were ignored")
    pn = q["predicted_norm_error_percent"]
    if np.isfinite(pn) and pn > 1.0:
        w.append(
            f"the calibration is uncertain away from the recorded directions: predicted norm error "
            f"{pn:.1f} % RMS over the {'plane of the readings' if q.get('prediction_domain') == 'plane' else 'whole sphere'} "
            f"(up to {q['predicted_norm_error_max_percent']:.1f} %); "
            "record more orientations"
        )
    cv, ins = q["residual_rms_cv_percent"], q["residual_rms_percent"]
    if np.isfinite(cv) and np.isfinite(ins) and cv > 1.5 * ins and cv - ins > 0.2:
        w.append(
            f"the cross-validated residual ({cv:.2f} %) is much larger than the in-sample one "
            f"({ins:.2f} %): parts of the recording are explained only by themselves; record each "
            "orientation more than once"
        )
    if np.isfinite(ins) and ins > GOOD["fit_error_percent"]:
        w.append(
            f"the residual is large ({ins:.1f} % of the field): the sensor is noisy, the device moved "
            "fast (accelerometer) or near iron (magnetometer), or the columns are not of one sensor"
        )
    tau = q.get("correlation_time", 1.0)
    if tau >= 10 and np.isfinite(pn) and pn > 0.5:
        w.append(
            f"the residuals are correlated over about {tau:.0f} consecutive readings (the field varies as the "
            "device moves, or the sensor drifts), so the recording carries the information of only about "
            f"{max(q['n_fitted'] / tau, 1):.0f} independent readings; the uncertainty figures account for it. "
            "Calibrate away from steel and electronics, and turn the device in place"
        )
    for h in q.get("prior_held", ()):
        w.append(h)
    return w


def summarise(*, raw, offset, M, F, inlier, project, sigma_rel, phys_cov, predictions, cv_rms,
              model_scores, held, n_dropped, n_fitted, basis, sensor, planar_note=None,
              prior_held=(), n_total=None, field_given=False, tau=1.0, n_rejected=0, planar=False,
              n_unmeasured=0) -> Quality:
    """Compute every figure for a calibration of the (finite) raw samples; ``n_rejected`` more
    readings were set aside by the screen before the fit (they count as outliers), ``n_unmeasured``
    were not measurements (repeats of a stuck logger, readings at a rail: :mod:`spherecal.fit.rails`)."""
    st = _CloudStats(F)
    o = np.asarray(offset, dtype=float)[:, None]
    for i in range(0, len(raw), 65536):
        R = np.ascontiguousarray(raw[i:i + 65536].T)
        H = M @ (R - o)
        st.add(R, H, H if project is None else project @ H, inlier[i:i + 65536])
    rms = float(np.sqrt(st.e2_in / st.n_in) / F * 100) if st.n_in else float("nan")
    mean_raw = st.raw_sum / max(st.n, 1)
    if field_given:  # the raw unit may differ from the field's: compare the spread only
        before = float(np.sqrt(max(st.raw_sumsq / st.n - mean_raw**2, 0.0)) / mean_raw * 100) if mean_raw > 0 else float("nan")
    else:  # same unit: how far the uncorrected magnitude is from the field
        before = float(np.sqrt(st.raw_rel2 / st.n) * 100)
    counts = st.counts.astype(int)
    regions = cov_mod.empty_regions(counts)
    advice = cov_mod.turn_advice(counts, st.dir_sum / max(st.n_in, 1))
    mc = motioncal_figures(counts, st.cell_sums, st.mag_sum, st.mag_sumsq, st.n_in)
    std = np.sqrt(np.maximum(np.diag(phys_cov), 0.0)) if phys_cov is not None else np.full(13, np.nan)
    outliers = tuple(int(i) for i in np.flatnonzero(~inlier))
    qd = dict(
        n_samples=int(n_total) if n_total is not None else len(raw) + n_dropped,
        n_fitted=n_fitted,
        n_outliers=len(outliers) + int(n_rejected),
        outliers=outliers,
        n_dropped=n_dropped,
        residual_rms_percent=rms,
        residual_rms_cv_percent=float(cv_rms),
        residual_before_percent=before,
        noise_percent=float(sigma_rel * 100),
        coverage_percent=float(np.count_nonzero(counts)) / cov_mod.N_CELLS * 100,
        cell_counts=tuple(int(c) for c in counts),
        empty_regions=tuple(regions),
        gaps_percent=mc["gaps_percent"],
        variance_percent=mc["variance_percent"],
        wobble_percent=mc["wobble_percent"],
        offset_std=tuple(float(v) for v in std[:3]),
        matrix_std=tuple(tuple(float(v) for v in std[3 + 3 * i:6 + 3 * i]) for i in range(3)),
        field_std=float(std[12]),
        predicted_norm_error_percent=predictions["norm_rms"] * 100,
        predicted_norm_error_max_percent=predictions["norm_max"] * 100,
        predicted_direction_error_deg=float(np.degrees(predictions["direction_rms"])),
        predicted_heading_error_deg=float(np.degrees(predictions["heading_rms"])),
        correlation_time=float(tau),
        prediction_domain="plane" if planar else "sphere",
        covariance=tuple(tuple(float(v) for v in row) for row in phys_cov) if phys_cov is not None else (),
        model_scores=dict(model_scores),
        held=tuple(held),
        advice=advice,
        basis=basis,
    )
    # the share of outliers is of every usable reading: a streamed fit's raw readings are its subsample
    # (its warning said "61999 samples (99.0 %)" of 210000 readings: 61348 screened out of the stream
    # over 651 subsampled + 61348)
    usable = int(n_total) - int(n_dropped) - int(n_unmeasured) if n_total is not None else len(raw) + int(n_rejected)
    warn_in = dict(qd, n_fitted_total=max(usable, len(raw) + int(n_rejected)), prior_held=prior_held)
    if sensor == "accelerometer" and tau >= 10:
        warn_in["correlation_time"] = 1.0  # static poses are correlated by design
    qd["warnings"] = tuple(build_warnings(warn_in, sensor, planar_note))
    return Quality(**qd)

