"""Grid values exactly 0: inside/outside and orientation follow one rule."""

import numpy as np

import mi_flexicubes as mf
from helpers import is_closed_manifold, signed_volume


def test_many_exact_zeros_closed_and_outward():
    res = 20
    fc = mf.FlexiCubes(res)
    p = fc.grid_vertices.numpy().T
    s = np.linalg.norm(p, axis=1) - 0.6
    s = np.round(s / 0.1) * 0.1  # quantise: many exact zeros
    s[np.abs(s) < 1e-6] = 0.0
    assert np.sum(s == 0) > 200
    mesh = fc.extract(s.astype(np.float32))
    v, f = mesh.numpy()
    assert is_closed_manifold(f)
    assert signed_volume(v, f) > 0
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(1)
    area = np.linalg.norm(n, axis=1)
    proper = area > 1e-10
    inward = np.einsum("ij,ij->i", n, c)[proper] < 0
    assert inward.mean() < 0.001  # kaolin: 5.9% of faces flipped at 20^3


def test_all_zero_and_zero_inside_edges():
    fc = mf.FlexiCubes(4)
    assert fc.extract(np.zeros(fc.n_vertices, np.float32)).is_empty  # zero counts as outside
    s = np.ones(fc.n_vertices, np.float32)
    s[fc.n_vertices // 2] = 0.0  # a lone zero is outside: no surface
    assert fc.extract(s).is_empty
    s[fc.n_vertices // 2] = -1e-30  # a lone tiny negative: a closed blob
    assert is_closed_manifold(fc.extract(s).numpy()[1])
