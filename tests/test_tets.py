"""Tetrahedral output: bounded by the surface, filling it, oriented, exportable."""

import glob
import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from helpers import tet_mesh_stats
from mi_flexicubes.tetmesh import read_msh
from mi_flexicubes.untangle import _np_volumes, edge_removal_pass, edge_split_pass
from test_manifold import _field

KAOLIN = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "data", "kaolin", "kaolin_seed*_smooth.npz")))


def tet_stats(tm, cell):
    """:func:`helpers.tet_mesh_stats` of a ``FlexiCubesTetMesh`` against its own surface."""
    return tet_mesh_stats(*tm.numpy(), *tm.surface.numpy(), cell)


@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize("seed", range(6))
def test_smooth_fields_give_a_conforming_filling(seed, training):
    r, s = _field(12, seed, "spheres")
    fc = mf.FlexiCubes(r)
    st = tet_stats(fc.extract(s, tetmesh=True, training=training, untangle=False), float(fc.grid.cell.max()))
    assert st["n"] > 0
    assert st["extra_boundary"] == 0 and st["missing_surface"] == 0  # boundary == surface
    assert st["overfull_faces"] == 0
    assert st["volume"] == pytest.approx(st["surface_volume"], rel=1e-5)
    assert st["max_edge_cells"] < 3.0
    # every quad is split along a diagonal (training: its midpoint is put on
    # one) that keeps its pyramid positive; only a quad where neither
    # diagonal does could fold (measured: 2 tets of 26,672 on such blobs)
    neg = st["vol"][st["vol"] <= 0]
    assert len(neg) <= 0.001 * st["n"]
    # by default those are repaired (untangle)
    assert np.all(tet_stats(fc.extract(s, tetmesh=True, training=training), 1.0)["vol"] > 0)


def test_sphere_tets_positive_in_training_mode():
    fc = mf.FlexiCubes(16)
    st = tet_stats(fc.extract(dr.norm(fc.grid_vertices) - 0.6, tetmesh=True, training=True), 2 / 16)
    assert np.all(st["vol"] > 0)
    assert st["extra_boundary"] == 0 and st["missing_surface"] == 0


@pytest.mark.parametrize("kind", ["uniform", "binary"])
def test_random_fields_conforming_through_c16_c18_c19(kind):
    """Uniform and binary random fields reach every configuration, the C18
    ones (two patches around one inside component: filler tets) and inverted
    C16/C19 pairs (the bridge across their face): still bounded by exactly the
    surface and filling it."""
    from mi_flexicubes import tables

    c18 = inverted_pairs = 0
    for seed in range(5):
        r, s = _field(10, seed, kind)
        fc = mf.FlexiCubes(r)
        for untangle in (False, True):
            st = tet_stats(fc.extract(s, tetmesh=True, untangle=untangle), float(fc.grid.cell.max()))
            assert st["extra_boundary"] == 0 and st["missing_surface"] == 0
            assert st["overfull_faces"] == 0
            assert st["volume"] == pytest.approx(st["surface_volume"], rel=1e-5)
            assert st["max_edge_cells"] < 3.0
            # positive up to float32 rounding (binary fields give exactly flat pyramids)
            assert np.all(st["vol"] > -1e-6 * float(np.prod(fc.grid.cell)))
        inside = s < 0
        cases = np.zeros((10, 10, 10), int)
        for c, (ox, oy, oz) in enumerate(tables.CORNER_OFFSETS):
            cases |= inside[oz:oz + 10, oy:oy + 10, ox:ox + 10].astype(int) << c
        c18 += int(tables.INSIDE_EDGE_AMBIGUOUS[cases, 0].any(-1).sum())
        flagged = tables.AMBIGUOUS_FLAG[cases] & (tables.BRIDGE_CORNERS[cases, 0] >= 0)
        for iz, iy, ix in zip(*np.nonzero(flagged)):
            d = tables.AMBIGUOUS_DIRECTION[cases[iz, iy, ix]]
            j = (iz + d[2], iy + d[1], ix + d[0])
            inverted_pairs += int(all(0 <= j[k] < 10 for k in range(3)) and tables.AMBIGUOUS_FLAG[cases[j]])
    assert c18 > 0 and inverted_pairs > 0  # the hard cases were exercised


@pytest.mark.parametrize("path", KAOLIN, ids=os.path.basename)
def test_kaolin_fixtures(path):
    """Ours is conforming on the fixtures where kaolin's tet output is not."""
    d = np.load(path)
    R = int(d["res"])
    fc = mf.FlexiCubes(R, bbox=((-0.5,) * 3, (0.5,) * 3))
    a = mf.from_kaolin_layout(R, sdf=d["sdf"])
    tm = fc.extract(a["sdf"], tetmesh=True)
    if tm.num_tets == 0:
        assert len(d["tet_infer_faces"]) == 0 or d["plain_faces"].shape[0] == 0
        return
    st = tet_stats(tm, 1.0 / R)
    assert st["extra_boundary"] == 0 and st["missing_surface"] == 0
    assert st["volume"] == pytest.approx(st["surface_volume"], rel=1e-5)


def test_export_round_trip(tmp_path):
    fc = mf.FlexiCubes(8)
    tm = fc.extract(dr.norm(fc.grid_vertices) - 0.6, tetmesh=True)
    path = tmp_path / "m.msh"
    tm.write_msh(path)
    v, t = read_msh(path)
    v0, t0 = tm.numpy()
    np.testing.assert_allclose(v, v0, atol=1e-6)
    np.testing.assert_array_equal(t, t0)
    (tmp_path / "bad.msh").write_text("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n")
    with pytest.raises(ValueError, match="path"):
        read_msh(tmp_path / "bad.msh")


def test_tet_volume_gradient():
    fc = mf.FlexiCubes(6)
    rng = np.random.default_rng(0)
    s0 = (np.linalg.norm(fc.grid_vertices.numpy().T, axis=1) - 0.6 + rng.normal(0, 0.03, fc.n_vertices))
    s0 = np.where(np.abs(s0) < 0.02, 0.02, s0)

    def total(s, grad=False):
        x = mi.Float(s.astype(np.float32))
        if grad:
            dr.enable_grad(x)
        tm = fc.extract(x, tetmesh=True, training=True)
        v = tm.vertices
        p = [dr.gather(mi.Point3f, v, tm.tets[i]) for i in range(4)]
        vol = dr.sum(dr.dot(p[1] - p[0], dr.cross(p[2] - p[0], p[3] - p[0]))) / 6
        return vol, x

    vol, x = total(s0, grad=True)
    dr.backward(vol)
    g = dr.grad(x).numpy()
    for i in np.argsort(-np.abs(g))[:3]:
        hi, lo = s0.copy(), s0.copy()
        hi[i] += 1e-3
        lo[i] -= 1e-3
        fd = (total(hi)[0][0] - total(lo)[0][0]) / 2e-3
        assert abs(fd - g[i]) < 0.02 * abs(fd) + 1e-4


def test_tet_arguments():
    fc = mf.FlexiCubes(4)
    s = (dr.norm(fc.grid_vertices) - 0.5).numpy()
    with pytest.raises(ValueError, match="tetmesh"):
        fc.extract(s, tetmesh=True, grad_func=lambda p: mi.Vector3f(p))
    empty = fc.extract(np.ones(fc.n_vertices, np.float32), tetmesh=True)
    assert empty.num_tets == 0 and empty.numpy()[1].shape == (0, 4)


def test_untangle_makes_deformed_tets_positive():
    """Deformation can move inside grid vertices past the surface; untangle()
    (smoothing, vertex placement, flips, edge splits) makes every tet positive on these fields
    and keeps the mesh conforming: bounded by exactly the same surface, no
    face in three tets, the same total volume, surface vertices unmoved."""
    inverted_before = steiner = 0
    for seed, sd in [(0, 0.4), (1, 0.4), (2, 0.4), (0, 0.8), (1, 0.8), (2, 0.8)]:
        r, s = _field(12, seed, "spheres")
        fc = mf.FlexiCubes(r)
        rng = np.random.default_rng(seed)
        d = mi.Float(rng.normal(0, sd, 3 * fc.n_vertices).astype(np.float32))
        dr.enable_grad(d)
        tm = fc.extract(s, tetmesh=True, deform=d, untangle=False)
        tu = tm.untangle()
        if sd == 0.8:  # extract's default repairs the same way
            assert np.all(tet_stats(fc.extract(s, tetmesh=True, deform=d), 1.0)["vol"] > 0)
        v0, _ = tm.numpy()
        v1, _ = tu.numpy()
        ns = tm.num_surface_vertices
        assert tu.num_surface_vertices == ns and np.array_equal(v0[:ns], v1[:ns])
        st0, st = tet_stats(tm, float(fc.grid.cell.max())), tet_stats(tu, float(fc.grid.cell.max()))
        assert st["extra_boundary"] == 0 and st["missing_surface"] == 0 and st["overfull_faces"] == 0
        assert st["volume"] == pytest.approx(st0["volume"], rel=1e-5)
        assert st["max_edge_cells"] < 3.0
        assert np.all(st["vol"] > 0), (seed, sd, int(np.sum(st["vol"] <= 0)))
        inverted_before += int(np.sum(st0["vol"] <= 0))
        assert tm.num_inverted == int(np.sum(tm.signed_volumes().numpy() <= 0)) > 0 and tu.num_inverted == 0
        steiner += tu.num_vertices - tm.num_vertices
        # gradients still reach the deformation through the moved vertices
        dr.backward(dr.sum(dr.squared_norm(tu.vertices)))
        assert np.abs(dr.grad(d).numpy()).max() > 0
    assert inverted_before > 100
    with pytest.raises(ValueError, match="iterations"):
        tm.untangle(iterations=-1)
    with pytest.raises(ValueError, match="max_move"):
        tm.untangle(max_move=-1.0)
    with pytest.raises(ValueError, match="rounds"):
        tm.untangle(rounds=0)


def _octahedron(axis_top):
    """Poles at z = +-1 (the top one at ``axis_top``), a ring of 4 at z = 0;
    the 4 tets around the pole axis, oriented (e0, e1, r_i, r_i+1)."""
    V = np.array([[0, 0, -1], axis_top, [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], np.float64)
    T = np.array([[0, 1, 2 + i, 2 + (i + 1) % 4] for i in range(4)], np.int64)
    return V, T


def test_edge_removal_4_4_flip():
    """A pole pushed past the ring's side inverts a tet around the axis;
    removing the axis edge (4-4 flip) gives positive tets with the same
    boundary and volume."""
    V, T = _octahedron([1.6, 0, 0.3])
    vol = _np_volumes(V, T)
    assert vol.min() <= 0
    T2, n = edge_removal_pass(V, T)
    assert n == 1 and len(T2) == 4
    assert _np_volumes(V, T2).min() > 0
    assert _np_volumes(V, T2).sum() == pytest.approx(vol.sum())
    assert _boundary(T2) == _boundary(T)
    assert not np.any(np.all(np.isin(T2, [0, 1]).sum(1, keepdims=True) == 2, 1))  # the axis edge is gone
    # a diagonal that exists elsewhere in the mesh is not added
    extra = np.array([[2, 4, 6, 7], [3, 5, 8, 9]])
    V2 = np.concatenate([V, np.random.default_rng(0).normal(0, 1, (4, 3)) + 5])
    T3, n3 = edge_removal_pass(V2, np.concatenate([T, extra]))
    assert n3 == 0 and len(T3) == 6


def test_edge_removal_3_2_flip_and_edge_split():
    """Three tets around an axis that passes beside their ring's triangle
    (one of them inverted) become two positive ones (3-2 flip); an edge
    split keeps volume and boundary."""
    V = np.array([[2, 0, -1], [2, 0, 1], [1, 0, 0], [-0.5, 0.87, 0], [-0.5, -0.87, 0]], np.float64)
    T = np.array([[0, 1, 2, 3], [0, 1, 3, 4], [0, 1, 4, 2]], np.int64)
    vol = _np_volumes(V, T)
    assert vol.min() < 0 < vol.sum()
    T2, n = edge_removal_pass(V, T)
    assert n == 1 and len(T2) == 2
    assert _np_volumes(V, T2).min() > 0
    assert _np_volumes(V, T2).sum() == pytest.approx(vol.sum())
    assert _boundary(T2) == _boundary(T)
    # the split of an inverted tet's longest interior edge
    V, T = _octahedron([1.6, 0, 0.3])
    T3, pairs = edge_split_pass(V, T, np.zeros((0, 2), np.int64))
    assert len(pairs) == 1 and len(T3) == 8
    V3 = np.concatenate([V, 0.5 * (V[pairs[:, 0]] + V[pairs[:, 1]])])
    assert _np_volumes(V3, T3).sum() == pytest.approx(_np_volumes(V, T).sum())
    assert _boundary(T3) == _boundary(T)
    # surface edges are never split
    ring = np.array([[2, 3], [3, 4], [4, 5], [5, 2], [0, 2], [0, 3], [0, 4], [0, 5], [1, 2], [1, 3], [1, 4], [1, 5]])
    T4, pairs4 = edge_split_pass(V, T, ring)
    assert set(map(tuple, np.sort(pairs4, 1))) == {(0, 1)}


def _boundary(T):
    faces = np.concatenate([T[:, [0, 2, 1]], T[:, [0, 1, 3]], T[:, [0, 3, 2]], T[:, [1, 2, 3]]])
    key = [tuple(sorted(f)) for f in faces]
    return sorted(k for k in set(key) if key.count(k) == 1)


def test_vertex_placement_moves_a_vertex_back_into_its_star():
    """An interior vertex pushed out of the cube its 12 tets fill: the
    placement's linear programme finds a position inside again (every tet
    positive), and a vertex whose start is too far away stays put."""
    from mi_flexicubes.untangle import _place_vertices

    corners = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.float64)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # outward
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    V = np.concatenate([corners, [[0.5, 0.5, 0.5]]])
    T = np.array([[8, *t] for t in tris], np.int64)
    assert _np_volumes(V, T).min() > 0
    V_out = V.copy()
    V_out[8] = [1.3, 0.5, 0.5]
    assert (_np_volumes(V_out, T) <= 0).sum() >= 2
    V_fixed = _place_vertices(V_out, V_out.copy(), T, 8, 0.6)
    assert _np_volumes(V_fixed, T).min() > 0
    assert np.array_equal(V_fixed[:8], V[:8])
    # within 0.2 of (1.3, 0.5, 0.5) the cube cannot be reached: nothing moves
    V_far = _place_vertices(V_out, V_out.copy(), T, 8, 0.2)
    assert (_np_volumes(V_far, T) <= 0).sum() <= (_np_volumes(V_out, T) <= 0).sum()


@pytest.mark.parametrize("training", [False, True])
def test_extract_tets_is_bounded_by_its_surface(training):
    """``extract_tets``: the tets' boundary is exactly the triangle set of the
    surface it returns, which has ``extract``'s vertices and quads (only some
    diagonals differ) and encloses the same volume as the tets."""
    fc = mf.FlexiCubes(16)
    s = dr.norm(fc.grid_vertices) - 0.6 + 0.05 * dr.sin(7 * fc.grid_vertices.x)
    tm = fc.extract_tets(s, training=training)
    st = tet_stats(tm, float(fc.grid.cell.max()))
    assert st["n"] > 0 and st["extra_boundary"] == 0 and st["missing_surface"] == 0
    assert st["volume"] == pytest.approx(st["surface_volume"], rel=1e-5)
    plain = fc.extract(s, training=training)
    vs, fs = tm.surface.numpy()
    vp, fp = plain.numpy()
    n = plain.num_dual_vertices  # in training, the midpoints of re-split quads move onto the diagonal
    assert len(vs) == len(vp) and np.allclose(vs[:n], vp[:n]) and len(fs) == len(fp)
    old = fc.extract(s, training=training, tetmesh=True)
    assert np.array_equal(old.numpy()[1], tm.numpy()[1])  # the kaolin-style flag: the same mesh
