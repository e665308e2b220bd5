"""extract --mesh / --grid / --run and mi_flexicubes.mesh_grid."""

import json

import numpy as np
import pytest
import trimesh
from helpers import brute_force_sq_distances

import mi_flexicubes as mf
from mi_flexicubes import mesh_grid, resources
from mi_flexicubes.cli import main
from mi_flexicubes.metrics import mesh_metrics


def _run(argv, capsys):
    rc = main(argv)
    out = capsys.readouterr()
    return rc, (json.loads(out.out) if rc == 0 else None), out.err


def _closed(path):
    tm = trimesh.load(path, process=False)
    tm.merge_vertices()
    return tm


def test_closed_mesh_extracts_close_to_itself():
    ref = trimesh.load(resources.demo_mesh(), process=False, force="mesh")
    sdf, bbox, info = mesh_grid.grid_sdf(ref.vertices, ref.faces, 40)
    assert info["sign"]["leaky_components"] == 0 and info["mesh"]["repaired"] == []
    v, f = mf.FlexiCubes(40, bbox=bbox).extract(sdf).numpy()
    m = mesh_metrics(v, f, *mesh_grid.prepare_mesh(ref.vertices, ref.faces, False)[:2], n_points=30000)
    assert m["cd"] < 3e-5 and m["f1"] > 0.4 and m["boundary_edges"] == 0
    # exact distance at the vertices near the surface (brute force over every triangle)
    n = 41
    near = np.flatnonzero(np.abs(sdf) < 1.5 * info["cell"])[::50][:100]
    ax = [np.linspace(bbox[0][k], bbox[1][k], n) for k in range(3)]
    i, j, k = near % n, (near // n) % n, near // (n * n)
    p = np.stack([ax[0][i], ax[1][j], ax[2][k]], 1)
    d = np.sqrt(brute_force_sq_distances(ref.vertices, ref.faces, p).min(axis=1))
    assert np.allclose(np.abs(sdf[near]), d, atol=1e-5)


def _sphere(sub=3, r=0.7):
    return trimesh.creation.icosphere(subdivisions=sub, radius=r)


def test_hole_and_flipped_faces_give_a_closed_inside(tmp_path, capsys):
    s = _sphere()
    vol = 4 / 3 * np.pi * 0.7 ** 3
    holed = trimesh.Trimesh(s.vertices, np.delete(s.faces, [0, 1, 2, 3], axis=0), process=False)
    f = s.faces.copy()
    flip = np.random.default_rng(0).random(len(f)) < 0.3
    f[flip] = f[flip][:, ::-1]
    flipped = trimesh.Trimesh(s.vertices, f, process=False)
    for name, mesh, word in (("holed", holed, "not watertight"), ("flipped", flipped, "inconsistent winding")):
        src, out = tmp_path / f"{name}.ply", tmp_path / f"{name}_out.ply"
        mesh.export(src)
        rc, st, err = _run(["extract", "--mesh", str(src), "--res", "24", "--out", str(out)], capsys)
        assert rc == 0, err
        assert st["watertight"] and st["closed_unmerged"] and st["winding_consistent"], name
        assert any(word in r for r in st["repaired"]), st["repaired"]
        tm = _closed(out)
        assert tm.is_watertight and abs(tm.volume - vol) < 0.08 * vol, (name, tm.volume)
    assert st["input"]["faces_reoriented"] == int(flip.sum()) or st["input"]["faces_reoriented"] == int((~flip).sum())


def test_library_sign_inside_with_a_hole():
    s = _sphere()
    f = np.delete(s.faces, [0, 1, 2], axis=0)
    sdf, bbox, info = mesh_grid.grid_sdf(s.vertices, f, 20)
    c = sdf.reshape(21, 21, 21)[10, 10, 10]  # the box's centre is the sphere's
    assert c < -0.6 and info["mesh"]["boundary_edges"] > 0


def _corner_error(path, corners):
    v = trimesh.load(path, process=False).vertices
    return float(np.mean([np.min(np.linalg.norm(v - c, axis=1)) for c in corners]))


def test_qef_keeps_box_corners_sharper(tmp_path, capsys):
    box = trimesh.creation.box(extents=(1.2, 1.0, 0.8))
    rot = trimesh.transformations.euler_matrix(0.3, 0.5, 0.2)
    box.apply_transform(rot)
    box = box.subdivide().subdivide()
    src = tmp_path / "box.ply"
    box.export(src)
    corners = trimesh.bounds.corners(np.array([[-0.6, -0.5, -0.4], [0.6, 0.5, 0.4]])) @ rot[:3, :3].T
    errs = {}
    for qef in (False, True):
        out = tmp_path / f"box_{qef}.ply"
        rc, st, err = _run(["extract", "--mesh", str(src), "--res", "16", "--out", str(out)]
                           + (["--qef"] if qef else []), capsys)
        assert rc == 0 and st["closed_unmerged"], err
        errs[qef] = _corner_error(out, corners)
    assert errs[True] < 0.5 * errs[False], errs


def test_grid_file_ij_and_flat(tmp_path, capsys):
    shape, lo, hi = (17, 21, 25), np.array([-1.0, -1.2, -1.5]), np.array([1.0, 1.2, 1.5])
    ax = [np.linspace(lo[k], hi[k], shape[k]) for k in range(3)]
    x, y, z = np.meshgrid(*ax, indexing="ij")
    sdf = np.sqrt(x ** 2 + y ** 2 + z ** 2) - 0.8
    np.save(tmp_path / "g.npy", sdf.astype(np.float32))
    out = tmp_path / "g.ply"
    bb = [str(t) for t in (*lo, *hi)]
    rc, st, err = _run(["extract", "--grid", str(tmp_path / "g.npy"), "--bbox", *bb, "--out", str(out)], capsys)
    assert rc == 0 and st["watertight"], err
    r = np.linalg.norm(trimesh.load(out, process=False).vertices, axis=1)
    assert np.all(np.abs(r - 0.8) < 0.03)
    # n^3 values, x fastest (npz with key 'sdf'), on the default box [-1, 1]^3
    a = np.linspace(-1, 1, 17)
    x, y, z = np.meshgrid(a, a, a, indexing="ij")
    g = (np.sqrt((x - 0.2) ** 2 + y ** 2 + z ** 2) - 0.5).astype(np.float32)
    np.savez(tmp_path / "f.npz", sdf=g.transpose(2, 1, 0).ravel())
    rc, st, err = _run(["extract", "--grid", str(tmp_path / "f.npz"), "--out", str(out)], capsys)
    assert rc == 0, err
    v = trimesh.load(out, process=False).vertices
    assert abs(v[:, 0].mean() - 0.2) < 0.02 and np.all(np.abs(np.linalg.norm(v - [0.2, 0, 0], axis=1) - 0.5) < 0.03)
    rc, _, err = _run(["extract", "--grid", str(tmp_path / "f.npz"), "--bbox", "1", "1", "1", "0", "0", "0"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "--bbox" in err
    np.save(tmp_path / "bad.npy", np.zeros(10, np.float32))
    rc, _, err = _run(["extract", "--grid", str(tmp_path / "bad.npy")], capsys)
    assert rc == 2 and "--grid" in err


def test_empty_results_exit_3(tmp_path, capsys):
    src = tmp_path / "s.ply"
    _sphere(2).export(src)
    out = tmp_path / "o.ply"
    rc, _, err = _run(["extract", "--mesh", str(src), "--res", "1", "--out", str(out)], capsys)
    assert rc == 3 and "EMPTY" in err and not out.exists()
    np.save(tmp_path / "pos.npy", np.ones((5, 5, 5), np.float32))
    rc, _, err = _run(["extract", "--grid", str(tmp_path / "pos.npy"), "--out", str(out)], capsys)
    assert rc == 3 and "EMPTY" in err and not out.exists()
    rc, _, err = _run(["extract", "--mesh", str(src), "--grid", str(tmp_path / "pos.npy")], capsys)
    assert rc == 2 and "one of" in err


def test_run_checkpoint_maps_back_onto_mesh_ply(tmp_path, capsys):
    from mi_flexicubes.fit import FitConfig, fit

    # the run's mesh.ply as extracted: the paper's split, nothing collapsed or removed
    cfg = FitConfig(res=16, iters=10, views=4, image_size=32, batch=2, spp=2, checkpoint_every=10,
                    snapshot_every=10, split="gamma", collapse_slivers=False, drop_floaters=False)
    run = tmp_path / "run"
    fit(resources.demo_mesh(), str(run), cfg, progress=False)
    out = tmp_path / "re.ply"
    rc, st, err = _run(["extract", "--run", str(run), "--out", str(out)], capsys)
    assert rc == 0, err
    assert st["res"] == 16 and st["iteration"] == 10
    a = trimesh.load(run / "mesh.ply", process=False)
    b = trimesh.load(out, process=False)
    assert a.vertices.shape == b.vertices.shape
    assert np.allclose(a.vertices, b.vertices, atol=1e-4 * np.ptp(a.vertices))
    assert np.array_equal(a.faces, b.faces)


@pytest.mark.parametrize("argv,flag", [(["--shape", "torus", "--qef", "--bbox", "0", "0", "0", "1", "1", "1"], "--bbox"),
                                       (["--run", "/nonexistent"], "--run"),
                                       (["--mesh", "/nonexistent.obj"], "--mesh")])
def test_usage_errors_name_the_flag(argv, flag, capsys):
    rc, _, err = _run(["extract", *argv], capsys)
    assert rc == 2 and err.startswith(f"mi-flexicubes extract: {flag}") and err.count("\n") == 1


def test_run_refuses_octree_checkpoints(tmp_path, capsys):
    np.savez(tmp_path / "checkpoint.npz", p_sdf=np.zeros(27, np.float32), octree_levels=np.zeros(1),
             octree_coords=np.zeros((1, 3)), frame_scale=1.0, frame_center=np.zeros(3))
    rc, _, err = _run(["extract", "--run", str(tmp_path)], capsys)
    assert rc == 2 and "octree" in err and err.count("\n") == 1


def test_extract_split_option(tmp_path, capsys):
    from mi_flexicubes.slivers import min_angles

    share = {}
    for split in ("gamma", "angle"):
        out = tmp_path / f"{split}.ply"
        rc, st, err = _run(["extract", "--shape", "ring", "--res", "64", "--split", split, "--out", str(out)], capsys)
        assert rc == 0, err
        m = trimesh.load(out, process=False)
        assert m.is_watertight and m.is_winding_consistent
        share[split] = np.mean(min_angles(np.asarray(m.vertices), np.asarray(m.faces)) < 10)
    assert share["angle"] < share["gamma"]
