r"""Fleet QA: the devices that stand out from the fleet, fit poorly, or drifted since the last run.

Outliers against the fleet (Iglewicz & Hoaglin, *How to Detect and Handle Outliers*, ASQC 1993,
§3.3, the modified z-score)
    For each parameter :math:`p` over the ``ok`` rows of one group (same sensor, raw unit and
    calibrated unit: a mixed fleet is compared like with like),

    .. math:: z_i = \frac{p_i - \tilde p}{\max(\mathrm{MAD}/0.6745,\ \tilde\sigma)}, \qquad
              \mathrm{MAD} = \operatorname{median}_i |p_i - \tilde p|                          (1)

    with :math:`\tilde p` the median and :math:`\tilde\sigma` the median of the devices' own
    standard deviations of the parameter (from each fit's covariance): without that floor, a fleet
    of near-identical units (MAD at the level of the fit noise, estimated from a handful of them)
    would flag units for noise. :math:`|z_i| > 3.5` flags the device (the authors' threshold;
    ``threshold``). When MAD is 0 (more than half the fleet identical) the mean absolute deviation
    is used, :math:`1.253314\,\mathrm{MeanAD}` in place of :math:`\mathrm{MAD}/0.6745` (eq. 2); when
    that and the floor are 0 too, nothing is flagged. A group of fewer than :data:`MIN_GROUP`
    devices is not scored (a median of a handful says little). The parameters: the offsets
    ``offset_x/y/z``; the scale terms, the diagonal of the matrix ``scale_x/y/z = matrix_ii``; the
    cross-axis terms, the symmetric off-diagonal part relative to the mean scale,
    ``cross_xy = (m_01 + m_10) / 2 / mean(m_ii)`` (and xz, yz), with the standard deviations
    propagated alike.

Poor fits
    A cross-validated residual above ``max_residual`` (default 5 %, MotionCal's fit-error threshold,
    :data:`spherecal.quality.GOOD`) or a coverage below ``min_coverage`` (default 60 % of the 100
    cells) flags the device; so does a row that is ``refused`` or ``error``.

Drift since a previous run (rows matched on device and session, both ``ok``)
    Offset change in % of the field, in calibrated units by the new matrix:
    :math:`100\,\lVert M (b - b_0)\rVert / F` (eq. 3). Heading change: a level device in a
    horizontal field, headings :math:`\psi` every degree: the raw reading
    :math:`x = b + M^{-1} F (\cos\psi, \sin\psi, 0)` is calibrated by the previous calibration,
    :math:`y = M_0 (x - b_0)`, and the change is :math:`\max_\psi |\operatorname{wrap}(\operatorname{atan2}(y_2, y_1) - \psi)|`
    in degrees (eq. 4). Flagged above ``max_offset_drift`` (default 2 % of the field) or
    ``max_heading_drift`` (default 1 degree).
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from ..quality import GOOD

MIN_GROUP = 8
THRESHOLD = 3.5
MAX_RESIDUAL = GOOD["fit_error_percent"]
MIN_COVERAGE = 60.0
MAX_OFFSET_DRIFT = 2.0
MAX_HEADING_DRIFT = 1.0
PARAMETERS = ("offset_x", "offset_y", "offset_z", "scale_x", "scale_y", "scale_z", "cross_xy", "cross_xz", "cross_yz")


def robust_z(values: Iterable[float], floor: float = 0.0) -> np.ndarray:
    """Modified z-scores (eqs. 1-2 of the module docstring).

    Parameters
    ----------
    values : iterable of float
    floor : float
        The least spread (the median standard deviation of the devices' own estimates).

    Returns
    -------
    numpy.ndarray
        One score per value (0 everywhere when every spread is 0).

    Examples
    --------
    >>> robust_z([1.0, 1.1, 0.9, 1.0, 5.0]).round(2).tolist()
    [0.0, 0.67, -0.67, 0.0, 26.98]
    >>> robust_z([1.0, 1.1, 0.9, 1.0, 5.0], floor=1.0).round(2).tolist()
    [0.0, 0.1, -0.1, 0.0, 4.0]
    """
    p = np.asarray(list(values), dtype=float)
    med = float(np.median(p))
    mad = float(np.median(np.abs(p - med)))
    spread = mad / 0.6745 if mad > 0 else 1.253314 * float(np.mean(np.abs(p - med)))
    spread = max(spread, float(floor) if np.isfinite(floor) else 0.0)
    if spread > 0:
        return (p - med) / spread
    return np.zeros_like(p)


def parameters(row: dict) -> dict:
    """The QA parameters of one ``ok`` row (module docstring), and their standard deviations.

    Parameters
    ----------
    row : dict

    Returns
    -------
    dict
        ``{name: value}`` for :data:`PARAMETERS`, and ``{name + "_std": value}`` (nan when the fit
        gave none).
    """
    M = matrix(row)
    S = np.array([[_num(row.get(f"matrix_std_{i}{j}")) for j in range(3)] for i in range(3)])
    mean_scale = float(np.mean(np.diag(M)))
    out = {f"offset_{a}": float(row[f"offset_{a}"]) for a in "xyz"}
    out.update({f"offset_{a}_std": _num(row.get(f"offset_std_{a}")) for a in "xyz"})
    out.update({f"scale_{a}": float(M[i, i]) for i, a in enumerate("xyz")})
    out.update({f"scale_{a}_std": float(S[i, i]) for i, a in enumerate("xyz")})
    for name, (i, j) in (("cross_xy", (0, 1)), ("cross_xz", (0, 2)), ("cross_yz", (1, 2))):
        out[name] = float((M[i, j] + M[j, i]) / 2 / mean_scale) if mean_scale else float("nan")
        out[name + "_std"] = float(np.hypot(S[i, j], S[j, i]) / 2 / abs(mean_scale)) if mean_scale else float("nan")
    return out


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def matrix(row: dict) -> np.ndarray:
    """The 3 x 3 matrix of a row."""
    return np.array([[float(row[f"matrix_{i}{j}"]) for j in range(3)] for i in range(3)])


def offset(row: dict) -> np.ndarray:
    """The offset of a row."""
    return np.array([float(row[f"offset_{a}"]) for a in "xyz"])


def drift(row: dict, old: dict) -> tuple[float, float]:
    """Offset change in % of the field and heading change in degrees (eqs. 3-4).

    Parameters
    ----------
    row, old : dict
        The new and the previous ``ok`` row of one device.

    Returns
    -------
    tuple of float
    """
    M, b, F = matrix(row), offset(row), float(row["field"])
    M0, b0 = matrix(old), offset(old)
    off = 100.0 * float(np.linalg.norm(M @ (b - b0))) / F
    psi = np.radians(np.arange(360.0))
    u = np.column_stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)])
    x = b + (u * F) @ np.linalg.inv(M).T
    y = (x - b0) @ M0.T
    d = np.angle(np.exp(1j * (np.arctan2(y[:, 1], y[:, 0]) - psi)))
    return off, float(np.degrees(np.max(np.abs(d))))


def _group(row):
    return (row.get("sensor") or "", row.get("units") or "", row.get("calibrated_units") or "")


SCALE_GAP = 3.0  # fields of one group differ by less; a gap of 3 x between sorted fields: another unit


def _split_by_scale(groups: dict) -> dict:
    """A group without a stated unit split where its sorted fields jump by SCALE_GAP: counts and
    gauss (or uT) of devices whose unit nobody stated are not one population."""
    out = {}
    for g, members in groups.items():
        if g[1] or len(members) < 2:
            out[g] = members
            continue
        ms = sorted(members, key=lambda r: _num(r.get("field")))
        f = np.array([_num(r.get("field")) for r in ms])
        ok = np.isfinite(f) & (f > 0)
        if not ok.all() or len(f) < 2:
            out[g] = members
            continue
        cuts = np.flatnonzero(f[1:] / f[:-1] > SCALE_GAP) + 1
        if not len(cuts):
            out[g] = members
            continue
        for part in np.split(np.arange(len(ms)), cuts):
            sub = [ms[i] for i in part]
            out[(*g, f"fields {f[part[0]]:.3g}..{f[part[-1]]:.3g}")] = sub
    return out


def fleet_qa(rows: list[dict], previous: list[dict] | None = None, *, threshold: float = THRESHOLD,
             max_residual: float = MAX_RESIDUAL, min_coverage: float = MIN_COVERAGE,
             max_offset_drift: float = MAX_OFFSET_DRIFT, max_heading_drift: float = MAX_HEADING_DRIFT) -> dict:
    """Flag the outliers, poor fits and drifts of a fleet (module docstring); sets each row's ``qa_flags``.

    Parameters
    ----------
    rows : list of dict
        The results table (its rows get their ``qa_flags``).
    previous : list of dict, optional
        The table of a previous run (drift).
    threshold, max_residual, min_coverage, max_offset_drift, max_heading_drift : float
        The thresholds (module docstring).

    Returns
    -------
    dict
        ``thresholds``, ``counts`` (per status), ``groups`` (per group: devices, and per parameter
        the median and MAD, or why it was not scored), ``flags`` (one dict per flag: device, session,
        kind, parameter, value, score, limit) and ``drift`` (per matched device).
    """
    flags: list = []
    by_key = {}
    for r in rows:
        r["qa_flags"] = []
        by_key[(r["device"], r.get("session") or "")] = r

    def flag(r, kind, parameter, value, score, limit, text):
        flags.append({"device": r["device"], "session": r.get("session") or "", "kind": kind, "parameter": parameter,
                      "value": value, "score": score, "limit": limit, "text": text})
        r["qa_flags"].append(text)

    groups: dict = {}
    for r in rows:
        if r.get("status") == "ok":
            groups.setdefault(_group(r), []).append(r)
    groups = _split_by_scale(groups)
    group_info = []
    for g, members in sorted(groups.items()):
        info = {"sensor": g[0], "units": g[1], "calibrated_units": g[2], "devices": len(members), "parameters": {}}
        if len(g) > 3:
            info["field_scale"] = g[3]
        group_info.append(info)
        if len(members) < MIN_GROUP:
            info["note"] = f"fewer than {MIN_GROUP} devices: not scored"
            continue
        params = [parameters(r) for r in members]
        for name in PARAMETERS:
            vals = np.array([p[name] for p in params])
            ok = np.isfinite(vals)
            med = float(np.median(vals[ok])) if ok.any() else float("nan")
            info["parameters"][name] = {"median": med, "mad": float(np.median(np.abs(vals[ok] - med))) if ok.any() else
                                        float("nan")}
            if ok.sum() < MIN_GROUP:
                continue
            sd = np.array([p[name + "_std"] for p in params])
            floor = float(np.median(sd[np.isfinite(sd)])) if np.isfinite(sd).any() else 0.0
            info["parameters"][name]["floor"] = floor
            z = np.full(len(vals), np.nan)
            z[ok] = robust_z(vals[ok], floor)
            for r, v, zi in zip(members, vals, z):
                if np.isfinite(zi) and abs(zi) > threshold:
                    flag(r, "outlier", name, float(v), float(zi), threshold,
                         f"{name} {v:.6g} is an outlier of the fleet (robust z {zi:+.1f}, |z| > {threshold:g})")
    for r in rows:
        st = r.get("status")
        if st != "ok":
            flag(r, st, "status", None, None, None, f"{st}: {r.get('message') or ''}".strip())
            continue
        cv = r.get("residual_cv_percent")
        res = cv if cv is not None and math.isfinite(cv) else r.get("residual_percent")
        if res is not None and math.isfinite(res) and res > max_residual:
            flag(r, "residual", "residual_cv_percent", float(res), None, max_residual,
                 f"residual {res:.3g} % above {max_residual:g} %")
        c = r.get("coverage_percent")
        if c is not None and math.isfinite(c) and c < min_coverage:
            flag(r, "coverage", "coverage_percent", float(c), None, min_coverage,
                 f"coverage {c:.0f} % below {min_coverage:g} %")
    drifts = []
    if previous is not None:
        old = {(r["device"], r.get("session") or ""): r for r in previous if r.get("status") == "ok"}
        for key, r in sorted(by_key.items()):
            if r.get("status") != "ok" or key not in old:
                continue
            try:
                off, head = drift(r, old[key])
            except (np.linalg.LinAlgError, ValueError, TypeError, KeyError):
                continue
            drifts.append({"device": key[0], "session": key[1], "offset_change_percent": off, "heading_change_deg": head})
            if off > max_offset_drift:
                flag(r, "drift", "offset_change_percent", off, None, max_offset_drift,
                     f"offset moved {off:.3g} % of the field since the previous run (limit {max_offset_drift:g} %)")
            if head > max_heading_drift:
                flag(r, "drift", "heading_change_deg", head, None, max_heading_drift,
                     f"heading changed up to {head:.3g} deg since the previous run (limit {max_heading_drift:g} deg)")
    counts = {s: sum(1 for r in rows if r.get("status") == s) for s in ("ok", "refused", "error")}
    reasons: dict = {}
    for r in rows:
        for name in r.get("reasons") or []:
            reasons[name] = reasons.get(name, 0) + 1
    return {"reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "thresholds": {"robust_z": threshold, "min_group": MIN_GROUP, "max_residual_percent": max_residual,
                           "min_coverage_percent": min_coverage, "max_offset_drift_percent": max_offset_drift,
                           "max_heading_drift_deg": max_heading_drift},
            "counts": counts, "groups": group_info, "flags": flags, "drift": drifts,
            "flagged_devices": len({(f["device"], f["session"]) for f in flags})}


def summary_text(qa: dict, limit: int = 20) -> str:
    """The QA as lines for the terminal.

    Parameters
    ----------
    qa : dict
        From :func:`fleet_qa`.
    limit : int
        At most this many flags are listed.

    Returns
    -------
    str
    """
    c, t = qa["counts"], qa["thresholds"]
    why = qa.get("reasons") or {}
    refused = f"{c['refused']} refused" + (f" ({', '.join(f'{k} {v}' for k, v in why.items())})" if why else "")
    lines = [f"fleet QA: {c['ok']} ok, {refused}, {c['error']} error; {qa['flagged_devices']} unit(s) "
             f"flagged (outliers: robust z over the fleet, |z| > {t['robust_z']:g}; residual > "
             f"{t['max_residual_percent']:g} %; coverage < {t['min_coverage_percent']:g} %)"]
    for f in qa["flags"][:limit]:
        who = f["device"] + (f" / {f['session']}" if f["session"] else "")
        lines.append(f"  {who}: {f['text']}")
    if len(qa["flags"]) > limit:
        lines.append(f"  ... and {len(qa['flags']) - limit} more (see the QA file)")
    return "\n".join(lines)
