"""EXR image comparison and gradients through rendering."""

import os
import sys

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes import render as R

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "scenes", "mask_view.xml")
REF = os.path.join(ROOT, "tests", "data", "render", "flexicubes_sphere_mask.exr")
#: mean absolute pixel difference allowed against the stored reference
#: (Monte Carlo noise of two independent 256-spp renders is about 2e-3)
TOLERANCE = 0.01


def _render(sdf_offset=0.0, seed=0):
    scene = mi.load_file(SCENE)
    params = mi.traverse(scene)
    if sdf_offset:
        params["object.sdf"] = params["object.sdf"] + sdf_offset
        params.update()
    return np.asarray(mi.render(scene, seed=seed), np.float32)[..., 0]


def image_difference(img, ref):
    return float(np.mean(np.abs(img - ref)))


def test_matches_stored_exr():
    ref = R.read_exr(REF)
    ref = next(iter(ref.values()))
    img = _render(seed=7)
    assert img.shape == ref.shape == (64, 64)
    assert image_difference(img, ref) < TOLERANCE


def test_comparison_fails_for_a_perturbed_shape():
    ref = next(iter(R.read_exr(REF).values()))
    img = _render(sdf_offset=0.05, seed=7)  # a slightly smaller sphere
    assert image_difference(img, ref) > TOLERANCE


def test_mask_gradient_matches_finite_differences():
    """d(sum w * mask) / d sdf at grid vertices next to the silhouette."""
    size, res = 48, 12
    views = R.fibonacci_views(3, 3.2)
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": res, "training": False},
                                           views, size, 40.0, sppp=16))
    params = mi.traverse(scene)
    rng = np.random.default_rng(0)
    w = mi.Float(rng.uniform(0.5, 1.5, size * size).astype(np.float32))
    sdf0 = params["object.sdf"].numpy().copy()

    def loss(sdf, grad=False, spp=512):
        params["object.sdf"] = mi.Float(sdf)
        if grad:
            dr.enable_grad(params["object.sdf"])
        params.update()
        m = R.render_mask(scene, 0, params, spp=spp, spp_grad=64, seed=3)
        return dr.sum(m.array * w) / (size * size)

    L = loss(sdf0, grad=True, spp=16)
    dr.backward(L)
    g = dr.grad(params["object.sdf"]).numpy()
    order = np.argsort(-np.abs(g))[:4]
    assert np.abs(g[order[0]]) > 1e-3
    eps = 0.02
    for i in order:
        hi, lo = sdf0.copy(), sdf0.copy()
        hi[i] += eps
        lo[i] -= eps
        fd = (loss(hi)[0] - loss(lo)[0]) / (2 * eps)
        assert np.sign(fd) == np.sign(g[i])
        assert abs(fd - g[i]) < 0.25 * abs(g[i]), (i, g[i], fd)


def test_mask_gradient_needs_only_the_vertex_buffer_in_params():
    """The fit hands ``mi.render`` a parameter set holding only the vertex
    buffer (the full one grows with the rig); its gradient is the same."""
    views = R.fibonacci_views(12, 3.2)
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 12}, views, 32, 40.0))
    full = mi.traverse(scene)
    only = mi.traverse(scene)
    only.keep(["object.vertex_positions"])
    assert len(only) == 1 and len(full) > 8 * len(views)
    vb = dr.detach(scene.shapes()[0].vertex_positions_buffer())
    dr.enable_grad(vb)
    full["object.vertex_positions"] = vb
    full.update()
    w = mi.Float(np.random.default_rng(1).uniform(0.5, 1.5, 32 * 32).astype(np.float32))
    grads = []
    for params in (full, only):
        m = R.render_mask(scene, 5, params, spp=4, spp_grad=4, seed=2)
        dr.backward(dr.sum(m.array * w))
        grads.append(dr.grad(vb).numpy().copy())
        dr.clear_grad(vb)
    assert np.abs(grads[0]).max() > 1e-3
    np.testing.assert_allclose(grads[1], grads[0], atol=1e-6 * np.abs(grads[0]).max() + 1e-9)


def test_depth_is_differentiable_and_exact():
    views = R.fibonacci_views(2, 3.2)
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 12}, views, 32, 40.0))
    params = mi.traverse(scene)
    shape = scene.shapes()[0]
    vb = dr.detach(shape.vertex_positions_buffer())
    dr.enable_grad(vb)
    params["object.vertex_positions"] = vb
    params.update()
    d_ref, hit_ref = R.render_depth(scene, 1)
    d, hit = R.render_depth(scene, 1, vb)
    assert dr.count(hit)[0] > 50
    np.testing.assert_allclose(d.numpy(), d_ref.numpy(), atol=1e-4)
    # translating the whole surface along the view direction: the summed
    # gradient equals the finite difference of the summed depth
    forward = np.asarray(views[1])[:3, 2]
    dr.backward(dr.sum(d))
    g = dr.grad(vb).numpy().reshape(-1, 3)
    ad = float((g @ forward).sum())
    v0 = dr.detach(vb).numpy().reshape(-1, 3)
    sums = []
    for delta in (1e-3, -1e-3):
        params["object.vertex_positions"] = mi.Float((v0 + delta * forward).ravel().astype(np.float32))
        params.update()
        sums.append(dr.sum(R.render_depth(scene, 1)[0])[0])
    fd = (sums[0] - sums[1]) / 2e-3
    assert ad == pytest.approx(fd, rel=0.02)
    assert ad > 0.9 * dr.count(hit)[0]  # each hit lengthens by at least ~ its cosine


if __name__ == "__main__" and "--regenerate" in sys.argv:
    mf.select_variant("llvm_ad_rgb")
    img = _render(seed=0)
    R.write_exr(REF, {"Y": img}, 64)
    print("wrote", REF)
