"""Bounded, well-spread subsamples: the geometric refinement never needs more than ~10^4 points.

Directions (relative to a provisional centre, after a provisional correction) are binned on an
equal-area grid of ``bands x sectors`` cells, uniform in ``z`` and in longitude (Archimedes again);
each cell keeps at most ``ceil(capacity / occupied cells)`` samples, evenly spaced in time. This
caps the weight of places where the user dwelt (a device left still for a minute would otherwise
dominate the fit) and keeps every visited direction. The result is deterministic.
"""

from __future__ import annotations

import numpy as np

from ..geometry import colnorm, longitude


N_FINE = 400  # cells of fine_cells at its default size


def fine_cells(directions: np.ndarray, bands: int = 20, sectors: int = 20, *, columns: bool = False,
               norms: np.ndarray | None = None) -> np.ndarray:
    """Cell of each direction on the ``bands x sectors`` grid; ``directions`` (n, 3), or (3, n)
    with ``columns`` (the faster layout); ``norms``: their lengths, when the caller has them."""
    V = np.asarray(directions, dtype=float)
    V = V if columns else V.T
    nrm = np.maximum(colnorm(V) if norms is None else norms, 1e-300)
    z = np.clip(V[2] / nrm, -1.0, 1.0)
    band = np.minimum(((1.0 - z) / 2.0 * bands).astype(int), bands - 1)
    lon = longitude(V[0], V[1])
    sector = np.minimum((lon / (2 * np.pi) * sectors).astype(int), sectors - 1)
    return (band * sectors + sector).astype(np.int16)


def spread_subsample(directions: np.ndarray, capacity: int) -> np.ndarray:
    """Sorted indices of at most ``capacity`` samples spread over the directions."""
    if len(directions) <= capacity:
        return np.arange(len(directions))
    return spread_subsample_cells(fine_cells(directions), capacity)


def spread_subsample_cells(cells: np.ndarray, capacity: int) -> np.ndarray:
    """Sorted indices of at most ``capacity`` samples spread over precomputed fine cells."""
    n = len(cells)
    if n <= capacity:
        return np.arange(n)
    order = np.argsort(cells, kind="stable")  # time order within each cell
    counts = np.bincount(cells, minlength=400)
    occupied = counts[counts > 0]
    # water-filling: the largest per-cell quota k with sum(min(count, k)) <= capacity
    lo, hi = 1, int(occupied.max())
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if np.minimum(occupied, mid).sum() <= capacity:
            lo = mid
        else:
            hi = mid - 1
    quota = lo
    keep = []
    start = 0
    for c in np.flatnonzero(counts):
        k = counts[c]
        members = order[start:start + k]
        start += k
        if k <= quota:
            keep.append(members)
        else:
            pick = np.linspace(0, k - 1, quota).round().astype(int)
            keep.append(members[pick])
    return np.sort(np.concatenate(keep))
