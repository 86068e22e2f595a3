"""The live page end to end in headless Chromium, its security, and the serial path through a pty."""

import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

import spherecal
from spherecal.live.server import parse_protocol_line, protocol_line
from tests.conftest import BUNDLED, ROOT
from tests.pty_player import play

pytest.importorskip("aiohttp")
ARTIFACTS = ROOT / "test-artifacts"
QMC = BUNDLED / "qmc5883l_noisy.csv"


def start_live(*args, cwd=None):
    p = subprocess.Popen([sys.executable, "-m", "spherecal", "live", "--no-browser", *map(str, args)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
    line = p.stdout.readline()
    m = re.search(r"(http://127\.0\.0\.1:(\d+)/)\?token=(\S+)", line)
    assert m, (line, p.stderr.read() if p.poll() is not None else "")
    return p, m.group(1), m.group(3)


def get(url, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def state(base, token):
    return json.loads(get(f"{base}api/state?token={token}")[1])


def wait(cond, timeout=90, step=0.25):
    t = time.time()
    while time.time() - t < timeout:
        v = cond()
        if v:
            return v
        time.sleep(step)
    raise AssertionError("timed out")


@pytest.fixture(scope="module")
def cli_fit():
    r = subprocess.run([sys.executable, "-m", "spherecal", "fit", str(QMC), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_live_replay_end_to_end(browser, tmp_path, cli_fit):
    ARTIFACTS.mkdir(exist_ok=True)
    proc, base, token = start_live("--replay", QMC, "--rate", "2500", "--session-dir", tmp_path / "sessions")
    try:
        page = browser.new_page(viewport={"width": 1300, "height": 1000})
        errors, outside = [], []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        local = (base, "data:", "blob:", base.replace("http", "ws"))
        page.on("request", lambda r: outside.append(r.url) if not r.url.startswith(local) else None)
        page.goto(f"{base}?token={token}")
        page.wait_for_selector("#sensor-magnetometer", timeout=30000)
        page.screenshot(path=str(ARTIFACTS / "live-1-start.png"))
        wait(lambda: state(base, token)["sensors"]["magnetometer"]["n"] > 10000)
        page.wait_for_selector("#cov-magnetometer", timeout=30000)  # a fit is shown
        page.wait_for_function("() => (document.getElementById('raw-magnetometer').dataset.title || '')"
                               ".includes('fitted ellipsoid')", timeout=30000)  # ... and drawn
        # the 3-D views hold drawn pixels: the cloud's colour, on both canvases
        for cid, rgb in (("raw-magnetometer", (0x1f, 0x3a, 0x60)), ("cal-magnetometer", (0xd1, 0x49, 0x5b))):
            share = page.evaluate("""([id, rgb]) => { const c = document.getElementById(id), d = c.getContext('2d')
                .getImageData(0, 0, c.width, c.height).data; let k = 0;
                for (let i = 0; i < d.length; i += 4)
                  if (Math.abs(d[i] - rgb[0]) + Math.abs(d[i+1] - rgb[1]) + Math.abs(d[i+2] - rgb[2]) < 200
                    && d[i] + d[i+1] + d[i+2] < 600) k++;
                return k / (d.length / 4); }""", [cid, list(rgb)])
            assert share > 0.02, (cid, share)
        page.screenshot(path=str(ARTIFACTS / "live-2-half.png"))
        # coverage reaches the recording's value and the final fit is shown
        page.wait_for_function("() => document.querySelector('#sensor-magnetometer .n').textContent.includes('final fit')",
                               timeout=90000)
        time.sleep(0.5)
        page.screenshot(path=str(ARTIFACTS / "live-3-end.png"), full_page=True)
        cov = page.text_content("#cov-magnetometer")
        assert cov.startswith(f"{cli_fit['quality']['coverage_percent']:.3g}")
        vals = page.eval_on_selector("#c-magnetometer", "t => [...t.querySelectorAll('td.num')].map(c => +c.dataset.value)")
        expected = [*cli_fit["offset"], *np.ravel(cli_fit["matrix"]), cli_fit["field"]]
        assert np.allclose(vals, expected, rtol=1e-9, atol=0)  # the same calibration as `spherecal fit`
        # save, and find the files
        page.click("#save")
        page.wait_for_function("() => document.getElementById('msg').textContent.startsWith('saved')", timeout=30000)
        files = sorted(os.listdir(tmp_path / "sessions"))
        assert any(f.endswith("-magnetometer.csv") for f in files) and any(f.endswith("-magnetometer.json") for f in files)
        saved = np.loadtxt(tmp_path / "sessions" / next(f for f in files if f.endswith(".csv")), delimiter=",", skiprows=1)
        assert len(saved) == 22743
        # reload the tab: the session is intact
        n_before = page.text_content("#sensor-magnetometer .n")
        page.reload()
        page.wait_for_function("() => document.querySelector('#sensor-magnetometer .n') && "
                               "document.querySelector('#sensor-magnetometer .n').textContent.includes('final fit')",
                               timeout=30000)
        assert page.text_content("#sensor-magnetometer .n") == n_before
        vals2 = page.eval_on_selector("#c-magnetometer", "t => [...t.querySelectorAll('td.num')].map(c => +c.dataset.value)")
        assert vals2 == vals
        # a download in another ecosystem's format
        st, body = get(f"{base}api/export?token={token}&sensor=magnetometer&format=c")
        assert st == 200 and b"spherecal_matrix[3][3]" in body
        # this sensor's readings are counts: PX4's limits (in gauss) cannot be judged, and the file says so
        st, body = get(f"{base}api/export?token={token}&sensor=magnetometer&format=px4")
        assert st == 200 and b"CAL_MAG0_XOFF" in body and b"limits (spherecal.export.limits) were not checked" in body
        page.select_option("#fmt", "px4")
        page.click("#download")  # fetched, saved as a file, and its warnings said
        page.wait_for_function("() => document.getElementById('msg').textContent.includes('were not checked')",
                               timeout=10000)
        assert errors == [] and outside == []
        page.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_security(tmp_path):
    proc, base, token = start_live("--replay", QMC, "--rate", "500", "--session-dir", tmp_path)
    try:
        assert get(base)[0] == 403
        assert get(f"{base}api/state")[0] == 403
        assert get(f"{base}api/state?token=wrong")[0] == 403
        assert get(f"{base}api/state?token={token}")[0] == 200
        assert get(f"{base}api/state?token={token}", {"Origin": "http://evil.example"})[0] == 403
        port = base.rsplit(":", 1)[1].rstrip("/")
        assert get(f"{base}api/state?token={token}", {"Host": f"evil.example:{port}"})[0] == 403
        assert get(f"{base}api/export?token={token}&format=../../etc/passwd")[0] == 400
        assert get(f"{base}../../etc/passwd?token={token}")[0] in (403, 404)
        # the WebSocket needs the token too
        import asyncio

        import aiohttp

        async def ws_try(url):
            async with aiohttp.ClientSession() as s:
                try:
                    async with s.ws_connect(url):
                        return "open"
                except aiohttp.WSServerHandshakeError as e:
                    return e.status

        def run_in_thread(coro):  # the browser fixture's loop may own this thread
            box = {}
            th = threading.Thread(target=lambda: box.setdefault("v", asyncio.run(coro)))
            th.start()
            th.join(timeout=30)
            return box.get("v")

        assert run_in_thread(ws_try(f"{base.replace('http', 'ws')}ws")) == 403
        assert run_in_thread(ws_try(f"{base.replace('http', 'ws')}ws?token={token}")) == "open"
        # only loopback: nothing listens on the other interfaces
        out = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout if os.path.exists("/usr/bin/ss") or \
            os.path.exists("/bin/ss") else ""
        for ln in out.splitlines():
            if f":{port} " in ln:
                assert "127.0.0.1:" in ln
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_protocol_line_round_trip():
    from spherecal import Calibration

    c = Calibration([1.5, -2, 3], [[1.1, 0.01, 0], [0.01, 0.9, 0], [0, 0, 1.0]], 48.5)
    line = protocol_line(c, "magnetometer")
    assert line.startswith("$SPHERECAL,M,") and line.endswith("\n")
    s, o, M, F = parse_protocol_line(line)
    assert s == "M" and np.allclose(o, c.offset) and np.allclose(M, c.matrix) and F == pytest.approx(48.5)
    with pytest.raises(ValueError, match="checksum"):
        parse_protocol_line(line.replace("M,1.5", "M,1.6"))


def test_serial_path_with_garbage_split_lines_a_pause_and_send(tmp_path):
    pytest.importorskip("serial")
    import tty

    x = spherecal_read(QMC)[3000:4500]
    lines = ["boot v1", "\x00\x7f garbage", "1,2"]
    for k, r in enumerate(x):
        lines.append(",".join(str(int(v)) for v in r))
        if k % 200 == 7:
            lines += ["sensor reset", "Raw:1,2"]
    master, slave = os.openpty()
    tty.setraw(master)
    name = os.ttyname(slave)
    proc, base, token = start_live("--port", name, "--session-dir", tmp_path)
    try:
        time.sleep(1.0)
        player = play(master, lines, rate=500, pause_at=700, pause=2.0, split_every=97)
        wait(lambda: state(base, token).get("sensors", {}).get("magnetometer", {}).get("n", 0) >= len(x), timeout=60)
        player.join(timeout=10)
        st = state(base, token)
        assert st["sensors"]["magnetometer"]["n"] == len(x)
        assert st["counts"]["chatter"] >= 10
        wait(lambda: state(base, token)["sensors"]["magnetometer"].get("offset"), timeout=30)
        # send the calibration to the device: the line arrives on the other end of the pty
        req = urllib.request.Request(f"{base}api/control?token={token}", data=json.dumps({"action": "send"}).encode(),
                                     headers={"Content-Type": "application/json"}, method="POST")
        with urllib.request.urlopen(req, timeout=10) as r:
            sent = json.loads(r.read())
        assert sent["ok"] and sent["sent"].startswith("$SPHERECAL,M,")
        got = b""
        deadline = time.time() + 5
        while b"\n" not in got and time.time() < deadline:
            try:
                got += os.read(master, 4096)
            except BlockingIOError:
                time.sleep(0.05)
        assert parse_protocol_line(got.decode().splitlines()[-1])[0] == "M"
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        os.close(master)
        os.close(slave)


def spherecal_read(path):
    from spherecal.io import read

    return read(path).xyz


def test_two_sensors_from_motioncal_lines(tmp_path):
    """A MotionCal log (Raw: lines) replayed: both sensors get readings and their own fit."""
    from spherecal.simulate import simulate_pair

    sim = simulate_pair(n_poses=30, per_pose=40, seed=3)
    acc = np.round(sim.acc_raw * 8192).astype(int)
    mag = np.round(sim.mag_raw * 10).astype(int)
    log = tmp_path / "motioncal.txt"
    log.write_text("MotionCal log\n" + "".join(f"Raw:{a[0]},{a[1]},{a[2]},0,0,0,{m[0]},{m[1]},{m[2]}\n"
                                                for a, m in zip(acc, mag)))
    proc, base, token = start_live("--replay", log, "--rate", "3000", "--session-dir", tmp_path / "s")
    try:
        st = wait(lambda: (lambda s: s if s["source_done"] and all(
            s["sensors"].get(k, {}).get("final") for k in ("accelerometer", "magnetometer")) else None)(state(base, token)))
        for name, raw in (("accelerometer", acc / 8192), ("magnetometer", mag / 10)):
            e = st["sensors"][name]
            assert e["n"] == len(raw) and e["quality"]["coverage"] > 50
            ref = spherecal.fit(raw, sensor=name)
            assert np.allclose(e["offset"], ref.offset) and np.allclose(e["matrix"], ref.matrix)
        assert st["counts"]["chatter"] == 1
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _own_group(*args, cwd):
    """``spherecal live`` as a terminal starts it: the leader of a process group, SIGINT not ignored."""
    import signal

    p = subprocess.Popen([sys.executable, "-m", "spherecal", "live", "--no-browser", *map(str, args)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    m = re.search(r"(http://127\.0\.0\.1:(\d+)/)\?token=(\S+)", p.stdout.readline())
    assert m, p.stderr.read() if p.poll() is not None else ""
    return p, m.group(1), m.group(3)


def test_ctrl_c_stops_the_whole_group_quietly(tmp_path):
    """Ctrl-C sends SIGINT to every process of the group, the fitting worker included: exit 0,
    nothing on stderr (no KeyboardInterrupt traceback of the worker), no process left behind."""
    import signal

    proc, base, token = _own_group("--replay", QMC, "--rate", "2000", cwd=tmp_path)
    try:
        wait(lambda: state(base, token)["sensors"].get("magnetometer", {}).get("fit_n", 0) > 0, timeout=60)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and err == "", err
    time.sleep(1.0)
    left = subprocess.run(["ps", "-o", "pid=,stat=", "-g", str(proc.pid)], capture_output=True, text=True).stdout
    assert not [ln for ln in left.splitlines() if "Z" not in ln.split()[1]], left


def test_a_replay_of_three_readings_says_why_there_is_no_fit(tmp_path):
    f = tmp_path / "three.csv"
    f.write_text("x,y,z\n1,2,3\n2,3,1\n3,1,2\n")
    proc, base, token = start_live("--replay", f, "--rate", "100", "--session-dir", tmp_path / "s")
    try:
        st = wait(lambda: (s := state(base, token))["source_done"] and s["sensors"]["magnetometer"]["final"] and s,
                  timeout=60)
        m = st["sensors"]["magnetometer"]
        assert m["error"] == "only 3 readings; a fit needs at least 20: record longer while rotating the device"
        assert m["fit_kind"] == "" and "offset" not in m
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_http_port_in_use_is_a_usage_error(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "spherecal", "live", "--no-browser", "--replay", QMC,
                            "--http-port", str(port)], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == (f"spherecal live: error: --http-port {port}: the port is in use by another program; "
                                "choose another port or 0 (any free port)")


def test_the_page_says_when_the_sensor_changed_and_keeps_the_readings_since(browser, tmp_path):
    # a board remounted half-way through: the page names the time the offset moved, and one click keeps
    # the readings since then; the fit of those describes the board as it is now
    from spherecal.simulate_hand import simulate_hand, with_change

    rec = with_change(simulate_hand(3000, seed=3), "jump", 0.1)
    path = tmp_path / "remounted.csv"
    np.savetxt(path, rec.raw, delimiter=",", header="x,y,z", comments="", fmt="%.5f")
    proc, base, token = start_live("--replay", path, "--rate", "3000", "--sensor", "magnetometer")
    try:
        page = browser.new_page(viewport={"width": 1300, "height": 1000})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{base}?token={token}")
        page.wait_for_selector("#changed-magnetometer", state="visible", timeout=60000)
        page.wait_for_function("() => document.getElementById('sensor-magnetometer').querySelector('.n')"
                               ".textContent.startsWith('3000 readings')", timeout=60000)
        page.wait_for_selector("#keep-magnetometer", timeout=30000)
        text = page.text_content("#changed-magnetometer")
        assert "The sensor changed while recording: the offset moved at" in text and "clear and record again" in text
        page.screenshot(path=str(ARTIFACTS / "live-changed.png"), full_page=True)
        page.click("#keep-magnetometer")
        wait(lambda: 1400 < state(base, token)["sensors"]["magnetometer"]["n"] < 1600)
        page.wait_for_selector("#changed-magnetometer", state="hidden", timeout=60000)
        page.wait_for_function("() => document.getElementById('msg').textContent.startsWith('kept the readings since')")
        assert errors == []
        page.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
