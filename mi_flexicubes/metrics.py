r"""Mesh quality metrics of the FlexiCubes paper (supplement C.2).

``A`` is the reconstruction, ``B`` the reference, each sampled with
``n_points`` surface points (100k by default).

**Frame.** The thresholds below (0.003, 0.004, 0.005) are those of the
evaluation protocol the paper's metrics come from (Neural Marching Cubes and
Neural Dual Contouring, Chen et al. 2021, 2022), which measures shapes of unit
size. By default (``normalize="diagonal"``) both meshes are therefore mapped
by the one similarity that centres the *reference's* bounding box at the
origin and gives it a diagonal of 1 (the reconstruction is not normalised by
its own box, so errors of scale and position still count). With
``normalize=None`` everything is measured in the meshes' own units. The
sampling itself sets a floor: two independent samplings of one surface are
about ``sqrt(area / n_points)`` apart (3e-3 for a unit-diagonal block), see
``docs/results/metric_floor.md`` (the definitions and the protocol:
``docs/metrics.md``).

* **CD**: Chamfer distance, mean squared nearest-neighbour distance from A to
  B plus from B to A. ``cd_l1``: the same with plain distances.
* **F1** at threshold ``tau`` (0.003): precision = share of A's points within
  ``tau`` of B, recall = share of B's points within ``tau`` of A,
  ``F1 = 2PR / (P + R)``.
* **ECD / EF1**: the same on *edge points*: sample points with another sample
  within ``edge_radius`` (0.004) whose normal makes ``|cos| < edge_cos``
  (0.2, an angle above 78.5 degrees) with theirs: points on sharp creases.
  ``ecd`` squared like CD, ``ecd_l1`` plain; EF1 at ``tau_edge`` (0.005).
  ``ecd`` is the paper's ECD: the protocol's evaluation code
  (``eval_cd_nc_f1_ecd_ef1.py`` of Neural Dual Contouring) squares the edge
  points' distances as it does the surface points'. ``ecd_l1`` has no
  published counterpart. Undefined (None) where the reference has no edge
  points (that code scores such a shape ECD 0 and EF1 1); EF1 = 0 where
  only the reconstruction has none. A reference with only a few edge
  points (a smooth shape with a few tight fillets) makes ECD and EF1
  sampling noise: :func:`edge_metrics` repeats them over seeds cheaply.
* **IN>5**: percentage of A's sample points whose normal deviates by more than
  5 degrees from the normal at the nearest point of B.
* **SA<10**: percentage of A's triangles with a smallest angle below 10 degrees.
* **far**: ``far_pct``, percentage of A's sample points (of its area) more
  than ``far`` (0.01) from B's nearest sample: surface the reference does
  not have (an open scan's filled pocket, a masks-only fit's concavity).
* non-manifold edges (in more than two triangles), non-manifold vertices
  (whose triangles form more than one fan), boundary edges.
* components: connected components of A's triangles (sharing a vertex,
  vertices merged by position), ``components_reference`` those of B; a fit
  with more than its reference has pieces of its own (the bubbles of
  :mod:`mi_flexicubes.bubbles`, floaters).
* self-intersections: mesh edges that pierce a triangle not sharing a vertex
  with them (Mitsuba ray casts along the middle 98 % of each edge; a piercing
  hidden behind another triangle on the same ray, or within 1 % of an edge's
  end, is missed, so this is a lower bound).
"""

from __future__ import annotations

import numpy as np

from .slivers import min_angles


def sample_surface(v, f, n: int, seed: int = 0):
    """``(points (n, 3), normals (n, 3))``: ``n`` points uniformly by area
    on the mesh ``(v (V, 3), f (F, 3))`` and their triangles' unit normals."""
    import trimesh

    tm = trimesh.Trimesh(vertices=v, faces=f, process=False)
    pts, fid = trimesh.sample.sample_surface(tm, n, seed=seed)
    return pts, tm.face_normals[fid]


def _f1(da, db, tau):
    p = float(np.mean(da < tau))
    r = float(np.mean(db < tau))
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def edge_points(points, normals, radius: float = 0.004, cos_max: float = 0.2):
    """(N,) boolean mask of the sample points on sharp creases: those with
    another point within ``radius`` whose normal makes ``|cos| < cos_max``
    with theirs (see the module docstring). ``points`` (N, 3), ``normals``
    (N, 3) unit vectors."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    flags = np.zeros(len(points), bool)
    if len(points) < 2:
        return flags
    tree = cKDTree(points)
    probe = points[:: max(1, len(points) // 1000)]
    per_point = float(np.mean(tree.query_ball_point(probe, radius, return_length=True)))
    if per_point > 500:
        raise ValueError(f"edge_points: radius={radius} holds about {per_point:.0f} samples per point at this "
                         "sampling density (expected a few); measure normalised meshes (mesh_metrics' "
                         "normalize='diagonal') or pass a smaller radius")
    pairs = tree.query_pairs(radius, output_type="ndarray")
    cos = np.abs(np.einsum("ij,ij->i", normals[pairs[:, 0]], normals[pairs[:, 1]]))
    flags[pairs[cos < cos_max].reshape(-1)] = True
    return flags


def normalization(v_ref):
    """``(center (3,), scale)``: the map ``x -> (x - center) * scale`` that
    centres the bounding box of ``v_ref`` (V, 3) at the origin and gives it a
    diagonal of 1."""
    v_ref = np.asarray(v_ref, np.float64)
    lo, hi = v_ref.min(axis=0), v_ref.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if not diag > 0:
        raise ValueError("v_ref: the reference's bounding box has zero size; cannot normalise")
    return (lo + hi) / 2, 1.0 / diag


#: (F,) smallest angle of each triangle, in degrees (0 for degenerate ones):
#: :func:`mi_flexicubes.slivers.min_angles`, the one definition
triangle_min_angles = min_angles


def merge_by_position(v, f):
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
        v, f = merge_by_position(v, f)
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


def count_components(v, f, merge: bool = True) -> int:
    """Connected components of the triangles ``f`` (F, 3) of ``v`` (V, 3)
    that share a vertex (vertices merged by position first, unless
    ``merge`` is False); unused vertices do not count."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if merge:
        v, f = merge_by_position(v, f)
    f = np.asarray(f, np.int64)
    if len(f) == 0:
        return 0
    n = int(f.max()) + 1
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    _, lab = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    return int(len(np.unique(lab[f[:, 0]])))


def self_intersections(v, f):
    """Edges that pierce a non-adjacent triangle: ``(edges (k, 2, 3),
    triangles (k, 3, 3))``, the positions of each piercing edge's ends and of
    the triangle it pierces (a lower bound: one hit per edge)."""
    import mitsuba as mi

    from .flexicubes import require_ad_variant
    from .render import mesh_shape

    require_ad_variant("self_intersections")  # ray casting needs a JIT variant: the caller's choice
    v, f = merge_by_position(v, f)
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
                 tau_edge: float = 0.005, edge_radius: float = 0.004, edge_cos: float = 0.2,
                 normalize: str | None = "diagonal", seed: int = 0, far: float = 0.01) -> dict:
    """All metrics of the module docstring for reconstruction (v (V, 3), f
    (F, 3)) against the reference (v_ref, f_ref). Distances are in the frame
    chosen by ``normalize`` (``"diagonal"``: the reference's bounding-box
    diagonal is 1; ``None``: the meshes' units); ``scale`` in the result is
    the factor applied to both meshes."""
    from scipy.spatial import cKDTree

    pa, na, pb, nb, scale = normalized_samples(v, f, v_ref, f_ref, n_points, normalize, seed)
    v = np.asarray(v, np.float64)
    da, ja = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    out = dict(normalize=normalize, scale=float(scale),
               cd=float(np.mean(da ** 2) + np.mean(db ** 2)), cd_l1=float(np.mean(da) + np.mean(db)),
               f1=_f1(da, db, tau), far_pct=float(100 * np.mean(da > far)))
    out.update(_edge_scores(pa, na, pb, nb, tau_edge, edge_radius, edge_cos))
    cos = np.abs(np.einsum("ij,ij->i", na, nb[ja]))
    out["in_gt_5deg_pct"] = float(100 * np.mean(cos < np.cos(np.radians(5.0))))
    out["sa_lt_10deg_pct"] = float(100 * np.mean(triangle_min_angles(v, f) < 10.0))
    merged = merge_by_position(v, f)
    out.update(manifold_defects(*merged, merge=False))
    out.update(faces=int(len(f)), components=count_components(*merged, merge=False),
               components_reference=count_components(v_ref, f_ref),
               self_intersecting_edges=self_intersecting_edges(v, f))
    return out


def _edge_scores(pa, na, pb, nb, tau_edge, edge_radius, edge_cos) -> dict:
    """ECD, ECD L1, EF1 and the edge-point counts of the samples ``(pa,
    na)`` of A and ``(pb, nb)`` of B (see the module docstring)."""
    from scipy.spatial import cKDTree

    eb = edge_points(pb, nb, edge_radius, edge_cos)
    try:
        ea = edge_points(pa, na, edge_radius, edge_cos)
    except ValueError:
        # A far smaller than B (a fit that kept only a speck): its samples
        # are packed too densely to find creases, and it has none to score
        ea = np.zeros(len(pa), bool)
    out = dict(edge_points_reconstruction=int(ea.sum()), edge_points_reference=int(eb.sum()))
    if eb.sum() and ea.sum():
        dea, _ = cKDTree(pb[eb]).query(pa[ea])
        deb, _ = cKDTree(pa[ea]).query(pb[eb])
        out.update(ecd=float(np.mean(dea ** 2) + np.mean(deb ** 2)), ecd_l1=float(np.mean(dea) + np.mean(deb)),
                   ef1=_f1(dea, deb, tau_edge))
    else:
        out.update(ecd=None, ecd_l1=None, ef1=0.0 if eb.sum() else None)
    return out


def edge_metrics(v, f, v_ref, f_ref, n_points: int = 100_000, tau_edge: float = 0.005,
                 edge_radius: float = 0.004, edge_cos: float = 0.2, normalize: str | None = "diagonal",
                 seed: int = 0) -> dict:
    """Only the edge metrics of :func:`mesh_metrics` (``ecd``, ``ecd_l1``,
    ``ef1``, ``edge_points_reconstruction``, ``edge_points_reference``),
    from the same samples: equal to its values for the same arguments and
    ``seed``. Cheap enough to repeat over seeds, which is how to tell a
    reconstruction's ECD/EF1 from sampling noise where a reference has only
    a few edge points (``docs/results/edge_seeds.md``)."""
    pa, na, pb, nb, _ = normalized_samples(v, f, v_ref, f_ref, n_points, normalize, seed)
    return _edge_scores(pa, na, pb, nb, tau_edge, edge_radius, edge_cos)


def normalized_samples(v, f, v_ref, f_ref, n_points: int = 100_000, normalize: str | None = "diagonal",
                       seed: int = 0):
    """``(pa, na, pb, nb, scale)``: the samples the metrics measure, points
    ``pa`` (n_points, 3) with unit normals ``na`` on A (seed ``seed``) and
    ``pb``, ``nb`` on B (seed ``seed + 1``), in the frame chosen by
    ``normalize`` (scaled by ``scale``)."""
    if normalize not in ("diagonal", None):
        raise ValueError(f"normalize: expected 'diagonal' or None, got {normalize!r}")
    v = np.asarray(v, np.float64)
    v_ref = np.asarray(v_ref, np.float64)
    center, scale = normalization(v_ref) if normalize else (np.zeros(3), 1.0)
    pa, na = sample_surface((v - center) * scale, f, n_points, seed)
    pb, nb = sample_surface((v_ref - center) * scale, f_ref, n_points, seed + 1)
    return pa, na, pb, nb, scale
