"""The appearance fitted with the shape (mi_flexicubes.recon.appearance):
the colour field's interpolation and gradient, the photos' decoding, a
Mitsuba user's own loop with a coloured FlexiCubes shape, and fits with
--color from a coloured mesh and from a folder of RGBA photos."""

import json
import os

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from mi_flexicubes import FlexiCubes
from mi_flexicubes import render as R
from mi_flexicubes.recon.appearance import ColorField, composite, linear_to_srgb, psnr, srgb_to_linear
from mi_flexicubes.recon.cameras import OPENGL_TO_MITSUBA, Camera
from mi_flexicubes.recon.config import FitConfig, RunError, validate, ConfigError


def _logistic(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_the_colour_field_is_trilinear_in_the_logistic_of_its_values():
    fc = FlexiCubes(4)
    g = fc.grid
    rng = np.random.default_rng(0)
    raw = rng.normal(size=3 * g.n_vertices).astype(np.float32)
    field = ColorField(g, raw)
    verts = np.asarray(fc.grid_vertices.numpy()).reshape(-1, 3) if hasattr(fc.grid_vertices, "numpy") else None
    # at the grid's vertices: the logistic of the vertex's own values
    idx = rng.choice(g.n_vertices, 20, replace=False)
    strides = np.asarray(g.vertex_strides)
    shape = np.asarray(g.vertex_shape)
    ijk = np.stack([(idx // strides[a]) % shape[a] for a in range(3)], 1)
    x = g.bbox_min + ijk * g.cell
    got = field.vertex_colors(x)
    assert np.allclose(got, _logistic(raw.reshape(-1, 3)[idx]), atol=1e-5)
    # between two vertices along an axis: the mean of their colours
    a = idx[0] if ijk[0, 0] < shape[0] - 1 else idx[1]
    ia = np.array([(a // strides[k]) % shape[k] for k in range(3)])
    mid = g.bbox_min + (ia + [0.5, 0, 0]) * g.cell
    want = 0.5 * (_logistic(raw.reshape(-1, 3)[a]) + _logistic(raw.reshape(-1, 3)[a + strides[0]]))
    assert np.allclose(field.vertex_colors(mid[None])[0], want, atol=1e-5)
    assert verts is None or verts.shape[1] == 3


def test_the_colour_gradient_matches_finite_differences():
    g = FlexiCubes(3).grid
    rng = np.random.default_rng(1)
    raw0 = rng.normal(size=3 * g.n_vertices).astype(np.float64)
    pts = rng.uniform(-0.9, 0.9, size=(30, 3))
    wts = rng.normal(size=(30, 3))

    def loss(raw, grad=False):
        r = mi.Float(raw)
        if grad:
            dr.enable_grad(r)
        c = ColorField(g).colors(mi.Point3f(*[mi.Float(pts[:, a]) for a in range(3)]), r)
        out = sum(dr.sum(c[a] * mi.Float(wts[:, a])) for a in range(3))
        if grad:
            dr.backward(out)
            return np.asarray(dr.grad(r).numpy())
        return float(out[0])

    gr = loss(raw0, grad=True)
    assert np.abs(gr).max() > 0
    for k in rng.choice(len(raw0), 8, replace=False):
        e = np.zeros_like(raw0)
        e[k] = 1e-2
        fd = (loss(raw0 + e) - loss(raw0 - e)) / 2e-2
        assert fd == pytest.approx(gr[k], rel=2e-2, abs=1e-4)


def test_srgb_round_trip_composite_and_psnr():
    x = np.linspace(0, 1, 101, dtype=np.float32)
    assert np.allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-5)
    assert srgb_to_linear(np.float32(0.5)) == pytest.approx(0.214, abs=1e-3)
    rgb = np.full((4, 4, 3), 0.2, np.float32)
    m = np.zeros((4, 4), np.float32)
    m[:2] = 1.0
    c = composite(rgb, m)
    assert np.allclose(c[:2], 0.2) and np.allclose(c[2:], 1.0)
    assert psnr(c, c) == float("inf")
    noisy = srgb_to_linear(np.clip(linear_to_srgb(c) + 0.1, 0, 1))
    # an error of 0.1 on the object's half (the white half stays white): MSE 0.005
    assert psnr(noisy, c) == pytest.approx(10 * np.log10(1 / 0.005), abs=0.01)


def test_colour_options_are_checked():
    with pytest.raises(ConfigError, match="^color: "):
        validate(FitConfig(color=True, refine_at=(5,), iters=10))
    with pytest.raises(ConfigError, match="^w_rgb: "):
        validate(FitConfig(w_rgb=-1.0, color=True))
    for name in ("w_rgb", "lr_color"):  # set without --color: said, not ignored
        with pytest.raises(ConfigError, match=f"^{name}: acts only with color"):
            validate(FitConfig(**{name: 0.5}))


# -- a Mitsuba user's own loop ------------------------------------------------------

def test_a_mitsuba_users_loop_fits_the_colour_of_a_flexicubes_shape():
    """mi.load_dict with the plugin and the colour BSDF, mi.traverse,
    mi.render per sensor, dr.backward, mi.ad.Adam: the colour field learns
    the colour of a reference sphere, and its loss falls."""
    cams = [Camera(T, 40.0, 32, 32) for T in R.fibonacci_views(4, 4.0)]
    ref_color = np.array([0.8, 0.3, 0.1], np.float32)
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    ref = mi.load_dict(R.mask_scene_dict(R.mesh_shape(s.vertices, s.faces, np.tile(ref_color, (len(s.vertices), 1))),
                                         cams, color=True))
    integrator = mi.load_dict(R.color_integrator())
    photos = [R.render_color(ref, i, integrator, spp=64, seed=i) for i in range(len(cams))]

    cameras = cams
    scene = mi.load_dict(R.mask_scene_dict({"type": "flexicubes", "resolution": 8}, cameras, color=True))
    shape = scene.shapes()[0]
    field = ColorField(shape.fc.grid)
    field.write(shape)  # the attribute must exist before the first render
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.1)
    opt["color"] = field.raw
    losses = []
    for it in range(25):  # the loop of docs/mitsuba.md, "Colour in your own loop"
        params.update(opt)
        field.write(shape, opt["color"])
        loss = 0
        for i in range(len(cameras)):
            img = R.render_color(scene, i, integrator, params, spp=4, seed=it * len(cameras) + i)
            loss += dr.mean(dr.abs(img.array - photos[i].array)) / len(cameras)
        dr.backward(loss)
        opt.step()
        losses.append(float(loss[0]))
    field.raw = opt["color"]
    v = shape.result.numpy()[0]
    got = field.vertex_colors(v).mean(0)
    assert losses[-1] < 0.6 * losses[0], losses
    # the mean colour on the surface moved from grey 0.5 towards the reference's
    assert np.abs(got - ref_color).sum() < 0.6 * np.abs(0.5 - ref_color).sum(), got


# -- fits with --color -----------------------------------------------------------

def _colored_ball(path):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.8)
    s.vertices[:, 1] *= 0.7
    x = s.vertices
    c = np.stack([0.5 + 0.45 * np.sin(3 * x[:, 0]), 0.5 + 0.45 * np.cos(2 * x[:, 1]), 0.3 + 0 * x[:, 2]], 1)
    s.visual.vertex_colors = np.round(np.clip(c, 0, 1) * 255).astype(np.uint8)
    s.export(str(path))
    return s, c


@pytest.fixture(scope="module")
def ball_fit(tmp_path_factory):
    from mi_flexicubes.fit import fit

    d = tmp_path_factory.mktemp("color")
    s, c = _colored_ball(d / "ball.ply")
    cfg = FitConfig(res=16, iters=80, views=8, image_size=48, batch=4, color=True, holdout=4, snapshot_every=0)
    rep = fit(str(d / "ball.ply"), str(d / "run"), cfg, progress=False)
    return d, s, c, rep


def test_a_colour_fit_writes_a_coloured_mesh_close_to_the_reference(ball_fit):
    import trimesh

    d, s, c, rep = ball_fit
    assert rep["psnr"] > 20 and rep["heldout_psnr"] > 20, rep
    assert rep["mask_iou"] > 0.9
    m = trimesh.load(str(d / "run" / "mesh.ply"), process=False)
    assert m.visual.kind == "vertex"
    got = np.asarray(m.visual.vertex_colors)[:, :3] / 255.0
    # each fitted vertex's colour against the reference's nearest vertex
    _, near = trimesh.proximity.ProximityQuery(s).vertex(m.vertices)
    err = np.abs(got - c[near]).mean()
    grey = np.abs(0.5 - c[near]).mean()
    assert err < 0.5 * grey, (err, grey)
    for i in rep["heldout_views"]:
        assert os.path.isfile(d / "run" / "renders" / f"rgb_{i:03d}.png")
    assert "rgb" in rep["history_columns"] and rep["final_losses"]["rgb"] > 0
    assert rep["inputs"] == {"views": 8, "training_views": 6, "depth": True, "color": True}


def test_a_colour_fit_resumes(ball_fit, tmp_path):
    """An interrupted colour fit takes up its colour field and its Adam
    state from the checkpoint."""
    from mi_flexicubes.fit import fit

    d, _, _, _ = ball_fit
    cfg = FitConfig(res=16, iters=12, views=8, image_size=32, batch=2, color=True, snapshot_every=0,
                    checkpoint_every=6)
    with pytest.raises(KeyboardInterrupt):
        fit(str(d / "ball.ply"), str(tmp_path / "a"), cfg, progress=False, stop_after=6)
    ck = np.load(tmp_path / "a" / "checkpoint.npz")
    assert "p_color" in ck.files and "m_color" in ck.files and np.abs(ck["p_color"]).max() > 0
    rep = fit(str(d / "ball.ply"), str(tmp_path / "a"), cfg, progress=False, resume=True)
    h = np.loadtxt(tmp_path / "a" / "losses.csv", delimiter=",", skiprows=1)
    assert len(h) == 12 and rep["psnr"] > 12


def test_colour_needs_a_coloured_reference(tmp_path):
    import trimesh

    from mi_flexicubes.fit import fit

    trimesh.creation.icosphere(subdivisions=2, radius=0.8).export(str(tmp_path / "plain.ply"))
    with pytest.raises(RunError, match="^color: .*no vertex colours"):
        fit(str(tmp_path / "plain.ply"), str(tmp_path / "run"), FitConfig(res=8, iters=2, color=True),
            progress=False)
    assert not os.path.exists(tmp_path / "run" / "run.json")


def test_colour_from_a_folder_of_rgba_photos(tmp_path):
    """A transforms.json folder of sRGB RGBA photos (rendered from a
    coloured mesh): --color fits them; the photos' colour comes back."""
    from PIL import Image

    from mi_flexicubes.fit import fit
    from mi_flexicubes.recon.references import render_references

    s, c = _colored_ball(tmp_path / "ball.ply")
    cams = [Camera(T, 40.0, 40, 40) for T in R.fibonacci_views(8, 4.0)]
    masks, _, photos = render_references(s.vertices, s.faces, cams, out_dir=str(tmp_path / "refs"), spp=16,
                                         colors=srgb_to_linear(c))
    (tmp_path / "data").mkdir()
    frames = []
    for i, (cam, m, p) in enumerate(zip(cams, masks, photos)):
        # the photo behind the mask is the object's: un-composite from white
        rgb = np.where(m[..., None] > 1e-3, (p - (1 - m[..., None])) / np.maximum(m[..., None], 1e-3), 0)
        a = np.concatenate([linear_to_srgb(rgb), m[..., None]], -1)
        Image.fromarray(np.round(np.clip(a, 0, 1) * 255).astype(np.uint8)).save(tmp_path / "data" / f"r_{i}.png")
        frames.append({"file_path": f"r_{i}.png",
                       "transform_matrix": (np.asarray(cam.to_world) @ OPENGL_TO_MITSUBA).tolist()})
    (tmp_path / "data" / "transforms.json").write_text(json.dumps(
        {"camera_angle_x": float(np.radians(40.0)), "frames": frames}))
    cfg = FitConfig(res=16, iters=50, image_size=40, batch=4, color=True, holdout=4, snapshot_every=0)
    rep = fit(str(tmp_path / "data"), str(tmp_path / "run"), cfg, progress=False)
    assert rep["mask_iou"] > 0.85 and rep["heldout_psnr"] > 18, rep
    import trimesh

    m = trimesh.load(str(tmp_path / "run" / "mesh.ply"), process=False)
    got = np.asarray(m.visual.vertex_colors)[:, :3].mean(0) / 255.0
    assert np.abs(got - c.mean(0)).max() < 0.12, (got, c.mean(0))


def test_colour_needs_photos(tmp_path):
    """A cameras.json folder lists masks only: --color says so."""
    from mi_flexicubes.fit import fit

    cams = [Camera(T, 40.0, 16, 16) for T in R.fibonacci_views(3, 4.0)]
    views = []
    for i, cam in enumerate(cams):
        m = np.zeros((16, 16), np.float32)
        m[4:12, 4:12] = 1
        R.write_exr(str(tmp_path / f"m{i}.exr"), {"Y": m}, m.shape)
        views.append({"mask": f"m{i}.exr", "to_world": np.asarray(cam.to_world).tolist()})
    (tmp_path / "cameras.json").write_text(json.dumps({"fov": 40.0, "views": views}))
    with pytest.raises(RunError, match="^color: .*no photo"):
        fit(str(tmp_path), str(tmp_path / "run"), FitConfig(res=8, iters=2, color=True), progress=False)
