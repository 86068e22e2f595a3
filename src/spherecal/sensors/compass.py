r"""Compasses of a vehicle: the current calibration beside a new one, and compasses against each other.

Pure functions of arrays (the log readers of :mod:`spherecal.io.logs` supply them).

|field| variation (one calibration, readings :math:`h_i`)

.. math:: v = 100\,\sqrt{\tfrac1n\textstyle\sum_i (\lVert h_i\rVert / \tilde h - 1)^2}\ \%,
          \qquad \tilde h = \operatorname{median}_i \lVert h_i\rVert                       \qquad (1)

The Earth's field is constant over a flight, so a calibration that holds :math:`\lVert h\rVert`
steadier explains the readings better. The new calibration is fitted to these very readings, so
its in-sample figure flatters it; the comparison uses its cross-validated figure (each block of
the log scored by a fit that did not see it, :mod:`spherecal.fit.quality`) against the vehicle's on
the same readings (the new fit's inliers).

Heading difference. With :math:`d_i` the down direction in the compass frame (from the log's
attitude, or from the accelerometer when still), the horizontal parts
:math:`p = h - (h\cdot d)\,d` of the two calibrated readings differ by the signed angle

.. math:: \Delta\psi_i = -\operatorname{atan2}\big((p^{\rm cur}_i \times p^{\rm new}_i)\cdot d_i,\;
          p^{\rm cur}_i \cdot p^{\rm new}_i\big),                                          \qquad (2)

the change of the magnetic heading the new calibration would bring (new minus current, degrees
clockwise from north): the field's horizontal direction turning clockwise seen from above (about
:math:`+d`) turns the heading the other way.

Verdict (:func:`compare`), with :math:`v_c` the vehicle's variation and :math:`v_n` the new one
cross-validated:

* *neither*: both above 5 % - the variation is interference (motor current, metal), not calibration;
* *improvement*: :math:`v_n \le 0.8\,v_c` and :math:`v_c - v_n \ge 0.25` points, and the new
  calibration is determined away from the attitudes flown (its predicted whole-sphere norm error
  is below :math:`v_c`);
* *this flight only*: the same gain, but the new calibration is undetermined away from these
  attitudes (record a full rotation before replacing the current one);
* *fine*: otherwise - "your current calibration is fine".

Several compasses (:func:`agreement`), all calibrated and in the vehicle frame at common times:
the angle between two compasses' vectors :math:`\theta_i = \angle(h^a_i, h^b_i)`, the ratio of
magnitudes :math:`\lVert h^a_i\rVert/\lVert h^b_i\rVert`, the least-squares slope of their
difference :math:`h^b_i - h^a_i` on the current (the interference one sees and the other does
not, per A), and, with the battery current
:math:`I_i`, the sensitivity of each compass to it: the least-squares slope of
:math:`\lVert h_i\rVert` on :math:`I_i`, stated as the change of :math:`\lVert h\rVert` over the
current range of the flight (5th to 95th percentile) in % of the field, and the median angle
between compasses at high current (top quarter) against low current (bottom quarter). The
preferred compass has the lowest sum of variation (1) and current sensitivity; a compass is
advised off when its angle to the preferred one exceeds 5 deg (95th percentile), when its current
sensitivity exceeds 5 %, or when its variation is three times the preferred one's and above 3 %.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

IMPROVEMENT_RATIO = 0.8
IMPROVEMENT_POINTS = 0.25
INTERFERENCE_PERCENT = 5.0
DISAGREE_DEG = 5.0
SENSITIVITY_PERCENT = 5.0


def field_variation(h, mask=None) -> float:
    """Eq. (1), in %, over the finite readings (and ``mask``)."""
    n = np.linalg.norm(np.asarray(h, dtype=float), axis=1)
    ok = np.isfinite(n) & (n > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    if ok.sum() < 2:
        return float("nan")
    n = n[ok]
    return float(100 * np.sqrt(np.mean((n / np.median(n) - 1) ** 2)))


def heading_difference(h_ref, h_new, down) -> np.ndarray:
    """Eq. (2) in degrees for every reading (NaN where a direction is undefined)."""
    a = np.asarray(h_ref, dtype=float)
    b = np.asarray(h_new, dtype=float)
    d = np.asarray(down, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    pa = a - np.einsum("ij,ij->i", a, d)[:, None] * d
    pb = b - np.einsum("ij,ij->i", b, d)[:, None] * d
    with np.errstate(invalid="ignore"):
        out = -np.degrees(np.arctan2(np.einsum("ij,ij->i", np.cross(pa, pb), d), np.einsum("ij,ij->i", pa, pb)))
    return out


def down_from_attitude(roll_deg, pitch_deg) -> np.ndarray:
    """The down direction in the vehicle frame (x forward, y right, z down) from roll and pitch."""
    r, p = np.radians(roll_deg), np.radians(pitch_deg)
    return np.column_stack([-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)])


@dataclass(frozen=True)
class Comparison:
    """The vehicle's current calibration beside a new one over the same readings."""

    n: int
    vehicle_variation_percent: float  # all readings
    vehicle_variation_inliers_percent: float  # the new fit's inliers
    new_variation_percent: float  # in-sample, inliers
    new_variation_cv_percent: float  # cross-validated
    predicted_sphere_error_percent: float  # the new fit's predicted norm error over the whole sphere
    heading_rms_deg: float
    heading_p95_deg: float
    heading_max_deg: float
    heading_mean_deg: float
    tilt: str  # how the down direction was known: attitude, accelerometer, none
    verdict: str  # improvement, fine, this-flight-only, neither
    summary: str

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}


def _pct(v) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.2f} %"


def compare(vehicle_field, new_field, *, inliers=None, new_cv_percent=float("nan"), down=None, tilt="none",
            predicted_error_percent=float("nan")) -> Comparison:
    """The comparison and its verdict (module docstring)."""
    hv = np.asarray(vehicle_field, dtype=float)
    hn = np.asarray(new_field, dtype=float)
    if hv.shape != hn.shape or hv.ndim != 2 or hv.shape[1] != 3:
        raise ValueError("compare: expected two (n, 3) arrays of the same readings")
    mask = np.ones(len(hv), bool) if inliers is None else np.asarray(inliers, bool)
    vc_all = field_variation(hv)
    vc = field_variation(hv, mask)
    vn = field_variation(hn, mask)
    vcv = float(new_cv_percent) if np.isfinite(new_cv_percent) else vn
    if down is not None:
        dpsi = heading_difference(hv, hn, down)
        dpsi = dpsi[np.isfinite(dpsi)]
    else:
        dpsi = np.array([])
    if len(dpsi):
        h_rms, h_p95 = float(np.sqrt(np.mean(dpsi**2))), float(np.percentile(np.abs(dpsi), 95))
        h_max, h_mean = float(np.abs(dpsi).max()), float(np.mean(dpsi))
    else:
        h_rms = h_p95 = h_max = h_mean = float("nan")
    cv_word = "cross-validated" if np.isfinite(new_cv_percent) else "in-sample"
    pe = float(predicted_error_percent)
    gain = vc - vcv
    if vc > INTERFERENCE_PERCENT and vcv > INTERFERENCE_PERCENT:
        verdict = "neither"
        summary = (f"neither calibration holds |field| steady ({_pct(vc)} current, {_pct(vcv)} new, {cv_word}): the "
                   "variation is interference (motor current, nearby metal or wiring), not a calibration error; move the "
                   "compass or calibrate the motor interference (compassmot)")
    elif vcv <= IMPROVEMENT_RATIO * vc and gain >= IMPROVEMENT_POINTS:
        if np.isfinite(pe) and pe >= vc:
            verdict = "this-flight-only"
            summary = (f"the new calibration holds |field| steadier over this flight ({_pct(vcv)} {cv_word} against "
                       f"{_pct(vc)}), but it is undetermined away from the attitudes flown (predicted norm error "
                       f"{pe:.2f} % over the whole sphere): keep the current calibration, or record a full rotation "
                       "of the vehicle and fit that")
        else:
            verdict = "improvement"
            summary = (f"the new calibration is an improvement: |field| varies {_pct(vcv)} ({cv_word}) against "
                       f"{_pct(vc)} with the current one")
    else:
        verdict = "fine"
        summary = (f"your current calibration is fine: |field| varies {_pct(vc)} with it and {_pct(vcv)} with the new "
                   f"one ({cv_word}), less than the {int(round(100 * (1 - IMPROVEMENT_RATIO)))} % (and "
                   f"{IMPROVEMENT_POINTS} points) that would be worth a change")
    if np.isfinite(h_rms):
        summary += f"; headings would change by {h_rms:.2f} deg RMS ({h_max:.2f} deg at most)"
    # the cross-validated figure only when there is one (a gyro-aided fit has none: its in-sample one was compared)
    shown_cv = vcv if np.isfinite(new_cv_percent) else float("nan")
    return Comparison(int(mask.sum()), vc_all, vc, vn, shown_cv, pe, h_rms, h_p95, h_max, h_mean, tilt, verdict, summary)


# ---------------------------------------------------------------- several compasses
@dataclass(frozen=True)
class CompassFigures:
    label: str
    variation_percent: float
    current_slope: float  # field units per A (nan without current)
    current_sensitivity_percent: float  # |field| change over the flight's current range, % of the field
    current_correlation: float
    calibration: str  # "new" or "current" (the vehicle's)


@dataclass(frozen=True)
class PairFigures:
    a: str
    b: str
    angle_median_deg: float
    angle_p95_deg: float
    angle_max_deg: float
    ratio_median: float
    ratio_spread_percent: float
    angle_high_current_deg: float
    angle_low_current_deg: float
    relative_current_slope: float = float("nan")  # |d(h_b - h_a)/dI|, field units per A


@dataclass(frozen=True)
class Agreement:
    compasses: tuple
    pairs: tuple
    preferred: str | None
    disable: tuple
    evidence: tuple
    n: int

    def to_dict(self) -> dict:
        def clean(d):
            return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}

        return {"compasses": [clean(asdict(c)) for c in self.compasses], "pairs": [clean(asdict(p)) for p in self.pairs],
                "preferred": self.preferred, "disable": list(self.disable), "evidence": list(self.evidence), "n": self.n}


def _angle(a, b):
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def agreement(fields: dict, current=None, calibrations: dict | None = None) -> Agreement:
    """Figures of every compass and every pair (module docstring). ``fields``: label -> (n, 3)
    calibrated readings in the vehicle frame at common times; ``current``: (n,) amps or None."""
    labels = list(fields)
    if not labels:
        raise ValueError("agreement: no compass")
    n = len(next(iter(fields.values())))
    amps = None if current is None else np.asarray(current, dtype=float)
    figs = []
    for lab in labels:
        h = np.asarray(fields[lab], dtype=float)
        mag = np.linalg.norm(h, axis=1)
        var = field_variation(h)
        slope = sens = corr = float("nan")
        if amps is not None and np.nanstd(amps) > 0:
            ok = np.isfinite(mag) & np.isfinite(amps)
            if ok.sum() > 10 and np.std(amps[ok]) > 0:
                slope = float(np.polyfit(amps[ok], mag[ok], 1)[0])
                span = float(np.percentile(amps[ok], 95) - np.percentile(amps[ok], 5))
                sens = float(100 * abs(slope) * span / np.median(mag[ok]))
                corr = float(np.corrcoef(amps[ok], mag[ok])[0, 1])
        figs.append(CompassFigures(lab, var, slope, sens, corr, (calibrations or {}).get(lab, "new")))
    pairs = []
    hi = lo = None
    if amps is not None and np.isfinite(amps).sum() > 20 and np.nanstd(amps) > 0:
        q1, q3 = np.nanpercentile(amps, [25, 75])
        hi, lo = amps >= q3, amps <= q1
    for i, a in enumerate(labels):
        for b in labels[i + 1:]:
            ha, hb = np.asarray(fields[a], float), np.asarray(fields[b], float)
            th = _angle(ha, hb)
            ok = np.isfinite(th)
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = np.linalg.norm(ha, axis=1) / np.linalg.norm(hb, axis=1)
            rk = np.isfinite(ratio)
            rel = float("nan")
            if amps is not None and np.nanstd(amps) > 0:
                dv = hb - ha
                okr = np.all(np.isfinite(dv), axis=1) & np.isfinite(amps)
                if okr.sum() > 10:
                    A = np.column_stack([amps[okr], np.ones(okr.sum())])
                    coef, *_ = np.linalg.lstsq(A, dv[okr], rcond=None)
                    rel = float(np.linalg.norm(coef[0]))
            pairs.append(PairFigures(
                a, b, float(np.median(th[ok])) if ok.any() else float("nan"),
                float(np.percentile(th[ok], 95)) if ok.any() else float("nan"),
                float(th[ok].max()) if ok.any() else float("nan"),
                float(np.median(ratio[rk])) if rk.any() else float("nan"),
                float(100 * np.std(ratio[rk]) / np.median(ratio[rk])) if rk.any() else float("nan"),
                float(np.median(th[ok & hi])) if hi is not None and (ok & hi).any() else float("nan"),
                float(np.median(th[ok & lo])) if lo is not None and (ok & lo).any() else float("nan"), rel))

    def score(f):
        return f.variation_percent + (f.current_sensitivity_percent if np.isfinite(f.current_sensitivity_percent) else 0)

    ranked = sorted((f for f in figs if np.isfinite(f.variation_percent)), key=score)
    preferred = ranked[0].label if ranked else None
    evidence, disable = [], []
    if preferred is not None:
        best = next(f for f in figs if f.label == preferred)
        evidence.append(f"{preferred} holds |field| steadiest: {best.variation_percent:.2f} % RMS"
                        + (f", {best.current_sensitivity_percent:.2f} % change over the current range"
                           if np.isfinite(best.current_sensitivity_percent) else ""))
        for f in figs:
            if f.label == preferred:
                continue
            why = []
            pair = next((p for p in pairs if {p.a, p.b} == {f.label, preferred}), None)
            if pair is not None and np.isfinite(pair.angle_p95_deg) and pair.angle_p95_deg > DISAGREE_DEG:
                why.append(f"its direction differs from {preferred}'s by {pair.angle_median_deg:.1f} deg (median), "
                           f"{pair.angle_p95_deg:.1f} deg (95th percentile)"
                           + (f", {pair.angle_high_current_deg:.1f} deg at high current against "
                              f"{pair.angle_low_current_deg:.1f} deg at low current"
                              if np.isfinite(pair.angle_high_current_deg) else ""))
            if np.isfinite(f.current_sensitivity_percent) and f.current_sensitivity_percent > SENSITIVITY_PERCENT:
                why.append(f"its |field| follows the battery current ({f.current_slope:+.2f} per A, correlation "
                           f"{f.current_correlation:+.2f}: {f.current_sensitivity_percent:.1f} % over the flight)")
            if pair is not None and np.isfinite(pair.relative_current_slope) and why:
                why.append(f"against {preferred} it moves by {pair.relative_current_slope:.2f} per A of battery current")
            if (np.isfinite(f.variation_percent) and f.variation_percent > 3.0
                    and f.variation_percent > 3 * best.variation_percent):
                why.append(f"its |field| varies {f.variation_percent:.2f} % RMS against {best.variation_percent:.2f} %")
            if why:
                disable.append(f.label)
                evidence.append(f"disable {f.label}: " + "; ".join(why))
            else:
                evidence.append(f"{f.label} agrees with {preferred}"
                                + (f" (direction within {pair.angle_p95_deg:.1f} deg, 95th percentile)" if pair else ""))
    return Agreement(tuple(figs), tuple(pairs), preferred, tuple(disable), tuple(evidence), n)
