r"""A device turned by hand, in time, and recordings whose sensor changed while they were recorded.

:func:`simulate_hand` samples a smooth trajectory at ``fs`` Hz: the field's direction in the sensor
frame moves as a hand turns the device, its polar angle :math:`\vartheta` and azimuth :math:`\varphi`
driven by phases whose rates vary smoothly,

.. math:: \cos\vartheta = 1 - (1 - \cos\vartheta_\mathrm{cap})\,\frac{1 - \cos\psi(t)}{2}, \qquad
          \dot\psi = 2\pi f_\psi (1 + 0.5\,s_1(t)), \qquad \dot\varphi = 2\pi f_\varphi (1 + 0.5\,s_2(t)),

with :math:`s_k` smooth random functions in [-1, 1] (sums of sinusoids below 0.2 Hz), so the
directions stay within ``cap_angle`` of +Z (180: the whole sphere) and the device turns at up to
about 150 deg/s. The readings follow eq. (1) of :mod:`spherecal.simulate` (response matrix, offset,
isotropic Gaussian noise, optional rounding to counts).

:func:`with_change` applies one of :data:`CHANGES` to such a recording and returns the readings and,
for each reading, which true calibration holds there, so that a benchmark can say what a right
answer is: ``jump`` (the offset moves by ``size`` x field at the given fractions of the recording:
sessions appended, a remount), ``switching`` (the offset alternates between two values at ``rate``
Hz: a motor), ``drift`` (the offset moves linearly by ``size`` x field over the recording),
``gain`` (the response is multiplied by ``1 + size`` from the given fraction on: a range change,
the offset in counts scaling with it), ``remount`` (from the given fraction on, the sensor is
rotated by 90 degrees in the hard and soft iron of its vehicle: offset and matrix change),
``clip`` (each of the first ``axes`` axes reads no more than its value at the ``1 - size``
quantile: a range too small), ``repeat`` (the last reading is written ``size`` x n more times: a
stuck logger), ``shuffle`` (two sessions ``size`` x field apart, in random order).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .calibration import Calibration
from .errors import InputError
from .simulate import rotation

CHANGES = ("jump", "switching", "drift", "gain", "remount", "clip", "repeat", "shuffle")


@dataclass(frozen=True)
class HandRecording:
    """Readings in time order, their time stamps, and the true calibration of each reading.

    ``truths`` holds the distinct true calibrations and ``state`` the index into it of each reading
    (one state for a stationary recording; ``None`` entries of ``state`` are readings no calibration
    describes, e.g. clipped ones); ``field`` the true field vectors in the sensor frame.
    """

    raw: np.ndarray
    time: np.ndarray
    field: np.ndarray
    truths: tuple
    state: np.ndarray
    settings: dict

    @property
    def truth(self) -> Calibration:
        """The calibration of the last reading (the sensor as it is now)."""
        return self.truths[int(self.state[-1])] if self.state[-1] >= 0 else self.truths[0]

    def error(self, cal: Calibration, n: int = 2000, seed: int = 12345) -> dict:
        """RMS and maximum over the whole sphere of |calibrated| / field - 1 of ``cal`` against each
        true calibration: {"rms": [...], "max": [...]} (fractions)."""
        rng = np.random.default_rng(seed)
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        rms, mx = [], []
        for t in self.truths:
            raw = t.invert(u * t.field)
            e = np.linalg.norm(cal.apply(raw), axis=1) / cal.field - 1.0
            rms.append(float(np.sqrt(np.mean(e * e))))
            mx.append(float(np.abs(e).max()))
        return {"rms": rms, "max": mx}


def _smooth(t: np.ndarray, rng: np.random.Generator, k: int = 4, fmax: float = 0.2) -> np.ndarray:
    f = rng.uniform(0.02, fmax, k)
    ph = rng.uniform(0, 2 * np.pi, k)
    a = rng.uniform(0.5, 1.0, k)
    return np.sin(2 * np.pi * f[None] * t[:, None] + ph[None]) @ a / a.sum()


def hand_directions(n: int, fs: float, rng: np.random.Generator, cap_angle: float = 180.0) -> np.ndarray:
    """(n, 3) unit directions of the field in the sensor frame along a hand's smooth trajectory."""
    t = np.arange(n) / fs
    f_psi = rng.uniform(0.05, 0.1)
    f_phi = rng.uniform(0.25, 0.4) * rng.choice([-1.0, 1.0])
    psi = np.cumsum(2 * np.pi * f_psi * (1 + 0.5 * _smooth(t, rng))) / fs + rng.uniform(0, 2 * np.pi)
    phi = np.cumsum(2 * np.pi * f_phi * (1 + 0.5 * _smooth(t, rng))) / fs + rng.uniform(0, 2 * np.pi)
    c = np.cos(np.radians(min(max(cap_angle, 1.0), 180.0)))
    z = 1 - (1 - c) * (1 - np.cos(psi)) / 2
    rho = np.sqrt(np.maximum(1 - z * z, 0))
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


def simulate_hand(n: int = 3000, *, fs: float = 50.0, field: float = 48.0, offset=(0.2, -0.1, 0.4),
                  scale=(1.05, 0.95, 1.0), cross=(0.02, 0.01, -0.015), misalignment=(2.0, -1.0, 3.0),
                  noise: float = 0.005, cap_angle: float = 180.0, counts_per_unit: float | None = None,
                  seed: int = 0) -> HandRecording:
    """A device turned by hand (the module docstring); ``offset`` in field units, ``noise`` x field."""
    if n < 1 or not fs > 0:
        raise InputError(f"n, fs: expected a positive number of readings and rate, found {n}, {fs}")
    rng = np.random.default_rng(seed)
    kxy, kxz, kyz = cross
    D = rotation(*misalignment) @ (np.diag(np.asarray(scale, dtype=float))
                                   + np.array([[0, kxy, kxz], [kxy, 0, kyz], [kxz, kyz, 0]]))
    u = hand_directions(n, fs, rng, cap_angle)
    h = u * field
    o = np.asarray(offset, dtype=float) * field
    raw = h @ D.T + o + rng.normal(size=(n, 3)) * noise * field
    M = np.linalg.inv(D)
    if counts_per_unit:
        raw = np.round(raw * counts_per_unit)
        o, M = o * counts_per_unit, M / counts_per_unit
    truth = Calibration(o, M, field, model="full", method="truth")
    settings = dict(n=n, fs=fs, field=field, noise=noise, cap_angle=cap_angle, counts_per_unit=counts_per_unit,
                    seed=seed)
    return HandRecording(raw, np.arange(n) / fs, h, (truth,), np.zeros(n, dtype=int), settings)


def _response(cal: Calibration, h: np.ndarray) -> np.ndarray:
    """Noise-free raw readings of the true field vectors h under a true calibration."""
    return cal.invert(h)


def with_change(rec: HandRecording, kind: str, size: float, *, at=(0.5,), rate: float = 0.33, axes: int = 1,
                seed: int = 0) -> HandRecording:
    """``rec`` with one of :data:`CHANGES` (the module docstring); the noise of ``rec`` is kept."""
    if kind not in CHANGES:
        raise InputError(f"kind: expected one of {', '.join(CHANGES)}; found {kind!r}")
    rng = np.random.default_rng(seed + 7)
    t0 = rec.truths[0]
    n = len(rec.raw)
    noise = rec.raw - _response(t0, rec.field)  # each reading's noise (and rounding)
    F = t0.field

    def move(d):  # raw-unit offset that moves the calibrated readings by d (in field units)
        return np.linalg.solve(t0.matrix, np.asarray(d, dtype=float) * F)

    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    state = np.zeros(n, dtype=int)
    truths = [t0]
    settings = dict(rec.settings, change=kind, size=size)
    if kind in ("jump", "shuffle"):
        cuts = [int(round(a * n)) for a in (at if kind == "jump" else (0.5,))]
        for k, c in enumerate(cuts, start=1):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            truths.append(t0.replace(offset=truths[-1].offset + move(d * size)))
            state[c:] = k
    elif kind == "switching":
        period = 1.0 / rate
        state = (np.floor(rec.time / (period / 2)) % 2).astype(int)
        truths.append(t0.replace(offset=t0.offset + move(direction * size)))
    elif kind == "drift":
        k = 9  # the drift as 9 states for the scoring; the readings move continuously
        frac = np.arange(n) / max(n - 1, 1)
        for j in range(1, k):
            truths.append(t0.replace(offset=t0.offset + move(direction * size * j / (k - 1))))
        state = np.minimum((frac * (k - 1) + 0.5).astype(int), k - 1)
        raw = _response(t0, rec.field) + noise + np.outer(frac, move(direction * size))
        return replace(rec, raw=raw, truths=tuple(truths), state=state, settings=settings)
    elif kind == "gain":
        c = int(round(at[0] * n))
        g = 1.0 + size
        truths.append(Calibration(t0.offset * g, t0.matrix / g, F, model="full", method="truth"))
        state[c:] = 1
        noise = noise.copy()
        noise[c:] *= g
    elif kind == "remount":
        c = int(round(at[0] * n))
        R = rotation(90.0, 0.0, 0.0)  # the board turned a quarter about its X axis in the same vehicle
        M1 = t0.matrix @ R.T
        truths.append(Calibration(R @ t0.offset + move(direction * size), M1, F, model="full", method="truth"))
        state[c:] = 1
    if kind in ("jump", "switching", "gain", "remount", "shuffle"):
        raw = np.empty_like(rec.raw)
        for k, tr in enumerate(truths):
            m = state == k
            raw[m] = _response(tr, rec.field[m]) + noise[m]
        if rec.settings.get("counts_per_unit"):
            raw = np.round(raw)
        if kind == "shuffle":
            order = rng.permutation(n)
            raw, state = raw[order], state[order]
        return replace(rec, raw=raw, truths=tuple(truths), state=state, settings=settings)
    raw = rec.raw.copy()
    if kind == "clip":
        for j in range(int(axes)):
            limit = float(np.quantile(raw[:, j], 1.0 - size))
            raw[:, j] = np.minimum(raw[:, j], limit)
        return replace(rec, raw=raw, settings=settings)
    # repeat: the last reading written size x n more times
    extra = int(round(size * n))
    raw = np.concatenate([raw, np.repeat(raw[-1:], extra, axis=0)])
    time = np.concatenate([rec.time, rec.time[-1] + (np.arange(1, extra + 1)) / rec.settings["fs"]])
    return replace(rec, raw=raw, time=time, field=np.concatenate([rec.field, np.repeat(rec.field[-1:], extra, axis=0)]),
                   state=np.concatenate([state, np.full(extra, int(state[-1]))]), settings=settings)
