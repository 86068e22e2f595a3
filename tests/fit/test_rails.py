"""Readings the sensor did not measure (spherecal.fit.rails): rails of an axis, a stuck logger."""

import numpy as np
import pytest

import spherecal
from spherecal.fit.rails import rails, repeated_runs
from spherecal.simulate import simulate
from spherecal.simulate_hand import simulate_hand, with_change


def test_a_clipped_axis_is_a_rail_and_a_free_cloud_has_none():
    rec = simulate_hand(3000, seed=1, counts_per_unit=30.0)
    assert rails(rec.raw)[1] == ()
    assert rails(simulate(2000, seed=2).raw)[1] == ()
    x = rec.raw.copy()
    top = np.quantile(x[:, 0], 0.9)
    x[:, 0] = np.minimum(x[:, 0], top)
    at, found = rails(x)
    assert [(r.axis, r.end, r.value) for r in found] == [("X", "max", top)]
    assert at.sum() == np.count_nonzero(rec.raw[:, 0] >= top)


def test_a_still_pose_near_the_top_is_no_rail():
    # an accelerometer held with X up: its readings sit near the axis's maximum, with noise of a few
    # counts; its largest value appears a few times, as many as the values just below it
    rng = np.random.default_rng(3)
    poses = np.repeat(np.array([[16384, 0, 0], [0, 16384, 0], [0, 0, 16384], [-16384, 0, 0], [0, -16384, 0],
                                [0, 0, -16384]]), 400, axis=0)
    x = np.round((poses + rng.normal(scale=8, size=poses.shape)) / 4) * 4  # counts in steps of 4
    assert rails(x)[1] == ()


def test_an_int16_limit_held_by_a_few_readings_is_a_rail():
    x = simulate_hand(1000, seed=4, counts_per_unit=400.0).raw
    x[[10, 500, 900], 2] = 32767
    at, found = rails(x)
    assert [(r.axis, r.value, r.count) for r in found] == [("Z", 32767.0, 3)] and at.sum() == 3


def test_a_stuck_logger_counts_once_and_a_slow_sensor_is_normal():
    x = simulate_hand(1000, seed=5).raw
    stuck = np.concatenate([x[:500], np.repeat(x[500:501], 5000, axis=0), x[501:]])
    keep, info = repeated_runs(stuck)
    assert info["rows"] == 4999 and info["longest"] == (500, 5000) and keep.sum() == 1000
    slow = np.repeat(x, 4, axis=0)  # a sensor read four times per sample
    assert repeated_runs(slow)[1] is None


def test_the_fit_sets_rails_aside_and_counts_them():
    rec = with_change(simulate_hand(3000, seed=6), "clip", 0.1, axes=1)
    cal = spherecal.fit(rec.raw)
    q = cal.quality
    assert q.n_saturated == pytest.approx(300, abs=5) and q.saturated[0]["axis"] == "X"
    assert len(q.saturated_rows) == q.n_saturated
    assert max(rec.error(cal)["rms"]) < 0.001  # the clipped readings did not bend it
    assert any("at the limit of an axis" in w for w in q.warnings)


def test_a_slow_sensor_is_fitted_with_the_uncertainty_of_its_distinct_readings():
    rec = simulate_hand(1500, seed=7)
    once = spherecal.fit(rec.raw)
    four = spherecal.fit(np.repeat(rec.raw, 4, axis=0))
    assert four.quality.n_repeated == 0
    assert np.allclose(four.offset, once.offset, atol=1e-6 * once.field)
    # four copies carry the information of one: the predicted error is not halved
    assert four.quality.predicted_norm_error_percent == pytest.approx(once.quality.predicted_norm_error_percent, rel=0.35)


def test_more_than_a_fifth_at_rails_is_refused():
    rec = with_change(simulate_hand(3000, seed=8), "clip", 0.3, axes=1)
    with pytest.raises(spherecal.InsufficientDataError, match=r"saturated: 30 % of the readings .*X at"):
        spherecal.fit(rec.raw)
    cal = spherecal.fit(rec.raw, checks=False)
    assert any("refusal rule overridden (checks off): saturated" in w for w in cal.quality.warnings)


def test_the_baseline_keeps_its_readings():
    rec = with_change(simulate_hand(3000, seed=9), "clip", 0.1, axes=1)
    assert spherecal.fit(rec.raw, method="geometric", checks=False).quality.n_saturated == 0


def test_coarse_counts_and_quiet_poses_are_no_rails():
    # a few counts per field: the extreme values repeat because there are few values, not because they
    # are a rail (the band short of an extreme spans 3 steps of the converter)
    for cpu in (10, 15, 30):
        assert rails(simulate_hand(3000, counts_per_unit=cpu, seed=1).raw)[1] == ()
    # poses held still with less than a count of noise: a pose at the top of an axis does not move on
    # the other axes, as a clipped turning device does
    for seed in range(3):
        s = simulate(1200, coverage="poses", n_poses=12, counts_per_unit=256, noise=0.1 / 256, seed=seed)
        assert rails(s.raw)[1] == ()


def test_a_streamed_recording_sets_its_rails_aside():
    from spherecal.fit.stream import fit_stream

    rec = with_change(simulate_hand(20000, seed=3), "clip", 0.1, axes=1)
    cal = fit_stream(lambda: (rec.raw[i:i + 3000] for i in range(0, 20000, 3000)))
    q = cal.quality
    assert q.n_saturated == 2000 and q.saturated[0]["count"] == 2000 and len(q.saturated_rows) == 2000
    assert q.n_samples == 20000 and q.n_dropped == 0
    assert max(rec.error(cal)["rms"]) < 0.001
    heavy = with_change(simulate_hand(20000, seed=3), "clip", 0.3, axes=1)
    with pytest.raises(spherecal.InsufficientDataError, match="saturated: 30 %"):
        fit_stream(lambda: (heavy.raw[i:i + 3000] for i in range(0, 20000, 3000)))
