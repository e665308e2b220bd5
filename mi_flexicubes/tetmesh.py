r"""Tetrahedral meshes of the inside (``extract(..., tetmesh=True)``).

After Liang and Zhang, as in the FlexiCubes paper (Sec. 4.7). Tet vertices:
the surface vertices (dual vertices, and in training mode the quad midpoints),
the grid vertices inside (``s < 0``), and the centres (mean deformed corner) of
cubes entirely inside. Tets:

* every sign-changing grid edge: the pyramid from its inside end to its quad,
  split along the surface triangles (2 tets; 4 around the midpoint when
  training), so the tet mesh is bounded by exactly the extracted surface;
* every grid edge with both ends inside: 4 tets
  :math:`(x_0, x_1, p_i, p_{i+1})` around it, where :math:`p_i` is the point
  of the i-th cube around the edge (counter-clockwise about the edge): its
  centre when the cube is entirely inside, otherwise the dual vertex that
  bounds the inside component holding the edge
  (:data:`mi_flexicubes.tables.INSIDE_EDGE_VERTEX`; this is how cubes with
  several dual vertices pick the right one).

A diamond tet lies across one face between two cubes, and takes each cube's
point for that face (:data:`mi_flexicubes.tables.FACE_EDGE_VERTEX`): the patch
owning the face's sign-change edges, which is also the vertex the pyramids on
that face use, so all faces match. Where a cube's inside component touches two
surface patches (the paper's C18 configurations) its two faces around an edge
can name different patches; a filler tet ``(x_0, x_1, p_in, p_out)`` then
closes the wedge inside the cube, and the fillers of a C18 cube close into a
ring around the segment between its two dual vertices. Two inverted
neighbours (C16/C19) join their ambiguous face's inside corners across it;
the 4 tets around that diagonal (:data:`mi_flexicubes.tables.BRIDGE_RING`)
fill the bridge.
Tets are positive on an undeformed grid: each quad is split along a
diagonal that keeps its pyramid positive where only one does (in training,
its midpoint is put on that diagonal; :func:`~mi_flexicubes.extract.extract_surface`
with ``apex_split``). Only a quad where neither diagonal does, or deformation
that folds cells, leaves inverted tets (docs/tetmesh.md has the rates);
:meth:`FlexiCubesTetMesh.untangle` (:mod:`mi_flexicubes.untangle`), which
``extract`` applies unless ``untangle=False``, repairs them.

Export: Gmsh MSH 2.2 ASCII (:func:`write_msh`, :func:`read_msh`), which Gmsh,
meshio and ParaView read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from . import tables
from . import untangle as _untangle
from .extract import cube_corner0, device_tables, extract_surface, grid_position, vertex_coords
from .kernels import gather_var, per_variant, sel3

@per_variant
def _bridge_tables():
    c = tables.BRIDGE_CORNERS
    axis = np.zeros(256, np.uint32)
    for k in range(256):
        if c[k, 0] >= 0:
            axis[k] = int(np.nonzero(tables.AMBIGUOUS_DIRECTION[k])[0][0])
    return (mi.UInt32(np.maximum(c, 0).astype(np.uint32).ravel()),
            mi.UInt32(np.maximum(tables.BRIDGE_RING, 0).astype(np.uint32).ravel()),
            mi.Bool((c[:, 0] >= 0)), mi.UInt32(axis))


def _bridges(grid, keep, g_index, off_g):
    """The 4 tets around the diagonal that two inverted neighbours join (see
    :data:`mi_flexicubes.tables.BRIDGE_RING`), for each such pair."""
    UInt32 = mi.UInt32
    corners, ring, has, axis_t = _bridge_tables()
    case_s = keep["case_s"]
    n_s = dr.width(case_s)
    sidx = dr.arange(UInt32, n_s)
    lower = dr.compress(dr.gather(mi.Bool, keep["invert"], sidx) & dr.gather(mi.Bool, has, case_s))
    if dr.width(lower) == 0:
        return []
    c = dr.gather(UInt32, case_s, lower)
    cube = dr.gather(UInt32, keep["surf"], lower)
    v0 = cube_corner0(grid, cube)[3]
    sx, sy, sz = grid.vertex_strides
    offs = [int(o[0]) * sx + int(o[1]) * sy + int(o[2]) * sz for o in tables.CORNER_OFFSETS]
    offset_t = mi.UInt32(np.asarray(offs, np.uint32))
    x = [off_g + dr.gather(UInt32, g_index, v0 + dr.gather(UInt32, offset_t, dr.gather(UInt32, corners, c * 2 + k)))
         for k in (0, 1)]
    axis = dr.gather(UInt32, axis_t, c)
    nb = cube + sel3(axis, UInt32(grid.cube_strides[0]), UInt32(grid.cube_strides[1]),
                      UInt32(grid.cube_strides[2]))
    s_nb = dr.gather(UInt32, keep["cube_to_surf"], nb)
    vert = device_tables()["vert"]
    pts = []
    for j in range(4):
        which = dr.gather(UInt32, ring, (c * 4 + j) * 2)
        e = dr.gather(UInt32, ring, (c * 4 + j) * 2 + 1)
        s_j = dr.select(which == 1, s_nb, lower)
        r = dr.gather(UInt32, keep["case_r"], s_j)
        k = (dr.gather(UInt32, vert, r) >> (2 * e)) & 3
        pts.append(dr.gather(UInt32, keep["vbase"], s_j) + k)
    out = []
    for j in range(4):
        a, b = pts[j], pts[(j + 1) % 4]
        keep_idx = dr.compress(a != b)
        if dr.width(keep_idx):
            out.append(tuple(dr.gather(UInt32, y, keep_idx) for y in (x[0], x[1], a, b)))
    return out


@per_variant
def _face_table():
    t = np.maximum(tables.FACE_EDGE_VERTEX, 0).astype(np.uint32)  # (256, 2, 12, 2)
    return mi.UInt32(t.ravel())


@dataclass
class FlexiCubesTetMesh:
    """A tetrahedral mesh of the inside.

    Attributes:
        vertices: (V,) ``mi.Point3f``, differentiable like the surface.
        tets: (T,) ``mi.Vector4u``, oriented so that ``(b-a) . ((c-a) x (d-a)) > 0``
            (on an undeformed grid all but rare folded quads; see the module docs).
        num_surface_vertices: the first vertices are the surface's.
        surface: the :class:`~mi_flexicubes.mesh.FlexiCubesMesh` that bounds it.
    """

    vertices: mi.Point3f
    tets: mi.Vector4u
    num_surface_vertices: int
    surface: object

    @property
    def num_vertices(self) -> int:
        return dr.width(self.vertices)

    @property
    def num_tets(self) -> int:
        return dr.width(self.tets)

    def numpy(self):
        """``(vertices (V, 3) float32, tets (T, 4) int64)``."""
        v = np.asarray(dr.detach(self.vertices).numpy(), np.float32).T.reshape(-1, 3)
        t = np.asarray(self.tets.numpy(), np.int64).T.reshape(-1, 4)
        return np.ascontiguousarray(v), np.ascontiguousarray(t)

    def write_msh(self, path) -> None:
        write_msh(path, *self.numpy())

    def signed_volumes(self) -> mi.Float:
        """(T,) ``mi.Float``: the signed volume of each tet (positive: oriented)."""
        return _untangle.tet_volumes(dr.detach(self.vertices), self.tets)

    @property
    def num_inverted(self) -> int:
        """Number of tets with signed volume ``<= 0`` (0 for an empty mesh)."""
        if self.num_tets == 0:
            return 0
        c = dr.count(self.signed_volumes() <= 0)
        return int(c[0] if dr.is_array_v(c) else c)

    def untangle(self, iterations: int = 200, target: float = 0.01, max_move: float = 1.0,
                 flips: bool = True, steiner: bool = True, rounds: int = 20) -> "FlexiCubesTetMesh":
        r"""A copy in which tets that deformation inverted are made positive.

        Deformation can carry inside grid vertices past the surface, and a tet
        mesh bounded by the surface cannot use them with positive volume.
        Smoothing and optimal placement of interior vertices, 3-2 and 4-4
        flips (``flips``) and edge splits (``steiner``), alternated for at
        most ``rounds`` rounds around the inverted tets (:mod:`mi_flexicubes.untangle` states them); the
        surface's vertices and triangles stay exactly as extracted, the mesh
        stays conforming with the same total volume, and away from the
        inverted tets nothing changes. With every tet positive the result is
        a valid tetrahedralisation of the inside.

        Args:
            iterations: smoothing steps per round (each 1 % of the mean tet size).
            target: the volume smoothing aims for, times the mean tet volume.
            max_move: how far a vertex may move, in mean tet edge lengths.
            flips, steiner: enable edge removal and edge splits.
            rounds: at most this many rounds of smoothing, placement and flips or splits.

        Gradients pass through the moved vertices as through the original
        ones (the displacement is a constant; a new vertex is the midpoint of
        its edge's differentiable ends); connectivity is discrete. Tets that
        stay inverted (where the surface intersects itself no repair can
        exist): ``tm.signed_volumes() <= 0``.
        """
        for name, val, lo in (("iterations", iterations, 0), ("rounds", rounds, 1)):
            if not isinstance(val, int) or isinstance(val, bool) or val < lo:
                raise ValueError(f"{name}: expected an integer >= {lo}, got {val!r}")
        for name, val in (("target", target), ("max_move", max_move)):
            if not isinstance(val, (int, float)) or isinstance(val, bool) or not val >= 0:
                raise ValueError(f"{name}: expected a number >= 0, got {val!r}")
        if self.num_tets == 0:
            return self
        ns = self.num_surface_vertices
        V = np.asarray(dr.detach(self.vertices).numpy(), np.float64).T.reshape(-1, 3)
        T = np.asarray(self.tets.numpy(), np.int64).T.reshape(-1, 4)
        f = np.asarray(self.surface.faces.numpy(), np.int64).T.reshape(-1, 3)
        V, T_new, splits = _untangle.repair(V, T, ns, f, iterations=iterations, target=target,
                                            max_move=max_move, flips=flips, steiner=steiner, rounds=rounds)
        # the differentiable positions: the original vertices, then each
        # Steiner point as the midpoint of its edge, plus the displacement
        base = self.vertices
        for pairs in splits:
            ends = [dr.gather(mi.Point3f, base, mi.UInt32(np.ascontiguousarray(pairs[:, k], dtype=np.uint32)))
                    for k in (0, 1)]
            base = _concat_points([base, mi.Point3f(0.5 * (ends[0] + ends[1]))])
        v = mi.Point3f(*np.ascontiguousarray(V.T, dtype=np.float32))
        moved = base + mi.Vector3f(v - dr.detach(base))
        tets = self.tets if T_new is T else mi.Vector4u(*np.ascontiguousarray(T_new.T, dtype=np.uint32))
        return FlexiCubesTetMesh(vertices=mi.Point3f(moved), tets=tets, num_surface_vertices=ns,
                                 surface=self.surface)


def _concat_points(parts):
    """Differentiable concatenation of Point3f arrays."""
    total = sum(dr.width(p) for p in parts)
    idx = dr.arange(mi.UInt32, total)
    out = mi.Point3f(0)
    start = 0
    for p in parts:
        n = dr.width(p)
        if n:
            active = (idx >= start) & (idx < start + n)
            out += gather_var(mi.Point3f, p, idx - start, active)
        start += n
    return out


def _concat_u4(parts):
    total = sum(dr.width(p[0]) for p in parts)
    out = [dr.empty(mi.UInt32, total) for _ in range(4)]
    start = 0
    for p in parts:
        n = dr.width(p[0])
        if n:
            idx = dr.arange(mi.UInt32, n) + start
            for k in range(4):
                dr.scatter(out[k], p[k], idx)
        start += n
    return mi.Vector4u(*out)


def extract_tets(grid, inp: dict, training: bool = False):
    """Build the tetrahedral mesh; returns (FlexiCubesTetMesh fields as a dict, surface dict)."""
    keep = {}
    surf = extract_surface(grid, inp, training=training, keep=keep, apex_split=True)
    if dr.width(surf["faces"]) == 0:
        return None, surf
    UInt32 = mi.UInt32
    rx, ry, rz = grid.res
    strides = grid.vertex_strides
    cstrides = grid.cube_strides
    n_surf_v = dr.width(surf["vertices"])

    # inside grid vertices and fully inside cubes, numbered by prefix sums
    inside = dr.detach(inp["sdf"]) < 0
    g_index = dr.prefix_sum(mi.UInt32(dr.select(inside, 1, 0)))
    g_list = dr.compress(inside)
    n_g = dr.width(g_list)
    g_pos = grid_position(grid, inp["deform"], *vertex_coords(grid, g_list), g_list)
    case = keep["case"]
    full = case == 255
    c_index = dr.prefix_sum(mi.UInt32(dr.select(full, 1, 0)))
    c_list = dr.compress(full)
    center = mi.Point3f()
    if dr.width(c_list):
        cx, cy, cz, cv0 = cube_corner0(grid, c_list)
        center = mi.Point3f(0)
        for c in range(8):
            ox, oy, oz = (int(o) for o in tables.CORNER_OFFSETS[c])
            vid = cv0 + (ox * strides[0] + oy * strides[1] + oz * strides[2])
            center += grid_position(grid, inp["deform"], cx + ox, cy + oy, cz + oz, vid)
        center = center / 8.0
    off_g = dr.opaque(UInt32, n_surf_v)
    off_c = dr.opaque(UInt32, n_surf_v + n_g)
    vertices = _concat_points([surf["vertices"], g_pos, center])

    # pyramids: each surface triangle with the inside end of its quad's edge
    faces = surf["faces"]
    n_f = dr.width(faces)
    q = dr.arange(UInt32, n_f) >> (2 if training else 1)
    qs = dr.gather(UInt32, keep["quad_surf"], q)
    qa = dr.gather(UInt32, keep["quad_axis"], q)
    lower_in = dr.gather(mi.Bool, keep["quad_lower_inside"], q)
    cube = dr.gather(UInt32, keep["surf"], qs)
    v0 = cube_corner0(grid, cube)[3]
    step = sel3(qa, UInt32(strides[0]), UInt32(strides[1]), UInt32(strides[2]))
    apex = dr.select(lower_in, v0, v0 + step)
    apex_id = off_g + dr.gather(UInt32, g_index, apex)
    parts = [(faces.x, faces.z, faces.y, apex_id)]

    # diamonds around edges with both ends inside
    T = _face_table()
    vidx = dr.arange(UInt32, grid.n_vertices)
    coords = vertex_coords(grid, vidx)
    res = (rx, ry, rz)
    for a in range(3):
        u, v = (a + 1) % 3, (a + 2) % 3
        ok = ((coords[a] < res[a]) & (coords[u] >= 1) & (coords[u] < res[u])
              & (coords[v] >= 1) & (coords[v] < res[v]))
        both = ok & inside & dr.gather(mi.Bool, inside, vidx + strides[a], ok)
        e = dr.compress(both)
        if dr.width(e) == 0:
            continue
        ex, ey, ez = vertex_coords(grid, e)
        cube0 = ex + rx * (ey + ry * ez)  # the cube at offsets (0, 0)
        su, sv = cstrides[u], cstrides[v]
        cubes = [cube0 - su - sv, cube0 - sv, cube0, cube0 - su]
        local = [3, 2, 0, 1]
        # the tet between cubes i and i+1 lies across a face perpendicular to
        # u (i even) or v (i odd); each cube gives its point per face
        pts = []  # pts[i][w]: point of cube i for its face perpendicular to u (w=0) / v (w=1)
        for i in range(4):
            cc = dr.gather(UInt32, case, cubes[i])
            is_full = cc == 255
            centre = off_c + dr.gather(UInt32, c_index, cubes[i], is_full)
            s_i = dr.gather(UInt32, keep["cube_to_surf"], cubes[i], ~is_full)
            r = dr.gather(UInt32, keep["case_r"], s_i, ~is_full)
            inv = dr.gather(mi.Bool, keep["invert"], s_i, ~is_full)
            base = dr.gather(UInt32, keep["vbase"], s_i, ~is_full)
            row = ((r * 2 + dr.select(inv, 1, 0)) * 12 + (4 * a + local[i])) * 2
            pts.append([dr.select(is_full, centre, base + dr.gather(UInt32, T, row + w, ~is_full))
                        for w in (0, 1)])
        g0 = off_g + dr.gather(UInt32, g_index, e)
        g1 = off_g + dr.gather(UInt32, g_index, e + strides[a])
        for i in range(4):
            w = i & 1
            parts.append((g0, g1, pts[i][w], pts[(i + 1) % 4][w]))
            # filler inside cube i between its entry (from cube i-1) and exit points
            p_in, p_out = pts[i][1 - w], pts[i][w]
            differ = dr.compress(p_in != p_out)
            if dr.width(differ):
                parts.append(tuple(dr.gather(UInt32, x, differ) for x in (g0, g1, p_in, p_out)))
    parts += _bridges(grid, keep, g_index, off_g)
    tets = _concat_u4(parts)
    return dict(vertices=vertices, tets=tets, num_surface_vertices=n_surf_v), surf


def write_msh(path, vertices, tets) -> None:
    """Write a tetrahedral mesh as Gmsh MSH 2.2 ASCII (1-based node ids), atomically."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    t = np.asarray(tets, np.int64).reshape(-1, 4)
    tmp = str(path) + ".tmp"
    with open(tmp, "w") as fh:
        fh.write("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n%d\n" % len(v))
        np.savetxt(fh, np.column_stack([np.arange(1, len(v) + 1), v]), fmt="%d %.9g %.9g %.9g")
        fh.write("$EndNodes\n$Elements\n%d\n" % len(t))
        ids = np.arange(1, len(t) + 1)
        np.savetxt(fh, np.column_stack([ids, np.full(len(t), 4), np.full(len(t), 2), np.zeros(len(t), int),
                                        np.ones(len(t), int), t + 1]), fmt="%d")
        fh.write("$EndElements\n")
    os.replace(tmp, path)


def read_msh(path):
    """Read the tetrahedra of a Gmsh MSH 2.2 ASCII file: ``(vertices (V, 3), tets (T, 4))`` (0-based)."""
    with open(path) as fh:
        lines = fh.read().split("\n")
    try:
        i = lines.index("$MeshFormat")
        if not lines[i + 1].startswith("2."):
            raise ValueError(f"path: {path} is MSH {lines[i + 1].split()[0]}, only 2.x ASCII is read")
        i = lines.index("$Nodes")
        n = int(lines[i + 1])
        nodes = np.array([list(map(float, l.split())) for l in lines[i + 2:i + 2 + n]])
        ids = {int(k): j for j, k in enumerate(nodes[:, 0])}
        i = lines.index("$Elements")
        m = int(lines[i + 1])
        tets = []
        for l in lines[i + 2:i + 2 + m]:
            f = list(map(int, l.split()))
            if f[1] == 4:
                ntags = f[2]
                tets.append([ids[x] for x in f[3 + ntags:7 + ntags]])
    except (ValueError, IndexError, KeyError) as e:
        raise ValueError(f"path: {path} is not a valid MSH 2.2 ASCII tetrahedral mesh ({e})") from None
    return nodes[:, 1:4], np.asarray(tets, np.int64).reshape(-1, 4)


def canonical_faces(f):
    """``f`` (F, 3) with each triangle rotated so its smallest index comes first
    (the winding kept): triangles compare as tuples whatever their start."""
    f = np.asarray(f)
    r = np.argmin(f, axis=1)
    idx = (r[:, None] + np.arange(3)[None, :]) % 3
    return np.take_along_axis(f, idx, axis=1)


def signed_volume(v, f):
    """The volume a closed, outward-wound triangle mesh encloses (float64)."""
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def tet_mesh_stats(v, T, surf_v, surf_f, cell):
    """What the tests and benchmarks check of a tet mesh ``(v, T)`` against
    the surface ``(surf_v, surf_f)`` it should fill (float64):

    ``vol`` (T,) signed tet volumes and their sum ``volume``; ``surface_volume``
    the volume the surface encloses; ``boundary_faces`` the triangles in one
    tet only; ``extra_boundary`` / ``missing_surface`` boundary triangles not
    on the surface and surface triangles not on the boundary (by vertex index,
    so only where both share ``v``); ``overfull_faces`` triangles in more than
    two tets; ``max_edge_cells`` the longest tet edge in units of ``cell``."""
    v, T = np.asarray(v), np.asarray(T)
    a, b, c, d = (v[T[:, i]].astype(np.float64) for i in range(4))
    vol = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6
    faces = np.concatenate([T[:, [0, 2, 1]], T[:, [0, 1, 3]], T[:, [0, 3, 2]], T[:, [1, 2, 3]]])
    _, inv, cnt = np.unique(np.sort(faces, 1), axis=0, return_inverse=True, return_counts=True)
    bnd = faces[cnt[inv.reshape(-1)] == 1]
    sb = {tuple(x) for x in canonical_faces(bnd)}
    ss = {tuple(x) for x in canonical_faces(surf_f)}
    edges = np.concatenate([T[:, [i, j]] for i in range(4) for j in range(i + 1, 4)])
    elen = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    return dict(vol=vol, volume=vol.sum(), surface_volume=signed_volume(surf_v, surf_f),
                boundary_faces=int(np.sum(cnt == 1)), extra_boundary=len(sb - ss), missing_surface=len(ss - sb),
                overfull_faces=int(np.sum(cnt > 2)), max_edge_cells=float(elen.max() / cell), n=len(T))
