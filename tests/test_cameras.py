"""Cameras and the camera formats of image folders: conventions checked on
points projected by hand and against Mitsuba's own rays, round trips through
every format (cameras project points to the same pixels, masks agree),
the error messages, held-out views, and short fits from each format."""

import json
import os
import struct

import mitsuba as mi
import numpy as np
import pytest

from mi_flexicubes import render as R
from mi_flexicubes.recon.cameras import (OPENCV_TO_MITSUBA, OPENGL_TO_MITSUBA, Camera, area_resample,
                                         from_opencv, from_opengl, resample_depth)
from mi_flexicubes.recon.config import ConfigError, FitConfig, RunError, validate
from mi_flexicubes.recon.formats import decompose_projection, quaternion_matrix, read_folder, rq3
from mi_flexicubes.recon.references import (load_image_folder, render_references, training_views,
                                            visual_hull_box)

# -- the object and the cameras of the round trips ---------------------------------------

#: the object in the user's coordinates: an ellipsoid off the origin
CENTER, RADII = np.array([0.4, -0.2, 0.3]), np.array([0.7, 0.45, 0.55])


def _object():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    return s.vertices * RADII + CENTER, np.asarray(s.faces)


def _cameras():
    """Five cameras around the object; one with a principal point offset and
    a non-square film, one non-square the other way."""
    out = []
    for i, (w, h, ox, oy) in enumerate([(40, 40, 0, 0), (48, 32, 0.06, -0.08), (32, 44, -0.05, 0.03),
                                        (40, 40, 0, 0), (40, 40, 0.02, 0.02)]):
        a = 2 * np.pi * i / 5
        eye = CENTER + 3.2 * np.array([np.cos(a), 0.4 * (i % 2 - 0.5), np.sin(a)])
        out.append(Camera(R.look_at(eye, CENTER), 42.0, w, h, ox, oy))
    return out


def _write_png(path, channels):
    from PIL import Image

    arr = np.clip(np.round(np.stack(channels, -1) * 255), 0, 255).astype(np.uint8)
    Image.fromarray(arr if arr.shape[-1] > 1 else arr[..., 0]).save(path)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The cameras and their masks (Mitsuba renders of the object, in the
    user's coordinates)."""
    cams = _cameras()
    v, f = _object()
    masks, _ = render_references(v, f, cams, out_dir=str(tmp_path_factory.mktemp("refs")), spp=16)
    return cams, masks


# -- writers of each format (with its axes and pixel-centre convention) -------------------

def write_cameras_json(d, cams, masks):
    views = []
    for i, (c, m) in enumerate(zip(cams, masks)):
        R.write_exr(str(d / f"m{i}.exr"), {"Y": m}, m.shape)
        views.append({"mask": f"m{i}.exr", "to_world": np.asarray(c.to_world).tolist(), "fov": c.fov,
                      "principal_point_offset_x": c.principal_point_offset_x,
                      "principal_point_offset_y": c.principal_point_offset_y})
    (d / "cameras.json").write_text(json.dumps({"fov": cams[0].fov, "views": views}))


def write_transforms(d, cams, masks, splits=None):
    (d / "rgba").mkdir()
    files = {}
    for i, (c, m) in enumerate(zip(cams, masks)):
        _write_png(d / "rgba" / f"r_{i}.png", [0.5 + 0 * m, 0.3 + 0 * m, 0.2 + 0 * m, m])
        cx, cy = c.principal_point
        fr = {"file_path": f"./rgba/r_{i}" + (".png" if i % 2 else ""),  # with and without extension
              "transform_matrix": (np.asarray(c.to_world) @ OPENGL_TO_MITSUBA).tolist(),
              "fl_x": c.focal, "fl_y": c.focal, "cx": cx, "cy": cy, "w": c.width, "h": c.height}
        files.setdefault(splits[i] if splits else "", []).append(fr)
    for split, frames in files.items():
        name = f"transforms_{split}.json" if split else "transforms.json"
        (d / name).write_text(json.dumps({"camera_angle_x": 0.7, "frames": frames}))


def _rotation_quaternion(Rm):
    """(qw, qx, qy, qz) of a rotation matrix (Shepperd's method: the largest
    of the four squares first)."""
    R_ = np.asarray(Rm)
    k = int(np.argmax([np.trace(R_), R_[0, 0], R_[1, 1], R_[2, 2]]))
    if k == 0:
        w = np.sqrt(1 + np.trace(R_)) / 2
        q = [w, (R_[2, 1] - R_[1, 2]) / (4 * w), (R_[0, 2] - R_[2, 0]) / (4 * w), (R_[1, 0] - R_[0, 1]) / (4 * w)]
    else:
        i, j, m = [(0, 1, 2), (1, 2, 0), (2, 0, 1)][k - 1]
        r = np.sqrt(1 + R_[i, i] - R_[j, j] - R_[m, m]) / 2
        q = np.zeros(4)
        q[0] = (R_[m, j] - R_[j, m]) / (4 * r)
        q[1 + i], q[1 + j], q[1 + m] = r, (R_[i, j] + R_[j, i]) / (4 * r), (R_[i, m] + R_[m, i]) / (4 * r)
    assert np.allclose(quaternion_matrix(*q), R_, atol=1e-6)
    return list(q)


def _colmap_records(cams):
    for i, c in enumerate(cams):
        w2c = np.linalg.inv(np.asarray(c.to_world) @ OPENCV_TO_MITSUBA)
        Rm, t = w2c[:3, :3], w2c[:3, 3]
        q = _rotation_quaternion(Rm)
        cx, cy = c.principal_point
        yield i + 1, q, t, (c.focal, c.focal, cx, cy), c


def write_colmap(d, cams, masks, binary=False, mask_naming="colmap"):
    (d / "images").mkdir()
    (d / "masks").mkdir()
    model = d / "sparse" / "0"
    model.mkdir(parents=True)
    recs = list(_colmap_records(cams))
    for (i, _, _, _, c), m in zip(recs, masks):
        _write_png(d / "images" / f"im{i:02d}.png", [0.5 + 0 * m] * 3)
        _write_png(d / "masks" / (f"im{i:02d}.png.png" if mask_naming == "colmap" else f"im{i:02d}.png"), [m])
    if not binary:
        (model / "cameras.txt").write_text("# Camera list\n" + "".join(
            f"{i} PINHOLE {c.width} {c.height} {' '.join(repr(float(x)) for x in k)}\n" for i, _, _, k, c in recs))
        (model / "images.txt").write_text("# Image list\n" + "".join(
            f"{i} {' '.join(repr(float(x)) for x in q)} {' '.join(repr(float(x)) for x in t)} {i} im{i:02d}.png\n"
            + ("1.0 2.0 -1\n" if i % 2 else "\n") for i, q, t, _, _ in recs))
    else:
        cb = struct.pack("<Q", len(recs)) + b"".join(
            struct.pack("<iiQQ4d", i, 1, c.width, c.height, *k) for i, _, _, k, c in recs)
        ib = struct.pack("<Q", len(recs))
        for i, q, t, _, _ in recs:
            pts = struct.pack("<ddq", 1.0, 2.0, -1) * (i % 2)
            ib += struct.pack("<i7di", i, *q, *t, i) + f"im{i:02d}.png".encode() + b"\0" + \
                struct.pack("<Q", i % 2) + pts
        (model / "cameras.bin").write_bytes(cb)
        (model / "images.bin").write_bytes(ib)


def write_idr(d, cams, masks):
    (d / "image").mkdir()
    (d / "mask").mkdir()
    arrays = {}
    for i, (c, m) in enumerate(zip(cams, masks)):
        _write_png(d / "image" / f"{i:03d}.png", [0.5 + 0 * m] * 3)
        _write_png(d / "mask" / f"{i:03d}.png", [m, m, m])
        w2c = np.linalg.inv(np.asarray(c.to_world) @ OPENCV_TO_MITSUBA)
        cx, cy = c.principal_point
        K = np.array([[c.focal, 0, cx - 0.5], [0, c.focal, cy - 0.5], [0, 0, 1]])  # integer pixel centres
        P = np.eye(4)
        P[:3, :4] = -2.5 * K @ w2c[:3, :4]  # any scale and sign
        S = np.eye(4)
        S[:3, :3] *= 1.1 * RADII.max()
        S[:3, 3] = CENTER
        arrays[f"world_mat_{i}"] = P
        arrays[f"scale_mat_{i}"] = S
    np.savez(d / "cameras.npz", **arrays)


WRITERS = {"cameras.json": write_cameras_json, "transforms": write_transforms,
           "colmap": write_colmap, "colmap-binary": lambda d, c, m: write_colmap(d, c, m, binary=True),
           "idr": write_idr}


def _points(n=200, seed=0):
    return CENTER + np.random.default_rng(seed).uniform(-1, 1, (n, 3)) * RADII


# -- conventions by hand ---------------------------------------------------------------------

def test_axis_conventions_project_a_point_by_hand():
    # fx = 100 px on a 100 x 80 image, principal point (50, 40)
    fov = np.degrees(2 * np.arctan(50 / 100))
    p = np.array([[0.1, 0.2, -1.0]])
    # OpenGL / Blender: looking down -z, +y up: the point is right of and above the centre
    gl = Camera(from_opengl(np.eye(4)), fov, 100, 80)
    assert np.allclose(gl.project(p)[0], [[60.0, 20.0]])
    # OpenCV: looking down +z, +y down: (0.1, 0.2, 1) is right of and below the centre
    cv = Camera(from_opencv(np.eye(4)), fov, 100, 80)
    assert np.allclose(cv.project(p * [1, 1, -1])[0], [[60.0, 60.0]])
    # Mitsuba: +z forward, +y up, +x to the image's left
    mit = Camera(np.eye(4), fov, 100, 80)
    assert np.allclose(mit.project(np.array([[0.1, 0.2, 1.0]]))[0], [[40.0, 20.0]])
    # a principal point at (30, 50) px: Mitsuba's offsets 0.5 - cx / W, 0.5 - cy / H
    c = Camera.from_intrinsics(np.eye(4), 100, 100, 30, 50, 100, 80)
    assert c.principal_point_offset_x == pytest.approx(0.2) and c.principal_point_offset_y == pytest.approx(-0.125)
    assert np.allclose(c.project(np.array([[0.0, 0.0, 2.0]]))[0], [[30.0, 50.0]])


def test_colmap_pose_and_idr_projection_by_hand():
    # COLMAP: x_cam = R x_world + t; a camera at (0, 0, -2) looking down +z (identity rotation)
    Rm = quaternion_matrix(1, 0, 0, 0)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = Rm.T, -Rm.T @ [0, 0, 2]
    cam = Camera.from_intrinsics(from_opencv(c2w), 100, 100, 50.5, 40.5, 100, 80)
    assert np.allclose(cam.project(np.array([[0.1, 0.2, -1.0]]))[0], [[60.5, 60.5]])
    # a quarter turn about y: qw = qy = sqrt(1/2)
    assert np.allclose(quaternion_matrix(np.sqrt(0.5), 0, np.sqrt(0.5), 0), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    # IDR: P = K [R | t] with pixel centres at integers
    K = np.array([[120.0, 0, 30], [0, 110, 20], [0, 0, 1]])
    Rq = quaternion_matrix(0.9, 0.1, -0.3, 0.2)
    t = np.array([0.3, -0.1, 3.0])
    P = 7.0 * K @ np.hstack([Rq, t[:, None]])
    K2, R2 = rq3(P[:, :3])
    assert np.allclose(K2 / K2[2, 2], K) and np.allclose(R2, Rq)
    fx, fy, cx, cy, c2w = decompose_projection(-P, "test")  # the sign of P does not matter
    assert (fx, fy, cx, cy) == pytest.approx((120, 110, 30.5, 20.5))
    assert np.allclose(c2w[:3, 3], -Rq.T @ t)


def test_project_agrees_with_mitsuba_rays():
    """Mitsuba's ray through a pixel lands on that pixel in Camera.project
    (the sign and units of the principal point offset, non-square films)."""
    cam = Camera(R.look_at([0.5, 1.0, 3.0], [0.1, 0.0, 0.0]), 50.0, 48, 30, 0.07, -0.11)
    sensor = mi.load_dict(cam.sensor_dict())
    uv = np.array([[0.5, 0.5], [10.25, 3.5], [47.0, 29.0], [24.0, 15.0]])
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(uv[:, 0] / 48, uv[:, 1] / 30), mi.Point2f(0.5))
    o = np.stack([np.asarray(a) for a in (ray.o.x, ray.o.y, ray.o.z)], 1)
    d = np.stack([np.asarray(a) for a in (ray.d.x, ray.d.y, ray.d.z)], 1)
    got, z = cam.project(o + 2.5 * d)
    assert np.allclose(got, uv, atol=1e-3) and np.all(z > 0)


def test_non_square_pixels_are_resampled():
    # fx = 100, fy = 50: the image's height doubles, the principal point with it
    T = R.look_at([0, 0, -3], [0, 0, 0])
    c = Camera.from_intrinsics(T, 100, 50, 52, 21, 100, 40)
    assert (c.width, c.height) == (100, 80) and c.focal == pytest.approx(100)
    p = np.array([[0.2, -0.3, 0.4], [-0.1, 0.1, 0.0]])
    q = (np.linalg.inv(from_opencv(np.eye(4))) @ np.linalg.inv(T) @ np.c_[p, np.ones(2)].T).T  # OpenCV camera coords
    u, v = 52 + 100 * q[:, 0] / q[:, 2], 21 + 50 * q[:, 1] / q[:, 2]
    assert np.allclose(c.project(p)[0], np.stack([u, 2 * v], 1))


def test_area_resampling():
    img = np.arange(16, dtype=np.float64).reshape(4, 4)
    half = area_resample(img, 2, 2)
    assert np.allclose(half, [[2.5, 4.5], [10.5, 12.5]])  # block means
    odd = area_resample(np.random.default_rng(1).random((7, 5)), 3, 4)
    assert odd.shape == (3, 4)
    assert np.isclose(odd.mean(), area_resample(odd, 3, 4).mean())
    big = np.random.default_rng(2).random((30, 20))
    assert np.isclose(area_resample(big, 9, 7).mean(), big.mean(), atol=1e-6)  # area filtering keeps the mean
    d = np.zeros((4, 4))
    d[:, :2] = 5.0
    assert np.allclose(resample_depth(d, 2, 2), [[5.0, 0.0], [5.0, 0.0]])  # no blend with the empty pixels


# -- round trips through each format --------------------------------------------------------

@pytest.mark.parametrize("fmt", list(WRITERS))
def test_round_trip(fmt, rendered, tmp_path):
    cams, masks = rendered
    WRITERS[fmt](tmp_path, cams, masks)
    ds = read_folder(str(tmp_path))
    assert len(ds.frames) == len(cams)
    pts = _points()
    for fr, c in zip(ds.frames, cams):
        assert (fr.camera.width, fr.camera.height) == (c.width, c.height)
        assert np.allclose(fr.camera.project(pts)[0], c.project(pts)[0], atol=1e-4), fr.where
    box = [-2.0, -2.0, -2.0, 2.0, 2.0, 2.0]
    views = load_image_folder(str(tmp_path), bbox=box)
    scale, center = views.scale, views.center
    assert scale == pytest.approx(0.45) and np.allclose(center, 0)
    for vc, c, m, got in zip(views.cameras, cams, masks, views.masks):
        # the same pixels in the grid frame, and the same masks (8-bit files: to 1/255)
        assert np.allclose(vc.project((pts - center) * scale)[0], c.project(pts)[0], atol=1e-4)
        assert got.shape == m.shape and np.abs(got - m).max() < 0.003


def test_rendered_masks_match_projection(rendered):
    """Mitsuba's masks and Camera.project agree: the object's centre lands
    inside every mask, and a point far off it outside."""
    cams, masks = rendered
    for c, m in zip(cams, masks):
        (u, v), = c.project(CENTER[None])[0]
        assert m[int(v), int(u)] > 0.5
        (u, v), = c.project((CENTER + [0, 1.4 * RADII[1], 0])[None])[0]
        assert not (0 <= int(v) < m.shape[0] and 0 <= int(u) < m.shape[1]) or m[int(v), int(u)] < 0.5


def test_resampled_to_the_image_size(rendered, tmp_path):
    cams, masks = rendered
    write_transforms(tmp_path, cams, masks)
    views = load_image_folder(str(tmp_path), size=24, bbox=[-2, -2, -2, 2, 2, 2])
    for vc, c, got, m in zip(views.cameras, cams, views.masks, masks):
        assert max(got.shape) == 24 and got.shape == (vc.height, vc.width)
        assert abs(got.shape[1] / got.shape[0] - c.width / c.height) < 0.1
        assert got.max() <= 1.0 and np.any((got > 0.05) & (got < 0.95))  # area filtering: fractional edges
        assert abs(got.mean() - m.mean()) < 0.02


def test_default_frame_is_the_visual_hull(rendered, tmp_path):
    cams, masks = rendered
    write_colmap(tmp_path, cams, masks, mask_naming="stem")
    box = visual_hull_box(cams, masks, "test")
    lo, hi = CENTER - RADII, CENTER + RADII
    assert np.all(box[0] <= lo + 0.02) and np.all(box[1] >= hi - 0.02)  # the hull holds the object
    assert np.all((box[1] - box[0]) < 1.6 * (hi - lo))  # and is not much larger
    views = load_image_folder(str(tmp_path))
    v, _ = _object()
    g = (v - views.center) * views.scale
    assert np.abs(g).max() < 0.95  # the object inside the grid's box, with a margin


def test_bbox_places_a_reference_mesh(tmp_path):
    import trimesh

    from mi_flexicubes.recon.references import load_reference_mesh

    v, f = _object()
    path = tmp_path / "ellipsoid.ply"
    trimesh.Trimesh(v, f, process=False).export(path)
    _, _, scale, center = load_reference_mesh(str(path))
    lo, hi = v.min(0), v.max(0)
    assert scale == pytest.approx(1.8 / np.max(hi - lo)) and np.allclose(center, (lo + hi) / 2)
    g, _, scale, center = load_reference_mesh(str(path), bbox=(-1, -2, -1, 3, 2, 1))
    assert scale == pytest.approx(1.8 / 4) and np.allclose(center, [1, 0, 0])
    assert np.allclose(g, (v - [1, 0, 0]) * 0.45)


def test_splits_and_holdout(rendered, tmp_path):
    cams, masks = rendered
    write_transforms(tmp_path, cams, masks, splits=["train", "test", "train", "val", "train"])
    ds = read_folder(str(tmp_path))
    assert sorted(f.split for f in ds.frames) == ["test", "train", "train", "train", "val"]
    train, held = training_views(["train", "test", "train", "val", "train", "train"], 3)
    assert list(train) == [0, 4] and list(held) == [1, 2, 3, 5]
    train, held = training_views(["train"] * 4, 0)
    assert list(train) == [0, 1, 2, 3] and not len(held)
    with pytest.raises(ConfigError, match="holdout"):
        validate(FitConfig(holdout=1))
    with pytest.raises(ConfigError, match="bbox"):
        validate(FitConfig(bbox=(0, 0, 0, 1, -1, 1)))
    with pytest.raises(ConfigError, match="bbox"):
        validate(FitConfig(bbox=(0, 0, 1)))


# -- errors ---------------------------------------------------------------------------------

def _transforms(d, rendered, edit):
    cams, masks = rendered
    write_transforms(d, cams, masks)
    meta = json.loads((d / "transforms.json").read_text())
    edit(meta)
    (d / "transforms.json").write_text(json.dumps(meta))


def _scaled(meta):
    meta["frames"][2]["transform_matrix"][0][0] *= 2


def _missing(meta):
    meta["frames"][1]["file_path"] = "./rgba/nothing"


def _away(meta):
    for fr in meta["frames"]:
        fr["transform_matrix"] = (np.asarray(fr["transform_matrix"]) @ np.diag([-1, 1, -1, 1])).tolist()


@pytest.mark.parametrize("edit, expected", [
    (_scaled, r"frame 2 of .*transforms.json: transform_matrix is not a rigid.*not a rotation"),
    (_missing, r"frame 1 of .*transforms.json: file_path: image './rgba/nothing' not found"),
    (_away, r"cameras see no common region"),
])
def test_transforms_errors(edit, expected, rendered, tmp_path):
    _transforms(tmp_path, rendered, edit)
    with pytest.raises(RunError, match=expected) as e:
        load_image_folder(str(tmp_path))
    assert "\n" not in str(e.value)


def test_cameras_that_do_not_see_the_box(rendered, tmp_path):
    from mi_flexicubes.recon.references import check_views

    _transforms(tmp_path, rendered, lambda meta: None)
    views = load_image_folder(str(tmp_path), bbox=[5, 5, 5, 6, 6, 6])  # the box far from the object
    with pytest.raises(RunError, match="view 0 of .*look past the grid's box.*--bbox misses the object"):
        check_views(views.cameras, views.masks, str(tmp_path), format=views.format, bbox_given=True)
    with pytest.raises(RunError, match=r"frame 0 of .*transforms.json: .*look past the grid's box") as e:
        check_views(views.cameras, views.masks, str(tmp_path), names=views.names, format=views.format)
    assert "--bbox" not in str(e.value)  # not given: the hint names what was


def test_the_behind_the_camera_hint_names_the_format_convention(rendered, tmp_path):
    from mi_flexicubes.recon.references import check_views

    _transforms(tmp_path, rendered, lambda meta: None)
    import dataclasses

    views = load_image_folder(str(tmp_path))
    # each camera turned to look away from the object (half a turn about its y)
    turned = [dataclasses.replace(c, to_world=np.asarray(c.to_world) @ np.diag([-1.0, 1.0, -1.0, 1.0]))
              for c in views.cameras]
    for fmt, words in (("transforms", "OpenGL/Blender"), ("colmap", "OpenCV"), ("cameras.json", "Mitsuba")):
        with pytest.raises(RunError, match=f"behind the camera.*{words}"):
            check_views(turned, views.masks, str(tmp_path), format=fmt)


def test_a_missing_mask_path_is_named(rendered, tmp_path):
    def masks(meta):
        for fr in meta["frames"]:
            fr["mask_path"] = "nomask/" + fr["file_path"].split("/")[-1]

    _transforms(tmp_path, rendered, masks)
    with pytest.raises(RunError, match=r"frame 0 of .*: mask_path: mask 'nomask/r_0' not found"):
        load_image_folder(str(tmp_path))


def test_an_opaque_alpha_is_no_mask(rendered, tmp_path):
    _transforms(tmp_path, rendered, lambda meta: None)
    from PIL import Image

    for p in tmp_path.rglob("*.png"):
        img = np.asarray(Image.open(p).convert("RGBA")).copy()
        img[..., 3] = 255
        Image.fromarray(img).save(p)
    with pytest.raises(RunError, match="alpha channel .* is opaque everywhere"):
        load_image_folder(str(tmp_path))


def test_a_field_of_view_in_degrees_is_refused(rendered, tmp_path):
    def degrees(meta):
        meta.pop("fl_x", None), meta.pop("fl_y", None), meta.pop("cx", None), meta.pop("cy", None)
        meta["camera_angle_x"] = 51.3
        for fr in meta["frames"]:
            for k in ("fl_x", "fl_y", "cx", "cy"):
                fr.pop(k, None)

    _transforms(tmp_path, rendered, degrees)
    with pytest.raises(RunError, match=r"camera_angle_x = 51.3: expected the field of view in radians"):
        load_image_folder(str(tmp_path))


def test_colmap_errors(rendered, tmp_path):
    cams, masks = rendered
    write_colmap(tmp_path, cams, masks)
    cam_txt = tmp_path / "sparse" / "0" / "cameras.txt"
    good = cam_txt.read_text()
    cam_txt.write_text(good.replace("3 PINHOLE", "3 FANCY_LENS"))
    with pytest.raises(RunError, match=r"camera 3 of .*cameras.txt: unknown camera model 'FANCY_LENS'"):
        read_folder(str(tmp_path))
    line = good.splitlines()[2].split()
    cam_txt.write_text(good.replace(" ".join(line), " ".join([line[0], "OPENCV", *line[2:], "0.1", "0", "0", "0"])))
    with pytest.raises(RunError, match=r"camera 2 of .*camera model OPENCV has nonzero distortion"):
        read_folder(str(tmp_path))
    cam_txt.write_text(good.replace(" ".join(line), " ".join([line[0], "OPENCV", *line[2:], "0", "0", "0", "0"])))
    read_folder(str(tmp_path))  # zero distortion is accepted
    cam_txt.write_text(good)
    _write_png(tmp_path / "masks" / "im04.png.png", [np.zeros((10, 12))])
    with pytest.raises(RunError, match=r"image 4 of .*images.txt: mask .*im04.png.png is 12x10, its image is "
                                       r"40x40: they must match"):
        load_image_folder(str(tmp_path))
    os.remove(tmp_path / "images" / "im03.png")
    with pytest.raises(RunError, match=r"image 3 of .*images.txt: image .*im03.png not found"):
        read_folder(str(tmp_path))


def test_unknown_folder(tmp_path):
    with pytest.raises(RunError, match="holds no cameras: expected cameras.json, transforms"):
        read_folder(str(tmp_path))


# -- short fits from each format ------------------------------------------------------------

@pytest.mark.slow
def test_fits_from_each_format_agree(rendered, tmp_path):
    """The same views through each format: each format's folder loads into
    the same cameras (grid frame) and masks (the files differ only by 8-bit
    quantisation), and each fits the object: Chamfer distance to it, in the
    data's coordinates, within a factor 1.5 of the median over the formats.
    The order of atomic floating-point sums in the backward pass sends a
    60-iteration fit down one of a few paths (in CI runs the formats' CDs
    spread by up to 22 % around their median), so the fits are compared
    loosely and the inputs exactly."""
    from mi_flexicubes.fit import fit
    from mi_flexicubes.metrics import mesh_metrics

    cams, masks = rendered
    ov, of = _object()
    box = (CENTER - 1.1 * RADII).tolist() + (CENTER + 1.1 * RADII).tolist()
    cfg = FitConfig(res=24, iters=60, image_size=48, batch=3, spp=2, snapshot_every=0, bbox=tuple(box),
                    holdout=5, lr_sdf=0.02, min_iou=0.0)
    cds, first = {}, None
    for fmt, write in WRITERS.items():
        d = tmp_path / fmt.replace(".", "_")
        d.mkdir()
        write(d, cams, masks)
        views = load_image_folder(str(d), size=cfg.image_size, bbox=box)
        if first is None:
            first = views
        for c0, c1 in zip(first.cameras, views.cameras, strict=True):
            np.testing.assert_allclose(c1.to_world, c0.to_world, atol=1e-5, err_msg=fmt)
            assert (c1.width, c1.height) == (c0.width, c0.height) and abs(c1.fov - c0.fov) < 1e-4, fmt
        for m0, m1 in zip(first.masks, views.masks, strict=True):
            assert np.max(np.abs(m1 - m0)) <= 1.0 / 255 + 1e-6, fmt
        rep = fit(str(d), str(tmp_path / f"out_{fmt}"), cfg, progress=False)
        import trimesh

        tm = trimesh.load(str(tmp_path / f"out_{fmt}" / "mesh.ply"), process=False)
        cds[fmt] = mesh_metrics(np.asarray(tm.vertices), np.asarray(tm.faces), ov, of, n_points=20000)["cd"]
        assert rep["mask_iou"] > 0.7 and rep["heldout_views"] == [4] and rep["heldout_mask_iou"] > 0.5, fmt
    print("Chamfer distance by format:", cds)  # shown with pytest -s
    median = float(np.median(list(cds.values())))
    for fmt, cd in cds.items():
        assert median / 1.5 < cd < 1.5 * median, cds


def test_depth_follows_the_frame_and_the_image_size(tmp_path):
    """Depth (distance along the pixel ray) is scaled with the scene frame
    and resampled with the mask: the distance from the camera to the object
    in the grid frame."""
    cams = _cameras()[:2]
    v, f = _object()
    masks, depths = render_references(v, f, cams, out_dir=str(tmp_path / "refs"), spp=4)
    views = []
    for i, (c, m, d) in enumerate(zip(cams, masks, depths)):
        R.write_exr(str(tmp_path / f"m{i}.exr"), {"Y": m}, m.shape)
        R.write_exr(str(tmp_path / f"d{i}.exr"), {"Y": d}, d.shape)
        views.append({"mask": f"m{i}.exr", "depth": f"d{i}.exr", "to_world": np.asarray(c.to_world).tolist()})
    (tmp_path / "cameras.json").write_text(json.dumps({"fov": cams[0].fov, "views": views}))
    out = load_image_folder(str(tmp_path), size=20, bbox=[-2, -2, -2, 2, 2, 2])
    for c, d, got in zip(out.cameras, depths, out.depths):
        assert got.shape == (c.height, c.width)
        hit = got > 0
        dist = 0.45 * np.linalg.norm(CENTER - cams[0].center)  # about the camera's distance to the object
        assert hit.any() and np.all(np.abs(got[hit] - dist) < 0.45 * 1.0)
        assert abs(np.median(got[hit]) - 0.45 * np.median(d[d > 0])) < 0.05


def test_cli_fit_of_a_transforms_folder_reports_held_out_views(rendered, tmp_path, capsys):
    """`mi-flexicubes fit` on a transforms folder with splits: the summary
    with heldout_mask_iou; views.json with each view's own camera."""
    from mi_flexicubes.cli import main

    cams, masks = rendered
    data = tmp_path / "data"
    data.mkdir()
    write_transforms(data, cams, masks, splits=["train", "train", "test", "train", "val"])
    out = tmp_path / "out"
    rc = main(["fit", str(data), "--out", str(out), "--res", "12", "--iters", "4", "--image-size", "32",
               "--batch", "2", "--spp", "2", "--snapshot-every", "0", "--min-iou", "0"])
    printed = capsys.readouterr().out
    assert rc == 0
    summary = json.loads(printed[printed.index("{"):printed.index("}") + 1])
    report = json.loads((out / "metrics.json").read_text())
    assert summary["heldout_mask_iou"] == report["heldout_mask_iou"]
    # the frames in the order of the files: train (cameras 0, 1, 3), val (4), test (2)
    assert report["heldout_views"] == [3, 4] and 0.0 <= report["heldout_mask_iou"] <= 1.0
    views = json.loads((out / "views.json").read_text())["views"]
    assert [v["split"] for v in views] == ["train", "train", "train", "val", "test"]
    assert [v["heldout"] for v in views] == [False, False, False, True, True]
    assert (views[1]["width"], views[1]["height"]) == (32, 21)
    assert views[1]["principal_point_offset_x"] == pytest.approx(0.06)
    # the frame maps the grid back to the data's coordinates (the visual hull's box around the object)
    assert np.allclose(report["frame"]["center"], CENTER, atol=0.3)


def test_mask_iou_of_held_out_views(rendered):
    from mi_flexicubes.recon.references import mask_iou

    cams, masks = rendered
    v, f = _object()
    scene = mi.load_dict(R.mask_scene_dict(R.mesh_shape(v, f), cams))
    assert mask_iou(scene, masks, [1, 4]) > 0.97  # its own masks
    shifted = [np.roll(m, m.shape[1] // 4, axis=1) for m in masks]
    own = mask_iou(scene, shifted, [1, 4])
    assert own < 0.8
    truth = [float(((np.roll(m, m.shape[1] // 4, axis=1) > 0.5) & (m > 0.5)).sum()
                   / ((np.roll(m, m.shape[1] // 4, axis=1) > 0.5) | (m > 0.5)).sum()) for m in masks]
    assert own == pytest.approx(np.mean([truth[1], truth[4]]), abs=0.03)


def test_nerf_synthetic_camera_angle_x(rendered, tmp_path):
    """NeRF-synthetic's own form: one camera_angle_x (radians), file paths
    without extension, RGBA images: the same pixels as the cameras'."""
    cams, masks = rendered
    (tmp_path / "train").mkdir()
    frames = []
    for i in (0, 3):
        _write_png(tmp_path / "train" / f"r_{i}.png", [masks[i]] * 3 + [masks[i]])
        frames.append({"file_path": f"./train/r_{i}",
                       "transform_matrix": (np.asarray(cams[i].to_world) @ OPENGL_TO_MITSUBA).tolist()})
    angle = float(np.radians(cams[0].fov))
    (tmp_path / "transforms_train.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    ds = read_folder(str(tmp_path))
    pts = _points()
    for fr, i in zip(ds.frames, (0, 3)):
        assert fr.mask_channel == "A" and fr.split == "train"
        assert np.allclose(fr.camera.project(pts)[0], cams[i].project(pts)[0], atol=1e-4)


def test_colmap_non_square_pixels_round_trip(rendered, tmp_path):
    """A sensor with pixels twice as tall as wide (fy = fx / 2): its images,
    half as many rows, are resampled back to square pixels, matching the
    square-pixel camera's render."""
    cams, masks = rendered
    c, m = cams[0], masks[0]  # 40 x 40, square pixels
    squashed = area_resample(m, c.height // 2, c.width)
    cx, cy = c.principal_point
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    _write_png(tmp_path / "images" / "a.png", [squashed] * 3)
    _write_png(tmp_path / "masks" / "a.png.png", [squashed])
    (model / "cameras.txt").write_text(f"1 PINHOLE {c.width} {c.height // 2} {c.focal!r} {c.focal / 2!r} "
                                       f"{cx!r} {cy / 2!r}\n")
    w2c = np.linalg.inv(np.asarray(c.to_world) @ OPENCV_TO_MITSUBA)
    q = _rotation_quaternion(w2c[:3, :3])
    (model / "images.txt").write_text(f"1 {' '.join(map(repr, map(float, q)))} "
                                      f"{' '.join(map(repr, map(float, w2c[:3, 3])))} 1 a.png\n\n")
    views = load_image_folder(str(tmp_path), bbox=[-2, -2, -2, 2, 2, 2])
    got = views.masks[0]
    assert got.shape == m.shape
    pts = _points()
    assert np.allclose(views.cameras[0].project((pts - views.center) * views.scale)[0], c.project(pts)[0],
                       atol=1e-4)
    a, b = got > 0.5, m > 0.5
    assert (a & b).sum() / (a | b).sum() > 0.9
