"""Hostile recordings in time: a sensor that changed while it was recorded, clipping, a stuck logger,
another unit's calibration applied. Each case of issue 22's table runs the real command line with the
checks of tests/cli/test_hostile.py (exit code, one error line naming the reason, strict JSON, no file
touched that the case does not expect), plus what the result must be.
"""

from __future__ import annotations

import json
import shlex

import numpy as np
import pytest

from spherecal import Calibration, fit
from spherecal.cli.main import main
from spherecal.simulate_hand import simulate_hand, with_change
from tests.cli.test_hostile import Case, _check_case, _csv, _snapshot


def _timed(path, rec, fmt="%.6f"):
    _csv(path, np.column_stack([rec.time, rec.raw]), header="t_s,mx,my,mz", fmt=fmt)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    w = tmp_path_factory.mktemp("hostile-time")
    base = simulate_hand(3000, seed=11)
    _timed(w / "clean.csv", base)
    _timed(w / "two.csv", with_change(base, "jump", 0.10))
    long = with_change(simulate_hand(6000, seed=16), "jump", 0.10)
    _timed(w / "long.csv", long)
    _csv(w / "long_notime.csv", long.raw, header="mx,my,mz")
    nan_t = with_change(base, "jump", 0.10)
    t = nan_t.time.copy()
    t[0] = np.nan
    _csv(w / "two_nantime.csv", np.column_stack([t, nan_t.raw]), header="t_s,mx,my,mz")
    appended = with_change(base, "jump", 0.10)
    t2 = appended.time.copy()
    t2[1500:] -= t2[1500]  # the second session's clock starts again
    _csv(w / "restart.csv", np.column_stack([t2, appended.raw]), header="t_s,mx,my,mz")
    _timed(w / "three.csv", with_change(base, "jump", 0.07, at=(1 / 3, 2 / 3)))
    motor = with_change(base, "switching", 0.07, rate=1 / 3)
    _timed(w / "motor.csv", motor)
    _csv(w / "motor_current.csv", np.column_stack([motor.time, motor.raw, 20.0 * motor.state]),
         header="t_s,mx,my,mz,current")
    _timed(w / "drift.csv", with_change(base, "drift", 0.20))
    _timed(w / "range.csv", with_change(base, "gain", 0.25))
    shuffled = with_change(base, "shuffle", 0.10)
    _csv(w / "shuffled.csv", shuffled.raw, header="mx,my,mz")
    np.save(w / "truth0.npy", np.concatenate([base.truths[0].offset, base.truths[0].matrix.ravel()]))
    # a 12-bit sensor whose x axis reads its limit +2047 on 9 % of the readings
    counts = simulate_hand(3000, seed=12, counts_per_unit=30.0)
    x = counts.raw.copy()
    x[:, 0] += 2047 - np.quantile(x[:, 0], 0.91).round()
    clipped = np.minimum(x[:, 0], 2047)
    np.save(w / "clip_truth.npy", x)
    x[:, 0] = clipped
    _csv(w / "clip12.csv", x, header="mx,my,mz", fmt="%d")
    # the int16 rail held on 30 % of the readings (a range setting far too small)
    y = counts.raw.copy()
    y[:, 1] += 32767 - np.quantile(y[:, 1], 0.70).round()
    y[:, 1] = np.minimum(y[:, 1], 32767)
    _csv(w / "rail16.csv", y, header="mx,my,mz", fmt="%d")
    # a logger stuck on its last value for 200 000 rows after 1000 good ones
    good = simulate_hand(1000, seed=13)
    stuck = np.concatenate([good.raw, np.repeat(good.raw[-1:], 200_000, axis=0)])
    np.save(w / "stuck.npy", stuck)
    np.save(w / "stuck_truth.npy", np.concatenate([good.truths[0].offset, good.truths[0].matrix.ravel()]))
    # two units of one model: the second's hard iron 26 % of the field away
    a = simulate_hand(3000, seed=14)
    b = simulate_hand(3000, seed=15, offset=(0.2 + 0.26, -0.1, 0.4))
    fit(a.raw, sensor="magnetometer", units="uT").save(w / "unit_a.json")
    _csv(w / "unit_b.csv", b.raw, header="mx,my,mz")
    return w


def _refused_with(*words):
    def check(w, out, err):
        for word in words:
            assert word in err, (word, err)
        assert "no warnings" not in out + err
    return check


def _fitted_near(truth_file, limit):
    def check(w, out, err):
        cal = Calibration.from_dict(json.loads(out))
        t = np.load(w / truth_file)
        truth = Calibration.from_offset_matrix(t[:3], t[3:].reshape(3, 3), cal.field)
        u = np.random.default_rng(0).normal(size=(2000, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        raw = truth.invert(u * cal.field)
        e = np.linalg.norm(cal.apply(raw), axis=1) / cal.field - 1
        assert np.sqrt(np.mean(e * e)) < limit
        assert "no warnings" not in out + err
    return check


def _check_clip(w, out, err):
    cal = Calibration.from_dict(json.loads(out))
    q = cal.quality
    assert q.n_saturated == pytest.approx(270, abs=15)
    assert q.saturated[0]["axis"] == "X" and q.saturated[0]["value"] == 2047
    x = np.load(w / "clip_truth.npy")  # the readings as they would have been: the fit describes them
    e = np.linalg.norm(cal.apply(x), axis=1) / cal.field - 1
    assert np.sqrt(np.mean(e * e)) < 0.006  # the noise (0.5 %): the clipped ones did not bend the fit
    assert any("at the limit of an axis" in x for x in q.warnings)


def _check_stuck(w, out, err):
    cal = Calibration.from_dict(json.loads(out))
    q = cal.quality
    assert q.n_repeated == 200_000 - 0 and q.n_outliers <= 5  # the good readings are not set aside
    _fitted_near("stuck_truth.npy", 0.003)(w, out, err)


def _check_two_parts(w, out, err):
    d = json.loads(out)
    (a,), (b,) = (p["rows"] for p in d["parts"])  # the readings where the change could be are in neither
    assert a[0] == 0 and b[1] == 3000 and 1450 <= a[1] <= b[0] <= 1550
    assert all(p["calibration"] is not None and p["refused"] is None for p in d["parts"])
    assert d["changes"][0]["kind"] == "offset" and d["changes"][0]["index"] == pytest.approx(1500, abs=50)
    assert d["changes"][0]["time"] == pytest.approx(30.0, abs=1.0)


def _no_change(out):
    q = json.loads(out)["quality"]
    assert q["changes"] == [] and q["readings_ordered"] is True


def _parts_within(out, lo, hi):
    d = json.loads(out)
    rows = [r for p in d["parts"] for r in p["rows"]]
    assert len(d["parts"]) == 2 and min(a for a, _ in rows) == lo and max(b for _, b in rows) == hi
    assert all(p["calibration"] is not None for p in d["parts"])


CASES = [
    Case("two-sessions", "fit {w}/two.csv", 3, r"changed: .*a change at reading 15\d\d \(t = 3\d\.\d\d s\): the offset "
         r"by (9|10)\.\d % of the field", check=_refused_with("--segments auto", "0:15")),
    Case("three-sessions", "fit {w}/three.csv", 3, r"changed: .*reading 1\d\d\d .*reading 2\d\d\d",
         check=_refused_with("--range START:END")),
    Case("motor-switching", "fit {w}/motor.csv", 3, r"changed: .*the readings switch \d+ times between two states",
         check=_refused_with("--covariates current")),
    Case("motor-with-its-current-column", "fit {w}/motor_current.csv --columns mx,my,mz", 3,
         r"changed: .*switch.* The file has a column 'current': .*--covariates current"),
    Case("motor-explained-by-its-current", "fit {w}/motor_current.csv --columns mx,my,mz --covariates current --json",
         0, r"^$", check=lambda w, out, err: _no_change(out)),
    Case("drift", "fit {w}/drift.csv", 3, r"changed: .*a drift from reading 0 .* the offset by (19|20|21)\.\d %",
         check=_refused_with("warm up")),
    Case("range-change", "fit {w}/range.csv", 3, r"changed: .*reading 1\d\d\d .*the gain by \+2\d\.\d %",
         check=_refused_with("range or gain setting")),
    Case("two-sessions-random-order", "fit {w}/shuffled.csv", 3, r"changed: .*the readings fall into two states",
         check=_refused_with("no time order")),
    Case("clipped-12-bit", "fit {w}/clip12.csv --json", 0, r"^$", check=_check_clip),
    Case("int16-rail-30-percent", "fit {w}/rail16.csv", 3, r"saturated: 30 % of the readings .*Y at 32767",
         check=_refused_with("range setting")),
    Case("stuck-logger", "fit {w}/stuck.npy --json", 0, r"^$", check=_check_stuck),
    Case("apply-another-unit", "apply {w}/unit_a.json {w}/unit_b.csv -o {w}/out.csv", 3,
         r"offset is 2\d(\.\d)? % of the field .*off for them.*hard iron moved"),
    Case("apply-another-unit-forced", "apply {w}/unit_a.json {w}/unit_b.csv -o {w}/out.csv --force", 0,
         r"warning: .*offset is 2\d", creates=("out.csv",)),
    Case("segments-auto", "fit {w}/two.csv --segments auto --json", 0, r"^$", check=_check_two_parts),
    Case("segments-auto-writes-each-part", "fit {w}/two.csv --segments auto -o {w}/cal.json", 0, r"^$",
         creates=("cal.part1.json", "cal.part2.json")),
    Case("segments-auto-clean-is-one-part", "fit {w}/clean.csv --segments auto -o {w}/c.json", 0, r"^$",
         creates=("c.part1.json",)),
    Case("range-second-session", "fit {w}/two.csv --range 1500: --json", 0, r"^$"),
    Case("range-by-time", "fit {w}/two.csv --range 30s:60s --json", 0, r"^$"),
    Case("range-empty", "fit {w}/two.csv --range 5000:", 2, r"--range: '5000:' holds no reading .* which has 3000"),
    Case("range-reversed", "fit {w}/two.csv --range 20:10", 2, r"--range: the end must come after the start"),
    Case("range-mixed-kinds", "fit {w}/two.csv --range 10:20s", 2, r"--range: both ends are reading numbers or both"),
    Case("range-garbage", "fit {w}/two.csv --range abc", 2, r"--range: expected START:END"),
    Case("range-time-without-time", "fit {w}/shuffled.csv --range 1s:2s", 2, r"no time column"),
    Case("segments-with-stream", "fit {w}/two.csv --segments auto --stream", 2, r"--segments: not with --stream"),
    Case("segments-within-a-range", "fit {w}/long.csv --segments auto --range 2000:4000 --json", 0, r"^$",
         check=lambda w, out, err: _parts_within(out, 2000, 4000)),
    Case("segments-nan-time-is-strict-json", "fit {w}/two_nantime.csv --segments auto --json", 0, r"^$"),
    Case("range-time-with-fs", "fit {w}/long_notime.csv --fs 50 --range 60s: --json", 0, r"^$"),
    Case("streamed-change-says-range", "fit {w}/two.csv --stream", 3, r"changed: .*--range START:END, one of 0:1"),
    Case("streamed-range", "fit {w}/long.csv --stream --range 3100: --json", 0, r"^$"),
    Case("streamed-range-in-seconds", "fit {w}/long.csv --stream --range 30s:", 2, r"--range: a streamed fit reads no "
         r"time column"),
    Case("range-time-going-back", "fit {w}/restart.csv --range 10s:20s", 2, r"--range: the time stamps .* go back"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_time(case, work, capsys):
    argv = shlex.split(case.argv.format(w=work))
    before = _snapshot(work)
    try:
        code = main(argv)
        out, err = capsys.readouterr()
        _check_case(case, work, argv, code, out, err, before, _snapshot(work))
    finally:
        for name in case.creates:
            (work / name).unlink(missing_ok=True)


def test_no_case_says_well_determined(work, capsys):
    # 'no warnings: the calibration is well determined' is never printed for a changed recording,
    # whatever the checks: with --no-checks the reason is a warning
    for name in ("two", "three", "motor", "drift", "range", "shuffled"):
        assert main(["fit", str(work / f"{name}.csv"), "--no-checks"]) == 0
        out, err = capsys.readouterr()
        assert "no warnings" not in out and "refusal rule overridden (checks off): changed:" in out
