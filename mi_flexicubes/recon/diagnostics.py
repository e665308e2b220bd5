"""Where a reconstruction's edge points lie against its reference's: the
analyses behind docs/results/edge_sites.md
(``scripts/bench_edge_sites.py --edge-sites``).

An edge point (:mod:`mi_flexicubes.metrics`) is a surface sample whose
normal turns by more than 78.5 degrees within 0.004 in the metrics' frame;
:func:`largest_turn` measures that turn around given points and
:func:`edge_sites` joins the edge points of a mesh and of its reference,
pooled over samplings, into sites.
"""

from __future__ import annotations

import numpy as np


def largest_turn(points, normals, at, radius=0.004, near=0.01):
    """The largest angle in degrees between the normals of two samples
    (``points`` (N, 3), unit ``normals`` (N, 3)) within ``radius`` of each
    other, one of them within ``near`` of a point of ``at`` (M, 3): how
    sharply the surface turns there, against the 78.5 degrees within 0.004
    that make an edge point (0 where no sample is near)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    idx = np.unique(np.concatenate([np.asarray(i, np.int64) for i in tree.query_ball_point(at, near)]
                                   + [np.zeros(0, np.int64)]))
    best = 1.0
    for i, nb in zip(idx, tree.query_ball_point(points[idx], radius)):
        best = min(best, float(np.min(normals[nb] @ normals[i])))
    return float(np.degrees(np.arccos(np.clip(best, -1.0, 1.0))))


def edge_sites(v, f, rv, rf, seeds, link=0.03, dense=400_000, tau=0.005):
    """Where the edge points of ``(v, f)`` and of the reference ``(rv, rf)``
    lie, pooled over the samplings of :func:`mi_flexicubes.metrics.edge_metrics`
    at ``seeds``: the pooled points of both, in the metrics' frame, joined
    into sites where they lie within ``link`` of each other. Returns one
    dict per site, largest first: ``center`` (3,), ``mesh_pct`` and
    ``reference_pct`` (shares of each one's pooled edge points), ``turn_mesh``
    and ``turn_reference`` (:func:`largest_turn` within 0.004 at the site's
    points, on ``dense`` samples of each surface) and ``matched_pct`` (share
    of the mesh's points there within ``tau`` of a pooled reference edge
    point; None where it has none there)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from ..metrics import edge_points, normalized_samples

    ea, eb = [], []
    for k in seeds:
        pa, na, pb, nb, _ = normalized_samples(v, f, rv, rf, seed=k)
        ea.append(pa[edge_points(pa, na)])
        eb.append(pb[edge_points(pb, nb)])
    ea, eb = np.concatenate(ea), np.concatenate(eb)
    pts = np.concatenate([ea, eb])
    if not len(pts):
        return []
    pairs = cKDTree(pts).query_pairs(link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    _, label = connected_components(graph, directed=False)
    pa, na, pb, nb, _ = normalized_samples(v, f, rv, rf, n_points=dense, seed=0)
    ref_tree = cKDTree(eb) if len(eb) else None
    sites = []
    for s in np.unique(label):
        mine, theirs = label[:len(ea)] == s, label[len(ea):] == s
        at = pts[label == s]
        matched = (None if not mine.any() or ref_tree is None
                   else 100.0 * float(np.mean(ref_tree.query(ea[mine])[0] < tau)))
        sites.append(dict(center=at.mean(axis=0), mesh_pct=100.0 * mine.sum() / max(len(ea), 1),
                          reference_pct=100.0 * theirs.sum() / max(len(eb), 1),
                          turn_mesh=largest_turn(pa, na, at), turn_reference=largest_turn(pb, nb, at),
                          matched_pct=matched, size=int(len(at))))
    return sorted(sites, key=lambda d: -d["size"])
