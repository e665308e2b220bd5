"""The mesh metrics on meshes whose answers are known."""

import numpy as np
import pytest
import trimesh

from mi_flexicubes.metrics import (edge_metrics, edge_points, manifold_defects, mesh_metrics, self_intersecting_edges,
                                   triangle_min_angles)


def test_identical_and_shifted_spheres():
    s = trimesh.creation.icosphere(5, radius=0.8)
    same = mesh_metrics(s.vertices, s.faces, s.vertices, s.faces, n_points=30000, normalize=None)
    # two independent samplings of one surface: only the sampling spacing
    # (about 0.016 here, above the F1 threshold of 0.003) remains
    assert same["cd"] < 3e-4 and same["f1"] > 0.05
    delta = 0.05
    moved = mesh_metrics(s.vertices + [delta, 0, 0], s.faces, s.vertices, s.faces, n_points=30000, normalize=None)
    # a shifted sphere's points lie |delta cos(theta)| off: mean square delta^2 / 3 each way
    assert moved["cd"] > 2 * same["cd"]
    assert 0.5 * (2 * delta ** 2 / 3) < moved["cd"] < 1.5 * (2 * delta ** 2 / 3) + same["cd"]
    assert moved["f1"] < 0.5 * same["f1"]
    assert moved["in_gt_5deg_pct"] < same["in_gt_5deg_pct"] + 50


def test_normalised_frame_is_the_references_unit_diagonal():
    s = trimesh.creation.icosphere(4, radius=0.8)
    r = s.copy()
    r.vertices = r.vertices * [1.0, 0.9, 1.1] + [0.02, 0.0, 0.0]
    base = mesh_metrics(r.vertices, r.faces, s.vertices, s.faces, n_points=20000)
    assert base["normalize"] == "diagonal"
    assert base["scale"] == pytest.approx(1 / (1.6 * np.sqrt(3)), rel=1e-3)
    # the same pair moved and scaled together: the same numbers
    a, b = 7.5, np.array([3.0, -2.0, 1.0])
    both = mesh_metrics(r.vertices * a + b, r.faces, s.vertices * a + b, s.faces, n_points=20000)
    for k in ("cd", "cd_l1", "f1", "in_gt_5deg_pct"):
        assert both[k] == pytest.approx(base[k], rel=1e-6, abs=1e-12), k
    raw = mesh_metrics(r.vertices, r.faces, s.vertices, s.faces, n_points=20000, normalize=None)
    assert raw["cd"] == pytest.approx(base["cd"] / base["scale"] ** 2, rel=1e-6)
    # only the reference's box sets the frame: a reconstruction twice too big is not excused
    big = mesh_metrics(r.vertices * 2, r.faces, s.vertices, s.faces, n_points=20000)
    assert big["cd"] > 50 * base["cd"]
    with pytest.raises(ValueError, match="normalize"):
        mesh_metrics(r.vertices, r.faces, s.vertices, s.faces, normalize="box")


def test_edge_points_on_a_cube_not_on_a_sphere():
    # a cube of unit diagonal, sampled as the metrics sample it (100k points)
    h = 0.5 / np.sqrt(3)
    box = trimesh.creation.box(extents=(2 * h,) * 3)
    pts, fid = trimesh.sample.sample_surface(box, 100000, seed=0)
    e = edge_points(pts, box.face_normals[fid])
    near_edge = np.sum(np.abs(np.abs(pts) - h) < 0.004, axis=1) >= 2
    assert e.sum() > 1000 and np.all(near_edge[e])
    # most points within half the radius of a crease are found
    assert np.mean(e[np.sum(np.abs(np.abs(pts) - h) < 0.002, axis=1) >= 2]) > 0.5
    s = trimesh.creation.icosphere(5, radius=0.5)
    pts, fid = trimesh.sample.sample_surface(s, 100000, seed=0)
    assert edge_points(pts, s.face_normals[fid]).sum() == 0
    # a radius holding far more than a few samples is refused, not a memory blow-up
    with pytest.raises(ValueError, match="radius"):
        edge_points(pts, s.face_normals[fid], radius=0.2)
    # a cube's reconstruction that rounds its edges loses its edge points: EF1 falls
    ball = trimesh.creation.icosphere(5, radius=np.sqrt(2) * h)
    m = mesh_metrics(ball.vertices, ball.faces, box.vertices, box.faces, n_points=100000)
    ident = mesh_metrics(box.vertices, box.faces, box.vertices, box.faces, n_points=100000)
    assert ident["ef1"] > 0.5 and m["ef1"] == 0.0 and m["ecd"] is None
    sphere = mesh_metrics(ball.vertices, ball.faces, ball.vertices, ball.faces, n_points=50000)
    assert sphere["ef1"] is None and sphere["edge_points_reference"] == 0


def test_edge_metrics_match_mesh_metrics_and_move_with_the_edges():
    h = 0.5 / np.sqrt(3)
    box = trimesh.creation.box(extents=(2 * h,) * 3)
    keys = ("ecd", "ecd_l1", "ef1", "edge_points_reconstruction", "edge_points_reference")
    moved = box.vertices + [0.03, 0, 0]
    for seed in (0, 3):
        full = mesh_metrics(moved, box.faces, box.vertices, box.faces, n_points=50000, seed=seed)
        assert edge_metrics(moved, box.faces, box.vertices, box.faces, n_points=50000, seed=seed) == {
            k: full[k] for k in keys}
    # at every seed, a cube's edges moved by 0.03 score far worse than the
    # cube itself (ECD over 5 times, EF1 under half)
    for seed in (0, 1):
        same = edge_metrics(box.vertices, box.faces, box.vertices, box.faces, seed=seed)
        off = edge_metrics(moved, box.faces, box.vertices, box.faces, seed=seed)
        assert off["ecd"] > 5 * same["ecd"] and off["ef1"] < same["ef1"] / 2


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


def test_far_share_is_the_area_away_from_the_reference():
    """A sphere with a second, smaller sphere inside it (a filled pocket):
    far_pct is the inner sphere's share of the area; the sphere alone about 0."""
    s = trimesh.creation.icosphere(4, radius=0.8)
    inner = trimesh.creation.icosphere(4, radius=0.4)
    both = trimesh.util.concatenate([s, inner])
    # alone only the sampling floor (a sample spacing of 0.006 here) remains
    assert mesh_metrics(s.vertices, s.faces, s.vertices, s.faces, n_points=30000)["far_pct"] < 0.1
    m = mesh_metrics(both.vertices, both.faces, s.vertices, s.faces, n_points=30000)
    # areas 0.8^2 : 0.4^2, so the inner sphere is a fifth of the total
    assert m["far_pct"] == pytest.approx(20.0, abs=1.5)
    # a margin wider than the gap (0.4 at radius 0.8, 0.144 in the unit-diagonal frame) counts nothing
    assert mesh_metrics(both.vertices, both.faces, s.vertices, s.faces, n_points=30000, far=0.2)["far_pct"] == 0.0


def test_a_speck_of_a_reconstruction_is_scored_not_refused():
    """A fit that kept only a speck (a bubble far smaller than the
    reference): its samples are too dense for the crease search, which has
    nothing to find; the metrics say how bad it is instead of raising."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    ref = trimesh.creation.box(extents=(1, 1, 1))
    speck = trimesh.creation.icosphere(1, radius=1e-3)
    m = mesh_metrics(speck.vertices, speck.faces, ref.vertices, ref.faces, n_points=20000)
    assert m["edge_points_reconstruction"] == 0 and m["ecd"] is None and m["ef1"] == 0.0
    assert m["f1"] < 0.01 and m["cd"] > 0.01
    with pytest.raises(ValueError, match="^edge_points: radius"):  # the reference itself still is checked
        mesh_metrics(ref.vertices, ref.faces, speck.vertices, speck.faces, n_points=20000, normalize=None)
