"""init="hull": the visual hull of the masks as the initial SDF."""

import numpy as np
import pytest

from mi_flexicubes.grid import Grid
from mi_flexicubes.recon.cameras import Camera
from mi_flexicubes.recon.config import FitConfig, RunError, validate
from mi_flexicubes.recon.references import visual_hull_sdf

R = 0.5  # the ball's radius


def _camera(origin, target=(0, 0, 0), up=(0, 0, 1)):
    import mitsuba as mi

    if abs(np.dot(np.asarray(origin, float) / np.linalg.norm(origin), up)) > 0.9:
        up = (0, 1, 0)
    m = np.array(mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up).matrix, np.float64)
    return Camera(m, 40.0, 96, 96)


def _ball_mask(cam, n=200_000, seed=0):
    """The ball's silhouette in ``cam``: pixels hit by projected points of its volume."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p *= (R * rng.uniform(0, 1, n) ** (1 / 3) / np.linalg.norm(p, axis=1))[:, None]
    uv, z = cam.project(p)
    m = np.zeros((cam.height, cam.width), np.float32)
    ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (z > 0) & (ix >= 0) & (iy >= 0) & (ix < cam.width) & (iy < cam.height)
    m[iy[ok], ix[ok]] = 1.0
    return m


def _six_views():
    cams = [_camera(tuple(3.0 * s * np.eye(3)[a])) for a in range(3) for s in (1, -1)]
    return cams, [_ball_mask(c) for c in cams]


def test_the_hull_holds_the_ball_and_is_carved_away_from_it():
    grid = Grid.create(24)
    cams, masks = _six_views()
    s = visual_hull_sdf(cams, masks, grid)
    p = grid.vertex_positions_numpy()
    r = np.linalg.norm(p, axis=1)
    assert s.shape == (grid.n_vertices,) and s.dtype == np.float32
    assert np.all(s[r < R - 2 * grid.cell[0]] < 0)  # every part the masks see is inside
    assert np.all(s[r > 1.5 * R] > 0)  # the views carve what lies off the silhouettes
    assert s[np.argmin(r)] < -0.3  # a signed distance: deep inside at the centre
    far = np.max(p, axis=1) > 0.95
    assert np.all(s[far] > 0.3)


def test_a_view_that_does_not_see_a_vertex_does_not_carve_it():
    grid = Grid.create(16)
    cams, masks = _six_views()
    s = visual_hull_sdf(cams, masks, grid)
    away = _camera((0.0, 0.0, 3.0), target=(0.0, 0.0, 6.0))  # looks away from the object
    s2 = visual_hull_sdf(cams + [away], masks + [np.zeros((96, 96), np.float32)], grid)
    np.testing.assert_array_equal(s, s2)


def test_a_few_wrong_masks_do_not_tunnel_through_the_hull_unless_the_vote_is_off():
    grid = Grid.create(24)
    p = grid.vertex_positions_numpy()
    r = np.linalg.norm(p, axis=1)
    cams, masks = _six_views()
    # one view's mask misses a disc on the ball: its ray cone would carve a tunnel
    bad = [m.copy() for m in masks]
    yy, xx = np.mgrid[:96, :96]
    bad[0][(xx - 48) ** 2 + (yy - 48) ** 2 < 8 ** 2] = 0.0
    deep = r < R - 2 * grid.cell[0]
    s = visual_hull_sdf(cams, bad, grid)
    assert np.all(s[deep] < 0)
    clean = visual_hull_sdf(cams, masks, grid) < 0
    assert np.all(clean[s < 0]) and np.mean((s < 0)[clean]) > 0.98  # a few vertices at the rim, no tunnel
    # the vote is what keeps it: the strict hull (tolerance 0) is tunnelled
    strict = visual_hull_sdf(cams, bad, grid, tolerance=0.0)
    assert np.any(strict[deep] > 0)
    # two of the six views (the +x and -x ones, along one line through the
    # ball), more than a quarter: a tunnel
    bad[1][(xx - 48) ** 2 + (yy - 48) ** 2 < 8 ** 2] = 0.0
    assert np.any(visual_hull_sdf(cams, bad, grid)[deep] > 0)


def test_carved_space_that_the_hull_encloses_is_filled(monkeypatch):
    import scipy.ndimage

    grid = Grid.create(24)
    cams, masks = _six_views()
    yy, xx = np.mgrid[:96, :96]
    disc = (xx - 48) ** 2 + (yy - 48) ** 2 < 8 ** 2
    # the +x and +y views miss a disc at the centre: their rays cross only
    # inside the ball, where two of six views vote the vertices out
    bad = [m.copy() for m in masks]
    for i in (0, 2):
        bad[i][disc] = 0.0
    p = grid.vertex_positions_numpy()
    deep = np.linalg.norm(p, axis=1) < R - 2 * grid.cell[0]
    s = visual_hull_sdf(cams, bad, grid)
    assert np.all(s[deep] < 0)
    # the filling is what keeps it: without it the crossing is a cavity
    monkeypatch.setattr(scipy.ndimage, "binary_fill_holes", lambda a: a)
    hollow = visual_hull_sdf(cams, bad, grid)
    assert np.any(hollow[deep] > 0)


def test_an_empty_hull_is_a_clear_error_and_the_option_is_checked():
    grid = Grid.create(16)
    cams, masks = _six_views()
    masks[2] = np.zeros_like(masks[2])
    masks[4] = np.zeros_like(masks[4])  # two of six views: more than the tolerance
    with pytest.raises(RunError, match="^init: the masks' visual hull has no grid vertex inside"):
        visual_hull_sdf(cams, masks, grid)
    validate(FitConfig(init="hull"))
    with pytest.raises(ValueError, match="'hull'"):
        validate(FitConfig(init="hul"))


def _sphere_views(open_cap: bool, out_dir):
    """Masks and depth of a sphere of radius R (its cap above z = R/2 cut
    off where ``open_cap``) from 14 views: the six axes and the eight
    corners, so that the upper ones look in through the opening."""
    import trimesh

    from mi_flexicubes.recon.references import render_references

    m = trimesh.creation.icosphere(subdivisions=4, radius=R)
    if open_cap:
        m = trimesh.Trimesh(m.vertices, m.faces[m.triangles_center[:, 2] < 0.5 * R], process=False)
    dirs = [3.0 * s * np.eye(3)[a] for a in range(3) for s in (1, -1)]
    dirs += [1.8 * np.array([x, y, z]) for x in (1, -1) for y in (1, -1) for z in (1, -1)]
    cams = [_camera(tuple(d)) for d in dirs]
    masks, depths = render_references(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32), cams,
                                      out_dir=str(out_dir), spp=4)
    return cams, masks, depths


def test_depth_carves_the_inside_that_an_opening_shows_and_keeps_a_closed_inside(tmp_path):
    grid = Grid.create(24)
    p = grid.vertex_positions_numpy()
    r = np.linalg.norm(p, axis=1)
    h = float(grid.cell[0])
    centre = r < 0.5 * R
    # closed: depth carves nothing the masks keep inside, deep inside stays inside
    cams, masks, depths = _sphere_views(open_cap=False, out_dir=tmp_path / 'closed')
    closed = visual_hull_sdf(cams, masks, grid, depths)
    assert np.all(closed[centre] < 0)
    assert np.all(closed[r < R - 2 * h] < 0)
    # open: the masks alone keep the inside; with depth it is empty, and the
    # sheet itself is kept (the vertices just within its lower half, which
    # the masks keep too)
    cams, masks, depths = _sphere_views(open_cap=True, out_dir=tmp_path / 'open')
    hull = visual_hull_sdf(cams, masks, grid)
    assert np.all(hull[centre] < 0)
    carved = visual_hull_sdf(cams, masks, grid, depths)
    assert np.all(carved[centre] > 0)
    inside = carved < 0
    assert inside.any() and np.all(np.abs(r[inside] - R) < 2.5 * h)
    lower = (r > R - h) & (r < R) & (p[:, 2] < 0)
    assert np.mean(hull[lower] < 0) > 0.7 and np.mean(inside[lower]) == np.mean(hull[lower] < 0)
    # the margin is what keeps the sheet: with none, most of it is carved too
    thin = visual_hull_sdf(cams, masks, grid, depths, margin=0.0)
    assert np.mean((thin < 0)[lower]) < np.mean(inside[lower])


def test_a_hull_that_fills_the_box_is_closed_at_its_faces():
    """Masks that cover every image keep every vertex: the box's faces are
    outside all the same, so that the extracted surface is closed."""
    import mitsuba as mi

    import mi_flexicubes as mf
    from helpers import is_closed_manifold

    grid = Grid.create(12)
    cams, masks = _six_views()
    full = [np.ones_like(m) for m in masks]
    s = visual_hull_sdf(cams, full, grid)
    p = grid.vertex_positions_numpy()
    face = np.any(np.abs(np.abs(p) - 1.0) < 1e-6, axis=1)
    assert np.all(s[face] > 0) and np.all(s[~face] < 0)
    v, f = mf.FlexiCubes(12).extract(mi.Float(s)).numpy()
    assert is_closed_manifold(f)
