"""The free-space term (``w_free``, :class:`~mi_flexicubes.recon.losses.FreeSpaceLoss`):
its points lie where the training views see through, the inside of an open
cup among them; it is zero for a fit that leaves them outside and pushes
the SDF up where it does not."""

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
import trimesh

from mi_flexicubes.fit import FitConfig, Reconstruction
from mi_flexicubes.recon.losses import FREE_MARGIN

pytestmark = pytest.mark.slow  # each test renders references


def small(**kw):
    base = dict(res=24, iters=3, views=8, image_size=48, spp=1, checkpoint_every=1, snapshot_every=0, w_free=1.0)
    base.update(kw)
    return FitConfig(**base)


def cup(path, r=0.6, h=1.2, n=48):
    """An open cup: a cylinder's side and bottom, no top, one sheet."""
    tm = trimesh.creation.cylinder(radius=r, height=h, sections=n)
    top = tm.vertices[tm.faces].mean(1)[:, 2] > h / 2 - 1e-6
    tm.update_faces(~top)
    tm.remove_unreferenced_vertices()
    tm.export(path)
    return path


def in_frame(rec, points):
    """Grid-frame points in the reference's coordinates."""
    return np.asarray(points, np.float64) / rec.scale + rec.center


@pytest.mark.parametrize("depth", [True, False])
def test_pool_points_are_outside_a_sphere(tmp_path, depth):
    path = str(tmp_path / "sphere.ply")
    trimesh.creation.icosphere(subdivisions=4, radius=0.5).export(path)
    rec = Reconstruction(path, str(tmp_path / "run"), small(depth=depth))
    pts = rec.free_loss.points
    assert len(pts) > 100000
    r = np.linalg.norm(in_frame(rec, pts), axis=1)
    assert r.min() > 0.5 * 1.001  # no point the views see through is inside
    if depth:
        # with depth the seen space reaches to the margin in front of the
        # surface (along grazing rays the distance is less than the margin)
        cell_ref = float(rec.shape.fc.grid.cell[0]) / rec.scale
        assert r.min() < 0.5 + FREE_MARGIN * cell_ref


def test_open_cup_inside_is_free_with_depth_and_not_with_masks_only(tmp_path):
    path = cup(str(tmp_path / "cup.ply"))
    inside = {}
    for depth in (True, False):
        rec = Reconstruction(path, str(tmp_path / f"run{depth}"), small(depth=depth, views=16))
        p = in_frame(rec, rec.free_loss.points)
        inside[depth] = np.mean((np.hypot(p[:, 0], p[:, 1]) < 0.5) & (np.abs(p[:, 2]) < 0.5))
    # the views above see into the cup: with depth its inside is free
    # space; the masks cover it in every view, so masks alone say nothing
    assert inside[True] > 0.01 and inside[False] == 0.0


def test_term_is_zero_outside_and_pushes_the_sdf_up_inside(tmp_path):
    path = str(tmp_path / "sphere.ply")
    trimesh.creation.icosphere(subdivisions=4, radius=0.5).export(path)
    rec = Reconstruction(path, str(tmp_path / "run"), small())
    cells, grid = rec.shape.extractor, rec.shape.fc.grid
    gv = rec.shape.fc.grid_vertices
    x = in_frame(rec, np.stack([np.asarray(gv[a].numpy()) for a in range(3)], 1))
    exact = np.linalg.norm(x, axis=1) - 0.5
    rng = np.random.default_rng(0)
    assert float(rec.free_loss(rng, cells, mi.Float(exact.astype(np.float32)))[0]) == 0.0
    big = mi.Float((np.linalg.norm(x, axis=1) - 0.8).astype(np.float32))
    dr.enable_grad(big)
    loss = rec.free_loss(np.random.default_rng(0), cells, big)
    assert float(loss[0]) > 0.0
    dr.backward(loss)
    g = np.asarray(dr.grad(big).numpy())
    assert (g <= 0).all() and (g < 0).any()  # descent raises the SDF: outward
    # vertices with a gradient lie in the shell the larger sphere wrongly fills
    r = np.linalg.norm(x, axis=1)[g < 0]
    assert r.min() > 0.5 - 2 * float(grid.cell[0]) / rec.scale and r.max() < 0.8 + 2 * float(grid.cell[0]) / rec.scale


def test_a_fit_with_the_term_records_it_and_resumes(tmp_path):
    path = cup(str(tmp_path / "cup.ply"))
    out = tmp_path / "run"
    rec = Reconstruction(path, str(out), small(iters=4))
    rec.run(progress=False)
    free = rec.loss_history()["free"]
    assert free.shape == (4,) and free[0] > 0  # the initial sphere fills the cup
    again = Reconstruction(path, str(out), small(iters=6), resume=True)
    assert again.loop.start == 4
    # without the option the term is off and its column zero
    off = Reconstruction(path, str(tmp_path / "off"), small(iters=2, w_free=0.0))
    assert off.free_loss is None
    off.run(progress=False)
    assert (off.loss_history()["free"] == 0).all()
