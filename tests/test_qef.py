"""QEF placement on the rotated cube of the kaolin fixture."""

import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

import mitsuba as mi
import mi_flexicubes as mf
from helpers import compare_meshes, is_closed_manifold
from mi_flexicubes.sdf import Box

DATA = os.path.join(os.path.dirname(__file__), "data", "kaolin")


def _fixture(res):
    d = np.load(os.path.join(DATA, f"kaolin_qef_cube_res{res}.npz"))
    return d, Box(float(d["half"]), d["rotation"])


def folded(box, v, f):
    """Triangles whose normal points against the SDF gradient at their centroid."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(1).astype(np.float32)
    g = box.grad(mi.Point3f(c[:, 0], c[:, 1], c[:, 2])).numpy().T
    return int(np.sum(np.einsum("ij,ij->i", n, g) < 0))


def _extract(res, box, qef):
    fc = mf.FlexiCubes(res, bbox=((-0.5,) * 3, (0.5,) * 3))
    s = box(fc.grid_vertices)
    return fc.extract(s, grad_func=box.grad if qef else None).numpy()


@pytest.mark.parametrize("res", [16, 32])
def test_qef_agrees_with_kaolin_fixture(res):
    d, box = _fixture(res)
    fc = mf.FlexiCubes(res, bbox=((-0.5,) * 3, (0.5,) * 3))
    sdf = mf.from_kaolin_layout(res, sdf=d["sdf"])["sdf"]
    np.testing.assert_allclose(box(fc.grid_vertices).numpy(), sdf, atol=1e-6)
    # centroid mode: identical
    v, f = fc.extract(sdf).numpy()
    r = compare_meshes(v, f, d["centroid_vertices"], d["centroid_faces"])
    assert r["unmatched_a"] == r["faces_only_a"] == r["faces_only_b"] == 0
    # QEF: the same dual vertices to a small fraction of a cell (the solves
    # differ in precision where the system is near singular)
    v, f = fc.extract(sdf, grad_func=box.grad).numpy()
    assert len(v) == len(d["qef_vertices"]) and len(f) == len(d["qef_faces"])
    dist, _ = cKDTree(d["qef_vertices"]).query(v)
    cell = 1.0 / res
    assert dist.max() < 0.05 * cell
    assert np.mean(dist < 1e-5) > 0.75  # measured: 80% (16^3), 90% (32^3)
    assert is_closed_manifold(f)


@pytest.mark.parametrize("res", [16, 32])
def test_qef_reproduces_edges_and_corners(res):
    d, box = _fixture(res)
    cell = 1.0 / res
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * box.half
    corners = corners @ box.rotation.T
    near, corner_err = {}, {}
    for qef in (False, True):
        v, f = _extract(res, box, qef)
        near[qef] = int(np.sum(box.edge_distance(v) < 0.1 * cell))
        corner_err[qef] = float(cKDTree(v).query(corners)[0].max())
    # QEF puts dozens of vertices on the true edges, centroid mode almost none
    assert near[True] > 50 * max(near[False], 1)
    # corners: as close as kaolin's QEF gets (limited by where the grid samples
    # the corner's faces), and far closer than centroid mode
    kaolin_err = float(cKDTree(d["qef_vertices"]).query(corners)[0].max())
    assert corner_err[True] <= kaolin_err + 1e-5
    assert corner_err[True] < 0.5 * corner_err[False]


def test_no_folds_at_sharp_edges():
    d, box = _fixture(32)
    kaolin_folds = folded(box, d["qef_vertices"], d["qef_faces"])
    assert kaolin_folds > 10  # measured: 18
    for res, allowed in ((16, 0), (32, 2), (64, 0)):
        v, f = _extract(res, box, True)
        assert folded(box, v, f) <= allowed
        assert is_closed_manifold(f)
