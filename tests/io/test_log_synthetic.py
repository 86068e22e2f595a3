"""Synthetic logs written in each real format, with a known truth: raw reconstruction, parameters
that change during the log, motor and power compensation, instance matching by device id, the
vehicle's calibration beside the new one, and the refusals (no parameters, calibrated topics only,
a compass that never moved)."""

import json

import numpy as np
import pytest

from spherecal.cli.main import main
from spherecal.io import detect_format, logs, read
from spherecal.errors import InputError
from tests.io.logwriters import (ULog, TLog, ap_matrix, ardupilot_log, body_field, body_specific_force,
                                 compass_params, trunc16, vehicle)

pytest.importorskip("pymavlink")
SOFT = np.array([[1.05, 0.02, -0.01], [0.02, 0.97, 0.015], [-0.01, 0.015, 1.01]])
HARD = np.array([120.0, -80.0, 40.0])


def _one(**kw):
    c = dict(hard=HARD, soft=SOFT, params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0),
                                                         odi=(0.01, 0, -0.01), dev_id=97539))
    c.update(kw)
    return c


def _param_file(text):
    out = {}
    for ln in text.splitlines():
        if ln and not ln.startswith("#"):
            k, v = ln.split(",")
            out[k] = float(v)
    return out


# ------------------------------------------------------------------ DataFlash
@pytest.mark.parametrize("style", ["4", "3"])
def test_dataflash_raw_reconstruction_and_new_offsets(tmp_path, style):
    comp = [_one(params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0), odi=(0.01, 0, -0.01),
                                       scale=1.02 if style == "4" else None, dev_id=97539)),
            dict(hard=np.array([-20.0, 50.0, 200.0]), params=compass_params(1, ofs=(0, 0, 0), external=0))]
    path, truth = ardupilot_log(tmp_path / "log.bin", style=style, compasses=comp, seconds=60)
    c = logs.load(path, "dataflash")
    assert c.firmware.startswith("ArduCopter V4.5" if style == "4" else "APM:Copter V3.3")
    for k in (0, 1):
        s = c.select("magnetometer", k)
        assert np.abs(s.xyz - truth["raw"][k]).max() < 1.0  # the truncation of MagX, through the inverse matrix
        assert np.array_equal(np.trunc(s.vehicle.corrected(s.xyz)), truth["logged"][k])
    out = tmp_path / "cal.param"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(out), "--quiet"]) == 0
    new = _param_file(out.read_text())
    assert np.allclose([new[f"COMPASS_OFS_{a}"] for a in "XYZ"], -HARD, atol=2.0)
    assert ("COMPASS_SCALE" in new) == (style == "4")
    # the accelerometer's INS_ACCOFFS/SCAL undone to the sensor's raw readings
    a = c.select("accelerometer", 0)
    assert np.abs(a.xyz - truth["acc_raw"]).max() < 1e-5


def test_parameters_changing_mid_log(tmp_path, capsys):
    path, truth = ardupilot_log(tmp_path / "chg.bin", compasses=[_one()], seconds=60,
                                param_changes=[(30.0, "COMPASS_OFS_X", -115.0), (40.0, "COMPASS_DIA_Y", 1.0)])
    s = logs.load(path, "dataflash").select("magnetometer", 0)
    assert np.abs(s.xyz - truth["raw"][0]).max() < 1.0
    assert any("change during the log" in n for n in s.notes)
    # the vehicle's current calibration is the one in effect at the end
    assert s.vehicle.parameters["COMPASS_OFS_X"] == -115.0 and s.vehicle.parameters["COMPASS_DIA_Y"] == 1.0
    js = tmp_path / "cal.json"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(js), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "change during the log" in err
    cal = json.loads(js.read_text())
    assert cal["metadata"]["vehicle"]["parameters"]["COMPASS_OFS_X"] == -115.0


def test_offsets_learnt_in_flight_follow_the_logged_ofs(tmp_path):
    # the vehicle's offsets change without a PARM record (COMPASS_LEARN): the logged OfsX tell
    path, truth = ardupilot_log(tmp_path / "learn.bin", compasses=[_one()], seconds=40,
                                param_changes=[(20.0, "COMPASS_OFS_Y", 90.0)])
    data = bytearray(path.read_bytes())
    needle = b"COMPASS_OFS_Y"
    # drop the change record (keep the first, the start-of-log value)
    first = data.find(needle)
    second = data.find(needle, first + 1)
    rec = second - 3 - 8  # header + TimeUS
    length = 3 + 8 + 16 + 4 + 4
    del data[rec:rec + length]
    path.write_bytes(bytes(data))
    s = logs.load(path, "dataflash").select("magnetometer", 0)
    assert any("logged offsets were used" in n for n in s.notes)
    assert np.abs(s.xyz - truth["raw"][0]).max() < 1.5  # the logged offsets are whole counts: +-0.5


@pytest.mark.parametrize("style", ["4", "3"])
def test_motor_compensation_undone_and_kept(tmp_path, style):
    """ArduPilot ``AP_Compass_Backend::correct_field`` (libraries/AP_Compass/AP_Compass_Backend.cpp):
    ``mag += offsets; mag *= scale; mag = MAT * mag; mag += COMPASS_MOT * current`` from 3.6 on; 3.5 and
    older add the motor offset with the offsets, before ``MAT``. Logs of both generations (the writer's
    style 4 and 3), the raw readings recovered, and the exported parameters applied with that same formula."""
    k = np.array([2.0, -1.5, 3.0])  # the compass really sees k mG per A
    D = ap_matrix((1.02, 0.98, 1.0), (0.01, 0, -0.01))
    mot = -D @ k if style == "4" else -k  # the vehicle's COMPASS_MOT cancels it (after or before the matrix)
    comp = [_one(mot_true=k, params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0),
                                                   odi=(0.01, 0, -0.01), mot=mot, dev_id=97539))]

    def current(t):
        return 15 + 12 * np.sin(2 * np.pi * t / 17.0)

    path, truth = ardupilot_log(tmp_path / "mot.bin", style=style, compasses=comp, seconds=60, current=current,
                                motct=2)
    s = logs.load(path, "dataflash").select("magnetometer", 0)
    assert np.abs(s.xyz - truth["raw"][0]).max() < 1.0
    assert s.compensation is not None and s.vehicle.checks["logged_motor_offsets_max_diff"] <= 1.0
    out = tmp_path / "cal.param"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(out), "--quiet"]) == 0
    text = out.read_text()
    new = _param_file(text)
    assert np.allclose([new[f"COMPASS_OFS_{a}"] for a in "XYZ"], -HARD, atol=2.5)
    if style == "3":  # 3.5 and older add COMPASS_MOT before the matrix: it stays right whatever the matrix
        assert not any(n.startswith("COMPASS_MOT") for n in new) and "left as they are" in text
        assert "COMPASS_SCALE" not in new and "firmware 3.5 and older" in text
    else:  # 3.6+ add it after the matrix (AP_Compass_Backend::correct_field): rewritten for the new one
        M_new = ap_matrix([new[f"COMPASS_DIA_{a}"] for a in "XYZ"], [new[f"COMPASS_ODI_{a}"] for a in "XYZ"])
        mot_new = np.array([new[f"COMPASS_MOT_{a}"] for a in "XYZ"])
        assert np.allclose(mot_new, M_new @ np.linalg.solve(D, mot), atol=1e-5)
        # ArduPilot's own formula on the raw readings: mag += ofs; mag *= scale; mag = MAT mag; mag += MOT x
        x = current(s.time)
        f = (s.xyz + [new[f"COMPASS_OFS_{a}"] for a in "XYZ"]) * new.get("COMPASS_SCALE", 1.0) @ M_new.T + np.outer(x, mot_new)
        r = np.linalg.norm(f, axis=1)
        assert np.std(r) / np.mean(r) < 0.004  # the noise (0.7 mG of ~500); the old MOT would leave the current's trace
        stale = (s.xyz + [new[f"COMPASS_OFS_{a}"] for a in "XYZ"]) @ M_new.T + np.outer(x, mot)
        rs = np.linalg.norm(stale, axis=1)
        assert np.abs(r - rs).max() > 0.3
    # the raw readings still carry the interference: a fit that ignored the compensation would be off
    import spherecal

    naive = spherecal.fit(s.xyz, sensor="magnetometer", units="mG", checks=False)
    assert np.abs(-naive.offset + HARD).max() > 2 * np.abs(
        np.array([new[f"COMPASS_OFS_{a}"] for a in "XYZ"]) + HARD).max()


@pytest.mark.parametrize("style", ["4", "3"])
def test_throttle_motor_compensation_in_each_firmware_unit(tmp_path, style):
    """COMPASS_MOTCT = 1: ``Compass::set_throttle`` takes the throttle in 0..1. Copter 3.3 logged it as
    ``CTUN.ThrOut``, ``int16_t throttle_out = g.rc_3.servo_out`` in 0..1000 (``ArduCopter/Log.pde``,
    ``log_Control_Tuning``, FMT "Ihhhffecchh"); 4.x as the float ``CTUN.ThO`` in 0..1. The vehicle's
    correction is ``AP_Compass_Backend::correct_field``: the motor term after DIA/ODI from 3.6 on, before
    it in 3.5 and older (eqs. 1 and 2 of :mod:`spherecal.io.logs.ardupilot`)."""
    k = np.array([40.0, -25.0, 60.0])  # mG the compass sees at full throttle
    D = ap_matrix((1.02, 0.98, 1.0), (0.01, 0, -0.01))
    mot = -D @ k if style == "4" else -k
    comp = [_one(mot_true=k, params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0),
                                                   odi=(0.01, 0, -0.01), mot=mot, dev_id=97539))]

    def throttle(t):
        return 0.45 + 0.3 * np.sin(2 * np.pi * t / 11.0)

    path, truth = ardupilot_log(tmp_path / "thr.bin", style=style, compasses=comp, seconds=60, throttle=throttle,
                                motct=1)
    contents = logs.load(path, "dataflash")
    assert 0.14 < contents.throttle[1].min() and contents.throttle[1].max() < 0.76  # 0..1 in both generations
    s = contents.select("magnetometer", 0)
    assert np.abs(s.xyz - truth["raw"][0]).max() < 1.0
    thr = np.interp(s.time, contents.throttle[0], contents.throttle[1])
    assert np.allclose(s.compensation, -np.outer(thr, k), atol=0.6)  # the vehicle cancels what the compass sees
    src = next(x for x in contents.sources if x.sensor == "throttle")
    assert ("0..1000" in src.logged) == (style == "3")


def test_heater_offset_of_an_internal_compass_is_said_kept(tmp_path):
    """HAL_HEATER_MAG_OFFSET (AP_Compass_Backend::rotate_field) is added to internal compasses before the
    calibration, in proportion to HEAT.Out; its size is in the board's hwdef, not in the log: kept, and said."""
    comp = [_one(params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0), odi=(0.01, 0, -0.01),
                                       external=0, dev_id=97539))]
    path, _ = ardupilot_log(tmp_path / "heat.bin", compasses=comp, seconds=20, heater=True)
    s = logs.load(path, "dataflash").select("magnetometer", 0)
    assert any("HAL_HEATER_MAG_OFFSET" in n and "kept, not undone" in n for n in s.notes)
    path, _ = ardupilot_log(tmp_path / "noheat.bin", compasses=comp, seconds=20)
    assert not any("HEATER" in n for n in logs.load(path, "dataflash").select("magnetometer", 0).notes)


def test_instance_matched_by_device_id(tmp_path, capsys):
    # firmware 4.x logs compasses in priority order: MAG I=0 is the compass whose COMPASS_DEV_ID2 equals
    # COMPASS_PRIO1_ID, so its parameters are COMPASS_OFS2
    first = dict(hard=np.array([30.0, 10.0, -60.0]), prio_slot=1,
                 params=compass_params(1, ofs=(-25, -12, 55), dev_id=526345))
    second = dict(hard=np.array([-5.0, 40.0, 10.0]), prio_slot=0,
                  params=compass_params(0, ofs=(3, -38, -9), external=0, dev_id=97539))
    path, truth = ardupilot_log(tmp_path / "prio.bin", compasses=[first, second], seconds=60,
                                params={"COMPASS_PRIO1_ID": 526345.0, "COMPASS_PRIO2_ID": 97539.0})
    s = logs.load(path, "dataflash").select("magnetometer", 0)
    assert s.vehicle.slot == 1 and s.device_id == 526345 and "COMPASS_PRIO1_ID" in s.how
    out = tmp_path / "cal.param"
    js = tmp_path / "cal.json"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--instance", "0", "--no-orientation", "-o", str(out),
                 "-o", str(js), "--quiet"]) == 0
    new = _param_file(out.read_text())
    assert {n for n in new if n.startswith("COMPASS_OFS")} == {"COMPASS_OFS2_X", "COMPASS_OFS2_Y", "COMPASS_OFS2_Z"}
    assert np.allclose([new[f"COMPASS_OFS2_{a}"] for a in "XYZ"], [-30, -10, 60], atol=2.5)
    capsys.readouterr()
    assert main(["export", str(js), "--to", "ardupilot", "--instance", "0"]) == 0
    assert "COMPASS_OFS2_X" in capsys.readouterr().out


def test_vehicle_calibration_fine_or_improved(tmp_path):
    # a vehicle calibrated exactly: "your current calibration is fine"
    exact = compass_params(0, ofs=-HARD, dia=np.diag(SOFT), odi=(SOFT[0, 1], SOFT[0, 2], SOFT[1, 2]), dev_id=97539)
    path, _ = ardupilot_log(tmp_path / "fine.bin", compasses=[_one(params=exact)], seconds=60)
    js = tmp_path / "fine.json"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(js), "--quiet"]) == 0
    c = json.loads(js.read_text())["metadata"]["vehicle"]["comparison"]
    assert c["verdict"] == "fine" and c["summary"].startswith("your current calibration is fine")
    assert c["heading_rms_deg"] < 0.5
    # offsets 60 mG off: an improvement, and headings move
    off = compass_params(0, ofs=-HARD + np.array([60.0, -40.0, 30.0]), dev_id=97539)
    path, _ = ardupilot_log(tmp_path / "bad.bin", compasses=[_one(params=off)], seconds=60)
    js = tmp_path / "bad.json"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(js), "--quiet"]) == 0
    c = json.loads(js.read_text())["metadata"]["vehicle"]["comparison"]
    assert c["verdict"] == "improvement" and c["vehicle_variation_percent"] > 5 * c["new_variation_cv_percent"]
    assert c["heading_rms_deg"] > 2


def test_bad_inputs_have_clear_messages_and_exits(tmp_path, capsys):
    path, _ = ardupilot_log(tmp_path / "noparm.bin", compasses=[_one()], seconds=20, parm=False)
    assert main(["fit", str(path), "--sensor", "magnetometer"]) == 2
    err = capsys.readouterr().err
    assert "no PARM messages" in err and "--params" in err
    # with the vehicle's parameter file the log reads
    pf = tmp_path / "vehicle.param"
    pf.write_text("\n".join(f"{k},{v}" for k, v in _one()["params"].items()) + "\n")
    s = read(path, sensor="magnetometer", params=str(pf)).log
    assert s.vehicle is not None and s.vehicle.parameters["COMPASS_OFS_X"] == -100.0
    # a compass that never moved
    path, _ = ardupilot_log(tmp_path / "still.bin", compasses=[_one()], seconds=20, still=True, write_imu=False)
    assert main(["fit", str(path), "--sensor", "magnetometer"]) == 3
    assert "never moved" in capsys.readouterr().err
    # an accelerometer whose temperature correction the firmware applied is refused for the fit
    path, _ = ardupilot_log(tmp_path / "tcal.bin", compasses=[_one()], seconds=10, params={"INS_TCAL1_ENABLE": 1.0})
    assert main(["fit", str(path), "--sensor", "accelerometer"]) == 2
    assert "INS_TCAL1_ENABLE" in capsys.readouterr().err


# ------------------------------------------------------------------ MAVLink telemetry
def _tlog(path, with_params=True, autopilot=3, seconds=60):
    t, w, R = vehicle(seconds, 20.0, seed=3)
    hb = body_field(R) * 1000
    raw = hb @ np.linalg.inv(SOFT).T + HARD
    D = ap_matrix((1.02, 0.98, 1.0), (0.01, 0, -0.01))
    ofs = np.array([-100.0, 70.0, -30.0])
    f = (raw + ofs) @ D.T  # firmware 4.x without motor compensation
    acc = body_specific_force(R)
    tl = TLog()
    mav = tl.mav
    tl.write(0, mav.MAVLink_heartbeat_message(2, autopilot, 0, 0, 4, 3))
    if with_params:
        P = {"COMPASS_OFS_X": -100.0, "COMPASS_OFS_Y": 70.0, "COMPASS_OFS_Z": -30.0, "COMPASS_DIA_X": 1.02,
             "COMPASS_DIA_Y": 0.98, "COMPASS_DIA_Z": 1.0, "COMPASS_ODI_X": 0.01, "COMPASS_ODI_Y": 0.0,
             "COMPASS_ODI_Z": -0.01, "COMPASS_MOTCT": 0.0, "COMPASS_SCALE": 1.0, "AHRS_ORIENTATION": 0.0,
             "INS_ACCOFFS_X": 0.0, "INS_ACCOFFS_Y": 0.0, "INS_ACCOFFS_Z": 0.0, "INS_ACCSCAL_X": 1.0,
             "INS_ACCSCAL_Y": 1.0, "INS_ACCSCAL_Z": 1.0}
        for i, (k, v) in enumerate(P.items()):
            tl.write(0.01, mav.MAVLink_param_value_message(k.encode(), v, 9, len(P), i))
    for i, tt in enumerate(t):
        a = np.trunc(acc[i] * 1000 / 9.80665).astype(int)
        g = np.trunc(w[i] * 1000).astype(int)
        m = trunc16(f[i])
        tl.write(0.1 + tt, mav.MAVLink_raw_imu_message(int(tt * 1e6), *a, *g, *m))
        if i % 10 == 0:
            tl.write(0.1 + tt, mav.MAVLink_sensor_offsets_message(-100, 70, -30, 0.0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                                   0.0))
    return tl.save(path), raw


def test_tlog_raw_reconstruction(tmp_path, capsys):
    path, raw = _tlog(tmp_path / "flight.tlog")
    assert detect_format(path) == "tlog"
    s = logs.load(path, "tlog").select("magnetometer", 0)
    assert s.source == "RAW_IMU" and s.logged == "corrected"
    assert np.abs(s.xyz - raw).max() < 1.0
    out = tmp_path / "cal.param"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(out), "--quiet"]) == 0
    new = _param_file(out.read_text())
    assert np.allclose([new[f"COMPASS_OFS_{a}"] for a in "XYZ"], -HARD, atol=3.0)
    # no PARAM_VALUE: the corrected field cannot be undone
    bare, _ = _tlog(tmp_path / "bare.tlog", with_params=False, seconds=10)
    assert main(["fit", str(bare), "--sensor", "magnetometer"]) == 2
    assert "no PARAM_VALUE" in capsys.readouterr().err
    # a PX4 vehicle's telemetry holds calibrated readings only
    px4, _ = _tlog(tmp_path / "px4.tlog", with_params=False, autopilot=12, seconds=10)
    assert main(["fit", str(px4), "--sensor", "magnetometer"]) == 2
    assert "record a ULog" in capsys.readouterr().err


# ------------------------------------------------------------------ PX4 ULog
MAG_FIELDS = [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("uint32_t", "device_id"), ("float", "x"),
              ("float", "y"), ("float", "z"), ("float", "temperature"), ("uint32_t", "error_count"),
              ("bool", "is_external")]


def _ulog(path, *, swap_ids=True, change_at=None, comp=None, driver_calibrated=False, only_calibrated=False,
          seconds=60, thermal=None):
    t, w, R = vehicle(seconds, 20.0, seed=5)
    hb = body_field(R)  # gauss
    truth = {}
    u = ULog()
    u.info("sys_name", "PX4")
    u.info("ver_sw_release", (1 << 24) | (14 << 16) | (0 << 8) | 0xFF)
    ids = (592905, 589858)
    slots = (1, 0) if swap_ids else (0, 1)  # sensor_mag multi 0 has the id of CAL_MAG1 when swapped
    hard = [np.array([0.12, -0.05, 0.2]), np.array([-0.3, 0.1, 0.05])]
    vehicle_ofs = [np.array([0.1, -0.04, 0.18]), np.array([-0.28, 0.09, 0.04])]
    for mid in (0, 1):
        n = slots[mid]
        u.param(f"CAL_MAG{n}_ID", ids[mid])
        u.param(f"CAL_MAG{n}_PRIO", 50)
        u.param(f"CAL_MAG{n}_ROT", 0 if mid == 0 else -1)
        for a, v in zip("XYZ", vehicle_ofs[mid]):
            u.param(f"CAL_MAG{n}_{a}OFF", float(v))
            u.param(f"CAL_MAG{n}_{a}SCALE", 1.0)
            u.param(f"CAL_MAG{n}_{a}ODIAG", 0.0)
            u.param(f"CAL_MAG{n}_{a}COMP", float(comp[mid][("XYZ").index(a)]) if comp is not None else 0.0)
    u.param("CAL_MAG_COMP_TYP", 2 if comp is not None else 0)
    temperature = np.full(len(t), 30.0)
    if thermal is not None:  # TC_M0 for sensor_mag 0: X1 (gauss per K) and X2 per axis, TREF 25, TMIN 0, TMAX 50
        u.param("TC_M_ENABLE", 1)
        u.param("TC_M0_ID", ids[0])
        for order, coef in ((1, thermal[0]), (2, thermal[1])):
            for i in range(3):
                u.param(f"TC_M0_X{order}_{i}", float(coef[i]))
        u.param("TC_M0_TREF", 25.0)
        u.param("TC_M0_TMIN", 0.0)
        u.param("TC_M0_TMAX", 50.0)
        temperature = 20.0 + 40.0 * t / t[-1]  # the board warms from 20 to 60 C (clipped at TMAX 50)
    u.param("SENS_BOARD_ROT", 0)
    fields = list(MAG_FIELDS)
    if driver_calibrated:
        fields = fields[:-1] + [("int16_t", "x_raw"), ("int16_t", "y_raw"), ("int16_t", "z_raw")]
    u.topic("sensor_mag", fields)
    u.topic("battery_status", [("uint64_t", "timestamp"), ("float", "current_a")])
    u.topic("vehicle_magnetometer", [("uint64_t", "timestamp"), ("float[3]", "magnetometer_ga")])
    if not only_calibrated:
        u.subscribe("sensor_mag", 0)
        u.subscribe("sensor_mag", 1)
    u.subscribe("battery_status", 0)
    u.subscribe("vehicle_magnetometer", 0)
    current = 10 + 8 * np.sin(2 * np.pi * t / 13)
    raws = []
    for mid in (0, 1):
        raw = hb @ np.linalg.inv(SOFT).T + hard[mid]
        if comp is not None:
            # interference the vehicle's COMP cancels: PX4 Magnetometer::Correct adds power * COMP to the raw
            # reading with power = battery_status.current_a * 0.001 (kA) for CAL_MAG_COMP_TYP 2
            # (src/modules/sensors/vehicle_magnetometer/VehicleMagnetometer.cpp, Run)
            raw = raw - np.outer(current * 0.001, comp[mid])
        if thermal is not None and mid == 0:
            # the sensor drifts by what the vehicle's thermal compensation takes off again (Magnetometer::Correct
            # subtracts TemperatureCompensation::calc_thermal_offsets_3D's offset with CAL_MAGn_xOFF)
            dT = np.clip(temperature, 0.0, 50.0) - 25.0
            raw = raw + np.outer(dT, thermal[0]) + np.outer(dT ** 2, thermal[1])
        raws.append(raw)
    truth["raw"] = raws
    for i, tt in enumerate(t):
        us = int(2e6 + tt * 1e6)
        if change_at is not None and abs(tt - change_at) < 1e-9:
            u.change_param(f"CAL_MAG{slots[0]}_XOFF", 0.0)
        u.write("battery_status", 0, {"timestamp": us, "current_a": float(current[i])})
        for mid in (0, 1):
            if only_calibrated:
                continue
            r = raws[mid][i]
            vals = {"timestamp": us, "timestamp_sample": us, "device_id": ids[mid], "temperature": float(temperature[i]),
                    "error_count": 0, "is_external": mid == 0}
            if driver_calibrated:
                x = r - vehicle_ofs[mid]  # the driver applied OFF (scale 1)
                vals.update(x=x[0], y=x[1], z=x[2], x_raw=0, y_raw=0, z_raw=0)
            else:
                vals.update(x=r[0], y=r[1], z=r[2])
            u.write("sensor_mag", mid, vals)
        u.write("vehicle_magnetometer", 0, {"timestamp": us, "magnetometer_ga": list(hb[i])})
    truth["hard"] = hard
    return u.save(path), truth


def test_ulog_thermal_offset_undone_and_kept(tmp_path):
    """PX4 1.14+: ``calibration::Magnetometer::Correct`` is ``R S ((raw + power COMP) - thermal - OFF)``
    with the thermal offset of ``TemperatureCompensation::calc_thermal_offsets_3D``
    (src/modules/temperature_compensation/TemperatureCompensation.cpp): ``X0 + X1 dT + X2 dT^2 + X3 dT^3``,
    ``dT = clip(T, TMIN, TMAX) - TREF`` with TC_M0_* of the sensor's device id (TC_M0_ID)."""
    X1, X2 = np.array([0.002, -0.0015, 0.001]), np.array([2e-5, 0.0, -3e-5])
    path, truth = _ulog(tmp_path / "tc.ulg", thermal=(X1, X2), swap_ids=False)
    s = logs.load(path, "ulog").select("magnetometer", 0)
    assert np.allclose(s.xyz, truth["raw"][0], atol=1e-6)  # sensor_mag as logged: it drifts with temperature
    assert any("thermal offset" in n and "kept" in n for n in s.notes)
    clean = truth["raw"][0] - (np.outer(np.clip(20.0 + 40.0 * (s.time - 2.0) / (s.time[-1] - 2.0), 0, 50) - 25, X1)
                               + np.outer((np.clip(20.0 + 40.0 * (s.time - 2.0) / (s.time[-1] - 2.0), 0, 50) - 25) ** 2,
                                          X2))
    assert np.abs(s.for_fit() - clean).max() < 1e-5  # what the vehicle's correction starts from
    import spherecal

    cal = spherecal.fit(s.for_fit(), sensor="magnetometer", units="gauss")
    naive = spherecal.fit(s.xyz, sensor="magnetometer", units="gauss", checks=False)
    assert np.abs(cal.offset - truth["hard"][0]).max() < 2e-3
    assert np.abs(naive.offset - truth["hard"][0]).max() > 5 * np.abs(cal.offset - truth["hard"][0]).max()


def test_ulog_instance_matching_by_device_id_and_changed_parameters(tmp_path, capsys):
    path, truth = _ulog(tmp_path / "px4.ulg", change_at=30.0)
    assert detect_format(path) == "ulog"
    c = logs.load(path, "ulog")
    assert c.firmware == "PX4 v1.14.0"
    s0 = c.select("magnetometer", 0)
    assert s0.logged == "raw" and s0.device_id == 592905 and s0.vehicle.slot == 1
    assert np.allclose(s0.xyz, truth["raw"][0], atol=1e-6)
    # CAL_MAG1_XOFF changed to 0 at 30 s: the vehicle's correction follows it
    early, late = s0.vehicle.offset[0], s0.vehicle.offset[-1]
    assert early[0] == pytest.approx(0.1) and late[0] == 0.0
    assert any("change during the log" in n for n in s0.notes)
    out = tmp_path / "cal.params"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--instance", "0", "--no-orientation", "-o", str(out),
                 "--quiet"]) == 0
    text = out.read_text()
    rows = {ln.split("\t")[2]: float(ln.split("\t")[3]) for ln in text.splitlines() if ln and not ln.startswith("#")}
    assert rows["CAL_MAG1_ID"] == 592905 and "CAL_MAG0_XOFF" not in rows
    assert np.allclose([rows[f"CAL_MAG1_{a}OFF"] for a in "XYZ"], truth["hard"][0], atol=2e-3)
    assert "# CAL_MAG1_XOFF: vehicle 0 ->" in text  # the vehicle's current value is the changed one


def test_ulog_power_compensation_undone_and_kept(tmp_path):
    """PX4 ``calibration::Magnetometer::Correct`` (src/lib/sensor_calibration/Magnetometer.hpp):
    ``S ((raw + power * COMP) - OFF)`` with ``power = battery_status.current_a * 0.001`` for
    CAL_MAG_COMP_TYP 2 (src/modules/sensors/vehicle_magnetometer/VehicleMagnetometer.cpp, ``Run``):
    CAL_MAGn_xCOMP is in gauss per kA. A vehicle that compensates 2.4 G/kA at 2-18 A (up to 43 mG)."""
    comp = [np.array([2.4, -1.2, 1.8]), np.zeros(3)]
    path, truth = _ulog(tmp_path / "comp.ulg", comp=comp, swap_ids=False)
    s = logs.load(path, "ulog").select("magnetometer", 0)
    current = 10 + 8 * np.sin(2 * np.pi * (s.time - 2.0) / 13)  # the log's battery current, A (the log starts at 2 s)
    assert np.allclose(s.compensation, np.outer(current * 0.001, comp[0]), atol=1e-4)
    import spherecal

    cal = spherecal.fit(s.for_fit(), sensor="magnetometer", units="gauss")
    assert np.allclose(cal.offset, truth["hard"][0], atol=2e-3)


def test_ulog_driver_calibrated_is_undone(tmp_path):
    path, truth = _ulog(tmp_path / "old.ulg", driver_calibrated=True, swap_ids=False)
    s = logs.load(path, "ulog").select("magnetometer", 0)
    assert s.logged == "corrected" and "calibrated by the driver" in s.how
    assert np.allclose(s.xyz, truth["raw"][0], atol=1e-5)


def test_ulog_with_only_calibrated_topics_is_refused(tmp_path, capsys):
    path, _ = _ulog(tmp_path / "cal.ulg", only_calibrated=True, seconds=10)
    with pytest.raises(InputError, match="vehicle_magnetometer.*calibrated readings.*SDLOG_PROFILE"):
        read(path, sensor="magnetometer")
    assert main(["fit", str(path), "--sensor", "magnetometer"]) == 2
    assert main(["inspect", str(path)]) == 0
    assert "NOT USABLE" in capsys.readouterr().out


# ---------------------------------------------------------------- exports as the autopilot takes them
def _ap_apply(P, raw, n="", x=None, after=True):
    """ArduPilot AP_Compass_Backend::correct_field on raw readings with the parameters P of a .param file:
    3.6+: mag += OFS; mag *= SCALE; mag = MAT mag; mag += MOT x. 3.5 and older: MAT (raw + OFS + MOT x)."""
    MAT = ap_matrix([P[f"COMPASS_DIA{n}_{a}"] for a in "XYZ"], [P[f"COMPASS_ODI{n}_{a}"] for a in "XYZ"])
    ofs = np.array([P[f"COMPASS_OFS{n}_{a}"] for a in "XYZ"])
    mot = np.array([P.get(f"COMPASS_MOT{n}_{a}", 0.0) for a in "XYZ"])
    xm = np.zeros((len(raw), 3)) if x is None else np.outer(x, mot)
    if after:
        return (raw + ofs) * P.get(f"COMPASS_SCALE{n}", 1.0) @ MAT.T + xm
    return (raw + ofs + xm) @ MAT.T


def test_the_vehicles_compass_offs_max_from_the_log(tmp_path, capsys):
    """AP_Arming::compass_checks refuses offsets longer than COMPASS_OFFS_MAX: the log's own value decides."""
    hard = np.array([700.0, 500.0, 300.0])  # 911 mG: above 600, below the 4.x default 1800
    for offs_max, code in ((1800.0, 0), (800.0, 3)):
        comp = [_one(hard=hard, params=compass_params(0, ofs=(0, 0, 0), dev_id=97539))]
        path, _ = ardupilot_log(tmp_path / f"o{int(offs_max)}.bin", compasses=comp, seconds=60,
                                params={"COMPASS_OFFS_MAX": offs_max})
        out = tmp_path / f"o{int(offs_max)}.param"
        assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(out), "--quiet"]) == code
        err = capsys.readouterr().err
        assert out.exists() == (code == 0)
        if code:
            assert "above 800 (the vehicle's COMPASS_OFFS_MAX)" in err and "Compass offsets too high" in err


@pytest.mark.parametrize("style", ["4", "3"])
def test_covariate_term_on_top_of_the_vehicles_motor_compensation(tmp_path, style):
    """The vehicle cancels half of the interference (COMPASS_MOT); the fit with --covariates current sees the
    readings with that half applied and finds the other half: the export writes both, in the firmware's form."""
    k = np.array([2.0, -1.5, 3.0])  # mG per A the compass sees
    D = ap_matrix((1.02, 0.98, 1.0), (0.01, 0, -0.01))
    half = (-D @ k if style == "4" else -k) / 2
    comp = [_one(mot_true=k, params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0), odi=(0.01, 0, -0.01),
                                                   mot=half, dev_id=97539))]

    def current(t):
        return 15 + 12 * np.sin(2 * np.pi * t / 17.0)

    path, truth = ardupilot_log(tmp_path / "half.bin", style=style, compasses=comp, seconds=90, current=current, motct=2)
    out = tmp_path / "half.param"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "--covariates", "current", "--force",
                 "-o", str(out), "--quiet"]) == 0
    P = _param_file(out.read_text())
    s = logs.load(path, "dataflash").select("magnetometer", 0)
    f = _ap_apply(P, s.xyz, x=current(s.time), after=style == "4")
    r = np.linalg.norm(f, axis=1)
    assert np.std(r) / np.mean(r) < 0.004  # the whole interference cancelled (half of it alone leaves ~3 %)
    MAT = ap_matrix([P[f"COMPASS_DIA_{a}"] for a in "XYZ"], [P[f"COMPASS_ODI_{a}"] for a in "XYZ"])
    full = -MAT * P.get("COMPASS_SCALE", 1.0) @ k if style == "4" else -k
    assert np.allclose([P[f"COMPASS_MOT_{a}"] for a in "XYZ"], full, atol=0.15)


def test_a_covariate_fit_is_compared_with_its_covariate(tmp_path, capsys):
    """The vehicle comparison applies the new calibration with its current term: a log whose interference
    follows the current (uncompensated) is an improvement with --covariates current, not 'neither'."""
    k = np.array([4.0, -3.0, 5.0])
    comp = [_one(mot_true=k, params=compass_params(0, ofs=(-100, 70, -30), dia=(1.02, 0.98, 1.0), odi=(0.01, 0, -0.01),
                                                   dev_id=97539))]
    path, _ = ardupilot_log(tmp_path / "cur.bin", compasses=comp, seconds=90,
                            current=lambda t: 15 + 12 * np.sin(2 * np.pi * t / 17.0), motct=0)
    js = tmp_path / "cur.json"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "--covariates", "current",
                 "-o", str(js), "--quiet"]) == 0
    c = json.loads(js.read_text())["metadata"]["vehicle"]["comparison"]
    assert c["new_variation_percent"] < 0.3 and c["verdict"] in ("improvement", "this-flight-only")


def test_ulog_covariate_on_top_of_the_vehicles_power_compensation(tmp_path):
    """PX4 Magnetometer::Correct: S ((raw + power COMP) - OFF), power in kA: the exported xCOMP is the
    vehicle's plus the fitted term (x 1000 per kA)."""
    full = np.array([2.4, -1.2, 1.8])  # G/kA the vehicle should compensate
    path, truth = _ulog(tmp_path / "half.ulg", comp=[full, np.zeros(3)], swap_ids=False, seconds=90)
    # the log's vehicle compensates only half: rewrite its parameters to half (the readings keep the full interference)
    data = bytearray(path.read_bytes())
    import struct
    for i, a in enumerate("XYZ"):
        name = f"CAL_MAG0_{a}COMP".encode()
        at = data.find(name)
        j = at + len(name)
        data[j:j + 4] = struct.pack("<f", float(full[i] / 2))
    path.write_bytes(bytes(data))
    out = tmp_path / "half.params"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--instance", "0", "--no-orientation", "--covariates",
                 "current", "--force", "-o", str(out), "--quiet"]) == 0
    rows = {ln.split("\t")[2]: float(ln.split("\t")[3]) for ln in out.read_text().splitlines()
            if ln and not ln.startswith("#")}
    assert np.allclose([rows[f"CAL_MAG0_{a}COMP"] for a in "XYZ"], full, atol=0.15)
