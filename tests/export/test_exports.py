"""Every export, applied with its own ecosystem's documented formula, reproduces spherecal's output."""

import re
import shutil
import subprocess

import numpy as np
import pytest

import spherecal
from spherecal import Calibration, InputError
from spherecal.export import export, format_for, read_back, represented, sniff
from spherecal.simulate import simulate
from tests.conftest import BOARD


def params(text):
    out = {}
    for ln in text.splitlines():
        if ln.startswith("#") or not ln.strip():
            continue
        parts = re.split(r"[,\t ]+", ln.strip())
        name = next(p for p in parts if re.match(r"^[A-Z][A-Z0-9_]+$", p))
        out[name] = float(parts[parts.index(name) + 1])
    return out


@pytest.fixture(scope="module")
def mag():
    sim = simulate(800, field=0.5, noise=0.004, seed=3, **BOARD)  # readings in gauss
    return spherecal.fit(sim.raw, sensor="magnetometer", units="gauss", field=0.5), sim.raw


@pytest.fixture(scope="module")
def acc():
    sim = simulate(800, coverage="poses", n_poses=40, noise=0.0005, seed=4, scale=(1.01, 0.99, 1.02),
                   cross=(0.004, -0.002, 0.003), offset=(0.02, -0.01, 0.03), field=9.80665)
    return spherecal.fit(sim.raw, sensor="accelerometer", units="m/s^2", field=9.80665), sim.raw


def close(a, b, rel=1e-6):
    scale = np.abs(b).max()
    assert np.abs(a - b).max() <= rel * scale


def test_c_header_compiled_and_run(mag, tmp_path):
    cal, raw = mag
    text, warn = export(cal, "c", name="mag")
    assert "out[i] = sum_j mag_matrix[i][j] * (raw[j] - mag_offset[j])" in text and not warn
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    (tmp_path / "cal.h").write_text(text)
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "cal.h"\nint main(void){float r[3],o[3];\n'
        'while(scanf("%f %f %f",&r[0],&r[1],&r[2])==3){mag_apply(r,o);printf("%.9g %.9g %.9g\\n",o[0],o[1],o[2]);}'
        "return 0;}\n")
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-o", str(tmp_path / "m"),
                    str(tmp_path / "main.c")], check=True)
    r = subprocess.run([str(tmp_path / "m")], input="\n".join(" ".join(f"{v:.9g}" for v in row) for row in raw[:200]),
                       capture_output=True, text=True, check=True)
    got = np.loadtxt(r.stdout.splitlines())
    close(got, cal.apply(raw[:200]), rel=2e-6)  # float arithmetic


def test_c_header_of_whole_numbers_compiles(tmp_path):
    # a sphere model's matrix holds whole numbers: 1f is no C literal, 1.0f is (the literal keeps a point)
    cal = Calibration.from_offset_matrix([10, -4, 0], np.eye(3), 1.0)
    text, _ = export(cal, "c", name="whole")
    assert "{1.0f, 0.0f, 0.0f}" in text and "{10.0f, -4.0f, 0.0f}" in text
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    (tmp_path / "cal.h").write_text(text)
    (tmp_path / "main.c").write_text('#include "cal.h"\nint main(void){float r[3] = {1, 2, 3}, o[3]; whole_apply(r, o);'
                                     "return o[0] > 0 ? 0 : 1;}\n")
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-o", str(tmp_path / "m"), str(tmp_path / "main.c")],
                   check=True)
    back = read_back(text, "c")  # and it reads back as it was
    assert np.allclose(back.offset, cal.offset) and np.allclose(back.matrix, cal.matrix)


def test_arduino_snippet_compiles_as_cpp(mag, tmp_path):
    cal, raw = mag
    text, _ = export(cal, "arduino")
    cxx = shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    (tmp_path / "s.cpp").write_text(text + '\n#include <cstdio>\nint main(){float r[3]={' +
                                    ",".join(f"{v:.9g}f" for v in raw[0]) +
                                    '},o[3];spherecalApply(r,o);std::printf("%.9g %.9g %.9g\\n",o[0],o[1],o[2]);}\n')
    subprocess.run([cxx, "-Wall", "-Wextra", "-Werror", "-o", str(tmp_path / "s"), str(tmp_path / "s.cpp")], check=True)
    got = np.array([float(v) for v in subprocess.run([str(tmp_path / "s")], capture_output=True, text=True).stdout.split()])
    close(got, cal.apply(raw[0]), rel=2e-6)


def test_ardupilot_compass(mag):
    cal, raw = mag
    text, warn = export(cal, "ardupilot")
    P = params(text)
    # AP_Compass_Backend::correct_field, in milligauss: mag += ofs; mag *= scale; mag = MAT * mag
    ofs = np.array([P["COMPASS_OFS_X"], P["COMPASS_OFS_Y"], P["COMPASS_OFS_Z"]])
    d = [P["COMPASS_DIA_X"], P["COMPASS_DIA_Y"], P["COMPASS_DIA_Z"]]
    o = [P["COMPASS_ODI_X"], P["COMPASS_ODI_Y"], P["COMPASS_ODI_Z"]]
    MAT = np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])
    raw_mG = raw * 1000.0
    out_mG = ((raw_mG + ofs) * P["COMPASS_SCALE"]) @ MAT.T
    close(out_mG / 1000.0, cal.apply(raw))
    assert not warn


def test_ardupilot_accelerometer_drops_cross_axis_and_says_so(acc):
    cal, raw = acc
    text, warn = export(cal, "ardupilot")
    assert any("cross-axis" in w for w in warn) and "# warning" in text
    P = params(text)
    off = np.array([P[f"INS_ACCOFFS_{a}"] for a in "XYZ"])
    scl = np.array([P[f"INS_ACCSCAL_{a}"] for a in "XYZ"])
    out = (raw - off) * scl  # AP_InertialSensor: accel -= offset; accel *= scale (per axis)
    ours = cal.apply(raw)
    kept = Calibration(cal.offset, np.diag(np.diag(cal.matrix)), cal.field)
    close(out, kept.apply(raw))
    err = np.abs(np.linalg.norm(out, axis=1) - np.linalg.norm(ours, axis=1)).max() / cal.field
    assert 0 < err < 0.01  # the error that remains without cross-axis terms (a few 0.1 %)
    assert np.allclose(represented(cal, "ardupilot").apply(raw), out)


def test_px4_mag_and_acc(mag, acc):
    cal, raw = mag
    P = params(export(cal, "px4")[0])
    p = "CAL_MAG0_"
    off = np.array([P[p + a + "OFF"] for a in "XYZ"])
    s = [P[p + a + "SCALE"] for a in "XYZ"]
    od = [P[p + "XODIAG"], P[p + "YODIAG"], P[p + "ZODIAG"]]
    S = np.array([[s[0], od[0], od[1]], [od[0], s[1], od[2]], [od[1], od[2], s[2]]])
    close((raw - off) @ S.T, cal.apply(raw))  # Magnetometer::Correct: S * (data - offset), gauss
    cal_a, raw_a = acc
    P = params(export(cal_a, "px4")[0])
    off = np.array([P[f"CAL_ACC0_{a}OFF"] for a in "XYZ"])
    scl = np.array([P[f"CAL_ACC0_{a}SCALE"] for a in "XYZ"])
    close((raw_a - off) * scl, Calibration(cal_a.offset, np.diag(np.diag(cal_a.matrix)), 1).apply(raw_a))


def test_matlab_row_vectors(mag):
    cal, raw = mag
    text, _ = export(cal, "matlab")
    A = np.array([float(v) for v in re.search(r"A = \[([^\]]*)\]", text).group(1).replace(";", " ").split()]).reshape(3, 3)
    b = np.array([float(v) for v in re.search(r"b = \[([^\]]*)\]", text).group(1).split()])
    close((raw - b) @ A, cal.apply(raw))  # magcal: C = (D - b) * A


def test_magneto_layout(mag):
    cal, raw = mag
    text, _ = export(cal, "magneto")
    lines = text.splitlines()
    i = lines.index("Combined bias (b):")
    b = np.array(lines[i + 1].split(), dtype=float)
    j = next(k for k, ln in enumerate(lines) if "(A^-1)" in ln)
    Ainv = np.array([lines[j + k].split() for k in (1, 2, 3)], dtype=float)
    close((raw - b) @ Ainv.T, cal.apply(raw))  # h_cal = A^-1 (h - b)


def test_ros_yaml_in_si(mag):
    cal, raw = mag
    text, warn = export(cal, "ros")
    SM = np.array(re.search(r"SM: \[([^\]]*)\]", text).group(1).split(","), dtype=float).reshape(3, 3)
    bias = np.array(re.search(r"bias: \[([^\]]*)\]", text).group(1).split(","), dtype=float)
    raw_T = raw * 1e-4  # ROS uses tesla
    close((raw_T - bias) @ SM.T, cal.apply(raw) * 1e-4)  # corrected = SM * (raw - bias)
    assert not warn


def test_csv_and_json(mag):
    cal, raw = mag
    row = export(cal, "csv")[0].splitlines()[1].split(",")
    off, M = np.array(row[:3], dtype=float), np.array(row[3:12], dtype=float).reshape(3, 3)
    close((raw - off) @ M.T, cal.apply(raw))
    back = read_back(export(cal, "json")[0], "json")
    assert np.array_equal(back.matrix, cal.matrix)


@pytest.mark.parametrize("fmt", ["json", "csv", "matlab", "magneto", "ros", "c", "arduino", "ardupilot", "px4"])
def test_convert_back(mag, fmt):
    cal, raw = mag
    text, _ = export(cal, fmt)
    assert sniff(text) == fmt
    back = read_back(text, fmt, template=cal)
    close(back.apply(raw), cal.apply(raw), rel=1e-7)


def test_rotation_cannot_go_to_autopilots(mag):
    cal, raw = mag
    from spherecal.simulate import rotation

    rotated = cal.replace(matrix=rotation(1, 2, 3) @ cal.matrix)
    _, warn = export(rotated, "px4")
    assert any("rotation of 3.7" in w for w in warn)


def test_format_from_extension():
    assert format_for("x.param") == "ardupilot" and format_for("x.h") == "c" and format_for("x.m") == "matlab"
    with pytest.raises(InputError, match="extension"):
        format_for("x.docx")


def test_instances_count_from_zero_like_the_logs(mag, acc):
    cal, _ = mag
    assert "COMPASS_OFS_X," in export(cal, "ardupilot", instance=0)[0]
    assert "COMPASS_OFS2_X," in export(cal, "ardupilot", instance=1)[0]
    assert "COMPASS_OFS3_X," in export(cal, "ardupilot", instance=2)[0]
    assert "INS_ACC2OFFS_X," in export(acc[0], "ardupilot", instance=1)[0]
    assert "\tCAL_MAG1_XOFF\t" in export(cal, "px4", instance=1)[0]
    with pytest.raises(InputError, match="ardupilot has sensor instances 0 to 2"):
        export(cal, "ardupilot", instance=3)
    # a calibration fitted on instance 1 of a log: exported as that instance by default, another is refused
    from_log = cal.replace(metadata={"log": {"instance": 1, "source": "MAG2", "name": "flight.bin"}})
    assert "COMPASS_OFS2_X," in export(from_log, "ardupilot")[0]
    assert "\tCAL_MAG1_XOFF\t" in export(from_log, "px4")[0]
    with pytest.raises(InputError, match="instance 1 of flight.bin.*fit --instance 1"):
        export(from_log, "ardupilot", instance=0)
    # the vehicle's slot, found by device id in the log, wins over the instance number
    slot = from_log.replace(metadata={**from_log.metadata, "log": {**from_log.metadata["log"], "device_id": 592905},
                                      "vehicle": {"autopilot": "px4", "slot": 3, "parameters": {"CAL_MAG3_XOFF": 0.1}}})
    text = export(slot, "px4")[0]
    assert "\tCAL_MAG3_XOFF\t" in text and "\tCAL_MAG3_ID\t592905\t6" in text
    assert "# CAL_MAG3_XOFF: vehicle 0.1 ->" in text
    assert "\tCAL_MAG3_XOFF\t" in export(slot, "px4", instance=1)[0]  # instance 1 is the recorded one: its slot
    assert read_back(text, "px4", template=cal).offset.tolist() == pytest.approx(cal.offset.tolist())
