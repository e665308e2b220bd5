r"""Dual Marching Cubes tables, derived from the geometry of the unit cube.

Nothing here is pasted: every table is computed at import time from the cube's
corners, edges and faces and from one rule for ambiguous faces.

Cube geometry
-------------
Corner ``c`` (0..7) sits at offset ``(c & 1, (c >> 1) & 1, (c >> 2) & 1)``.
Edge ``e = 4 a + o_u + 2 o_v`` runs along axis ``a`` (0 = x, 1 = y, 2 = z) from
corner ``(o_u << u) | (o_v << v)`` to that corner ``| (1 << a)``, where
``u = (a + 1) % 3`` and ``v = (a + 2) % 3`` are the other two axes in cyclic
order (so ``u x v = a``).

Sign configurations
-------------------
A configuration ``case`` (0..255) has bit ``c`` set when corner ``c`` is
*inside* (SDF < 0). An edge is a *sign-change edge* when its two corners differ.

Surface patches
---------------
On each cube face the isosurface crosses the face's sign-change edges; with two
of them it is one segment between them. A face with four (diagonally opposite
corners of equal sign) is *ambiguous*: either pair of opposite corners may be
joined. The rule used here separates the inside corners: each inside corner of
an ambiguous face is cut off by its own segment (the choice of the classic
Marching Cubes table that the Dual Marching Cubes and FlexiCubes tables derive
from; kaolin's outputs agree with it). Every sign-change edge then touches
exactly two segments, one on each of its two faces, so the segments form
disjoint closed polygons on the cube's surface. Each polygon bounds one surface
patch (a disk, as in Marching Cubes without tunnels) and gets one dual vertex,
which owns the polygon's edges. With this rule 2/162/82/8/2 configurations emit
0/1/2/3/4 dual vertices, and 120 configurations group their edges differently
from their complement.

Face ambiguity (the paper's C16/C19)
------------------------------------
Across a face shared by cubes A and B, the dual edge between A's vertex P and
B's vertex Q belongs to one quad for every sign-change edge of the face owned by
both. On an ambiguous face where both segments belong to a single patch in A
*and* in B, that dual edge lies on four quads: a non-manifold edge. The
configurations with such a face are *flagged*; each has exactly one ambiguous
face, whose direction is stored. When two flagged cubes meet on that face, both
use the table of their complement (``255 - case``), which splits the face into
two patches on both sides, consistently.

Tetrahedralisation support
--------------------------
For each configuration and corner, the bit mask of dual vertices whose patch
has a sign-change edge at that corner (:data:`CORNER_VERTEX_MASK`): the dual
vertices that bound the region of the cube around that corner.

:data:`INSIDE_EDGE_VERTEX` ``[table, inverted, e]`` names, for a cube edge
``e`` whose two corners are inside, the dual vertex that a tetrahedral mesh
uses for this cube around that edge: the patch bounding the inside component
of the cube that contains the edge (components of inside corners joined by
cube edges, and across an ambiguous face only in an inverted cube, whose table
separates the outside corners there). ``table`` is the configuration whose
table the cube uses (its own, or ``255 - case`` when inverted). Where a
component touches several patches (the paper's C18 and kin) the smallest is
taken; :data:`INSIDE_EDGE_AMBIGUOUS` flags those entries.

:data:`FACE_EDGE_VERTEX` ``[table, inverted, e, w]`` refines this per cube
face: for the face through inside edge ``e`` perpendicular to the edge's
``w``-th other axis (0: ``u``, 1: ``v``), the patch that owns the face's
sign-change edges (a face through an inside edge is never ambiguous, so they
are one segment of one patch), or :data:`INSIDE_EDGE_VERTEX` where the face
has none. A tetrahedron that lies across that face uses this vertex; where a
cube's two faces around the edge name different patches (C18), a filler
tetrahedron closes the wedge between them.

:data:`BRIDGE_CORNERS` and :data:`BRIDGE_RING` describe, for a flagged
configuration whose ambiguous face lies on the cube's +axis side, the
"bridge" that two inverted neighbours share: their tables join the face's two
inside corners across it, so the tets of the pair include the 4 around that
diagonal, through the dual vertices of the face's 4 sign-change edges, 2 in
this cube and 2 in the neighbour, in counter-clockwise order about the
diagonal from ``BRIDGE_CORNERS[c][0]`` to ``[1]``. ``BRIDGE_RING[c]`` lists
them as ``(cube, edge)``: cube 0 is this one, 1 the neighbour, ``edge`` the
local edge in that cube.
"""

from __future__ import annotations

import numpy as np

#: (8, 3) int: offset of each cube corner.
CORNER_OFFSETS = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64)


def _derive_edges():
    corners, axis, offs = [], [], []
    for a in range(3):
        u, v = (a + 1) % 3, (a + 2) % 3
        for ov in (0, 1):
            for ou in (0, 1):
                c0 = (ou << u) | (ov << v)
                corners.append((c0, c0 | (1 << a)))
                axis.append(a)
                offs.append((ou, ov))
    return np.array(corners, np.int64), np.array(axis, np.int64), np.array(offs, np.int64)


#: (12, 2) int: the two corners of each edge, the lower one (along its axis) first.
#: (12,) int: the axis of each edge. (12, 2) int: its offsets (o_u, o_v).
EDGE_CORNERS, EDGE_AXIS, EDGE_UV_OFFSET = _derive_edges()


def _derive_faces():
    faces = []
    for fa in range(3):
        for side in (0, 1):
            corners = [c for c in range(8) if (c >> fa) & 1 == side]
            edges = [e for e in range(12)
                     if all((EDGE_CORNERS[e, i] >> fa) & 1 == side for i in range(2))]
            faces.append((fa, side, corners, edges))
    return faces


#: list of 6 faces ``(axis, side, corners, edges)``; face ``2 * axis + side``.
FACES = _derive_faces()


def face_segments(case: int, face: int, separate_inside: bool = True):
    """The isosurface segments on one face: a list of edge pairs."""
    _, _, corners, edges = FACES[face]
    inside = [(case >> c) & 1 for c in range(8)]
    crossing = [e for e in edges if inside[EDGE_CORNERS[e, 0]] != inside[EDGE_CORNERS[e, 1]]]
    if len(crossing) == 2:
        return [tuple(crossing)]
    if len(crossing) == 4:
        cut = 1 if separate_inside else 0
        return [tuple(e for e in crossing if c in EDGE_CORNERS[e])
                for c in corners if inside[c] == cut]
    return []


def derive_patches(case: int, separate_inside: bool = True) -> np.ndarray:
    """Group the sign-change edges of one configuration into surface patches.

    Returns:
        (12,) int: the patch (dual vertex) owning each edge, -1 where the edge
        has no sign change. Patches are numbered by their smallest edge.
    """
    adj = {e: [] for e in range(12)
           if ((case >> EDGE_CORNERS[e, 0]) & 1) != ((case >> EDGE_CORNERS[e, 1]) & 1)}
    for f in range(6):
        for a, b in face_segments(case, f, separate_inside):
            adj[a].append(b)
            adj[b].append(a)
    label = np.full(12, -1, np.int64)
    n = 0
    for e in sorted(adj):
        if label[e] >= 0:
            continue
        stack = [e]
        while stack:
            x = stack.pop()
            if label[x] < 0:
                label[x] = n
                stack.extend(adj[x])
        n += 1
    return label


def _problem_faces(case: int, label: np.ndarray, separate_inside: bool = True):
    """Ambiguous faces whose two segments belong to one patch."""
    out = []
    for f in range(6):
        segs = face_segments(case, f, separate_inside)
        if len(segs) == 2 and label[segs[0][0]] == label[segs[1][0]]:
            out.append(f)
    return out


def _derive_tables():
    edge_vertex = np.stack([derive_patches(c) for c in range(256)])
    num_vertices = edge_vertex.max(axis=1) + 1
    flagged = np.zeros(256, bool)
    direction = np.zeros((256, 3), np.int64)
    for c in range(256):
        faces = _problem_faces(c, edge_vertex[c])
        if faces:
            assert len(faces) == 1, "a flagged configuration has one ambiguous face"
            axis, side = divmod(faces[0], 2)
            flagged[c] = True
            direction[c, axis] = 1 if side else -1
    corner_mask = np.zeros((256, 8), np.int64)
    for c in range(256):
        for e in range(12):
            k = edge_vertex[c, e]
            if k >= 0:
                for corner in EDGE_CORNERS[e]:
                    corner_mask[c, corner] |= 1 << k
    return edge_vertex, num_vertices, flagged, direction, corner_mask


#: (256, 12) int: dual vertex (0..3) owning each edge, -1 for no sign change.
#: (256,) int: number of dual vertices. (256,) bool: configuration has a face
#: that is ambiguous and single-patch (C16/C19). (256, 3) int: direction of
#: that face (unit offset to the neighbouring cube). (256, 8) int: dual-vertex
#: bit mask touching each corner.
EDGE_VERTEX, NUM_VERTICES, AMBIGUOUS_FLAG, AMBIGUOUS_DIRECTION, CORNER_VERTEX_MASK = _derive_tables()


def packed_edge_vertex() -> np.ndarray:
    """(256,) uint32: :data:`EDGE_VERTEX` packed 2 bits per edge (bit 2e),
    with a 12-bit mask of sign-change edges in bits 24..35 dropped: use
    :func:`sign_change_mask` for those. Edges without a vertex read as 0."""
    packed = np.zeros(256, np.uint64)
    for e in range(12):
        packed |= (np.maximum(EDGE_VERTEX[:, e], 0).astype(np.uint64) << np.uint64(2 * e))
    return packed.astype(np.uint32)


def sign_change_mask() -> np.ndarray:
    """(256,) uint32: bit ``e`` set where edge ``e`` changes sign."""
    return ((EDGE_VERTEX >= 0) * (1 << np.arange(12))).sum(axis=1).astype(np.uint32)


def _inside_edge_tables():
    table = np.full((256, 2, 12), -1, np.int64)
    ambiguous = np.zeros((256, 2, 12), bool)
    for t in range(256):
        for inverted in (0, 1):
            case = 255 - t if inverted else t
            inside = [(case >> c) & 1 for c in range(8)]
            # union-find over inside corners
            parent = list(range(8))

            def find(x):
                while parent[x] != x:
                    parent[x] = parent[parent[x]]
                    x = parent[x]
                return x

            for c0, c1 in EDGE_CORNERS:
                if inside[c0] and inside[c1]:
                    parent[find(c0)] = find(c1)
            if inverted:
                for f in range(6):
                    corners = FACES[f][2]
                    if len(face_segments(case, f)) == 2:  # ambiguous: join its inside diagonal
                        ins = [c for c in corners if inside[c]]
                        parent[find(ins[0])] = find(ins[1])
            for e, (c0, c1) in enumerate(EDGE_CORNERS):
                if not (inside[c0] and inside[c1]):
                    continue
                comp = find(c0)
                patches = set()
                for e2, (a, b) in enumerate(EDGE_CORNERS):
                    k = EDGE_VERTEX[t, e2]
                    if k < 0:
                        continue
                    inner = a if inside[a] else b
                    if find(inner) == comp:
                        patches.add(int(k))
                if patches:
                    table[t, inverted, e] = min(patches)
                    ambiguous[t, inverted, e] = len(patches) > 1
    return table, ambiguous


#: (256, 2, 12) int: dual vertex of the inside component around an inside
#: edge (-1: edge not inside, or a fully inside cube); (256, 2, 12) bool:
#: the component touches several patches.
INSIDE_EDGE_VERTEX, INSIDE_EDGE_AMBIGUOUS = _inside_edge_tables()


def _face_edge_table():
    out = np.full((256, 2, 12, 2), -1, np.int64)
    for t in range(256):
        for inverted in (0, 1):
            for e in range(12):
                base = INSIDE_EDGE_VERTEX[t, inverted, e]
                if base < 0:
                    continue
                a = int(EDGE_AXIS[e])
                ou, ov = (int(x) for x in EDGE_UV_OFFSET[e])
                for w, (axis, side) in enumerate((((a + 1) % 3, ou), ((a + 2) % 3, ov))):
                    edges = FACES[2 * axis + side][3]
                    owners = {int(EDGE_VERTEX[t, e2]) for e2 in edges if EDGE_VERTEX[t, e2] >= 0}
                    assert len(owners) <= 1, "a face through an inside edge is not ambiguous"
                    out[t, inverted, e, w] = owners.pop() if owners else base
    return out


#: (256, 2, 12, 2) int: dual vertex a tet across a face uses (see the module docstring).
FACE_EDGE_VERTEX = _face_edge_table()


def _bridge_tables():
    corners = np.full((256, 2), -1, np.int64)
    ring = np.full((256, 4, 2), -1, np.int64)
    for c in np.nonzero(AMBIGUOUS_FLAG)[0]:
        d = AMBIGUOUS_DIRECTION[c]
        axis = int(np.nonzero(d)[0][0])
        if d[axis] < 0:
            continue
        _, _, fcorners, _ = FACES[2 * axis + 1]
        xa, xb = [k for k in fcorners if (c >> k) & 1]
        oa, ob = [k for k in fcorners if not (c >> k) & 1]

        def edge(k0, k1):
            return next(e for e in range(12) if {int(x) for x in EDGE_CORNERS[e]} == {k0, k1})

        def neighbour(e):  # the same grid edge as an edge of the cube at +axis
            return edge(*(int(k) ^ (1 << axis) for k in EDGE_CORNERS[e]))

        n = np.zeros(3)
        n[axis] = 0.25
        centre = (CORNER_OFFSETS[xa] + CORNER_OFFSETS[xb]) / 2.0
        entries = [(0, edge(xa, oa), oa, -n), (1, neighbour(edge(xa, oa)), oa, n),
                   (1, neighbour(edge(xa, ob)), ob, n), (0, edge(xa, ob), ob, -n)]
        proxy = [centre + 0.5 * (CORNER_OFFSETS[o] - centre) + off for _, _, o, off in entries]
        pa, pb = CORNER_OFFSETS[xa].astype(float), CORNER_OFFSETS[xb].astype(float)
        if np.dot(pb - pa, np.cross(proxy[0] - pa, proxy[1] - pa)) < 0:
            entries = entries[::-1]
        corners[c] = (xa, xb)
        ring[c] = [(cube, e) for cube, e, _, _ in entries]
    return corners, ring


BRIDGE_CORNERS, BRIDGE_RING = _bridge_tables()
