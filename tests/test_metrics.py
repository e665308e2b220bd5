"""The mesh metrics on meshes whose answers are known."""

import numpy as np
import pytest
import trimesh

from mi_flexicubes.metrics import (edge_points, manifold_defects, mesh_metrics, self_intersecting_edges,
                                   triangle_min_angles)


def test_identical_and_shifted_spheres():
    s = trimesh.creation.icosphere(5, radius=0.8)
    same = mesh_metrics(s.vertices, s.faces, s.vertices, s.faces, n_points=30000)
    # two independent samplings of one surface: only the sampling spacing
    # (about 0.016 here, above the F1 threshold of 0.003) remains
    assert same["cd"] < 3e-4 and same["f1"] > 0.05
    delta = 0.05
    moved = mesh_metrics(s.vertices + [delta, 0, 0], s.faces, s.vertices, s.faces, n_points=30000)
    # a shifted sphere's points lie |delta cos(theta)| off: mean square delta^2 / 3 each way
    assert moved["cd"] > 2 * same["cd"]
    assert 0.5 * (2 * delta ** 2 / 3) < moved["cd"] < 1.5 * (2 * delta ** 2 / 3) + same["cd"]
    assert moved["f1"] < 0.5 * same["f1"]
    assert moved["in_gt_5deg_pct"] < same["in_gt_5deg_pct"] + 50


def test_edge_points_on_a_cube_not_on_a_sphere():
    box = trimesh.creation.box(extents=(1.5, 1.5, 1.5))
    pts, fid = trimesh.sample.sample_surface(box, 20000, seed=0)
    e = edge_points(pts, box.face_normals[fid])
    near_edge = np.sum(np.abs(np.abs(pts) - 0.75) < 0.02, axis=1) >= 2
    assert e.sum() > 100 and np.mean(near_edge[e]) > 0.95
    s = trimesh.creation.icosphere(5)
    pts, fid = trimesh.sample.sample_surface(s, 20000, seed=0)
    assert edge_points(pts, s.face_normals[fid]).sum() == 0


def test_min_angles_and_manifold_defects():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0.01, 0]], float)
    ang = triangle_min_angles(v, np.array([[0, 1, 2], [0, 1, 3]]))
    assert ang[0] == pytest.approx(45.0) and ang[1] < 2.0
    # two tetrahedra sharing one vertex: one non-manifold vertex
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [0, 4, 5], [0, 6, 4], [0, 5, 6], [4, 6, 5]])
    assert manifold_defects(v, f) == dict(non_manifold_edges=0, non_manifold_vertices=1, boundary_edges=0)
    # three triangles on one edge, and an open one
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    d = manifold_defects(v, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    assert d["non_manifold_edges"] == 1 and d["boundary_edges"] == 6


def test_self_intersections():
    a = trimesh.creation.icosphere(3)
    assert self_intersecting_edges(a.vertices, a.faces) == 0
    b = a.copy()
    b.vertices += [0.5, 0, 0]
    both = trimesh.util.concatenate([a, b])
    assert self_intersecting_edges(both.vertices, both.faces) > 50
    apart = b.copy()
    apart.vertices += [2.0, 0, 0]
    far = trimesh.util.concatenate([a, apart])
    assert self_intersecting_edges(far.vertices, far.faces) == 0
