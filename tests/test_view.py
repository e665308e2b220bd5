"""`mi-flexicubes view`: the scene of a mesh, a tet mesh and a run folder, the
command's errors, and the static page rendered in headless Chromium."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest
import trimesh

from mi_flexicubes import view
from mi_flexicubes.cli import main


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A small run of `fit` (a few seconds): mesh, views.json, run.json, snapshots."""
    from mi_flexicubes import resources
    from mi_flexicubes.fit import fit
    from mi_flexicubes.recon.config import FitConfig

    out = str(tmp_path_factory.mktemp("view") / "run")
    fit(resources.demo_mesh(), out, FitConfig(res=12, iters=20, views=3, image_size=32, batch=2, spp=2,
                                              snapshot_every=10, tets=True), progress=False)
    return out


@pytest.fixture
def sphere(tmp_path):
    path = str(tmp_path / "sphere.ply")
    trimesh.creation.icosphere(subdivisions=2, radius=0.8).export(path)
    return path


def _visible(nodes):
    return {n.name for n in nodes if n.visible}


def test_mesh_scene_and_modes(sphere):
    data = view.load(sphere)
    assert data.kind == "mesh" and data.reference is None and not data.cameras and not data.snapshots
    nodes = view.scene_nodes(data)
    assert _visible(nodes) == {"/mesh/surface"}
    assert _visible(view.scene_nodes(data, mode="wireframe")) == {"/mesh/surface", "/mesh/wireframe"}
    assert _visible(view.scene_nodes(data, mode="normals")) == {"/mesh/normals", "/mesh/normal_lines"}
    surface = next(n for n in nodes if n.name == "/mesh/surface")
    assert surface.kind == "mesh" and len(surface.faces) == 320
    # whiskers point outwards on the sphere
    lines = next(n for n in nodes if n.name == "/mesh/normal_lines").points
    assert np.all(np.linalg.norm(lines[:, 1], axis=1) > np.linalg.norm(lines[:, 0], axis=1))


def test_run_scene(run_dir):
    data = view.load(run_dir)
    assert data.kind == "run" and not data.notes
    assert data.reference_path.endswith("spot.obj") and data.reference is not None
    assert len(data.cameras) == 3 and [it for it, _ in data.snapshots] == [0, 10]
    nodes = view.scene_nodes(data)
    frusta = [n for n in nodes if n.kind == "frustum"]
    assert len(frusta) == 3 and all(n.visible for n in frusta)
    assert {n.group for n in nodes if n.group.startswith("snapshot/")} == {"snapshot/00000", "snapshot/00010"}
    assert _visible(nodes) == {"/mesh/surface", "/reference/beside/surface"} | {n.name for n in frusta}
    over = view.scene_nodes(data, reference="overlay", cameras=False, snapshot=1, mode="wireframe")
    assert _visible(over) == {"/snapshots/00010/surface", "/snapshots/00010/wireframe",
                              "/reference/overlay/surface"}
    assert next(n for n in over if n.name == "/reference/overlay/surface").opacity < 1
    assert _visible(view.scene_nodes(data, reference="off", cameras=False)) == {"/mesh/surface"}
    # the reference is read in its own coordinates, which are the run's mesh's
    lo, hi = data.reference.bounds
    mlo, mhi = data.mesh.bounds
    assert np.all(np.abs((lo + hi) / 2 - (mlo + mhi) / 2) < 0.1 * np.linalg.norm(hi - lo))
    # the cameras, mapped from the grid frame, look at the object's centre from the rig's distance
    with open(os.path.join(run_dir, "views.json")) as fh:
        frame = json.load(fh)["frame"]
    center = np.asarray(frame["center"])
    for cam, f in zip(data.cameras, frusta):
        T = cam.to_world
        d = center - T[:3, 3]
        assert np.linalg.norm(d) == pytest.approx(3.2 / frame["scale"], rel=1e-3)
        assert np.dot(T[:3, 2], d / np.linalg.norm(d)) > 0.999  # Mitsuba: looks along local +z
        # viser's frustum (OpenCV: +z forward) has the same viewing direction
        w, x, y, z = f.wxyz
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                       [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                       [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        assert np.allclose(Rq[:, 2], T[:3, 2], atol=1e-6)
        assert np.allclose(Rq[:, 1], -T[:3, 1], atol=1e-6)  # OpenCV's +y is down
        assert f.fov == pytest.approx(np.radians(40.0))


def test_tet_mesh_boundary(run_dir):
    from mi_flexicubes.tetmesh import read_msh

    data = view.load(os.path.join(run_dir, "tets.msh"))
    v, t = read_msh(os.path.join(run_dir, "tets.msh"))
    assert data.kind == "tets" and data.tets == len(t) > 0
    tm = trimesh.Trimesh(data.mesh.vertices, data.mesh.faces, process=False)
    tm.merge_vertices()
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0  # closed, outward


def test_viser_scene(run_dir):
    viser = pytest.importorskip("viser")
    server = view._server(viser, "127.0.0.1", view._free_port())
    try:
        nodes, handles = view.build_scene(server, view.load(run_dir), mode="wireframe")
        assert set(handles) == {n.name for n in nodes}
        assert {name for name, h in handles.items() if h.visible} == _visible(nodes)
        assert sum(name.startswith("/cameras/") for name in handles) == 3
        # the live panel switches what is visible
        data = view.load(run_dir)
        state = dict(mode="wireframe", reference="beside", cameras=True, snapshot=None)
        controls = view._gui(server, nodes, handles, data, state)
        shown = lambda: {name for name, h in handles.items() if h.visible}  # noqa: E731
        controls["mode"].value = "normals"
        controls["reference"].value = "overlay"
        controls["cameras"].value = False
        controls["snapshot"].value = 0
        assert shown() == {"/snapshots/00000/normals", "/snapshots/00000/normal_lines",
                           "/reference/overlay/surface"}
        controls["snapshot"].value = 2  # the last position: the final mesh
        assert "/mesh/normals" in shown() and not any(n.startswith("/snapshots/") for n in shown())
    finally:
        view._stop(server)


def test_command_errors(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing.ply")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing.ply" in err
    (tmp_path / "bad.ply").write_text("not a mesh")
    assert main(["view", str(tmp_path / "bad.ply")]) == 2
    assert "bad.ply" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2  # a folder that is not a run
    assert "not a run folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["view", str(tmp_path), "--mode", "x"])
    assert e.value.code == 2


def test_missing_extra_message(monkeypatch, sphere):
    import builtins

    real = builtins.__import__

    def no_viser(name, *a, **k):
        if name == "viser" or name.startswith("viser."):
            raise ImportError("No module named 'viser'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_viser)
    with pytest.raises(view.ViewError, match=r"pip install 'mi-flexicubes\[view\]'"):
        view.write_html(view.load(sphere), os.devnull)


# -- the static page in a browser ----------------------------------------------

def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def _screenshot(browser, html, png, tmp_path, first_budget=4000):
    """A screenshot of the page after its scripts drew something: a loaded
    machine can stall the first start, or leave software WebGL short of its
    first frame within the virtual time budget (a blank page is taken again,
    with a longer budget)."""
    img = None
    for budget in (first_budget, 3 * first_budget, 8 * first_budget):
        img = _screenshot_once(browser, html, png, tmp_path, budget)
        if _object_pixels(img).mean() > 0.01:
            break
    return img


def _screenshot_once(browser, html, png, tmp_path, budget):
    if png.exists():
        png.unlink()
    for attempt in range(2):
        profile = tmp_path / f"profile-{png.stem}-{budget}-{attempt}"
        cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
               f"--screenshot={png}", "--window-size=800,600", f"--virtual-time-budget={budget}",
               f"file://{html}"]
        try:
            subprocess.run(cmd, capture_output=True, timeout=150)
        except subprocess.TimeoutExpired:
            continue
        if png.exists():
            break
    assert png.exists(), f"chromium wrote no screenshot of {html}"
    from PIL import Image

    return np.asarray(Image.open(png).convert("RGB"), np.int32)


def _object_pixels(img):
    """Pixels that are not the white background, outside the corner where
    viser's client notes software WebGL."""
    mask = np.abs(img - 255).sum(-1) > 40
    mask[:170, :330] = False
    mask[:60, -60:] = False  # viser's scene-tree button
    return mask


def _edge_pixels(img):
    """Pixels inside the object (4 pixels in from its silhouette) where the
    brightness jumps by more than 30 to a neighbour."""
    obj = _object_pixels(img)
    inner = obj.copy()
    for s in range(1, 5):
        inner &= np.roll(obj, s, 0) & np.roll(obj, -s, 0) & np.roll(obj, s, 1) & np.roll(obj, -s, 1)
    g = img.mean(-1)
    grad = np.abs(np.diff(g, axis=0, prepend=g[:1])) + np.abs(np.diff(g, axis=1, prepend=g[:, :1]))
    return int((inner & (grad > 30)).sum())


def _page_problems(browser, tmp_path, sphere, run_dir, attempt) -> list:
    """What is wrong in the screenshots of the sphere's pages (shaded and
    wireframe) and of a run's page: an empty list when they show what they
    should."""
    pages = {}
    for mode in ("shaded", "wireframe"):
        html = tmp_path / f"sphere_{mode}.html"
        assert main(["view", sphere, "--html", str(html), "--mode", mode]) == 0
        text = html.read_text()
        assert "<script" in text and "src=\"http" not in text and "href=\"http" not in text
        pages[mode] = _screenshot(browser, html, tmp_path / f"sphere_{mode}-{attempt}.png", tmp_path,
                                  4000 * 3 ** attempt)
    shaded, wire = pages["shaded"], pages["wireframe"]
    cover = _object_pixels(shaded).mean()
    problems = []
    if not 0.05 < cover < 0.8:
        problems.append(f"the sphere covers {cover:.1%} of the frame")
    # the wireframe adds edge pixels (sharp changes of brightness) inside the
    # silhouette, which stays as it was
    edges_shaded, edges_wire = _edge_pixels(shaded), _edge_pixels(wire)
    if not edges_wire > max(2000, edges_shaded + 1000):
        problems.append(f"wireframe edge pixels {edges_wire}, shaded {edges_shaded}")
    if not abs(_object_pixels(wire).mean() - cover) < 0.2 * cover:
        problems.append("the wireframe's silhouette differs from the shaded one")
    # a run: result, reference beside it and the cameras
    html = tmp_path / "run.html"
    assert main(["view", run_dir, "--html", str(html), "--no-evolution"]) == 0
    img = _screenshot(browser, html, tmp_path / f"run-{attempt}.png", tmp_path, 4000 * 3 ** attempt)
    if not _object_pixels(img).mean() > 0.05:
        problems.append("the run page shows no object")
    blue = (img[..., 2] - img[..., 0] > 40) & _object_pixels(img)  # the reference's colour
    if not blue.mean() > 0.02:
        problems.append("the run page shows no reference (its colour)")
    return problems


def test_static_page_in_chromium(tmp_path, sphere, run_dir):
    """The static pages draw what they should. Software WebGL in headless
    chromium sometimes takes a screenshot before the page has drawn all of
    it (a sphere without its wireframe, a run without its reference), on
    an idle machine too: the screenshots are taken again, up to three
    times with a longer virtual time budget each, and every check must hold
    on one set of them."""
    pytest.importorskip("viser")
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (apt-get install chromium): the static page is not rendered")
    for attempt in range(3):
        problems = _page_problems(browser, tmp_path, sphere, run_dir, attempt)
        if not problems:
            break
    assert not problems, "; ".join(problems)
