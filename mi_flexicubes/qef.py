r"""Dual vertices from a quadratic error function, for SDFs with known gradients.

Given the zero crossings :math:`z_e` of a dual vertex's edges and the unit SDF
gradients :math:`n_e` there, the vertex minimises

.. math::
    E(x) = \sum_e \big(n_e \cdot (x - z_e)\big)^2 + \lambda^2 \lVert x - c \rVert^2,

with :math:`c` the FlexiCubes (centroid-mode) vertex and :math:`\lambda` =
``qef_reg_scale`` (the regulariser rows ``lambda I x = lambda c`` of kaolin's
least-squares system). The normal equations
:math:`(\sum_e n_e n_e^T + \lambda^2 I)(x - c) = \sum_e n_e\, n_e \cdot (z_e - c)`
are solved per vertex in double precision (in single precision the
:math:`\lambda^2 = 10^{-6}` regulariser is lost to rounding on flat regions).
This places vertices on sharp edges and corners of a fixed SDF; it is not
differentiable. The solution is kept inside the bounding box of its zero
crossings, grown by half its largest extent, so that a near-singular system on a smooth
region cannot throw a vertex far away and fold triangles over.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


def _call_grad(grad_func, points: mi.Point3f, what: str) -> mi.Vector3f:
    n = dr.width(points)
    g = grad_func(points)
    try:
        if not dr.is_array_v(g):
            import numpy as np

            arr = np.asarray(g, dtype=np.float32)
            if arr.shape != (n, 3):
                raise ValueError
            g = mi.Vector3f(arr[:, 0], arr[:, 1], arr[:, 2])
        elif dr.size_v(g) != 3 or dr.depth_v(g) != 2:
            raise ValueError
        g = mi.Vector3f(g)
    except (ValueError, TypeError):
        raise ValueError(
            f"grad_func: expected an mi.Vector3f of width {n} (one gradient per point of the "
            f"mi.Point3f it is given, here {what}), got {type(g).__name__}"
            + (f" of shape {getattr(g, 'shape', '?')}" if hasattr(g, "shape") else "")
        ) from None
    if dr.width(g) != n:
        raise ValueError(f"grad_func: expected {n} gradients for the {what}, got {dr.width(g)}")
    g = dr.detach(g)
    bad = dr.count(~(dr.isfinite(g.x) & dr.isfinite(g.y) & dr.isfinite(g.z)))
    if int(bad[0]) > 0:
        raise ValueError(f"grad_func: returned {int(bad[0])} NaN or Inf gradients for the {what}")
    return g


def _normalize(g):
    return g / dr.sqrt(dr.maximum(dr.squared_norm(g), 1e-30))


def vertex_normals(verts: mi.Point3f, grad_func) -> mi.Vector3f:
    """Unit SDF gradients at the dual vertices (used to split quads)."""
    return _normalize(_call_grad(grad_func, mi.Point3f(dr.detach(verts)), "dual vertices"))


def qef_vertices(centroid: mi.Point3f, zcross, owned, grad_func, reg_scale: float) -> mi.Point3f:
    """Solve the QEF of every dual vertex.

    Args:
        centroid: (V,) Point3f, the centroid-mode vertices ``c``.
        zcross: 12 Point3f arrays, the zero crossing of each cube edge.
        owned: 12 Bool arrays, whether the vertex owns that edge.
        grad_func: callable mapping an mi.Point3f to SDF gradients (mi.Vector3f).
        reg_scale: the regulariser weight lambda > 0.
    """
    F64, V64 = mi.Float64, mi.Array3f64
    c = dr.detach(centroid)
    dr.eval(c, *zcross, *owned)
    n_dual = dr.width(c)
    # One gradient query per (vertex, owned edge) pair.
    pair = dr.compress(dr.gather(mi.Bool, _stack_bool(owned), dr.arange(mi.UInt32, 12 * n_dual)))
    vert, edge = pair // 12, pair % 12
    z = _gather_edge(zcross, vert, edge)
    n = _normalize(_call_grad(grad_func, z, "zero crossings of the surface edges"))
    n64, d64 = V64(n), V64(z - dr.gather(mi.Point3f, c, vert))
    nd = dr.dot(n64, d64)
    acc = {}
    for key, val in dict(xx=n64.x * n64.x, xy=n64.x * n64.y, xz=n64.x * n64.z, yy=n64.y * n64.y,
                         yz=n64.y * n64.z, zz=n64.z * n64.z, bx=n64.x * nd, by=n64.y * nd,
                         bz=n64.z * nd).items():
        acc[key] = dr.zeros(F64, n_dual)
        dr.scatter_reduce(dr.ReduceOp.Add, acc[key], val, vert)
    lam2 = float(reg_scale) ** 2
    a, b, cc = acc["xx"] + lam2, acc["xy"], acc["xz"]
    d, e, f = acc["yy"] + lam2, acc["yz"], acc["zz"] + lam2
    # Inverse of the symmetric matrix [[a b cc] [b d e] [cc e f]] by cofactors.
    A00, A01, A02 = d * f - e * e, cc * e - b * f, b * e - cc * d
    A11, A12, A22 = a * f - cc * cc, b * cc - a * e, a * d - b * b
    det = a * A00 + b * A01 + cc * A02
    bx, by, bz = acc["bx"], acc["by"], acc["bz"]
    y = V64(A00 * bx + A01 * by + A02 * bz, A01 * bx + A11 * by + A12 * bz,
            A02 * bx + A12 * by + A22 * bz) / det
    x = mi.Point3f(V64(c) + y)
    # Keep the vertex near its crossings (box of its crossings, grown by the
    # largest crossing spread): a guard against near-singular systems.
    lo = mi.Point3f(dr.inf)
    hi = mi.Point3f(-dr.inf)
    for zc, ow in zip(zcross, owned):
        lo = dr.select(ow, dr.minimum(lo, zc), lo)
        hi = dr.select(ow, dr.maximum(hi, zc), hi)
    grow = dr.max(hi - lo) * 0.5
    return dr.clip(x, lo - grow, hi + grow)


def _stack_bool(owned):
    """Interleave 12 Bool arrays of width V into one of width 12 V (index 12 v + e)."""
    n = dr.width(owned[0])
    out = dr.zeros(mi.Bool, 12 * n)
    idx = dr.arange(mi.UInt32, n) * 12
    for e, ow in enumerate(owned):
        dr.scatter(out, ow, idx + e)
    return out


def _gather_edge(zcross, vert, edge):
    z = mi.Point3f(0)
    for e, zc in enumerate(zcross):
        z = dr.select(edge == e, dr.gather(mi.Point3f, zc, vert), z)
    return z


def split_scores(p, grad_func):
    r"""Score the two ways of splitting quads ``p[0..3]`` (4 Point3f of width Q).

    A split's score is the smaller, over its two triangles, of
    :math:`\cos\angle(n_t, \nabla s(c_t))`: the triangle's normal against the
    SDF gradient at its centroid. The diagonal with the higher score leaves no
    triangle facing against the field where the other would (a fold-over at a
    sharp edge, where the gradients at the two diagonals' ends say little).

    Returns:
        (score_main, score_other): Float arrays of width Q for the diagonal
        p0-p2 (triangles p0 p1 p2, p0 p2 p3) and p1-p3 (p0 p1 p3, p1 p2 p3).
    """
    tris = [(0, 1, 2), (0, 2, 3), (0, 1, 3), (1, 2, 3)]
    q = dr.width(p[0])
    idx = dr.arange(mi.UInt32, 4 * q)
    t, k = idx >> 2, idx & 3
    normals, cents = [], []
    for a, b, c in tris:
        normals.append(mi.Vector3f(dr.cross(p[b] - p[a], p[c] - p[a])))
        cents.append((p[a] + p[b] + p[c]) / 3.0)
    dr.eval(*normals, *cents)
    cent = mi.Point3f(0)
    nrm = mi.Vector3f(0)
    for j in range(4):
        cent += dr.gather(mi.Point3f, cents[j], t, k == j)
        nrm += dr.gather(mi.Vector3f, normals[j], t, k == j)
    g = _normalize(_call_grad(grad_func, cent, "centroids of candidate triangles"))
    cos = dr.dot(_normalize(nrm), g)
    c = [dr.gather(mi.Float, cos, dr.arange(mi.UInt32, q) * 4 + j) for j in range(4)]
    return dr.minimum(c[0], c[1]), dr.minimum(c[2], c[3])
