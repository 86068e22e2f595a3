r"""The calibration result: an immutable offset + matrix with an explicit convention.

Convention (the only one inside spherecal)::

    calibrated = matrix @ (raw - offset)        |calibrated| ~= field

``offset`` is the zero bias / hard-iron vector in the raw unit, ``matrix`` the 3x3 correction
(scale, cross-axis, soft iron; for an ellipsoid fit it is symmetric positive definite, after a
joint alignment it also holds a rotation). Exports to other conventions live in
:mod:`spherecal.export`.

The JSON file (``save`` / ``load``) is versioned: ``{"format": "spherecal.calibration",
"version": 1, "convention": ..., "units": {...}, "offset": [...], "matrix": [[...]], ...}``.
Files of a newer major version are refused with a message saying which version is needed.
Optional keys added within a version (``gyro_bias`` and ``mag_to_gyro``, written only by a
gyro-aided fit; ``offset_terms``, only by a fit with covariates) are ignored by readers that
predate them, so they do not change the version.
The file is strict JSON: a figure that could not be computed is ``null`` and ``notes`` names it.

Applying a calibration to readings it was not made for (:meth:`Calibration.match`): the median of
``|calibrated| / field`` over the readings (the first ``MATCH_READINGS`` finite ones) must lie in
``MATCH_RATIO[sensor]`` - 1/3 to 3 for a magnetometer (the Earth's field is 22-67 uT everywhere,
so one sensor's calibration used anywhere stays inside a factor 3) and 0.75 to 4/3 for an
accelerometer (gravity varies by 0.5 %; a log's median is that of still or slow motion). Outside
it the readings are of another unit, sensor, range setting or unit of measure, and ``spherecal
apply`` / ``heading`` refuse with exit 3 (``--force`` writes anyway). An RMS spread of
``|calibrated|`` about its median above ``MATCH_SPREAD`` (25 %) is warned about: a calibration of
another unit of the same model, or strong motion or disturbance in the readings.

Within the ratio, the readings must still be the ones the calibration describes: the offset and
gain they need on top of it, fitted by least squares to :math:`r_i/\tilde r - 1 \approx -u_i\cdot a + \gamma`
(:math:`r_i = \lVert y_i\rVert/F`, :math:`\tilde r` their median, :math:`u_i` the calibrated
directions: eq. (1) of :mod:`spherecal.fit.changes`), give the offset's move :math:`a` in field units.
When :math:`\lVert a\rVert` exceeds both ``MATCH_OFFSET`` (5 %) and 4 standard errors, and 3 times
the calibration's own predicted error, the hard iron has moved since the calibration (a remount,
parts changed near the sensor) or the calibration is another unit's: a problem (exit 3); above 1 %
it is a warning. A uniform
gain (another site's field intensity) is not. Readings scattering about the calibration far more
than the fit's own residual (``MATCH_SCATTER`` = 3 times, and 5 % of the field) are warned about.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field as dc_field, replace
from pathlib import Path
from typing import Any, Mapping

from numpy.typing import ArrayLike

import numpy as np

from .axes import parse as parse_axes
from .errors import InputError, SpherecalError
from .output import atomic_write, jsonable, read_small
from .quality import Quality

FORMAT_NAME = "spherecal.calibration"
FORMAT_VERSION = 1
CONVENTION = "calibrated = matrix @ (raw - offset)"
SENSORS = (None, "magnetometer", "accelerometer")
MATCH_RATIO = {"magnetometer": (1 / 3, 3.0), "accelerometer": (0.75, 4 / 3), None: (1 / 3, 3.0)}
MATCH_SPREAD = 0.25
MATCH_READINGS = 20000
MATCH_OFFSET, MATCH_OFFSET_SE, MATCH_OFFSET_WARN = 0.05, 4.0, 0.01
MATCH_SCATTER, MATCH_SCATTER_FLOOR = 3.0, 0.05


class CalibrationMismatch(SpherecalError):
    """The readings are not of the sensor, unit or setting the calibration was made for (exit 3)."""

    exit_code = 3


@dataclass(frozen=True)
class Match:
    """How well a calibration fits readings it is applied to (see the module docstring)."""

    n: int  # finite readings compared
    median_ratio: float  # median |calibrated| / field
    spread: float  # RMS of |calibrated| / median - 1
    problem: str | None  # why the calibration does not belong to these readings, or None
    warning: str | None  # a softer doubt, or None
MAX_FILE_BYTES = 64 << 20  # a calibration file is a few kB; anything this large is something else
MAX_DEPTH = 64  # nesting of the metadata object


def _frozen_array(a, shape, name) -> np.ndarray:
    try:
        arr = np.array(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected numbers of shape {shape}, found {a!r}") from exc
    if arr.shape != shape:
        raise InputError(f"{name}: expected shape {shape}, found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected finite numbers, found {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Calibration:
    """An immutable calibration: ``calibrated = matrix @ (raw - offset)``, ``|calibrated| ~= field``.

    Build one with :func:`spherecal.fit` or a named constructor (:meth:`identity`,
    :meth:`from_offset_matrix`, :meth:`from_offset_scale`, :meth:`from_ellipsoid`,
    :meth:`from_dict`, :meth:`load`).

    Parameters
    ----------
    offset : array_like, shape (3,)
        Zero bias / hard iron, in the raw unit.
    matrix : array_like, shape (3, 3)
        Scale, cross-axis and soft-iron correction (positive determinant, or negative for a declared
        mirroring axis remap).
    field : float
        The magnitude the calibrated readings have.
    model, method : str
        How it was made ("full", "axis", "sphere", "planar-...", and "robust", "manual", ...).
    sensor : {"magnetometer", "accelerometer"} or None
    units, calibrated_units : str or None
        The unit of the raw readings and of the calibrated values (None: as the raw ones).
    quality : Quality or None
        The fit's quality figures.
    metadata : mapping
        Where the readings came from and how they were fitted.
    axes : str or None
        An axis remap folded into the matrix (e.g. "-Y,+X,-Z", see :mod:`spherecal.axes`).
    gyro_bias : array_like, shape (3,), or None
        The gyroscope's bias estimated by a gyro-aided fit (:mod:`spherecal.fit.gyro`), in the
        gyroscope's unit.
    mag_to_gyro : array_like, shape (3, 3), or None
        The estimated rotation between the axes: ``v_gyro = mag_to_gyro @ v_calibrated`` (orthogonal;
        determinant -1 when the gyroscope's sign convention is left-handed).
    offset_terms : mapping of str to array_like, shape (3,), or None
        Offsets that move with covariates (:mod:`spherecal.fit.covariates`): the raw-unit offset per
        unit of each (current, throttle, temperature); ``offset`` is then the offset at zero of all.

    Examples
    --------
    >>> import numpy as np
    >>> cal = Calibration.from_offset_scale([1.0, 2.0, 3.0], [2.0, 2.0, 2.0], field=2.0)
    >>> cal.apply([2.0, 2.0, 3.0]).tolist()
    [2.0, 0.0, 0.0]
    >>> Calibration.loads(cal.to_json()).offset.tolist()
    [1.0, 2.0, 3.0]
    """

    offset: np.ndarray
    matrix: np.ndarray
    field: float
    model: str = "full"
    method: str = "manual"
    sensor: str | None = None
    units: str | None = None  # unit of the raw readings
    calibrated_units: str | None = None  # unit of the calibrated values (None: as the raw ones)
    quality: Any = None  # spherecal.fit.quality.Quality or None
    metadata: Mapping[str, Any] = dc_field(default_factory=dict)
    axes: str | None = None  # axis remap folded into the matrix (e.g. "-Y,+X,-Z"); see spherecal.axes
    gyro_bias: np.ndarray | None = None  # gyro-aided fit: the gyroscope's bias, in its unit
    mag_to_gyro: np.ndarray | None = None  # gyro-aided fit: v_gyro = mag_to_gyro @ v_calibrated
    offset_terms: Mapping[str, np.ndarray] | None = None  # covariates: raw-unit offset per unit of each

    def __post_init__(self):
        object.__setattr__(self, "offset", _frozen_array(self.offset, (3,), "offset"))
        object.__setattr__(self, "matrix", _frozen_array(self.matrix, (3, 3), "matrix"))
        f = float(self.field)
        if not (math.isfinite(f) and f > 0):
            raise InputError(f"field: expected a positive number, found {self.field!r}")
        object.__setattr__(self, "field", f)
        if self.gyro_bias is not None:
            object.__setattr__(self, "gyro_bias", _frozen_array(self.gyro_bias, (3,), "gyro_bias"))
        if self.mag_to_gyro is not None:
            G = _frozen_array(self.mag_to_gyro, (3, 3), "mag_to_gyro")
            if not np.allclose(G @ G.T, np.eye(3), atol=1e-6):
                raise InputError(f"mag_to_gyro: expected an orthogonal matrix, found {G.tolist()}")
            object.__setattr__(self, "mag_to_gyro", G)
        if self.offset_terms is not None:
            if not isinstance(self.offset_terms, Mapping) or not all(isinstance(k, str) for k in self.offset_terms):
                raise InputError("offset_terms: expected an object of covariate names to offset vectors per unit")
            object.__setattr__(self, "offset_terms", {k: _frozen_array(v, (3,), f"offset_terms.{k}")
                                                      for k, v in self.offset_terms.items()} or None)
        if self.sensor not in SENSORS:
            raise InputError(f"sensor: expected 'magnetometer', 'accelerometer' or None, found {_show(self.sensor)}")
        det = np.linalg.det(self.matrix)
        mirror = False
        if self.axes is not None:
            mirror = np.linalg.det(parse_axes(self.axes)) < 0
        if (det <= 0 and not mirror) or (mirror and det >= 0) or det == 0:
            raise InputError(
                "matrix: expected a matrix with positive determinant (no mirror, not singular"
                + (", or negative for the declared mirroring axis remap" if mirror else "")
                + f"), found det = {det:.3g}"
            )
        object.__setattr__(self, "metadata", dict(self.metadata))

    # ---- named constructors -------------------------------------------------------------
    @classmethod
    def identity(cls, field: float = 1.0, **kw: Any) -> "Calibration":
        """No correction: offset 0, matrix I.

        Parameters
        ----------
        field : float
            The field the readings already have.
        **kw
            Other fields of the calibration (units, sensor, ...).

        Returns
        -------
        Calibration
        """
        return cls(np.zeros(3), np.eye(3), field, **kw)

    @classmethod
    def from_offset_matrix(cls, offset: ArrayLike, matrix: ArrayLike, field: float = 1.0, **kw: Any) -> "Calibration":
        """From an offset and a matrix in spherecal's convention.

        Parameters
        ----------
        offset : array_like, shape (3,)
        matrix : array_like, shape (3, 3)
        field : float
        **kw
            Other fields of the calibration.

        Returns
        -------
        Calibration
        """
        return cls(offset, matrix, field, **kw)

    @classmethod
    def from_offset_scale(cls, offset: ArrayLike, scale: ArrayLike, field: float = 1.0, **kw: Any) -> "Calibration":
        """Per-axis gains only: ``calibrated_i = scale_i * (raw_i - offset_i)``.

        Parameters
        ----------
        offset, scale : array_like, shape (3,)
        field : float
        **kw
            Other fields of the calibration (the model defaults to "axis").

        Returns
        -------
        Calibration
        """
        kw.setdefault("model", "axis")
        return cls(offset, np.diag(np.asarray(scale, dtype=float)), field, **kw)

    @classmethod
    def from_ellipsoid(cls, centre: ArrayLike, shape: ArrayLike, field: float = 1.0, **kw: Any) -> "Calibration":
        """From the ellipsoid ``(x - centre)^T shape (x - centre) = 1`` (shape positive definite).

        The matrix is ``field * sqrtm(shape)``, the symmetric square root.

        Parameters
        ----------
        centre : array_like, shape (3,)
        shape : array_like, shape (3, 3)
            Symmetric positive definite.
        field : float
        **kw
            Other fields of the calibration.

        Returns
        -------
        Calibration

        Raises
        ------
        InputError
            ``shape`` is not positive definite.
        """
        A = _frozen_array(shape, (3, 3), "shape")
        A = 0.5 * (A + A.T)
        w, V = np.linalg.eigh(A)
        if w[0] <= 0:
            raise InputError(f"shape: expected a positive definite matrix, found eigenvalues {w.tolist()}")
        return cls(centre, float(field) * (V * np.sqrt(w)) @ V.T, field, **kw)

    # ---- use ------------------------------------------------------------------------------
    def apply(self, raw: ArrayLike, covariates: Mapping[str, ArrayLike] | None = None) -> np.ndarray:
        """Calibrate raw readings.

        Parameters
        ----------
        raw : array_like, shape (3,) or (n, 3)
            Readings in the raw unit (the sensor's native axes).
        covariates : mapping of str to array_like, optional
            The value of each covariate of ``offset_terms`` at each reading (a scalar or shape (n,));
            without them the offset is the one at zero of every covariate.

        Returns
        -------
        numpy.ndarray
            ``matrix @ (raw - offset - sum_j offset_terms[j] * covariates[j])``, the same shape.

        Raises
        ------
        InputError
            Readings of the wrong shape, or a covariate of ``offset_terms`` missing from ``covariates``.
        """
        x = np.asarray(raw, dtype=float)
        if x.shape[-1:] != (3,):
            raise InputError(f"raw: expected shape (3,) or (n, 3), found {x.shape}")
        b = self.offset
        if covariates is not None and self.offset_terms:
            missing = [k for k in self.offset_terms if k not in covariates]
            if missing:
                raise InputError(f"covariates: the calibration's offset moves with {', '.join(missing)}; give their "
                                 "values too")
            b = b + sum(np.multiply.outer(np.asarray(covariates[k], dtype=float), v) for k, v in self.offset_terms.items())
        return (x - b) @ self.matrix.T

    def magnitude_error(self, raw: ArrayLike) -> np.ndarray:
        """The magnitude error of each calibrated reading.

        Parameters
        ----------
        raw : array_like, shape (3,) or (n, 3)

        Returns
        -------
        numpy.ndarray, shape (n,)
            ``|calibrated| - field``.
        """
        return np.linalg.norm(np.atleast_2d(self.apply(raw)), axis=1) - self.field

    def match(self, raw: ArrayLike, where: str = "the readings") -> Match:
        """Do these raw readings look like the ones this calibration was made for?

        The rule is in the module docstring; nothing is raised: callers decide to refuse or to warn.

        Parameters
        ----------
        raw : array_like, shape (n, 3)
        where : str
            How the readings are named in the messages.

        Returns
        -------
        Match
            The median calibrated magnitude over the field, its spread, and a problem or a warning.
        """
        x = np.asarray(raw, dtype=float).reshape(-1, 3)
        x = x[np.all(np.isfinite(x), axis=1)][:MATCH_READINGS]
        with np.errstate(over="ignore", invalid="ignore"):
            r = np.linalg.norm(self.apply(x), axis=1) / self.field if len(x) else np.zeros(0)
        r = r[np.isfinite(r)]
        if not len(r):
            return Match(0, math.nan, math.nan, None, None)
        med = float(np.median(r))
        spread = float(np.sqrt(np.mean((r / med - 1.0) ** 2))) if med > 0 else math.inf
        lo, hi = MATCH_RATIO.get(self.sensor, MATCH_RATIO[None])
        unit = self.calibrated_units or self.units or "raw units"
        problem = warning = None
        if not lo <= med <= hi:
            what = {"magnetometer": "a magnetometer (the Earth's field is 22-67 uT everywhere)",
                    "accelerometer": "an accelerometer (gravity is the same everywhere to 0.5 %)"}.get(
                        self.sensor, "the same sensor")
            problem = (f"{where} do not fit this calibration: their calibrated magnitude is {med:.3g} x the field "
                       f"{self.field:.6g} {unit} (median of {len(r)} readings), where {what} gives "
                       f"{lo:.2g} to {hi:.2g} x: is the calibration of another sensor, unit, range setting or unit of "
                       "measure?")
        elif spread > MATCH_SPREAD:
            warning = (f"the calibrated magnitudes of {where} spread by {100 * spread:.0f} % RMS (a good calibration "
                       "of the same sensor gives a few %): a calibration of another unit of the same model, or "
                       "strong motion or disturbance in the readings")
        if problem is None and len(r) >= 20 and med > 0:
            moved, se, left = self._moved_offset(x, med)
            own = self.quality.predicted_norm_error_percent / 100 if self.quality is not None else math.nan
            if moved > MATCH_OFFSET and moved > MATCH_OFFSET_SE * se and not moved <= 3 * own:
                problem = (f"{where} do not fit this calibration: its offset is {100 * moved:.3g} % of the field "
                           f"(+-{100 * se:.2g} %) off for them, where the calibration promises "
                           + (f"{100 * own:.2g} %" if math.isfinite(own) else "far less")
                           + ": the hard iron moved since it was made (a remount, parts changed near the sensor) "
                           "or it is another unit's calibration")
            if problem is None and warning is None and moved > MATCH_OFFSET_WARN and moved > MATCH_OFFSET_SE * se \
                    and not moved <= 3 * own:
                warning = (f"this calibration's offset is {100 * moved:.2g} % of the field off for {where}: the hard "
                           "iron moved a little since it was made; fit them again for the calibration's own accuracy")
            res = self.quality.residual_rms_percent / 100 if self.quality is not None else math.nan
            if problem is None and warning is None and left > max(MATCH_SCATTER * res, MATCH_SCATTER_FLOOR):
                warning = (f"{where} scatter by {100 * left:.3g} % of the field about this calibration, where its own "
                           f"readings scattered by {100 * res:.2g} %: motion or disturbances in them, or another unit")
        return Match(len(r), med, spread, problem, warning)

    def _moved_offset(self, x: np.ndarray, med: float) -> tuple[float, float, float]:
        """(|a|, its standard error, RMS left) of the offset move the readings need (module docstring)."""
        with np.errstate(over="ignore", invalid="ignore"):
            y = self.apply(x) / self.field
        n = np.linalg.norm(y, axis=1)
        ok = np.isfinite(n) & (n > 0)
        if np.count_nonzero(ok) < 20:
            return 0.0, math.inf, 0.0
        y, n = y[ok], n[ok]
        e = n / med - 1.0
        Z = np.column_stack([-y / n[:, None], np.ones(len(n))])
        A = Z.T @ Z
        A += (1e-9 * np.trace(A) + 1e-300) * np.eye(4)
        th = np.linalg.solve(A, Z.T @ e)
        left = e - Z @ th
        s2 = float(left @ left) / max(len(e) - 4, 1)
        C = s2 * np.linalg.inv(A)
        a = th[:3]
        moved = float(np.linalg.norm(a))
        d = a / moved if moved > 0 else np.array([1.0, 0.0, 0.0])
        return moved, float(np.sqrt(max(d @ C[:3, :3] @ d, 0.0))), float(np.sqrt(np.mean(left * left)))

    def invert(self, calibrated: ArrayLike) -> np.ndarray:
        """The raw readings that calibrate to ``calibrated`` (useful for simulation and tests).

        Parameters
        ----------
        calibrated : array_like, shape (3,) or (n, 3)

        Returns
        -------
        numpy.ndarray
            ``matrix^-1 calibrated + offset``.
        """
        y = np.asarray(calibrated, dtype=float)
        return np.linalg.solve(self.matrix, y.T).T + self.offset

    def replace(self, **kw: Any) -> "Calibration":
        """A copy with some fields changed (checked again).

        Parameters
        ----------
        **kw
            Fields of the calibration.

        Returns
        -------
        Calibration
        """
        return replace(self, **kw)

    # ---- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The JSON object of the file.

        Numbers that are not finite (a figure that could not be computed) are null, and ``notes``
        names them: the object always dumps as strict JSON.

        Returns
        -------
        dict
            ``format``, ``version``, ``convention``, ``units``, ``offset``, ``matrix``, ``field``,
            ``quality``, ``metadata``...
        """
        q = self.quality.to_dict() if self.quality is not None and hasattr(self.quality, "to_dict") else self.quality
        nulls: list = []
        if self.quality is not None and hasattr(self.quality, "__dataclass_fields__"):
            for name in self.quality.__dataclass_fields__:
                _nonfinite(getattr(self.quality, name), f"quality.{name}", nulls)
        meta = jsonable(self.metadata, "metadata", nulls)
        d = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "convention": CONVENTION,
            "sensor": self.sensor,
            "model": self.model,
            "method": self.method,
            "units": {"raw": self.units, "calibrated": self.calibrated_units or self.units},
            "axes": self.axes,
            "field": self.field,
            "offset": self.offset.tolist(),
            "matrix": self.matrix.tolist(),
            "quality": jsonable(q, "quality", []),
            "metadata": meta,
        }
        if self.gyro_bias is not None:
            d["gyro_bias"] = self.gyro_bias.tolist()
        if self.mag_to_gyro is not None:
            d["mag_to_gyro"] = self.mag_to_gyro.tolist()
        if self.offset_terms:
            d["offset_terms"] = {k: v.tolist() for k, v in self.offset_terms.items()}
        if nulls:
            d["notes"] = [NULL_NOTE + ", ".join(nulls)]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Calibration":
        """A calibration from its JSON object, every key checked for its type.

        Parameters
        ----------
        d : mapping
            The object of :meth:`to_dict` (a newer major version is refused).

        Returns
        -------
        Calibration

        Raises
        ------
        InputError
            A key is missing or of the wrong type, naming it (a file edited by hand or by a hostile
            tool never crashes later).
        """
        if not isinstance(d, Mapping):
            raise InputError(f"calibration: expected a JSON object, found {_kind(d)}")
        if d.get("format") != FORMAT_NAME:
            raise InputError(
                f"calibration: expected \"format\": \"{FORMAT_NAME}\", found {_show(d.get('format'))}; "
                "is this a spherecal calibration file?"
            )
        version = d.get("version")
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise InputError(f"calibration: expected an integer \"version\" >= 1, found {_show(version)}")
        if version > FORMAT_VERSION:
            raise InputError(
                f"calibration: file format version {version} is newer than this spherecal "
                f"understands ({FORMAT_VERSION}); upgrade spherecal to read it"
            )
        if d.get("convention", CONVENTION) != CONVENTION:
            raise InputError(
                f"calibration: expected convention {CONVENTION!r}, found {_show(d.get('convention'))}"
            )
        for key in ("offset", "matrix", "field"):
            if key not in d:
                raise InputError(f"calibration: the key {key!r} is missing")
        offset = _numbers(d["offset"], (3,), "offset")
        matrix = _numbers(d["matrix"], (3, 3), "matrix")
        field = _number(d["field"], "field")
        units = d.get("units")
        if units is None:
            units = {}
        if not isinstance(units, Mapping):
            raise InputError(f"units: expected an object such as {{\"raw\": \"uT\", \"calibrated\": \"uT\"}}, "
                             f"found {_kind(units)}")
        raw_u = _unit(units.get("raw"), "units.raw")
        cal_u = _unit(units.get("calibrated"), "units.calibrated")
        sensor = d.get("sensor")
        if sensor not in SENSORS:
            raise InputError(f"sensor: expected \"magnetometer\", \"accelerometer\" or null, found {_show(sensor)}")
        model = _text(d.get("model", "full"), "model")
        method = _text(d.get("method", "manual"), "method")
        axes = d.get("axes")
        if axes is not None and not isinstance(axes, str):
            raise InputError(f"axes: expected a remap such as \"-Y,+X,-Z\" or null, found {_kind(axes)}")
        metadata = d.get("metadata")
        if metadata is None:
            metadata = {}
        if not isinstance(metadata, Mapping):
            raise InputError(f"metadata: expected an object, found {_kind(metadata)}")
        _check_depth(metadata, "metadata")
        quality = d.get("quality")
        if quality is not None:
            quality = _quality(quality)
        gyro = {k: _numbers(d[k], shape, k) for k, shape in (("gyro_bias", (3,)), ("mag_to_gyro", (3, 3)))
                if d.get(k) is not None}
        terms = d.get("offset_terms")
        if terms is not None:
            if not isinstance(terms, Mapping):
                raise InputError(f"offset_terms: expected an object of covariate names to [x, y, z], found {_kind(terms)}")
            gyro["offset_terms"] = {str(k): _numbers(v, (3,), f"offset_terms.{k}") for k, v in terms.items()}
        return cls(
            offset=offset,
            matrix=matrix,
            field=field,
            model=model,
            method=method,
            sensor=sensor,
            units=raw_u,
            calibrated_units=None if cal_u == raw_u else cal_u,
            quality=quality,
            metadata=metadata,
            axes=axes,
            **gyro,
        )

    def to_json(self, indent: int = 2) -> str:
        """The file's text: strict JSON (no NaN or Infinity; see :meth:`to_dict`).

        Parameters
        ----------
        indent : int

        Returns
        -------
        str
        """
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    def save(self, path: str | Path) -> Path:
        """Write the JSON file atomically (a temporary file renamed over ``path``).

        Parameters
        ----------
        path : str or pathlib.Path

        Returns
        -------
        pathlib.Path
            The file written.
        """
        return atomic_write(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """A calibration from its JSON file (:meth:`save`), every key checked.

        Parameters
        ----------
        path : str or pathlib.Path

        Returns
        -------
        Calibration

        Raises
        ------
        InputError
            The file cannot be read, is not a calibration, or a key is wrong.
        """
        p = Path(path)
        data = read_small(p, MAX_FILE_BYTES, "a calibration JSON file",
                          "The calibration comes first, e.g. spherecal apply CAL.json FILE")
        return cls.loads(data, where=str(p))

    @classmethod
    def loads(cls, data: str | bytes, where: str = "calibration") -> "Calibration":
        """A calibration from the text (or bytes) of its JSON file.

        Parameters
        ----------
        data : str or bytes
        where : str
            How the source is named in the messages.

        Returns
        -------
        Calibration

        Raises
        ------
        InputError
            Not JSON, not a calibration, or a key is wrong.
        """
        if isinstance(data, (bytes, bytearray)):
            try:
                text = bytes(data).decode("utf-8-sig")
            except UnicodeDecodeError as exc:
                raise InputError(f"{where}: not a text file (byte {exc.start} is not UTF-8); expected a calibration "
                                 "JSON file written by spherecal fit -o") from None
        else:
            text = data
        if "\x00" in text:
            raise InputError(f"{where}: holds NUL bytes: a binary file, expected a calibration JSON file")
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            hint = ""
            if exc.lineno == 1 and exc.colno == 1 and "," in text.split("\n", 1)[0]:
                hint = "; is this a recording? The calibration comes first, e.g. spherecal apply CAL.json FILE"
            raise InputError(f"{where}: not valid JSON (line {exc.lineno}: {exc.msg}){hint}") from None
        except RecursionError:
            raise InputError(f"{where}: the JSON is nested too deeply to be a calibration file") from None
        except ValueError as exc:  # an integer of more than sys.get_int_max_str_digits() digits
            raise InputError(f"{where}: holds a number with thousands of digits; a calibration file holds "
                             f"ordinary numbers ({str(exc).split(':')[0]})") from None
        try:
            return cls.from_dict(d)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None

    def __repr__(self) -> str:
        np_opts = dict(precision=6, suppress_small=True)
        return (
            f"Calibration(model={self.model!r}, field={self.field:.6g}, "
            f"offset={np.array2string(self.offset, **np_opts)}, "
            f"matrix={np.array2string(self.matrix, **np_opts).replace(chr(10), '')})"
        )


NULL_NOTE = "null marks a figure that could not be computed (not a finite number): "


def _nonfinite(v, path: str, out: list) -> None:
    """Append ``path`` to ``out`` when ``v`` is or holds a number that is not finite."""
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(float(v)):
            out.append(path)
        return
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            out.append(path)
        return
    if isinstance(v, (list, tuple)):
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            for i, x in enumerate(v):
                _nonfinite(x, f"{path}[{i}]", out)
            return
        if not np.all(np.isfinite(a)):
            out.append(path)
    elif isinstance(v, Mapping):
        for k, x in v.items():
            _nonfinite(x, f"{path}.{k}", out)


# ---- checks of a calibration file's values ------------------------------------------------------
def _kind(v) -> str:
    """What a JSON value is, in words (for messages)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"the boolean {str(v).lower()}"
    if isinstance(v, str):
        return f"the string {_show(v)}"
    if isinstance(v, (int, float)):
        return f"the number {_show(v)}"
    if isinstance(v, Mapping):
        return "an object"
    if isinstance(v, (list, tuple)):
        return f"a list of {len(v)}"
    return type(v).__name__


def _show(v, limit: int = 60) -> str:
    """A short, printable repr (huge integers and long strings abbreviated)."""
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 10**40:
        return f"an integer of {int(v.bit_length() * 0.30103) + 1} digits"
    if isinstance(v, (list, tuple, Mapping)):
        return _kind(v)
    r = repr(v)
    r = "".join(ch if ch.isprintable() else "?" for ch in r)
    return r if len(r) <= limit else r[:limit - 3] + "..."


def _number(v, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"{name}: expected a number, found {_kind(v)}")
    if not _isnum(v):
        raise InputError(f"{name}: expected a finite number, found {_show(v)}")
    return float(v)


def _numbers(v, shape: tuple, name: str) -> list:
    if len(shape) == 0:
        return _number(v, name)
    if not isinstance(v, (list, tuple)):
        raise InputError(f"{name}: expected a list of {shape[0]} {'numbers' if len(shape) == 1 else 'rows'}, "
                         f"found {_kind(v)}")
    if len(v) != shape[0]:
        raise InputError(f"{name}: expected {shape[0]} {'numbers' if len(shape) == 1 else 'rows'}, found {len(v)}")
    return [_numbers(x, shape[1:], f"{name}[{i}]") for i, x in enumerate(v)]


def _unit(v, name: str):
    if v is None:
        return None
    if not isinstance(v, str):
        raise InputError(f"{name}: expected a unit name such as \"uT\" or null, found {_kind(v)}")
    from .units import canonical

    return canonical(v, what=name)


def _text(v, name: str) -> str:
    if not isinstance(v, str):
        raise InputError(f"{name}: expected a string, found {_kind(v)}")
    if len(v) > 200 or not v.isprintable():
        raise InputError(f"{name}: expected a short name, found {_show(v)}")
    return v


def _check_depth(v, name: str) -> None:
    """Refuse objects nested deeper than MAX_DEPTH (iteratively: no recursion to exhaust)."""
    stack = [(v, 1)]
    while stack:
        x, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise InputError(f"{name}: nested deeper than {MAX_DEPTH} levels; a calibration's metadata is a "
                             "few levels deep")
        if isinstance(x, Mapping):
            stack.extend((y, depth + 1) for y in x.values())
        elif isinstance(x, (list, tuple)):
            stack.extend((y, depth + 1) for y in x)


def _quality(q):
    """A Quality from its JSON object, every figure checked for its type."""
    if not isinstance(q, Mapping):
        raise InputError(f"quality: expected an object or null, found {_kind(q)}")
    _check_depth(q, "quality")
    for f in Quality.__dataclass_fields__.values():
        if f.name not in q or q[f.name] is None:
            continue
        v, name = q[f.name], f"quality.{f.name}"
        default = f.default
        if isinstance(default, bool):
            ok = isinstance(v, bool)
        elif f.name in ("n_samples", "n_fitted", "n_outliers", "n_dropped"):
            ok = isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**63
        elif isinstance(default, float):
            ok = _isnum(v) or (isinstance(v, float) and math.isnan(v))  # files of older versions held NaN
        elif isinstance(default, str) or f.name == "advice":
            ok = isinstance(v, str)
        elif f.name == "model_scores":
            ok = isinstance(v, Mapping) and all(x is None or (isinstance(x, (int, float)) and not isinstance(x, bool))
                                                for x in v.values())
        elif f.name in ("warnings", "held"):
            ok = isinstance(v, list) and all(isinstance(x, str) for x in v)
        elif f.name in ("outliers", "cell_counts"):
            ok = isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        elif f.name == "offset_std":
            ok = isinstance(v, list) and len(v) == 3 and all(x is None or _isnum(x) for x in v)
        elif f.name == "matrix_std":
            ok = isinstance(v, list) and len(v) == 3 and all(
                isinstance(r, list) and len(r) == 3 and all(x is None or _isnum(x) for x in r) for r in v)
        elif f.name == "covariance":
            ok = isinstance(v, list) and (len(v) in (0, 13)) and all(
                isinstance(r, list) and len(r) == 13 and all(x is None or _isnum(x) for x in r) for r in v)
        elif f.name == "empty_regions":
            ok = isinstance(v, list) and all(
                isinstance(r, Mapping) and isinstance(r.get("cells"), int) and isinstance(r.get("around"), str)
                and isinstance(r.get("direction"), list) and len(r["direction"]) == 3
                and all(_isnum(x) for x in r["direction"]) for r in v)
        else:
            ok = True
        if not ok:
            raise InputError(f"{name}: malformed ({_kind(v)}); the quality figures are written by spherecal fit, "
                             "do not edit them (or remove the \"quality\" key)")
    nan = float("nan")
    kw = dict(q)
    if isinstance(kw.get("offset_std"), list):  # null: a figure that could not be computed
        kw["offset_std"] = [nan if x is None else x for x in kw["offset_std"]]
    for key in ("matrix_std", "covariance"):
        if isinstance(kw.get(key), list):
            kw[key] = [[nan if x is None else x for x in r] for r in kw[key]]
    try:
        return Quality.from_dict(kw)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise InputError(f"quality: malformed ({exc}); remove the \"quality\" key or fit again") from None


def _isnum(x) -> bool:
    """A finite JSON number (not a boolean; an integer too large for a float is not)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False
