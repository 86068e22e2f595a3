"""The live calibration server: aiohttp on 127.0.0.1, one WebSocket per page, a token on everything.

Security: the server listens on the loopback interface only; every request and the WebSocket must
carry the per-session token (``?token=`` or the ``X-Spherecal-Token`` header); a request whose
``Origin`` or ``Host`` is not this server's is refused (no cross-site use, no DNS rebinding); no
request names a file: downloads are made in memory and saves go to the session folder under names
the server chooses.

Every request body and WebSocket message is checked before use (:func:`parse_message`): strict JSON
(no NaN, no Infinity, numbers that fit a double, bounded size and nesting), an object, each field
of the right type and finite; anything else is answered with 400 (HTTP) or an ``{"type": "error"}``
message (WebSocket) naming what is wrong, and the session goes on. Every answer is strict JSON.

Device protocol ("send to device", documented in docs/live.md)::

    $SPHERECAL,<M|A>,<ox>,<oy>,<oz>,<m11>,<m12>,<m13>,<m21>,<m22>,<m23>,<m31>,<m32>,<m33>,<field>*<XX>\\n

``M`` magnetometer, ``A`` accelerometer, numbers in the raw unit, the convention
``calibrated = M (raw - o)``; ``XX`` is the XOR of the bytes between ``$`` and ``*`` in hex, as in NMEA.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import time
from collections import deque
from pathlib import Path

import numpy as np

from ..errors import SpherecalError
from ..output import strict_json
from .session import SENSORS, LiveSession

PAGE = Path(__file__).with_name("page.html")
MAX_POINTS_PER_MESSAGE = 2000
SNAPSHOT_POINTS = 20000
MAX_MESSAGE_BYTES = 64 << 10  # what the page sends is a few hundred bytes
MAX_CLOCK_SKEW_S = 86400.0  # a page's drawn time must be within a day of the server's clock


class BadMessage(ValueError):
    """A request body or WebSocket message that cannot be used; the text says why."""


# the longest wait between two refits (a slow fit of an ill-posed cloud, 15 s on a loaded machine, made
# the next wait 45 s: the page showed a stale fit long after the readings that settle it had arrived)
MAX_REFIT_PAUSE = 5.0


def _no_constant(name):
    raise BadMessage(f"{name} is not JSON: send numbers as finite values")


def _finite_float(text):
    v = float(text)
    if not np.isfinite(v):
        raise BadMessage(f"the number {text[:20]} is too large for a double")
    return v


def parse_message(text) -> dict:
    """A JSON object from a request body or a WebSocket message, or BadMessage saying why not."""
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            raise BadMessage("expected UTF-8 JSON text") from None
    if len(text) > MAX_MESSAGE_BYTES:
        raise BadMessage(f"the message is {len(text)} bytes, more than {MAX_MESSAGE_BYTES}")
    try:
        m = json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)
    except BadMessage:
        raise
    except RecursionError:
        raise BadMessage("the JSON is nested too deeply") from None
    except ValueError as exc:
        raise BadMessage(f"not valid JSON ({str(exc).split(':')[0]})") from None
    if not isinstance(m, dict):
        kind = "a list" if isinstance(m, list) else ("null" if m is None else f"the {type(m).__name__} {str(m)[:20]}")
        raise BadMessage(f"expected a JSON object, found {kind}")
    return m


def _field_number(m: dict, key: str, *, required=True, integer=False, lo=None, hi=None):
    """m[key] as a finite number (an int if ``integer``), or BadMessage naming the key."""
    if key not in m or m[key] is None:
        if required:
            raise BadMessage(f"{key}: missing; expected a number")
        return None
    v = m[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadMessage(f"{key}: expected a number, found {json.dumps(v)[:40]}")
    if isinstance(v, int) and abs(v) > 2**53:
        raise BadMessage(f"{key}: expected a number below 2^53, found one of {len(str(abs(v)))} digits")
    if integer:
        if float(v) != int(v):
            raise BadMessage(f"{key}: expected a whole number, found {v!r}")
        v = int(v)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise BadMessage(f"{key}: expected a number from {lo} to {hi}, found {v!r}")
    return v


def _field_sensor(m: dict, default="magnetometer") -> str:
    v = m.get("sensor", default)
    if v not in SENSORS:
        raise BadMessage(f"sensor: expected one of {', '.join(SENSORS)}, found {json.dumps(v)[:40]}")
    return v


def protocol_line(cal, sensor: str) -> str:
    fields = ["SPHERECAL", "M" if sensor == "magnetometer" else "A"]
    fields += [f"{v:.9g}" for v in cal.offset] + [f"{v:.9g}" for v in cal.matrix.ravel()] + [f"{cal.field:.9g}"]
    body = ",".join(fields)
    ck = 0
    for ch in body.encode():
        ck ^= ch
    return f"${body}*{ck:02X}\n"


def parse_protocol_line(line: str):
    """(sensor letter, offset, matrix, field) from a protocol line; ValueError if malformed."""
    line = line.strip()
    if not line.startswith("$") or "*" not in line:
        raise ValueError("not a $SPHERECAL line")
    body, ck = line[1:].split("*", 1)
    x = 0
    for ch in body.encode():
        x ^= ch
    if f"{x:02X}" != ck.upper():
        raise ValueError("checksum mismatch")
    f = body.split(",")
    if f[0] != "SPHERECAL" or len(f) != 15:
        raise ValueError("expected 15 fields")
    v = [float(t) for t in f[2:]]
    return f[1], np.array(v[:3]), np.array(v[3:12]).reshape(3, 3), v[12]


def _keep_since(d, segments) -> float | None:
    """The arrival time of the first reading of the last stationary stretch: what to keep of a session
    whose sensor changed (None when that is the first reading)."""
    if not segments or not 0 < segments[-1][0] < d.n:
        return None
    return float(d.t[segments[-1][0]])


def _fit_payload(d, t0: float = 0.0) -> dict:
    out = {"n": int(d.n), "fit_n": int(d.fit_n), "final": bool(d.fit_final), "error": d.fit_error,
           "fit_kind": d.fit_kind, "t0": t0}
    cal = d.cal
    if cal is None:
        if d.fit_changes:  # a refusal for a change: what and when, and what to keep
            out.update(changes=[dict(c.to_dict(), text=c.describe()) for c in d.fit_changes],
                       keep_since=_keep_since(d, d.fit_segments))
            return json.loads(strict_json(out, default=float))
        return out
    q = cal.quality
    out.update({
        "offset": cal.offset.tolist(), "matrix": cal.matrix.tolist(), "field": cal.field, "model": cal.model,
        "units": cal.units, "quality": {
            "residual": q.residual_rms_percent, "cv": q.residual_rms_cv_percent, "coverage": q.coverage_percent,
            "cells": list(q.cell_counts), "gaps": q.gaps_percent, "variance": q.variance_percent,
            "wobble": q.wobble_percent, "fit_error": q.fit_error_percent, "noise": q.noise_percent,
            "predicted_norm": q.predicted_norm_error_percent, "predicted_direction": q.predicted_direction_error_deg,
            "predicted_heading": q.predicted_heading_error_deg, "offset_std": list(q.offset_std),
            "outliers": q.n_outliers, "warnings": list(q.warnings), "advice": q.advice,
            "held": list(q.held), "short_term_noise": q.short_term_noise_percent,
            "model_error": q.model_error_percent,
            "changes": [dict(c.to_dict(), text=c.describe()) for c in q.changes],
            "keep_since": _keep_since(d, q.segments) if q.changes else None},
    })
    return json.loads(strict_json(out, default=float))


class _OneLine(logging.Filter):
    """aiohttp's report of a request it could not parse (garbage on the port, a half-closed
    connection) as one line, without its traceback: the user's terminal is no log of the server's
    internals. The client got its 400 already."""

    def filter(self, record):
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            record.msg = f"spherecal live: refused a request it could not read ({type(exc).__name__}: {exc})"
            record.args, record.exc_info, record.exc_text = (), None, None
        return True


def quiet_server_errors() -> None:
    """Install :class:`_OneLine` on aiohttp's server logger (once)."""
    log = logging.getLogger("aiohttp.server")
    if not any(isinstance(f, _OneLine) for f in log.filters):
        log.addFilter(_OneLine())


class LiveServer:
    """The local web server of a live session: the page, its state, exports, control and a WebSocket.

    Parameters
    ----------
    session : LiveSession
        Where the readings are kept and fitted.
    source
        A source of :mod:`spherecal.live.sources` (``run(session)``, ``describe()``, optionally
        ``write`` and ``close``).
    host : str
        Address to bind (127.0.0.1: this machine only).
    port : int
        Port to bind; 0 lets the system choose (see :attr:`port` once started).
    token : str, optional
        The session's token every request must carry (default: a random one).
    refit_every, push_every : float
        Seconds between refits and between pushes to the page.
    fit_process : bool
        Run the fits in a worker process (default) rather than a thread of this one.
    """

    def __init__(self, session: LiveSession, source, *, host: str = "127.0.0.1", port: int = 0,
                 token: str | None = None, refit_every: float = 1.0, push_every: float = 0.025,
                 fit_process: bool = True):
        self.session = session
        self.fit_process = fit_process
        self._fitter = None
        self.source = source
        self.host = host
        self.port = port
        self.token = token or secrets.token_urlsafe(24)
        self.refit_every = refit_every
        self.push_every = push_every
        self.clients: dict = {}
        # the last drawn batches: (oldest, newest) arrival-to-drawn times in ms, and
        # (sensor, first id, last id, drawn time, sent time, received time) for benchmarks
        self.latencies: deque = deque(maxlen=2000)
        self.drawn_log: deque = deque(maxlen=5000)
        self.runner = None
        self.tasks: list = []
        self._fit_versions: dict = {}

    # ---------------------------------------------------------------- security
    def _allowed_hosts(self):
        return {f"127.0.0.1:{self.port}", f"localhost:{self.port}"}

    def _check(self, request) -> str | None:
        host = request.headers.get("Host", "")
        if host not in self._allowed_hosts():
            return "unexpected Host header"
        origin = request.headers.get("Origin")
        if origin is not None and origin not in {f"http://{h}" for h in self._allowed_hosts()}:
            return "cross-origin request refused"
        tok = request.query.get("token") or request.headers.get("X-Spherecal-Token")
        # compared as bytes: a token with characters beyond ASCII is wrong, not an error of the server
        if tok is None or not secrets.compare_digest(tok.encode("utf-8", "surrogateescape"), self.token.encode()):
            return "missing or wrong token"
        return None

    def _middleware(self):
        from aiohttp import web

        @web.middleware
        async def guard(request, handler):
            why = self._check(request)
            if why is not None:
                return web.Response(status=403, text=f"forbidden: {why}")
            resp = await handler(request)
            resp.headers["Cache-Control"] = "no-store"
            resp.headers["X-Content-Type-Options"] = "nosniff"
            resp.headers["Referrer-Policy"] = "no-referrer"
            return resp

        return guard

    # ---------------------------------------------------------------- routes
    def app(self):
        from aiohttp import web

        app = web.Application(middlewares=[self._middleware()])
        app.router.add_get("/", self.page)
        app.router.add_get("/ws", self.ws)
        app.router.add_get("/api/state", self.state)
        app.router.add_get("/api/stats", self.stats)
        app.router.add_get("/api/export", self.export)
        app.router.add_post("/api/control", self.control)
        return app

    async def page(self, request):
        from aiohttp import web

        html = PAGE.read_text(encoding="utf-8").replace("__TOKEN__", self.token)
        resp = web.Response(text=html, content_type="text/html")
        resp.headers["Content-Security-Policy"] = (
            "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data: blob:; connect-src 'self' ws://127.0.0.1:* ws://localhost:*; base-uri 'none'; "
            "form-action 'none'; frame-ancestors 'none'")
        return resp

    def _state(self) -> dict:
        s = self.session
        with s.lock:
            sensors = {name: _fit_payload(d, s.t0) for name, d in s.sensors.items()}
            return {"sensors": sensors, "paused": s.paused, "counts": dict(s.counts), "source": self.source.describe(),
                    "source_state": s.source_state, "source_done": s.source_done, "version": s.version,
                    "can_send": bool(getattr(self.source, "can_send", False)), "folder": str(s.folder) if s.folder else None}

    async def state(self, request):
        from aiohttp import web

        return web.json_response(self._state(), dumps=strict_json)

    async def stats(self, request):
        from aiohttp import web

        lat = np.asarray(self.latencies, dtype=float).reshape(-1, 2)
        try:
            last = int(request.query.get("last", 0))
        except ValueError:
            return web.Response(status=400, text="last: expected a whole number")

        def summary(v):
            return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())} if len(v) else None

        return web.json_response({"latency_ms": {"n": int(len(lat)), "oldest": summary(lat[:, 0]), "newest": summary(lat[:, 1])},
                                  "drawn": list(self.drawn_log)[-last:] if last > 0 else []}, dumps=strict_json)

    async def export(self, request):
        from aiohttp import web

        from ..export import FORMATS, export

        sensor = request.query.get("sensor", "magnetometer")
        fmt = request.query.get("format", "json")
        if sensor not in SENSORS:
            return web.Response(status=400, text=f"sensor: expected one of {', '.join(SENSORS)}")
        if fmt not in FORMATS:
            return web.Response(status=400, text=f"format: expected one of {', '.join(FORMATS)}")
        d = self.session.sensors.get(sensor)
        if d is None or d.cal is None:
            return web.Response(status=404, text=f"no calibration of the {sensor} yet")
        limits = "warn" if request.query.get("force") == "1" else "refuse"
        try:
            text, warns = export(d.cal, fmt, limits=limits)
        except SpherecalError as exc:  # a number the target cannot hold, a calibration the autopilot refuses
            return web.Response(status=422, text=str(exc))
        ext = {"json": "json", "c": "h", "arduino": "ino", "ardupilot": "param", "px4": "params", "matlab": "m",
               "magneto": "txt", "ros": "yaml", "csv": "csv"}[fmt]
        resp = web.Response(text=text, content_type="text/plain")
        resp.headers["Content-Disposition"] = f'attachment; filename="{sensor}-calibration.{ext}"'
        if warns:
            resp.headers["X-Spherecal-Warnings"] = " | ".join(warns)[:1000]
        return resp

    async def control(self, request):
        from aiohttp import web

        try:
            body = parse_message(await request.read())
            return await self._control(body)
        except BadMessage as exc:
            return web.Response(status=400, text=f"bad request: {exc}")

    async def _control(self, body):
        from aiohttp import web

        action = body.get("action")
        if not isinstance(action, str):
            raise BadMessage("action: expected pause, resume, clear, drop, keep_since, save or send")
        s = self.session
        if action == "pause":
            s.set_paused(True)
        elif action == "resume":
            s.set_paused(False)
        elif action == "clear":
            s.clear()
        elif action == "drop":
            secs = _field_number({"seconds": 5, **body}, "seconds", lo=0, hi=1e9)
            s.drop_last(min(float(secs), 3600.0))
        elif action == "keep_since":  # the readings since a change the fit found
            sensor = _field_sensor(body)
            when = _field_number(body, "time", lo=0, hi=1e12)
            s.keep_since(sensor, float(when))
        elif action == "save":
            try:
                return web.json_response(await asyncio.to_thread(s.save), dumps=strict_json)
            except SpherecalError as exc:
                return web.Response(status=409, text=str(exc))
        elif action == "send":
            sensor = _field_sensor(body)
            d = s.sensors.get(sensor)
            if d is None or d.cal is None:
                return web.Response(status=409, text=f"no calibration of the {sensor} to send")
            if not getattr(self.source, "can_send", False):
                return web.Response(status=409, text="send needs a serial port source (--port)")
            line = protocol_line(d.cal, sensor)
            ok = await asyncio.to_thread(self.source.write, line.encode())
            return web.json_response({"sent": line.strip(), "ok": bool(ok)}, dumps=strict_json)
        else:
            raise BadMessage("action: expected pause, resume, clear, drop, keep_since, save or send")
        for c in self.clients.values():
            c["reset"] = True
        return web.json_response({"ok": True, "state": self._state()}, dumps=strict_json)

    async def ws(self, request):
        from aiohttp import WSMsgType, web

        ws = web.WebSocketResponse(heartbeat=20)
        await ws.prepare(request)
        key = id(ws)
        self.clients[key] = {"ws": ws, "cursor": {}, "reset": True, "fitv": {}}
        try:
            async for msg in ws:
                if msg.type in (WSMsgType.TEXT, WSMsgType.BINARY):
                    try:
                        m = parse_message(msg.data)
                        if m.get("type") != "drawn":
                            raise BadMessage(f"type: expected \"drawn\", found {json.dumps(m.get('type'))[:40]}")
                        self._record_latency(m)
                    except BadMessage as exc:  # answer, and keep the session
                        await ws.send_str(strict_json({"type": "error", "error": str(exc)}))
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.clients.pop(key, None)
        return ws

    def _record_latency(self, m):
        """A page drew the readings ``first``..``id`` of ``sensor`` at ``t`` (ms since the epoch), the
        oldest of them sent at ``pushed`` (s): keep the arrival-to-drawn time of the oldest and of the
        newest of them."""
        sensor = _field_sensor(m, default=None)
        last_id = _field_number(m, "id", integer=True, lo=0)
        t_drawn = _field_number(m, "t") / 1000.0
        first_id = _field_number(m, "first", required=False, integer=True, lo=0)
        first_id = last_id if first_id is None else first_id
        pushed = _field_number(m, "pushed", required=False) or 0.0
        received = _field_number(m, "received", required=False) or 0.0
        if abs(t_drawn - time.time()) > MAX_CLOCK_SKEW_S:
            raise BadMessage("t: expected the time the page drew, in ms since the epoch")
        d = self.session.sensors.get(sensor)
        if d is None:
            return
        with self.session.lock:
            _, t, ids = d.view()
            i, j = np.searchsorted(ids, [first_id, last_id])
            if j < len(ids) and ids[j] == last_id and i <= j:
                self.latencies.append(((t_drawn - t[i]) * 1000.0, (t_drawn - t[j]) * 1000.0))
                self.drawn_log.append((sensor, first_id, last_id, t_drawn, float(pushed), float(received) / 1000.0))

    # ---------------------------------------------------------------- loops
    def _points_for(self, client, name, d):
        x, t, ids = d.view()
        start = client["cursor"].get(name, -1)
        i0 = int(np.searchsorted(ids, start, side="right"))
        new = x[i0:]
        nid = ids[i0:]
        full = client["reset"]
        if full:
            i0 = 0
            new, nid = x, ids
            if len(new) > SNAPSHOT_POINTS:
                keep = np.linspace(0, len(new) - 1, SNAPSHOT_POINTS).round().astype(int)
                new, nid = new[keep], nid[keep]
        elif len(new) > MAX_POINTS_PER_MESSAGE:
            keep = np.linspace(0, len(new) - 1, MAX_POINTS_PER_MESSAGE).round().astype(int)
            new, nid = new[keep], nid[keep]
        if len(ids):
            client["cursor"][name] = int(ids[-1])
        return np.round(new, 6).tolist(), (int(nid[0]) if len(nid) else None), (int(nid[-1]) if len(nid) else None)

    async def push_loop(self):
        while True:
            await asyncio.sleep(self.push_every)
            if not self.clients:
                continue
            s = self.session
            with s.lock:
                names = list(s.sensors)
            for key, c in list(self.clients.items()):
                msg = {"type": "update", "t": time.time(), "reset": c["reset"], "version": s.version,
                       "paused": s.paused, "counts": dict(s.counts), "source_state": s.source_state,
                       "source_done": s.source_done, "sensors": {}}
                with s.lock:
                    for name in names:
                        d = s.sensors.get(name)
                        if d is None:
                            continue
                        pts, first, last = self._points_for(c, name, d)
                        entry = {"points": pts, "first_id": first, "last_id": last, "n": int(d.n)}
                        fv = (d.fit_n, d.fit_final, id(d.cal))
                        if c["reset"] or c["fitv"].get(name) != fv:
                            entry["fit"] = _fit_payload(d, self.session.t0)
                            c["fitv"][name] = fv
                        msg["sensors"][name] = entry
                c["reset"] = False
                try:
                    await c["ws"].send_str(strict_json(msg))
                except (ConnectionResetError, RuntimeError):
                    self.clients.pop(key, None)

    async def refit_loop(self):
        """Refit about once a second, but at most a quarter of the time, and never waiting more than
        :data:`MAX_REFIT_PAUSE` seconds: the fits run in a worker process (:mod:`spherecal.live.worker`)
        waited on from a thread, and must leave the machine free to move readings to the page. The
        end of the source ends the wait at once: the final fit of every reading starts then."""
        final_done = None  # the session's version whose final fit is done (readings kept, dropped: again)
        pause = self.refit_every
        while True:
            waited = 0.0
            while waited < pause and not (self.session.source_done and final_done != self.session.version):
                await asyncio.sleep(min(0.25, pause - waited))
                waited += 0.25
            done = self.session.source_done
            version = self.session.version
            if done and final_done == version:
                continue
            t0 = time.perf_counter()
            retry = await asyncio.to_thread(self.session.refit, done)
            pause = max(self.refit_every, min(3.0 * (time.perf_counter() - t0), MAX_REFIT_PAUSE))
            final_done = version if done and not retry else None  # a final fit lost with its process: again

    async def start(self) -> str:
        """Bind, start the push, refit and source tasks; returns the page's address with its token."""
        from aiohttp import web

        quiet_server_errors()
        self.runner = web.AppRunner(self.app(), access_log=None)
        await self.runner.setup()
        site = web.TCPSite(self.runner, self.host, self.port)
        try:
            await site.start()
        except OSError:  # the port is taken (the caller says so): nothing left listening or half set up
            await self.runner.cleanup()
            self.runner = None
            raise
        self.port = self.runner.addresses[0][1]  # the bound port (port 0: the one the system chose)
        if self.session.fitter is None and self.fit_process:
            from .worker import FitProcess

            self.session.fitter = self._fitter = FitProcess()
        loop = asyncio.get_running_loop()
        self.tasks = [loop.create_task(self.push_loop()), loop.create_task(self.refit_loop()),
                      loop.create_task(self.source.run(self.session))]
        return self.url

    @property
    def url(self) -> str:
        """The page's address, with the session's token."""
        return f"http://127.0.0.1:{self.port}/?token={self.token}"

    async def stop(self) -> None:
        """Cancel the tasks, end the fitting process (a running fit with it: stopping never waits for a
        fit), close the source and the server."""
        for t in self.tasks:
            t.cancel()
        if self._fitter is not None:
            self._fitter.close()  # the refit thread waiting on it gets a SpherecalError, kept as the fit error
            self.session.fitter = self._fitter = None
        if hasattr(self.source, "close"):
            self.source.close()
        if self.runner is not None:
            await self.runner.cleanup()
