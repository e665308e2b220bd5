r"""Readers of the camera formats of photogrammetry and neural-rendering
datasets, each giving the same list of :class:`Frame` (docs/photogrammetry.md).

* ``cameras.json``, the project's own (:func:`read_cameras_json`): Mitsuba's
  axes, horizontal ``fov`` in degrees (global, or per view), masks;
* ``transforms*.json`` of NeRF-synthetic, nerfstudio and instant-ngp
  (:func:`read_transforms`): ``camera_angle_x`` (radians) or
  ``fl_x, fl_y, cx, cy, w, h`` (global or per frame), per-frame
  ``transform_matrix`` camera to world with OpenGL / Blender axes,
  ``file_path`` with or without extension, the mask from ``mask_path`` or the
  image's alpha, optional ``depth_path``; ``transforms_{train,val,test}.json``
  side by side give the frames their split;
* COLMAP sparse models (:func:`read_colmap`), text or binary, read here from
  the documented format: ``cameras``: id, model, width, height, parameters;
  ``images``: id, world-to-camera quaternion ``qw qx qy qz`` and ``t`` (OpenCV
  axes, :math:`x_{cam} = R(q) x_{world} + t`), camera id, name; pixel centres
  at +0.5. PINHOLE and SIMPLE_PINHOLE are read, SIMPLE_RADIAL, RADIAL and
  OPENCV with all distortion parameters 0 too; other models, or distortion,
  are refused. Masks from ``masks/`` next to ``images/`` (or another folder),
  named ``image.jpg.png`` (COLMAP's own) or ``image.png``;
* IDR / NeuS ``cameras.npz`` or ``cameras_sphere.npz`` (:func:`read_idr`):
  ``world_mat_i`` = :math:`P = K [R | t]` (3x4 or 4x4, world to pixels, pixel
  centres at integers), split by the RQ decomposition of its left 3x3 block;
  ``scale_mat_i`` maps the unit sphere around the object to the world: it
  gives the default scene box (:attr:`Dataset.bbox`); ``image/`` and
  ``mask/`` sorted by name.

:func:`read_folder` tells the format from the folder's files. Every problem
is a :class:`~mi_flexicubes.recon.config.RunError` of one line naming the
file and field.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field

import numpy as np

from .cameras import Camera, from_opencv, from_opengl, rigid_transform_problem
from .config import RunError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".PNG", ".JPG", ".JPEG")


@dataclass
class Frame:
    """One view of a dataset: its ``camera`` (at the resolution of its image,
    square pixels), the ``image`` file (None for a format of masks only), the
    ``mask`` file and which channel holds it (``mask_channel``: 'A' the
    alpha, None the first), an optional ``depth`` EXR (distance along the
    pixel ray, 0 off the object), the ``split`` ('train', 'val', 'test') and
    ``where`` (file and frame, for messages). ``source_size`` is the
    ``(width, height)`` the files have (the camera's height differs where
    the calibration's pixels are not square)."""

    camera: Camera
    image: str | None
    mask: str
    mask_channel: str | None
    depth: str | None
    split: str
    where: str
    source_size: tuple = (0, 0)


@dataclass
class Dataset:
    """The frames of a folder, its ``format`` name and, where the format
    records one, the object's box in its coordinates (``bbox``: (2, 3))."""

    format: str
    frames: list = field(default_factory=list)
    bbox: np.ndarray | None = None


def image_size(path: str, where: str) -> tuple:
    """``(width, height)`` of an image file (its header only, where Pillow
    reads the format)."""
    if not os.path.isfile(path):
        raise RunError(f"reference: {where}: image {path} not found")
    try:
        from PIL import Image

        with Image.open(path) as im:
            return tuple(int(a) for a in im.size)
    except Exception:  # EXR and other formats Pillow does not read
        from ..render import read_exr

        try:
            a = next(iter(read_exr(path).values()))
        except ValueError as e:
            raise RunError(f"reference: {where}: {e}") from None
        return int(a.shape[1]), int(a.shape[0])


def _rigid(T, where: str, name: str) -> np.ndarray:
    try:
        T = np.asarray(T, np.float64)
    except (TypeError, ValueError):
        T = np.zeros(0)
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4):
        raise RunError(f"reference: {where}: {name} must be a 4x4 matrix, got shape {T.shape}")
    problem = rigid_transform_problem(T)
    if problem:
        raise RunError(f"reference: {where}: {name} is not a rigid camera-to-world transform: {problem}")
    return T


def _number(d: dict, key: str, where: str, positive=True) -> float:
    try:
        x = float(d[key])
    except (TypeError, ValueError):
        raise RunError(f"reference: {where}: {key} must be a number, got {d[key]!r:.40}") from None
    if not np.isfinite(x) or (positive and x <= 0):
        raise RunError(f"reference: {where}: {key} must be a finite {'positive ' if positive else ''}number, "
                       f"got {x!r}")
    return x


def _angle(d: dict, key: str, where: str) -> float:
    """A field of view in radians, in (0, pi)."""
    x = _number(d, key, where)
    if not x < np.pi:
        raise RunError(f"reference: {where}: {key} = {x:g}: expected the field of view in radians, in (0, pi) "
                       f"({x:g} degrees would be {np.radians(x):.4f})")
    return x


# -- the project's cameras.json ----------------------------------------------------

def read_cameras_json(path: str) -> Dataset:
    """``cameras.json``: ``{"fov": 40, "views": [{"mask": "m0.png", "depth":
    "d0.exr", "to_world": [[...4x4...]]}, ...]}``, Mitsuba's axes, in the
    grid's frame already (masks only: the mask is the image; any size per
    view); a view may give its own ``fov`` and ``principal_point_offset_x/y``
    (Mitsuba's). A view's ``reference`` (a fit's ``views.json``, beside its
    ``references/``) is read as its ``mask``. The default scene frame is the
    identity."""
    folder = os.path.dirname(path)
    try:
        with open(path) as fh:
            meta = json.load(fh)
        views = meta["views"]
        fov = float(meta["fov"])
    except (ValueError, KeyError, TypeError) as e:
        raise RunError(f"reference: {path} is not valid (need 'fov' and 'views'): {e}") from None
    if not isinstance(views, list) or not views:
        raise RunError(f"reference: {path} lists no views")
    frames = []
    for i, v in enumerate(views):
        where = f"view {i} of {path}"
        if isinstance(v, dict) and "mask" not in v and "reference" in v:
            v = {**v, "mask": v["reference"]}  # a fit's views.json: its reference EXR's mask channel
        if not isinstance(v, dict) or "to_world" not in v or "mask" not in v:
            raise RunError(f"reference: view {i} of {path} needs 'mask' and 'to_world'")
        f = float(v.get("fov", fov)) if isinstance(v.get("fov", fov), (int, float)) else float("nan")
        if not (np.isfinite(f) and 0.0 < f < 180.0):
            raise RunError(f"reference: {path}: fov: expected the horizontal field of view in degrees, "
                           f"in (0, 180), got {v.get('fov', meta['fov'])!r}")
        T = _rigid(v["to_world"], f"view {i}", "to_world")
        mask = os.path.join(folder, str(v["mask"]))
        if not os.path.isfile(mask):
            raise RunError(f"reference: view {i}: mask file {v['mask']!r} not found in {folder}")
        w, h = image_size(mask, where)
        depth = None
        if "depth" in v:
            depth = os.path.join(folder, str(v["depth"]))
            if not os.path.isfile(depth):
                raise RunError(f"reference: view {i}: depth file {v['depth']!r} not found in {folder}")
        ppo = [v.get(k, 0.0) for k in ("principal_point_offset_x", "principal_point_offset_y")]
        if not all(isinstance(o, (int, float)) and np.isfinite(o) for o in ppo):
            raise RunError(f"reference: {where}: principal_point_offset_x/y must be numbers, got {ppo}")
        frames.append(Frame(Camera(T, f, w, h, float(ppo[0]), float(ppo[1])), None, mask, None, depth, "train",
                            where, (w, h)))
    # the grid frame itself: the box that the scene frame maps to [-0.9, 0.9]^3 unchanged
    return Dataset("cameras.json", frames, np.array([[-0.9] * 3, [0.9] * 3]))


# -- NeRF-synthetic / nerfstudio / instant-ngp ------------------------------------

TRANSFORMS_SPLITS = ("train", "val", "test")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _find_image(folder: str, name: str, where: str, key: str = "file_path", what: str = "image") -> str:
    path = os.path.normpath(os.path.join(folder, name))
    if os.path.isfile(path):
        return path
    for ext in IMAGE_EXTENSIONS:
        if os.path.isfile(path + ext):
            return path + ext
    raise RunError(f"reference: {where}: {key}: {what} {name!r} not found in {folder} "
                   f"(also tried the extensions {', '.join(IMAGE_EXTENSIONS[:4])})")


def read_transforms(paths: list) -> Dataset:
    """The frames of one or several ``transforms*.json`` files (their split
    from the name: ``transforms_test.json`` -> 'test'; ``transforms.json`` is
    'train', or each frame's own ``split`` key)."""
    frames = []
    for path in paths:
        folder = os.path.dirname(path)
        stem = os.path.splitext(os.path.basename(path))[0]
        split = stem.split("_", 1)[1] if "_" in stem else "train"
        try:
            with open(path) as fh:
                meta = json.load(fh)
            items = meta["frames"]
        except (ValueError, KeyError, TypeError) as e:
            raise RunError(f"reference: {path} is not valid (need 'frames'): {e}") from None
        if not isinstance(items, list) or not items:
            raise RunError(f"reference: {path} lists no frames")
        for i, fr in enumerate(items):
            where = f"frame {i} of {path}"
            if not isinstance(fr, dict) or "transform_matrix" not in fr or "file_path" not in fr:
                raise RunError(f"reference: {where} needs 'file_path' and 'transform_matrix'")
            c = dict(meta, **fr)  # per-frame intrinsics override the global ones
            for k in _DISTORTION_KEYS:
                if k in c and abs(float(c[k])) > 0:
                    raise RunError(f"reference: {where}: {k} = {c[k]}: lens distortion is not supported; "
                                   "undistort the images first (e.g. colmap image_undistorter)")
            T = from_opengl(_rigid(c["transform_matrix"], where, "transform_matrix"))
            image = _find_image(folder, str(c["file_path"]), where)
            iw, ih = image_size(image, where)
            w = int(_number(c, "w", where)) if "w" in c else iw
            h = int(_number(c, "h", where)) if "h" in c else ih
            if (w, h) != (iw, ih):
                raise RunError(f"reference: {where}: image {image} is {iw}x{ih}, w/h say {w}x{h}")
            if "fl_x" in c:
                fx = _number(c, "fl_x", where)
                fy = _number(c, "fl_y", where) if "fl_y" in c else fx
            elif "camera_angle_x" in c:
                fx = 0.5 * w / np.tan(0.5 * _angle(c, "camera_angle_x", where))
                fy = 0.5 * h / np.tan(0.5 * _angle(c, "camera_angle_y", where)) if "camera_angle_y" in c else fx
            else:
                raise RunError(f"reference: {where}: no intrinsics: need camera_angle_x or fl_x (global or "
                               "per frame)")
            cx = _number(c, "cx", where, positive=False) if "cx" in c else w / 2
            cy = _number(c, "cy", where, positive=False) if "cy" in c else h / 2
            cam = Camera.from_intrinsics(T, fx, fy, cx, cy, w, h)
            if "mask_path" in fr:
                mask, channel = _find_image(folder, str(fr["mask_path"]), where, "mask_path", "mask"), None
            else:
                mask, channel = image, "A"
            depth = None
            for key in ("depth_path", "depth_file_path"):
                if key in fr:
                    depth = _find_image(folder, str(fr[key]), where, key, "depth")
            frames.append(Frame(cam, image, mask, channel, depth, str(fr.get("split", split)), where, (iw, ih)))
    return Dataset("transforms", frames)


# -- COLMAP ---------------------------------------------------------------------------

#: COLMAP's camera models: id -> (name, number of parameters)
COLMAP_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
                 8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
_MODEL_IDS = {name: i for i, (name, _) in COLMAP_MODELS.items()}


def colmap_intrinsics(model: str, params, where: str) -> tuple:
    """``(fx, fy, cx, cy)`` of a COLMAP camera; RunError for models with
    distortion (unless its parameters are all 0) and unknown ones."""
    try:
        p = [float(x) for x in params]
    except ValueError:
        raise RunError(f"reference: {where}: camera parameters must be numbers, got {' '.join(params)}") from None
    n = {name: k for name, k in COLMAP_MODELS.values()}.get(model)
    if n is not None and len(p) != n:
        raise RunError(f"reference: {where}: camera model {model} takes {n} parameters, got {len(p)}")
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2]
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3]
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        base, dist = (p[0], p[0], p[1], p[2]), p[3:]
    elif model == "OPENCV":
        base, dist = (p[0], p[1], p[2], p[3]), p[4:]
    elif model in _MODEL_IDS:
        raise RunError(f"reference: {where}: camera model {model} is not supported (PINHOLE, SIMPLE_PINHOLE, "
                       "or SIMPLE_RADIAL/RADIAL/OPENCV without distortion): undistort the images first "
                       "(colmap image_undistorter)")
    else:
        raise RunError(f"reference: {where}: unknown camera model {model!r}")
    if any(abs(d) > 0 for d in dist):
        raise RunError(f"reference: {where}: camera model {model} has nonzero distortion {dist}: "
                       "undistort the images first (colmap image_undistorter), which writes PINHOLE cameras")
    return base


def quaternion_matrix(qw, qx, qy, qz) -> np.ndarray:
    """The rotation (3, 3) of a quaternion (w first, normalised here)."""
    q = np.array([qw, qx, qy, qz], np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _colmap_text(model_dir: str):
    cams, imgs = {}, []
    path = os.path.join(model_dir, "cameras.txt")
    with open(path) as fh:
        text = fh.read()
    for n, line in enumerate(text.splitlines()):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 4:
            raise RunError(f"reference: {path} line {n + 1}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS")
        try:
            cams[int(parts[0])] = (parts[1], int(parts[2]), int(parts[3]), parts[4:], f"camera {parts[0]} of {path}")
        except ValueError:
            raise RunError(f"reference: {path} line {n + 1}: CAMERA_ID, WIDTH and HEIGHT must be integers") from None
    path = os.path.join(model_dir, "images.txt")
    with open(path) as fh:
        lines = [ln for ln in fh.read().splitlines() if not ln.startswith("#")]
    i = 0
    while i < len(lines):
        parts = lines[i].split()
        if not parts:
            i += 1
            continue
        if len(parts) < 10:
            raise RunError(f"reference: {path}: image record {parts[0]!r} needs IMAGE_ID QW QX QY QZ TX TY TZ "
                           "CAMERA_ID NAME")
        try:
            imgs.append((int(parts[0]), [float(x) for x in parts[1:5]], [float(x) for x in parts[5:8]],
                         int(parts[8]), " ".join(parts[9:]), f"image {parts[0]} of {path}"))
        except ValueError:
            raise RunError(f"reference: {path}: image record {parts[0]!r}: QW..TZ must be numbers, IMAGE_ID and "
                           "CAMERA_ID integers") from None
        i += 2  # the line of 2D points follows (possibly empty)
    return cams, imgs


def _colmap_binary(model_dir: str):
    cams, imgs = {}, []
    path = os.path.join(model_dir, "cameras.bin")
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        (n,), off = struct.unpack_from("<Q", data, 0), 8
        for _ in range(n):
            cid, mid, w, h = struct.unpack_from("<iiQQ", data, off)
            off += 24
            if mid not in COLMAP_MODELS:
                raise RunError(f"reference: camera {cid} of {path}: unknown camera model id {mid}")
            name, k = COLMAP_MODELS[mid]
            params = struct.unpack_from(f"<{k}d", data, off)
            off += 8 * k
            cams[cid] = (name, w, h, params, f"camera {cid} of {path}")
        path = os.path.join(model_dir, "images.bin")
        with open(path, "rb") as fh:
            data = fh.read()
        (n,), off = struct.unpack_from("<Q", data, 0), 8
        for _ in range(n):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = struct.unpack_from("<i7di", data, off)
            off += 64
            end = data.index(b"\0", off)
            name = data[off:end].decode("utf-8")
            off = end + 1
            (npts,) = struct.unpack_from("<Q", data, off)
            off += 8 + npts * 24
            imgs.append((iid, [qw, qx, qy, qz], [tx, ty, tz], cid, name, f"image {iid} of {path}"))
    except (struct.error, ValueError) as e:
        raise RunError(f"reference: {path} is truncated or not a COLMAP binary model: {e}") from None
    return cams, imgs


def colmap_model_dir(folder: str) -> str | None:
    """Where a COLMAP model (cameras.txt/.bin and images.txt/.bin) lies:
    the folder, ``sparse/0`` or ``sparse``; None if none."""
    for d in (folder, os.path.join(folder, "sparse", "0"), os.path.join(folder, "sparse")):
        if all(os.path.isfile(os.path.join(d, n + ext)) for n in ("cameras", "images") for ext in (".txt",)) or \
                all(os.path.isfile(os.path.join(d, n + ".bin")) for n in ("cameras", "images")):
            return d
    return None


def _colmap_mask(masks: str, name: str, where: str) -> str:
    for cand in (name + ".png", os.path.splitext(name)[0] + ".png", name):
        p = os.path.join(masks, cand)
        if os.path.isfile(p):
            return p
    raise RunError(f"reference: {where}: no mask for image {name!r} in {masks} (expected {name}.png or "
                   f"{os.path.splitext(name)[0]}.png)")


def read_colmap(folder: str, masks: str = "") -> Dataset:
    """The frames of a COLMAP model in ``folder`` (text preferred to binary
    where both are there), images in ``folder/images``, masks in ``masks``
    (default ``folder/masks``), sorted by image name."""
    model = colmap_model_dir(folder)
    if model is None:
        raise RunError(f"reference: {folder} holds no COLMAP model (cameras.txt/images.txt or .bin)")
    text = os.path.isfile(os.path.join(model, "cameras.txt")) and os.path.isfile(os.path.join(model, "images.txt"))
    cams, imgs = _colmap_text(model) if text else _colmap_binary(model)
    images = os.path.join(folder, "images")
    masks = masks or os.path.join(folder, "masks")
    if not os.path.isdir(masks):
        raise RunError(f"reference: COLMAP model in {model}: mask folder {masks} not found (one mask per image, "
                       "named image.jpg.png or image.png; or pass --masks)")
    frames = []
    for iid, q, t, cid, name, where in sorted(imgs, key=lambda r: r[4]):
        if cid not in cams:
            raise RunError(f"reference: {where}: camera id {cid} is not in the model's cameras")
        model_name, w, h, params, cwhere = cams[cid]
        fx, fy, cx, cy = colmap_intrinsics(model_name, params, cwhere)
        Rm = quaternion_matrix(*q)
        c2w = np.eye(4)
        c2w[:3, :3] = Rm.T
        c2w[:3, 3] = -Rm.T @ np.asarray(t, np.float64)
        T = from_opencv(_rigid(c2w, where, "qvec/tvec"))
        image = os.path.join(images, name)
        iw, ih = image_size(image, where)
        if (iw, ih) != (int(w), int(h)):
            raise RunError(f"reference: {where}: image {image} is {iw}x{ih}, its camera {cid} says {w}x{h}")
        frames.append(Frame(Camera.from_intrinsics(T, fx, fy, cx, cy, w, h), image,
                            _colmap_mask(masks, name, where), None, None, "train", where, (iw, ih)))
    if not frames:
        raise RunError(f"reference: COLMAP model in {model} has no images")
    return Dataset("colmap", frames)


# -- IDR / NeuS -------------------------------------------------------------------------

def rq3(M):
    """``(K, R)`` with ``M = K R``, K upper triangular with a positive
    diagonal, R orthonormal (the RQ decomposition, from numpy's QR of the
    row-reversed transpose)."""
    Pm = np.flipud(np.eye(3))
    Q, U = np.linalg.qr((Pm @ np.asarray(M, np.float64)).T)
    K = Pm @ U.T @ Pm
    Rm = Pm @ Q.T
    S = np.diag(np.sign(np.diag(K)))
    return K @ S, S @ Rm


def decompose_projection(P, where: str):
    """``(fx, fy, cx, cy, c2w)`` of a 3x4 projection ``P = K [R | t]`` (OpenCV
    axes, pixel centres at integers as IDR and NeuS cast rays): K scaled to
    ``K[2, 2] = 1``, the camera centre ``-M^{-1} p_4``, the sign of P chosen so
    that det R = +1."""
    P = np.asarray(P, np.float64)[:3, :4]
    M = P[:, :3]
    if not np.all(np.isfinite(P)) or abs(np.linalg.det(M)) < 1e-12:
        raise RunError(f"reference: {where}: the projection's left 3x3 block is singular or not finite")
    if np.linalg.det(M) < 0:
        P, M = -P, -M
    K, Rm = rq3(M)
    K = K / K[2, 2]
    if abs(K[0, 1]) > 1e-6 * K[0, 0]:
        raise RunError(f"reference: {where}: the intrinsics have skew {K[0, 1]:.3g}: not supported")
    c2w = np.eye(4)
    c2w[:3, :3] = Rm.T
    c2w[:3, 3] = -np.linalg.solve(M, P[:, 3])
    return K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, c2w


def _sorted_files(folder: str) -> list:
    return sorted(n for n in os.listdir(folder) if n.endswith(IMAGE_EXTENSIONS)) if os.path.isdir(folder) else []


def read_idr(path: str) -> Dataset:
    """The frames of an IDR / NeuS ``cameras.npz`` (``world_mat_i`` and
    ``scale_mat_i`` per image), images in ``image/``, masks in ``mask/``."""
    folder = os.path.dirname(path)
    try:
        cams = dict(np.load(path))
    except Exception as e:
        raise RunError(f"reference: {path} cannot be read: {e}") from None
    images = _sorted_files(os.path.join(folder, "image"))
    masks = _sorted_files(os.path.join(folder, "mask"))
    n = len([k for k in cams if k.startswith("world_mat_") and not k.startswith("world_mat_inv")])
    if n == 0:
        raise RunError(f"reference: {path} has no world_mat_0")
    if len(images) < n:
        raise RunError(f"reference: {path} has {n} cameras, {os.path.join(folder, 'image')} holds "
                       f"{len(images)} images: the image of world_mat_{len(images)} is missing")
    if len(masks) < n:
        raise RunError(f"reference: {path} has {n} cameras, {os.path.join(folder, 'mask')} holds {len(masks)} "
                       f"masks: the mask of world_mat_{len(masks)} is missing")
    frames, spheres = [], []
    for i in range(n):
        where = f"world_mat_{i} of {path}"
        if f"world_mat_{i}" not in cams:
            raise RunError(f"reference: {path}: world_mat_{i} is missing")
        fx, fy, cx, cy, c2w = decompose_projection(cams[f"world_mat_{i}"], where)
        T = from_opencv(_rigid(c2w, where, "world_mat (its rotation)"))
        image = os.path.join(folder, "image", images[i])
        w, h = image_size(image, where)
        frames.append(Frame(Camera.from_intrinsics(T, fx, fy, cx, cy, w, h), image,
                            os.path.join(folder, "mask", masks[i]), None, None, "train", where, (w, h)))
        if f"scale_mat_{i}" in cams:
            S = np.asarray(cams[f"scale_mat_{i}"], np.float64)
            spheres.append((S[:3, 3], abs(S[0, 0])))
    bbox = None
    if spheres:
        c, r = spheres[0]
        bbox = np.stack([c - r, c + r])
    return Dataset("idr", frames, bbox)


# -- detection -----------------------------------------------------------------------------

def read_folder(folder: str, masks: str = "") -> Dataset:
    """The frames of an image folder, its format told by its files:
    ``cameras.json``, ``transforms*.json``, ``cameras.npz`` /
    ``cameras_sphere.npz``, a COLMAP model (``folder``, ``sparse/0`` or
    ``sparse``), in this order."""
    own = os.path.join(folder, "cameras.json")
    if os.path.isfile(own):
        return read_cameras_json(own)
    names = os.listdir(folder)
    split = [os.path.join(folder, f"transforms_{s}.json") for s in TRANSFORMS_SPLITS]
    split = [p for p in split if os.path.isfile(p)]
    if split:
        return read_transforms(split)
    if "transforms.json" in names:
        return read_transforms([os.path.join(folder, "transforms.json")])
    for name in ("cameras.npz", "cameras_sphere.npz"):
        if name in names:
            return read_idr(os.path.join(folder, name))
    if colmap_model_dir(folder):
        return read_colmap(folder, masks)
    raise RunError(f"reference: image folder {folder} holds no cameras: expected cameras.json, "
                   "transforms*.json, cameras.npz (IDR/NeuS) or a COLMAP model (cameras.txt/.bin, images.txt/.bin "
                   "in it, sparse/0 or sparse)")
