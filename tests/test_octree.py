"""FlexiCubes on an adaptive octree: structure, crack-free extraction, gradients."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import mi_flexicubes as mf
from helpers import (assert_gradient_matches_central_differences, compare_meshes, is_closed_manifold,
                     match_vertices, signed_volume)
from mi_flexicubes.metrics import manifold_defects
from mi_flexicubes.octree import Octree


def _random_tree(seed, max_root=5, max_steps=3, p=0.3, steps=None):
    rng = np.random.default_rng(seed)
    tree = Octree.uniform(int(rng.integers(2, max_root + 1)))
    for _ in range(steps or int(rng.integers(1, max_steps + 1))):
        tree, _ = tree.refine(rng.random(tree.n_leaves) < p)
    return tree, rng


def _field(tree, rng, kind):
    v = tree.vertices
    if kind == "uniform":
        s = rng.uniform(-1, 1, len(v))
    elif kind == "binary":
        s = rng.choice([-1.0, 1.0], len(v))
    else:
        s = np.full(len(v), np.inf)
        for _ in range(rng.integers(1, 4)):
            s = np.minimum(s, np.linalg.norm(v - rng.uniform(-0.5, 0.5, 3), axis=1) - rng.uniform(0.15, 0.6))
    s[np.any(np.abs(np.abs(v) - 1) < 1e-9, axis=1)] = 1.0  # closed inside the box
    return s.astype(np.float32)


def test_unrefined_octree_is_the_uniform_grid():
    res = 6
    fc = mf.FlexiCubes(res)
    tree = Octree.uniform(res)
    assert np.array_equal(tree.vertices, fc.grid.vertex_positions_numpy().reshape(-1, 3))
    rng = np.random.default_rng(3)
    s = (np.linalg.norm(tree.vertices, axis=1) - 0.6 + rng.normal(0, 0.1, tree.n_vertices)).astype(np.float32)
    w = dict(alpha=rng.normal(0, 0.5, 8 * tree.n_leaves), beta=rng.normal(0, 0.5, 12 * tree.n_leaves),
             gamma=rng.normal(0, 0.5, tree.n_leaves), deform=rng.normal(0, 0.5, 3 * tree.n_vertices))
    w = {k: v.astype(np.float32) for k, v in w.items()}
    for training in (False, True):
        a = fc.extract(s, training=training, **w).numpy()
        b = tree.extract(s, training=training, **w).numpy()
        assert len(a[1]) > 50
        c = compare_meshes(*a, *b, tol=1e-5)
        assert c["unmatched_a"] == c["unmatched_b"] == c["faces_only_a"] == c["faces_only_b"] == 0, c


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(["uniform", "binary", "spheres"]),
       training=st.booleans())
@pytest.mark.slow

def test_closed_manifold_on_random_fields_over_random_octrees(seed, kind, training):
    tree, rng = _random_tree(seed)
    s = _field(tree, rng, kind)
    m = tree.extract(s, training=training)
    v, f = m.numpy()
    if len(f) == 0:
        return
    assert is_closed_manifold(f)
    d = manifold_defects(v, f, merge=False)
    assert d["non_manifold_vertices"] == 0 and d["non_manifold_edges"] == 0, d
    if kind == "spheres":
        assert signed_volume(v, f) > 0


def test_octree_is_balanced_and_hanging_vertices_interpolate():
    tree, rng = _random_tree(11, p=0.25, steps=3)
    assert tree.max_level >= 3
    # 2:1: leaves that touch differ by at most one level
    for lv in range(2, tree.max_level + 1):
        ids = np.nonzero(tree.levels == lv)[0]
        for d in ((1, 0, 0), (0, -1, 0), (1, 1, 0), (-1, 1, -1)):
            cov = tree._cover(lv, tree.coords[ids] + np.array(d))
            ok = cov >= 0
            assert np.all(tree.levels[cov[ok]] >= lv - 1)
    s = rng.normal(0, 1, tree.n_vertices).astype(np.float32)
    se, _ = tree.constrained(mi.Float(s))
    se = se.numpy()
    hang = tree.hanging
    assert hang.sum() > 20
    assert np.array_equal(se[~hang], s[~hang])
    # each hanging vertex: the (possibly clamped) mean of its sources
    for h, src, is_face, _, _ in tree.topology["passes"]:
        mean = se[src].mean(axis=1)
        assert np.all((np.abs(se[h] - mean) < 1e-5) | ((se[h] == 0) & (mean < 0) & is_face))
        assert np.all(np.abs(se[h][~is_face] - mean[~is_face]) < 1e-5)
    # hanging entries of sdf are ignored
    s2 = s.copy()
    s2[hang] = 123.0
    assert np.array_equal(tree.constrained(mi.Float(s2))[0].numpy(), se)


def test_refined_region_matches_the_fine_uniform_grid():
    """Refine the half x < 0 of a 6^3 root grid: there it is the 12^3 grid."""
    tree, _ = Octree.uniform(6).refine_where(lambda lo, size: lo[:, 0] < -1e-9)
    assert tree.max_level == 1
    fine = mf.FlexiCubes(12)
    c = np.array([0.1, 0.05, -0.02])

    def sdf(x):
        return np.linalg.norm(x - c, axis=1) - 0.62

    vt, ft = tree.extract(tree.sample(sdf)).numpy()
    vu, fu = fine.extract(sdf(fine.grid.vertex_positions_numpy().reshape(-1, 3)).astype(np.float32)).numpy()
    assert is_closed_manifold(ft)
    # triangles in leaves left of the fine leaves next to the coarse ones
    region_t = np.all(vt[ft][:, :, 0] < -1 / 6 - 1e-4, axis=1)
    region_u = np.all(vu[fu][:, :, 0] < -1 / 6 - 1e-4, axis=1)
    assert region_u.sum() > 50
    j = match_vertices(vt, vu, 1e-5)
    tri_t = {tuple(np.roll(t, -np.argmin(t))) for t in j[ft[region_t]]}
    tri_u = {tuple(np.roll(t, -np.argmin(t))) for t in fu[region_u]}
    assert tri_t == tri_u
    # and fewer triangles than the fine grid overall, more than the coarse one
    n_coarse = len(mf.FlexiCubes(6).extract(sdf(Octree.uniform(6).vertices).astype(np.float32)).faces.numpy()[0])
    assert n_coarse < len(ft) < len(fu)


NAMES = ["sdf", "alpha", "beta", "gamma", "deform", "features"]


def _grad_setup():
    tree, _ = Octree.uniform(4).refine_where(lambda lo, size: lo[:, 1] + lo[:, 2] < 0.1)
    rng = np.random.default_rng(2)
    s = np.linalg.norm(tree.vertices - 0.05, axis=1) - 0.55 + rng.normal(0, 0.05, tree.n_vertices)
    s = np.where(np.abs(s) < 0.02, 0.02 * np.sign(s) + (s == 0) * 0.02, s)
    arrays = dict(sdf=s, alpha=rng.normal(0, 0.5, 8 * tree.n_leaves), beta=rng.normal(0, 0.5, 12 * tree.n_leaves),
                  gamma=rng.normal(0, 0.5, tree.n_leaves), deform=rng.normal(0, 0.3, 3 * tree.n_vertices),
                  features=rng.normal(0, 1, 2 * tree.n_vertices))
    return tree, arrays


def _loss(tree, arrays, grad=None):
    x = {k: mi.Float(v.astype(np.float32)) for k, v in arrays.items()}
    if grad:
        dr.enable_grad(x[grad])
    m = tree.extract(x["sdf"], alpha=x["alpha"], beta=x["beta"], gamma=x["gamma"], deform=x["deform"],
                     features=mi.TensorXf(x["features"], shape=(tree.n_vertices, 2)), training=True)
    v = m.vertices
    return (dr.sum(dr.squared_norm(v) * (1 + 0.3 * v.x)) + 3 * dr.mean(m.l_dev)
            + 0.1 * dr.sum(dr.square(m.features.array))), x


@pytest.mark.parametrize("name", NAMES)
def test_octree_gradients_match_finite_differences(name):
    tree, arrays = _grad_setup()
    loss, x = _loss(tree, arrays, name)
    dr.backward(loss)
    g = dr.grad(x[name]).numpy()
    assert np.all(np.isfinite(g))
    if name in ("sdf", "deform", "features"):  # constrained entries get no gradient
        per_vertex = np.abs(g.reshape(tree.n_vertices, -1)).sum(1)
        assert np.all(per_vertex[tree.hanging] == 0)
    assert_gradient_matches_central_differences(lambda a: _loss(tree, a)[0][0], arrays, name, g)


def test_transfer_keeps_a_linear_field_and_the_weights():
    tree, rng = _random_tree(5, max_steps=1)
    n = np.array([0.3, -0.5, 0.8])

    def plane(x):
        return x @ n - 0.1

    alpha = rng.normal(0, 1, 8 * tree.n_leaves).astype(np.float32)
    new, parent = tree.refine(rng.random(tree.n_leaves) < 0.4)
    out = new.transfer(tree, parent, tree.sample(plane), alpha=alpha)
    assert np.allclose(out["sdf"].numpy(), plane(new.vertices), atol=1e-5)
    assert np.array_equal(out["alpha"].numpy().reshape(-1, 8), alpha.reshape(-1, 8)[parent])
    assert out["beta"] is None


def test_bad_input_names_the_argument():
    tree = Octree.uniform(3)
    with pytest.raises(ValueError, match="mask"):
        tree.refine(np.ones(5, bool))
    with pytest.raises(ValueError, match="sdf"):
        tree.extract(np.zeros(7, np.float32))
    with pytest.raises(ValueError, match="alpha"):
        tree.extract(np.zeros(tree.n_vertices, np.float32), alpha=np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="sdf"):
        tree.extract(np.full(tree.n_vertices, np.nan, np.float32))
    # leaves that do not tile the root grid (a checkpoint from elsewhere, a typo)
    fine, _ = tree.refine(np.arange(tree.n_leaves) == 0)
    with pytest.raises(ValueError, match="tile"):
        Octree(3, levels=fine.levels[1:], coords=fine.coords[1:])
    with pytest.raises(ValueError, match="inside a leaf"):
        Octree(3, levels=np.r_[fine.levels, 0], coords=np.r_[fine.coords, [[0, 0, 0]]])
    with pytest.raises(ValueError, match="outside"):
        Octree(3, levels=[0], coords=[[3, 0, 0]])


def test_features_and_qef_on_the_octree():
    """Features interpolate like positions (a linear feature of position is
    reproduced at every output vertex); QEF placement with the box's exact
    gradient puts vertices on its edges, on an unrefined octree exactly as on
    the uniform grid."""
    from mi_flexicubes import sdf as sdfs

    tree, _ = Octree.uniform(10).refine_where(lambda lo, size: lo[:, 2] < 0)
    f, grad = sdfs.get("cube")
    s = f(mi.Point3f(*[mi.Float(x) for x in tree.vertices.T.astype(np.float32)]))
    feat = (tree.vertices @ np.array([[1.0, 0.5], [-2.0, 0.0], [0.3, 1.0]])).astype(np.float32)
    for training in (False, True):
        m = tree.extract(s, features=feat, training=training)
        v = m.numpy()[0]
        want = v @ np.array([[1.0, 0.5], [-2.0, 0.0], [0.3, 1.0]])
        assert m.features.shape == (len(v), 2)
        assert np.allclose(m.features.numpy(), want, atol=1e-4)
    q = tree.extract(s, grad_func=grad)
    vq, fq = q.numpy()
    assert is_closed_manifold(fq)
    assert np.abs(f(mi.Point3f(*[mi.Float(x) for x in vq.T])).numpy()).max() < 0.02
    flat = Octree.uniform(10)
    s0 = f(mi.Point3f(*[mi.Float(x) for x in flat.vertices.T.astype(np.float32)]))
    a = mf.FlexiCubes(10).extract(s0, grad_func=grad).numpy()
    b = flat.extract(s0, grad_func=grad).numpy()
    c = compare_meshes(*a, *b, tol=1e-5)
    assert c["unmatched_a"] == c["unmatched_b"] == c["faces_only_a"] == c["faces_only_b"] == 0, c
    with pytest.raises(ValueError, match="training"):
        tree.extract(s, grad_func=grad, training=True)


def test_sample_takes_numpy_functions_and_the_builtin_sdfs():
    from mi_flexicubes import sdf as sdfs

    tree, _ = Octree.uniform(6).refine_where(lambda lo, size: lo[:, 0] < -1e-9)
    ours = tree.sample(sdfs.torus)  # an mi.Point3f function
    numpy = tree.sample(lambda x: np.sqrt((np.linalg.norm(x[:, :2], axis=1) - 0.5) ** 2 + x[:, 2] ** 2) - 0.2)
    assert ours.numpy().shape == (tree.n_vertices,)
    np.testing.assert_allclose(ours.numpy(), numpy.numpy(), atol=1e-5)
    with pytest.raises(TypeError):
        tree.sample(lambda x, y: x)  # neither: the numpy call's error
