"""The live page's fits run in a worker process: same results as in the thread, refusals raised
the same way, a killed worker reported and replaced."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from spherecal import fit, simulate
from spherecal.errors import InsufficientDataError, SpherecalError
from spherecal.live.server import _fit_payload
from spherecal.live.session import LiveSession
from spherecal.live.worker import FitProcess


@pytest.fixture
def worker():
    w = FitProcess()
    yield w
    w.close()


def test_same_fit_as_in_process(worker):
    x = simulate.simulate(600, field=50.0, offset=(0.3, -0.2, 0.5), scale=(1.1, 0.9, 1.0), seed=4).raw
    here = fit(x, sensor="magnetometer")
    there = worker(x, "magnetometer", {})
    assert there.model == here.model
    np.testing.assert_array_equal(there.offset, here.offset)
    np.testing.assert_array_equal(there.matrix, here.matrix)
    assert there.quality.to_dict() == here.quality.to_dict()


def test_refusal_and_killed_worker(worker):
    with pytest.raises(InsufficientDataError, match="all 50 readings are the same"):
        worker(np.tile([1.0, 2.0, 3.0], (50, 1)), "magnetometer", {})
    pid = next(iter(worker._executor()._processes))
    os.kill(pid, signal.SIGKILL)
    x = simulate.simulate(300, seed=1).raw
    with pytest.raises(SpherecalError, match="fitting process stopped"):
        worker(x, "magnetometer", {})
    assert worker(x, "magnetometer", {}).field == pytest.approx(1.0, rel=1e-2)  # a new worker took over


def test_session_uses_the_fitter():
    seen = []

    def fitter(x, sensor, kw):
        seen.append((len(x), sensor, kw.get("checks")))
        return fit(x, sensor=sensor, **kw)

    s = LiveSession(sensor="magnetometer", fitter=fitter)
    for v in simulate.simulate(200, seed=2).raw:
        s.feed_line("%.6f,%.6f,%.6f" % tuple(v))
    s.refit()
    assert seen == [(200, "magnetometer", False)]
    assert s.sensors["magnetometer"].cal is not None


def test_worker_ends_with_its_parent(tmp_path):
    """A killed server leaves no fitting process behind."""
    import subprocess
    import sys
    import time

    script = tmp_path / "server.py"
    script.write_text("import time\nfrom spherecal import simulate\nfrom spherecal.live.worker import FitProcess\n"
                      "if __name__ == '__main__':\n    w = FitProcess()\n    w(simulate.simulate(100).raw, 'magnetometer', {})\n"
                      "    print(next(iter(w._pool._processes)), flush=True)\n    time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    proc.kill()
    proc.wait()
    for _ in range(100):
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the fitting process outlived its parent by 10 s")


def _alive(pid):
    """Whether ``pid`` runs (a zombie has ended: only its parent has not reaped it yet)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):  # gone, or reaped while being read
        return False


def test_sigint_leaves_the_worker_quiet_and_working(worker, capfd):
    """Ctrl-C in a terminal reaches every process of the group: the worker ignores it (the server
    stops it), instead of dying with a KeyboardInterrupt traceback."""
    x = simulate.simulate(300, seed=1).raw
    # as in a terminal: SIGINT handled here (a test run in the background ignores it, and so would the
    # worker started from it, whatever its initialiser does)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        worker(x, "magnetometer", {})
    finally:
        signal.signal(signal.SIGINT, before)
    pid = next(iter(worker._executor()._processes))
    os.kill(pid, signal.SIGINT)
    time.sleep(0.5)
    assert worker(x, "magnetometer", {}).field == pytest.approx(1.0, rel=1e-2)
    assert next(iter(worker._executor()._processes)) == pid  # the same worker, not a replacement
    assert "KeyboardInterrupt" not in capfd.readouterr().err


def test_close_ends_a_running_fit_at_once(capfd, monkeypatch):
    """Stopping the server never waits for a fit: close() ends the worker, the call waiting on it
    raises a SpherecalError (no BrokenProcessPool, nothing printed), later calls raise too."""
    # a fit that lasts: 3 x 10^6 readings all refined, on the numpy path (the worker inherits the
    # environment): about 7 s here (1.4 s per 10^6 with the compiled kernels)
    monkeypatch.setenv("SPHERECAL_NO_KERNELS", "1")
    w = FitProcess()
    x = simulate.simulate(3_000_000, field=50.0, offset=(0.3, -0.2, 0.5), scale=(1.1, 0.9, 1.0), seed=4).raw
    box = {}

    def call():
        try:
            box["cal"] = w(x, "magnetometer", {"max_refine": len(x)})
        except BaseException as exc:  # noqa: BLE001 - the test looks at what was raised
            box["exc"] = exc

    th = threading.Thread(target=call)
    th.start()
    try:
        for _ in range(100):  # the fit is running once the worker exists and has the readings
            if w._pool is not None and w._pool._processes:
                break
            time.sleep(0.05)
        pid = next(iter(w._pool._processes))
        time.sleep(1.5)
        t0 = time.perf_counter()
        w.close()
        th.join(timeout=3.0)
        waited = time.perf_counter() - t0
        assert not th.is_alive(), "close() left the running fit going"
        assert "cal" not in box
        assert type(box["exc"]) is SpherecalError and "stopped" in str(box["exc"]), box
        for _ in range(30):
            if not _alive(pid):
                break
            time.sleep(0.1)
        assert not _alive(pid)
        assert waited < 3.0
        with pytest.raises(SpherecalError, match="stopped"):
            w(x[:300], "magnetometer", {})
        assert w._pool is None  # no new worker was started
        assert capfd.readouterr().err == ""
    finally:
        w.close()
        th.join(timeout=30)


def test_a_killed_worker_names_no_fit():
    """After the worker was killed, the state carries the error and no fit kind: no calibration
    exists, the page must not say "full fit of all N readings"."""
    w = FitProcess()
    try:
        s = LiveSession(sensor="magnetometer", fitter=w)
        for v in simulate.simulate(200, seed=2).raw:
            s.feed_line("%.6f,%.6f,%.6f" % tuple(v))
        s.refit()
        d = s.sensors["magnetometer"]
        assert d.cal is not None and d.fit_kind == "full fit of all 200 readings"
        os.kill(next(iter(w._executor()._processes)), signal.SIGKILL)
        s.feed_line("0.1,0.2,0.9")
        s.refit()
        assert d.cal is None and "fitting process stopped" in d.fit_error
        assert d.fit_kind == ""
        assert _fit_payload(d)["fit_kind"] == "" and "offset" not in _fit_payload(d)
    finally:
        w.close()
