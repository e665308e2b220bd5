"""Grid-shaped inputs are indexed [x, y, z] (numpy's indexing="ij"), for numpy and mi.TensorXf."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf

RES = (20, 14, 10)  # non-cubic: (nz, ny, nx)-shaped arrays are refused, not misread
AXES = (0.8, 0.45, 0.3)


def _ellipsoid(fc):
    """(nx, ny, nz) SDF-like field of an ellipsoid long in x, built the ij way."""
    xs, ys, zs = (np.linspace(-1, 1, r + 1) for r in fc.resolution)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    a, b, c = AXES
    return ((np.sqrt((X / a) ** 2 + (Y / b) ** 2 + (Z / c) ** 2) - 1) * min(AXES)).astype(np.float32)


def _flat(arr):
    """An [x, y, z(, c)] array in the flat layout (x fastest)."""
    return np.ascontiguousarray(arr.transpose((2, 1, 0) + tuple(range(3, arr.ndim)))).ravel()


def _extent(mesh):
    v, _ = mesh.numpy()
    return v.max(0) - v.min(0)


def test_shapes_are_xyz():
    fc = mf.FlexiCubes(RES)
    assert fc.grid.vertex_shape == (21, 15, 11) and fc.grid.cube_shape == RES


@pytest.mark.parametrize("kind", ["numpy", "tensor"])
def test_ellipsoid_long_in_x(kind):
    fc = mf.FlexiCubes(RES)
    s = _ellipsoid(fc)
    assert s.shape == fc.grid.vertex_shape
    m = fc.extract(s if kind == "numpy" else mi.TensorXf(s))
    ext = _extent(m)
    assert ext[0] > ext[1] > ext[2]
    np.testing.assert_allclose(ext, 2 * np.array(AXES), atol=0.15)  # dual vertices lie inside the cells
    ref = fc.extract(mi.Float(_flat(s)))  # the flat layout is unchanged
    np.testing.assert_array_equal(m.numpy()[0], ref.numpy()[0])
    np.testing.assert_array_equal(m.numpy()[1], ref.numpy()[1])


def test_zyx_shape_is_refused():
    fc = mf.FlexiCubes(RES)
    s = _ellipsoid(fc).transpose(2, 1, 0)
    with pytest.raises(ValueError, match=r"sdf: expected shape .*\(21, 15, 11\)"):
        fc.extract(s)
    with pytest.raises(ValueError, match=r"sdf: expected shape .*\(21, 15, 11\)"):
        fc.extract(mi.TensorXf(np.ascontiguousarray(s)))
    with pytest.raises(ValueError, match=r"alpha: expected shape .*\(20, 14, 10, 8\)"):
        fc.extract(_ellipsoid(fc), alpha=np.zeros((10, 14, 20, 8)))


def _loss(m):
    return dr.sum(dr.squared_norm(m.vertices)) + dr.mean(m.l_dev) + dr.sum(m.features)


def test_grid_arrays_match_flat_values_and_gradients():
    """Every input in grid shape gives the flat path's mesh; the TensorXf
    gradients are the flat gradients re-ordered into [x, y, z]."""
    fc = mf.FlexiCubes(RES)
    rng = np.random.default_rng(1)
    s = _ellipsoid(fc)
    vs, cs = fc.grid.vertex_shape, fc.grid.cube_shape
    grid = dict(sdf=s, alpha=rng.normal(size=cs + (8,)), beta=rng.normal(size=cs + (12,)),
                gamma=rng.normal(size=cs), deform=0.3 * rng.normal(size=vs + (3,)),
                features=rng.normal(size=vs + (2,)))
    grid = {k: v.astype(np.float32) for k, v in grid.items()}
    flat = {k: mi.Float(_flat(v)) for k, v in grid.items()}
    tens = {k: mi.TensorXf(v) for k, v in grid.items()}
    for d in (flat, tens):
        for v in d.values():
            dr.enable_grad(v)
    m_flat = fc.extract(flat["sdf"], **{k: v for k, v in flat.items() if k != "sdf"}, training=True)
    m_tens = fc.extract(tens["sdf"], **{k: v for k, v in tens.items() if k != "sdf"}, training=True)
    m_np = fc.extract(grid["sdf"], **{k: v for k, v in grid.items() if k != "sdf"}, training=True)
    for m in (m_tens, m_np):
        np.testing.assert_array_equal(m.numpy()[0], m_flat.numpy()[0])
        np.testing.assert_array_equal(m.numpy()[1], m_flat.numpy()[1])
        np.testing.assert_array_equal(m.features.numpy(), m_flat.features.numpy())
    dr.backward(_loss(m_flat))
    dr.backward(_loss(m_tens))
    for k, v in grid.items():
        g_tens = dr.grad(tens[k])
        assert tuple(g_tens.shape) == v.shape
        g_tens = g_tens.numpy()
        g_flat = dr.grad(flat[k]).numpy()
        assert np.abs(g_flat).max() > 0, k
        np.testing.assert_allclose(_flat(g_tens), g_flat, rtol=1e-5, atol=1e-6, err_msg=k)


def test_deformed_vertices_take_xyz():
    fc = mf.FlexiCubes(RES)
    d = np.zeros(fc.grid.vertex_shape + (3,), np.float32)
    d[3, 2, 1] = (10.0, 0.0, 0.0)  # vertex (3, 2, 1) moves along +x by about half a cell
    p = fc.deformed_vertices(d).numpy().T - fc.grid_vertices.numpy().T
    nx, ny, _ = fc.grid.vertex_shape
    moved = np.nonzero(np.abs(p).sum(1) > 0)[0]
    assert moved.tolist() == [3 + nx * (2 + ny * 1)]
    np.testing.assert_allclose(p[moved[0]], [fc.grid.cell[0] / 2, 0, 0], rtol=1e-5)
