"""The real ArduCopter 3.3 flight log of ../shared/data/ardupilot_log171 (CC BY-SA 3.0): two used
compasses (external MAG, internal MAG2) and an unused MAG3, logged *after* the vehicle's own
correction. The forward model in these tests is written from ArduPilot's
libraries/AP_Compass/AP_Compass_Backend.cpp (correct_field of the 3.3 era: MagX = DIA/ODI matrix *
(raw + COMPASS_OFS + motor)) and the parameters are read with pymavlink directly, independently of
spherecal's reader."""

import json

import numpy as np
import pytest

from spherecal.cli.main import main
from spherecal.io import logs
from tests.conftest import shared

pytest.importorskip("pymavlink")


@pytest.fixture(scope="module")
def log171():
    return shared("ardupilot_log171", "log171.bin")


@pytest.fixture(scope="module")
def logged(log171):
    """PARM values and MAG/MAG2/MAG3 records, read with pymavlink alone."""
    from pymavlink import DFReader

    log = DFReader.DFReader_binary(str(log171), zero_time_base=True)
    P, M = {}, {"MAG": [], "MAG2": [], "MAG3": []}
    while True:
        m = log.recv_match(type=["PARM", "MAG", "MAG2", "MAG3"])
        if m is None:
            break
        if m.get_type() == "PARM":
            P[m.Name] = m.Value
        else:
            M[m.get_type()].append([m.MagX, m.MagY, m.MagZ, m.OfsX, m.OfsY, m.OfsZ, m.MOfsX, m.MOfsY, m.MOfsZ])
    return P, {k: np.array(v, dtype=float) for k, v in M.items()}


@pytest.fixture(scope="module")
def contents(log171):
    return logs.load(log171, "dataflash")


@pytest.mark.parametrize("inst,name,suffix", [(0, "MAG", ""), (1, "MAG2", "2"), (2, "MAG3", "3")])
def test_raw_reproduces_the_logged_field_through_the_vehicles_parameters(contents, logged, inst, name, suffix):
    P, M = logged
    s = contents.select("magnetometer", inst)
    assert s.source == name and s.logged == "corrected" and s.units == "mG"
    ofs = np.array([P[f"COMPASS_OFS{suffix}_{a}"] for a in "XYZ"])
    dia = [P[f"COMPASS_DIA{suffix}_{a}"] for a in "XYZ"]
    odi = [P[f"COMPASS_ODI{suffix}_{a}"] for a in "XYZ"]
    D = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
    assert P["COMPASS_MOTCT"] == 0 and np.all(M[name][:, 6:9] == 0)  # no motor compensation on this vehicle
    assert np.all(M[name][:, 3:6] == np.trunc(ofs))  # the logged offsets are the parameters in use
    forward = (s.xyz + ofs) @ D.T  # the firmware's correction applied to spherecal's raw readings
    logged_field = M[name][:, :3]
    err = np.abs(np.trunc(forward) - logged_field)
    assert err.max() <= 1.0, f"{name}: reconstructed raw misses the logged MagX by {err.max()} counts"
    assert np.abs(forward - logged_field).max() <= 1.0
    # and the reader's own statement of the vehicle's correction is the same
    assert np.allclose(s.vehicle.corrected(s.xyz), forward, atol=1e-9)


@pytest.fixture(scope="module")
def fit0(log171, tmp_path_factory):
    d = tmp_path_factory.mktemp("log171")
    out = d / "cal.json"
    par = d / "cal.param"
    # the comparison says keep the vehicle's calibration (this flight covers too little of the sphere):
    # parameters are written only with --force, and say so
    assert main(["fit", str(log171), "--sensor", "magnetometer", "-o", str(out), "-o", str(par), "--quiet"]) == 3
    assert not out.exists() and not par.exists()
    assert main(["fit", str(log171), "--sensor", "magnetometer", "-o", str(out), "-o", str(par), "--quiet",
                 "--force"]) == 0
    text = par.read_text()
    assert "# verdict of the comparison with the vehicle's current calibration: this-flight-only" in text
    assert "written against that verdict" in text
    return json.loads(out.read_text()), text


def test_keep_verdict_refuses_parameters_without_force(log171, tmp_path, capsys):
    par = tmp_path / "x.param"
    assert main(["fit", str(log171), "--sensor", "magnetometer", "-o", str(par), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert not par.exists() and "says to keep it" in err and "--force" in err
    js = tmp_path / "x.json"  # a JSON calibration alone is no parameter change: written, the verdict in it
    assert main(["fit", str(log171), "--sensor", "magnetometer", "-o", str(js), "--quiet"]) == 0
    assert json.loads(js.read_text())["metadata"]["vehicle"]["comparison"]["verdict"] == "this-flight-only"


def test_report_of_a_log_shows_the_vehicle_comparison(log171, tmp_path):
    pytest.importorskip("matplotlib")
    page = tmp_path / "r.html"
    assert main(["report", str(log171), "--sensor", "magnetometer", "-o", str(page), "--quiet"]) == 0
    text = page.read_text()
    assert "id='vehicle-verdict'" in text and "this-flight-only" in text
    assert "verdict of the comparison with the vehicle&#x27;s current calibration" in text  # in the .param export


def _params(text):
    out = {}
    for ln in text.splitlines():
        if ln and not ln.startswith("#"):
            k, v = ln.split(",")
            out[k] = float(v)
    return out


def test_new_offsets_within_30_mgauss_of_the_vehicles(fit0, logged):
    cal, par = fit0
    P, _ = logged
    new = _params(par)
    for a in "XYZ":
        assert abs(new[f"COMPASS_OFS_{a}"] - P[f"COMPASS_OFS_{a}"]) < 30.0, a
    assert "COMPASS_OFS2_X" not in new and "COMPASS_SCALE" not in new  # firmware 3.3 has no COMPASS_SCALE
    assert "# COMPASS_OFS_X: vehicle -97.7915573 ->" in par


def test_new_calibration_holds_the_field_at_least_as_steady_and_says_what_it_is_worth(fit0):
    cal, _ = fit0
    c = cal["metadata"]["vehicle"]["comparison"]
    assert c["new_variation_percent"] <= c["vehicle_variation_inliers_percent"]
    assert c["new_variation_cv_percent"] <= c["vehicle_variation_inliers_percent"]
    # a flight covers a quarter of the directions: steadier over the flight, undetermined elsewhere
    assert c["verdict"] == "this-flight-only" and "undetermined away from the attitudes flown" in c["summary"]
    assert c["tilt"] == "attitude" and 0 < c["heading_rms_deg"] < 10
    assert cal["metadata"]["log"]["instance"] == 0 and cal["metadata"]["vehicle"]["slot"] == 0


def test_mounting_orientation_matches_the_vehicles_preset(fit0):
    o = fit0[0]["metadata"]["orientation"]
    assert "undetermined" not in o
    assert o["parameters"] == {"COMPASS_ORIENT": 38}
    assert any("the vehicle's setting is right" in a for a in o["advice"])


def test_compass_2_exports_compass_ofs2(log171, tmp_path, logged, capsys):
    P, _ = logged
    out, js = tmp_path / "mag2.param", tmp_path / "mag2.json"
    # the internal compass on this flight holds interference more than a calibration: every model is
    # refused (exit 3, nothing written); the numbering of its parameters is proved with --no-checks
    for model in ("axis", "full"):
        assert main(["fit", str(log171), "--sensor", "magnetometer", "--instance", "1", "--model", model,
                     "--no-orientation", "-o", str(out), "--quiet"]) == 3
        assert not out.exists()
    assert main(["fit", str(log171), "--sensor", "magnetometer", "--instance", "1", "--model", "axis", "--no-orientation",
                 "--no-checks", "-o", str(out), "-o", str(js), "--quiet"]) == 0
    new = _params(out.read_text())
    assert set(new) == {f"COMPASS_{p}2_{a}" for p in ("OFS", "DIA", "ODI") for a in "XYZ"}
    assert all(abs(new[f"COMPASS_OFS2_{a}"] - P[f"COMPASS_OFS2_{a}"]) < 60 for a in "XYZ")
    capsys.readouterr()
    # export agrees with fit: instance 1 again (or none) writes OFS2, instance 0 is refused
    # its residual (33 mG) is above what ArduPilot's calibrator accepts for an internal compass (2 x COMPASS_CAL_FIT),
    # and neither calibration holds |field| on this flight: --no-checks wrote it with both in the file; export
    # refuses it without --force
    text = out.read_text()
    assert "would refuse this (written with --force or --no-checks): its calibrator fails the fit" in text
    assert "COMPASS_CAL_FIT" in text and "# verdict of the comparison with the vehicle's current calibration: neither" in text
    assert main(["export", str(js), "--to", "ardupilot"]) == 3
    assert "says to keep that (neither calibration holds" in capsys.readouterr().err
    assert main(["export", str(js), "--to", "ardupilot", "--force"]) == 0
    assert "COMPASS_OFS2_X," in capsys.readouterr().out
    assert main(["export", str(js), "--to", "ardupilot", "--instance", "1", "--force"]) == 0
    cap = capsys.readouterr()
    assert "COMPASS_OFS2_X," in cap.out and "change: COMPASS_OFS2_X:" in cap.err
    assert main(["export", str(js), "--to", "ardupilot", "--instance", "0", "--force"]) == 2
    assert "instance 1" in capsys.readouterr().err


def test_inspect_lists_the_log(log171, capsys):
    assert main(["inspect", str(log171)]) == 0
    out = capsys.readouterr().out
    assert "APM:Copter V3.3-dev" in out and "MAG2" in out and "COMPASS_OFS2_X = -141.843353" in out
    assert "undone with COMPASS_OFS/DIA/ODI" in out
    assert main(["inspect", str(log171), "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    mags = [s for s in js["sources"] if s["sensor"] == "magnetometer"]
    assert [m["instance"] for m in mags] == [0, 1, 2] and all(m["logged"] == "corrected" and m["usable"] for m in mags)
    assert js["calibration_parameters"]["COMPASS_ORIENT"] == 38


def test_all_instances_prefers_the_external_compass(log171, tmp_path, capsys):
    out = tmp_path / "all.param"
    # compass 0 is the only one calibrated, and its comparison says keep: nothing written without --force
    assert main(["fit", str(log171), "--all-instances", "--no-orientation", "--json", "-o", str(out)]) == 3
    cap = capsys.readouterr()
    assert not out.exists() and "no compass calibrated is written" in cap.err and "--force" in cap.err
    assert "--force writes it" in json.loads(cap.out)["compasses"][0]["not_written"]
    assert main(["fit", str(log171), "--all-instances", "--no-orientation", "--json", "-o", str(out), "--force"]) == 0
    js = json.loads(capsys.readouterr().out)
    a = js["agreement"]
    assert a["preferred"] == "compass 0 (MAG)"
    assert set(a["disable"]) == {"compass 1 (MAG2)", "compass 2 (MAG3)"}
    assert any("battery current" in e for e in a["evidence"])
    pair = next(p for p in a["pairs"] if p["b"] == "compass 1 (MAG2)" and p["a"] == "compass 0 (MAG)")
    assert pair["angle_high_current_deg"] > pair["angle_low_current_deg"]
    exits = {c["instance"]: c.get("exit", 0) for c in js["compasses"]}
    assert exits[0] == 0 and exits[2] == 3  # compass 2 never calibrated, never moved with the vehicle's field
    assert "COMPASS_OFS_X," in out.read_text()
    # compass 1 fits (interference, not calibration: the disable advice above), but never into the file
    assert exits[1] in (0, 3) and "COMPASS_OFS2_X," not in out.read_text()
