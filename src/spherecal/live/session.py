"""The live session: readings of one or two sensors as they arrive, and the fits of them.

Independent of the web server (it is driven by it) and of the source (serial port, UDP, replay):
:meth:`LiveSession.feed_line` takes one text line as a device prints it. MotionCal ``Raw:`` lines
carry the accelerometer and the magnetometer at once; plain number lines are one sensor (or the
columns chosen with ``columns``). Readings are kept in full (for saving and the final fit); the fit
for the display runs on a bounded subsample, off the event loop, about once a second.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..calibration import Calibration
from ..errors import SpherecalError
from ..io import serial_lines
from ..io.limits import check_readings

# the preview fit is the full fit of every reading up to this many (a robust fit of 100 000 readings
# takes about 0.05 s on a 2-core machine with the compiled kernels, docs/benchmarks.md section 3);
# beyond, a preview on PREVIEW_REFINE well-spread readings; the final fit is always the full one
FULL_PREVIEW_READINGS = 100_000
PREVIEW_REFINE = 1000
MIN_FIT_READINGS = 20  # fewer readings are not fitted: the page says it is collecting them
LOST_RETRIES = 2  # a fit the fitting process died under is tried again this many times in a row

SENSORS = ("magnetometer", "accelerometer")


@dataclass
class SensorData:
    name: str
    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    n: int = 0
    cal: Calibration | None = None
    fit_n: int = 0  # readings the current calibration was fitted on
    fit_error: str | None = None
    fit_changes: tuple = ()  # of a refused fit: the changes found, and the stationary stretches
    fit_segments: tuple = ()
    fit_final: bool = False
    fit_kind: str = ""  # which fit the calibration is: the full fit of every reading, or a preview
    fit_seconds: float = 0.0
    lost: int = 0  # fits the fitting process died under, in a row

    def append(self, rows: np.ndarray, t: np.ndarray, ids: np.ndarray):
        need = self.n + len(rows)
        if need > len(self.xyz):
            cap = max(1024, int(need * 1.5))
            for name, width, dtype in (("xyz", 3, float), ("t", None, float), ("ids", None, np.int64)):
                old = getattr(self, name)
                new = np.zeros((cap, 3) if width else cap, dtype=dtype)
                new[:self.n] = old[:self.n]
                setattr(self, name, new)
        self.xyz[self.n:need] = rows
        self.t[self.n:need] = t
        self.ids[self.n:need] = ids
        self.n = need

    def view(self):
        return self.xyz[:self.n], self.t[:self.n], self.ids[:self.n]


class LiveSession:
    """Thread-safe store of the readings, with pause / clear / drop and the fits."""

    def __init__(self, sensor: str | None = None, columns=None, folder: Path | None = None,
                 fit_kwargs: dict | None = None, fitter=None):
        """``fitter(x, sensor, kw) -> Calibration`` runs the fits (default: in the calling thread;
        the server passes a :class:`~spherecal.live.worker.FitProcess`)."""
        self.default_sensor = sensor or "magnetometer"
        self.fitter = fitter
        self.columns = columns
        self.folder = Path(folder) if folder else None
        self.fit_kwargs = dict(fit_kwargs or {})
        self.lock = threading.RLock()
        self.save_lock = threading.Lock()  # two saves at once must not pick the same names
        self.sensors: dict[str, SensorData] = {}
        self.paused = False
        self.next_id = 0
        self.counts = {"lines": 0, "records": 0, "chatter": 0, "paused_dropped": 0}
        self.t0 = time.time()
        self.source_state = "starting"
        self.source_done = False
        self.version = 0  # bumps on clear / drop so clients resynchronise

    # ---------------------------------------------------------------- input
    def feed_line(self, line: str, arrival: float | None = None) -> None:
        now = time.time() if arrival is None else arrival
        p = serial_lines.parse_line(line)
        with self.lock:
            self.counts["lines"] += 1
            if p is None:
                if line.strip():
                    self.counts["chatter"] += 1
                return
            if self.paused:
                self.counts["paused_dropped"] += 1
                return
            kind, values = p
            picked = []
            if kind in ("raw", "uni"):
                for s in SENSORS:
                    v = serial_lines.select(kind, values, s)
                    picked.append((s, v))
            else:
                v = serial_lines.select(kind, values, self.default_sensor, self.columns)
                picked.append((self.default_sensor, v))
            for s, v in picked:
                if v is None or not np.all(np.isfinite(v)):
                    continue
                d = self.sensors.setdefault(s, SensorData(s))
                d.append(v[None, :], np.array([now]), np.array([self.next_id]))
            self.next_id += 1
            self.counts["records"] += 1

    # ---------------------------------------------------------------- controls
    def set_paused(self, paused: bool):
        with self.lock:
            self.paused = bool(paused)

    def clear(self):
        with self.lock:
            self.sensors = {}
            self.version += 1

    def keep_since(self, sensor: str, when: float) -> int:
        """Drop the readings of ``sensor`` that arrived before ``when`` (seconds since the epoch, as
        a change found in them is timed): what a changed sensor left is kept. Returns the readings kept."""
        with self.lock:
            d = self.sensors.get(sensor)
            if d is None:
                return 0
            x, t, ids = d.view()
            first = int(np.searchsorted(t, float(when)))
            keep = d.n - first
            for name in ("xyz", "t", "ids"):
                arr = getattr(d, name)
                arr[:keep] = arr[first:d.n]
            d.n = keep
            d.cal, d.fit_n, d.fit_final = None, -1, False
            self.version += 1
            return keep

    def drop_last(self, seconds: float):
        with self.lock:
            cut = time.time() - float(seconds)
            for d in self.sensors.values():
                x, t, ids = d.view()
                keep = int(np.searchsorted(t, cut))
                d.n = keep
                d.cal = None if d.fit_n > keep else d.cal
            self.version += 1

    # ---------------------------------------------------------------- fitting
    def refit(self, final: bool = False) -> bool:
        """Fit every sensor with new readings (call from a worker thread). Returns True when a fit
        was lost with its fitting process and is to be tried again (at most :data:`LOST_RETRIES`
        times in a row), so that a final fit lost that way is not the last word."""
        from .worker import WorkerLost, fit_readings

        fitter = self.fitter or fit_readings
        retry = False

        for name in list(self.sensors):
            with self.lock:
                d = self.sensors.get(name)
                if d is None:
                    continue
                x = d.xyz[:d.n].copy()
                t = d.t[:d.n].copy()
                gen = self.version  # readings cleared, dropped or kept meanwhile: this fit is of the old ones
                if len(x) == d.fit_n and (d.fit_final or not final):
                    continue
            kw = dict(self.fit_kwargs, time=t - self.t0)  # seconds since the session started: a change is timed
            full = final or len(x) <= FULL_PREVIEW_READINGS
            if not final:
                kw.setdefault("checks", False)  # a preview shows progress; the refusal reasons become warnings
            if not full:  # a long session: a preview on a well-spread subsample (seconds matter here)
                kw.setdefault("max_refine", PREVIEW_REFINE)
                kw.setdefault("cv_folds", 0)
            spent, gave_up, refused = 0.0, False, ((), ())
            try:
                check_readings(x, f"the {name} readings")
                t0 = time.perf_counter()
                cal = fitter(x, name, kw) if len(x) >= MIN_FIT_READINGS else None
                spent = time.perf_counter() - t0
                err = None if cal is not None else (
                    f"only {len(x)} reading{'s' if len(x) != 1 else ''}; a fit needs at least {MIN_FIT_READINGS}: "
                    "record longer while rotating the device" if final else "collecting readings")
            except WorkerLost as exc:
                cal, err = None, str(exc)
                with self.lock:
                    d = self.sensors.get(name)
                    if d is not None:
                        d.lost += 1
                        if d.lost <= LOST_RETRIES:
                            retry = True
                            d.cal, d.fit_error, d.fit_kind, d.fit_final = None, err, "", False
                            d.fit_n = -1  # not fitted: the next refit tries again
                            continue
                        err += f"; it stopped {d.lost} times in a row, so this fit is not tried again"
                        gave_up = True
            except SpherecalError as exc:
                cal, err = None, str(exc)
                refused = (tuple(getattr(exc, "changes", ())), tuple(getattr(exc, "segments", ())))
            except Exception as exc:  # never let one bad fit stop the refit loop of a live session
                cal, err = None, f"the fit failed unexpectedly ({type(exc).__name__}: {exc}); this is a bug in spherecal"
            with self.lock:
                d = self.sensors.get(name)
                if d is None or self.version != gen:
                    continue
                d.cal, d.fit_error, d.fit_n, d.fit_final = cal, err, len(x), final
                d.fit_changes, d.fit_segments = refused
                if not gave_up:
                    d.lost = 0
                # which fit the calibration is; no calibration, no fit to name (the error says why)
                if cal is None:
                    d.fit_kind = ""
                elif full:
                    d.fit_kind = ("final fit" if final else "full fit") + f" of all {len(x)} readings"
                else:
                    d.fit_kind = f"preview on {min(len(x), PREVIEW_REFINE)} well-spread readings of {len(x)}"
                d.fit_seconds = spent if cal is not None else 0.0
        return retry

    # ---------------------------------------------------------------- output
    def save(self) -> dict:
        """Write the raw readings and the calibrations into the session folder: each file written
        atomically, under a name no earlier save used (``STAMP``, ``STAMP-2``... for saves within one
        second), never replacing a file."""
        from ..output import atomic_open, unique_stem

        if self.folder is None:
            raise SpherecalError("this session has no folder to save into")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SpherecalError(f"cannot create the session folder {self.folder} ({exc.strerror})") from exc
        with self.lock:
            items = [(n, *(a.copy() for a in d.view()), d.cal) for n, d in self.sensors.items()]
        suffixes = [f"-{n}{ext}" for n in SENSORS for ext in (".csv", ".json")]
        written = []
        with self.save_lock:
            while True:
                stem = unique_stem(self.folder, time.strftime("%Y%m%d-%H%M%S"), suffixes)
                try:
                    for name, x, t, _, cal in items:
                        p = self.folder / f"{stem}-{name}.csv"
                        with atomic_open(p, "w", what="save", overwrite=False) as fh:
                            fh.write("t_s,x,y,z\n")
                            if len(x):
                                np.savetxt(fh, np.column_stack([t - self.t0, x]), delimiter=",", fmt="%.6f")
                        written.append(p.name)
                        if cal is not None:
                            q = self.folder / f"{stem}-{name}.json"
                            with atomic_open(q, "w", what="save", overwrite=False) as fh:
                                fh.write(cal.to_json() + "\n")
                            written.append(q.name)
                    break
                except FileExistsError:  # another process saved into the folder meanwhile: next name
                    written = []
        return {"folder": str(self.folder), "files": written}
