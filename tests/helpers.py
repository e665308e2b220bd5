"""Shared helpers for the tests: order-invariant mesh comparison and mesh checks."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mi_flexicubes.tetmesh import canonical_faces, signed_volume, tet_mesh_stats  # noqa: F401


def match_vertices(va, vb, tol):
    """Index into vb of each vertex of va (matched by position), -1 if none within tol."""
    d, j = cKDTree(vb).query(va, distance_upper_bound=tol)
    j = np.where(np.isfinite(d), j, -1)
    return j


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


def mask_folder(rec, folder):
    """A cameras.json folder of the reference masks a Reconstruction ``rec``
    rendered (its references/view_NNN.exr moved into ``folder``, a Path)."""
    import json
    import os

    folder.mkdir()
    views = []
    for i, T in enumerate(rec.poses):
        os.replace(os.path.join(rec.out, "references", f"view_{i:03d}.exr"), folder / f"v{i}.exr")
        views.append({"mask": f"v{i}.exr", "to_world": np.asarray(T).tolist()})
    (folder / "cameras.json").write_text(json.dumps({"fov": rec.fov, "views": views}))
    return folder
