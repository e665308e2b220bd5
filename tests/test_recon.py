"""The reconstruction's parts on their own (no fit): the cells' shared
interface (uniform grid and octree), the sign regulariser, the SDF loss and
its pool, checkpoint state, and the shape's methods the fit uses."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes import render as R
from mi_flexicubes.octree import Octree
from mi_flexicubes.recon.losses import SDFLoss, sign_regularizer, trilinear
from mi_flexicubes.tables import CORNER_OFFSETS


def _sphere_sdf(points, r=0.55):
    return (np.linalg.norm(points, axis=1) - r).astype(np.float32)


def _refined_octree(res=6):
    tree = Octree.uniform(res)
    tree, _ = tree.refine(tree.leaf_min[:, 0] < 0)
    assert tree.max_level == 1 and np.any(tree.hanging)
    return tree


def _cells(kind):
    return mf.FlexiCubes(6) if kind == "grid" else _refined_octree()


def _vertices(cells):
    return cells.grid.vertex_positions_numpy() if isinstance(cells, mf.FlexiCubes) else cells.vertices


def _numpy_trilinear(cells, s, points):
    """``s`` trilinear in the cell containing each point, by brute force over
    the cells (numpy; the grid's cubes as an unrefined octree's leaves)."""
    tree = Octree.uniform(cells.resolution) if isinstance(cells, mf.FlexiCubes) else cells
    out = np.zeros(len(points))
    for j, p in enumerate(points):
        lo, size = tree.leaf_min, tree.leaf_sizes
        inside = np.all((p >= lo - 1e-12) & (p <= lo + size + 1e-12), axis=1)
        leaf = np.nonzero(inside)[0][0]
        u = (p - lo[leaf]) / size[leaf]
        w = np.prod(np.where(CORNER_OFFSETS == 1, u, 1 - u), axis=1)
        out[j] = w @ s[tree.topology["leaf_corners"][leaf]]
    return out


@pytest.mark.parametrize("kind", ["grid", "octree"])
def test_cells_interpolate_trilinearly_and_differentiably(kind):
    cells = _cells(kind)
    rng = np.random.default_rng(1)
    s = rng.normal(size=cells.n_vertices).astype(np.float32)
    points = rng.uniform(-0.99, 0.99, (40, 3))
    s_c = cells.constrained(mi.Float(s))[0].numpy()
    want = _numpy_trilinear(cells, s_c, points)
    sdf = mi.Float(s)
    dr.enable_grad(sdf)
    got = cells.interpolate(sdf, points)
    assert np.allclose(got.numpy(), want, atol=1e-5)
    # the weights of a point sum to one, and gradients reach the SDF
    dr.backward(dr.sum(got))
    g = dr.grad(sdf).numpy()
    assert g.sum() == pytest.approx(len(points), rel=1e-4)
    if kind == "grid":
        # the grid's constraint is the identity; trilinear (losses) is interpolate
        assert np.array_equal(s_c, s)
        assert np.allclose(trilinear(cells, mi.Float(s), mi.Point3f(*points.T.astype(np.float32))).numpy(),
                           want, atol=1e-5)


@pytest.mark.parametrize("kind", ["grid", "octree"])
def test_sign_regularizer_is_the_mean_bce_over_sign_changing_edges(kind):
    """Against numpy over explicit edge lists: every grid edge; the octree's
    minimal edges, on its constrained SDF."""
    cells = _cells(kind)
    s = _sphere_sdf(_vertices(cells))
    s_c = cells.constrained(mi.Float(s))[0]
    got = float(sign_regularizer(cells, s_c)[0])
    v = s_c.numpy().astype(np.float64)
    if kind == "grid":
        g = cells.grid
        idx = np.arange(g.n_vertices)
        coords = np.stack(np.unravel_index(idx, g.vertex_shape[::-1])[::-1], 1)  # (x, y, z), x fastest
        pairs = [(idx[coords[:, a] < g.res[a]], idx[coords[:, a] < g.res[a]] + g.vertex_strides[a])
                 for a in range(3)]
        ea, eb = (np.concatenate(x) for x in zip(*pairs))
    else:
        ea, eb = (np.asarray(e.numpy()) for e in cells.edges)
    a, b = v[ea], v[eb]
    change = (a < 0) != (b < 0)

    def bce(x, z):
        return np.maximum(x, 0) - x * z + np.log1p(np.exp(-np.abs(x)))

    terms = bce(a, (b > 0).astype(float)) + bce(b, (a > 0).astype(float))
    assert change.sum() > 10
    assert got == pytest.approx(terms[change].mean(), rel=1e-4)


def test_cells_state_round_trips_through_a_checkpoint():
    assert mf.FlexiCubes(6).state() == {}
    tree = _refined_octree()
    state = tree.state()
    assert set(state) == set(Octree.STATE_KEYS)
    again = Octree.from_state(dict(state, other=np.zeros(2)), tree.root_res, tree.bbox)
    assert np.array_equal(again.levels, tree.levels) and np.array_equal(again.coords, tree.coords)
    assert again.n_vertices == tree.n_vertices
    assert Octree.from_state({}, tree.root_res) is None
    with pytest.raises(ValueError, match="tile"):
        Octree.from_state({"octree_levels": tree.levels[:-1], "octree_coords": tree.coords[:-1]}, tree.root_res)


def _sphere_mesh():
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    return np.asarray(tm.vertices), np.asarray(tm.faces)


@pytest.fixture(scope="module")
def pools():
    """One pool per mode around a sphere of radius 0.5; the reference's
    distance exact for the sphere (mesh_sdf.signed_distance, which the fit's
    tests use, takes half a minute for a pool)."""
    v, f = _sphere_mesh()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("mi_flexicubes.recon.losses.signed_distance",
                   lambda v, f, p: np.linalg.norm(p, axis=1) - 0.5)
        return {mode: SDFLoss(v, f, mode=mode, samples=400, scale=2.0, seed=3) for mode in ("grid", "mesh")}


@pytest.mark.parametrize("mode", ["grid", "mesh"])
def test_sdf_loss_pool(pools, mode):
    """The pool: 60k points in the box with the reference's signed distance
    there; the surface samples first ('grid') or second ('mesh'); the points
    each evaluation picks (half from each half of the pool in 'mesh' mode)."""
    pool = pools[mode]
    assert pool.points.shape == (60000, 3) and pool.values.shape == (60000,) and pool.values.dtype == np.float32
    assert np.all(np.abs(pool.points) <= 0.999)
    assert np.allclose(pool.values, np.linalg.norm(pool.points, axis=1) - 0.5, atol=1e-6)
    near, box = (slice(30000, None), slice(0, 30000)) if mode == "mesh" else (slice(0, 40000), slice(40000, None))
    sigma = 0.05 if mode == "mesh" else 0.02  # the surface samples' spread
    assert np.abs(pool.values[near]).mean() == pytest.approx(sigma * np.sqrt(2 / np.pi), rel=0.1)
    assert np.abs(pool.values[box]).mean() > 0.3  # uniform in the box
    pick = pool.pick(np.random.default_rng(0))
    assert len(pick) == (400 if mode == "mesh" else 20000) and len(set(pick.tolist())) == len(pick)
    if mode == "mesh":
        assert np.sum(pick < 30000) == 200
    assert np.array_equal(pick, pool.pick(np.random.default_rng(0)))  # from the rng alone


@pytest.mark.parametrize("kind", ["grid", "octree"])
def test_grid_sdf_loss_of_cells(pools, kind):
    """'grid' mode: mean((s(p) / scale - d(p))^2) over the picked points, s
    interpolated in the cells, differentiable in the SDF."""
    pool = pools["grid"]
    cells = _cells(kind)

    class Shape:  # what the loss reads of a shape in 'grid' mode
        extractor = cells

    sdf = mi.Float(2.0 * _sphere_sdf(_vertices(cells), 0.4))
    dr.enable_grad(sdf)
    s = cells.constrained(sdf)[0]  # as the extraction sees it
    loss = pool(np.random.default_rng(5), Shape, None, s)
    pick = pool.pick(np.random.default_rng(5))
    pred = pool.interpolate(cells, s, pick).numpy()
    assert np.allclose(pred, cells.interpolate(sdf, pool.points[pick]).numpy(), atol=1e-5)
    want = np.mean((pred / 2.0 - pool.values[pick]) ** 2)
    assert float(loss[0]) == pytest.approx(want, rel=1e-4)
    assert want > 1e-3  # radius 0.4 against 0.5
    dr.backward(loss)
    assert np.abs(dr.grad(sdf).numpy()).max() > 0


def test_shape_methods_the_fit_uses():
    """extractor (grid, then octree), state/load_state, surface_mesh (without
    writing the mesh) and commit."""
    views = R.fibonacci_views(1, 3.2)
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 8}, views, 32, 40.0))
    shape = scene.shapes()[0]
    assert shape.extractor is shape.fc and shape.state() == {}
    assert shape.load_state({}, shape.sdf) is False
    n_written = shape.adapter.vertex_count
    m = shape.surface_mesh(training=False)
    assert m.num_vertices > 0 and shape.adapter.vertex_count == n_written
    assert shape.surface_mesh(training=True).num_vertices > m.num_vertices  # quad midpoints
    tets = shape.tet_mesh()
    assert tets.num_inverted == 0 and len(tets.numpy()[1]) > 0
    # refined: the octree, and a checkpoint's state builds the same one again
    shape.refine(shape.cells().leaf_min[:, 0] < 0)
    tree = shape.extractor
    assert tree is shape.octree
    with pytest.raises(ValueError, match="uniform grid"):
        shape.tet_mesh()
    other = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 8}, views, 32, 40.0)).shapes()[0]
    sdf = shape.sdf.numpy()
    with pytest.raises(ValueError, match="SDF values for an octree"):
        other.load_state(shape.state(), sdf[:-1])
    assert other.load_state(shape.state(), sdf) is True
    assert np.array_equal(other.octree.levels, tree.levels) and np.array_equal(other.sdf.numpy(), sdf)
    with pytest.raises(ValueError, match="octree is invalid"):
        other.load_state({"octree_levels": tree.levels[:1], "octree_coords": tree.coords[:1]}, sdf)
    params = mi.traverse(scene)
    shape.extract(training=False)
    shape.commit(params)  # the scene rebuilt around the mesh written directly
    assert float(dr.mean(R.render_mask(scene, 0, spp=4).array)[0]) < 1.0
    with pytest.raises(KeyError, match="not a parameter"):
        shape.commit(params, "nothing.vertex_positions")
