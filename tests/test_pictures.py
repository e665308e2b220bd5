"""Pictures of meshes and runs: shaded renders, wireframes, a run's renders,
evolution and losses, and `mi-flexicubes render`."""

import os

import numpy as np
import pytest
from PIL import Image

from mi_flexicubes import pictures as P
from mi_flexicubes import resources
from mi_flexicubes.mesh import read_mesh
from mi_flexicubes.cli import main
from mi_flexicubes.fit import EVOLUTION_FRAMES, PICTURE_SIZE, FitConfig, fit

BG = np.array(P.BACKGROUND, np.uint8)


def png(path):
    return np.asarray(Image.open(path).convert("RGB"))


def colours(img):
    return len(np.unique(img.reshape(-1, 3), axis=0))


def covered(img):
    """Share of pixels that are not the background."""
    return float(np.mean(np.any(img != BG, axis=-1)))


@pytest.fixture(scope="module")
def spot():
    v, f = read_mesh(resources.demo_mesh())
    return P.normalize(v), f


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pictures") / "run"
    cfg = FitConfig(res=12, iters=20, views=3, image_size=32, batch=2, spp=2, snapshot_every=5)
    report = fit(resources.demo_mesh(), str(out), cfg, progress=False)
    return out, report


def test_shaded_render_is_an_object(spot):
    v, f = spot
    img = P.shaded(v, f, P.default_camera(), size=96)
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert colours(img) > 40  # shading, not a flat mask
    assert 0.1 < covered(img) < 0.8
    normals = P.shaded(v, f, P.default_camera(), size=96, mode="normals")
    assert colours(normals) > 100
    with pytest.raises(ValueError, match="mode"):
        P.shaded(v, f, P.default_camera(), size=16, mode="x")


def test_wireframe_adds_edge_pixels(spot):
    v, f = spot
    plain = P.shaded(v, f, P.default_camera(), size=128)
    wire = P.shaded(v, f, P.default_camera(), size=128, wireframe=True)
    changed = np.any(plain != wire, axis=-1)
    on_object = np.any(plain != BG, axis=-1)
    assert changed.sum() > 0.1 * on_object.sum()  # thousands of triangles leave their edges
    # the wireframe darkens the surface along edges, and only there
    assert (wire.astype(int).sum(-1) <= plain.astype(int).sum(-1) + 3).all()


def test_wireframe_hides_occluded_edges():
    """A triangle behind a square adds no wire pixels; in front of it, it does."""
    square = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    tri = np.array([[-0.3, -0.3, 0], [0.3, -0.3, 0], [0, 0.3, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    cam = P.orbit_camera(0.0, 0.0, 4.0)  # on +z, looking at the square
    alone = P.shaded(square, faces[:2], cam, size=64, wireframe=True)
    behind = P.shaded(np.concatenate([square, tri - [0, 0, 0.5]]), faces, cam, size=64, wireframe=True)
    front = P.shaded(np.concatenate([square, tri + [0, 0, 0.5]]), faces, cam, size=64, wireframe=True)
    assert np.array_equal(alone, behind)
    assert np.any(alone != front, axis=-1).sum() > 30


def test_projection_matches_the_renders(spot):
    """The surface points the pixel-centre rays hit project back onto those
    pixel centres, at the rendered depth (the wireframe's projection and
    the renders share one camera convention)."""
    v, f = spot
    cam = P.default_camera()
    depth, hit = P.depth_image(v, f, cam, P.DEFAULT_FOV, 64)
    o, d = P._camera_rays(cam, P.DEFAULT_FOV, 64)
    pts = o + d * depth.reshape(-1, 1)
    uv, dist = P.project(pts[hit.ravel()], cam, P.DEFAULT_FOV, 64)
    yy, xx = np.nonzero(hit)
    assert hit.mean() > 0.1
    np.testing.assert_allclose(uv, np.stack([xx + 0.5, yy + 0.5], 1), atol=1e-3)
    np.testing.assert_allclose(dist, depth[hit], rtol=1e-4)


def test_run_renders(run):
    out, report = run
    files = sorted(os.listdir(out / "renders"))
    assert files == [f"view_{i:03d}.png" for i in range(3)]
    for name in files:
        img = png(out / "renders" / name)
        size = PICTURE_SIZE  # at least this tall whatever the fit's image size (32 here)
        assert img.shape == (size, 4 * size + 3 * 2, 3)
        panels = [img[:, k * (size + 2):k * (size + 2) + size] for k in range(4)]
        for p in panels:
            assert colours(p) > 20
        assert 0.05 < covered(panels[0]) < 0.8 and 0.05 < covered(panels[1]) < 0.8
        diff = panels[2].reshape(-1, 3)
        assert np.any(np.all(diff == P.MISSING, 1)) or np.any(np.all(diff == P.EXTRA, 1))
        assert colours(panels[3]) > 50  # a colour map, not a mask


def test_run_evolution_and_losses(run):
    out, _ = run
    snaps = P.snapshot_meshes(str(out))
    assert [i for i, _ in snaps] == [0, 5, 10, 15]
    frames = min(EVOLUTION_FRAMES, len(snaps) + 1)  # the snapshots and the final mesh
    img = png(out / "evolution.png")
    cols = P._columns(frames)
    rows = -(-frames // cols)
    size = 256
    assert img.shape == (rows * size + (rows - 1) * 2, cols * size + (cols - 1) * 2, 3)
    found = 0
    for r in range(rows):
        for c in range(cols):
            cell = img[r * (size + 2):r * (size + 2) + size, c * (size + 2):c * (size + 2) + size]
            if not np.any(np.all(cell == BG, -1)):
                continue  # an empty cell of the grid
            found += 1
            corner = cell[:24, :120]
            assert np.any(np.all(corner == 0, -1)) and np.any(corner.min(-1) > 200), "label"
            assert colours(cell) > 30 and 0.03 < covered(cell) < 0.8
    assert found == frames
    loss = png(out / "losses.png")
    assert loss.shape == (420, 720, 3) and colours(loss) > 10


def test_losses_plot_from_array():
    hist = np.array([[i, 1.0 / (i + 1), 0.1, 0.0, 1e-3 * (i + 1)] for i in range(50)])
    img = P.losses_plot(hist, ["iteration", "a", "b", "zero", "c"])
    assert img.shape == (420, 720, 3)
    assert colours(img) > 5
    assert P.losses_plot(np.zeros((0, 3))).shape == (420, 720, 3)


def test_render_command(run, tmp_path, capsys):
    out, _ = run
    a = tmp_path / "run.png"
    assert main(["render", str(out), "--out", str(a), "--wireframe", "--size", "96"]) == 0
    img = png(a)
    assert img.shape == (96, 96, 3) and covered(img) > 0.03
    b = tmp_path / "spot.png"
    assert main(["render", resources.demo_mesh(), "--out", str(b), "--turntable", "3", "--size", "64"]) == 0
    img = png(b)
    assert img.shape == (64, 3 * 64 + 2 * 2, 3)
    views = [img[:, k * 66:k * 66 + 64] for k in range(3)]
    assert all(covered(p) > 0.1 for p in views) and not np.array_equal(views[0], views[1])
    capsys.readouterr()
    assert main(["render", str(tmp_path / "nothing.ply"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "PATH" in err and "nothing.ply" in err
    assert main(["render", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "mesh.ply" in capsys.readouterr().err
    assert main(["render", resources.demo_mesh(), "--out", str(tmp_path / "x.png"), "--size", "3"]) == 2
    assert not (tmp_path / "x.png").exists()
