r"""Step 7 of the pipeline: from a solution in normalised coordinates to a :class:`Calibration`.

Back to physical units
    offset :math:`= c + s\,P b`, matrix :math:`= F\,M_n/s` with :math:`F` the requested field or,
    without one, the radius of the sphere of equal volume :math:`s\det(M_n)^{-1/3}`; the matrix is
    made symmetric positive definite (a scale that went to zero is refused).

Planar reduced model (:math:`d = 2`, :mod:`spherecal.fit.planar`)
    :math:`M = (P M_n P^\top + \bar m\,n n^\top)/s` with :math:`\bar m = \sqrt{\det M_n}` the mean
    in-plane scale, :math:`n` the plane's normal and, for a nearly level plane, a rotation taking
    :math:`n` onto the nearest sensor axis; the offset keeps the mean reading along :math:`n` (the
    normalisation centre), so the calibrated readings lie in the plane and their magnitude is the
    in-plane field.

Everything that flows from the estimation stages to the result is one frozen :class:`Solution`.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field, replace

import numpy as np

from ..calibration import Calibration
from ..errors import InsufficientDataError
from . import quality as quality_mod, uncertainty
from .geometric import matrix_of, params_of
from .prepare import Prepared


@dataclass(frozen=True)
class Frame:
    """Normalisation and, for the planar model, the in-plane basis.

    ``c``, ``s`` the centre and scale of the normalisation, ``P`` (3, d) the orthonormal basis of the
    fitted coordinates, ``normal`` the held direction and ``level`` the rotation taking it onto the
    nearest sensor axis (planar model only).
    """

    c: np.ndarray
    s: float
    P: np.ndarray
    normal: np.ndarray | None = None
    level: np.ndarray | None = None

    @property
    def d(self) -> int:
        """Dimension of the fitted coordinates (3, or 2 for the planar model)."""
        return self.P.shape[1]


@dataclass(frozen=True)
class Solution:
    """What the estimation stages hand to :func:`assemble`.

    ``theta`` the parameters (b, m) in normalised coordinates of ``model``; ``cov`` their posterior
    covariance; ``sigma`` the robust residual scale; ``inlier`` a mask over the prepared readings;
    ``cv`` the cross-validated residual (relative, NaN when not computed); ``scores`` the model
    ladder's BIC; ``held`` the parameters held and why; ``n_fitted`` the readings the refinement
    used and ``basis`` how they were chosen; ``prior_held`` the shape terms the prior held;
    ``planar_note`` and ``model_name`` for the planar model; ``paper_axes`` for the paper baseline;
    ``corr_time`` the residuals' correlation time; ``notes`` entries for the metadata's ``fit``.
    """

    theta: np.ndarray
    model: str
    frame: Frame
    cov: np.ndarray
    sigma: float
    inlier: np.ndarray
    cv: float = float("nan")
    scores: dict = dc_field(default_factory=dict)
    held: tuple = ()
    n_fitted: int = 0
    basis: str = "all samples"
    prior_held: tuple = ()
    planar_note: str | None = None
    model_name: str | None = None
    paper_axes: np.ndarray | None = None
    corr_time: float = 1.0
    notes: dict = dc_field(default_factory=dict)


def positive_definite(Mn: np.ndarray) -> np.ndarray:
    """The symmetric positive definite matrix nearest in eigen-structure, or a refusal when a scale
    collapsed to zero."""
    Mn = 0.5 * (Mn + Mn.T)
    w, V = np.linalg.eigh(Mn)
    if not np.all(np.isfinite(w)) or np.min(np.abs(w)) < 1e-9 * np.max(np.abs(w)):
        raise InsufficientDataError(
            "samples: the fit collapsed (a scale went to zero): the readings do not determine an "
            "ellipsoid; rotate the device through all orientations"
        )
    return (V * np.abs(w)) @ V.T


def physical(theta: np.ndarray, model: str, frame: Frame, field: float | None):
    """(offset, matrix, F) in raw units from normalised parameters (see the module docstring);
    ``theta`` of shape (k, p) gives them for k parameter vectors at once: (k, 3), (k, 3, 3), (k,)."""
    th = np.asarray(theta, dtype=float)
    if th.ndim == 1:
        b, M, F = physical(th[None], model, frame, field)
        return b[0], M[0], float(F[0])
    d = frame.d
    Mn = matrix_of(model, d, th[:, d:])
    b = frame.c + frame.s * (th[:, :d] @ frame.P.T)
    det = np.abs(np.linalg.det(Mn))
    if d == 3:
        Mu = Mn / frame.s
        F = np.full(len(th), float(field)) if field is not None else frame.s * det ** (-1.0 / 3.0)
        return b, F[:, None, None] * Mu, F
    nrm = frame.normal  # b keeps the mean reading along the normal (c is the mean)
    mbar = np.sqrt(det)
    Mu = (frame.P @ Mn @ frame.P.T + mbar[:, None, None] * np.outer(nrm, nrm)) / frame.s
    if frame.level is not None:
        Mu = frame.level @ Mu
    F = np.full(len(th), float(field)) if field is not None else frame.s / mbar
    return b, F[:, None, None] * Mu, F


def assemble(prep: Prepared, sol: Solution, *, field, method, sensor, units, calibrated_units,
             metadata: dict) -> Calibration:
    """The :class:`Calibration` of a solution: physical units, uncertainty, quality figures."""
    frame, model = sol.frame, sol.model
    d = frame.d
    Mn = positive_definite(matrix_of(model, d, sol.theta[d:]))
    theta = np.concatenate([sol.theta[:d], params_of(model, d, Mn)])
    offset, M, F = physical(theta, model, frame, field)
    if sol.paper_axes is not None and field is None:
        F = float(np.prod(sol.paper_axes) ** (1 / 3))  # the paper's own field: geometric mean of a, b, c
        M = F * np.diag(1.0 / sol.paper_axes)
    if not (np.all(np.isfinite(offset)) and np.all(np.isfinite(M)) and np.isfinite(F)):
        raise InsufficientDataError("samples: the fit did not converge to finite values; rotate the device "
                                    "through more orientations")
    finite_cov = np.all(np.isfinite(sol.cov))
    phys_cov = uncertainty.physical_covariance(
        lambda ts: physical(ts, model, frame, field), theta, sol.cov) if finite_cov else None
    pred = uncertainty.predictions(theta, model, d, sol.cov) if finite_cov else \
        {"norm_rms": np.inf, "norm_max": np.inf, "direction_rms": np.inf, "heading_rms": np.inf}
    q = quality_mod.summarise(
        raw=prep.x, offset=offset, M=M, F=F, inlier=sol.inlier, project=None, planar=d == 2,
        sigma_rel=sol.sigma * float(np.trace(Mn)) / d, phys_cov=phys_cov, predictions=pred,
        cv_rms=sol.cv * 100, model_scores=sol.scores, held=sol.held, n_dropped=prep.n_dropped,
        n_fitted=sol.n_fitted, basis=sol.basis, sensor=sensor, planar_note=sol.planar_note,
        prior_held=sol.prior_held, n_total=prep.n_total, field_given=field is not None, tau=sol.corr_time,
        n_rejected=prep.rejected_count, n_unmeasured=prep.n_repeated + prep.n_saturated,
    )
    q = replace(q, n_repeated=prep.n_repeated, n_saturated=prep.n_saturated,
                saturated=tuple(r.to_dict() for r in prep.rails),
                saturated_rows=tuple(int(i) for i in prep.rail_rows) if prep.rail_rows is not None else ())
    if len(q.outliers) or len(prep.rejected):
        rows = np.union1d(prep.idx[np.asarray(q.outliers, dtype=np.int64)], prep.rejected)
        q = replace(q, outliers=tuple(int(i) for i in rows))
    meta = dict(metadata)
    if sol.notes:
        meta["fit"] = {**meta.get("fit", {}), **sol.notes}
    return Calibration(offset, M, F, model=sol.model_name or model, method=method, quality=q, metadata=meta,
                       sensor=sensor, units=units, calibrated_units=calibrated_units)
