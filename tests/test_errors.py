"""Empty fields and bad input: empty arrays or a ValueError naming the argument."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf


@pytest.fixture
def fc():
    return mf.FlexiCubes(4)


def _sphere(fc):
    return (dr.norm(fc.grid_vertices) - 0.5).numpy()


@pytest.mark.parametrize("value", [1.0, -1.0])
@pytest.mark.parametrize("training", [False, True])
def test_all_outside_or_inside_is_empty(fc, value, training):
    m = fc.extract(np.full(fc.n_vertices, value, np.float32), training=training,
                   features=np.zeros((fc.n_vertices, 2)))
    v, f = m.numpy()
    assert v.shape == (0, 3) and f.shape == (0, 3) and m.is_empty
    assert dr.width(m.l_dev) == 0 and tuple(m.features.shape) == (0, 2)
    assert len(m.to_trimesh().faces) == 0


@pytest.mark.parametrize("res", [0, -1, (4, 0, 4), (2, 2), 2.5, "8", True])
def test_bad_resolution(res):
    with pytest.raises(ValueError, match="resolution"):
        mf.FlexiCubes(res)


@pytest.mark.parametrize("bbox", [((0, 0, 0), (0, 1, 1)), ((1, 1, 1), (0, 0, 0)), ((0, 0), (1, 1)),
                                  "box", ((0, 0, 0), (1, np.nan, 1))])
def test_bad_bbox(bbox):
    with pytest.raises(ValueError, match="bbox"):
        mf.FlexiCubes(4, bbox=bbox)


def test_wrong_widths_and_shapes(fc):
    s = _sphere(fc)
    with pytest.raises(ValueError, match="sdf"):
        fc.extract(s[:-1])
    with pytest.raises(ValueError, match="sdf"):
        fc.extract(mi.Float(s[:-1]))
    with pytest.raises(ValueError, match="sdf"):
        fc.extract(s.reshape(5, 25))
    with pytest.raises(ValueError, match="alpha"):
        fc.extract(s, alpha=np.zeros((fc.n_cubes, 7)))
    with pytest.raises(ValueError, match="beta"):
        fc.extract(s, beta=np.zeros(fc.n_cubes * 8))
    with pytest.raises(ValueError, match="gamma"):
        fc.extract(s, gamma=np.zeros(fc.n_cubes + 1))
    with pytest.raises(ValueError, match="deform"):
        fc.extract(s, deform=np.zeros((fc.n_vertices, 2)))
    with pytest.raises(ValueError, match="deform"):
        fc.extract(s, deform=mi.Vector3f(np.zeros((3, 7))))
    with pytest.raises(ValueError, match="features"):
        fc.extract(s, features=np.zeros((fc.n_vertices + 1, 3)))
    with pytest.raises(ValueError, match="sdf"):
        fc.extract("sphere")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_sdf(fc, bad):
    s = _sphere(fc)
    s[7] = bad
    with pytest.raises(ValueError, match="sdf.*NaN or Inf"):
        fc.extract(s)


@pytest.mark.parametrize("name", ["alpha", "beta", "gamma", "deform", "features"])
def test_non_finite_weights_deformation_features(fc, name):
    """NaN or Inf in any input is named, not turned into NaN vertices."""
    n = {"alpha": 8 * fc.n_cubes, "beta": 12 * fc.n_cubes, "gamma": fc.n_cubes,
         "deform": 3 * fc.n_vertices, "features": 2 * fc.n_vertices}[name]
    x = np.zeros(n, np.float32)
    x[3] = np.nan
    if name == "features":
        x = x.reshape(fc.n_vertices, 2)
    with pytest.raises(ValueError, match=f"{name}.*NaN or Inf"):
        fc.extract(_sphere(fc), **{name: x})
    x = np.zeros_like(x)
    x.flat[0] = np.inf
    with pytest.raises(ValueError, match=f"{name}.*NaN or Inf"):
        fc.extract(_sphere(fc), **{name: x}, tetmesh=name != "features")


@pytest.mark.parametrize("ws", [0.0, 1.0, -0.5, 1.5, "0.9", None])
def test_weight_scale_range(fc, ws):
    with pytest.raises(ValueError, match="weight_scale"):
        fc.extract(_sphere(fc), weight_scale=ws)


def test_qef_arguments(fc):
    s = _sphere(fc)
    with pytest.raises(ValueError, match="qef_reg_scale"):
        fc.extract(s, grad_func=lambda p: p, qef_reg_scale=0)
    with pytest.raises(ValueError, match="grad_func"):
        fc.extract(s, grad_func="not callable")
    with pytest.raises(ValueError, match="training"):
        fc.extract(s, grad_func=lambda p: mi.Vector3f(p), training=True)
    with pytest.raises(ValueError, match="grad_func: expected 24 gradients"):
        fc.extract(s, grad_func=lambda p: mi.Vector3f(1, 0, 0) + mi.Vector3f(dr.zeros(mi.Float, 3)))
    with pytest.raises(ValueError, match="grad_func"):
        fc.extract(s, grad_func=lambda p: p.x)
    with pytest.raises(ValueError, match="grad_func.*NaN"):
        fc.extract(s, grad_func=lambda p: mi.Vector3f(p) / 0.0)
    # a working grad_func given as numpy (n, 3) is accepted
    m = fc.extract(s, grad_func=lambda p: np.asarray(p.numpy()).T)
    assert m.num_faces > 0


def test_unknown_variant():
    with pytest.raises(ValueError, match="variant"):
        mf.select_variant("no_such_variant")
