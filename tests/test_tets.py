"""Tetrahedral output: bounded by the surface, filling it, oriented, exportable."""

import glob
import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from helpers import canonical_faces, signed_volume
from mi_flexicubes.tetmesh import read_msh
from test_manifold import _field

KAOLIN = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "data", "kaolin", "kaolin_seed*_smooth.npz")))


def tet_stats(tm, cell):
    v, T = tm.numpy()
    sv, sf = tm.surface.numpy()
    a, b, c, d = (v[T[:, i]].astype(np.float64) for i in range(4))
    vol = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6
    faces = np.concatenate([T[:, [0, 2, 1]], T[:, [0, 1, 3]], T[:, [0, 3, 2]], T[:, [1, 2, 3]]])
    _, inv, cnt = np.unique(np.sort(faces, 1), axis=0, return_inverse=True, return_counts=True)
    bnd = faces[cnt[inv.reshape(-1)] == 1]
    sb = {tuple(x) for x in canonical_faces(bnd)}
    ss = {tuple(x) for x in canonical_faces(sf)}
    edges = np.concatenate([T[:, [i, j]] for i in range(4) for j in range(i + 1, 4)])
    elen = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    return dict(vol=vol, volume=vol.sum(), surface_volume=signed_volume(sv, sf), extra_boundary=len(sb - ss),
                missing_surface=len(ss - sb), overfull_faces=int(np.sum(cnt > 2)),
                max_edge_cells=float(elen.max() / cell), n=len(T))


@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize("seed", range(6))
def test_smooth_fields_give_a_conforming_filling(seed, training):
    r, s = _field(12, seed, "spheres")
    fc = mf.FlexiCubes(r)
    st = tet_stats(fc.extract(s, tetmesh=True, training=training), float(fc.grid.cell.max()))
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
        st = tet_stats(fc.extract(s, tetmesh=True), float(fc.grid.cell.max()))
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


def test_untangle_moves_interior_vertices_only():
    """Deformation can move inside grid vertices past the surface; untangle()
    moves interior vertices until most inverted tets are positive, leaving
    the surface, the connectivity and the total volume as they were."""
    inverted_before = inverted_after = 0
    for seed in range(3):
        r, s = _field(12, seed, "spheres")
        fc = mf.FlexiCubes(r)
        rng = np.random.default_rng(seed)
        d = mi.Float(rng.normal(0, 0.4, 3 * fc.n_vertices).astype(np.float32))
        dr.enable_grad(d)
        tm = fc.extract(s, tetmesh=True, deform=d)
        tu = tm.untangle()
        v0, t0 = tm.numpy()
        v1, t1 = tu.numpy()
        ns = tm.num_surface_vertices
        assert np.array_equal(t0, t1) and np.array_equal(v0[:ns], v1[:ns])
        vol0, vol1 = tm.signed_volumes().numpy(), tu.signed_volumes().numpy()
        assert vol1.sum() == pytest.approx(vol0.sum(), rel=1e-4)
        inverted_before += int(np.sum(vol0 <= 0))
        inverted_after += int(np.sum(vol1 <= 0))
        # gradients still reach the deformation through the moved vertices
        dr.backward(dr.sum(dr.squared_norm(tu.vertices)))
        assert np.abs(dr.grad(d).numpy()).max() > 0
    assert inverted_before > 20
    assert inverted_after <= 0.25 * inverted_before
    with pytest.raises(ValueError, match="iterations"):
        tm.untangle(iterations=-1)
