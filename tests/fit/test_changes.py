"""Step 9 of the fit (spherecal.fit.changes): the readings in their recorded order, the short-term
noise, the model error in the predicted errors, change points, drift, switching states, stretches on
another ellipsoid; and the parts of a changed recording (spherecal.fit.segments)."""

import numpy as np
import pytest

import spherecal
from spherecal.errors import InputError, InsufficientDataError
from spherecal.fit import changes
from spherecal.fit.segments import fit_segments
from spherecal.quality import Change, Quality
from spherecal.simulate import simulate
from spherecal.simulate_hand import simulate_hand, with_change


def refusal(rec, **kw):
    with pytest.raises(InsufficientDataError) as info:
        spherecal.fit(rec.raw, time=rec.time, **kw)
    return info.value


def test_short_term_noise_is_the_noise_of_a_smooth_trajectory():
    for noise in (0.002, 0.01, 0.04):
        rec = simulate_hand(3000, noise=noise, seed=1)
        cal = spherecal.fit(rec.raw, time=rec.time)
        q = cal.quality
        assert q.readings_ordered is True
        assert q.short_term_noise_percent == pytest.approx(100 * noise, rel=0.1)
        assert q.model_error_percent == 0 and q.changes == ()


def test_a_clean_recording_keeps_its_predicted_errors():
    rec = simulate_hand(2000, seed=2)
    a = spherecal.fit(rec.raw, time=rec.time)
    b = spherecal.fit(rec.raw, time_check=False)
    assert a.quality.predicted_norm_error_percent == b.quality.predicted_norm_error_percent
    assert np.array_equal(a.offset, b.offset) and np.array_equal(a.matrix, b.matrix)
    assert a.quality.segments == ((0, 2000, 0),)


def test_readings_in_random_order_are_not_a_trajectory():
    rec = simulate_hand(2000, seed=3)
    x = rec.raw[np.random.default_rng(0).permutation(2000)]
    q = spherecal.fit(x).quality
    assert q.readings_ordered is False and np.isnan(q.short_term_noise_percent) and q.changes == ()


@pytest.mark.parametrize("seed", range(4))
def test_a_jump_is_found_where_it_is_and_as_large_as_it_is(seed):
    rec = with_change(simulate_hand(3000, seed=seed), "jump", 0.10, at=(0.4,), seed=seed)
    exc = refusal(rec)
    assert exc.reasons == ("changed",) and len(exc.changes) == 1
    c = exc.changes[0]
    # placed within a second: where the device points across the move, the readings cannot say when
    assert c.kind == "offset" and abs(c.index - 1200) <= 50 and c.time == pytest.approx(24.0, abs=1.0)
    assert c.offset_percent == pytest.approx(10.0, abs=1.5)
    assert "--segments auto" in str(exc) and "0:1" in str(exc)


def test_two_changes_three_sessions():
    rec = with_change(simulate_hand(3000, seed=5), "jump", 0.08, at=(1 / 3, 2 / 3), seed=5)
    c = refusal(rec).changes
    assert [ch.kind for ch in c] == ["offset", "offset"]
    assert [ch.index for ch in c] == pytest.approx([1000, 2000], abs=50)


def test_a_drift_is_a_drift():
    rec = with_change(simulate_hand(3000, seed=6), "drift", 0.2, seed=6)
    c = refusal(rec).changes
    assert len(c) == 1 and c[0].kind == "drift" and c[0].offset_percent == pytest.approx(20, abs=3)
    assert (c[0].index, c[0].end_index) == (0, 2999)


@pytest.mark.parametrize("rate, switches", [(1 / 3, 39), (1.0, 119)])
def test_switching_states_are_counted(rate, switches):
    rec = with_change(simulate_hand(3000, seed=7), "switching", 0.07, rate=rate, seed=7)
    c = refusal(rec).changes
    assert len(c) == 1 and c[0].kind == "switching"
    assert c[0].count == pytest.approx(switches, rel=0.2)  # a switch while the states look alike is missed
    assert c[0].offset_percent == pytest.approx(7.0, abs=1.0)


def test_a_range_change_is_a_gain_change():
    rec = with_change(simulate_hand(3000, seed=8, offset=(0.0, 0.0, 0.02)), "gain", 0.25, seed=8)
    c = refusal(rec).changes
    assert len(c) == 1 and c[0].kind == "gain" and c[0].gain_percent == pytest.approx(22, abs=4)


def test_a_remount_far_away_is_a_stretch_on_another_ellipsoid():
    rec = with_change(simulate_hand(3000, seed=9), "remount", 0.1, seed=9)
    c = refusal(rec).changes
    assert [ch.kind for ch in c] == ["ellipsoid"]
    assert {c[0].index, c[0].end_index} <= {0, 1500, None} and c[0].count == 1500


def test_two_sessions_in_random_order_are_two_states():
    rec = with_change(simulate_hand(3000, seed=10), "shuffle", 0.1, seed=10)
    exc = refusal(rec, time=None) if False else None
    with pytest.raises(InsufficientDataError) as info:
        spherecal.fit(rec.raw)
    c = info.value.changes
    assert [ch.kind for ch in c] == ["states"] and c[0].offset_percent == pytest.approx(10, abs=1.5)
    assert "no time order" in str(info.value) and exc is None


def test_small_changes_widen_the_predicted_errors_instead():
    # a 1.5 % jump is below the gate (it moves |calibrated| by less than 1.5 %): the fit goes on, and its
    # predicted errors carry the model error, so the truth of either session stays inside them
    for seed in range(3):
        rec = with_change(simulate_hand(3000, seed=seed), "jump", 0.015, seed=seed)
        cal = spherecal.fit(rec.raw, time=rec.time)
        q = cal.quality
        assert q.changes == () and q.model_error_percent > 0.1
        worst = 100 * max(rec.error(cal)["rms"])
        assert worst <= 2 * q.predicted_norm_error_percent


def test_a_drift_the_covariates_explain_is_not_a_change():
    from spherecal.fit.covariates import fit_covariates

    rec = simulate_hand(3000, seed=12)
    temperature = np.linspace(10.0, 40.0, 3000)
    per_degree = np.array([0.4, -0.2, 0.1])  # uT per degree: 12 uT over the recording
    raw = rec.raw + np.outer(temperature, per_degree)
    with pytest.raises(InsufficientDataError, match="drift"):
        spherecal.fit(raw, time=rec.time)
    cal = fit_covariates(raw, {"temperature": temperature}, time=rec.time)
    assert cal.quality.changes == () and cal.quality.readings_ordered
    assert np.allclose(cal.offset_terms["temperature"], per_degree, atol=0.02)


def test_the_gyro_aided_fit_is_examined_in_time():
    from spherecal.fit.gyro import fit_gyro
    from spherecal.simulate import simulate_vehicle

    veh = simulate_vehicle("sphere", seconds=60, fs=50, seed=1)
    cal = fit_gyro(veh.raw, veh.gyro, veh.time)
    assert cal.quality.readings_ordered is True and cal.quality.changes == ()
    raw = veh.raw.copy()
    raw[1500:] += 0.15 * veh.truth.field * np.array([0.0, 0.6, 0.8])
    with pytest.raises(InsufficientDataError, match="changed"):
        fit_gyro(raw, veh.gyro, veh.time)


def test_a_streamed_recording_is_examined_on_its_sample():
    from spherecal.fit.stream import fit_stream

    rec = with_change(simulate_hand(20000, seed=13), "jump", 0.1, seed=13)
    blocks = lambda: (rec.raw[i:i + 3000] for i in range(0, 20000, 3000))  # noqa: E731
    with pytest.raises(InsufficientDataError, match="changed") as info:
        fit_stream(blocks)
    c = info.value.changes[0]
    assert abs(c.index - 10000) < 1000  # a uniform sample of 4000 readings: the change within a few of them
    q = fit_stream(lambda: (simulate_hand(20000, seed=14).raw[i:i + 3000] for i in range(0, 20000, 3000))).quality
    assert q.changes == ()


def test_change_round_trips_through_json():
    rec = with_change(simulate_hand(3000, seed=15), "jump", 0.1, seed=15)
    cal = spherecal.fit(rec.raw, time=rec.time, checks=False)
    back = Quality.from_dict(cal.quality.to_dict())
    assert back.changes == cal.quality.changes and back.segments == cal.quality.segments
    d = cal.quality.changes[0].to_dict()
    assert Change.from_dict(d) == cal.quality.changes[0] and d["kind"] == "offset"


def test_rows_and_times_are_the_recording_s():
    rec = with_change(simulate_hand(3000, seed=16), "jump", 0.1, seed=16)
    part = slice(1000, 3000)
    with pytest.raises(InsufficientDataError) as info:
        spherecal.fit(rec.raw[part], time=rec.time[part], rows=np.arange(1000, 3000))
    assert info.value.changes[0].index == pytest.approx(1500, abs=50)
    with pytest.raises(InputError, match="rows: expected one integer row number per reading"):
        spherecal.fit(rec.raw, rows=np.arange(10))
    with pytest.raises(InputError, match="time: expected one time stamp per reading"):
        spherecal.fit(rec.raw, time=np.arange(10.0))


def test_fit_segments_fits_each_part_and_each_state():
    rec = with_change(simulate_hand(3000, seed=17), "jump", 0.1, seed=17)
    r = fit_segments(rec.raw, time=rec.time)
    (a,), (b,) = (p.stretches for p in r.parts)
    assert a[0] == 0 and b[1] == 3000 and a[1] == pytest.approx(1500, abs=50) and b[0] == pytest.approx(1500, abs=50)
    for p, truth in zip(r.parts, rec.truths):
        assert p.calibration.quality.changes == ()
        assert rec.error(p.calibration)["rms"][rec.truths.index(truth)] < 0.002
    sw = with_change(simulate_hand(3000, seed=18), "switching", 0.07, rate=1 / 3, seed=18)
    r = fit_segments(sw.raw, time=sw.time)
    assert len(r.parts) == 2 and all(len(p.stretches) == 20 for p in r.parts)
    for p in r.parts:  # each state's calibration describes that state
        assert min(sw.error(p.calibration)["rms"]) < 0.002
    one = fit_segments(simulate_hand(2000, seed=19).raw)
    assert len(one.parts) == 1 and one.changes == ()


def test_examine_alone():
    rec = with_change(simulate_hand(3000, seed=20), "jump", 0.1, seed=20)
    t0 = rec.truths[0]
    tc = changes.examine(rec.raw, t0.offset, t0.matrix, t0.field, time=rec.time)
    assert tc.ordered and [c.kind for c in tc.changes] in (["offset"], ["ellipsoid"])
    assert tc.segments[0][:2] == (0, pytest.approx(1500, abs=50))
    assert changes.examine(rec.raw[:5], t0.offset, t0.matrix, t0.field).checked is False


def test_still_device_and_iid_clouds_raise_no_alarm():
    for seed in range(5):
        sim = simulate(1000, noise=0.01, coverage=("full", "hemisphere", "cap", "band", "full")[seed], seed=seed)
        assert spherecal.fit(sim.raw).quality.changes == ()


def test_the_baseline_methods_are_examined_too():
    rec = with_change(simulate_hand(3000, seed=21), "jump", 0.1, seed=21)
    for method in ("geometric", "algebraic", "li-griffiths"):
        with pytest.raises(InsufficientDataError, match="changed"):
            spherecal.fit(rec.raw, method=method)


def test_a_state_the_robust_fit_sets_aside_is_still_a_state():
    # switching by half the field: the screen keeps one state and sets the other aside (48 %); its
    # runs, on an ellipsoid of their own, are the second state
    for seed in range(3):
        rec = with_change(simulate_hand(3000, seed=seed), "switching", 0.5, seed=seed)
        c = refusal(rec).changes
        assert [ch.kind for ch in c] == ["switching"] and c[0].count == pytest.approx(39, abs=4)


def test_a_slow_logger_keeps_its_order():
    # 5 readings a second: no smooth trajectory (the device turns 30 deg between readings), but the
    # residuals keep their order in time (lag-1 autocorrelation), so a drift is still found
    rec = with_change(simulate_hand(3000, fs=5, seed=1), "drift", 0.2, seed=1)
    c = refusal(rec).changes
    assert c and c[0].kind == "drift"
    clean = simulate_hand(3000, fs=5, seed=1)
    assert spherecal.fit(clean.raw, time=clean.time).quality.changes == ()


def test_streamed_rows_count_every_row():
    from spherecal.fit.stream import fit_stream

    rec = with_change(simulate_hand(20000, seed=22), "jump", 0.1, at=(0.6,), seed=22)
    raw = rec.raw.copy()
    raw[:5000] = np.nan  # rows a logger left empty: the reported rows are still the file's
    with pytest.raises(InsufficientDataError) as info:
        fit_stream(lambda: (raw[i:i + 3000] for i in range(0, 20000, 3000)))
    assert abs(info.value.changes[0].index - 12000) < 1000
