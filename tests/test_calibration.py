"""The Calibration value: convention, immutability, JSON round trip and version checks."""

import json

import numpy as np
import pytest

import spherecal
from spherecal import Calibration, InputError
from spherecal.simulate import simulate
from tests.conftest import BOARD


def test_convention_and_named_constructors():
    off = np.array([1.0, 2.0, 3.0])
    M = np.array([[2.0, 0.1, 0], [0.1, 1.0, 0], [0, 0, 0.5]])
    cal = Calibration.from_offset_matrix(off, M, field=1.0)
    raw = np.array([[2.0, 3.0, 5.0], [0.0, 0.0, 0.0]])
    assert cal.apply(raw) == pytest.approx((raw - off) @ M.T)
    assert cal.apply(raw[0]) == pytest.approx(M @ (raw[0] - off))
    assert cal.invert(cal.apply(raw)) == pytest.approx(raw)
    s = Calibration.from_offset_scale(off, [2, 3, 4])
    assert np.allclose(s.matrix, np.diag([2, 3, 4]))
    e = Calibration.from_ellipsoid(off, np.diag([4.0, 1.0, 0.25]), field=2.0)
    assert np.allclose(e.matrix, np.diag([4.0, 2.0, 1.0]))
    assert Calibration.identity().apply([1, 2, 3]) == pytest.approx([1, 2, 3])


def test_immutable():
    cal = Calibration.identity()
    with pytest.raises(ValueError):
        cal.offset[0] = 5
    with pytest.raises(AttributeError):
        cal.field = 3


def test_mirror_or_bad_values_refused():
    with pytest.raises(InputError, match="determinant"):
        Calibration(np.zeros(3), np.diag([1, 1, -1.0]), 1.0)
    with pytest.raises(InputError, match="field"):
        Calibration(np.zeros(3), np.eye(3), 0.0)
    with pytest.raises(InputError, match="offset"):
        Calibration([1, 2], np.eye(3), 1.0)


def test_json_round_trip(tmp_path):
    sim = simulate(500, seed=1, outliers=0.02, field=50.0, **BOARD)
    cal = spherecal.fit(sim.raw, sensor="magnetometer", units="uT")
    p = cal.save(tmp_path / "cal.json")
    d = json.loads(p.read_text())
    assert d["format"] == "spherecal.calibration" and d["version"] == 1
    assert d["convention"] == "calibrated = matrix @ (raw - offset)"
    assert d["units"] == {"raw": "uT", "calibrated": "uT"}
    back = Calibration.load(p)
    assert np.array_equal(back.offset, cal.offset) and np.array_equal(back.matrix, cal.matrix)
    assert back.field == cal.field and back.model == cal.model and back.sensor == "magnetometer"
    assert back.quality.outliers == cal.quality.outliers
    assert back.quality.warnings == cal.quality.warnings
    assert back.quality.empty_regions == cal.quality.empty_regions
    assert back.to_dict() == cal.to_dict()


def test_newer_version_and_foreign_files_refused(tmp_path):
    d = Calibration.identity().to_dict()
    d["version"] = 99
    (tmp_path / "new.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="version 99.*upgrade"):
        Calibration.load(tmp_path / "new.json")
    (tmp_path / "other.json").write_text('{"offset": [0,0,0]}')
    with pytest.raises(InputError, match="format"):
        Calibration.load(tmp_path / "other.json")
    (tmp_path / "broken.json").write_text('{"offset": [0,0')
    with pytest.raises(InputError, match="not valid JSON"):
        Calibration.load(tmp_path / "broken.json")


def test_json_is_strict_with_a_note_for_what_could_not_be_computed(tmp_path):
    import json

    c = Calibration.identity(2.0, metadata={"accelerometer": {"static": {"min_separation_deg": float("nan")}},
                                            "x": [1.0, float("inf")]})
    text = c.to_json()
    d = json.loads(text, parse_constant=lambda k: pytest.fail(f"{k} in the JSON"))
    assert d["metadata"]["accelerometer"]["static"]["min_separation_deg"] is None and d["metadata"]["x"] == [1.0, None]
    assert "metadata.accelerometer.static.min_separation_deg" in d["notes"][0] and "metadata.x[1]" in d["notes"][0]
    back = Calibration.load(c.save(tmp_path / "c.json"))
    assert back.metadata["x"] == [1.0, None]
    assert "notes" not in Calibration.identity(1.0).to_dict()


@pytest.mark.parametrize("change,message", [
    ({"sensor": "gyro"}, "sensor: expected"),
    ({"field": "50"}, "field: expected a number, found the string '50'"),
    ({"field": True}, "field: expected a number"),
    ({"offset": ["1", 2, 3]}, r"offset\[0\]: expected a number"),
    ({"matrix": [[1, 0], [0, 1]]}, "matrix: expected 3 rows, found 2"),
    ({"units": "uT"}, "units: expected an object"),
    ({"units": {"raw": 5}}, "units.raw: expected a unit name"),
    ({"units": {"raw": "furlongs"}}, "unknown unit"),
    ({"metadata": [1, 2]}, "metadata: expected an object"),
    ({"quality": {"warnings": "abc"}}, "quality.warnings: malformed"),
    ({"quality": {"covariance": [[1, 2]]}}, "quality.covariance: malformed"),
    ({"version": True}, "version"),
    ({"model": ["full"]}, "model: expected a string"),
])
def test_wrong_types_in_a_file_are_named(change, message):
    d = {**Calibration.identity(1.0).to_dict(), **change}
    with pytest.raises(InputError, match=message):
        Calibration.from_dict(d)


def test_match_tells_a_moved_hard_iron_from_another_site():
    from spherecal.simulate_hand import simulate_hand

    rec = simulate_hand(3000, seed=1)
    cal = spherecal.fit(rec.raw, sensor="magnetometer", units="uT")
    assert cal.match(rec.raw).problem is None and cal.match(rec.raw).warning is None
    # the same sensor at a site whose field is 20 % stronger: a uniform gain, not a mismatch
    strong = cal.invert(cal.apply(rec.raw) * 1.2)
    m = cal.match(strong)
    assert m.problem is None and m.warning is None and m.median_ratio == pytest.approx(1.2, rel=1e-3)
    # the hard iron moved by 26 % of the field (a remount, another unit of the model): exit 3 in apply
    moved = simulate_hand(3000, seed=2, offset=(0.46, -0.1, 0.4)).raw
    m = cal.match(moved)
    assert m.problem is not None and "offset is 2" in m.problem and "hard iron moved" in m.problem
    # by 3 %: a warning, not a refusal
    little = simulate_hand(3000, seed=3, offset=(0.23, -0.1, 0.4)).raw
    m = cal.match(little)
    assert m.problem is None and m.warning is not None and "moved a little" in m.warning
