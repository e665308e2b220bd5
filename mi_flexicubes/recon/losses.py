"""The regularisers of a reconstruction that act on the grid itself.

* :func:`sign_regularizer`: the FlexiCubes sign regulariser, the mean binary
  cross-entropy over the grid edges whose ends differ in sign of each end
  against the other end's sign (over the octree's minimal edges once refined);
* :func:`trilinear`: the grid SDF trilinearly interpolated at points (the
  SDF loss's prediction, ``sdf_loss 'grid'``).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..extract import vertex_coords


def sign_regularizer(fc, sdf, octree=None, s_constrained=None):
    """Mean BCE over grid edges whose ends differ in sign (see module docstring);
    over the octree's minimal edges where ``octree`` is given, on its
    constrained SDF (``s_constrained`` when already computed)."""
    if octree is not None:
        s = octree.constrained(sdf)[0] if s_constrained is None else s_constrained
        ea, eb = octree.edges
        total, count = _sign_change_bce(dr.gather(mi.Float, s, ea), dr.gather(mi.Float, s, eb))
        return total / dr.maximum(count, 1.0)
    g = fc.grid
    idx = dr.arange(mi.UInt32, g.n_vertices)
    total, count = mi.Float(0), mi.Float(0)
    for axis, (coord, stride) in enumerate(zip(vertex_coords(g, idx), g.vertex_strides)):
        valid = coord < g.res[axis]
        t, c = _sign_change_bce(sdf, dr.gather(mi.Float, sdf, idx + stride, valid), valid)
        total += t
        count += c
    return total / dr.maximum(count, 1.0)


def _sign_change_bce(a, b, valid=True):
    """``(sum, count)`` over edges ``(a, b)`` whose ends differ in sign of
    each end's BCE against the other end's sign."""
    change = valid & ((a < 0) != (b < 0))
    bce = _bce_logits(a, dr.select(b > 0, 1.0, 0.0)) + _bce_logits(b, dr.select(a > 0, 1.0, 0.0))
    return dr.sum(dr.select(change, bce, 0.0)), dr.sum(dr.select(change, 1.0, 0.0))


def _bce_logits(x, z):
    return dr.maximum(x, 0.0) - x * z + dr.log(1.0 + dr.exp(-dr.abs(x)))


def trilinear(fc, sdf, p: mi.Point3f):
    """The grid SDF trilinearly interpolated at points ``p`` (inside the box)."""
    g = fc.grid
    lo = mi.Point3f(*[float(x) for x in g.bbox_min])
    cell = mi.Vector3f(*[float(x) for x in g.cell])
    u = (p - lo) / cell
    res = mi.Vector3f(*[float(r) - 1e-4 for r in g.res])
    u = dr.clip(u, 0.0, res)
    i = mi.Vector3u(dr.floor(u))
    t = u - mi.Vector3f(i)
    sx, sy, sz = g.vertex_strides
    base = i.x * sx + i.y * sy + i.z * sz
    out = mi.Float(0)
    for c in range(8):
        ox, oy, oz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        w = (dr.select(ox == 1, t.x, 1 - t.x) * dr.select(oy == 1, t.y, 1 - t.y)
             * dr.select(oz == 1, t.z, 1 - t.z))
        out += w * dr.gather(mi.Float, sdf, base + ox * sx + oy * sy + oz * sz)
    return out


# -- the run --------------------------------------------------------------------
