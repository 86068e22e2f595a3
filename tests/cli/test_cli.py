"""The command line, end to end, on the bundled recording and on ../shared/data."""

import json
import subprocess
import sys

import numpy as np
import pytest

from spherecal import Calibration
from spherecal.cli.main import main
from tests.conftest import BUNDLED, shared


def run(*args):
    return subprocess.run([sys.executable, "-m", "spherecal", *map(str, args)], capture_output=True, text=True)


def test_fit_json_and_output_file(tmp_path):
    out = tmp_path / "cal.json"
    r = run("fit", BUNDLED / "qmc5883l_noisy.csv", "--json", "-o", out, "--units", "counts")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert len(d["offset"]) == 3 and np.array(d["matrix"]).shape == (3, 3) and d["field"] > 0
    cal = Calibration.load(out)
    assert cal.units == "counts"
    assert cal.metadata["source"]["sha256"] and cal.metadata["source"]["columns"] == ["mx", "my", "mz"]
    # the qmc board's offset is ~5.8 radii away; the fit centres it
    assert np.linalg.norm(cal.offset) > 5 * cal.field


def test_summary_text(capsys):
    assert main(["fit", str(BUNDLED / "mpu6050_static_poses.csv"), "--sensor", "accelerometer", "--field", "1"]) == 0
    out = capsys.readouterr().out
    assert "residual" in out and "coverage" in out and "warnings:" in out


def test_apply_round_trip(tmp_path):
    cal_p = tmp_path / "cal.json"
    assert main(["fit", str(BUNDLED / "qmc5883l_noisy.csv"), "-o", str(cal_p)]) == 0
    out = tmp_path / "out.csv"
    assert main(["apply", str(cal_p), str(BUNDLED / "qmc5883l_noisy.csv"), "-o", str(out)]) == 0
    a = np.loadtxt(out, delimiter=",", skiprows=1)
    assert a.shape == (22743, 5)
    cal = Calibration.load(cal_p)
    from spherecal.io import read

    raw = read(BUNDLED / "qmc5883l_noisy.csv").xyz
    assert np.allclose(a[:, :3], cal.apply(raw), rtol=1e-8, atol=1e-6)


def test_simulate_then_fit_recovers_truth(tmp_path):
    cloud, truth = tmp_path / "cloud.csv", tmp_path / "truth.json"
    r = run("simulate", "-n", 1500, "--scale", "1.05,0.97,1.0", "--offset", "0.3,-0.1,0.2", "--noise", "0.003",
            "--counts-per-unit", 1000, "-o", cloud, "--truth", truth)
    assert r.returncode == 0, r.stderr
    r = run("fit", cloud, "--json")
    assert r.returncode == 0, r.stderr
    got, t = json.loads(r.stdout), Calibration.load(truth)
    assert np.allclose(got["offset"], t.offset, atol=3.0)  # counts; radius is 1000


def test_exit_codes(tmp_path):
    assert run("fit", tmp_path / "missing.csv").returncode == 2
    (tmp_path / "const.csv").write_text("x,y,z\n" + "1,2,3\n" * 50)
    r = run("fit", tmp_path / "const.csv")
    assert r.returncode == 3 and "same" in r.stderr and "Traceback" not in r.stderr
    r = run("fit", BUNDLED / "qmc5883l_noisy.csv", "--method", "nope")
    assert r.returncode == 2
    r = run("fit", BUNDLED / "qmc5883l_noisy.csv", "--columns", "a,b,c")
    assert r.returncode == 2 and "no column named" in r.stderr


@pytest.mark.parametrize("rel,args", [
    (("hmc5883l_mpu6050_full_sphere", "hmc5883l_compass_export.csv"), ["--sensor", "magnetometer"]),
    (("hmc5883l_mpu6050_rotate_z", "hmc5883l_compass_export.csv"), []),
    (("imu_six_faces_ms2", "example_ferraris_session.csv"), ["--sensor", "accelerometer", "--field", "9.81"]),
    (("mpu6050_static_poses", "example_data_calibration.csv"), ["--sensor", "accelerometer"]),
])
def test_fit_on_shared_recordings(rel, args):
    p = shared(*rel)
    r = run("fit", p, "--json", *args)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert np.all(np.linalg.eigvalsh(np.array(d["matrix"])) > 0)
    if "rotate_z" in str(p):
        # two hand-held turns about the vertical: the wobble carries some 3-D information, the
        # figures must say how little: a warning, coverage and a large whole-sphere prediction
        q = d["quality"]
        assert d["model"].startswith("planar") or q["predicted_norm_error_percent"] > 5
        assert q["coverage_percent"] < 30 and q["warnings"]


def test_full_sphere_recording_quality():
    from spherecal import fit
    from spherecal.io import read

    rec = read(shared("hmc5883l_mpu6050_full_sphere", "hmc5883l_compass_export.csv"))
    cal = fit(rec.xyz, sensor="magnetometer")
    q = cal.quality
    assert q.coverage_percent >= 95 and q.residual_rms_percent < 1.0
    assert q.residual_rms_cv_percent < 1.5 * q.residual_rms_percent


def test_fit_outputs_by_extension_export_and_convert(tmp_path, capsys):
    j, prm, h = tmp_path / "cal.json", tmp_path / "cal.param", tmp_path / "cal.h"
    assert main(["fit", str(BUNDLED / "qmc5883l_noisy.csv"), "--sensor", "magnetometer", "-o", str(j), "-o", str(prm)]) == 0
    out = capsys.readouterr().out
    assert "(ardupilot)" in out and "not a physical unit" in out  # counts: ArduPilot wants mGauss, and says so
    text = prm.read_text()  # in counts ArduPilot's limits (in mG) cannot be judged: the file says they were not checked
    assert "COMPASS_OFS_X" in text and "acceptance limits (spherecal.export.limits) were not checked" in text
    assert main(["export", str(j), "--to", "c", "--name", "qmc", "-o", str(h)]) == 0
    assert "qmc_matrix[3][3]" in h.read_text()
    back = tmp_path / "back.json"
    assert main(["convert", str(h), "-o", str(back)]) == 0
    a, b = Calibration.load(j), Calibration.load(back)
    assert np.allclose(a.offset, b.offset, rtol=1e-7) and np.allclose(a.matrix, b.matrix, rtol=1e-7)
