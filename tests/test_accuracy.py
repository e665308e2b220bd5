"""Vertices approach the analytic surface as the resolution grows."""

import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes import sdf as sdfs


def _max_error(shape, res):
    f, _ = sdfs.get(shape)
    fc = mf.FlexiCubes(res)
    mesh = fc.extract(f(fc.grid_vertices))
    return float(np.max(np.abs(f(mesh.vertices).numpy()))), mesh


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_error_falls_with_resolution(shape):
    errs = []
    for res in (16, 32, 64):
        e, mesh = _max_error(shape, res)
        cell = 2.0 / res
        assert e < 0.25 * cell  # within a quarter cell of the true surface
        errs.append(e)
    assert errs[1] < 0.6 * errs[0] and errs[2] < 0.6 * errs[1], errs


def test_volume_of_sphere_and_torus():
    for shape, exact in (("sphere", 4 / 3 * np.pi * 0.6 ** 3), ("torus", 2 * np.pi ** 2 * 0.5 * 0.2 ** 2)):
        _, mesh = _max_error(shape, 64)
        tm = mesh.to_trimesh()
        tm.merge_vertices()
        assert tm.is_watertight and tm.is_winding_consistent
        assert abs(tm.volume - exact) / exact < 0.02
