r"""Mesh quality metrics of the FlexiCubes paper (supplement C.2).

All distances are in the units of the meshes (the benchmark scales shapes to
a longest side of 1.8 in [-1, 1]^3). ``A`` is the reconstruction, ``B`` the
reference, each sampled with ``n_points`` surface points (100k by default).

* **CD**: Chamfer distance, mean squared nearest-neighbour distance from A to
  B plus from B to A.
* **F1** at threshold ``tau`` (0.003): precision = share of A's points within
  ``tau`` of B, recall = share of B's points within ``tau`` of A,
  ``F1 = 2PR / (P + R)``.
* **ECD / EF1**: the same on *edge points*: sample points whose normal differs
  by more than ``edge_angle`` (30 degrees) from a neighbour's among their
  ``k = 8`` nearest samples within ``edge_radius`` (0.02): points on creases.
  EF1 uses ``tau_edge`` (0.005).
* **IN>5**: percentage of A's sample points whose normal deviates by more than
  5 degrees from the normal at the nearest point of B.
* **SA<10**: percentage of A's triangles with a smallest angle below 10 degrees.
* non-manifold edges (in more than two triangles), non-manifold vertices
  (whose triangles form more than one fan), boundary edges.
* self-intersections: mesh edges that pierce a triangle not sharing a vertex
  with them (Mitsuba ray casts along the middle 98 % of each edge; a piercing
  hidden behind another triangle on the same ray, or within 1 % of an edge's
  end, is missed, so this is a lower bound).
"""

from __future__ import annotations

import numpy as np


def _sample(v, f, n, seed):
    import trimesh

    tm = trimesh.Trimesh(vertices=v, faces=f, process=False)
    pts, fid = trimesh.sample.sample_surface(tm, n, seed=seed)
    return pts, tm.face_normals[fid]


def _f1(da, db, tau):
    p = float(np.mean(da < tau))
    r = float(np.mean(db < tau))
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def edge_points(points, normals, angle_deg=30.0, radius=0.02, k=8):
    """Boolean mask of sample points on creases (see the module docstring)."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(points).query(points, k=k + 1, distance_upper_bound=radius)
    valid = np.isfinite(d[:, 1:])
    jj = np.where(valid, j[:, 1:], 0)
    cos = np.einsum("ij,ikj->ik", normals, normals[jj])
    return np.any(valid & (cos < np.cos(np.radians(angle_deg))), axis=1)


def triangle_min_angles(v, f):
    """(F,) smallest angle of each triangle, in degrees (0 for degenerate ones)."""
    t = np.asarray(v, np.float64)[np.asarray(f)]
    out = np.full(len(f), 180.0)
    for i in range(3):
        a = t[:, (i + 1) % 3] - t[:, i]
        b = t[:, (i + 2) % 3] - t[:, i]
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-30)
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        ang[(na == 0) | (nb == 0)] = 0.0
        out = np.minimum(out, ang)
    return out


def _merge_by_position(v, f):
    """Vertices merged by position (9 decimals); degenerate faces dropped."""
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    uniq, inv = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    f = inv.reshape(-1)[f]
    return uniq, f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]


def manifold_defects(v, f, merge: bool = True) -> dict:
    """Counts of non-manifold edges and vertices and of boundary edges
    (vertices merged by position first, unless ``merge`` is False: then the
    mesh's own vertex indices are the topology)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if merge:
        v, f = _merge_by_position(v, f)
    f = np.asarray(f, np.int64)
    nf = len(f)
    if nf == 0:
        return dict(non_manifold_edges=0, non_manifold_vertices=0, boundary_edges=0)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    fid = np.tile(np.arange(nf), 3)
    key = np.sort(e, axis=1)
    uniq, einv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    einv = einv.reshape(-1)
    # corners (face, vertex) joined across manifold edges; a vertex whose
    # corners fall into several groups is non-manifold
    corner = lambda face, vert: face * 3 + np.argmax(f[face] == vert[:, None], axis=1)  # noqa: E731
    order = np.argsort(einv, kind="stable")
    e_sorted = einv[order]
    start = np.searchsorted(e_sorted, np.arange(len(uniq)))
    two = counts == 2
    a = order[start[two]]
    b = order[start[two] + 1]
    rows, cols = [], []
    for end in (0, 1):
        vert = key[a][:, end]
        rows.append(corner(fid[a], vert))
        cols.append(corner(fid[b], vert))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * nf, 3 * nf))
    _, lab = connected_components(g, directed=False)
    cv = f.reshape(-1)
    pairs = np.unique(np.stack([cv, lab], 1), axis=0)
    groups = np.bincount(pairs[:, 0])
    return dict(non_manifold_edges=int(np.sum(counts > 2)),
                non_manifold_vertices=int(np.sum(groups > 1)),
                boundary_edges=int(np.sum(counts == 1)))


def self_intersections(v, f):
    """Edges that pierce a non-adjacent triangle: ``(edges (k, 2, 3),
    triangles (k, 3, 3))``, the positions of each piercing edge's ends and of
    the triangle it pierces (a lower bound: one hit per edge)."""
    import mitsuba as mi

    from .render import mesh_shape

    v, f = _merge_by_position(v, f)
    if len(f) == 0:
        return np.zeros((0, 2, 3)), np.zeros((0, 3, 3))
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    scene = mi.load_dict({"type": "scene", "mesh": mesh_shape(v, f)})
    p0, p1 = v[e[:, 0]], v[e[:, 1]]
    d = p1 - p0
    length = np.linalg.norm(d, axis=1)
    ok = length > 1e-12
    d = d / np.maximum(length, 1e-12)[:, None]
    # the first and last 1 % of each edge are skipped: a ray grazing the
    # triangles around an end vertex is rounding, not an intersection
    eps = 0.01 * length
    o = p0 + eps[:, None] * d
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    ray.maxt = mi.Float((length - 2 * eps).astype(np.float32))
    si = scene.ray_intersect(ray)
    hit = si.is_valid().numpy() & ok
    prim = si.prim_index.numpy()
    tri = f[np.where(hit, prim, 0)]
    shares = np.any((tri == e[:, :1]) | (tri == e[:, 1:]), axis=1)
    k = hit & ~shares
    return v[e[k]], v[tri[k]]


def self_intersecting_edges(v, f) -> int:
    """Number of edges that pierce a non-adjacent triangle (a lower bound)."""
    return len(self_intersections(v, f)[0])


def mesh_metrics(v, f, v_ref, f_ref, n_points: int = 100_000, tau: float = 0.003,
                 tau_edge: float = 0.005, seed: int = 0) -> dict:
    """All metrics of the module docstring for reconstruction (v, f) against (v_ref, f_ref)."""
    from scipy.spatial import cKDTree

    pa, na = _sample(v, f, n_points, seed)
    pb, nb = _sample(v_ref, f_ref, n_points, seed + 1)
    da, ja = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    out = dict(cd=float(np.mean(da ** 2) + np.mean(db ** 2)), f1=_f1(da, db, tau))
    ea, eb = edge_points(pa, na), edge_points(pb, nb)
    if ea.sum() and eb.sum():
        dea, _ = cKDTree(pb[eb]).query(pa[ea])
        deb, _ = cKDTree(pa[ea]).query(pb[eb])
        out.update(ecd=float(np.mean(dea ** 2) + np.mean(deb ** 2)), ef1=_f1(dea, deb, tau_edge))
    else:
        out.update(ecd=None, ef1=None)
    cos = np.abs(np.einsum("ij,ij->i", na, nb[ja]))
    out["in_gt_5deg_pct"] = float(100 * np.mean(cos < np.cos(np.radians(5.0))))
    out["sa_lt_10deg_pct"] = float(100 * np.mean(triangle_min_angles(v, f) < 10.0))
    out.update(manifold_defects(v, f))
    out.update(edge_points_reconstruction=int(ea.sum()), edge_points_reference=int(eb.sum()),
               faces=int(len(f)), self_intersecting_edges=self_intersecting_edges(v, f))
    return out
