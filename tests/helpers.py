"""Shared helpers for the tests: order-invariant mesh comparison and mesh checks."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def match_vertices(va, vb, tol):
    """Index into vb of each vertex of va (matched by position), -1 if none within tol."""
    d, j = cKDTree(vb).query(va, distance_upper_bound=tol)
    j = np.where(np.isfinite(d), j, -1)
    return j


def canonical_faces(f):
    """Rotate each triangle so its smallest index comes first (keeps winding)."""
    f = np.asarray(f)
    r = np.argmin(f, axis=1)
    idx = (r[:, None] + np.arange(3)[None, :]) % 3
    return np.take_along_axis(f, idx, axis=1)


def compare_meshes(va, fa, vb, fb, tol=1e-5):
    """Compare two meshes order-invariantly.

    Returns a dict: unmatched vertices each way, and the faces (as position
    triples with winding) found in only one of them.
    """
    ja = match_vertices(va, vb, tol)
    jb = match_vertices(vb, va, tol)
    fa_b = ja[np.asarray(fa)]
    ok = np.all(fa_b >= 0, axis=1)
    sa = {tuple(t) for t in canonical_faces(fa_b[ok])}
    sb = {tuple(t) for t in canonical_faces(np.asarray(fb))}
    return dict(
        unmatched_a=int(np.sum(ja < 0)), unmatched_b=int(np.sum(jb < 0)),
        faces_only_a=len(sa - sb) + int(np.sum(~ok)), faces_only_b=len(sb - sa),
        n_faces_a=len(fa), n_faces_b=len(fb),
    )


def edge_face_counts(f):
    """Undirected edges and how many faces use each; directed-edge duplicates."""
    f = np.asarray(f, dtype=np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    _, counts = np.unique(und, axis=0, return_counts=True)
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    return counts, dcounts


def is_closed_manifold(f):
    """Every edge in exactly two faces, used once in each direction."""
    counts, dcounts = edge_face_counts(f)
    return bool(len(f) > 0 and np.all(counts == 2) and np.all(dcounts == 1))


def signed_volume(v, f):
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def tet_mesh_stats(v, T, surf_v, surf_f, cell):
    """What the tet tests and benchmarks check of a tet mesh ``(v, T)`` against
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


def assert_gradient_matches_central_differences(loss, arrays, name, grad, eps=1e-3, count=5):
    """The ``count`` largest entries of ``grad`` (the gradient of ``loss`` with
    respect to ``arrays[name]``) equal central differences of
    ``loss(arrays) -> float`` within 2 % + 2e-3."""
    idx = np.argsort(-np.abs(grad))[:count]
    assert np.abs(grad[idx[0]]) > 1e-3
    for i in idx:
        lo = {k: v.copy() for k, v in arrays.items()}
        hi = {k: v.copy() for k, v in arrays.items()}
        lo[name][i] -= eps
        hi[name][i] += eps
        fd = (loss(hi) - loss(lo)) / (2 * eps)
        assert abs(grad[i] - fd) <= 0.02 * abs(fd) + 2e-3, (name, i, grad[i], fd)


def brute_force_sq_distances(V, F, P):
    """(P, T) squared distances of every point of ``P`` (P, 3) to every
    triangle ``F`` (T, 3) of ``V`` (V, 3): the reference for the closest-point
    search (one closest-point evaluation per pair, no pruning)."""
    import drjit as dr
    import mitsuba as mi

    from mi_flexicubes.closest_point import closest_barycentrics

    V, F, P = np.asarray(V), np.asarray(F), np.asarray(P)
    n_p, n_t = len(P), len(F)
    pi, ti = np.repeat(np.arange(n_p), n_t), np.tile(np.arange(n_t), n_p)
    q = mi.Point3f(*P[pi].T.astype(np.float32))
    a, b, c = [mi.Point3f(*V[F[ti, k]].T.astype(np.float32)) for k in range(3)]
    v, w = closest_barycentrics(q, a, b, c)
    return dr.squared_norm(q - (a + (b - a) * v + (c - a) * w)).numpy().reshape(n_p, n_t)
