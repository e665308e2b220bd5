"""The flexicubes Mitsuba shape plugin."""

import gc
import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes import render as R
from mi_flexicubes import resources

XML = """<scene version="3.0.0">
  <shape type="flexicubes" id="fc">
    <integer name="resolution" value="10"/>
    <point name="bbox_min" x="-2" y="-2" z="-2"/>
    <point name="bbox_max" value="2"/>
    <string name="init" value="{init}"/>
    <bsdf type="diffuse"/>
  </shape>
</scene>"""


def test_loads_from_dict_and_xml():
    s = mi.load_dict({"type": "scene", "obj": {"type": "flexicubes", "resolution": 8, "bsdf": {"type": "diffuse"}}})
    keys = set(mi.traverse(s).keys())
    assert {f"obj.{k}" for k in ("sdf", "alpha", "beta", "gamma", "deform")} <= keys
    shape = s.shapes()[0]
    assert shape.fc.resolution == (8, 8, 8) and shape.vertex_count() >= shape.adapter.vertex_count > 0
    s2 = mi.load_string(XML.format(init="sphere"))
    shape2 = s2.shapes()[0]
    np.testing.assert_allclose(shape2.fc.grid.bbox_min, [-2, -2, -2])
    bb = s2.bbox()
    assert 1.0 < bb.max.x < 1.3  # sphere of radius 0.6 * 2


def test_update_re_extracts_and_rebuilds_the_scene():
    views = R.fibonacci_views(1, 3.2)
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 16}, views, 48, 40.0))
    params = mi.traverse(scene)
    shape = scene.shapes()[0]
    before = (shape.adapter.vertex_count, float(dr.mean(R.render_mask(scene, 0, spp=16).array)[0]))
    params["object.sdf"] = params["object.sdf"] + 0.15  # radius 0.6 -> 0.45
    params.update()
    after = (shape.adapter.vertex_count, float(dr.mean(R.render_mask(scene, 0, spp=16).array)[0]))
    assert after[0] < before[0]
    assert after[1] == pytest.approx(before[1] * (0.45 / 0.6) ** 2, rel=0.1)


def test_init_from_files(tmp_path):
    fc = mf.FlexiCubes(10, bbox=((-2,) * 3, (2,) * 3))
    s = (np.linalg.norm(fc.grid_vertices.numpy().T, axis=1) - 1.5).astype(np.float32)
    np.save(tmp_path / "g.npy", s)
    np.savez(tmp_path / "g.npz", sdf=s)
    for name in ("g.npy", "g.npz"):
        shape = mi.load_string(XML.format(init=tmp_path / name)).shapes()[0]
        np.testing.assert_array_equal(shape.sdf.numpy(), s)
    mesh = resources.demo_mesh()
    scene = mi.load_string(XML.format(init=mesh))
    import trimesh

    ref = trimesh.load(mesh, force="mesh", process=False).bounds
    bb = scene.bbox()
    cell = 0.4
    np.testing.assert_allclose([bb.min.x, bb.min.y, bb.min.z], ref[0], atol=cell)
    np.testing.assert_allclose([bb.max.x, bb.max.y, bb.max.z], ref[1], atol=cell)
    np.save(tmp_path / "bad.npy", s[:-1])
    for bad in ("nope.npy", str(tmp_path / "bad.npy")):
        with pytest.raises(Exception, match="init"):
            mi.load_string(XML.format(init=bad))


#: above the vertex counts of the test below (about 2,000)
CAPACITY = 6000


@pytest.mark.parametrize("octree", [False, True], ids=["grid", "octree"])
def test_no_recompiles_after_warm_up_when_the_topology_changes(octree):
    """Kernel history: after warm-up, new vertex and face counts compile nothing
    (on the grid, and on an octree refined in half of the box) while the
    padded capacity holds them. A capacity that grows does compile again:
    Mitsuba's backward pass of the vertex positions inside a virtual call
    scatters into per-thread copies of the buffer (``ReduceMode.Expand``)
    whose size is a kernel literal, so the capacity is set above the sizes
    this test reaches, and checked."""
    # earlier tests' scenes freed now, not by a collection in the middle of
    # this one (the shapes' registry is part of the virtual calls' kernels)
    gc.collect()
    views = R.fibonacci_views(2, 3.2)
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 20, "capacity": CAPACITY},
                                           views, 32, 40.0))
    if octree:
        shape = scene.shapes()[0]
        shape.refine(shape.cells().leaf_min[:, 0] < 0)
        assert shape.octree.max_level == 1
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.02)
    for k in ("sdf", "deform", "alpha", "beta", "gamma"):
        opt[f"object.{k}"] = params[f"object.{k}"]
    # a random start per run gives a sequence of mesh sizes never seen before,
    # so a size baked into a kernel could not come from an earlier run's disk cache
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    opt["object.sdf"] = opt["object.sdf"] + mi.Float(rng.normal(0, 0.03, dr.width(opt["object.sdf"])))
    params.update(opt)
    target = 0.5
    shape = scene.shapes()[0]
    counts, misses = [], []
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for it in range(8):
            dr.kernel_history()
            m = R.render_mask(scene, it % 2, params, spp=2, seed=it)
            loss = dr.mean(dr.abs(m.array - target)) + dr.sum(shape.result.l_dev) / dr.opaque(
                mi.Float, dr.width(shape.result.l_dev))
            dr.backward(loss)
            opt.step()
            params.update(opt)
            h = dr.kernel_history()
            misses.append(sum(1 for k in h if k.get("cache_hit", 1) == 0))
            counts.append(shape.adapter.vertex_count)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    # three warm-up steps compile what a step needs (both sensors, the
    # optimiser's first steps); afterwards the topology keeps changing
    assert len(set(counts[3:])) > 1, counts
    assert shape.adapter.capacity == CAPACITY, (shape.adapter.capacity, counts)
    assert misses[3:] == [0] * 5, misses


def test_closed_sdf_keeps_a_users_surface_closed_at_the_box(tmp_path):
    """``shape.closed_sdf`` in a Mitsuba user's loop: a start that crosses the
    box (a square prism along z) extracts an open surface; after one Adam
    step with the SDF passed through ``closed_sdf`` the surface is closed,
    on the grid and on a refined octree; without it, it stays open."""
    from helpers import is_closed_manifold
    from mi_flexicubes.grid import Grid
    from mi_flexicubes.shape import BOX_FACE_SDF

    p = Grid.create(16).vertex_positions_numpy()
    np.save(tmp_path / "prism.npy", (np.max(np.abs(p[:, :2]), axis=1) - 0.5).astype(np.float32))
    views = R.fibonacci_views(2, 3.2)
    for refine, close in ((False, False), (False, True), (True, True)):
        scene = mi.load_dict(R.mask_scene_dict(
            {"type": "flexicubes", "resolution": 16, "init": str(tmp_path / "prism.npy")}, views, 32, 40.0))
        shape = scene.shapes()[0]
        if refine:
            shape.refine(shape.cells().leaf_min[:, 2] < -0.5)
        params = mi.traverse(scene)
        opt = mi.ad.Adam(lr=0.01)
        opt["object.sdf"] = params["object.sdf"]
        params.update(opt)
        assert not is_closed_manifold(shape.result.numpy()[1])
        img = mi.render(scene, params, sensor=0, spp=2, seed=0)
        dr.backward(dr.mean(dr.abs(img - 0.5)))
        opt.step()
        if close:
            opt["object.sdf"] = shape.closed_sdf(opt["object.sdf"])
        params.update(opt)
        assert is_closed_manifold(shape.result.numpy()[1]) == close, (refine, close)
        if close:
            v = shape.cells().vertices
            face = np.any((v <= v.min(0) + 1e-6) | (v >= v.max(0) - 1e-6), axis=1)
            sdf = opt["object.sdf"].numpy()
            assert np.all(sdf[face] >= BOX_FACE_SDF) and np.any(sdf[~face] < 0)
    for bad in (mi.Float(1, 2, 3), np.zeros(3, np.float32)):
        with pytest.raises(ValueError, match="closed_sdf: sdf has 3 values"):
            shape.closed_sdf(bad)
    n = dr.width(shape.sdf)
    assert np.all(shape.closed_sdf(-np.ones(n, np.float32)).numpy()[face] == BOX_FACE_SDF)
