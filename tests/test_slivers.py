"""Thin triangles: the "angle" quad split and the collapse of needle edges.

The split keeps the vertices and quads and only takes, per quad, the diagonal
whose worst triangle is better; the collapse merges the two ends of a needle's
short edge where the mesh stays a closed, consistently oriented 2-manifold
(each rule of :mod:`mi_flexicubes.slivers` shown to matter below)."""

import numpy as np
import pytest
import trimesh

import mi_flexicubes as mf
from mi_flexicubes import sdf as sdfs
from mi_flexicubes.metrics import count_components
from mi_flexicubes.slivers import collapse_slivers, min_angles

from helpers import is_closed_manifold


def _extract(name, split, res=64, octree=False):
    fc = mf.FlexiCubes(res)
    s = sdfs.get(name)[0](fc.grid_vertices)
    rng = np.random.default_rng(1)
    import mitsuba as mi

    gamma = mi.Float(rng.normal(0, 1, fc.n_cubes).astype(np.float32))
    return fc.extract(s, gamma=gamma, split=split).numpy()


@pytest.mark.parametrize("name", ["ring", "wireframe", "blade"])
def test_the_angle_split_keeps_the_vertices_and_takes_the_better_diagonal(name):
    vg, fg = _extract(name, "gamma")
    va, fa = _extract(name, "angle")
    np.testing.assert_array_equal(vg, va)
    assert len(fg) == len(fa)
    # the same quads: faces 2q and 2q + 1 are quad q's two triangles
    qg, qa = fg.reshape(-1, 6), fa.reshape(-1, 6)
    assert all(set(a) == set(b) for a, b in zip(qg[:200], qa[:200]))
    worst_g = min_angles(vg, fg).reshape(-1, 2).min(1)
    worst_a = min_angles(va, fa).reshape(-1, 2).min(1)
    assert np.all(worst_a >= worst_g - 1e-4)  # never a worse quad
    assert np.mean(worst_a < 10) < np.mean(worst_g < 10)  # and fewer slivers
    assert is_closed_manifold(fa)
    assert trimesh.Trimesh(va, fa, process=False).is_winding_consistent


def test_the_split_is_checked_and_reaches_the_octree():
    import mitsuba as mi

    fc = mf.FlexiCubes(16)
    s = sdfs.get("sphere")[0](fc.grid_vertices)
    with pytest.raises(ValueError, match="^split: expected one of 'gamma', 'angle', got 'best'$"):
        fc.extract(s, split="best")
    tree, _ = mf.Octree.uniform(24).refine_where(lambda lo, size: lo[:, 2] < 0)
    sv = sdfs.get("ring")[0](mi.Point3f(*[mi.Float(x) for x in tree.vertices.T.astype(np.float32)]))
    rng = np.random.default_rng(0)
    gamma = mi.Float(rng.normal(0, 1, tree.n_leaves).astype(np.float32))
    vg, fg = tree.extract(sv, gamma=gamma).numpy()
    va, fa = tree.extract(sv, gamma=gamma, split="angle").numpy()
    np.testing.assert_array_equal(vg, va)
    assert len(fa) == len(fg)
    assert np.mean(min_angles(va, fa) < 10) <= np.mean(min_angles(vg, fg) < 10)
    assert not np.array_equal(fa, fg)
    with pytest.raises(ValueError, match="^split:"):
        tree.extract(sv, split="Angle")


def _needled_sphere(n_moves=40, seed=0):
    """A sphere's FlexiCubes mesh with some vertices moved most of the way
    to a neighbour: needles, and the mesh still closed."""
    fc = mf.FlexiCubes(24)
    v, f = fc.extract(sdfs.get("sphere")[0](fc.grid_vertices)).numpy()
    v = v.astype(np.float64)
    rng = np.random.default_rng(seed)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    moved = set()
    for a, b in edges[rng.permutation(len(edges))]:
        if a in moved or b in moved:
            continue
        v[a] = v[b] + 0.05 * (v[a] - v[b])
        moved.update((a, b))
        if len(moved) >= 2 * n_moves:
            break
    return v, f, 2.0 / 24


def test_collapse_removes_needles_and_keeps_a_closed_oriented_manifold():
    v, f, cell = _needled_sphere()
    before = np.mean(min_angles(v, f) < 10)
    assert before > 0.01
    v2, f2, n = collapse_slivers(v, f, cell)
    assert n >= 30
    assert np.mean(min_angles(v2, f2) < 10) < before / 4
    m0, m1 = trimesh.Trimesh(v, f, process=False), trimesh.Trimesh(v2, f2, process=False)
    assert is_closed_manifold(f2) and m1.is_winding_consistent
    assert count_components(v2, f2) == 1
    assert abs(m1.volume - m0.volume) < 1e-3 * m0.volume
    assert len(v2) == len(v) - n and len(f2) == len(f) - 2 * n
    # nothing to do on a mesh without needles, and no edge longer than max_length moves
    v3, f3, n3 = collapse_slivers(v2, f2, cell, max_length=0.0)
    assert n3 == 0 and len(f3) == len(f2)


def test_the_link_condition_keeps_a_tetrahedron_and_a_valence_three_vertex():
    # a tetrahedron with one very short edge: every collapse would leave two
    # coinciding triangles
    v = np.array([[0, 0, 0], [1e-3, 0, 0], [0.5, 1, 0], [0.3, 0.3, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    v2, f2, n = collapse_slivers(v, f, cell=1.0)
    assert n == 0 and len(f2) == 4
    # a short edge between two vertices sharing a third neighbour besides the
    # two opposite ones (the apex of a 3-valent cone over it): not collapsed
    fc = mf.FlexiCubes(8)
    vs, fs = fc.extract(sdfs.get("sphere")[0](fc.grid_vertices)).numpy()
    vs = vs.astype(np.float64)
    a, b, c = fs[0]
    x = len(vs)
    # split face (a, b, c) by a vertex x at its centre: x has valence 3 and
    # a, b now share neighbours c and x on that side
    vs = np.vstack([vs, vs[[a, b, c]].mean(0)])
    fs = np.vstack([fs[1:], [[a, b, x], [b, c, x], [c, a, x]]])
    vs[a] = vs[b] + 1e-3 * (vs[a] - vs[b])
    assert is_closed_manifold(fs) and np.mean(min_angles(vs, fs) < 10) > 0
    v3, f3, n = collapse_slivers(vs, fs, cell=2.0 / 8)
    assert n == 0 and len(f3) == len(fs)
    assert is_closed_manifold(f3)
    assert trimesh.Trimesh(v3, f3, process=False).is_winding_consistent


def test_collapse_rejects_a_bad_cell():
    v, f, _ = _needled_sphere(1)
    with pytest.raises(ValueError, match="^cell: expected a positive cell size, got 0$"):
        collapse_slivers(v, f, 0)
