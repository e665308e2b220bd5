"""Closest points on a mesh (the SDF loss's distance) against brute force,
its gradient against finite differences, and the parity inside test."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
import trimesh

from mi_flexicubes.closest_point import closest_barycentrics, closest_triangles, point_mesh_distance
from mi_flexicubes.mesh_sdf import _scene, inside_scene

from helpers import brute_force_sq_distances


def _dr(V, F, P):
    return (mi.Point3f(*np.asarray(V, np.float32).T), mi.Vector3u(*np.asarray(F, np.uint32).T),
            mi.Point3f(*np.asarray(P, np.float32).T))


def test_triangle_regions():
    """Points in each Voronoi region of one triangle: the closest point is
    the vertex, the edge point or the projection onto the face."""
    a, b, c = np.array([0, 0, 0.0]), np.array([1, 0, 0.0]), np.array([0, 1, 0.0])
    cases = {  # point -> closest point
        (-1, -1, 0.5): a, (2, -0.5, 0): b, (-0.2, 3, -1): c,
        (0.5, -1, 0.3): (0.5, 0, 0), (-1, 0.25, 0): (0, 0.25, 0), (1, 1, 2): (0.5, 0.5, 0),
        (0.2, 0.3, -0.7): (0.2, 0.3, 0),
    }
    p = np.array(list(cases), float)
    want = np.array([np.asarray(x, float) for x in cases.values()])
    n = len(p)
    tri = [mi.Point3f(*np.tile(x, (n, 1)).T.astype(np.float32)) for x in (a, b, c)]
    v, w = closest_barycentrics(mi.Point3f(*p.T.astype(np.float32)), *tri)
    got = a + np.outer(v.numpy(), b - a) + np.outer(w.numpy(), c - a)
    assert np.allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("name", ["sphere", "torus", "soup"])
def test_matches_brute_force(name):
    rng = np.random.default_rng(3)
    if name == "sphere":
        tm = trimesh.creation.icosphere(3, radius=0.9)
    elif name == "torus":
        tm = trimesh.creation.torus(0.7, 0.2)
    else:  # random, intersecting, partly degenerate triangles
        tm = trimesh.Trimesh(rng.uniform(-1, 1, (200, 3)), rng.integers(0, 200, (150, 3)), process=False)
    V, F = np.asarray(tm.vertices), np.asarray(tm.faces)
    P = rng.uniform(-1.5, 1.5, (400, 3))
    d2 = brute_force_sq_distances(V, F, P)
    for buckets in (1, 5, 16):
        tri, v, w = closest_triangles(*_dr(V, F, P), buckets=buckets)
        d = point_mesh_distance(*_dr(V, F, P), buckets=buckets).numpy()
        assert np.allclose(d, np.sqrt(d2.min(1)), atol=1e-5)
        t = tri.numpy()
        # the triangle found is a closest one (ties broken by index)
        assert np.allclose(d2[np.arange(len(P)), t], d2.min(1), atol=1e-7)
    # points in chunks (here of 7 points for 5^3 buckets): the same answer
    tri_c, v_c, w_c = closest_triangles(*_dr(V, F, P), buckets=5, max_pairs=7 * 125)
    tri, v, w = closest_triangles(*_dr(V, F, P), buckets=5)
    assert tri_c.numpy().tolist() == tri.numpy().tolist() and np.allclose(v_c.numpy(), v.numpy())


def test_gradient_matches_finite_differences():
    tm = trimesh.creation.icosphere(2, radius=0.8)
    V, F = np.asarray(tm.vertices, np.float64), np.asarray(tm.faces)
    rng = np.random.default_rng(0)
    P = rng.uniform(-1.2, 1.2, (60, 3))
    weights = rng.normal(size=len(P))

    def loss(Vn):
        return float(np.dot(weights, point_mesh_distance(*_dr(Vn, F, P)).numpy()))

    v, f, p = _dr(V, F, P)
    dr.enable_grad(v)
    d = point_mesh_distance(v, f, p)
    dr.backward(dr.sum(d * mi.Float(weights.astype(np.float32))))
    g = np.stack([dr.grad(v)[k].numpy() for k in range(3)], 1)
    h = 1e-3
    for i, k in [(0, 0), (5, 1), (17, 2), (30, 0), (41, 1)]:
        e = np.zeros_like(V)
        e[i, k] = h
        fd = (loss(V + e) - loss(V - e)) / (2 * h)
        assert abs(fd - g[i, k]) < 2e-2 * max(1.0, abs(fd)), (i, k, fd, g[i, k])
    assert np.abs(g).sum() > 0


def test_inside_scene_parity():
    tm = trimesh.creation.torus(0.7, 0.25)
    scene = _scene(tm.vertices, tm.faces)
    rng = np.random.default_rng(1)
    P = rng.uniform(-1, 1, (2000, 3))
    got = inside_scene(scene, mi.Point3f(*P.T.astype(np.float32))).numpy()
    r = np.hypot(P[:, 0], P[:, 1])
    exact = np.hypot(r - 0.7, P[:, 2]) < 0.25
    margin = np.abs(np.hypot(r - 0.7, P[:, 2]) - 0.25) > 0.01  # away from the faceted surface
    assert got[margin].tolist() == exact[margin].tolist()
    assert 0.05 < exact.mean() < 0.5


def test_bad_input():
    V, F, P = _dr(np.zeros((3, 3)), np.zeros((0, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="faces"):
        closest_triangles(V, F, P)
    V, F, P = _dr(np.eye(3), [[0, 1, 2]], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="buckets"):
        closest_triangles(V, F, P, buckets=0)
