"""The live session on its own: lines in, readings per sensor, controls, fits and saving."""

import time

import numpy as np
import pytest

import spherecal
from spherecal.live.session import LiveSession
from spherecal.simulate import simulate, simulate_pair


def raw_line(a, m):
    a = np.round(np.asarray(a) * 8192).astype(int)
    m = np.round(np.asarray(m) * 10).astype(int)
    return f"Raw:{a[0]},{a[1]},{a[2]},0,0,0,{m[0]},{m[1]},{m[2]}"


def test_motioncal_lines_feed_both_sensors_and_chatter_is_counted():
    sim = simulate_pair(n_poses=6, per_pose=20, seed=1)
    s = LiveSession()
    s.feed_line("MotionCal boot")
    s.feed_line("Raw:1,2")  # a line cut short by a reset
    for a, m in zip(sim.acc_raw, sim.mag_raw):
        s.feed_line(raw_line(a, m))
    assert set(s.sensors) == {"accelerometer", "magnetometer"}
    n = len(sim.acc_raw)
    assert s.sensors["accelerometer"].n == n and s.sensors["magnetometer"].n == n
    assert s.counts["chatter"] == 2 and s.counts["records"] == n
    acc = s.sensors["accelerometer"].view()[0]
    assert np.allclose(acc, np.round(sim.acc_raw * 8192) / 8192)  # in g
    mag = s.sensors["magnetometer"].view()[0]
    assert np.allclose(mag, np.round(sim.mag_raw * 10) / 10)  # in uT


def test_pause_clear_and_drop():
    s = LiveSession(sensor="magnetometer")
    t0 = 1000.0
    for k in range(100):
        s.feed_line(f"{k},{k + 1},{k + 2}", arrival=t0 + k)
    s.set_paused(True)
    s.feed_line("1,2,3")
    assert s.sensors["magnetometer"].n == 100 and s.counts["paused_dropped"] == 1
    s.set_paused(False)
    # drop the readings of the last 10 s (clock: the arrival times given above, now = t0 + 99 + 1)
    real = time.time
    try:
        time.time = lambda: t0 + 100.0
        s.drop_last(10)
    finally:
        time.time = real
    assert s.sensors["magnetometer"].n == 90
    assert np.allclose(s.sensors["magnetometer"].view()[0][-1], [89, 90, 91])
    v = s.version
    s.clear()
    assert s.sensors == {} and s.version == v + 1


def test_refit_final_equals_fit_and_save_stays_in_the_folder(tmp_path):
    sim = simulate(1500, offset=(0.4, -0.2, 0.3), scale=(1.1, 0.9, 1.0), noise=0.004, seed=4)
    s = LiveSession(sensor="magnetometer", folder=tmp_path / "session")
    for p in sim.raw:
        s.feed_line(",".join(f"{v:.9g}" for v in p))
    s.refit(final=True)
    d = s.sensors["magnetometer"]
    x = d.view()[0]
    ref = spherecal.fit(x, sensor="magnetometer")
    assert d.fit_final and d.fit_n == len(x)
    assert np.allclose(d.cal.offset, ref.offset, rtol=1e-12, atol=1e-12)
    assert np.allclose(d.cal.matrix, ref.matrix, rtol=1e-12, atol=1e-12)
    out = s.save()
    files = sorted(p.name for p in (tmp_path / "session").iterdir())
    assert files == sorted(out["files"]) and len(files) == 2
    assert all(f.endswith(("-magnetometer.csv", "-magnetometer.json")) for f in files)
    back = spherecal.Calibration.load(tmp_path / "session" / next(f for f in files if f.endswith(".json")))
    assert np.allclose(back.offset, d.cal.offset)
    saved = np.loadtxt(tmp_path / "session" / next(f for f in files if f.endswith(".csv")), delimiter=",", skiprows=1)
    assert np.allclose(saved[:, 1:], x, atol=1e-6)


def test_a_fit_error_is_reported_not_raised():
    s = LiveSession(sensor="magnetometer")
    for _ in range(50):  # every reading the same: nothing to fit
        s.feed_line("1,2,3")
    s.refit()
    d = s.sensors["magnetometer"]
    assert d.cal is None and d.fit_error


def test_a_refusal_names_no_fit():
    s = LiveSession(sensor="magnetometer")
    for _ in range(50):
        s.feed_line("1,2,3")
    s.refit(final=True)
    d = s.sensors["magnetometer"]
    assert d.cal is None and "the same" in d.fit_error and d.fit_kind == ""


def test_a_final_fit_of_too_few_readings_says_so():
    """Collecting readings is the state while they arrive; once the source is done and the final fit
    ran on fewer than 20, the error says how many there are and what to do."""
    s = LiveSession(sensor="magnetometer")
    for line in ("1,2,3", "2,3,1", "3,1,2"):
        s.feed_line(line)
    s.refit()
    d = s.sensors["magnetometer"]
    assert d.cal is None and d.fit_error == "collecting readings" and d.fit_kind == ""
    s.refit(final=True)
    assert d.cal is None and d.fit_final and d.fit_kind == ""
    assert d.fit_error == "only 3 readings; a fit needs at least 20: record longer while rotating the device"


def test_save_without_a_folder_is_an_error():
    s = LiveSession()
    with pytest.raises(spherecal.errors.SpherecalError):
        s.save()


def test_serial_source_survives_a_pulled_cable(monkeypatch):
    """The port fails mid-line (cable pulled), cannot be opened for a while, then comes back."""
    serial = pytest.importorskip("serial")
    from spherecal.live import sources

    chunks = [[b"1,2,3\r\n4,5,", serial.SerialException("device reports readiness to read but returned no data")],
              [b"7,8,9\r\n10,11,12\r\n"]]
    opened = []

    class FakePort:
        def __init__(self, name, baud, timeout=None):
            if len(opened) in (1, 2):  # absent for two attempts after the first open
                opened.append("absent")
                raise serial.SerialException(f"could not open port {name}")
            opened.append("open")
            self.script = list(chunks.pop(0)) if chunks else []

        @property
        def in_waiting(self):
            return 64

        def read(self, n):
            if not self.script:
                src.stop.set()
                return b""
            item = self.script.pop(0)
            if isinstance(item, Exception):
                raise item
            return item

        def close(self):
            pass

    monkeypatch.setattr(serial, "Serial", FakePort)
    monkeypatch.setattr(sources.time, "sleep", lambda s: None)
    src = sources.SerialSource("/dev/ttyFAKE", 115200)
    src_session = LiveSession(sensor="magnetometer")
    src._reader(src_session)
    x = src_session.sensors["magnetometer"].view()[0]
    # the line cut by the pull ("4,5,") is not glued onto the first line after the reconnection
    assert x.tolist() == [[1, 2, 3], [7, 8, 9], [10, 11, 12]]
    assert opened == ["open", "absent", "absent", "open"]
    assert src_session.source_state == "connected"


def test_a_fit_lost_with_its_process_is_tried_again():
    from spherecal import fit, simulate
    from spherecal.live.session import LOST_RETRIES
    from spherecal.live.worker import WorkerLost

    calls = []

    def dying(times):
        def fitter(x, sensor, kw):
            calls.append(len(x))
            if len(calls) <= times:
                raise WorkerLost("the fitting process stopped (killed or out of memory)")
            return fit(x, sensor=sensor, **kw)
        return fitter

    x = simulate.simulate(300, seed=3).raw
    s = LiveSession(sensor="magnetometer", fitter=dying(1))
    for v in x:
        s.feed_line("%.6f,%.6f,%.6f" % tuple(v))
    assert s.refit(final=True) is True  # lost: to be tried again
    assert s.sensors["magnetometer"].cal is None and s.sensors["magnetometer"].fit_kind == ""
    assert s.refit(final=True) is False
    assert s.sensors["magnetometer"].cal is not None and s.sensors["magnetometer"].fit_final
    # a fit that kills its process every time is given up after LOST_RETRIES tries, and says so
    calls.clear()
    s = LiveSession(sensor="magnetometer", fitter=dying(100))
    for v in x:
        s.feed_line("%.6f,%.6f,%.6f" % tuple(v))
    results = [s.refit(final=True) for _ in range(LOST_RETRIES + 2)]
    assert results == [True] * LOST_RETRIES + [False, False]
    assert len(calls) == LOST_RETRIES + 1
    assert "not tried again" in s.sensors["magnetometer"].fit_error


def test_a_changed_sensor_is_timed_and_the_readings_since_it_kept():
    # a board remounted half-way through a live session: the preview says when the offset moved, the
    # final fit refuses it as 'changed', and keeping the readings since the change fits the board as it is
    from spherecal.simulate_hand import simulate_hand, with_change

    rec = with_change(simulate_hand(3000, seed=3), "jump", 0.1)
    s = LiveSession(sensor="magnetometer")
    t0 = s.t0 = 1_700_000_000.0  # the session's clock starts with the first reading
    for k, r in enumerate(rec.raw):
        s.feed_line(",".join(f"{v:.5f}" for v in r), arrival=t0 + k / 50)
    s.refit()
    d = s.sensors["magnetometer"]
    ch = d.cal.quality.changes
    assert len(ch) == 1 and ch[0].kind == "offset" and ch[0].index == pytest.approx(1500, abs=50)
    assert ch[0].time == pytest.approx(30.0, abs=1.0)  # seconds since the session started
    assert any(w.startswith("refusal rule overridden (checks off): changed:") for w in d.cal.quality.warnings)
    s.refit(final=True)
    assert d.cal is None and "changed:" in d.fit_error
    # the page keeps from the first reading of the last stationary stretch (past where the change could be)
    assert s.keep_since("magnetometer", t0 + d.fit_segments[-1][0] / 50) == 3000 - d.fit_segments[-1][0]
    s.refit(final=True)
    assert d.cal is not None and not d.cal.quality.changes
    assert max(rec.error(d.cal)["rms"][1:]) < 0.002  # the board as it is now (after the change)


def test_a_fit_of_readings_dropped_meanwhile_is_not_shown():
    # the readings are kept since a change while a fit of all of them runs: that fit is of readings
    # the session no longer holds, so it is not stored; the next refit fits the kept ones
    from spherecal.simulate_hand import simulate_hand

    rec = simulate_hand(1000, seed=4)
    holder = {}

    def fitter(x, name, kw):
        if not holder:
            holder["kept"] = s.keep_since(name, s.t0 + 10.0)  # during the fit, as a click on the page
        return spherecal.fit(x, sensor=name, **kw)

    s = LiveSession(sensor="magnetometer", fitter=fitter)
    s.t0 = 1_700_000_000.0
    for k, r in enumerate(rec.raw):
        s.feed_line(",".join(f"{v:.5f}" for v in r), arrival=s.t0 + k / 50)
    s.refit()
    d = s.sensors["magnetometer"]
    assert holder["kept"] == 500 and d.cal is None and d.n == 500
    s.refit()
    assert d.cal is not None and d.fit_n == 500
