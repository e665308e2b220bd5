"""Same inputs, same surface as kaolin's FlexiCubes (fixtures in tests/data/kaolin)."""

import glob
import os

import numpy as np
import pytest

import mi_flexicubes as mf
from helpers import compare_meshes

FIXTURES = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "data", "kaolin", "kaolin_seed*.npz")))


def test_fixtures_present():
    assert len(FIXTURES) == 6


def _extract(d, mode):
    R = int(d["res"])
    fc = mf.FlexiCubes(R, bbox=((-0.5,) * 3, (0.5,) * 3))
    a = mf.from_kaolin_layout(R, sdf=d["sdf"], alpha=d["alpha"], beta=d["beta"],
                              gamma=d["gamma"], deform=d["deform"])
    if mode == "plain":
        return fc, fc.extract(a["sdf"])
    return fc, fc.extract(a["sdf"], alpha=a["alpha"], beta=a["beta"], gamma=a["gamma"],
                          deform=a["deform"], training=(mode == "weighted_train"))


@pytest.mark.parametrize("path", FIXTURES, ids=os.path.basename)
@pytest.mark.parametrize("mode", ["plain", "weighted_infer", "weighted_train"])
def test_same_surface_as_kaolin(path, mode):
    d = np.load(path)
    fc, mesh = _extract(d, mode)
    v, f = mesh.numpy()
    kv, kf = d[f"{mode}_vertices"], d[f"{mode}_faces"]
    assert len(v) == len(kv) and len(f) == len(kf)
    r = compare_meshes(v, f, kv, kf, tol=1e-5)
    assert r["unmatched_a"] == 0 and r["unmatched_b"] == 0, r
    assert r["faces_only_a"] == 0 and r["faces_only_b"] == 0, r
    # L_dev: kaolin stores |d_e - mean d| per (dual vertex, edge); ours is the
    # per-vertex mean of those, so sum(n_edges * ours) == sum(kaolin's)
    kl = d[f"{mode}_l_dev"]
    if len(kl):
        n_edges = _edges_per_dual_vertex(d, mesh)
        ours = mesh.l_dev.numpy().astype(np.float64)
        assert n_edges.sum() == len(kl)
        np.testing.assert_allclose((ours * n_edges).sum(), kl.astype(np.float64).sum(), rtol=1e-4)


def _edges_per_dual_vertex(d, mesh):
    """Owned-edge count of each dual vertex, from the tables (same order as ours)."""
    from mi_flexicubes import tables

    R = int(d["res"])
    sdf = mf.from_kaolin_layout(R, sdf=d["sdf"])["sdf"].reshape(R + 1, R + 1, R + 1)
    inside = sdf < 0
    counts = []
    for iz in range(R):
        for iy in range(R):
            for ix in range(R):
                case = sum(int(inside[iz + o[2], iy + o[1], ix + o[0]]) << c
                           for c, o in enumerate(tables.CORNER_OFFSETS))
                counts.append(case)
    cases = np.array(counts)
    # ambiguity inversion (python re-implementation, independent of the kernel)
    flag = tables.AMBIGUOUS_FLAG[cases].reshape(R, R, R)
    res = cases.reshape(R, R, R).copy()
    for iz, iy, ix in zip(*np.nonzero(flag)):
        c = cases.reshape(R, R, R)[iz, iy, ix]
        dx, dy, dz = tables.AMBIGUOUS_DIRECTION[c]
        j = (iz + dz, iy + dy, ix + dx)
        if all(0 <= j[k] < R for k in range(3)) and flag[j]:
            res[iz, iy, ix] = 255 - c
    out = []
    for c in res.ravel():
        ev = tables.EDGE_VERTEX[c]
        out.extend(int(np.sum(ev == k)) for k in range(tables.NUM_VERTICES[c]))
    n = np.array(out)
    assert len(n) == mesh.num_dual_vertices
    return n


def test_grid_vertices_match_kaolin_grid():
    d = np.load(FIXTURES[0])
    R = int(d["res"])
    fc = mf.FlexiCubes(R, bbox=((-0.5,) * 3, (0.5,) * 3))
    ours = fc.grid_vertices.numpy().T
    theirs = mf.from_kaolin_layout(R, deform=d["grid_vertices"])["deform"]
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    deformed = fc.deformed_vertices(mf.from_kaolin_layout(R, deform=d["deform"])["deform"]).numpy().T
    np.testing.assert_allclose(deformed, mf.from_kaolin_layout(R, deform=d["deformed_vertices"])["deform"],
                               atol=1e-6)
