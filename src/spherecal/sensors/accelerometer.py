"""Accelerometer workflow: gravity as the field, static poses from a continuous log, units.

At rest an accelerometer reads the specific force, +1 g along the axis that points up, so the
calibrated readings should have the magnitude of local gravity: 1 g (standard, 9.80665 m/s^2) by
default, or the WGS84 normal gravity at the calibration site (:mod:`spherecal.sensors.gravity`).
Readings taken while the device moves carry its acceleration, so by default the fit uses the
still intervals only (:mod:`spherecal.sensors.static`), each averaged into one pose.
"""

from __future__ import annotations

import numpy as np

from ..calibration import Calibration
from ..errors import InputError, InsufficientDataError
from ..fit.core import fit
from .geomagnetic import parse_location
from .gravity import normal_gravity
from .static import detect_still, require_poses
from ..units import G0, canonical, factor


# a log whose still poses hold at least this share of its readings is a pose session: it is fitted
# on its poses, and refused when they are too few
POSE_SESSION_SHARE = 0.3


def gravity_value(gravity: str | float = "standard", location: str | None = None) -> tuple[float, dict]:
    """The gravity a calibration aims at, and how it was chosen.

    Parameters
    ----------
    gravity : {"standard", "local"} or float
        ``"standard"``: 9.80665 m/s^2; ``"local"``: WGS84 normal gravity at ``location``; a number:
        that value in m/s^2 (9.7..9.9).
    location : str, optional
        ``"LAT,LON[,HEIGHT_M]"``, needed for ``"local"``.

    Returns
    -------
    tuple of (float, dict)
        Gravity in m/s^2 and a description recorded in the calibration's metadata.

    Examples
    --------
    >>> from spherecal.sensors import gravity_value
    >>> round(gravity_value("local", "45,0")[0], 4)
    9.8062
    """
    if gravity in (None, "standard"):
        return G0, {"model": "standard", "value_m_s2": G0}
    if gravity == "local":
        if location is None:
            raise InputError("gravity: 'local' needs --location LAT,LON[,HEIGHT_M]")
        lat, lon, h = parse_location(location)
        g = normal_gravity(lat, h)
        return g, {"model": "WGS84 normal gravity (Somigliana, free-air)", "latitude": lat, "longitude": lon,
                   "height_m": h, "value_m_s2": g}
    try:
        g = float(gravity)
    except (TypeError, ValueError):
        raise InputError(f"gravity: expected 'standard', 'local' or a value in m/s^2, found {gravity!r}") from None
    if not 9.7 < g < 9.9:
        raise InputError(f"gravity: {g} m/s^2 is not a gravity on Earth (9.78..9.84 m/s^2)")
    return g, {"model": "given", "value_m_s2": g}


def infer_units(samples) -> str:
    """The raw unit an accelerometer's readings are in, from their median magnitude: about 1 -> g,
    about 9.8 -> m/s^2, anything else -> counts (no physical size claimed)."""
    x = np.asarray(samples, dtype=float)
    with np.errstate(invalid="ignore"):
        m = float(np.nanmedian(np.linalg.norm(x, axis=1))) if len(x) else float("nan")
    if 0.5 <= m <= 2.0:
        return "g"
    if 0.5 * G0 <= m <= 2.0 * G0:
        return "m/s^2"
    return "counts"


COMMON_LSB_PER_G = (256, 512, 1000, 1024, 2048, 4096, 8192, 16384, 32768)  # MEMS ranges +-2..+-16 g, and mg


def check_stated_unit(x: np.ndarray, units: str) -> None:
    """Readings stated in g or m/s^2 whose size is not gravity's in that unit (0.5-2 g), before any
    fit: a unit mixed up is a wrong option (exit 2) naming the unit or the sensitivity that fits.

    Raises
    ------
    InputError
        The median reading is outside 0.5-2 g in ``units``; the message names the other unit
        (g for m/s^2 and back) or ``--units counts --lsb-per-g N`` for a common sensitivity N
        (``COMMON_LSB_PER_G``) that makes it gravity.
    """
    r = np.linalg.norm(x[np.all(np.isfinite(x), axis=1)], axis=1)
    if len(r) < 3:
        return
    m = float(np.median(r))
    in_g = m * factor(units, "g")
    if 0.5 <= in_g <= 2.0 or m == 0:
        return
    other = "g" if units == "m/s^2" else "m/s^2"
    if 0.5 <= m * factor(other, "g") <= 2.0:
        fix = f"they read {m * factor(other, 'g'):.3g} g as {other}: state --units {other}"
    else:
        fits = [n for n in COMMON_LSB_PER_G if 0.8 <= m / n <= 1.25]
        if fits:
            n = min(fits, key=lambda k: abs(np.log(m / k)))
            fix = (f"they look like counts of {n} per g (a median of {m:.4g}): state --units counts --lsb-per-g {n} "
                   "(the sensitivity of the sensor's range setting, in its datasheet)")
        else:
            fix = ("state the unit they are in (--units counts, with --lsb-per-g N if the sensitivity is known), or "
                   "check that the columns are the accelerometer's")
    raise InputError(f"units: accelerometer readings stated in {units} have a median size of {m:.4g} {units} "
                     f"({in_g:.3g} g), where gravity is 1 g: {fix}")


def fit_accelerometer(samples: np.ndarray, *, units: str | None = None, lsb_per_g: float | None = None,
                      gravity: str | float = "standard", location: str | None = None, static: str | bool = "auto",
                      fs: float | None = None, gyro: np.ndarray | None = None, init_time: float | None = None,
                      model: str = "auto", method: str = "robust", metadata: dict | None = None,
                      **kw) -> Calibration:
    """Calibrate an accelerometer: local gravity is the field.

    Parameters
    ----------
    samples : array_like, shape (n, 3)
        Raw readings: a continuous log or one reading per pose.
    units : {"g", "m/s^2", "counts"}, optional
        The raw unit; None infers it from the readings' magnitude (:func:`infer_units`: g near 1,
        m/s^2 near 9.8, otherwise counts) and records that it did. Counts are calibrated into g.
    lsb_per_g : float, optional
        The nominal sensitivity of counts (e.g. 16384 for an MPU6050 at +-2 g): a weak prior on the
        scale, so that a poorly covered cloud keeps a physical size.
    gravity : {"standard", "local"} or float
        See :func:`gravity_value`.
    location : str, optional
        ``"LAT,LON[,HEIGHT_M]"`` for ``gravity="local"``.
    static : {"auto", True, False}
        ``"auto"``: fit the means of the still poses when at least 6 distinct ones are found;
        True: require them (:class:`~spherecal.errors.InsufficientDataError` otherwise); False: fit
        every reading.
    fs : float, optional
        Sampling rate in Hz for the still detector (100 Hz is assumed, and recorded, when absent).
    gyro : array_like, shape (n, 3), optional
        Gyroscope readings of the same log: their bias over the still intervals is reported.
    init_time : float, optional
        Seconds of stillness at the start of the log, the still detector's noise reference.
    model, method : str
        As for :func:`spherecal.fit.fit` (``"auto"`` chooses the model by BIC; ``"robust"`` is the
        M-estimator with a high-breakdown start, ``"paper"`` the published baseline).
    metadata : dict, optional
        Extra entries recorded in the calibration's metadata.
    **kw
        Further options of :func:`spherecal.fit.fit` (``prior``, ``seed``, ``time``, ``rows``...); of a
        pose session, the still readings are examined for changes along the recording.

    Returns
    -------
    Calibration
        ``calibrated = matrix @ (raw - offset)`` in g (or m/s^2 when the raw unit is m/s^2), with
        quality figures; the gravity model, units and still poses in ``metadata["accelerometer"]``.

    Raises
    ------
    InputError
        A unit, gravity or sensitivity that cannot be right.
    InsufficientDataError
        Readings that cannot determine the calibration (too few, too little spread, poses required
        but not found).

    Examples
    --------
    >>> import numpy as np
    >>> from spherecal import simulate
    >>> from spherecal.sensors import fit_accelerometer
    >>> sim = simulate.simulate(800, field=1.0, offset=(0.02, -0.01, 0.03), noise=0.002, seed=1)
    >>> cal = fit_accelerometer(sim.raw, units="g", static=False)
    >>> cal.units, bool(np.allclose(cal.offset, (0.02, -0.01, 0.03), atol=2e-3))
    ('g', True)
    """
    inferred = units is None
    u = infer_units(samples) if inferred else canonical(units, what="units")
    if u not in ("g", "m/s^2", "counts"):
        raise InputError(f"units: an accelerometer reads g, m/s^2 or counts, found {units!r}")
    g, gdesc = gravity_value(gravity, location)
    if u == "m/s^2":
        field, cal_units, nominal, gain = g, "m/s^2", None, "auto"
    else:
        field, cal_units = g / G0, "g"
        if u == "counts":
            if lsb_per_g is not None and not (float(lsb_per_g) > 0):
                raise InputError(f"lsb_per_g: expected a positive sensitivity, found {lsb_per_g!r}")
            nominal = 1.0 / float(lsb_per_g) if lsb_per_g else None
            gain = 0.1 if lsb_per_g else None
        else:
            nominal, gain = None, "auto"
    x = np.asarray(samples, dtype=float)
    if u in ("g", "m/s^2") and not inferred:
        check_stated_unit(x, u)
    meta = {"accelerometer": {"gravity": gdesc, "units_in": u, "lsb_per_g": lsb_per_g,
                              **({"units_inferred": True} if inferred else {})}}
    use = x
    basis = None
    if static not in (False, "no", None):
        if fs is None:
            fs = 100.0  # the still detector's windows are in seconds; most IMU logs run near 100 Hz
            meta["accelerometer"]["fs_assumed"] = fs
        still = detect_still(x, fs, gyro=gyro, init_time=init_time)
        meta["accelerometer"]["static"] = still.to_dict()
        if still.gyro_bias is not None:
            meta["accelerometer"]["gyro_bias"] = list(still.gyro_bias)
        if static in (True, "yes"):
            require_poses(still)
        held = float(still.mask(len(x)).mean()) if len(x) else 0.0
        if static == "auto" and still.distinct < 6 and held >= POSE_SESSION_SHARE:
            # a pose session with too few poses: every reading would be fitted, i.e. a few clusters and
            # the moves between them, which carry the device's own acceleration (a board log's first 2
            # poses gave an offset 0.8 g off with a predicted error of 1.7 %)
            raise InsufficientDataError(
                f"samples: {held:.0%} of the readings are held still, in only {still.distinct} distinct poses "
                "(at least 6 are needed; 12 for the full model); "
                + (still.advice[0].replace(", so a reduced model was fitted", "") + "; " if still.advice else "")
                + "or, for a recording turned slowly and continuously, fit every reading with --static no")
        if still.distinct >= 6:
            use = still.means
            basis = f"means of {len(still.poses)} static poses ({still.distinct} distinct) from {len(x)} readings"
            if len(use) < 7:
                # ArduPilot's accelcal: six faces, each still once. Six means give the six unknowns of the axis model
                # (offset and scale per axis, gravity known) exactly, with nothing left over to check them
                raise InsufficientDataError(
                    f"samples: {len(use)} still poses (the six faces of ArduPilot's accelerometer calibration) determine "
                    "the offset and scale of each axis exactly, with nothing left over to check them: spherecal needs at "
                    "least 7 poses (12 for the full model with cross-axis terms). Hold one more pose, tilted between "
                    "two faces (the edge between +X and +Z up, say), or hold each face twice with the device picked up "
                    "in between; or, for a recording turned slowly and continuously, fit every reading with --static no")
    meta.update(metadata or {})
    time, rows = kw.pop("time", None), kw.pop("rows", None)
    if basis is None:
        cal = fit(use, sensor="accelerometer", field=field, model=model, method=method,
                  units="counts" if u == "counts" else u, calibrated_units=cal_units, gain_prior=gain,
                  nominal_gain=nominal, metadata=meta, time=time, rows=rows, **kw)
    else:  # the pose means are fitted; the changes are looked for in the still readings, in their order
        from ..fit.core import check_in_time
        from ..fit.options import FitOptions

        cal = fit(use, sensor="accelerometer", field=field, model=model, method=method,
                  units="counts" if u == "counts" else u, calibrated_units=cal_units, gain_prior=gain,
                  nominal_gain=nominal, metadata=meta, time_check=False, **kw)
        held = np.flatnonzero(still.mask(len(x)) & np.all(np.isfinite(x), axis=1))
        r = np.arange(len(x)) if rows is None else np.asarray(rows)
        t = None if time is None else np.asarray(time, dtype=float)
        cal = check_in_time(cal, x[held], FitOptions(checks=kw.get("checks", True), nominal_gain=nominal),
                            time=None if t is None else t[held], rows=r[held])
    if basis is not None and cal.quality is not None:
        from dataclasses import replace

        q = cal.quality
        extra = tuple(meta["accelerometer"]["static"]["advice"])
        # a handful of pose means never fills 100 cells: the pose advice replaces the coverage warning
        kept = tuple(w for w in q.warnings if "directions are covered" not in w)
        cal = cal.replace(quality=replace(q, basis=basis, warnings=kept + extra))
    return cal
