"""The command line on logs: inspect for every format, apply and heading on raw log readings,
--all-instances outputs, --params, and the refusals with their exits."""

import json

import numpy as np
import pytest

from spherecal.cli.main import main
from tests.io.logwriters import ardupilot_log, compass_params
from tests.io.test_log_synthetic import HARD, SOFT, _tlog, _ulog

pytest.importorskip("pymavlink")


def _two(tmp_path, **kw):
    comp = [dict(hard=HARD, soft=SOFT, params=compass_params(0, ofs=-HARD, dev_id=97539)),
            dict(hard=np.array([-20.0, 50.0, 200.0]), params=compass_params(1, ofs=(20, -50, -200), external=0))]
    return ardupilot_log(tmp_path / "two.bin", compasses=comp, seconds=60, **kw)


@pytest.mark.parametrize("kind", ["dataflash", "tlog", "ulog"])
def test_inspect_every_format(tmp_path, capsys, kind):
    if kind == "dataflash":
        path, _ = _two(tmp_path)
    elif kind == "tlog":
        path, _ = _tlog(tmp_path / "f.tlog", seconds=20)
    else:
        path, _ = _ulog(tmp_path / "f.ulg", seconds=20)
    assert main(["inspect", str(path), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["format"] == kind
    mags = [s for s in js["sources"] if s["sensor"] == "magnetometer" and s["usable"]]
    assert mags and all(s["rate_hz"] > 0 and s["duration_s"] > 0 and s["units"] for s in mags)
    assert mags[0]["instance"] == 0
    expect = {"dataflash": "corrected", "tlog": "corrected", "ulog": "raw"}[kind]
    assert mags[0]["logged"] == expect
    assert js["calibration_parameters"]
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "instances count from 0" in out and "next: spherecal fit" in out


def test_apply_and_heading_read_the_raw_readings_of_a_log(tmp_path):
    path, truth = _two(tmp_path)
    js = tmp_path / "cal.json"
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "-o", str(js), "--quiet"]) == 0
    out = tmp_path / "applied.csv"
    assert main(["apply", str(js), str(path), "--sensor", "magnetometer", "-o", str(out)]) == 0
    a = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.sqrt(np.mean((a[:, 4] / np.median(a[:, 3])) ** 2)) < 0.01  # |calibrated| - field, relative
    h = tmp_path / "heading.csv"
    assert main(["heading", str(js), str(path), "-o", str(h)]) == 0
    assert len(np.loadtxt(h, delimiter=",", skiprows=1)) == len(truth["time"])


def test_all_instances_outputs(tmp_path, capsys):
    path, _ = _two(tmp_path)
    assert main(["fit", str(path), "--all-instances", "--no-orientation", "-o", str(tmp_path / "cal.json")]) == 2
    assert "{instance}" in capsys.readouterr().err
    assert main(["fit", str(path), "--all-instances", "--no-orientation", "-o", str(tmp_path / "cal-{instance}.json"),
                 "-o", str(tmp_path / "all.param"), "--force"]) == 0
    out = capsys.readouterr().out
    assert "==== how the compasses agree" in out and "prefer compass" in out
    assert (tmp_path / "cal-0.json").exists() and (tmp_path / "cal-1.json").exists()
    text = (tmp_path / "all.param").read_text()
    assert "COMPASS_OFS_X," in text and "COMPASS_OFS2_X," in text
    c1 = json.loads((tmp_path / "cal-1.json").read_text())
    assert c1["metadata"]["log"]["instance"] == 1
    assert main(["fit", str(path), "--all-instances", "--sensor", "accelerometer"]) == 2


def test_params_file_for_a_log_without_them(tmp_path, capsys):
    path, _ = ardupilot_log(tmp_path / "np.bin", compasses=[dict(hard=HARD, params=compass_params(0, ofs=(0, 0, 0)))],
                            seconds=40, parm=False)
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation"]) == 2
    pf = tmp_path / "vehicle.param"
    pf.write_text("# saved by the ground station\nCOMPASS_OFS_X,0\nCOMPASS_OFS_Y,0\nCOMPASS_OFS_Z,0\n")
    capsys.readouterr()
    assert main(["fit", str(path), "--sensor", "magnetometer", "--no-orientation", "--params", str(pf),
                 "--json"]) == 0
    cal = json.loads(capsys.readouterr().out)
    assert np.allclose(cal["offset"], HARD, atol=2.0)
    empty = tmp_path / "empty.param"
    empty.write_text("nothing here\n")
    assert main(["fit", str(path), "--sensor", "magnetometer", "--params", str(empty)]) == 2
    assert "no parameters found" in capsys.readouterr().err


def test_mavros_topics_are_refused(tmp_path, capsys):
    pytest.importorskip("rosbags")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    MF = ts.types["sensor_msgs/msg/MagneticField"]
    H, T, V = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"], ts.types["geometry_msgs/msg/Vector3"]
    path = tmp_path / "mavros.bag"
    with Writer(path) as w:
        conn = w.add_connection("/mavros/imu/mag", "sensor_msgs/msg/MagneticField", typestore=ts)
        for k in range(50):
            msg = MF(H(T(k, 0), "base_link"), V(2e-5, 1e-5, 4e-5), np.zeros(9))
            w.write(conn, k * 1_000_000_000, ts.serialize_ros1(msg, "sensor_msgs/msg/MagneticField"))
    assert main(["fit", str(path), "--sensor", "magnetometer"]) == 2
    assert "MAVROS" in capsys.readouterr().err
