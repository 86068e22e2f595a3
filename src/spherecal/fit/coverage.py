r"""Sphere coverage: 100 equal-area cells, the empty regions and the motion that fills them.

The unit sphere is cut into latitude bands holding 1, 15, 34, 34, 15 and 1 cells (the layout PJRC
MotionCal uses, so the "gaps" figure is comparable with it). By Archimedes' hat-box theorem the area
of a band is proportional to its extent in :math:`z = \sin(\text{latitude})`, so a band holding
:math:`k` of :math:`N = 100` cells spans :math:`\Delta z = 2k/N`; the band edges are

.. math::  z_j = 1 - \frac{2}{N}\sum_{i<j} k_i, \qquad (1)

and each band is split into :math:`k` equal longitude sectors. Every cell has area :math:`4\pi/N`.

Empty cells are grouped into connected regions (two cells touch when their centres are less than
42 degrees apart, a little more than the largest centre spacing between neighbouring bands). For the
largest region with centre direction :math:`d` and the mean covered direction :math:`c`, turning
the device about :math:`a \propto c \times d` sweeps the covered directions towards the hole; the
advice names the sensor axis closest to :math:`a` (when the covered directions have no clear mean,
e.g. a band with both poles empty, the sensor axis most perpendicular to :math:`d` is named).
"""

from __future__ import annotations



import numpy as np

from ..geometry import colnorm, longitude
from ..quality import EmptyRegion

BAND_CELLS = (1, 15, 34, 34, 15, 1)
N_CELLS = sum(BAND_CELLS)
_BAND_OFFSETS = np.concatenate([[0], np.cumsum(BAND_CELLS)[:-1]]).astype(int)
# eq. (1): band edges in z, from the north pole (z = 1) down to the south pole (z = -1)
BAND_EDGES_Z = 1.0 - 2.0 * np.concatenate([[0], np.cumsum(BAND_CELLS)]) / N_CELLS
_NEIGHBOUR_COS = np.cos(np.radians(42.0))

AXIS_NAMES = ("X", "Y", "Z")


def cell_index(directions: np.ndarray, norms: np.ndarray | None = None, *, columns: bool = False) -> np.ndarray:
    """Cell number 0..99 of each direction (rows of a (n, 3) array, or columns of a (3, n) one with
    ``columns``; need not be unit length; ``norms``: their lengths, when the caller has them)."""
    V = np.asarray(directions, dtype=float)
    V = V if columns else V.T
    norm = colnorm(V) if norms is None else norms
    norm = np.where(norm > 0, norm, 1.0)
    z = np.clip(V[2] / norm, -1.0, 1.0)
    # band j holds z in (edge[j+1], edge[j]]: the number of ascending edges below z, counted by
    # comparisons (what searchsorted(side="left") returns, several times faster on seven edges)
    below = np.zeros(len(z), dtype=np.intp)
    for edge in BAND_EDGES_Z[::-1]:
        below += z > edge
    band = len(BAND_CELLS) - below
    band = np.clip(band, 0, len(BAND_CELLS) - 1)
    lon = longitude(V[0], V[1])
    k = np.asarray(BAND_CELLS)[band]
    sector = np.minimum((lon / (2 * np.pi) * k).astype(int), k - 1)
    return _BAND_OFFSETS[band] + sector


def cell_centres() -> np.ndarray:
    """(100, 3) unit vectors at the area-centre of each cell (poles for the two caps)."""
    out = []
    for j, k in enumerate(BAND_CELLS):
        z_hi, z_lo = BAND_EDGES_Z[j], BAND_EDGES_Z[j + 1]
        zc = 1.0 if j == 0 else (-1.0 if j == len(BAND_CELLS) - 1 else 0.5 * (z_hi + z_lo))
        rho = np.sqrt(max(0.0, 1 - zc * zc))
        for s in range(k):
            lon = (s + 0.5) * 2 * np.pi / k
            out.append((rho * np.cos(lon), rho * np.sin(lon), zc))
    return np.asarray(out)


CELL_CENTRES = cell_centres()


def cell_counts(directions: np.ndarray) -> np.ndarray:
    """Number of directions falling in each of the 100 cells."""
    if len(directions) == 0:
        return np.zeros(N_CELLS, dtype=int)
    return np.bincount(cell_index(directions), minlength=N_CELLS)


def axis_name(v: np.ndarray) -> str:
    """Name of the signed sensor axis closest to a 3-vector, e.g. '+Z' or '-X'."""
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + AXIS_NAMES[k]


def empty_regions(counts: np.ndarray) -> list[EmptyRegion]:
    """Connected regions of empty cells, largest first."""
    empty = np.flatnonzero(np.asarray(counts) == 0)
    if len(empty) == 0:
        return []
    c = CELL_CENTRES[empty]
    adj = (c @ c.T) > _NEIGHBOUR_COS
    seen = np.zeros(len(empty), dtype=bool)
    regions = []
    for start in range(len(empty)):
        if seen[start]:
            continue
        stack, members = [start], []
        seen[start] = True
        while stack:
            i = stack.pop()
            members.append(i)
            for j in np.flatnonzero(adj[i] & ~seen):
                seen[j] = True
                stack.append(j)
        centre = c[members].sum(axis=0)
        nrm = np.linalg.norm(centre)
        centre = centre / nrm if nrm > 1e-9 else c[members[0]]
        regions.append(EmptyRegion(len(members), tuple(float(v) for v in centre), axis_name(centre)))
    regions.sort(key=lambda r: -r.cells)
    return regions


def mean_direction(directions: np.ndarray) -> np.ndarray:
    """Mean of the unit vectors of the rows (zero vector for no rows)."""
    u = np.asarray(directions, dtype=float)
    if not len(u):
        return np.zeros(3)
    return (u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)).mean(axis=0)


def turn_advice(counts: np.ndarray, mean_dir: np.ndarray) -> str | None:
    """Plain advice for the motion that would fill the largest empty region, or None if full.

    ``mean_dir`` is the mean of the covered unit directions (:func:`mean_direction`).
    """
    regions = empty_regions(counts)
    if not regions:
        return None
    d = np.asarray(regions[0].direction)
    c = np.asarray(mean_dir, dtype=float)
    axis = np.cross(c, d)
    if np.linalg.norm(c) < 0.3 or np.linalg.norm(axis) < 0.2:
        # no clear covered side (a band, or a hole opposite the data): any axis across d will do
        k = int(np.argmin(np.abs(d)))
        axis_label = AXIS_NAMES[k]
    else:
        axis_label = AXIS_NAMES[int(np.argmax(np.abs(axis)))]
    return (
        f"the largest empty region ({regions[0].cells} of {N_CELLS} cells) is around the sensor's "
        f"{regions[0].around} axis: turn the device about its {axis_label} axis as well"
    )
