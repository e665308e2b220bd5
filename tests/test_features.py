"""Features are interpolated exactly like positions."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf


@pytest.mark.parametrize("training", [False, True])
def test_position_features_reproduce_vertices(training):
    fc = mf.FlexiCubes((7, 6, 5))
    rng = np.random.default_rng(3)
    s = (dr.norm(fc.grid_vertices) - 0.6).numpy() + rng.normal(0, 0.05, fc.n_vertices)
    feats = mi.Vector3f(fc.grid_vertices)  # 3 channels: the grid position itself
    m = fc.extract(s, alpha=rng.normal(size=(fc.n_cubes, 8)), beta=rng.normal(size=(fc.n_cubes, 12)),
                   gamma=rng.normal(size=fc.n_cubes), features=feats, training=training)
    v, _ = m.numpy()
    f = m.features.numpy()
    assert f.shape == (m.num_vertices, 3)
    np.testing.assert_allclose(f, v, atol=1e-5)


def test_feature_layouts_agree():
    fc = mf.FlexiCubes(5)
    s = (dr.norm(fc.grid_vertices) - 0.5).numpy()
    rng = np.random.default_rng(0)
    f2 = rng.normal(size=(fc.n_vertices, 2)).astype(np.float32)
    a = fc.extract(s, features=f2).features.numpy()
    b = fc.extract(s, features=f2.reshape(fc.grid.vertex_shape[::-1] + (2,)).transpose(2, 1, 0, 3)).features.numpy()
    c = fc.extract(s, features=mi.TensorXf(f2)).features.numpy()
    d = fc.extract(s, features=mi.Float(f2.ravel())).features.numpy()
    for x in (b, c, d):
        np.testing.assert_array_equal(a, x)
    one = fc.extract(s, features=f2[:, 0]).features.numpy()
    np.testing.assert_array_equal(one[:, 0], a[:, 0])
