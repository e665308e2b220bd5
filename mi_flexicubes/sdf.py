"""Analytic signed distance functions with exact gradients (negative inside).

Each function takes an ``mi.Point3f`` and returns an ``mi.Float`` (the
distance); each ``*_grad`` returns the gradient as an ``mi.Vector3f`` and can
be passed as ``grad_func`` to :meth:`mi_flexicubes.FlexiCubes.extract`. Used
by the demo, the tests and the benchmarks.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def sphere(p, radius: float = 0.6, center=(0.0, 0.0, 0.0)):
    """Distance to a sphere."""
    return dr.norm(p - mi.Point3f(*center)) - radius


def sphere_grad(p, radius: float = 0.6, center=(0.0, 0.0, 0.0)):
    d = p - mi.Point3f(*center)
    return d / dr.maximum(dr.norm(d), 1e-12)


def torus(p, major: float = 0.5, minor: float = 0.2):
    """Distance to a torus around the z axis."""
    q = dr.sqrt(p.x * p.x + p.y * p.y) - major
    return dr.sqrt(q * q + p.z * p.z) - minor


def torus_grad(p, major: float = 0.5, minor: float = 0.2):
    r = dr.maximum(dr.sqrt(p.x * p.x + p.y * p.y), 1e-12)
    q = r - major
    n = dr.maximum(dr.sqrt(q * q + p.z * p.z), 1e-12)
    return mi.Vector3f(q / n * p.x / r, q / n * p.y / r, p.z / n)


def rotation_matrix(axis=(1.0, 2.0, 3.0), degrees: float = 30.0) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    t = np.radians(degrees)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


class Box:
    """A box of half size ``half`` whose SDF is evaluated at ``x @ rotation``
    (the convention of the kaolin QEF fixture: a cube of half size 0.3 rotated
    30 degrees about (1, 2, 3) / sqrt(14))."""

    def __init__(self, half: float = 0.3, rotation=None):
        self.half = float(half)
        self.rotation = np.asarray(rotation_matrix() if rotation is None else rotation, np.float64)

    def _local(self, p):
        R = self.rotation
        return mi.Vector3f(*[p.x * float(R[0, j]) + p.y * float(R[1, j]) + p.z * float(R[2, j])
                             for j in range(3)])

    def __call__(self, p):
        a = dr.abs(self._local(p)) - self.half
        return dr.norm(dr.maximum(a, 0.0)) + dr.minimum(dr.max(a), 0.0)

    def grad(self, p):
        q = self._local(p)
        a = dr.abs(q) - self.half
        sgn = mi.Vector3f(dr.sign(q.x), dr.sign(q.y), dr.sign(q.z))
        out = dr.maximum(a, 0.0)
        outside = dr.max(a) > 0
        gout = out / dr.maximum(dr.norm(out), 1e-12)
        amax = dr.max(a)
        gin = mi.Vector3f(dr.select(a.x == amax, 1.0, 0.0),
                          dr.select((a.y == amax) & (a.x != amax), 1.0, 0.0),
                          dr.select((a.z == amax) & (a.x != amax) & (a.y != amax), 1.0, 0.0))
        gq = dr.select(outside, gout, gin) * sgn
        R = self.rotation
        return mi.Vector3f(*[gq.x * float(R[i, 0]) + gq.y * float(R[i, 1]) + gq.z * float(R[i, 2])
                             for i in range(3)])

    def edge_distance(self, points: np.ndarray) -> np.ndarray:
        """(n,) distance of each point (n, 3) to the nearest of the box's 12 edges."""
        q = np.abs(np.asarray(points, np.float64) @ self.rotation)
        h = self.half
        best = np.full(len(q), np.inf)
        for ax in range(3):  # edges parallel to ax: the other two coordinates at +-h
            o = [i for i in range(3) if i != ax]
            d_perp = np.hypot(q[:, o[0]] - h, q[:, o[1]] - h)
            d_along = np.maximum(q[:, ax] - h, 0.0)
            best = np.minimum(best, np.hypot(d_perp, d_along))
        return best


SHAPES = {
    "sphere": (sphere, sphere_grad),
    "torus": (torus, torus_grad),
    "cube": (Box(), None),
}


def get(name: str):
    """``(sdf, grad)`` of a built-in shape: ``sphere``, ``torus`` or ``cube``."""
    if name not in SHAPES:
        raise ValueError(f"shape: expected one of {sorted(SHAPES)}, got {name!r}")
    f, g = SHAPES[name]
    return f, (g if g is not None else f.grad)
