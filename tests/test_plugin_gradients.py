"""The plugin in a Mitsuba user's own loop: every usual pattern of renders
and backward passes gives the parameters the same gradient."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from mi_flexicubes import render as R
from mi_flexicubes import shape as S

VIEWS = R.fibonacci_views(4, 3.2)
TARGET = 0.3


def _scene():
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 12}, VIEWS, 24, 40.0))
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.01)
    for k in ("sdf", "deform", "alpha"):
        opt[f"object.{k}"] = params[f"object.{k}"]
    params.update(opt)
    return scene, params, opt


def _view_loss(scene, params, i, seed=None):
    img = mi.render(scene, params, sensor=i, spp=4, seed=i if seed is None else seed)
    return dr.mean(dr.square(img - TARGET))


def _grads(opt):
    return {k: dr.grad(opt[f"object.{k}"]).numpy() for k in ("sdf", "deform", "alpha")}


def per_view_backward():
    scene, params, opt = _scene()
    for i in range(len(VIEWS)):
        dr.backward(_view_loss(scene, params, i))
    return _grads(opt)


def summed_loss():
    scene, params, opt = _scene()
    dr.backward(sum((_view_loss(scene, params, i) for i in range(len(VIEWS))), mi.Float(0)))
    return _grads(opt)


def renders_first_then_backward_each():
    scene, params, opt = _scene()
    losses = [_view_loss(scene, params, i) for i in range(len(VIEWS))]
    for loss in losses:
        dr.backward(loss)
    return _grads(opt)


def _close(a, b):
    for k in a:
        scale = np.linalg.norm(b[k])
        assert scale > 0, k
        assert np.linalg.norm(a[k] - b[k]) <= 1e-4 * scale, (k, np.linalg.norm(a[k] - b[k]) / scale)


def test_per_view_backward_equals_the_summed_loss():
    ref = summed_loss()
    _close(per_view_backward(), ref)
    _close(renders_first_then_backward_each(), ref)


def test_re_arming_is_what_makes_per_view_backward_correct(monkeypatch):
    """With the buffer not re-armed after a backward pass, the second view's
    gradient stops at the vertex buffer: only view 0 reaches the parameters."""
    ref = summed_loss()
    arm = S._Link.arm

    def arm_once(self, write=True):
        if not getattr(self, "armed_once", False):
            self.armed_once = True
            return arm(self, write)
        return None

    monkeypatch.setattr(S._Link, "arm", arm_once)
    broken = per_view_backward()
    scene, params, opt = _scene()
    dr.backward(_view_loss(scene, params, 0))
    view0 = _grads(opt)
    assert np.allclose(broken["sdf"], view0["sdf"], rtol=1e-5, atol=1e-7)
    assert np.linalg.norm(broken["sdf"] - ref["sdf"]) > 0.1 * np.linalg.norm(ref["sdf"])


def test_two_renders_of_one_view_count_twice():
    scene, params, opt = _scene()
    dr.backward(_view_loss(scene, params, 1))
    once = _grads(opt)["sdf"]
    scene, params, opt = _scene()
    dr.backward(_view_loss(scene, params, 1) + _view_loss(scene, params, 1))
    twice = _grads(opt)["sdf"]
    assert np.allclose(twice, 2 * once, rtol=1e-4, atol=1e-7)


def _vertex_loss(v, l_dev):
    return dr.sum(dr.squared_norm(v) * (1 + 0.3 * v.x)) + 3 * dr.mean(l_dev)


def _weighted_view_loss_differences(scene_dict, spp_fd, seed, count=3, eps=0.02):
    """For one view of ``scene_dict``'s scene and the loss ``sum(w * image)``
    (``w`` random per pixel): ``(index, gradient, central difference)`` at the
    ``count`` largest SDF gradient entries (differences rendered at ``spp_fd``)."""
    scene = mi.load_dict(scene_dict)
    size = scene.sensors()[0].film().crop_size()[0]
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.01)
    opt["object.sdf"] = params["object.sdf"]
    params.update(opt)
    w = mi.Float(np.random.default_rng(seed).uniform(0.5, 1.5, size * size).astype(np.float32))

    def loss(spp):
        return dr.sum(mi.render(scene, params, sensor=0, spp=spp, spp_grad=64, seed=3).array * w) / size ** 2

    dr.backward(loss(16))
    g = dr.grad(opt["object.sdf"]).numpy()
    s0 = np.asarray(dr.detach(opt["object.sdf"]).numpy()).copy()
    out = []
    for i in np.argsort(-np.abs(g))[:count]:
        vals = []
        for d in (eps, -eps):
            s = s0.copy()
            s[i] += d
            params["object.sdf"] = mi.Float(s)
            params.update()
            vals.append(float(loss(spp_fd)[0]))
        out.append((i, g[i], (vals[0] - vals[1]) / (2 * eps)))
    return out


def test_mask_gradient_at_the_sdf_equals_central_differences():
    """One view's mask loss (1 - the render): the SDF gradient equals central
    differences of renders at a high sample count (the whole chain: the
    render's silhouette term, the re-armed buffer, the extraction)."""
    d = R.mask_scene_dict({"type": "flexicubes", "resolution": 12}, R.fibonacci_views(1, 3.2), 48, 40.0, sppp=16)
    for i, g, fd in _weighted_view_loss_differences(d, spp_fd=512, seed=0):
        assert abs(fd - g) < 0.25 * abs(g), (i, g, fd)


def test_shaded_gradient_at_the_sdf_equals_central_differences():
    """The shaded template (a grey diffuse object under a directional light
    and an ambient term, ``shaded_integrator``): on a sphere, which shadows
    no part of itself, the SDF gradient equals central differences."""
    d = R.shaded_scene_dict({"type": "flexicubes", "resolution": 12}, R.fibonacci_views(1, 3.2), 40, 40.0)
    for i, g, fd in _weighted_view_loss_differences(d, spp_fd=1024, seed=1):
        assert np.sign(fd) == np.sign(g) and abs(fd - g) < 0.35 * abs(fd), (i, g, fd)


def test_gradient_through_the_shape_equals_central_differences():
    """A loss on ``differentiable_vertices`` and ``l_dev`` (read per pass):
    the gradient at the SDF equals central differences of re-extractions."""
    scene, params, opt = _scene()
    shape = scene.shapes()[0]
    s = np.asarray(opt["object.sdf"].numpy())
    opt["object.sdf"] = mi.Float(np.where(np.abs(s) < 0.02, np.where(s < 0, -0.02, 0.02), s))  # no flips under FD
    params.update(opt)
    for _ in range(2):  # two passes: the second one runs on the re-armed outputs
        dr.backward(_vertex_loss(shape.differentiable_vertices(), shape.l_dev))
    g = dr.grad(opt["object.sdf"]).numpy() / 2
    s0 = np.asarray(dr.detach(opt["object.sdf"]).numpy(), np.float64)

    def loss_at(s):
        params["object.sdf"] = mi.Float(s.astype(np.float32))
        params.update()
        return float(_vertex_loss(shape.result.vertices, shape.result.l_dev)[0])

    eps = 1e-3
    for i in np.argsort(-np.abs(g))[:5]:
        hi, lo = s0.copy(), s0.copy()
        hi[i] += eps
        lo[i] -= eps
        fd = (loss_at(hi) - loss_at(lo)) / (2 * eps)
        assert abs(g[i] - fd) <= 0.02 * abs(fd) + 2e-3, (i, g[i], fd)


def test_a_stale_extraction_does_not_overwrite_the_current_buffer():
    scene, params, opt = _scene()
    shape = scene.shapes()[0]
    old = dr.sum(shape.differentiable_vertices().x)
    opt["object.sdf"] = opt["object.sdf"] + 0.05
    params.update(opt)
    current = shape.vertex_buffer()
    dr.backward(old)  # re-arms the old extraction only
    assert shape.vertex_buffer() is current
    assert mi.traverse(shape)["vertex_positions"].index == current.index
    dr.backward(_view_loss(scene, params, 0))
    assert np.abs(dr.grad(opt["object.sdf"]).numpy()).max() > 0


@pytest.mark.parametrize("order", ["import-first", "variant-first"])
def test_registration_does_not_depend_on_import_order(order, tmp_path):
    import subprocess
    import sys

    code = {"import-first": "import mi_flexicubes\nimport mitsuba as mi\nmi.set_variant('llvm_ad_rgb')\n",
            "variant-first": "import mitsuba as mi\nmi.set_variant('llvm_ad_rgb')\nimport mi_flexicubes\n"}[order]
    code += ("mi.set_variant('scalar_rgb')\nmi.set_variant('llvm_ad_mono')\n"
             "s = mi.load_dict({'type': 'scene', 'o': {'type': 'flexicubes', 'resolution': 4}})\n"
             "mi.set_variant('llvm_ad_rgb')\n"
             "s = mi.load_dict({'type': 'scene', 'o': {'type': 'flexicubes', 'resolution': 4}})\n"
             "print('OK', len(s.shapes()))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("OK 1")


def test_the_mitsuba_page_runs(tmp_path, monkeypatch):
    """docs/mitsuba.md's code: the loading example and the loop, as written
    (two iterations, with references rendered from the scene itself)."""
    import os
    import re

    page = open(os.path.join(os.path.dirname(os.path.dirname(__file__)), "docs", "mitsuba.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", page, re.S)
    xml = re.findall(r"```xml\n(.*?)```", page, re.S)[0]
    monkeypatch.chdir(tmp_path)
    env = {}
    exec(compile(blocks[0], "mitsuba.md", "exec"), env)
    env["references"] = [mi.render(env["scene"], spp=4) * 0.0 + 0.5]
    env["iterations"] = 2
    exec(compile(blocks[1], "mitsuba.md", "exec"), env)
    g = env["opt"]["object.sdf"]
    assert dr.width(g) == 65 ** 3 and env["shape"].result.num_faces > 0
    env.update(i=0, it=0)
    exec(compile(blocks[2], "mitsuba.md", "exec"), env)
    assert dr.width(env["depth"]) == 128 * 128
    s = mi.load_string(f'<scene version="3.0.0">{xml}</scene>')
    assert s.shapes()[0].fc.resolution == (64, 64, 64)


def test_extractions_are_released():
    """Each extraction's private graph is freed once a newer one replaces it
    (and all of them with the scene): nothing holds them in a cycle."""
    import gc

    def live():
        gc.collect()
        return sum(isinstance(o, S._Link) for o in gc.get_objects())

    before = live()
    scene, params, opt = _scene()
    for it in range(6):
        for i in range(2):
            dr.backward(_view_loss(scene, params, i, seed=it))
        opt.step()
        params.update(opt)
    assert live() - before <= 2
    del scene, params, opt
    assert live() == before


def test_a_grid_too_large_for_the_machine_is_refused_before_allocating():
    with pytest.raises(Exception, match=r"resolution: .* needs about [0-9.]+ GiB, more than"):
        mi.load_dict({"type": "scene", "o": {"type": "flexicubes", "resolution": 700}})
    with pytest.raises(Exception, match="resolution: a 800x800x800 grid needs"):
        mi.load_dict({"type": "scene", "o": {"type": "flexicubes", "resolution": 800}})


def test_forward_mode_agrees_with_backward_mode():
    """A tangent of the SDF pushed forward through the shape gives the
    directional derivative that the backward gradient predicts."""
    scene, params, opt = _scene()
    shape = scene.shapes()[0]
    dr.backward(_vertex_loss(shape.differentiable_vertices(), shape.l_dev))
    g = dr.grad(opt["object.sdf"]).numpy()
    direction = np.random.default_rng(3).normal(size=len(g)).astype(np.float32)
    for k in ("deform", "alpha"):  # their backward gradients would count as tangents too
        dr.clear_grad(opt[f"object.{k}"])
    dr.set_grad(opt["object.sdf"], mi.Float(direction))
    loss = _vertex_loss(shape.differentiable_vertices(), shape.l_dev)
    dr.forward_to(loss)
    assert float(dr.grad(loss)[0]) == pytest.approx(float(np.dot(g, direction)), rel=1e-3)
