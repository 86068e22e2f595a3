r"""``spherecal demo``: what spherecal is for, on a real recording shipped with it.

The bundled QMC5883L recording (22 743 raw int16 readings of a module turned by hand, the first 60 s
lying still) is calibrated four ways, each by spherecal's default fit (``method="robust"``) and by the
published baseline this project starts from (``method="paper"``: the mean as the centre, then least
squares for :math:`1/a^2, 1/b^2, 1/c^2`):

1. the whole recording;
2. the same with 2 % of the readings torn (one axis at the int16 limit, as a dropped serial byte or an
   overflow gives);
3. only the readings whose field points into the upper half (+Z) - a device turned face up only;
4. only those within 60 degrees of +Z - a device barely tilted.

For each: the residual (RMS of :math:`|c| - F` over the readings, in % of the field :math:`F`) before
and after, the error over the *whole* sphere that the fit predicts from its own uncertainty, and the
error it actually has there: with :math:`C_0` spherecal's fit of the whole recording (the best
reference a real sensor has) and :math:`u_i` 4000 directions uniform on the sphere,

.. math:: e = \mathrm{RMS}_i\left(|C(C_0^{-1}(F_0 u_i))| / F_C - 1\right). \qquad (1)

Then the outliers set aside and the verdict: spherecal's refusal rules (:func:`spherecal.fit.checks.refusals`)
applied to both methods' numbers. The baseline has no checks of its own; its numbers are reported as
they come. The noise floor is the scatter of :math:`|C_0(x)|` over the initial still period.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import SpherecalError
from . import common
from .common import Subparsers

GLITCH_SHARE = 0.02
GLITCH_SEED = 7
CAP_DEG = 60.0


def demo_path() -> Path:
    """The bundled recording.

    Returns
    -------
    Path
        ``spherecal/data/qmc5883l_noisy.csv``, a QMC5883L magnetometer turned by hand (MIT,
        github.com/tomisuarez2/MagnetometerCalibration).
    """
    return Path(__file__).resolve().parent.parent / "data" / "qmc5883l_noisy.csv"


def add_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``demo`` to the subcommands.

    Parameters
    ----------
    subparsers : Subparsers
        What :meth:`argparse.ArgumentParser.add_subparsers` returned.

    Returns
    -------
    argparse.ArgumentParser
        The command's parser (its ``run`` default is :func:`run`).
    """
    p = subparsers.add_parser("demo", help="see what spherecal is for, on a real recording shipped with it",
                              description="Calibrate the bundled QMC5883L magnetometer recording: whole, with glitches "
                                          "and as a partial sphere, beside the published mean-centred baseline.")
    p.add_argument("-o", "--output", help="also write the calibration of the whole recording (JSON)")
    p.set_defaults(run=run)
    return p


def glitched(x: np.ndarray, share: float = GLITCH_SHARE, seed: int = GLITCH_SEED) -> tuple[np.ndarray, np.ndarray]:
    """A copy of ``x`` with ``share`` of the readings torn: one axis at -32768 or 32767.

    Parameters
    ----------
    x : numpy.ndarray
        Readings, shape (n, 3).
    share : float
        Share of the readings to tear.
    seed : int
        Random seed.

    Returns
    -------
    tuple of numpy.ndarray
        The readings, and the indices of the torn ones.
    """
    rng = np.random.default_rng(seed)
    g = np.array(x, dtype=float)
    k = int(round(share * len(g)))
    idx = np.sort(rng.choice(len(g), k, replace=False))
    g[idx, rng.integers(0, 3, k)] = rng.choice([-32768.0, 32767.0], k)
    return g, idx


def whole_sphere_error(cal, reference, n: int = 4000, seed: int = 1) -> float:
    """Eq. (1): RMS of |cal(raw)| / field - 1 over ``n`` directions on the whole sphere, in %.

    Parameters
    ----------
    cal, reference : Calibration
        The calibration to score, and the one that stands for the truth (raw = its inverse).
    n, seed : int
        Number of directions and their seed.

    Returns
    -------
    float
        The error in % of the field.
    """
    u = np.random.default_rng(seed).normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    raw = reference.invert(u * reference.field)
    return float(np.sqrt(np.mean((np.linalg.norm(cal.apply(raw), axis=1) / cal.field - 1) ** 2)) * 100)


def _pc(v: float) -> str:
    """A percentage with two significant figures below 10 %, whole numbers above."""
    if not np.isfinite(v):
        return "n/a"
    return f"{v:.2f} %" if v < 1 else f"{v:.1f} %" if v < 10 else f"{v:.0f} %"


def _verdict(cal, refusals) -> str:
    reasons = refusals(quality=cal.quality, offset=cal.offset, matrix=cal.matrix, field=cal.field,
                       sensor="magnetometer", units="counts")
    if reasons:
        return "refused: " + ", ".join(r.split(":", 1)[0] for r in reasons)
    return "calibration"


def run(args: argparse.Namespace) -> int:
    """Fit the bundled recording four ways with both methods and print the comparison.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``demo``.

    Returns
    -------
    int
        The exit code, 0 (a failure is raised: a :class:`~spherecal.errors.SpherecalError`
        carries its exit code).

    Raises
    ------
    InputError
        The output cannot be written (exit 2).
    """
    from .. import io
    from ..fit import FitOptions, fit
    from ..fit.checks import refusals

    common.check_outputs((args.output, "-o"))
    path = demo_path()
    rec = io.read(path, progress=args.progress)
    x = rec.xyz
    fs = rec.sample_rate() or 50.0
    opts = FitOptions(sensor="magnetometer", units="counts")
    base_opts = opts.replace(method="paper", checks=False)
    full = fit(x, opts, metadata={"source": rec.source_info()})
    F = full.field
    direction = full.apply(x) / F
    still = np.linalg.norm(full.apply(x[:int((rec.init_time() or 0) * fs)]), axis=1) / F
    torn, torn_idx = glitched(x)
    cases = [
        ("1 whole recording", x),
        (f"2 + {GLITCH_SHARE:.0%} torn readings", torn),
        ("3 upper half only", x[direction[:, 2] > 0]),
        (f"4 a {CAP_DEG:g} deg cap only", x[direction[:, 2] > np.cos(np.radians(CAP_DEG))]),
    ]
    print(f"spherecal demo: a QMC5883L magnetometer turned by hand, {len(x)} raw int16 readings at {fs:g} Hz\n"
          f"(bundled: spherecal/data/{path.name}; Tomas Suarez, MIT). The readings lie on an ellipsoid\n"
          f"{np.linalg.norm(full.offset) / F:.1f} radii from zero; a calibration maps them onto a sphere around zero:\n"
          "calibrated = matrix @ (raw - offset), |calibrated| = field.\n")
    print(f"{'':22s}{'':10s}{'residual':>18s}  {'whole-sphere error':>19s}")
    print(f"{'case':22s}{'method':10s}{'before -> after':>18s}  {'predicted':>10s}{'actual':>9s}  "
          f"{'outliers':>8s}  verdict")
    notes = []
    for name, xs in cases:
        for method, o in (("spherecal", opts), ("paper", base_opts)):
            label = name if method == "spherecal" else ""
            try:
                cal = full if (method == "spherecal" and xs is x) else fit(xs, o)
            except SpherecalError as exc:
                print(f"{label:22s}{method:10s}{'':18s}  {'':10s}{'':9s}  {'':8s}  refused: {exc}")
                continue
            q = cal.quality
            res = f"{_pc(q.residual_before_percent)} -> {_pc(q.residual_rms_percent)}"
            pred = _pc(q.predicted_norm_error_percent) if method == "spherecal" else "-"
            act = "(ref.)" if cal is full else _pc(whole_sphere_error(cal, full))
            outl = str(q.n_outliers + q.n_saturated) if method == "spherecal" else "-"
            extra = ""
            if method == "spherecal" and q.coverage_percent < 100:
                extra = f", {q.coverage_percent:.0f} % covered"
                if q.predicted_norm_error_percent > 5:
                    extra = f" near the recorded directions only ({q.coverage_percent:.0f} % covered)"
                if q.advice and q.empty_regions:
                    r = q.empty_regions[0]
                    notes.append(f"  case {name[0]}: the largest hole ({r.cells} of 100 cells) is around {r.around}: "
                                 f"{q.advice.rsplit(': ', 1)[-1]}")
            if method == "spherecal" and xs is torn:
                caught = len((set(q.outliers) | set(q.saturated_rows)) & set(torn_idx.tolist()))
                extra = (f", all {caught} torn set aside" if caught == len(torn_idx)
                         else f", {caught} of {len(torn_idx)} torn set aside")
            print(f"{label:22s}{method:10s}{res:>18s}  {pred:>10s}{act:>9s}  {outl:>8s}  {_verdict(cal, refusals)}{extra}")
    if notes:
        print("\nwhere to turn next, as spherecal says:")
        print("\n".join(notes))
    fq = full.quality
    sn, res, me, wander = (_pc(fq.short_term_noise_percent), _pc(fq.residual_rms_percent), _pc(fq.model_error_percent),
                           f"{np.std(still) * 100:.1f} %")
    print(f"""
What the numbers mean
  residual    RMS of |calibrated| - field over the readings, in % of the field; 'before' is |raw| - field
              (the uncorrected readings: the cloud sits far off zero).
  noise       consecutive readings scatter by {sn} of the field and, lying still for the first
              {rec.init_time() or 0:g} s, the module wanders by {wander}: the {res} left in case 1 is that noise and
              wander, which no calibration removes.
  predicted   how far |calibrated| can be off anywhere on the sphere: the fit's own uncertainty and what the
              noise of consecutive readings does not explain (here {me} of wander, quality.model_error_percent):
              what spherecal promises, and it says when it cannot promise much (cases 3 and 4).
  actual      measured on 4000 directions over the whole sphere against spherecal's fit of the whole
              recording (the reference, case 1): an honest fit's actual error stays within its predicted one.
  outliers    readings set aside before the fit and counted: at the limit of an axis (quality.saturated_rows)
              or far from the ellipsoid a high-breakdown screen finds (quality.outliers).
  verdict     spherecal's refusal rules applied to each method's numbers; the baseline has no checks and
              reports its numbers as they come, so its 'refused' rows are answers it would give as success.""")
    if args.output:
        full.save(args.output)
        print(f"\nwrote {args.output}")
    print("\nnext: spherecal fit your_log.csv -o cal.json   (README.md: every command, on recordings in the project)")
    return 0
