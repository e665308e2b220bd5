"""Multi-view reconstruction: short runs, resume, bad input."""

import json
import os

import numpy as np
import pytest

from mi_flexicubes import resources
from mi_flexicubes.fit import FitConfig, Reconstruction, RunError, fit
from mi_flexicubes.metrics import mesh_metrics

pytestmark = pytest.mark.slow  # every test here runs a fit

SPOT = resources.demo_mesh()


def small(**kw):
    base = dict(res=16, iters=30, views=4, image_size=48, batch=2, spp=2, checkpoint_every=10,
                snapshot_every=10, lr_sdf=0.02)
    base.update(kw)
    return FitConfig(**base)


def test_short_reconstruction_improves(tmp_path):
    # from the sphere, far from the reference: the default hull starts near it
    rec = Reconstruction(SPOT, str(tmp_path / "run"), small(tets=True, init="sphere"))
    v0, f0 = rec.final_mesh()
    ref_v, ref_f = rec.ref_mesh
    cd0 = mesh_metrics((v0 - rec.center) * rec.scale, f0, ref_v, ref_f, n_points=20000)["cd"]
    report = rec.run(progress=False)
    mask = rec.loss_history()["mask"]
    assert mask[-5:].mean() < 0.7 * mask[:5].mean()  # the mask loss falls
    v1, f1 = rec.final_mesh()
    cd1 = mesh_metrics((v1 - rec.center) * rec.scale, f1, ref_v, ref_f, n_points=20000)["cd"]
    assert cd1 < 0.8 * cd0
    out = tmp_path / "run"
    for name in ("mesh.ply", "mesh.obj", "metrics.json", "checkpoint.npz", "run.json", "evolution.png",
                 "renders/view_000.png", "references/view_000.exr", "losses.csv", "views.json",
                 "snapshots/mesh_00000.ply", "snapshots/mesh_00020.ply"):
        assert (out / name).exists(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["metrics"]["non_manifold_edges"] == 0 and m["mask_iou"] > 0.5
    assert report["faces"] > 0
    views = json.loads((out / "views.json").read_text())
    assert len(views["views"]) == 4 and views["fov"] == rec.fov and views["views"][0]["reference"].endswith(".exr")
    assert np.allclose(views["views"][1]["to_world"], rec.poses[1])
    # the mesh is written in the reference's own coordinates
    import trimesh

    ref = trimesh.load(SPOT, force="mesh", process=False)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert np.all(np.abs(mesh.bounds - ref.bounds) < 0.25 * (ref.bounds[1] - ref.bounds[0]).max())
    # metrics.json is measured in the reference's unit-diagonal frame: the
    # same numbers from the written mesh against the reference file as it is
    assert m["metrics"]["normalize"] == "diagonal"
    again = mesh_metrics(mesh.vertices, mesh.faces, ref.vertices, ref.faces)
    assert again["cd"] == pytest.approx(m["metrics"]["cd"], rel=1e-3)
    assert again["f1"] == pytest.approx(m["metrics"]["f1"], abs=1e-3)
    # --tets: a tet mesh of the same shape, in the same coordinates, filling the mesh's volume
    from mi_flexicubes.tetmesh import read_msh

    tv, tt = read_msh(out / "tets.msh")
    assert len(tt) == m["tets"]["tets"] > 0 and m["tets"]["file"] == "tets.msh"
    a, b, c, d = (tv[tt[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6
    # (the tet mesh's surface may take the other diagonal in a few quads: docs/tetmesh.md)
    assert vol.sum() == pytest.approx(mesh.volume, rel=1e-2)
    assert int(np.sum(vol <= 0)) == m["tets"]["inverted_after_untangle"] <= m["tets"]["inverted_as_extracted"]
    assert np.allclose(tv.min(0), mesh.bounds[0], atol=1e-4) and np.allclose(tv.max(0), mesh.bounds[1], atol=1e-4)


def _params(out):
    ck = np.load(os.path.join(out, "checkpoint.npz"))
    return {k: ck[k] for k in ck if k.startswith("p_")}, int(ck["iteration"])


def test_resume_reproduces_an_uninterrupted_run(tmp_path):
    # from the sphere: the thresholds below were measured on its paths
    cfg = small(iters=12, checkpoint_every=4, snapshot_every=0, depth=False, init="sphere")
    # two uninterrupted runs: a resumed run must agree with one of them
    fit(SPOT, str(tmp_path / "a"), cfg, progress=False)
    fit(SPOT, str(tmp_path / "a2"), cfg, progress=False)
    with pytest.raises(KeyboardInterrupt):
        fit(SPOT, str(tmp_path / "b"), cfg, stop_after=8, progress=False)
    p_mid, it_mid = _params(tmp_path / "b")
    assert it_mid == 7
    fit(SPOT, str(tmp_path / "b"), cfg, resume=True, progress=False)
    pb, itb = _params(tmp_path / "b")
    assert itb == 11

    def differs(pa):
        return max(float(np.mean(np.abs(pa[k] - pb[k]) > 2e-4)) for k in pa)

    runs = [_params(tmp_path / n) for n in ("a", "a2")]
    assert all(it == 11 for _, it in runs)
    # atomics make the last bits of a gradient depend on thread timing; where
    # that flips a sign near the surface a run takes one of two paths, 11.8 %
    # of the entries more than 2e-4 apart (measured: both uninterrupted and
    # resumed runs take either, mostly the same one: 0 % apart). With the
    # optimiser state lost on resume, 17 % from every uninterrupted run.
    share = min(differs(p) for p, _ in runs)
    assert share < 0.14, share
    assert not np.allclose(p_mid["p_sdf"], pb["p_sdf"])  # it did continue


def test_final_mesh_is_that_of_the_final_parameters_and_a_finished_run_resumes(tmp_path):
    """mesh.ply is the inference mesh of the parameters in the last
    checkpoint (after the last Adam step); resuming a finished run writes the
    same outputs again instead of failing (it used to crash in the renders:
    the scene kept its acceleration structure over freed buffers)."""
    import mitsuba as mi
    import trimesh

    import mi_flexicubes as mf
    from mi_flexicubes.fit import load_reference_mesh

    cfg = small(iters=6, checkpoint_every=3, snapshot_every=0, collapse_slivers=False, drop_floaters=False)
    rep = fit(SPOT, str(tmp_path / "a"), cfg, progress=False)
    p, it = _params(tmp_path / "a")
    assert it == 5
    rv, rf, scale, center = load_reference_mesh(SPOT)
    fc = mf.FlexiCubes(cfg.res)
    m = fc.extract(mi.Float(p["p_sdf"]), alpha=mi.Float(p["p_alpha"]), beta=mi.Float(p["p_beta"]),
                   gamma=mi.Float(p["p_gamma"]), deform=mi.Float(p["p_deform"]), training=False,
                   split=cfg.split)
    v, f = m.numpy()
    tm = trimesh.load(str(tmp_path / "a" / "mesh.ply"), process=False)
    assert len(tm.faces) == len(f)
    assert np.allclose(np.sort((np.asarray(tm.vertices) - center) * scale, axis=0), np.sort(v, axis=0), atol=1e-5)
    again = fit(SPOT, str(tmp_path / "a"), cfg, resume=True, progress=False)
    assert again["faces"] == rep["faces"] and again["metrics"]["cd"] == pytest.approx(rep["metrics"]["cd"])
    assert again["mask_iou"] == pytest.approx(rep["mask_iou"])


def test_reconstruction_from_images(tmp_path):
    first = tmp_path / "first"
    from helpers import mask_folder

    rec = Reconstruction(SPOT, str(first), small(iters=1))
    folder = mask_folder(rec, tmp_path / "images")
    report = fit(str(folder), str(tmp_path / "out"), small(iters=20), progress=False)
    assert "metrics" not in report and report["mask_iou"] > 0.5


def test_a_fits_own_folder_is_a_cameras_json_folder(tmp_path):
    """views.json copied as cameras.json beside references/: each view's
    ``reference`` is read as its mask, with the fit's poses and fov."""
    import shutil

    from mi_flexicubes.recon.formats import read_cameras_json

    first = tmp_path / "first"
    rec = Reconstruction(SPOT, str(first), small(iters=1))
    folder = tmp_path / "images"
    shutil.copytree(first / "references", folder / "references")
    shutil.copy(first / "views.json", folder / "cameras.json")
    ds = read_cameras_json(str(folder / "cameras.json"))
    assert len(ds.frames) == len(rec.poses)
    assert ds.frames[1].mask.endswith("view_001.exr")
    assert np.allclose(ds.frames[1].camera.to_world, rec.poses[1])
    report = fit(str(folder), str(tmp_path / "out"), small(iters=5), progress=False)
    assert report["mask_iou"] > 0.5


def test_bad_references(tmp_path):
    with pytest.raises(RunError, match="no such file"):
        Reconstruction(str(tmp_path / "missing.obj"), str(tmp_path / "o1"), small())
    junk = tmp_path / "junk.obj"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(RunError, match="reference"):
        Reconstruction(str(junk), str(tmp_path / "o2"), small())
    empty_folder = tmp_path / "imgs"
    empty_folder.mkdir()
    with pytest.raises(RunError, match="cameras.json"):
        Reconstruction(str(empty_folder), str(tmp_path / "o3"), small())
    # views of different sizes are accepted (each has its own camera); empty masks are not
    from mi_flexicubes import render as R

    R.write_exr(str(empty_folder / "a.exr"), {"Y": np.zeros((32, 32))}, 32)
    R.write_exr(str(empty_folder / "b.exr"), {"Y": np.zeros((16, 16))}, 16)
    eye = np.eye(4).tolist()
    (empty_folder / "cameras.json").write_text(json.dumps(
        {"fov": 40, "views": [{"mask": "a.exr", "to_world": eye}, {"mask": "b.exr", "to_world": eye}]}))
    with pytest.raises(RunError, match="view 0 .*the mask is empty"):
        Reconstruction(str(empty_folder), str(tmp_path / "o4"), small(views=None))  # a folder brings its views
    (empty_folder / "cameras.json").write_text(json.dumps({"fov": 40, "views": [{"mask": "a.exr"}]}))
    with pytest.raises(RunError, match="to_world"):
        Reconstruction(str(empty_folder), str(tmp_path / "o5"), small())


def test_output_folder_guard(tmp_path):
    out = tmp_path / "run"
    fit(SPOT, str(out), small(iters=2, snapshot_every=0), progress=False)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    with pytest.raises(RunError, match="already holds this run"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0))
    with pytest.raises(RunError, match="another run .*options differ: seed 0 there, 5 here.*choose another folder"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0, seed=5))
    # asked to resume with other options: told to repeat the run's own
    with pytest.raises(RunError, match="another run .*seed 0 there, 5 here.*repeat its options .* with --resume"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0, seed=5), resume=True)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="not empty"):
        Reconstruction(SPOT, str(other), small())
    after = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert before == after and (other / "notes.txt").read_text() == "mine"
    # a run written before an option existed: the option is named as not recorded
    run = json.loads((out / "run.json").read_text())
    del run["run"]["config"]["lr_decay"]
    (out / "run.json").write_text(json.dumps(run))
    with pytest.raises(RunError, match=r"lr_decay '\(not recorded\)' there, 0.0002 here"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0), resume=True)
    import trimesh

    box = tmp_path / "box.obj"
    trimesh.creation.box().export(str(box))
    with pytest.raises(RunError, match="another run .*reference .*box.obj"):
        Reconstruction(str(box), str(out), small(iters=2, snapshot_every=0), resume=True)
    run["run"]["config"]["lr_decay"] = 2e-4
    run["run"]["reference_id"] = "0" * 16
    (out / "run.json").write_text(json.dumps(run))
    with pytest.raises(RunError, match="spot.obj' changed since: content hash '0+' there"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0), resume=True)
    (out / "run.json").write_text('{"run": ')
    with pytest.raises(RunError, match="run.json cannot be read"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0), resume=True)
    (out / "run.json").write_text("[]")
    with pytest.raises(RunError, match="another run .*not one of mi-flexicubes"):
        Reconstruction(SPOT, str(out), small(iters=2, snapshot_every=0), resume=True)


def test_open_mesh_works_for_images_and_the_shell_sdf_loss(tmp_path):
    import trimesh

    tm = trimesh.load(SPOT, force="mesh", process=False)
    tm.merge_vertices()
    keep = np.ones(len(tm.faces), bool)
    keep[:200] = False  # punch a hole
    open_mesh = tmp_path / "open.ply"
    trimesh.Trimesh(tm.vertices, tm.faces[keep], process=False).export(open_mesh)
    with pytest.raises(RunError, match="^color: .* no vertex colours"):
        Reconstruction(str(open_mesh), str(tmp_path / "a"), small(color=True))
    # the failed start left nothing behind: the corrected command runs in the same folder
    assert not (tmp_path / "a").exists()
    report = fit(str(open_mesh), str(tmp_path / "a"), small(iters=5), progress=False)
    assert report["faces"] > 0 and report["reference_closed"] is False
    # the SDF loss of an open reference fits the shell around it: no pool point
    # lies deeper than the shell's half-thickness, and the closed one has an inside
    rec = Reconstruction(str(open_mesh), str(tmp_path / "b"), small(iters=5, w_sdf=2000.0))
    t = rec.sdf_loss.shell
    assert t == pytest.approx(0.75 * 2.0 / rec.cfg.res)
    assert rec.sdf_loss.values.min() >= -t - 1e-6 and np.mean(rec.sdf_loss.values < 0) > 0.05
    closed = Reconstruction(SPOT, str(tmp_path / "d"), small(iters=5, w_sdf=2000.0))
    assert closed.sdf_loss.shell is None and closed.sdf_loss.values.min() < -2 * t
    rec.run()
    assert rec.loop.loss_history()["sdf"][-1] > 0
    # a folder that held the user's own files is never emptied
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "mine.txt").write_text("keep")
    with pytest.raises(RunError, match="not empty"):
        Reconstruction(str(open_mesh), str(tmp_path / "c"), small(iters=5))
    assert (tmp_path / "c" / "mine.txt").read_text() == "keep"


def test_sdf_loss_on_a_closed_mesh(tmp_path):
    report = fit(SPOT, str(tmp_path / "s"), small(iters=10, w_sdf=2000.0), progress=False)
    last = json.loads((tmp_path / "s" / "metrics.json").read_text())["final_losses"]
    assert report["reference_closed"] is True and last["sdf"] > 0


def _trilinear_numpy(grid, values, P):
    """Trilinear interpolation of per-vertex ``values`` (x fastest) at ``P``."""
    nx, ny, nz = (int(r) + 1 for r in grid.res)
    S = values.reshape(nz, ny, nx)
    u = np.clip((P - grid.bbox_min) / grid.cell, 0, np.asarray(grid.res, float) - 1e-4)
    i = np.floor(u).astype(int)
    t = u - i
    out = np.zeros(len(P))
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                w = (t[:, 0] if dx else 1 - t[:, 0]) * (t[:, 1] if dy else 1 - t[:, 1]) * \
                    (t[:, 2] if dz else 1 - t[:, 2])
                out += w * S[i[:, 2] + dz, i[:, 1] + dy, i[:, 0] + dx]
    return out


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_grid_sdf_loss_fits_a_multiple_of_the_distance(tmp_path, scale):
    """The grid SDF loss is mean((s(p) / sdf_scale - d(p))^2) over 20k pool
    points, s the trilinearly interpolated grid SDF, d the reference's."""
    rec = Reconstruction(SPOT, str(tmp_path / "g"), small(w_sdf=2000.0, sdf_scale=scale, snapshot_every=0))
    rec.params.update(rec.opt)
    sdf = rec.opt["object.sdf"]
    pool = rec.sdf_loss
    ls = pool(np.random.default_rng(0), rec.shape, rec.scene, sdf)
    pick = np.random.default_rng(0).choice(len(pool.points), size=20000, replace=False)
    pred = _trilinear_numpy(rec.shape.fc.grid, np.asarray(sdf.numpy(), float), pool.points[pick])
    want = np.mean((pred / scale - pool.values[pick]) ** 2)
    assert float(ls[0]) == pytest.approx(want, rel=1e-3)
    # the scale matters here (the sphere the fit starts from is not k times spot's distance)
    other = np.mean((pred / (5.0 - scale) - pool.values[pick]) ** 2)
    assert abs(other - want) > 0.05 * want


def test_mesh_sdf_loss_is_the_signed_distance_to_the_extracted_mesh(tmp_path):
    """The 'mesh' SDF loss compares the reference SDF with the signed distance
    to the training mesh being optimised (exact distance, parity sign), and
    its gradient alone (no image loss) moves the surface towards the reference."""
    from helpers import brute_force_sq_distances
    from mi_flexicubes.mesh_sdf import inside

    cfg = small(iters=25, w_sdf=2000.0, w_mask=0.0, depth=False, w_dev=0.0, w_sign_start=0.0, w_sign_end=0.0,
                lr_sdf=0.01, snapshot_every=0, sdf_loss="mesh", sdf_samples=400)
    rec = Reconstruction(SPOT, str(tmp_path / "m"), cfg)
    pool = rec.sdf_loss
    assert len(pool.points) == 60000
    rec.params.update(rec.opt)
    V, F = rec.shape.result.numpy()
    ls = pool(np.random.default_rng(0), rec.shape, rec.scene, rec.opt["object.sdf"])
    # the same loss, computed by brute force over all triangles
    rng = np.random.default_rng(0)
    half = len(pool.points) // 2
    pick = np.concatenate([rng.choice(half, 200, replace=False), half + rng.choice(half, 200, replace=False)])
    P = pool.points[pick].astype(np.float64)
    d = np.sqrt(brute_force_sq_distances(V, F, P).min(1))
    pred = np.where(inside(V, F, P), -d, d)
    want = np.mean((pred - pool.values[pick]) ** 2)
    assert abs(float(ls[0]) - want) < 1e-3 * want
    rec.run(progress=False)
    sdf = rec.loss_history()["sdf"]
    assert np.mean(sdf[-5:]) < 0.7 * np.mean(sdf[:5])


def test_cli_fit_reports_errors(tmp_path, capsys):
    from mi_flexicubes.cli import main

    assert main(["fit", str(tmp_path / "missing.obj"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["fit", SPOT, "--res", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--res: expected an integer in [2," in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["fit", SPOT, "--sdf-loss", "points", "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "--sdf-loss: invalid choice: 'points'" in capsys.readouterr().err


def test_learning_rate_decay(tmp_path):
    """``lr_decay`` D scales every learning rate by 10^(-D it) at step it."""
    cfg = small(iters=6, lr_decay=0.1, lr_sdf=0.02, lr_deform=0.005, lr_weights=0.01, snapshot_every=0)
    rec = Reconstruction(SPOT, str(tmp_path / "d"), cfg)
    for it in range(4):
        rec.step(it)
    f = 10 ** (-0.1 * 3)
    lr = {k: float(rec.opt.state[k][2]) for k in rec.keys}
    assert lr["object.sdf"] == pytest.approx(0.02 * f) and lr["object.deform"] == pytest.approx(0.005 * f)
    assert lr["object.alpha"] == pytest.approx(0.01 * f) and lr["object.gamma"] == pytest.approx(0.01 * f)
    plain = Reconstruction(SPOT, str(tmp_path / "p"), small(iters=6, lr_sdf=0.02, snapshot_every=0))
    plain.step(0)
    assert float(plain.opt.state["object.sdf"][2]) == pytest.approx(0.02)


@pytest.mark.parametrize("kind", ["l2", "norm"])
def test_depth_loss_forms(tmp_path, kind):
    """``depth_loss`` 'l2': mean squared depth difference over the pixels
    covered in both; 'norm' (the paper's code): mean over all pixels of
    sqrt(dt^2 + 1e-8) on the pixels covered in both. Both recomputed here
    from the scene's own intersections, for the views the step draws."""
    from mi_flexicubes import render as R

    cfg = small(iters=4, snapshot_every=0, depth_loss=kind, batch=3)
    rec = Reconstruction(SPOT, str(tmp_path / kind), cfg)
    rec.params.update(rec.opt)
    rng = np.random.default_rng([cfg.seed, 0])
    views = rng.choice(len(rec.poses), size=cfg.batch, replace=False)
    want = []
    for v in views:
        d, hit = R.render_depth(rec.scene, int(v))
        d, hit, ref = np.asarray(d), np.asarray(hit), rec.ref_depth[int(v)].ravel()
        both = hit & (ref > 0)
        assert both.sum() > 50
        diff = d[both] - ref[both]
        want.append(np.mean(diff ** 2) if kind == "l2" else np.sum(np.sqrt(diff ** 2 + 1e-8)) / d.size)
    rec.step(0)
    assert rec.loss_history()["depth"][0] == pytest.approx(np.mean(want), rel=2e-3)
    with pytest.raises(RunError, match="depth_loss"):
        Reconstruction(SPOT, str(tmp_path / "bad"), small(depth_loss="l1"))
    assert not (tmp_path / "bad").exists()
    assert FitConfig().depth_loss == "norm"  # the paper's form is the default


def test_cli_fit_sdf_loss_options(tmp_path):
    from mi_flexicubes.cli import main

    out = tmp_path / "cli"
    assert main(["fit", SPOT, "--res", "12", "--iters", "3", "--views", "2", "--image-size", "24", "--batch", "1",
                 "--w-sdf", "100", "--sdf-loss", "mesh", "--sdf-samples", "64", "--lr-decay", "5e-4",
                 "--depth-loss", "l2", "--out", str(out)]) == 0
    cfg = json.loads((out / "run.json").read_text())["run"]["config"]
    assert (cfg["w_sdf"], cfg["sdf_loss"], cfg["sdf_samples"], cfg["lr_decay"], cfg["depth_loss"]) == \
        (100.0, "mesh", 64, 5e-4, "l2")
    assert json.loads((out / "metrics.json").read_text())["final_losses"]["sdf"] > 0
    out = tmp_path / "cli-scale"
    assert main(["fit", SPOT, "--res", "12", "--iters", "2", "--views", "2", "--image-size", "24", "--batch", "1",
                 "--w-sdf", "100", "--sdf-scale", "3", "--out", str(out)]) == 0
    cfg = json.loads((out / "run.json").read_text())["run"]["config"]
    assert (cfg["sdf_loss"], cfg["sdf_scale"]) == ("grid", 3.0)
    out = tmp_path / "cli-dev"
    assert main(["fit", SPOT, "--res", "12", "--iters", "2", "--views", "2", "--image-size", "24", "--batch", "1",
                 "--w-dev", "2", "--out", str(out)]) == 0
    assert json.loads((out / "run.json").read_text())["run"]["config"]["w_dev"] == 2.0


def test_vanishing_surface_is_a_clear_error(tmp_path):
    import drjit as dr
    import mitsuba as mi

    rec = Reconstruction(SPOT, str(tmp_path / "v"), small(iters=5))
    rec.opt["object.sdf"] = dr.full(mi.Float, 1.0, dr.width(rec.opt["object.sdf"]))  # as after a wild step
    from mi_flexicubes.fit import DivergedError

    with pytest.raises(DivergedError, match="surface vanished at iteration 0"):
        rec.run(progress=False)
    assert issubclass(DivergedError, RunError)


def test_cli_a_vanished_surface_is_a_failed_fit_not_bad_input(tmp_path, capsys, monkeypatch):
    """Exit status 3 (a fit that failed), one line, not 2 (bad usage)."""
    from mi_flexicubes import cli
    from mi_flexicubes.fit import DivergedError

    def diverge(*a, **k):
        raise DivergedError("the surface vanished at iteration 7 (the SDF has no sign change left); try lr_sdf")

    monkeypatch.setattr("mi_flexicubes.fit.fit", diverge)
    rc = cli.main(["fit", SPOT, "--out", str(tmp_path / "o"), "--res", "16", "--iters", "5"])
    err = capsys.readouterr().err.strip()
    assert rc == cli.EXIT_FAILED == 3
    assert err.startswith("mi-flexicubes fit: FAILED: the surface vanished at iteration 7") and "\n" not in err


def test_adaptive_refinement_in_the_loop_and_resume(tmp_path):
    """Refine at iteration 10: an octree replaces the grid, the loss keeps
    falling, the mesh stays closed, and a run stopped after the refinement
    resumes on the same octree."""
    from helpers import is_closed_manifold

    cfg = small(iters=24, refine_at=(10,), refine_fraction=0.5, refine_window=5, checkpoint_every=4,
                snapshot_every=0, depth=False)
    rec = Reconstruction(SPOT, str(tmp_path / "a"), cfg)
    n0 = rec.shape.cells().n_leaves
    rec.run(progress=False)
    tree = rec.shape.octree
    assert tree is not None and tree.max_level == 1 and tree.n_leaves > n0
    assert dr_width(rec.params["object.sdf"]) == tree.n_vertices
    mask = rec.loss_history()["mask"]
    assert mask[-4:].mean() < mask[:4].mean()
    v, f = rec.final_mesh()
    assert is_closed_manifold(f)
    # interrupted after the refinement, resumed: the octree and the parameters
    # come back from the checkpoint (which leaves are split may differ from
    # run a in a few near-tied cells: the gradient sums use atomics)
    with pytest.raises(KeyboardInterrupt):
        fit(SPOT, str(tmp_path / "b"), cfg, stop_after=16, progress=False)
    ck = np.load(tmp_path / "b" / "checkpoint.npz")
    assert "octree_levels" in ck and int(ck["iteration"]) == 15
    rec_b = Reconstruction(SPOT, str(tmp_path / "b"), cfg, resume=True)
    tb = rec_b.shape.octree
    assert rec_b.start == 16 and np.array_equal(tb.levels, ck["octree_levels"])
    assert np.array_equal(tb.coords, ck["octree_coords"])
    assert np.array_equal(rec_b.opt["object.sdf"].numpy(), ck["p_sdf"])
    assert abs(tb.n_leaves - tree.n_leaves) < 0.02 * tree.n_leaves
    rec_b.run(progress=False)
    assert rec_b.shape.octree.n_leaves == tb.n_leaves  # not refined again
    assert is_closed_manifold(rec_b.final_mesh()[1])


def test_the_surface_never_reaches_the_box_and_stays_closed(tmp_path):
    """The vertices on the box's faces are kept outside after every step
    (:meth:`Loop.keep_faces_outside`): a start that crosses the box (a
    square prism along z, open at both ends) is closed after one step, and
    stays closed; the rest of the SDF is left as Adam made it."""
    from helpers import is_closed_manifold
    from mi_flexicubes.grid import Grid
    from mi_flexicubes.shape import BOX_FACE_SDF

    res = 16
    p = Grid.create(res).vertex_positions_numpy()
    prism = (np.max(np.abs(p[:, :2]), axis=1) - 0.5).astype(np.float32)
    np.save(tmp_path / "prism.npy", prism)
    rec = Reconstruction(SPOT, str(tmp_path / "a"), small(init=str(tmp_path / "prism.npy"), iters=3,
                                                         snapshot_every=0, drop_floaters=False))
    _, f0 = rec.final_mesh()
    assert not is_closed_manifold(f0)  # the start is open at z = -1 and 1
    rec.run(progress=False)
    _, f1 = rec.final_mesh()
    assert is_closed_manifold(f1)
    sdf = rec.opt["object.sdf"].numpy()
    face = np.any(np.abs(np.abs(p) - 1.0) < 1e-6, axis=1)
    assert np.all(sdf[face] >= BOX_FACE_SDF) and np.any(sdf[~face] < 0)


def dr_width(x):
    import drjit as dr

    return dr.width(x)


def test_refine_options_are_checked(tmp_path):
    with pytest.raises(RunError, match="refine_at"):
        Reconstruction(SPOT, str(tmp_path / "a"), small(refine_at=(30,)))
    with pytest.raises(RunError, match="refine_fraction"):
        Reconstruction(SPOT, str(tmp_path / "b"), small(refine_at=(5,), refine_fraction=0.0))
    with pytest.raises(RunError, match="tets"):
        Reconstruction(SPOT, str(tmp_path / "c"), small(refine_at=(5,), tets=True))
    assert not (tmp_path / "c").exists()
    with pytest.raises(RunError, match="lr_decay"):
        Reconstruction(SPOT, str(tmp_path / "f"), small(lr_decay=-1.0))
    with pytest.raises(RunError, match="sdf_loss"):
        Reconstruction(SPOT, str(tmp_path / "d"), small(w_sdf=1.0, sdf_loss="points"))
    with pytest.raises(RunError, match="sdf_samples"):
        Reconstruction(SPOT, str(tmp_path / "e"), small(w_sdf=1.0, sdf_samples=0))
    with pytest.raises(RunError, match="sdf_scale"):
        Reconstruction(SPOT, str(tmp_path / "g"), small(w_sdf=1.0, sdf_scale=0.0))
    with pytest.raises(RunError, match="sdf_scale: applies to the grid"):
        Reconstruction(SPOT, str(tmp_path / "h"), small(w_sdf=1.0, sdf_loss="mesh", sdf_scale=3.0))
    assert not (tmp_path / "g").exists() and not (tmp_path / "h").exists()


@pytest.mark.parametrize("option", [dict(w_dev=-1.0), dict(w_sdf=float("nan")), dict(w_mask=float("inf")),
                                    dict(lr_sdf=0.0), dict(lr_weights=-0.01)])
def test_negative_or_non_finite_weights_are_refused(tmp_path, option):
    (name, value), = option.items()
    with pytest.raises(RunError, match=f"{name}: expected a (finite number|number >= 0|number > 0), got"):
        Reconstruction(SPOT, str(tmp_path / "w"), small(**option))
    assert not (tmp_path / "w").exists()


def test_split_backward_of_the_refinement_window_equals_one_backward(tmp_path):
    """Before a refinement ``Reconstruction.step`` backpropagates the image
    loss first (to read its SDF gradient) and the regularisers second; the
    sum must be the gradient of the one combined backward of other steps."""
    import drjit as dr

    cfg = small(iters=10, snapshot_every=0)
    grads = {}
    for tracking in (False, True):
        rec = Reconstruction(SPOT, str(tmp_path / f"t{int(tracking)}"), cfg)
        rec.loop.tracking = lambda it, t=tracking: t
        seen = {}
        rec.opt.step = lambda rec=rec, seen=seen: seen.update(sdf=dr.grad(rec.opt["object.sdf"]).numpy().copy())
        rec.step(0)
        grads[tracking] = seen["sdf"]
        if tracking:
            image_only = rec.loop.image_gradient
    scale = np.abs(grads[False]).max()
    assert scale > 0
    assert np.allclose(grads[True], grads[False], atol=1e-4 * scale)
    # the image part alone was read, and the regularisers did contribute
    assert image_only is not None and image_only.max() > 0
    assert not np.allclose(image_only, np.abs(grads[False]), atol=1e-3 * scale)


def test_refinement_with_the_sdf_loss_and_depth(tmp_path):
    """After a refinement the SDF loss interpolates in the octree's leaves and
    the sign regulariser runs over its edges; with depth on."""
    cfg = small(iters=12, refine_at=(5,), refine_window=3, w_sdf=2000.0, sdf_loss="grid", snapshot_every=0)
    rec = Reconstruction(SPOT, str(tmp_path / "r"), cfg)
    rec.run(progress=False)
    h = rec.loss_history()
    assert rec.shape.octree is not None
    after = h["iteration"] >= 5
    assert np.all(np.isfinite(h["loss"][after])) and np.all(h["sdf"][after] > 0) and np.all(h["sign"][after] > 0)
    # the octree SDF loss matches a direct evaluation of the constrained field
    tree = rec.shape.octree
    assert rec.shape.extractor is tree
    pick = np.arange(50)
    points = rec.sdf_loss.points[pick]
    s, _ = tree.constrained(rec.shape.sdf)
    got = rec.sdf_loss.interpolate(tree, s, pick).numpy()
    assert np.allclose(tree.interpolate(rec.shape.sdf, points).numpy(), got, atol=1e-6)
    s = s.numpy()
    leaf = tree.locate(points)
    u = (points - tree.leaf_min[leaf]) / tree.leaf_sizes[leaf]
    want = np.zeros(len(pick))
    for c in range(8):
        o = np.array([c & 1, (c >> 1) & 1, (c >> 2) & 1])
        want += np.prod(np.where(o == 1, u, 1 - u), axis=1) * s[tree.topology["leaf_corners"][leaf, c]]
    assert np.allclose(got, want, atol=1e-5)


def test_drop_bubbles_writes_the_outputs_without_them(tmp_path):
    """With ``drop_bubbles`` the final mesh, its metrics and the report lose
    the bubble a flipped grid vertex makes; the option is not part of the
    run's identity, so a finished run resumed with it writes its outputs
    again."""
    import mitsuba as mi
    import trimesh

    from mi_flexicubes.bubbles import count_bubbles
    from mi_flexicubes.metrics import count_components

    # from the sphere: its short fit is far from the bubble's site
    cfg = small(iters=4, snapshot_every=0, drop_floaters=False, init="sphere")
    rec = Reconstruction(SPOT, str(tmp_path / "a"), cfg)
    base = rec.run(progress=False)
    sdf = rec.opt["object.sdf"].numpy()
    grid = rec.shape.fc.grid
    own = count_bubbles(grid, mi.Float(sdf))  # bubbles the short fit made itself
    far = int(np.argmin(np.linalg.norm(grid.vertex_positions_numpy() - [0.0, 0.0, -0.875], axis=1)))
    assert sdf[far] > 0  # outside the shape, with its six neighbours
    sdf[far] = -0.05
    rec.opt["object.sdf"] = mi.Float(sdf)
    with_bubble = rec.finish()
    assert with_bubble["metrics"]["components"] == base["metrics"]["components"] + 1
    assert "bubbles_removed" not in with_bubble
    rec.cfg = FitConfig(**{**cfg.__dict__, "drop_bubbles": True})
    without = rec.finish()
    # each bubble's six grid edges give one quad each: 12 triangles
    assert without["bubbles_removed"] == own + 1
    assert without["faces"] == with_bubble["faces"] - 12 * (own + 1)
    assert without["metrics"]["components"] <= base["metrics"]["components"]
    assert without["metrics"]["components"] >= without["metrics"]["components_reference"]
    mesh = trimesh.load(str(tmp_path / "a" / "mesh.ply"), process=False)
    assert count_components(mesh.vertices, mesh.faces) == without["metrics"]["components"]
    assert len(mesh.faces) == without["faces"]
    # an output option: a finished run resumed with it is the same run (from
    # its checkpoint, without the flipped vertex)
    again = fit(SPOT, str(tmp_path / "a"), small(iters=4, snapshot_every=0, drop_bubbles=True, drop_floaters=False,
                                                       init="sphere"),
                resume=True,
                progress=False)
    assert again["bubbles_removed"] == own and again["faces"] == base["faces"] - 12 * own
    with pytest.raises(RunError, match="drop_bubbles"):
        Reconstruction(SPOT, str(tmp_path / "b"), small(refine_at=(2,), drop_bubbles=True))


def test_mesh_ply_splits_by_angle_and_collapses_needles_by_default(tmp_path):
    """mesh.ply takes the "angle" split and collapses needle edges
    (metrics.json's ``slivers`` says how many, and SA<10 before and after);
    ``split="gamma"`` with ``collapse_slivers`` off writes the paper's
    extraction as it is; output options, so the same run."""
    import mitsuba as mi
    import trimesh

    import mi_flexicubes as mf
    from mi_flexicubes.slivers import min_angles

    from helpers import is_closed_manifold

    assert FitConfig().split == "angle" and FitConfig().collapse_slivers
    cfg = small(iters=20, snapshot_every=0, drop_floaters=False)
    rec = Reconstruction(SPOT, str(tmp_path / "a"), cfg)
    rep = rec.run(progress=False)
    sl = rep["slivers"]
    assert sl["split"] == "angle" and sl["collapsed_edges"] > 0
    assert sl["sa_lt_10deg_pct_after"] < sl["sa_lt_10deg_pct_before"]
    assert sl["sa_lt_10deg_pct_after"] == pytest.approx(rep["metrics"]["sa_lt_10deg_pct"])
    mesh = trimesh.load(str(tmp_path / "a" / "mesh.ply"), process=False)
    assert is_closed_manifold(np.asarray(mesh.faces)) and mesh.is_winding_consistent
    rec.cfg = FitConfig(**{**cfg.__dict__, "split": "gamma", "collapse_slivers": False})
    raw = rec.finish()
    assert raw["slivers"]["split"] == "gamma" and raw["slivers"]["collapsed_edges"] == 0
    assert raw["slivers"]["sa_lt_10deg_pct_before"] == raw["slivers"]["sa_lt_10deg_pct_after"]
    assert raw["slivers"]["sa_lt_10deg_pct_after"] == pytest.approx(raw["metrics"]["sa_lt_10deg_pct"])
    p = {k: rec.opt[f"object.{k}"] for k in ("sdf", "alpha", "beta", "gamma", "deform")}
    v, f = mf.FlexiCubes(cfg.res).extract(p["sdf"], alpha=p["alpha"], beta=p["beta"], gamma=p["gamma"],
                                          deform=p["deform"]).numpy()
    assert raw["faces"] == len(f)
    assert rep["faces"] == raw["faces"] - 2 * sl["collapsed_edges"]
    assert raw["metrics"]["sa_lt_10deg_pct"] == pytest.approx(100 * np.mean(min_angles(v, f) < 10))
    assert raw["metrics"]["sa_lt_10deg_pct"] > rep["metrics"]["sa_lt_10deg_pct"]


def test_floaters_are_removed_by_default_and_reported(tmp_path):
    """A piece of surface no training view supports (a bubble outside the
    shape, and a hollow inside it that no view sees) is not in mesh.ply and
    metrics.json counts it; ``drop_floaters`` off keeps it; an output
    option, so the same run."""
    import mitsuba as mi
    import trimesh

    from mi_flexicubes.metrics import count_components

    # from the sphere: its short fit is far from the bubble's site
    cfg = small(iters=4, snapshot_every=0, drop_floaters=False, init="sphere")
    rec = Reconstruction(SPOT, str(tmp_path / "a"), cfg)
    kept = rec.run(progress=False)
    sdf = rec.opt["object.sdf"].numpy()
    p = rec.shape.fc.grid.vertex_positions_numpy()
    far = int(np.argmin(np.linalg.norm(p - [0.0, 0.0, -0.875], axis=1)))
    assert sdf[far] > 0
    sdf[far] = -0.05  # a bubble outside the object
    inner = int(np.argmin(np.linalg.norm(p - [0.0, 0.0, 0.0], axis=1)))
    assert sdf[inner] < 0 and (p[inner] ** 2).sum() < 0.01
    sdf[inner] = 0.05  # a hollow inside it: hidden from every view
    rec.opt["object.sdf"] = mi.Float(sdf)
    both = rec.finish()
    # found and reported, not removed
    assert both["floaters"]["removed_components"] == both["floaters"]["removed_faces"] == 0
    assert both["floaters"]["unsupported_components"] >= 2
    assert both["metrics"]["components"] == kept["metrics"]["components"] + 2
    rec.cfg = FitConfig(**{**cfg.__dict__, "drop_floaters": True})
    clean = rec.finish()
    assert clean["floaters"]["removed_components"] == (both["floaters"]["unsupported_components"]
                                                        + both["floaters"]["too_small"])
    assert clean["floaters"]["components"] == both["metrics"]["components"]
    assert clean["metrics"]["components"] == both["metrics"]["components"] - clean["floaters"]["removed_components"]
    assert clean["faces"] == both["faces"] - clean["floaters"]["removed_faces"]
    assert clean["metrics"]["components"] >= 1
    mesh = trimesh.load(str(tmp_path / "a" / "mesh.ply"), process=False)
    assert count_components(mesh.vertices, mesh.faces) == clean["metrics"]["components"]
    assert FitConfig().drop_floaters  # on by default


def test_progress_is_a_bar_on_a_terminal_and_few_lines_in_a_log():
    import io

    from mi_flexicubes.fit import Progress

    log = io.StringIO()
    bar = Progress(200, stream=log)
    for it in range(200):
        bar.update(it, 1.0 / (it + 1))
    lines = log.getvalue().splitlines()
    # the first iteration, every twentieth of the run (the last among them)
    assert len(lines) == 21 and "\r" not in log.getvalue()
    assert lines[0].startswith("[fit] 1/200 loss 1.00000") and lines[-1].startswith("[fit] 200/200 loss 0.00500")
    assert all("s/it" in ln and "left" in ln for ln in lines)

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    bar = Progress(10, start=5, stream=term)
    for it in range(5, 10):
        bar.update(it, 0.5)
    out = term.getvalue()
    assert out.count("\r") == 5 and out.endswith("\n") and "10/10" in out


def test_checkpoints_rely_on_the_adam_state_layout_they_were_written_for(tmp_path):
    """The one place that reads Adam's moments (recon.rundir) checks their
    layout: a Dr.Jit whose Optimizer.state differs fails loudly here, and
    the moments written are the ones read back."""
    import mitsuba as mi

    from mi_flexicubes.recon.rundir import adam_moments, set_adam_moments

    opt = mi.ad.Adam(lr=0.1)
    opt["x"] = mi.Float([1.0, 2.0, 3.0])
    import drjit as dr

    dr.backward(dr.sum(dr.square(opt["x"])))
    opt.step()
    got = adam_moments(opt, "x")
    assert set(got) == {"t", "m", "v"} and np.abs(got["m"]).max() > 0
    other = mi.ad.Adam(lr=0.1)
    other["x"] = mi.Float([1.0, 2.0, 3.0])
    set_adam_moments(other, "x", got["t"], got["m"], got["v"])
    again = adam_moments(other, "x")
    for k in got:
        assert np.allclose(got[k], again[k])
    other.state["x"] = other.state["x"][:3]
    with pytest.raises(RuntimeError, match="not laid out as in Dr.Jit 1.5"):
        adam_moments(other, "x")


def test_the_library_fit_selects_a_variant_where_none_is_set(tmp_path):
    """``fit()`` in a fresh interpreter, no variant set: it picks one as the
    command line does (not a Mitsuba error about an unset variant)."""
    import subprocess
    import sys

    code = ("import mitsuba as mi; from mi_flexicubes.fit import FitConfig, fit; "
            f"r = fit({SPOT!r}, {str(tmp_path / 'out')!r}, FitConfig(res=8, iters=2, views=2, image_size=16, "
            "spp=1, snapshot_every=0), progress=False); print(mi.variant(), r['iterations'])")
    env = {k: v for k, v in os.environ.items() if k != "MI_FLEXICUBES_VARIANT"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split()[-2:] == ["llvm_ad_rgb", "2"] or p.stdout.split()[-2] == "cuda_ad_rgb"


def test_hull_init_starts_from_the_visual_hull_of_the_training_masks(tmp_path):
    """``init="hull"``: the first mesh is the masks' visual hull, much
    closer to the reference than the sphere and around it; the fit runs
    and resumes from it."""
    import trimesh

    def start(init, out):
        rec = Reconstruction(SPOT, str(tmp_path / out), small(init=init, views=8, iters=10))
        v, f = rec.final_mesh()
        rv, rf = rec.ref_mesh
        return rec, mesh_metrics((v - rec.center) * rec.scale, f, rv, rf, n_points=20000), (v, f)

    rec, hull, (v, f) = start("hull", "h")
    _, sphere, _ = start("sphere", "s")
    assert hull["cd"] < 0.25 * sphere["cd"]
    ref = trimesh.load(SPOT, force="mesh", process=False)
    assert trimesh.Trimesh(v, f, process=False).volume > 0.9 * ref.volume  # a hull: around the object
    rec.run(progress=False)
    again = fit(SPOT, str(tmp_path / "h"), small(init="hull", views=8, iters=10), resume=True, progress=False)
    assert again["iterations"] == 10 and again["faces"] > 0
