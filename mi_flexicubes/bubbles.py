r"""Bubbles: single grid vertices whose sign none of their neighbours shares.

A grid vertex :math:`v` whose six axis neighbours all have the other sign
(inside where ``sdf < 0``) is cut off by every one of its six grid edges.
Dual Marching Cubes then gives each of the eight cubes around it one dual
vertex for it, and the six edges one quad each: a closed surface of 12
triangles around :math:`v`, smaller than a cell, which is a component of
the mesh by itself unless a cube joins it to another patch through one of
its diagonal corners. A fit leaves such bubbles where its SDF is noisy (a
trilinear fit of a sharp feature asking for a value of the other sign; too
small for the images to see), inside the object or just outside.

:func:`remove_bubbles` gives each such vertex its neighbours' sign, keeping
its magnitude: exactly the quads of its six edges go, and no other grid edge
changes. One pass suffices: a neighbour of a flipped vertex shares its new
sign, so no new isolated vertex appears. (Two adjacent vertices can both be
isolated only inside a checkerboard of signs, which the pass turns into its
complement.) On the uniform grid only: octree vertices have no six axis
neighbours.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .grid import Grid


def isolated_vertices(grid: Grid, sdf) -> mi.Bool:
    """(n_vertices,) mask of the grid vertices whose six axis neighbours all
    have the other sign (vertices on the grid's boundary never are).
    ``sdf``: one value per grid vertex (``mi.Float``, grid order)."""
    n = grid.n_vertices
    if dr.width(sdf) != n:
        raise ValueError(f"sdf: expected {n} values (one per grid vertex), got {dr.width(sdf)}")
    idx = dr.arange(mi.Int32, n)
    rx, ry, rz = grid.res
    sx, sy, sz = grid.vertex_strides
    coords = (idx % (rx + 1), (idx // sy) % (ry + 1), idx // sz)
    inside = sdf < 0
    iso = dr.full(mi.Bool, True, n)
    for c, r, s in zip(coords, (rx, ry, rz), (sx, sy, sz)):
        for step, ok in ((-s, c > 0), (s, c < r)):
            nb = dr.gather(mi.Float, sdf, dr.select(ok, idx + step, idx), ok)
            iso &= ok & ((nb < 0) != inside)
    return iso


def remove_bubbles(grid: Grid, sdf) -> mi.Float:
    """``sdf`` with every :func:`isolated_vertices` vertex given its
    neighbours' sign (its magnitude kept; a zero outside becomes the
    smallest negative value used here, 1e-30). Detached: for the final
    mesh, not for training."""
    sdf = dr.detach(mi.Float(sdf))
    iso = isolated_vertices(grid, sdf)
    flipped = dr.select(sdf < 0, dr.abs(sdf), -dr.maximum(dr.abs(sdf), 1e-30))
    return dr.select(iso, flipped, sdf)


def count_bubbles(grid: Grid, sdf) -> int:
    """How many vertices :func:`remove_bubbles` would flip."""
    return int(dr.count(isolated_vertices(grid, dr.detach(mi.Float(sdf))))[0])
