"""Exports the autopilot would refuse are refused; numbers beyond a 32-bit float are refused; the
COMPASS_SCALE ArduPilot's calibrator would write.

Each limit is the autopilot's own (spherecal.export.limits cites file and function):
ArduPilot ``AP_Arming::compass_checks`` (offsets' length <= COMPASS_OFFS_MAX, field 185..875 mG),
``CompassCalibrator::fit_acceptable`` (radius 150..950 mG, 0.2 < DIA < 5, |ODI| < 1, RMS residual
<= COMPASS_CAL_FIT), ``AccelCalibrator::accept_result`` (|offset| <= 9.80665, 0.8 <= scale <= 1.2);
PX4 ``check_calibration_result`` in mag_calibration.cpp (0.2 <= radius < 0.7 G; offsets above
1.3 G only warned about).
"""

import copy
import json

import numpy as np
import pytest

import spherecal
from spherecal import Calibration
from spherecal.cli.main import main
from spherecal.errors import InputError, InsufficientDataError
from spherecal.export import export
from spherecal.simulate import simulate
from tests.export.test_exports import params

VEHICLE = {"autopilot": "ardupilot", "slot": 0, "external": True, "motor_after_matrix": True,
           "parameters": {"COMPASS_OFS_X": 0.0, "COMPASS_OFS_Y": 0.0, "COMPASS_OFS_Z": 0.0, "COMPASS_SCALE": 1.0}}


def _mag(offset_mG=(100.0, -50.0, 30.0), matrix=None, field=500.0, **meta):
    M = np.eye(3) if matrix is None else np.asarray(matrix, float)
    return Calibration(offset_mG, M, field, sensor="magnetometer", units="mG", metadata=meta)


def test_offset_beyond_compass_offs_max_is_refused_naming_it():
    cal = _mag((-2150.0, 0.0, 0.0))  # the case: written with exit 0 and no word before
    with pytest.raises(InsufficientDataError) as e:
        export(cal, "ardupilot")
    msg = str(e.value)
    assert "Compass offsets too high" in msg and "COMPASS_OFFS_MAX" in msg and "1800" in msg and "--force" in msg
    assert e.value.reasons == ("autopilot",)
    text, warns = export(cal, "ardupilot", limits="warn")
    assert "COMPASS_OFS_X,2150" in text and any("would refuse" in w for w in warns)
    assert "# warning: ArduPilot would refuse this (written with --force or --no-checks)" in text


def test_the_vehicles_own_compass_offs_max_decides():
    veh = {**VEHICLE, "limits": {"COMPASS_OFFS_MAX": 2500.0, "COMPASS_CAL_FIT": None}}
    text, _ = export(_mag((-2150.0, 0.0, 0.0), vehicle=veh), "ardupilot")  # the vehicle allows it
    assert "COMPASS_OFS_X,2150" in text
    tight = {**VEHICLE, "limits": {"COMPASS_OFFS_MAX": 800.0}}
    with pytest.raises(InsufficientDataError, match="above 800 .the vehicle's COMPASS_OFFS_MAX"):
        export(_mag((-700.0, 500.0, 0.0), vehicle=tight), "ardupilot")
    old = {**VEHICLE, "motor_after_matrix": False, "firmware_version": [3, 3], "limits": {"COMPASS_OFFS_MAX": None},
           "parameters": {k: v for k, v in VEHICLE["parameters"].items() if k != "COMPASS_SCALE"}}
    with pytest.raises(InsufficientDataError, match="fixed limit of firmware 3.3, before COMPASS_OFFS_MAX"):
        export(_mag((-700.0, 0.0, 0.0), vehicle=old), "ardupilot")  # the pre-arm check of 3.4 and older: 600


@pytest.mark.parametrize("kw, words", [
    (dict(field=1000.0), ("Check mag field", "field radius 1000")),
    (dict(field=120.0), ("Check mag field", "field radius 120")),
    (dict(matrix=np.diag([6.0, 1.0, 1.0])), ("COMPASS_DIA_X = 6",)),
    (dict(matrix=[[1.0, 1.2, 0.0], [1.2, 3.0, 0.0], [0.0, 0.0, 1.0]]), ("COMPASS_ODI_X = 1.2",)),
])
def test_ardupilot_calibrator_and_prearm_limits(kw, words):
    with pytest.raises(InsufficientDataError) as e:
        export(_mag(**kw), "ardupilot")
    assert all(w in str(e.value) for w in words)


def test_fitness_above_compass_cal_fit_is_refused():
    sim = simulate(600, field=500.0, noise=0.06, seed=5)  # 6 % noise: an RMS residual of about 30 mG
    cal = spherecal.fit(sim.raw, sensor="magnetometer", units="mG", field=500.0, checks=False)
    first = {**VEHICLE, "limits": {"COMPASS_CAL_FIT": 16.0}}
    with pytest.raises(InsufficientDataError, match="RMS residual is .* above 16 mG"):
        export(cal.replace(metadata={**cal.metadata, "vehicle": first, "log": {"instance": 0}}), "ardupilot")
    # an internal compass gets twice the tolerance (AP_Compass_Calibration.cpp, _start_calibration)
    internal = {**first, "external": False}
    text, _ = export(cal.replace(metadata={**cal.metadata, "vehicle": internal, "log": {"instance": 0}}), "ardupilot")
    assert "COMPASS_OFS_X" in text


def test_accelerometer_limits():
    ok = Calibration((0.1, -0.2, 0.3), np.diag([1.01, 0.99, 1.0]), 9.80665, sensor="accelerometer", units="m/s^2")
    export(ok, "ardupilot")
    for off, M, word in (((12.0, 0, 0), np.eye(3), "INS_ACCOFFS_X = 12"), ((0, 0, 0), np.diag([1.3, 1, 1]),
                                                                             "INS_ACCSCAL_X = 1.3")):
        bad = Calibration(off, M, 9.80665, sensor="accelerometer", units="m/s^2")
        with pytest.raises(InsufficientDataError, match=word):
            export(bad, "ardupilot")


def test_px4_radius_refused_and_large_offsets_warned():
    gauss = dict(sensor="magnetometer", units="gauss")
    with pytest.raises(InsufficientDataError, match="sphere radius invalid"):
        export(Calibration((0.1, 0, 0), np.eye(3), 0.8, **gauss), "px4")
    text, warns = export(Calibration((1.5, 0, 0), np.eye(3), 0.5, **gauss), "px4")
    assert any("large offsets" in w for w in warns) and "CAL_MAG0_XOFF\t1.5" in text


@pytest.mark.parametrize("fmt", ["ardupilot", "px4", "c", "arduino"])
def test_numbers_beyond_float32_refused_with_exit_2_and_nothing_written(tmp_path, capsys, fmt):
    d = _mag().to_dict()
    d["matrix"][0][0] = 1e300
    d["quality"] = None
    js = tmp_path / "huge.json"
    js.write_text(json.dumps(d))
    out = tmp_path / "out.txt"
    assert main(["export", str(js), "--to", fmt, "-o", str(out), "--force"]) == 2
    err = capsys.readouterr().err
    assert not out.exists() and "1e+300" in err and "32-bit float" in err
    with pytest.raises(InputError):
        export(Calibration.load(js), fmt, limits="warn")


def test_compass_scale_as_the_calibrator_sets_it():
    """CompassCalibrator::fix_radius: DIA/ODI stay as fitted to the cloud's radius and COMPASS_SCALE
    takes the gain to the expected field. With the local field given, spherecal writes that; without,
    the scale is 1 and DIA/ODI carry the gain to the fitted field."""
    sim = simulate(1500, field=1.0, noise=0.003, seed=8, scale=(1.1, 1.15, 1.05), offset=(0.1, -0.05, 0.08))
    raw = sim.raw * 480.0  # mG, a compass whose gain is 10-15 % high in a 480 mG field
    known = spherecal.fit(raw, sensor="magnetometer", units="mG", field=480.0)
    P = params(export(known, "ardupilot")[0])
    s = P["COMPASS_SCALE"]
    MAT = np.array([[P["COMPASS_DIA_X"], P["COMPASS_ODI_X"], P["COMPASS_ODI_Y"]],
                    [P["COMPASS_ODI_X"], P["COMPASS_DIA_Y"], P["COMPASS_ODI_Z"]],
                    [P["COMPASS_ODI_Y"], P["COMPASS_ODI_Z"], P["COMPASS_DIA_Z"]]])
    assert 0.85 < s < 0.92 and abs(np.linalg.det(MAT) - 1.0) < 1e-6
    ofs = np.array([P[f"COMPASS_OFS_{a}"] for a in "XYZ"])
    f = ((raw + ofs) * s) @ MAT.T  # correct_field: mag += ofs; mag *= scale; mag = MAT mag
    assert abs(np.median(np.linalg.norm(f, axis=1)) / 480.0 - 1) < 0.002
    free = spherecal.fit(raw, sensor="magnetometer", units="mG")
    assert params(export(free, "ardupilot")[0])["COMPASS_SCALE"] == 1.0


def test_export_without_a_log_states_the_old_firmware_motor_term():
    cal = _mag()
    cal = cal.replace(offset_terms={"current_a": [0.5, -0.2, 0.1]},
                      metadata={"covariates": {"terms": {"current_a": {"mean": 10.0}}}})
    text, _ = export(cal, "ardupilot")
    P = params(text)
    assert np.allclose([P[f"COMPASS_MOT_{a}"] for a in "XYZ"], [-0.5, 0.2, -0.1])
    assert "firmware 3.5 and older add the motor term before MAT" in text


def test_field_strength_is_the_corrected_field_whatever_the_scale_split():
    """'Check mag field' judges |MAT SCALE (raw + OFS)|, the calibration's field; the calibrator's radius is
    that over COMPASS_SCALE. A 700 mG field with the gain in COMPASS_SCALE is accepted; 900 mG is not."""
    sim = simulate(1500, field=1.0, noise=0.003, seed=9, offset=(0.1, -0.05, 0.08))
    raw = sim.raw * 650.0
    ok = spherecal.fit(raw, sensor="magnetometer", units="mG", field=700.0)
    P = params(export(ok, "ardupilot")[0])
    assert abs(P["COMPASS_SCALE"] - 700 / 650) < 0.01
    high = spherecal.fit(raw, sensor="magnetometer", units="mG", field=900.0)
    with pytest.raises(InsufficientDataError, match="corrected field would be 900 mG"):
        export(high, "ardupilot")


@pytest.mark.parametrize("edit, key", [
    (lambda m: m.update(vehicle=["ardupilot"]), "metadata.vehicle"),
    (lambda m: m.update(log="MAG"), "metadata.log"),
    (lambda m: m["vehicle"].update(parameters=[1, 2]), "metadata.vehicle.parameters"),
    (lambda m: m["vehicle"]["parameters"].update(COMPASS_MOT_X="big"), "metadata.vehicle.parameters.COMPASS_MOT_X"),
    (lambda m: m["vehicle"].update(limits={"COMPASS_OFFS_MAX": "abc"}), "metadata.vehicle.limits.COMPASS_OFFS_MAX"),
    (lambda m: m["vehicle"].update(limits={"COMPASS_OFFS_MAX": float("nan")}), "metadata.vehicle.limits"),
    (lambda m: m["vehicle"].update(slot=True), "metadata.vehicle.slot"),
    (lambda m: m["vehicle"].update(motor_after_matrix="false"), "metadata.vehicle.motor_after_matrix"),
    (lambda m: m["vehicle"].update(current_calibration={"matrix": [[1, 0], [0, 1]]}),
     "metadata.vehicle.current_calibration.matrix"),
    (lambda m: m["vehicle"].update(comparison="fine"), "metadata.vehicle.comparison"),
    (lambda m: m.update(orientation="38"), "metadata.orientation"),
    (lambda m: m.update(covariates="current"), "metadata.covariates"),
])
@pytest.mark.parametrize("fmt", ["ardupilot", "px4"])
def test_edited_metadata_is_exit_2_naming_the_entry_and_nothing_written(tmp_path, capsys, edit, key, fmt):
    d = _mag().to_dict()
    d["metadata"] = {"vehicle": {**copy.deepcopy(VEHICLE), "autopilot": fmt,
                                 "current_calibration": {"matrix": np.eye(3).tolist()}}, "log": {"instance": 0}}
    edit(d["metadata"])
    js = tmp_path / "edited.json"
    js.write_text(json.dumps(d))  # (a NaN is written as NaN, which Python's JSON reader takes back)
    out = tmp_path / "out.param"
    assert main(["export", str(js), "--to", fmt, "-o", str(out), "--force"]) == 2
    err = capsys.readouterr().err
    assert not out.exists() and key in err and "Traceback" not in err
