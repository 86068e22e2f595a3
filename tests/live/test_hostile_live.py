"""The live server against hostile requests and messages: every one answered with a reason, the
session kept, every answer strict JSON, and saves that never overwrite each other."""

import asyncio
import json
import threading
import time

import pytest

from tests.conftest import BUNDLED

aiohttp = pytest.importorskip("aiohttp")

from spherecal.live.server import LiveServer, parse_message  # noqa: E402
from spherecal.live.session import LiveSession  # noqa: E402
from spherecal.live.sources import ReplaySource  # noqa: E402


def strict(text):
    def bad(name):
        raise AssertionError(f"{name} in a JSON answer")

    return json.loads(text, parse_constant=bad)


def run_in_thread(coro_fn):
    """asyncio.run in a thread of its own (the browser fixture's loop may own the main thread)."""
    box = {}

    def target():
        try:
            box["v"] = asyncio.run(coro_fn())
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            box["e"] = exc

    th = threading.Thread(target=target)
    th.start()
    th.join(timeout=120)
    if "e" in box:
        raise box["e"]
    return box.get("v")


BAD_BODIES = [
    (b"[1,2,3]", "expected a JSON object, found a list"),
    (b"5", "expected a JSON object"),
    (b"null", "expected a JSON object, found null"),
    (b"", "not valid JSON"),
    (b"\xff\xfe{}", "UTF-8"),
    (b"[" * 20000 + b"]" * 20000, "nested too deeply"),
    (b'{"action": 5}', "action: expected"),
    (b'{"action": "explode"}', "action: expected"),
    (b'{"action": "drop", "seconds": "abc"}', "seconds: expected a number"),
    (b'{"action": "drop", "seconds": 1e400}', "too large"),
    (b'{"action": "drop", "seconds": NaN}', "NaN is not JSON"),
    (b'{"action": "drop", "seconds": -Infinity}', "Infinity is not JSON"),
    (b'{"action": "drop", "seconds": -3}', "seconds: expected a number from 0"),
    (b'{"action": "drop", "seconds": null}', "seconds: missing"),
    (b'{"action": "send", "sensor": [1]}', "sensor: expected one of"),
    (b'{"action": "send", "sensor": "gyro"}', "sensor: expected one of"),
    (b'{"action": "x", "pad": "' + b"a" * 70000 + b'"}', "more than"),
]

BAD_MESSAGES = [
    ("[1,2,3]", "expected a JSON object"),
    ("5", "expected a JSON object"),
    ('"drawn"', "expected a JSON object"),
    ('{"pushed": "abc"}', "type: expected \"drawn\""),
    ('{"type": "drawn", "sensor": "magnetometer", "id": 1e400, "t": 1}', "too large"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": 3, "t": NaN}', "NaN is not JSON"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": 3, "t": 5}', "t: expected the time"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": 3, "t": %T%, "pushed": "abc"}', "pushed: expected a number"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": "7", "t": %T%}', "id: expected a number"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": 2.5, "t": %T%}', "id: expected a whole number"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": -1, "t": %T%}', "id: expected a number from 0"),
    ('{"type": "drawn", "sensor": {"a": 1}, "id": 3, "t": %T%}', "sensor: expected one of"),
    ('{"type": "drawn", "sensor": "magnetometer", "t": %T%}', "id: missing"),
    ('{"type": "drawn", "sensor": "magnetometer", "id": 99999999999999999999999, "t": %T%}', "below 2^53"),
    ("not json at all", "not valid JSON"),
]


def test_parse_message_unit():
    assert parse_message('{"a": 1.5}') == {"a": 1.5}
    for text, why in [m for i, m in enumerate(BAD_MESSAGES) if i in (0, 1, 2, 4, 5, 14)]:
        with pytest.raises(ValueError, match=why):
            parse_message(text)


def test_hostile_requests_and_messages_keep_the_session(tmp_path):
    session = LiveSession(folder=tmp_path / "sessions")
    source = ReplaySource(BUNDLED / "qmc5883l_noisy.csv", rate=20000)
    server = LiveServer(session, source, refit_every=0.5)

    async def scenario():
        await server.start()
        base = f"http://127.0.0.1:{server.port}"
        tok = {"token": server.token}
        out = {"http": [], "ws": [], "after": None}
        try:
            async with aiohttp.ClientSession() as http:
                for body, why in BAD_BODIES:
                    async with http.post(f"{base}/api/control", params=tok, data=body,
                                         headers={"Content-Type": "application/json"}) as r:
                        out["http"].append((body[:40], why, r.status, await r.text()))
                async with http.get(f"{base}/api/export", params={**tok, "sensor": "gyro"}) as r:
                    out["export"] = (r.status, await r.text())
                async with http.get(f"{base}/api/stats", params={**tok, "last": "1e400"}) as r:
                    out["stats_bad"] = r.status
                t0 = time.time()
                while session.sensors.get("magnetometer") is None or session.sensors["magnetometer"].n < 100:
                    await asyncio.sleep(0.05)
                    assert time.time() - t0 < 60
                async with http.ws_connect(f"{base.replace('http', 'ws')}/ws", params=tok) as ws:
                    now = str(time.time() * 1000)
                    for text, why in BAD_MESSAGES:
                        await ws.send_str(text.replace("%T%", now))
                        while True:  # updates keep flowing; the answer to the message comes among them
                            m = strict((await ws.receive(timeout=30)).data)
                            if m.get("type") == "error":
                                out["ws"].append((text, why, m["error"]))
                                break
                    # a NaN in a drawn message must never reach /api/stats; a valid one does
                    ids = session.sensors["magnetometer"].view()[2]
                    await ws.send_str(json.dumps({"type": "drawn", "sensor": "magnetometer", "first": int(ids[0]),
                                                  "id": int(ids[5]), "t": time.time() * 1000, "pushed": 1.0,
                                                  "received": time.time() * 1000}))
                    m = strict((await ws.receive(timeout=30)).data)
                    out["after"] = (ws.closed, m.get("type"))
                    await asyncio.sleep(0.3)
                async with http.get(f"{base}/api/stats", params={**tok, "last": "50"}) as r:
                    out["stats"] = (r.status, strict(await r.text()))
                async with http.get(f"{base}/api/state", params=tok) as r:
                    out["state"] = (r.status, strict(await r.text()))
                saves = []
                for _ in range(2):  # two saves within one second
                    async with http.post(f"{base}/api/control", params=tok, json={"action": "save"}) as r:
                        saves.append((r.status, strict(await r.text())))
                out["saves"] = saves
        finally:
            await server.stop()
        return out

    out = run_in_thread(scenario)
    for body, why, status, text in out["http"]:
        assert status == 400 and why in text and text.startswith("bad request:"), (body, status, text)
    assert out["export"][0] == 400 and "sensor: expected" in out["export"][1]
    assert out["stats_bad"] == 400
    assert len(out["ws"]) == len(BAD_MESSAGES)
    for text, why, error in out["ws"]:
        assert why in error, (text, error)
    assert out["after"] == (False, "update")  # the socket stayed open and the session went on
    status, stats = out["stats"]
    assert status == 200 and stats["latency_ms"]["n"] >= 1 and all(len(d) == 6 for d in stats["drawn"])
    assert out["state"][0] == 200 and out["state"][1]["sensors"]["magnetometer"]["n"] > 100
    (s1, a), (s2, b) = out["saves"]
    assert s1 == s2 == 200 and a["files"] and b["files"] and not set(a["files"]) & set(b["files"])
    files = sorted(p.name for p in (tmp_path / "sessions").iterdir())
    assert sorted(a["files"] + b["files"]) == files  # nothing overwritten, no temporary left
    for f in files:
        if f.endswith(".json"):
            strict((tmp_path / "sessions" / f).read_text())


def test_saves_within_one_second_never_share_a_name(tmp_path):
    import numpy as np

    s = LiveSession(folder=tmp_path)
    for k in range(50):
        v = np.array([np.cos(k), np.sin(k), 0.1 * k])
        s.feed_line(",".join(f"{x:.4f}" for x in v))
    names = []
    for _ in range(3):
        names += s.save()["files"]
    assert len(names) == len(set(names)) == 3 and sorted(names) == sorted(p.name for p in tmp_path.iterdir())


def test_a_refit_on_absurd_readings_reports_instead_of_stopping():
    s = LiveSession()
    for k in range(40):
        s.feed_line(f"{1e300 * (1 + 0.01 * k)},{1e300},{-1e300}")
    s.refit(final=True)
    d = s.sensors["magnetometer"]
    assert d.cal is None and "outside the range" in d.fit_error


def test_export_the_autopilot_would_refuse_is_422_with_the_reason(tmp_path):
    """/api/export answers a calibration the target refuses (spherecal.export.limits: a 2150 mG offset is above
    ArduPilot's COMPASS_OFFS_MAX) with 422 and the reason; force=1 writes it with the finding in the file."""
    import numpy as np

    from spherecal import Calibration

    tiny = tmp_path / "tiny.csv"
    tiny.write_text("mx,my,mz\n" + "\n".join(f"{i},{-i},{2 * i}" for i in range(1, 30)) + "\n")
    session = LiveSession(folder=tmp_path / "sessions")
    server = LiveServer(session, ReplaySource(tiny, rate=1000), refit_every=1e6)

    async def scenario():
        await server.start()
        base = f"http://127.0.0.1:{server.port}"
        tok = {"token": server.token, "sensor": "magnetometer", "format": "ardupilot"}
        try:
            t0 = time.time()
            while session.sensors.get("magnetometer") is None:
                await asyncio.sleep(0.05)
                assert time.time() - t0 < 30
            session.sensors["magnetometer"].cal = Calibration((-2150.0, 0, 0), np.eye(3), 500.0, sensor="magnetometer",
                                                              units="mG")
            async with aiohttp.ClientSession() as http:
                async with http.get(f"{base}/api/export", params=tok) as r:
                    refused = (r.status, await r.text())
                async with http.get(f"{base}/api/export", params={**tok, "force": "1"}) as r:
                    forced = (r.status, await r.text())
            return refused, forced
        finally:
            await server.stop()

    refused, forced = asyncio.run(scenario())
    assert refused[0] == 422 and "Compass offsets too high" in refused[1] and "--force" in refused[1]
    assert forced[0] == 200 and "COMPASS_OFS_X,2150" in forced[1] and "ArduPilot would refuse this" in forced[1]


def test_a_token_beyond_ascii_and_garbage_requests_are_refused_quietly(tmp_path, capsys):
    """?token=%C3%A9 is a wrong token (403), not a server error; bytes that are no HTTP get a 400 and at most
    one line on the terminal, never a traceback."""
    tiny = tmp_path / "tiny.csv"
    tiny.write_text("mx,my,mz\n" + "\n".join(f"{i},{-i},{2 * i}" for i in range(1, 30)) + "\n")
    session = LiveSession(folder=tmp_path / "sessions")
    server = LiveServer(session, ReplaySource(tiny, rate=1000), refit_every=1e6)

    async def scenario():
        await server.start()
        base = f"http://127.0.0.1:{server.port}"
        try:
            async with aiohttp.ClientSession() as http:
                async with http.get(f"{base}/api/state?token=%C3%A9") as r:
                    st = r.status
            answers = []
            for junk in (b"GARBAGE\r\n\r\n", b"GET / HTTP/1.1\r\nHost: \xff\xfe\r\nContent-Length: x\r\n\r\n",
                         b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + b"\x00" * 40):
                reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
                writer.write(junk)
                await writer.drain()
                answers.append(await asyncio.wait_for(reader.read(200), 10))
                writer.close()
            return st, answers
        finally:
            await server.stop()

    st, answers = asyncio.run(scenario())
    err = capsys.readouterr().err
    assert st == 403
    assert all(a.startswith((b"HTTP/1.1 400", b"HTTP/1.0 400")) or a == b"" for a in answers), answers
    assert "Traceback" not in err and err.count("\n") <= 3
