"""Streaming fit: memory that does not grow with the recording.

Two passes over a re-readable source of (k, 3) blocks (a file reader, say; a block may also be a
lazy block, ``all_usable`` True, ``len()`` and ``rows(index)``, such as
:class:`spherecal.io.text.LazyBlock`: the random sample of pass 1 then parses only the rows it
takes, a few thousand of millions):

1. keep a uniform random sample of at most 4000 readings (bottom-k of random keys) and, without
   the robust method, accumulate the moments right away;
2. robust method: readings at a rail of an axis found on that sample (:mod:`spherecal.fit.rails`)
   are set aside in pass 2 and counted (a stuck logger's runs are not looked for in a stream); the
   high-breakdown screen (:mod:`spherecal.fit.screen`) on that sample gives
   the robust ellipsoid and the rejection limit; the second pass skips the readings beyond it
   (counted as outliers). In the pass that sees the kept readings, accumulate the count, the mean
   and the 10 x 10 moment matrix of eq. (1) of :mod:`spherecal.fit.algebraic` about a provisional
   centre (the first block's mean); the exact normalised moments follow by the affine change of
   variables :math:`x_n = \\alpha x_p + \\beta`, under which the design row transforms linearly,
   :math:`D(x_n) = T\\,D(x_p)`, so :math:`S_n = T S_p T^\\top`;
3. from the robust (or algebraic) start, keep a bounded sample spread over directions: in each of
   400 equal-area cells the ``k`` readings with the smallest random keys (bottom-k sampling, a
   uniform sample without replacement of that cell, deterministic for a seed).

With the robust method, pass 2 does steps 2 and 3 together; without it, pass 1 accumulates the
moments and pass 2 keeps the spread sample from the algebraic start: two passes either way.

The core then refines on the kept readings exactly as for an in-memory array.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Iterable

import numpy as np

from ..errors import InsufficientDataError
from . import algebraic, rails as rails_mod
from . import screen as screen_mod
from .coverage import AXIS_NAMES
from .core import fit_prepared
from .ladder import theta_from_ellipsoid
from ..profiling import stage, stage_iter
from ..threads import single_blas_thread
from .options import FitOptions, options_from
from .prepare import MIN_SAMPLES, Prepared, check_spread, usable_rows
from .geometric import matrix_of
from .subsample import N_FINE, fine_cells


class MomentAccumulator:
    """Pass 1: count, mean and moment matrix, mergeable, about a provisional centre."""

    def __init__(self):
        self.n = 0
        self.n_dropped = 0
        self.c0 = None
        self.s0 = 1.0
        self.sum = np.zeros(3)
        self.S = np.zeros((10, 10))

    def add(self, block: np.ndarray) -> None:
        x = np.asarray(block, dtype=float)
        ok = usable_rows(x)
        n_ok = int(np.count_nonzero(ok))
        self.n_dropped += len(x) - n_ok
        self.add_columns(np.ascontiguousarray((x if n_ok == len(x) else x[ok]).T))

    def add_columns(self, X: np.ndarray) -> None:
        """Usable readings given as columns X (3, k)."""
        if not X.shape[1]:
            return
        if self.c0 is None:
            self.c0 = X.mean(axis=1)
            spread = float(np.abs(X - self.c0[:, None]).max())
            self.s0 = spread if spread > 0 else max(1.0, float(np.abs(self.c0).max()))
        P = X - self.c0[:, None]
        P /= self.s0
        self.S += algebraic.moment_sum(P)
        self.sum += P.sum(axis=1)
        self.n += X.shape[1]

    def normalisation(self):
        """(c, s, S_n): mean, RMS radius and the moment matrix in normalised coordinates."""
        if self.n == 0:
            raise InsufficientDataError("samples: no usable readings (all rows empty, NaN, infinite or beyond "
                                        "+-1e100 in magnitude)")
        Sp = self.S / self.n
        mp = self.sum / self.n
        m2 = Sp[0, 9] + Sp[1, 9] + Sp[2, 9]  # mean |x_p|^2
        var = max(m2 - mp @ mp, 0.0)
        c = self.c0 + self.s0 * mp
        s = self.s0 * np.sqrt(var)
        check_spread(s, c, self.n)
        alpha, beta = self.s0 / s, (self.c0 - c) / s
        rng = np.random.default_rng(0)
        P = rng.normal(size=(30, 3))
        Dp = algebraic.design(P)
        Dn = algebraic.design(alpha * P + beta)
        T = np.linalg.lstsq(Dp, Dn, rcond=None)[0].T  # Dn = Dp T^T
        return c, s, T @ Sp @ T.T


class SpreadReservoir:
    """Pass 2: at most ``per_cell`` readings in each of 400 direction cells (bottom-k sampling)."""

    def __init__(self, centre, shape_matrix, capacity: int, seed: int = 0):
        self.centre = np.asarray(centre, dtype=float)
        self.W = np.asarray(shape_matrix, dtype=float)
        self.per_cell = max(1, capacity // 400)
        self.rng = np.random.default_rng(seed)
        self.keys = np.zeros(0)
        self.cells = np.zeros(0, dtype=int)
        self.rows = np.zeros((0, 3))
        self.index = np.zeros(0, dtype=np.int64)
        self.seen = 0
        self.limit = np.full(N_FINE, np.inf)  # a full cell's largest kept key

    def add(self, block: np.ndarray) -> None:
        x = np.asarray(block, dtype=float)
        gidx = np.arange(self.seen, self.seen + len(x))
        self.seen += len(x)
        ok = usable_rows(x)
        self.add_columns(np.ascontiguousarray(x[ok].T), gidx[ok])

    def add_columns(self, X: np.ndarray, gidx: np.ndarray, directions: np.ndarray | None = None,
                    norms: np.ndarray | None = None) -> None:
        """Finite readings given as columns X (3, k), with their row numbers in the whole recording;
        ``directions`` (3, k): ``W^T (X - centre)`` when the caller has it (and ``norms``, its lengths)."""
        if not X.shape[1]:
            return
        keys = self.rng.random(X.shape[1])
        top = float(self.limit.max())
        if np.isfinite(top):  # every cell is full: a key not below the largest limit enters none, so
            cand = np.flatnonzero(keys < top)  # only the others need their cell (most of a long recording)
            X, keys, gidx = X[:, cand], keys[cand], gidx[cand]
            if directions is not None:
                directions = directions[:, cand]
                norms = None if norms is None else norms[cand]
            if not len(cand):
                return
        V = self.W.T @ (X - self.centre[:, None]) if directions is None else directions
        cells = fine_cells(V, columns=True, norms=norms)
        # a reading whose key is not below the largest kept in its (full) cell cannot enter: drop it
        # before sorting (the same result, and most readings of a long recording go here)
        enter = keys < self.limit[cells]
        if not np.any(enter):
            return
        cells, keys, x, gidx = cells[enter], keys[enter], X[:, enter].T, gidx[enter]
        K = np.concatenate([self.keys, keys])
        C = np.concatenate([self.cells, cells])
        R = np.concatenate([self.rows, x])
        idx = np.concatenate([self.index, gidx])
        order = np.lexsort((K, C))
        C_sorted = C[order]
        first = np.searchsorted(C_sorted, C_sorted, side="left")
        rank = np.arange(len(order)) - first
        keep = order[rank < self.per_cell]
        self.keys, self.cells, self.rows, self.index = K[keep], C[keep], R[keep], idx[keep]
        counts = np.bincount(self.cells, minlength=N_FINE)
        top = np.full(N_FINE, -np.inf)
        np.maximum.at(top, self.cells, self.keys)
        self.limit = np.where(counts >= self.per_cell, top, np.inf)

    def result(self):
        o = np.argsort(self.index)
        return self.rows[o], self.index[o]


class UniformSample:
    """At most ``capacity`` readings drawn uniformly without replacement (bottom-k random keys)."""

    def __init__(self, capacity: int = 4000, seed: int = 0):
        self.capacity = capacity
        self.rng = np.random.default_rng(seed)
        self.keys = np.zeros(0)
        self.rows = np.zeros((0, 3))
        self.index = np.zeros(0, dtype=np.int64)  # the row number of each kept reading in the stream
        self.seen = 0

    def add(self, block) -> None:
        """A block: a (k, 3) array, or a lazy block (``all_usable`` True, ``len()`` and
        ``rows(index)``) of which only the rows that enter are parsed; the sample is the same."""
        lazy = getattr(block, "all_usable", False) is True
        rows = None  # the row numbers of the usable readings, when some are not
        if lazy:
            n = total = len(block)
        else:
            x = np.asarray(block, dtype=float)
            total = len(x)
            ok = usable_rows(x)
            if not ok.all():
                x, rows = x[ok], np.flatnonzero(ok)
            n = len(x)
        if not n:
            self.seen += total
            return
        k = self.rng.random(n)
        idx = self.seen + (np.arange(n, dtype=np.int64) if rows is None else rows.astype(np.int64))
        self.seen += total
        if len(self.keys) >= self.capacity:  # only keys below the largest kept can enter
            enter = k < self.keys.max()
            k, idx = k[enter], idx[enter]
            x = block.rows(np.flatnonzero(enter)) if lazy else x[enter]
        elif lazy:
            x = np.asarray(block, dtype=float)
        K = np.concatenate([self.keys, k])
        R = np.concatenate([self.rows, x])
        index = np.concatenate([self.index, idx])
        if len(K) > self.capacity:
            keep = np.argpartition(K, self.capacity - 1)[:self.capacity]
            K, R, index = K[keep], R[keep], index[keep]
        self.keys, self.rows, self.index = K, R, index

    def drop(self, mask: np.ndarray) -> None:
        """Take out the readings of the sample that ``mask`` (over :meth:`ordered`'s order) marks."""
        o = np.argsort(self.index, kind="stable")
        keep = np.ones(len(o), dtype=bool)
        keep[o[np.asarray(mask, dtype=bool)]] = False
        self.keys, self.rows, self.index = self.keys[keep], self.rows[keep], self.index[keep]

    def ordered(self) -> np.ndarray:
        """The sample's readings in stream order (as the in-memory screen sees its readings): the
        same array whatever the blocks were. The keys are one random stream over the readings, so
        the same readings are kept, but :meth:`add` keeps them in an order that depends on where
        blocks end, and the screen's random subsets depend on the order."""
        return self.rows[np.argsort(self.index, kind="stable")]


MAX_REJECTED_ROWS = 100_000  # row numbers of screened readings kept for the report (all are counted)


def fit_stream(make_blocks: Callable[[], Iterable[np.ndarray]], options: FitOptions | None = None, *,
               start=None, metadata: dict | None = None, first_row: int = 0, **option_values):
    """Fit from a source that can be read twice: ``make_blocks()`` returns a fresh iterator of (k, 3)
    blocks of readings. ``options`` and ``option_values`` as for :func:`spherecal.fit`; the result is
    the same calibration as the in-memory fit's, up to the subsample the refinement runs on.
    ``first_row``: the row number of the source's first reading in the recording (a part of it),
    from which every reported row is counted."""
    with single_blas_thread():
        cal = _fit_stream(make_blocks, options_from(options, option_values), start, metadata, int(first_row))
    return cal


def _fit_stream(make_blocks, opts: FitOptions, start, metadata, first_row: int = 0):
    seed, max_refine = opts.seed, opts.max_refine
    robust = opts.method == "robust"
    acc = MomentAccumulator()
    sample = UniformSample(seed=seed)
    with stage("pass 1 over the readings" + (" (random sample)" if robust else " (moments)")):
        for b in make_blocks():
            if robust:
                sample.add(b)
            else:
                acc.add(b)
    sc = None
    rejected, n_rejected, n_dropped = [], 0, 0
    found, n_sat, sat_rows, rail_counts = (), 0, [], []
    if robust:
        if len(sample.rows) >= rails_mod.RAIL_MIN:  # rails found on the sample, set aside in pass 2
            at, found = rails_mod.rails(sample.ordered())
            rail_counts = [0] * len(found)
            if found:
                sample.drop(at)
        if len(sample.rows) >= screen_mod.MIN_READINGS:
            sc = screen_mod.screen(sample.ordered(), seed=seed, quick=False)
        if sc is not None and sc.centre is not None:
            res = SpreadReservoir(sc.centre, sc.matrix, max_refine, seed)
        else:
            res = None
        seen = 0
        for b in stage_iter("pass 2 over the readings (screen, moments, spread sample)", make_blocks()):
            x = np.asarray(b, dtype=float)
            ok = usable_rows(x)
            if found:  # readings at a rail: neither kept nor dropped as unusable, counted apart
                hits = [ok & (x[:, AXIS_NAMES.index(r.axis)] == r.value) for r in found]
                for k, h in enumerate(hits):
                    rail_counts[k] += int(np.count_nonzero(h))
                railed = np.logical_or.reduce(hits)
                if railed.any():
                    n_sat += int(np.count_nonzero(railed))
                    if len(sat_rows) < MAX_REJECTED_ROWS:
                        sat_rows.extend((np.flatnonzero(railed) + seen + first_row)[:MAX_REJECTED_ROWS - len(sat_rows)].tolist())
                    n_dropped -= int(np.count_nonzero(railed))  # (counted below as not usable: they are not that)
                    ok = ok & ~railed
            X = np.ascontiguousarray(x.T)  # columns: every step below runs over contiguous rows
            every = bool(ok.all())
            keep = ok.copy()
            shared = {}  # the screen's directions are the spread sample's (same centre and matrix)
            if sc is not None:
                keep[ok] = sc.keeps_columns(X if every else X[:, ok], shared if every else None)
            n_keep = int(np.count_nonzero(keep))
            e, norm = shared.get("e"), shared.get("norm")
            if n_keep < len(x):
                gone = np.flatnonzero(ok & ~keep)
                n_rejected += len(gone)
                if len(rejected) < MAX_REJECTED_ROWS:
                    rejected.extend((gone + seen)[:MAX_REJECTED_ROWS - len(rejected)].tolist())
                X = X[:, keep]
                if e is not None:
                    e, norm = e[:, keep], norm[keep]
            n_dropped += len(x) - int(np.count_nonzero(ok))
            acc.add_columns(X)
            if res is not None:
                res.add_columns(X, (np.flatnonzero(keep) if n_keep < len(x) else np.arange(len(x))) + seen, e, norm)
            seen += len(x)
        acc.n_dropped = n_dropped
    if 0 < acc.n + n_rejected < MIN_SAMPLES:
        # the in-memory fit's refusal (prepare.validate): without it a 5-row file streamed gave a planar
        # "calibration" with exit 0 where the fit of the same rows read whole exits 3
        raise InsufficientDataError(
            f"samples: only {acc.n + n_rejected} usable readings, at least {MIN_SAMPLES} are needed (a few hundred "
            "spread over all orientations give a good calibration): record longer while rotating the device"
        )
    c, s, Sn = acc.normalisation()
    if not robust or res is None:
        ell = algebraic.als_li_griffiths(Sn)[0] or algebraic.li_griffiths(Sn)
        if ell is not None:
            th = theta_from_ellipsoid(*ell)
            centre_n, W = th[:3], matrix_of("full", 3, th[3:])
        else:
            centre_n, W = np.zeros(3), np.eye(3)
        res = SpreadReservoir(c + s * centre_n, W / s, max_refine, seed)
        for b in stage_iter("pass 2 over the readings (spread sample)", make_blocks()):
            res.add(b)
    rows, index = res.result()
    n_total = acc.n + acc.n_dropped + n_rejected + n_sat
    n_used = acc.n
    basis = "all samples"
    if len(rows) < n_used:
        basis = (f"streamed: moments of all {n_used} readings" + (" not set aside" if n_rejected else "") +
                 f", refinement and quality figures on a well-spread subsample of {len(rows)}")
    prep = Prepared(rows, index + first_row, n_total, acc.n_dropped, c, s, Sn, basis=basis,
                    rejected=np.asarray(rejected, dtype=np.int64) + first_row,
                    start=(sc.centre, sc.matrix) if sc is not None and sc.centre is not None else None,
                    n_rejected=n_rejected, sample=sample.ordered() if robust and len(sample.rows) else None,
                    sample_rows=np.sort(sample.index) + first_row if robust and len(sample.rows) else None,
                    n_saturated=n_sat, rails=tuple(replace(r, count=k) for r, k in zip(found, rail_counts)),
                    rail_rows=np.asarray(sat_rows, dtype=np.int64) if found else None)
    return fit_prepared(prep, opts, start=start, metadata=metadata)
