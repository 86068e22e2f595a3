r"""What each autopilot accepts: the limits its own calibrator and its pre-arm checks apply.

An exported parameter file that the autopilot would refuse is refused here (exit 3, nothing
written; ``--force`` writes it with the finding in the file); what the autopilot only warns about is
a warning. The limits, in the autopilot's units (milligauss for ArduPilot, gauss for PX4):

ArduPilot compass
    * pre-arm (``libraries/AP_Arming/AP_Arming.cpp``, ``AP_Arming::compass_checks``): "Compass
      offsets too high" when the *length* of COMPASS_OFSn exceeds COMPASS_OFFS_MAX (the vehicle's
      value from the log; else ``AP_COMPASS_OFFSETS_MAX_DEFAULT`` = 1800 of firmware 4.x; firmware
      before 3.5, which predates the parameter (ArduPilot PR 5968, 2017), checks a fixed 600); "Check
      mag field" when the corrected field's strength ``|MAT SCALE (raw + OFS)|`` is outside
      ``AP_ARMING_COMPASS_MAGFIELD_MIN`` = 185 .. ``MAX`` = 875 mG.
    * its calibrator (``libraries/AP_Compass/CompassCalibrator.cpp``, ``fit_acceptable``): radius
      150 < r < 950 mG (FIELD_RADIUS_MIN/MAX; the radius DIA/ODI are fitted to, the field over
      COMPASS_SCALE), each ``|offset| < COMPASS_OFFS_MAX``,
      ``0.2 < diag < 5``, ``|offdiag| < 1`` and a fitness (the mean squared residual
      ``(r - |W (s + o)|)^2``) of at most COMPASS_CAL_FIT squared, i.e. an RMS residual of at most
      COMPASS_CAL_FIT mG (default 16, ``AP_COMPASS_CALIBRATION_FITNESS_DEFAULT``); only the first
      compass, when external, gets that tolerance, every other one twice it
      (``AP_Compass_Calibration.cpp``, ``_start_calibration``). ``fix_radius`` fails with "bad
      radius" when the scale factor to the expected field leaves [1/1.5, 1.5]
      (COMPASS_MIN/MAX_SCALE_FACTOR).

ArduPilot accelerometer (``libraries/AP_AccelCal/AccelCalibrator.cpp``, ``accept_result``)
    each ``|INS_ACCOFFS| <= 9.80665`` m/s^2 (GRAVITY_MSS) and ``0.8 <= INS_ACCSCAL <= 1.2``.

PX4 magnetometer (``src/modules/commander/mag_calibration.cpp``, ``check_calibration_result``)
    fails on a sphere radius outside 0.2 <= r < 0.7 gauss or a scale that is not positive; warns on
    an offset above ``MAG_MAX_OFFSET_LEN`` = 1.3 gauss on any axis ("large offsets": the sensor
    saturates in some directions). CAL_MAGn_xSCALE outside its parameter range 0.1 .. 3.0 is a
    warning too. PX4's accelerometer calibration limits are not checked here.

Numbers that are not in the autopilot's unit (a calibration in counts) cannot be judged: the
export then says that the limits were not checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InsufficientDataError

AP_OFFS_MAX_DEFAULT = 1800.0  # AP_COMPASS_OFFSETS_MAX_DEFAULT, firmware 4.x (mG)
AP_OFFS_MAX_BEFORE_PARAMETER = 600.0  # AP_Arming before COMPASS_OFFS_MAX existed (mG)
AP_FIELD_PREARM = (185.0, 875.0)  # AP_ARMING_COMPASS_MAGFIELD_MIN / MAX (mG)
AP_RADIUS = (150.0, 950.0)  # CompassCalibrator FIELD_RADIUS_MIN / MAX (mG)
AP_DIAG = (0.2, 5.0)
AP_OFFDIAG = 1.0
AP_CAL_FIT_DEFAULT = 16.0  # AP_COMPASS_CALIBRATION_FITNESS_DEFAULT (mG RMS)
AP_SCALE_RANGE = (1 / 1.5, 1.5)  # COMPASS_MIN/MAX_SCALE_FACTOR
AP_ACC_OFFS = 9.80665  # GRAVITY_MSS
AP_ACC_SCAL = (0.8, 1.2)
PX4_RADIUS = (0.2, 0.7)  # gauss, [min, max)
PX4_OFFSET_WARN = 1.3  # MAG_MAX_OFFSET_LEN, gauss
PX4_SCALE_RANGE = (0.1, 3.0)  # CAL_MAGn_xSCALE min / max


@dataclass(frozen=True)
class Finding:
    """One limit of an autopilot that an export breaks."""

    autopilot: str  # "ArduPilot" or "PX4"
    check: str  # what the autopilot says or does
    detail: str  # the number found against the limit, naming the parameter
    source: str  # file and function of the autopilot's source
    refuse: bool  # the autopilot refuses (pre-arm, or its calibrator fails); else it warns

    def text(self) -> str:
        return f"{self.check}: {self.detail} ({self.source})"


def _f(v) -> str:
    return f"{float(v):.5g}"


def ardupilot_compass(ofs, mat, scale: float, field_mg: float, fitness_mg: float | None, limits: dict | None,
                      slot_suffix: str = "", first_external: bool | None = None,
                      version: tuple | None = None) -> list[Finding]:
    """The limits of ArduPilot's compass calibrator and pre-arm checks (module docstring).

    Parameters
    ----------
    ofs : array_like, shape (3,)
        COMPASS_OFSn as written (mG).
    mat : array_like, shape (3, 3)
        The DIA/ODI matrix as written.
    scale : float
        COMPASS_SCALEn as written (1 when none is): the calibrator's radius is ``field_mg / scale``.
    field_mg : float
        The corrected field's strength (mG), ``|MAT scale (raw + OFS)|``.
    fitness_mg : float or None
        The RMS residual of the fit (mG); None: not checked.
    limits : dict or None
        The vehicle's COMPASS_OFFS_MAX and COMPASS_CAL_FIT from its log (a value None: the log does not
        hold it); None: no log (4.x defaults).
    slot_suffix : str
        "", "2" or "3".
    first_external : bool or None
        The compass is the first and external (the calibrator's tolerance), False: another; None:
        unknown (the larger tolerance, an internal compass's).
    version : tuple or None
        The log's firmware (major, minor): before 3.5 there was no COMPASS_OFFS_MAX, and the pre-arm
        check used a fixed 600 mG.
    """
    out = []
    n = slot_suffix
    ofs = np.asarray(ofs, float)
    mat = np.asarray(mat, float)
    lim = limits or {}
    if lim.get("COMPASS_OFFS_MAX") is not None:
        omax, why = float(lim["COMPASS_OFFS_MAX"]), "the vehicle's COMPASS_OFFS_MAX"
    elif version is not None and tuple(version) < (3, 5):
        omax, why = AP_OFFS_MAX_BEFORE_PARAMETER, (f"the fixed limit of firmware {version[0]}.{version[1]}, "
                                                   "before COMPASS_OFFS_MAX")
    else:
        omax, why = AP_OFFS_MAX_DEFAULT, ("COMPASS_OFFS_MAX's default in firmware 4.x" + (
            "; the log does not hold the vehicle's value" if limits is not None else ""))
    length = float(np.linalg.norm(ofs))
    if length > omax:
        out.append(Finding("ArduPilot", "pre-arm check 'Compass offsets too high'",
                           f"the length of COMPASS_OFS{n} is {_f(length)} mG, above {_f(omax)} ({why})",
                           "AP_Arming.cpp, AP_Arming::compass_checks", True))
    worst = int(np.argmax(np.abs(ofs)))
    if abs(ofs[worst]) >= omax:
        out.append(Finding("ArduPilot", "its calibrator fails the fit",
                           f"COMPASS_OFS{n}_{'XYZ'[worst]} = {_f(ofs[worst])} mG, |offset| must stay below {_f(omax)} "
                           f"({why})", "CompassCalibrator.cpp, fit_acceptable", True))
    strength = float(field_mg)
    lo, hi = AP_FIELD_PREARM
    if not lo <= strength <= hi:
        out.append(Finding("ArduPilot", "pre-arm check 'Check mag field'",
                           f"the corrected field would be {_f(strength)} mG, outside {lo:g}..{hi:g} mG",
                           "AP_Arming.cpp, AP_Arming::compass_checks", True))
    radius = float(field_mg) / float(scale)
    if not AP_RADIUS[0] < radius < AP_RADIUS[1]:
        out.append(Finding("ArduPilot", "its calibrator fails the fit",
                           f"the field radius {_f(radius)} mG is outside {AP_RADIUS[0]:g}..{AP_RADIUS[1]:g} mG",
                           "CompassCalibrator.cpp, fit_acceptable", True))
    for i, a in enumerate("XYZ"):
        d = mat[i, i]
        if not AP_DIAG[0] < d < AP_DIAG[1]:
            out.append(Finding("ArduPilot", "its calibrator fails the fit",
                               f"COMPASS_DIA{n}_{a} = {_f(d)}, outside {AP_DIAG[0]:g}..{AP_DIAG[1]:g}",
                               "CompassCalibrator.cpp, fit_acceptable", True))
    for name, v in ((f"COMPASS_ODI{n}_X", mat[0, 1]), (f"COMPASS_ODI{n}_Y", mat[0, 2]), (f"COMPASS_ODI{n}_Z", mat[1, 2])):
        if abs(v) >= AP_OFFDIAG:
            out.append(Finding("ArduPilot", "its calibrator fails the fit", f"{name} = {_f(v)}, |ODI| must stay below 1",
                               "CompassCalibrator.cpp, fit_acceptable", True))
    if fitness_mg is not None and np.isfinite(fitness_mg):
        tol = lim.get("COMPASS_CAL_FIT")
        tol, twhy = (float(tol), "the vehicle's COMPASS_CAL_FIT") if tol is not None else (AP_CAL_FIT_DEFAULT,
                                                                                         "COMPASS_CAL_FIT's default")
        if first_external is not True:
            tol, twhy = 2 * tol, twhy + ", twice: the calibrator's tolerance for " + (
                "a compass that is not the first external one" if first_external is False else
                "any compass but the first external one, which this one is not known to be")
        if fitness_mg > tol:
            out.append(Finding("ArduPilot", "its calibrator fails the fit",
                               f"the RMS residual is {_f(fitness_mg)} mG, above {_f(tol)} mG ({twhy})",
                               "CompassCalibrator.cpp, fit_acceptable", True))
    return out


def ardupilot_accel(ofs, scal, prefix: str = "INS_ACC") -> list[Finding]:
    """ArduPilot's accelerometer calibrator's limits (``AccelCalibrator::accept_result``)."""
    out = []
    for i, a in enumerate("XYZ"):
        if abs(float(ofs[i])) > AP_ACC_OFFS:
            out.append(Finding("ArduPilot", "its accelerometer calibrator fails the fit",
                               f"{prefix}OFFS_{a} = {_f(ofs[i])} m/s^2, |offset| must stay at most {AP_ACC_OFFS:g}",
                               "AccelCalibrator.cpp, accept_result", True))
        if not AP_ACC_SCAL[0] <= float(scal[i]) <= AP_ACC_SCAL[1]:
            out.append(Finding("ArduPilot", "its accelerometer calibrator fails the fit",
                               f"{prefix}SCAL_{a} = {_f(scal[i])}, outside {AP_ACC_SCAL[0]:g}..{AP_ACC_SCAL[1]:g}",
                               "AccelCalibrator.cpp, accept_result", True))
    return out


def px4_mag(ofs, S, field_g: float, prefix: str = "CAL_MAG0_") -> list[Finding]:
    """PX4's magnetometer calibration limits (``check_calibration_result``) and parameter ranges."""
    out = []
    r = float(field_g)
    if not PX4_RADIUS[0] <= r < PX4_RADIUS[1]:
        out.append(Finding("PX4", "its calibration fails ('sphere radius invalid')",
                           f"the field radius {_f(r)} gauss is outside {PX4_RADIUS[0]:g}..{PX4_RADIUS[1]:g} gauss",
                           "mag_calibration.cpp, check_calibration_result", True))
    for i, a in enumerate("XYZ"):
        d = float(S[i][i])
        if d <= 0:
            out.append(Finding("PX4", "its calibration fails ('non-positive scale')", f"{prefix}{a}SCALE = {_f(d)}",
                               "mag_calibration.cpp, check_calibration_result", True))
        elif not PX4_SCALE_RANGE[0] <= d <= PX4_SCALE_RANGE[1]:
            out.append(Finding("PX4", "outside the parameter's range",
                               f"{prefix}{a}SCALE = {_f(d)}, range {PX4_SCALE_RANGE[0]:g}..{PX4_SCALE_RANGE[1]:g}",
                               "CAL_MAGn_xSCALE parameter definition", False))
        if abs(float(ofs[i])) > PX4_OFFSET_WARN:
            out.append(Finding("PX4", "its calibration warns 'large offsets' (the sensor saturates in some directions)",
                               f"{prefix}{a}OFF = {_f(ofs[i])} gauss, above {PX4_OFFSET_WARN:g}",
                               "mag_calibration.cpp, check_calibration_result", False))
    return out


def settle(findings: list[Finding], fmt: str, limits: str = "refuse", context: list[str] | None = None,
           sensor: str = "magnetometer") -> list[str]:
    """The warnings of an export's findings; with ``limits="refuse"`` a refusal is raised instead.

    Parameters
    ----------
    findings : list of Finding
    fmt : str
        The export format, for the message.
    limits : {"refuse", "warn"}
        ``"warn"`` (``--force``) writes what the autopilot would refuse, saying so in the file.
    context : list of str, optional
        What the export already warns about that explains a refusal, added to its text.
    sensor : str
        For the advice.

    Returns
    -------
    list of str
        Warnings for the file and the user.

    Raises
    ------
    InsufficientDataError
        A finding the autopilot refuses, with ``limits="refuse"`` (exit 3, reason ``autopilot``).
    """
    refused = [f for f in findings if f.refuse]
    if refused and limits == "refuse":
        who = refused[0].autopilot
        raise InsufficientDataError(
            f"to {fmt}: {who} would refuse this calibration: " + "; ".join(f.text() for f in refused)
            + "".join(f" (note: {c})" for c in context or [])
            + ". Nothing written. " + (
                "Calibrate again away from iron and power wiring (an offset that large, or a residual that large, "
                "means the compass sees its surroundings), check the units" if sensor == "magnetometer" else
                "Check the units and the sensor's range setting, and record still poses again")
            + ", or write it anyway with --force", reasons=("autopilot",))
    out = [f"{f.autopilot} would refuse this (written with --force or --no-checks): {f.text()}" for f in refused]
    out += [f"{f.autopilot}: {f.text()}" for f in findings if not f.refuse]
    return out
