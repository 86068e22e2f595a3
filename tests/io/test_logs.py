"""Flight-log, robot-log, array and serial-capture readers, each on files written by the format's
own definition or by the library's own writer, and read with the real reader."""

import struct

import numpy as np
import pytest

import spherecal
from spherecal import InputError
from spherecal.io import detect_format, read, stream
from spherecal.simulate import simulate
from tests.conftest import BOARD, shared


@pytest.fixture(scope="module")
def cloud():
    return simulate(600, field=0.5, noise=0.003, seed=6, **BOARD).raw  # gauss


# ------------------------------------------------------------------ ArduPilot DataFlash
def _fmt(type_id, name, fmt, cols, length):
    return (b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(),
                                          cols.encode()))


def write_dataflash(path, mag_mG, acc, instances=(0, 1), parm=True):
    """A DataFlash log by the format's definition: FMT records, PARM (identity calibrations), then MAG
    (int16 mG) and IMU records."""
    out = bytearray()
    out += _fmt(0x80, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", 89)
    out += _fmt(0x81, "MAG", "QBhhh", "TimeUS,I,MagX,MagY,MagZ", 3 + 8 + 1 + 6)
    out += _fmt(0x82, "IMU", "QBfff", "TimeUS,I,AccX,AccY,AccZ", 3 + 8 + 1 + 12)
    out += _fmt(0x83, "PARM", "QNf", "TimeUS,Name,Value", 3 + 8 + 16 + 4)
    if parm:
        for name in ("COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z", "COMPASS_OFS2_X", "COMPASS_OFS2_Y",
                     "COMPASS_OFS2_Z", "INS_ACCOFFS_X", "INS_ACCOFFS_Y", "INS_ACCOFFS_Z"):
            out += b"\xa3\x95\x83" + struct.pack("<Q16sf", 0, name.encode(), 0.0)
    for k, (m, a) in enumerate(zip(mag_mG, acc)):
        t = 1000 * k
        for inst in instances:
            mm = np.round(m * (1 + 0.1 * inst)).astype(int)
            out += b"\xa3\x95\x81" + struct.pack("<QBhhh", t, inst, *mm)
        out += b"\xa3\x95\x82" + struct.pack("<QBfff", t, 0, *a)
    path.write_bytes(bytes(out))


def test_dataflash_mag_instances(tmp_path, cloud):
    p = tmp_path / "log.bin"
    write_dataflash(p, cloud * 1000, cloud * 20)
    assert detect_format(p) == "dataflash"
    with pytest.raises(InputError, match="both sensors.*--sensor"):
        read(p)
    rec = read(p, sensor="magnetometer")
    assert rec.units == "mG" and rec.sensor == "magnetometer" and rec.metadata["instance"] == 0
    # an identity calibration: the raw readings are the logged ones, de-truncated to the middle of their count
    m = np.round(cloud * 1000)
    assert np.allclose(rec.xyz, m + 0.5 * np.sign(m))
    second = read(p, sensor="magnetometer", instance=1)
    m2 = np.round(cloud * 1000 * 1.1)
    assert np.allclose(second.xyz, m2 + 0.5 * np.sign(m2))
    assert read(p, sensor="magnetometer", topic="MAG", instance=1).metadata["instance"] == 1
    assert rec.time[1] - rec.time[0] == pytest.approx(1e-3)
    acc = read(p, sensor="accelerometer")
    assert acc.units == "m/s^2" and np.allclose(acc.xyz, (cloud * 20).astype(np.float32))
    cal = spherecal.fit(rec.xyz, units=rec.units)
    assert cal.quality.residual_rms_percent < 1.0


def test_dataflash_without_parm_is_refused(tmp_path, cloud):
    p = tmp_path / "noparm.bin"
    write_dataflash(p, cloud * 1000, cloud * 20, parm=False)
    with pytest.raises(InputError, match="after the autopilot's own correction.*no PARM.*--params"):
        read(p, sensor="magnetometer")


def test_broken_dataflash_is_a_clear_error(tmp_path):
    p = tmp_path / "broken.bin"
    p.write_bytes(b"\xa3\x95\x80" + b"\x00" * 20)
    with pytest.raises(InputError, match="broken.bin"):
        read(p, sensor="magnetometer")


# ------------------------------------------------------------------ ROS bags
def _ros_messages(cloud):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    MF = ts.types["sensor_msgs/msg/MagneticField"]
    H, T, V = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"], ts.types["geometry_msgs/msg/Vector3"]
    msgs = []
    for k, v in enumerate(cloud * 1e-4):  # ROS uses tesla
        msgs.append((k * 10_000_000, MF(H(T(k // 100, (k % 100) * 10_000_000), "mag"), V(*v), np.zeros(9))))
    return ts, msgs


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_ros_bags(tmp_path, cloud, kind):
    pytest.importorskip("rosbags")
    ts, msgs = _ros_messages(cloud)
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        path = tmp_path / "mag.bag"
        with Writer(path) as w:
            conn = w.add_connection("/imu/mag", "sensor_msgs/msg/MagneticField", typestore=ts)
            for t, m in msgs:
                w.write(conn, t, ts.serialize_ros1(m, "sensor_msgs/msg/MagneticField"))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        path = tmp_path / f"bag_{kind}"
        plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
        with Writer(path, version=8, storage_plugin=plugin) as w:
            conn = w.add_connection("/imu/mag", "sensor_msgs/msg/MagneticField", typestore=ts)
            for t, m in msgs:
                w.write(conn, t, ts.serialize_cdr(m, "sensor_msgs/msg/MagneticField"))
    assert detect_format(path) == "rosbag"
    rec = read(path)
    assert rec.units == "T" and rec.sensor == "magnetometer" and rec.metadata["topic"] == "/imu/mag"
    assert np.allclose(rec.xyz, cloud * 1e-4)
    assert rec.sample_rate() == pytest.approx(100.0)
    cal = spherecal.fit(rec.xyz, units=rec.units)
    assert cal.quality.residual_rms_percent < 1.0


# ------------------------------------------------------------------ PX4 ULog
def test_ulog_sample_logs():
    # an old PX4 log with only sensor_combined: calibrated readings, refused with what to log instead
    p = shared("px4_ulog", "sample.ulg")
    assert detect_format(p) == "ulog"
    with pytest.raises(InputError, match="calibrated readings.*sensor_mag"):
        read(p, sensor="magnetometer")
    with pytest.raises(InputError, match="calibrated readings.*sensor_accel"):
        read(p, sensor="accelerometer")
    # PX4 1.11: sensor_mag is raw; the calibration slot is the one with the topic's device id
    small = shared("px4_ulog", "sample_log_small.ulg")
    m0 = read(small, sensor="magnetometer")
    assert m0.metadata["topic"] == "sensor_mag" and m0.metadata["logged"] == "raw"
    assert any("instance 1" in n for n in m0.notes)
    m1 = read(small, sensor="magnetometer", instance=1)
    assert m1.metadata["device_id"] == 592905 and m1.log.vehicle.slot == 1
    assert not np.allclose(m0.xyz, m1.xyz)
    a1 = read(small, sensor="accelerometer", instance=1)  # CAL_ACC1_ID = 3670050 = its device id
    assert a1.metadata["device_id"] == 3670050 and a1.log.vehicle.slot == 1
    with pytest.raises(InputError, match="calibrated readings"):
        read(small, sensor="magnetometer", topic="vehicle_magnetometer")
    with pytest.raises(InputError, match="nothing matches.*sensor_mag magnetometer 0"):
        read(small, sensor="magnetometer", instance=7)


# ------------------------------------------------------------------ arrays
def test_parquet_and_stream(tmp_path, cloud):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    p = tmp_path / "mag.parquet"
    pq.write_table(pa.table({"t": np.arange(len(cloud)) * 0.01, "mag_x": cloud[:, 0], "mag_y": cloud[:, 1],
                             "mag_z": cloud[:, 2]}), p, row_group_size=100)
    assert detect_format(p) == "parquet"
    rec = read(p)
    assert np.array_equal(rec.xyz, cloud) and rec.columns == ["mag_x", "mag_y", "mag_z"]
    gen, _ = stream(p)
    assert np.array_equal(np.concatenate(list(gen())), cloud)


# ------------------------------------------------------------------ serial captures
def test_motioncal_raw_lines_and_chatter(tmp_path, cloud):
    lines = ["Adafruit AHRS - boot", "sensor ok", ""]
    for k, m in enumerate(cloud):
        acc = (0, 0, 8192)
        lines.append("Raw:" + ",".join(str(int(v)) for v in (*acc, 1, -2, 3, *np.round(m * 1000))))  # 0.1 uT units
        if k % 50 == 0:
            lines.append("Cal1:0,0,0")
    lines.append("Raw:12,34")  # a partial line
    p = tmp_path / "serial.log"
    p.write_text("\n".join(lines) + "\n")
    assert detect_format(p) == "serial"
    rec = read(p, sensor="magnetometer")
    assert rec.units == "uT" and np.allclose(rec.xyz, np.round(cloud * 1000) * 0.1)
    assert rec.metadata["lines"]["chatter"] >= 14
    acc = read(p, sensor="accelerometer")
    assert np.allclose(acc.xyz, [0, 0, 1.0])


def test_plain_numbers_among_chatter(tmp_path, cloud):
    lines = []
    for k, m in enumerate(cloud):
        lines.append(",".join(f"{v:.5f}" for v in m))
        if k % 100 == 7:
            lines += ["reading sensor...", "OK"]
    p = tmp_path / "monitor.txt"
    p.write_text("\n".join(lines) + "\n")
    assert detect_format(p) == "serial"
    assert np.allclose(read(p).xyz, cloud, atol=1e-5)


def test_unknown_binary_and_mislabelled_files(tmp_path):
    p = tmp_path / "x.ulg"
    p.write_text("1,2,3\n")
    with pytest.raises(InputError, match="extension says ulog"):
        read(p)
    q = tmp_path / "blob.dat"
    q.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(InputError, match="binary file of unknown format"):
        read(q)


def test_inspect_names_a_ros_topic_calibrated_already(tmp_path, capsys):
    """A ROS /imu/mag topic whose readings have a constant magnitude around zero (a driver's own
    calibration): inspect says so, and a refused fit of them says it beside its reasons."""
    pytest.importorskip("rosbags")
    from rosbags.rosbag1 import Writer
    from spherecal.cli.main import main

    rng = np.random.default_rng(4)
    u = rng.normal(size=(600, 3))
    u = u / np.linalg.norm(u, axis=1, keepdims=True) * 1e4  # 1 T after the 1e-4: normalised, not a field
    ts, msgs = _ros_messages(u)
    path = tmp_path / "norm.bag"
    with Writer(path) as w:
        conn = w.add_connection("/imu/mag", "sensor_msgs/msg/MagneticField", typestore=ts)
        for t, m in msgs:
            w.write(conn, t, ts.serialize_ros1(m, "sensor_msgs/msg/MagneticField"))
    assert main(["inspect", str(path)]) == 0
    assert "look calibrated or normalised already" in capsys.readouterr().out
    assert main(["fit", str(path)]) in (2, 3)
    assert "calibrated or normalised already" in capsys.readouterr().err
