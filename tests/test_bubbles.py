"""Bubbles (single grid vertices of the other sign than all six neighbours)
and their removal."""

import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes.bubbles import count_bubbles, isolated_vertices, remove_bubbles
from mi_flexicubes.metrics import count_components

from helpers import compare_meshes


def _sphere(res=16):
    fc = mf.FlexiCubes(res)
    p = fc.grid.vertex_positions_numpy()
    return fc, p, (np.linalg.norm(p, axis=1) - 0.6).astype(np.float32)


def _nearest(p, x):
    return int(np.argmin(np.linalg.norm(p - np.asarray(x), axis=1)))


def test_a_flipped_vertex_is_a_12_triangle_bubble_and_removing_it_restores_the_mesh():
    fc, p, s = _sphere()
    clean = fc.extract(mi.Float(s)).numpy()
    noisy = s.copy()
    out, inside = _nearest(p, [0.875, 0.0, 0.0]), _nearest(p, [0.0, 0.0, 0.0])
    noisy[out], noisy[inside] = -0.1, 0.3
    iso = np.asarray(isolated_vertices(fc.grid, mi.Float(noisy)).numpy())
    assert sorted(np.nonzero(iso)[0].tolist()) == sorted([out, inside])
    assert count_bubbles(fc.grid, mi.Float(s)) == 0
    v, f = fc.extract(mi.Float(noisy)).numpy()
    # one closed surface of 12 triangles around each flipped vertex
    assert len(f) == len(clean[1]) + 24 and count_components(v, f) == 3
    fixed = remove_bubbles(fc.grid, mi.Float(noisy)).numpy()
    assert np.sign(fixed[out]) == 1 and np.sign(fixed[inside]) == -1
    assert abs(fixed[out]) == pytest.approx(0.1) and abs(fixed[inside]) == pytest.approx(0.3)
    mask = np.ones(len(s), bool)
    mask[[out, inside]] = False
    assert np.array_equal(fixed[mask], noisy[mask])
    v2, f2 = fc.extract(mi.Float(fixed)).numpy()
    same = compare_meshes(v2, f2, *clean)
    assert same["unmatched_a"] == same["unmatched_b"] == 0, same
    assert same["faces_only_a"] == same["faces_only_b"] == 0 and same["n_faces_a"] == same["n_faces_b"], same


def test_vertices_that_share_a_sign_with_a_neighbour_or_lie_on_the_boundary_stay():
    fc, p, s = _sphere()
    # a vertex just outside the surface with some neighbours outside: a bump,
    # not a bubble
    near = _nearest(p, [0.625, 0.0, 0.0])
    bump = s.copy()
    bump[near] = -0.01
    assert count_bubbles(fc.grid, mi.Float(bump)) == 0
    # a corner of the grid inside while its (three) neighbours are outside
    corner = s.copy()
    corner[0] = -1.0
    assert count_bubbles(fc.grid, mi.Float(corner)) == 0
    # a zero (outside) vertex surrounded by inside ones becomes inside
    z = np.full(len(s), -1.0, np.float32)
    mid = _nearest(p, [0.0, 0.0, 0.0])
    z[mid] = 0.0
    assert remove_bubbles(fc.grid, mi.Float(z)).numpy()[mid] < 0
    with pytest.raises(ValueError, match="sdf: expected"):
        isolated_vertices(fc.grid, mi.Float(s[:-1]))
