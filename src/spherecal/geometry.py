"""Small geometric helpers shared by the layers: rotations, skew matrices, point sets on the sphere.

Pure functions of arrays; every layer may import this module.
"""

from __future__ import annotations

import numpy as np


def rownorm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm of every row of a 2-D array: a sum over its few columns (a reduction over
    each row of three values costs several times more in numpy)."""
    v = np.asarray(v)
    if v.ndim != 2 or v.shape[1] > 8:
        return np.sqrt(np.einsum("ij,ij->i", v, v))
    if v.shape[1] == 0:
        return np.zeros(len(v))
    s = v[:, 0] * v[:, 0]
    for j in range(1, v.shape[1]):
        s += v[:, j] * v[:, j]
    return np.sqrt(s, out=s)


def colnorm(Y: np.ndarray) -> np.ndarray:
    """Euclidean norm of every column of a (d, n) array (readings stored as columns, the layout the
    fit's inner loops use: each operation runs over n contiguous values)."""
    s = Y[0] * Y[0]
    for j in range(1, len(Y)):
        s += Y[j] * Y[j]
    return np.sqrt(s, out=s)


def longitude(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """atan2(y, x) in [0, 2 pi): the values of ``numpy.mod(numpy.arctan2(y, x), 2 pi)`` (a negative
    zero stays negative), without numpy's floored modulo (several times the cost of the arctangent)."""
    lon = np.arctan2(y, x)
    neg = lon < 0
    lon[neg] += 2 * np.pi
    return lon


def skew(w) -> np.ndarray:
    """The skew-symmetric matrix [w]x with [w]x v = w x v.

    Examples
    --------
    >>> skew([1.0, 2.0, 3.0]) @ np.array([0.0, 0.0, 1.0])
    array([ 2., -1.,  0.])
    """
    w = np.asarray(w, dtype=float)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_between(a, b) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b`` (Rodrigues); the
    identity when they are parallel.

    Examples
    --------
    >>> np.round(rotation_between([1, 0, 0], [0, 1, 0]) @ [1, 0, 0], 12) + 0.0
    array([0., 1., 0.])
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    K = skew(v)
    return np.eye(3) + K + K @ K / (1 + c)


def rotation_angle(R) -> float:
    """The angle of a rotation matrix, in radians (0 to pi)."""
    R = np.asarray(R, dtype=float)
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def rotation_angle_deg(R) -> float:
    """The angle of a rotation matrix, in degrees (0 to 180).

    Examples
    --------
    >>> round(rotation_angle_deg(rotation_between([1, 0, 0], [0, 1, 0])), 9)
    90.0
    """
    return float(np.degrees(rotation_angle(R)))


def fibonacci_sphere(n: int = 500) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (Fibonacci lattice), shape (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    rho = np.sqrt(1 - z * z)
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


def unit_circle(n: int = 360) -> np.ndarray:
    """``n`` unit vectors spread evenly over the circle, shape (n, 2)."""
    a = 2 * np.pi * (np.arange(n) + 0.5) / n
    return np.column_stack([np.cos(a), np.sin(a)])
