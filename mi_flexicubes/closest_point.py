"""Exact closest points on a triangle mesh, in Dr.Jit, differentiable in the
mesh's vertex positions.

For a query point ``p`` and a triangle ``(a, b, c)`` the closest point is
``x = a + v (b - a) + w (c - a)`` with barycentrics ``(v, w)`` found by the
Voronoi-region test of the triangle (its vertices, edges and face; Ericson,
*Real-Time Collision Detection*, 5.1.5). The distance of ``p`` to the mesh is
``min_t |p - x_t|``. Its gradient with respect to the vertices is that of
``|p - x|`` at the minimising triangle with its barycentrics held fixed (the
minimum of a family of functions, differentiated at the minimiser), so the
search runs detached and only the final gather carries the AD graph.

Search, whole-array: the triangles are binned by centroid into a uniform
``G^3`` grid of buckets over the points' and triangles' joint bounding box
(counting sort: atomic increments and a prefix sum); each bucket's content
box is the union of its triangles' bounding boxes. A point's distance is at
most ``U = min_b maxdist(p, box_b)`` and only buckets with ``mindist(p,
box_b) <= U`` can hold its closest triangle; those (point, bucket) pairs are
compressed, expanded to (point, triangle) pairs by a prefix sum, and each
point keeps the triangle of smallest distance (an atomic minimum of the
64-bit key ``bits(d^2) << 32 | triangle``, so ties go to the lower index and
the result does not depend on thread order). Points are processed in chunks
of at most ``max_pairs`` (point, bucket) pairs. The result is exact, as a
brute-force search over every triangle would give it (tested).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


def closest_barycentrics(p, a, b, c):
    """``(v, w)``: barycentrics of the point of triangle ``(a, b, c)`` closest
    to ``p`` (all ``mi.Point3f`` of one width), ``x = a + v (b-a) + w (c-a)``.
    Degenerate triangles give one of their points."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = dr.dot(ab, ap), dr.dot(ac, ap)
    d3, d4 = dr.dot(ab, bp), dr.dot(ac, bp)
    d5, d6 = dr.dot(ab, cp), dr.dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    tiny = 1e-30
    # face region, then the edges and vertices override it (Ericson's order reversed)
    den = dr.rcp(dr.maximum(va + vb + vc, tiny))
    v, w = vb * den, vc * den
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)          # edge bc
    t = (d4 - d3) / dr.maximum((d4 - d3) + (d5 - d6), tiny)
    v, w = dr.select(m, 1 - t, v), dr.select(m, t, w)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)                    # edge ac
    t = d2 / dr.maximum(d2 - d6, tiny)
    v, w = dr.select(m, 0, v), dr.select(m, t, w)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)                    # edge ab
    t = d1 / dr.maximum(d1 - d3, tiny)
    v, w = dr.select(m, t, v), dr.select(m, 0, w)
    m = (d6 >= 0) & (d5 <= d6)                               # vertex c
    v, w = dr.select(m, 0, v), dr.select(m, 1, w)
    m = (d3 >= 0) & (d4 <= d3)                               # vertex b
    v, w = dr.select(m, 1, v), dr.select(m, 0, w)
    m = (d1 <= 0) & (d2 <= 0)                                # vertex a
    v, w = dr.select(m, 0, v), dr.select(m, 0, w)
    return v, w


def _corners(vertices, faces, tri):
    return [dr.gather(mi.Point3f, vertices, dr.gather(mi.UInt32, faces[k], tri)) for k in range(3)]


def _box_dist2(p, lo, hi):
    """Squared distances from ``p`` to the nearest and the farthest point of the box."""
    near = dr.maximum(dr.maximum(lo - p, p - hi), 0.0)
    far = dr.maximum(dr.abs(p - lo), dr.abs(p - hi))
    return dr.squared_norm(near), dr.squared_norm(far)


#: (point, bucket) pairs tested in one pass; more points are done in chunks
MAX_PAIRS = 1 << 24
_BIG = 3.0e38  # above any squared distance of finite float32 positions


def closest_triangles(vertices: mi.Point3f, faces: mi.Vector3u, points: mi.Point3f, buckets: int = 16,
                      max_pairs: int = MAX_PAIRS):
    """For each point, the closest triangle of the mesh and the barycentrics
    of the closest point on it (detached).

    Args:
        vertices: (V,) mesh positions.
        faces: (F,) vertex indices per triangle, F >= 1.
        points: (P,) query points.
        buckets: G, the bucket grid's resolution per axis.
        max_pairs: at most this many (point, bucket) pairs per pass (memory);
            the points are split into chunks of ``max_pairs // G^3``.

    Returns:
        ``(triangle (P,) mi.UInt32, v (P,) mi.Float, w (P,) mi.Float)``.
    """
    n_f, n_p = dr.width(faces), dr.width(points)
    if n_f == 0:
        raise ValueError("faces: the mesh has no triangles")
    if n_p == 0:
        raise ValueError("points: no query points")
    if not (isinstance(buckets, int) and 1 <= buckets <= 64):
        raise ValueError(f"buckets: expected an integer in [1, 64], got {buckets!r}")
    with dr.suspend_grad():
        vertices, points = dr.detach(vertices), dr.detach(points)
        fi = dr.arange(mi.UInt32, n_f)
        a, b, c = _corners(vertices, faces, fi)
        t_lo, t_hi = dr.minimum(dr.minimum(a, b), c), dr.maximum(dr.maximum(a, b), c)
        lo = dr.minimum(mi.Point3f(dr.min(t_lo.x), dr.min(t_lo.y), dr.min(t_lo.z)),
                        mi.Point3f(dr.min(points.x), dr.min(points.y), dr.min(points.z)))
        hi = dr.maximum(mi.Point3f(dr.max(t_hi.x), dr.max(t_hi.y), dr.max(t_hi.z)),
                        mi.Point3f(dr.max(points.x), dr.max(points.y), dr.max(points.z)))
        g = buckets
        inv = g / dr.maximum(hi - lo, 1e-12)

        # triangles binned by centroid (counting sort)
        cell = mi.Vector3i(dr.clip(mi.Vector3i(((a + b + c) / 3 - lo) * inv), 0, g - 1))
        bucket = mi.UInt32((cell.z * g + cell.y) * g + cell.x)
        n_b = g * g * g
        count = dr.zeros(mi.UInt32, n_b)
        rank = dr.scatter_inc(count, bucket)
        dr.eval(rank, count)
        start = dr.prefix_sum(count)
        order = dr.zeros(mi.UInt32, n_f)
        dr.scatter(order, fi, dr.gather(mi.UInt32, start, bucket) + rank)
        b_lo = [dr.full(mi.Float, _BIG, n_b) for _ in range(3)]
        b_hi = [dr.full(mi.Float, -_BIG, n_b) for _ in range(3)]
        for k in range(3):
            dr.scatter_reduce(dr.ReduceOp.Min, b_lo[k], t_lo[k], bucket)
            dr.scatter_reduce(dr.ReduceOp.Max, b_hi[k], t_hi[k], bucket)
        dr.eval(count, start, order, *b_lo, *b_hi)

        chunk = max(1, int(max_pairs) // n_b)
        if n_p > chunk:
            tri, v, w = dr.zeros(mi.UInt32, n_p), dr.zeros(mi.Float, n_p), dr.zeros(mi.Float, n_p)
            for s in range(0, n_p, chunk):
                idx = dr.arange(mi.UInt32, s, min(s + chunk, n_p))
                part = _search(vertices, faces, dr.gather(mi.Point3f, points, idx), count, start, order,
                               b_lo, b_hi)
                for out, val in zip((tri, v, w), part):
                    dr.scatter(out, val, idx)
            dr.eval(tri, v, w)
            return tri, v, w
        return _search(vertices, faces, points, count, start, order, b_lo, b_hi)


def _search(vertices, faces, points, count, start, order, b_lo, b_hi):
    """The closest triangles of ``points`` given the binned triangles (called
    with gradients suspended)."""
    n_p, n_b = dr.width(points), dr.width(count)
    # (point, bucket) pairs: upper bound per point, then the buckets under it
    pair = dr.arange(mi.UInt32, n_p * n_b)
    pp, pb = pair // n_b, pair % n_b
    p = dr.gather(mi.Point3f, points, pp)
    blo = mi.Point3f(*[dr.gather(mi.Float, b_lo[k], pb) for k in range(3)])
    bhi = mi.Point3f(*[dr.gather(mi.Float, b_hi[k], pb) for k in range(3)])
    filled = dr.gather(mi.UInt32, count, pb) > 0
    near2, far2 = _box_dist2(p, blo, bhi)
    upper = dr.full(mi.Float, _BIG, n_p)
    dr.scatter_reduce(dr.ReduceOp.Min, upper, far2, pp, filled)
    keep = filled & (near2 <= dr.gather(mi.Float, upper, pp))
    sel = dr.compress(keep)
    cp, cb = dr.gather(mi.UInt32, pp, sel), dr.gather(mi.UInt32, pb, sel)

    # expanded to (point, triangle) pairs
    n_in = dr.gather(mi.UInt32, count, cb)
    first = dr.prefix_sum(n_in)
    total = int(dr.sum(n_in)[0])
    mark = dr.zeros(mi.UInt32, total)
    dr.scatter(mark, mi.UInt32(1), first, n_in > 0)
    owner = dr.cumsum(mark) - 1
    ep = dr.gather(mi.UInt32, cp, owner)
    eb = dr.gather(mi.UInt32, cb, owner)
    slot = dr.gather(mi.UInt32, start, eb) + dr.arange(mi.UInt32, total) - dr.gather(mi.UInt32, first, owner)
    et = dr.gather(mi.UInt32, order, slot)
    q = dr.gather(mi.Point3f, points, ep)
    ta, tb, tc = _corners(vertices, faces, et)
    v, w = closest_barycentrics(q, ta, tb, tc)
    d2 = dr.squared_norm(q - (ta + (tb - ta) * v + (tc - ta) * w))
    key = (mi.UInt64(dr.reinterpret_array(mi.UInt32, d2)) << 32) | mi.UInt64(et)
    best = dr.full(mi.UInt64, 0xFFFFFFFFFFFFFFFF, n_p)
    dr.scatter_reduce(dr.ReduceOp.Min, best, key, ep)
    tri = mi.UInt32(best & 0xFFFFFFFF)
    a, b, c = _corners(vertices, faces, tri)
    v, w = closest_barycentrics(points, a, b, c)
    dr.eval(tri, v, w)
    return tri, v, w


def point_mesh_distance(vertices: mi.Point3f, faces: mi.Vector3u, points: mi.Point3f, buckets: int = 16,
                        eps: float = 1e-12) -> mi.Float:
    """(P,) distance of each point to the mesh, differentiable in
    ``vertices`` (the closest point moves with its triangle; the gradient at
    a point on the surface itself is taken at ``sqrt(d^2 + eps)``)."""
    tri, v, w = closest_triangles(vertices, faces, points, buckets)
    a, b, c = _corners(vertices, faces, tri)
    x = a + (b - a) * v + (c - a) * w
    return dr.sqrt(dr.squared_norm(dr.detach(points) - x) + eps)
