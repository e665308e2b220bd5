"""Grid numbering and the kaolin layout converter."""

import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes import tables
from mi_flexicubes.kaolin_layout import KAOLIN_EDGES


def test_grid_vertex_order_is_x_fastest():
    fc = mf.FlexiCubes((3, 2, 4), bbox=((0, 0, 0), (3, 2, 4)))
    p = fc.grid_vertices.numpy().T
    assert p.shape == (4 * 3 * 5, 3)
    i = 1 + 4 * (2 + 3 * 3)  # vertex (1, 2, 3)
    np.testing.assert_allclose(p[i], [1, 2, 3])
    np.testing.assert_allclose(p.reshape(5, 3, 4, 3)[3, 2, 1], [1, 2, 3])


@pytest.mark.parametrize("res", [3, (2, 3, 4)])
def test_round_trip(res):
    rng = np.random.default_rng(0)
    r = (res,) * 3 if isinstance(res, int) else res
    nv = int(np.prod([x + 1 for x in r]))
    nc = int(np.prod(r))
    arrays = dict(sdf=rng.normal(size=nv), deform=rng.normal(size=(nv, 3)), features=rng.normal(size=(nv, 5)),
                  alpha=rng.normal(size=(nc, 8)), beta=rng.normal(size=(nc, 12)), gamma=rng.normal(size=nc))
    back = mf.to_kaolin_layout(res, **mf.from_kaolin_layout(res, **arrays))
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v)


def test_converter_maps_positions_and_edges():
    R = 2
    # kaolin vertex index (ix*(R+1)+iy)*(R+1)+iz carries its own coordinates
    ix, iy, iz = np.meshgrid(*[np.arange(R + 1)] * 3, indexing="ij")
    kaolin_pos = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], 1).astype(float)
    ours = mf.from_kaolin_layout(R, deform=kaolin_pos)["deform"]
    fc = mf.FlexiCubes(R, bbox=((0, 0, 0), (R, R, R)))
    np.testing.assert_allclose(ours, fc.grid_vertices.numpy().T)
    # beta: kaolin edge k carries k; ours must carry the index of the same corner pair
    beta = np.tile(np.arange(12, dtype=float), (R ** 3, 1))
    b = mf.from_kaolin_layout(R, beta=beta)["beta"][0]
    for e in range(12):
        assert set(KAOLIN_EDGES[int(b[e])]) == set(tables.EDGE_CORNERS[e])


def test_converter_rejects_bad_shapes():
    with pytest.raises(ValueError, match="alpha"):
        mf.from_kaolin_layout(2, alpha=np.zeros((8, 7)))
    with pytest.raises(ValueError, match="sdf"):
        mf.from_kaolin_layout(2, sdf=np.zeros(26))
    with pytest.raises(ValueError, match="weights"):
        mf.from_kaolin_layout(2, weights=np.zeros(8))


def test_kaolin_order_is_the_xyz_grid_layout():
    """kaolin's z-fastest arrays reshaped to the [x, y, z] grid shapes give the
    same mesh as the converter's flat arrays."""
    res = (4, 3, 5)
    fc = mf.FlexiCubes(res)
    ours = -0.45 + np.linalg.norm(fc.grid_vertices.numpy().T, axis=1)
    rng = np.random.default_rng(2)
    alpha, gamma = rng.normal(size=(fc.n_cubes, 8)), rng.normal(size=fc.n_cubes)
    kaolin = mf.to_kaolin_layout(res, sdf=ours, alpha=alpha, gamma=gamma)
    a = fc.extract(ours.astype(np.float32), alpha=alpha, gamma=gamma).numpy()
    b = fc.extract(kaolin["sdf"].reshape(fc.grid.vertex_shape),
                   alpha=kaolin["alpha"].reshape(fc.grid.cube_shape + (8,)),
                   gamma=kaolin["gamma"].reshape(fc.grid.cube_shape)).numpy()
    assert len(a[1]) > 0
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
