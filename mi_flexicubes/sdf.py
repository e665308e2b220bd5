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
    """A box of half size ``half`` (a number or per-axis three) about
    ``center`` whose SDF is evaluated at ``(x - center) @ rotation`` (the
    convention of the kaolin QEF fixture: a cube of half size 0.3 rotated 30
    degrees about (1, 2, 3) / sqrt(14))."""

    def __init__(self, half=0.3, rotation=None, center=(0.0, 0.0, 0.0)):
        h = np.broadcast_to(np.asarray(half, np.float64), (3,))
        self.half = float(h[0]) if np.all(h == h[0]) else tuple(float(x) for x in h)
        self._h = [float(x) for x in h]
        self.center = tuple(float(c) for c in center)
        self.rotation = np.asarray(rotation_matrix() if rotation is None else rotation, np.float64)

    def _local(self, p):
        R = self.rotation
        d = p - mi.Point3f(*self.center)
        return mi.Vector3f(*[d.x * float(R[0, j]) + d.y * float(R[1, j]) + d.z * float(R[2, j])
                             for j in range(3)])

    def _a(self, q):
        return dr.abs(q) - mi.Vector3f(*self._h)

    def __call__(self, p):
        a = self._a(self._local(p))
        return dr.norm(dr.maximum(a, 0.0)) + dr.minimum(dr.max(a), 0.0)

    def grad(self, p):
        q = self._local(p)
        a = self._a(q)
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
        q = np.abs((np.asarray(points, np.float64) - self.center) @ self.rotation)
        h = self._h
        best = np.full(len(q), np.inf)
        for ax in range(3):  # edges parallel to ax: the other two coordinates at +-h
            o = [i for i in range(3) if i != ax]
            d_perp = np.hypot(q[:, o[0]] - h[o[0]], q[:, o[1]] - h[o[1]])
            d_along = np.maximum(q[:, ax] - h[ax], 0.0)
            best = np.minimum(best, np.hypot(d_perp, d_along))
        return best


class Torus:
    """A torus of radii ``major`` and ``minor`` about ``center``, its axis the
    local z of ``(x - center) @ rotation``."""

    def __init__(self, major=0.5, minor=0.2, rotation=None, center=(0.0, 0.0, 0.0)):
        self.major, self.minor = float(major), float(minor)
        self.center = tuple(float(c) for c in center)
        self.rotation = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)

    def _local(self, p):
        R = self.rotation
        d = p - mi.Point3f(*self.center)
        return mi.Point3f(*[d.x * float(R[0, j]) + d.y * float(R[1, j]) + d.z * float(R[2, j]) for j in range(3)])

    def __call__(self, p):
        return torus(self._local(p), self.major, self.minor)

    def grad(self, p):
        g = torus_grad(self._local(p), self.major, self.minor)
        R = self.rotation
        return mi.Vector3f(*[g.x * float(R[i, 0]) + g.y * float(R[i, 1]) + g.z * float(R[i, 2]) for i in range(3)])


class Union:
    """The union of solids: the minimum of their SDFs (exact outside only
    where one part is nearest; the zero set and its gradient are exact), the
    gradient that of the nearest part."""

    def __init__(self, *parts):
        self.parts = parts

    def __call__(self, p):
        d = self.parts[0](p)
        for part in self.parts[1:]:
            d = dr.minimum(d, part(p))
        return d

    def grad(self, p):
        d, g = self.parts[0](p), self.parts[0].grad(p)
        for part in self.parts[1:]:
            e = part(p)
            g = dr.select(e < d, part.grad(p), g)
            d = dr.minimum(d, e)
        return g


def _tilt(degrees=17.0, axis=(1.0, 0.4, 0.2)):
    return rotation_matrix(axis, degrees)


def thin_shapes(thickness: float = 0.0625) -> dict:
    """Solids with parts ``thickness`` thick (2 cells of a 64^3 grid over
    [-1, 1]^3 by default), each tilted off the grid's axes, inside the box of
    longest side 1.8 that a fit normalises its reference to:

    * ``plate``: a 1.6 x 1.1 plate;
    * ``blade``: a sword, a 1.3-long blade of width 0.22 with a crossguard
      (its two tips reach 0.3 beyond the blade) and a grip;
    * ``wireframe``: the twelve edges of a cube of side 1.3 as square bars;
    * ``ring``: a torus of radius 0.7 whose tube is ``thickness`` across.
    """
    t = float(thickness) / 2.0
    R = _tilt()
    rot = lambda c: tuple(np.asarray(c) @ R.T)  # noqa: E731  (a local offset in world space)
    plate = Box((0.8, 0.55, t), R)
    blade = Union(Box((0.11, 0.65, t), R, rot((0, 0.25, 0))),
                  Box((0.42, t * 1.5, t * 1.5), R, rot((0, -0.42, 0))),
                  Box((t * 1.2, 0.22, t * 1.2), R, rot((0, -0.66, 0))))
    a = 0.65
    bars = []
    for ax in range(3):
        for s1 in (-a, a):
            for s2 in (-a, a):
                half, c = [t, t, t], [0.0, 0.0, 0.0]
                half[ax] = a + t
                o = [i for i in range(3) if i != ax]
                c[o[0]], c[o[1]] = s1, s2
                bars.append(Box(tuple(half), R, rot(c)))
    return {"plate": plate, "blade": blade, "wireframe": Union(*bars), "ring": Torus(0.7, t, R)}


SHAPES = {
    "sphere": (sphere, sphere_grad),
    "torus": (torus, torus_grad),
    "cube": (Box(), None),
    **{name: (shape, None) for name, shape in thin_shapes().items()},
}


def get(name: str):
    """``(sdf, grad)`` of a built-in shape: ``sphere``, ``torus``, ``cube``
    or one of the :func:`thin_shapes`."""
    if name not in SHAPES:
        raise ValueError(f"shape: expected one of {sorted(SHAPES)}, got {name!r}")
    f, g = SHAPES[name]
    return f, (g if g is not None else f.grad)
