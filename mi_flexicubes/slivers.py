r"""Slivers: collapse the short edges of needle triangles in an extracted mesh.

A dual vertex sits where its cube's weights put it; where the surface has a
crease a cube's width from another (the rim of a plate two cells thick), the
vertices of neighbouring cubes gather on the same crease and their quads
leave *needles*: triangles with one edge much shorter than the other two,
whose smallest angle is tiny whichever diagonal splits the quad (the
``"angle"`` split of :meth:`~mi_flexicubes.FlexiCubes.extract` removes the
other kind, *caps*, with an angle near 180 degrees).

:func:`collapse_slivers` merges the two ends of such an edge into their
midpoint. An edge :math:`(a, b)` is a candidate when

.. math::

    \lVert x_a - x_b \rVert \le \lambda\, h
    \quad\text{and}\quad
    \min \angle(t) < \theta \text{ for a triangle } t \ni (a, b),

(``max_length`` :math:`\lambda` times the cell size :math:`h`, ``angle``
:math:`\theta` in degrees), and it is collapsed only where that keeps the mesh
a closed 2-manifold and its orientation:

* *link condition*: the vertices adjacent to both :math:`a` and :math:`b`
  are exactly the two opposite the edge, and each of those has more than
  three neighbours (so no edge is doubled and no two faces coincide);
* *no fold*: every other triangle of :math:`a` or :math:`b` keeps its
  normal within 90 degrees and its area above zero after the move.

Collapses are applied in rounds; each round takes an independent set (no
endpoint of one chosen edge is adjacent to an endpoint of another, so the
checks above, made on the round's mesh, stay true for every edge of the
set), chosen as the shortest candidate in its neighbourhood. All of it is
whole-array numpy over the faces: this runs once on a final mesh, never in
an optimisation step.
"""

from __future__ import annotations

import numpy as np

#: the smallest angle, in degrees, under which a triangle is a sliver (the SA<10 metric's)
SLIVER_ANGLE = 10.0

def _edges(f):
    """Unique undirected edges (E, 2) (lower id first), and for each
    face-edge (3F) its edge id; face-edge ``3 i + k`` is the edge opposite
    corner ``k`` of face ``i``."""
    fe = np.stack([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]], 1).reshape(-1, 2)
    fe = np.sort(fe, 1)
    e, inv = np.unique(fe, axis=0, return_inverse=True)
    return e, inv.reshape(-1)


def min_angles(v, f) -> np.ndarray:
    """(F,) smallest angle of each triangle, in degrees (0 for a degenerate one)."""
    p = v[f]
    out = np.full(len(f), 180.0)
    for k in range(3):
        a, b, c = p[:, k], p[:, (k + 1) % 3], p[:, (k + 2) % 3]
        u, w = b - a, c - a
        n = np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1)
        cos = np.where(n > 0, np.einsum("ij,ij->i", u, w) / np.where(n > 0, n, 1), 1.0)
        out = np.minimum(out, np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return out


def sliver_share(v, f) -> float:
    """The share of triangles with an angle under :data:`SLIVER_ANGLE`, in
    percent (the SA<10 metric); 0 for no triangles."""
    return float(100 * np.mean(min_angles(v, f) < SLIVER_ANGLE)) if len(f) else 0.0


def _one_round(v, f, max_len, angle):
    """One round of collapses; returns ``(v, f, n_collapsed)``."""
    from scipy.sparse import coo_matrix

    nv = len(v)
    e, fe = _edges(f)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    bad_face = min_angles(v, f) < angle
    bad_edge = np.zeros(len(e), bool)
    np.logical_or.at(bad_edge, fe, np.repeat(bad_face, 3))
    cand = bad_edge & (length <= max_len)
    if not cand.any():
        return v, f, 0
    # vertex adjacency (symmetric, 0/1) and common neighbours of each candidate
    A = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                   shape=(nv, nv)).tocsr()
    ci = np.nonzero(cand)[0]
    a, b = e[ci, 0], e[ci, 1]
    common = np.asarray(A[a].multiply(A[b]).sum(1)).ravel()
    # faces per edge: 2 on a closed manifold; the link condition asks 2 common neighbours
    n_faces = np.bincount(fe, minlength=len(e))[ci]
    # the vertices opposite the edge keep a valence of 3 or more (else two of
    # their faces would coincide: a tetrahedron collapses to a double triangle)
    valence = np.diff(A.indptr)
    opposite = np.full(len(e), np.iinfo(np.int64).max)
    np.minimum.at(opposite, fe, valence[f.reshape(-1)])
    ok = (common == 2) & (n_faces == 2) & (opposite[ci] > 3)
    # no fold: the faces of a or b that survive keep their orientation
    mid = 0.5 * (v[a] + v[b])
    face_of = np.repeat(np.arange(len(f)), 3)
    corner = np.tile(np.arange(3), len(f))
    vert = f.reshape(-1)
    # (candidate, face) pairs for the faces around a and b
    inc = coo_matrix((np.ones(len(vert)), (vert, face_of)), shape=(nv, len(f))).tocsr()
    for ends in (a, b):
        sub = inc[ends].tocoo()
        k, fid = sub.row, sub.col
        tri = f[fid]
        keep = ~((tri == a[k, None]).any(1) & (tri == b[k, None]).any(1))  # faces on the edge vanish
        k, fid, tri = k[keep], fid[keep], tri[keep]
        p = v[tri]
        moved = (tri == a[k, None]) | (tri == b[k, None])
        q = np.where(moved[..., None], mid[k][:, None, :], p)
        n0 = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        n1 = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
        fold = (np.einsum("ij,ij->i", n0, n1) <= 0) | (np.linalg.norm(n1, axis=1) <= 0)
        ok[np.unique(k[fold])] = False
    ci, a, b, mid = ci[ok], a[ok], b[ok], mid[ok]
    if len(ci) == 0:
        return v, f, 0
    # independent set: the smallest (length, id) among the candidates within one ring
    key = np.full(nv, np.inf)
    rank = np.empty(len(ci))
    rank[np.lexsort((ci, length[ci]))] = np.arange(len(ci))
    np.minimum.at(key, a, rank)
    np.minimum.at(key, b, rank)
    rows, cols = A.nonzero()  # the neighbours' keys: min over the one-ring and itself
    near = key.copy()
    np.minimum.at(near, rows, key[cols])
    chosen = (rank <= near[a]) & (rank <= near[b])
    a, b, mid = a[chosen], b[chosen], mid[chosen]
    v = v.copy()
    v[a] = mid
    remap = np.arange(nv)
    remap[b] = a
    f = remap[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    return v, f, int(len(a))


def collapse_slivers(vertices, faces, cell: float, max_length: float = 0.25, angle: float = SLIVER_ANGLE,
                     rounds: int = 8):
    """Collapse the short edges of triangles with an angle under ``angle``
    degrees (module docstring) in a closed triangle mesh.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) vertex ids, consistently oriented.
        cell: the grid's cell size, in the vertices' units.
        max_length: collapse edges no longer than this many cells.
        angle: in degrees, the smallest angle below which a triangle's
            short edge is a candidate.
        rounds: at most this many rounds of independent collapses.

    Returns:
        ``(vertices, faces, n_collapsed)``: the mesh with unused vertices
        removed, and the number of edges collapsed.
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not cell > 0:
        raise ValueError(f"cell: expected a positive cell size, got {cell!r}")
    total = 0
    for _ in range(int(rounds)):
        if len(f) == 0:
            break
        v, f, n = _one_round(v, f, float(max_length) * float(cell), float(angle))
        total += n
        if n == 0:
            break
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    new = np.cumsum(used) - 1
    return v[used], new[f], total
