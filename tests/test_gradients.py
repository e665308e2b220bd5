"""Gradients of the extraction equal central finite differences."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from helpers import assert_gradient_matches_central_differences

R = 6
NAMES = ["sdf", "alpha", "beta", "gamma", "deform", "features"]


def _inputs():
    fc = mf.FlexiCubes(R)
    rng = np.random.default_rng(1)
    s = np.linalg.norm(fc.grid_vertices.numpy().T, axis=1) - 0.55 + rng.normal(0, 0.05, fc.n_vertices)
    s = np.where(np.abs(s) < 0.02, np.sign(s) * 0.02 + (s == 0) * 0.02, s)  # no sign flips under FD steps
    return fc, dict(sdf=s, alpha=rng.normal(0, 0.5, fc.n_cubes * 8), beta=rng.normal(0, 0.5, fc.n_cubes * 12),
                    gamma=rng.normal(0, 0.5, fc.n_cubes), deform=rng.normal(0, 0.3, fc.n_vertices * 3),
                    features=rng.normal(0, 1, fc.n_vertices * 2))


def _loss(fc, arrays, training, grad=None):
    x = {k: mi.Float(v.astype(np.float32)) for k, v in arrays.items()}
    if grad:
        dr.enable_grad(x[grad])
    feats = mi.TensorXf(x["features"], shape=(fc.n_vertices, 2))
    m = fc.extract(x["sdf"], alpha=x["alpha"], beta=x["beta"], gamma=x["gamma"], deform=x["deform"],
                   features=feats, training=training)
    v = m.vertices
    loss = (dr.sum(dr.squared_norm(v) * (1 + 0.3 * v.x)) + 3 * dr.mean(m.l_dev)
            + 0.1 * dr.sum(dr.square(m.features.array)))
    return loss, x


@pytest.mark.parametrize("training", [False, True], ids=["infer", "train"])
@pytest.mark.parametrize("name", NAMES)
def test_gradient_matches_finite_differences(name, training):
    if name == "gamma" and not training:
        pytest.skip("in inference gamma only selects the diagonal: no gradient")
    fc, arrays = _inputs()
    loss, x = _loss(fc, arrays, training, name)
    dr.backward(loss)
    g = dr.grad(x[name]).numpy()
    assert np.all(np.isfinite(g))
    assert_gradient_matches_central_differences(lambda a: _loss(fc, a, training)[0][0], arrays, name, g)


def test_gamma_has_no_gradient_in_inference_but_in_training():
    fc, arrays = _inputs()
    for training in (False, True):
        loss, x = _loss(fc, arrays, training, "gamma")
        dr.backward(loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        g = dr.grad(x["gamma"]).numpy()
        assert (np.abs(g).max() > 0) == training


def test_tensor_inputs_receive_gradients():
    fc = mf.FlexiCubes(R)
    s = mi.TensorXf(dr.norm(fc.grid_vertices) - 0.5, shape=fc.grid.vertex_shape)
    dr.enable_grad(s)
    m = fc.extract(s)
    dr.backward(dr.sum(dr.squared_norm(m.vertices)))
    g = dr.grad(s)
    assert tuple(g.shape) == fc.grid.vertex_shape and np.abs(g.numpy()).max() > 0
