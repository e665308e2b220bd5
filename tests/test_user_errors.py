"""Bad input and useless results on the command line: a one-line message
naming the flag or file and exit status 2 (3 for a result that did not
converge, 130 when interrupted), never a traceback or exit 0."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mi_flexicubes import render as R
from mi_flexicubes.cli import main
from mi_flexicubes.fit import FitConfig, Reconstruction, RunError, fit, render_references
from mi_flexicubes.resources import demo_mesh

SPOT = demo_mesh()
SMALL = ["--res", "12", "--iters", "4", "--views", "3", "--image-size", "32", "--batch", "2", "--spp", "2",
         "--snapshot-every", "0"]
#: SMALL for an image folder, which brings its own views
FOLDER = [a for i, a in enumerate(SMALL) if "--views" not in SMALL[max(i - 1, 0):i + 1]]


def _run(argv, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    return rc, err


def _one_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    """A folder of 4 masks of a sphere with Mitsuba-convention poses."""
    import trimesh

    d = tmp_path_factory.mktemp("images")
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    poses = R.fibonacci_views(4, 3.2)
    masks, _ = render_references(sphere.vertices, sphere.faces, poses, 32, 40.0, str(d / "refs"), spp=4)
    views = []
    for i, (T, m) in enumerate(zip(poses, masks)):
        R.write_exr(str(d / f"m{i}.exr"), {"Y": m}, 32)
        views.append({"mask": f"m{i}.exr", "to_world": np.asarray(T).tolist()})
    (d / "cameras.json").write_text(json.dumps({"fov": 40.0, "views": views}))
    return d


def _variant(folder, tmp_path, edit):
    """A copy of ``folder``'s cameras.json changed by ``edit(meta)``, with the same masks."""
    meta = json.loads((folder / "cameras.json").read_text())
    edit(meta)
    out = tmp_path / "imgs"
    out.mkdir()
    for v in meta["views"]:
        src = folder / v["mask"]
        if src.exists():
            os.symlink(src, out / v["mask"])
    (out / "cameras.json").write_text(json.dumps(meta))
    return out


def _opengl(meta):
    for v in meta["views"]:
        T = np.asarray(v["to_world"])
        v["to_world"] = (T @ np.diag([-1.0, 1.0, -1.0, 1.0])).tolist()  # looks down -z


@pytest.mark.parametrize("edit, expected", [
    (lambda m: m.update(fov=0), "fov: expected the horizontal field of view in degrees, in (0, 180)"),
    (lambda m: m.update(fov=200), "fov: expected"),
    (lambda m: m.update(fov="nan"), "fov: expected"),
    (lambda m: m["views"][1].update(to_world=np.zeros((4, 4)).tolist()), "view 1: to_world is not a rigid"),
    (lambda m: m["views"][2]["to_world"][0].__setitem__(3, float("nan")), "view 2: to_world is not a rigid"),
    (lambda m: m["views"][0].update(to_world=(2 * np.eye(4)).tolist()), "view 0: to_world is not a rigid"),
    (lambda m: m["views"][3].update(mask="missing.png"), "view 3: mask file 'missing.png' not found"),
    (_opengl, "the box is behind the camera"),
], ids=["fov0", "fov200", "fovnan", "singular", "nanpose", "scaled", "missing-mask", "opengl-axes"])
def test_bad_image_folders_are_refused_up_front(images, tmp_path, capsys, edit, expected):
    folder = _variant(images, tmp_path, edit)
    rc, err = _run(["fit", str(folder), "--out", str(tmp_path / "out")] + FOLDER, capsys)
    assert rc == 2
    line = _one_line(err)
    assert line.startswith("mi-flexicubes fit: reference: ") and expected in line, line
    assert not (tmp_path / "out").exists()  # nothing left behind


def test_empty_masks_are_refused(images, tmp_path, capsys):
    folder = _variant(images, tmp_path, lambda m: None)
    os.remove(folder / "m2.exr")
    R.write_exr(str(folder / "m2.exr"), {"Y": np.zeros((32, 32))}, 32)
    rc, err = _run(["fit", str(folder), "--out", str(tmp_path / "out")] + FOLDER, capsys)
    assert rc == 2 and "view 2" in _one_line(err) and "the mask is empty" in err


def test_views_on_an_image_folder_is_refused(images, tmp_path, capsys):
    rc, err = _run(["fit", str(images), "--out", str(tmp_path / "out"), "--views", "3"] + FOLDER, capsys)
    line = _one_line(err)
    assert rc == 2 and line.startswith("mi-flexicubes fit: --views: ") and "holds 4 views" in line, line
    assert not (tmp_path / "out").exists()


def test_a_closed_pipe_on_stdout_is_not_a_traceback(tmp_path):
    cmd = [sys.executable, "-m", "mi_flexicubes.cli", "extract", "--shape", "torus", "--res", "8",
           "--out", str(tmp_path / "t.ply")]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # as `| head -c 0` does: the reader leaves before the JSON is printed
    err = p.stderr.read().decode()
    assert p.wait(timeout=300) == 0 and "Traceback" not in err and "BrokenPipe" not in err, err


@pytest.mark.slow

def test_a_good_image_folder_fits(images, tmp_path):
    rep = fit(str(images), str(tmp_path / "ok"), FitConfig(res=12, iters=30, batch=2, spp=2, snapshot_every=0,
                                                             lr_sdf=0.02), progress=False)
    assert rep["converged"] and rep["mask_iou"] > 0.8


@pytest.mark.parametrize("argv, expected", [
    (["--init", "nope"], "--init: expected 'sphere', 'random', 'hull' or an existing"),
    (["--seed", "-1"], "--seed: expected an integer in [0,"),
    (["--res", "1"], "--res: expected an integer in [2,"),
    (["--res", "2000"], "--res: expected an integer in [2, 710]"),
    (["--batch", "0"], "--batch: expected an integer >= 1"),
    (["--lr-sdf", "0"], "--lr-sdf: expected a number > 0"),
    (["--w-sdf", "-1"], "--w-sdf: expected a number >= 0"),
    (["--variant", "nope"], "--variant: expected a JIT AD variant"),
    (["--variant", "scalar_rgb"], "--variant: expected a JIT AD variant"),
    (["--refine-at", "50"], "--refine-at: expected iterations in [1, 4)"),
])
def test_bad_options_name_the_flag(tmp_path, capsys, argv, expected):
    rc, err = _run(["fit", SPOT, "--out", str(tmp_path / "o")] + SMALL + argv, capsys)
    assert rc == 2
    assert expected in _one_line(err), err
    assert not (tmp_path / "o").exists()


def test_an_init_mesh_without_triangles_is_one_line(tmp_path, capsys):
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\nv 0 0 0\n")
    rc, err = _run(["fit", SPOT, "--out", str(tmp_path / "o"), "--init", str(empty)] + SMALL, capsys)
    assert rc == 2 and "init:" in _one_line(err) and "empty.obj" in err


def test_an_init_file_that_is_not_numpy_is_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.npy"
    junk.write_text("not an array\n")
    rc, err = _run(["fit", SPOT, "--out", str(tmp_path / "o"), "--init", str(junk)] + SMALL, capsys)
    assert rc == 2 and f"--init: {junk} is not a numpy .npy file" in _one_line(err), err
    assert "pickle" not in err


def test_usage_errors_exit_2_and_variant_goes_anywhere(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["fit", SPOT])  # no --out
    assert e.value.code == 2
    capsys.readouterr()
    rc, err = _run(["--variant", "nope", "fit", SPOT, "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "--variant" in err
    rc, err = _run(["fit", SPOT, "--out", str(tmp_path / "o"), "--variant", "nope"], capsys)
    assert rc == 2 and "--variant" in err


def test_help_shows_every_default(capsys):
    for cmd, res, iters in (("fit", 64, 1000), ("demo", 32, 300)):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert f"cubes per axis (default: {res})" in text and f"iterations (default: {iters})" in text
        if cmd == "fit":
            for flag in ("--lr-sdf", "--no-depth", "--spp", "--checkpoint-every", "--min-iou"):
                assert flag in text
            assert text.count("(default:") >= 30
    with pytest.raises(SystemExit):
        main(["--help"])
    top = capsys.readouterr().out
    assert "``" not in top and "FlexiCubes" in top


def test_version(capsys):
    import mi_flexicubes

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"mi-flexicubes {mi_flexicubes.__version__}"


@pytest.mark.slow

def test_a_fit_far_from_its_views_fails_and_keeps_its_outputs(tmp_path, capsys):
    out = tmp_path / "o"
    rc, err = _run(["fit", SPOT, "--out", str(out), "--min-iou", "0.999"] + SMALL, capsys)
    assert rc == 3 and "FAILED: mask IoU" in err and "min_iou 0.999" in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["converged"] is False and "warning" in m and (out / "mesh.ply").exists()


@pytest.mark.slow

def test_resume_with_fewer_iterations_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["fit", SPOT, "--out", str(out)] + SMALL) == 0
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    rc, err = _run(["fit", SPOT, "--out", str(out), "--resume"] + SMALL + ["--iters", "2"], capsys)
    assert rc == 2 and "--iters: the run in" in _one_line(err) and "has done 4 iterations" in err
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before


@pytest.mark.slow

def test_the_frame_maps_a_checkpoint_back_to_the_reference(tmp_path):
    import mitsuba as mi
    import trimesh

    import mi_flexicubes as mf

    out = tmp_path / "o"
    # mesh.ply as extracted (no needle collapsed, no floater removed), to compare vertex for vertex
    cfg = FitConfig(res=12, iters=4, views=3, image_size=32, batch=2, spp=2, snapshot_every=0,
                    collapse_slivers=False, drop_floaters=False)
    rep = fit(SPOT, str(out), cfg, progress=False)
    frame = rep["frame"]
    assert json.loads((out / "run.json").read_text())["frame"] == frame
    ck = np.load(out / "checkpoint.npz")
    assert ck["frame_scale"] == pytest.approx(frame["scale"]) and np.allclose(ck["frame_center"], frame["center"])
    m = mf.FlexiCubes(12).extract(*[mi.Float(ck["p_sdf"])], alpha=mi.Float(ck["p_alpha"]),
                                  beta=mi.Float(ck["p_beta"]), gamma=mi.Float(ck["p_gamma"]),
                                  deform=mi.Float(ck["p_deform"]))
    v, _ = m.numpy()
    mesh = trimesh.load(out / "mesh.ply", process=False)
    mapped = v / ck["frame_scale"] + ck["frame_center"]
    assert np.allclose(np.sort(mapped, 0), np.sort(np.asarray(mesh.vertices), 0), atol=1e-4)


@pytest.mark.slow

def test_a_start_up_killed_before_the_first_checkpoint_starts_again(tmp_path):
    cfg = FitConfig(res=12, iters=3, views=3, image_size=32, batch=2, spp=2, snapshot_every=0)
    out = tmp_path / "o"
    # what a start-up killed while rendering its references leaves behind
    rec = Reconstruction(SPOT, str(out), cfg)
    del rec
    os.remove(out / "checkpoint.npz") if (out / "checkpoint.npz").exists() else None
    assert (out / "run.json").exists() and (out / "references").is_dir()
    (out / "references" / "view_002.exr").unlink()
    rep = fit(SPOT, str(out), cfg, progress=False)  # the same command: no --resume needed
    assert rep["faces"] > 0 and (out / "references" / "view_002.exr").exists()
    with pytest.raises(RunError, match="already holds this run"):
        Reconstruction(SPOT, str(out), cfg)


@pytest.mark.slow

def test_sigint_during_start_up_exits_130_with_a_true_hint(tmp_path):
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "mi_flexicubes", "fit", SPOT, "--out", str(out), "--res", "12",
           "--views", "400", "--image-size", "96", "--iters", "5"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (out / "references" / "view_002.exr").exists():
        assert p.poll() is None and time.time() - t0 < 240, p.communicate()
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=240)
    assert p.returncode == 130, err
    assert "interrupted before the first checkpoint" in err and "Traceback" not in err
    assert not out.exists()  # a new folder: removed again, as the message says


@pytest.mark.slow
def test_sigint_between_iterations_keeps_the_iterations_done(tmp_path):
    """Ctrl-C before the first checkpoint is due: a checkpoint of the
    iterations done is written, the hint says --resume, and the resumed run
    continues from there to the end."""
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "mi_flexicubes", "fit", SPOT, "--out", str(out), "--res", "12", "--views", "4",
           "--image-size", "32", "--iters", "400", "--checkpoint-every", "1000", "--snapshot-every", "0"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stderr.readline()
    while line and not line.startswith("[fit] 1/400"):  # the first iteration's progress line
        line = p.stderr.readline()
    assert line, p.communicate()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=240)
    assert p.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err, err
    import numpy as np

    done = int(np.load(out / "checkpoint.npz")["iteration"]) + 1
    assert 1 <= done < 400
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    h = np.loadtxt(out / "losses.csv", delimiter=",", skiprows=1)
    assert len(h) == 400 and np.array_equal(h[:, 0], np.arange(400))


def test_a_full_disk_on_stdout_is_one_line(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    cmd = [sys.executable, "-m", "mi_flexicubes.cli", "extract", "--shape", "torus", "--res", "8",
           "--out", str(tmp_path / "t.ply")]
    with open("/dev/full", "w") as full:
        r = subprocess.run(cmd, stdout=full, stderr=subprocess.PIPE, text=True, timeout=300)
    line = _one_line(r.stderr)
    assert r.returncode == 1 and line.startswith("mi-flexicubes extract: ") and "No space left" in line, line


def test_the_summary_of_an_open_reference_says_so(tmp_path, capsys):
    import trimesh

    tm = trimesh.load(SPOT, force="mesh", process=True)
    keep = np.ones(len(tm.faces), bool)
    keep[:200] = False  # a hole
    path = tmp_path / "open.ply"
    trimesh.Trimesh(tm.vertices, tm.faces[keep], process=False).export(path)
    assert main(["fit", str(path), "--out", str(tmp_path / "o")] + SMALL) in (0, 3)
    out = capsys.readouterr().out
    summary = json.loads(out[out.index("{"):out.index("}") + 1])
    assert summary["reference_closed"] is False and summary["far_pct"] >= 0
    assert main(["fit", SPOT, "--out", str(tmp_path / "c")] + SMALL) in (0, 3)
    out = capsys.readouterr().out
    assert "far_pct" not in json.loads(out[out.index("{"):out.index("}") + 1])
