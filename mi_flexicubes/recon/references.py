"""The references a reconstruction fits: a mesh rendered from a rig of
cameras, or a folder of masks (and depth) with camera poses.

* :func:`load_reference_mesh`: a mesh file normalised into the grid's box;
* :func:`load_image_folder`: ``cameras.json`` and its images, each checked
  (files, sizes, ``fov``, rigid poses: :func:`rigid_transform_problem`);
* :func:`check_views`: every view's mask is not empty and its pixel rays
  pass through the grid's box (the object inside it, the poses in
  Mitsuba's axis convention);
* :func:`render_references`: masks and depth of a mesh from each pose.
"""

from __future__ import annotations

import json
import os

import mitsuba as mi
import numpy as np

from .. import render as R
from ..mesh import read_mesh
from .config import RunError
from .progress import poll_interrupt


def load_reference_mesh(path: str):
    """``(vertices, faces, scale, center)``: the mesh normalised to a longest
    side of 1.8 centred at the origin (``x_norm = (x - center) * scale``)."""
    try:
        v, f = read_mesh(path, "reference", merge=True)
    except ValueError as e:
        raise RunError(str(e)) from None
    lo, hi = v.min(0), v.max(0)
    center = (lo + hi) / 2
    scale = 1.8 / float(np.max(hi - lo))
    return (v - center) * scale, f, scale, center


def load_image_folder(path: str, size: int | None = None):
    """Masks (and optional depth) with poses from ``path/cameras.json``::

        {"fov": 40, "views": [{"mask": "m0.png", "depth": "d0.exr", "to_world": [[...4x4...]]}, ...]}

    ``fov`` is the horizontal field of view in degrees; masks are single- or
    multi-channel images (first channel used, > 0.5 inside after /255 for
    8-bit files); depth, if given, is the distance along the pixel ray (0 off
    the object). Returns ``(fov, [to_world], masks (N, H, W), depth or None)``.
    """
    cam = os.path.join(path, "cameras.json")
    if not os.path.isfile(cam):
        raise RunError(f"reference: image folder {path} has no cameras.json with the camera poses")
    try:
        with open(cam) as fh:
            meta = json.load(fh)
        views = meta["views"]
        fov = float(meta["fov"])
    except (ValueError, KeyError, TypeError) as e:
        raise RunError(f"reference: {cam} is not valid (need 'fov' and 'views'): {e}") from None
    if not (np.isfinite(fov) and 0.0 < fov < 180.0):
        raise RunError(f"reference: {cam}: fov: expected the horizontal field of view in degrees, in (0, 180), "
                       f"got {meta['fov']!r}")
    if not isinstance(views, list) or not views:
        raise RunError(f"reference: {cam} lists no views")
    poses, masks, depths = [], [], []
    for i, v in enumerate(views):
        if not isinstance(v, dict) or "to_world" not in v or "mask" not in v:
            raise RunError(f"reference: view {i} of {cam} needs 'mask' and 'to_world'")
        try:
            T = np.asarray(v["to_world"], np.float64)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if T.shape != (4, 4):
            raise RunError(f"reference: view {i}: to_world must be a 4x4 matrix, got {v['to_world']!r:.60}")
        problem = rigid_transform_problem(T)
        if problem:
            raise RunError(f"reference: view {i}: to_world is not a rigid camera-to-world transform: {problem}")
        mask_path = os.path.join(path, str(v["mask"]))
        if not os.path.isfile(mask_path):
            raise RunError(f"reference: view {i}: mask file {v['mask']!r} not found in {path}")
        try:
            img = R.read_exr(mask_path)
        except ValueError as e:
            raise RunError(f"reference: view {i}: {e}") from None
        m = next(iter(img.values()))
        if masks and m.shape != masks[0].shape:
            raise RunError(f"reference: view {i} ({v['mask']}) is {m.shape[1]}x{m.shape[0]}, "
                           f"view 0 is {masks[0].shape[1]}x{masks[0].shape[0]}: all images must match")
        if m.shape[0] != m.shape[1]:
            raise RunError(f"reference: view {i} ({v['mask']}) is not square ({m.shape[1]}x{m.shape[0]})")
        poses.append(T)
        masks.append(m.astype(np.float32))
        if "depth" in v:
            depth_path = os.path.join(path, str(v["depth"]))
            if not os.path.isfile(depth_path):
                raise RunError(f"reference: view {i}: depth file {v['depth']!r} not found in {path}")
            try:
                d = next(iter(R.read_exr(depth_path).values()))
            except ValueError as e:
                raise RunError(f"reference: view {i}: {e}") from None
            if d.shape != m.shape:
                raise RunError(f"reference: view {i}: depth {d.shape} and mask {m.shape} differ in size")
            depths.append(d.astype(np.float32))
    if depths and len(depths) != len(masks):
        raise RunError("reference: give depth for every view or for none")
    return fov, poses, np.stack(masks), (np.stack(depths) if depths else None)


def rigid_transform_problem(T) -> str:
    """What keeps the 4x4 matrix ``T`` from being a rigid transform (finite,
    last row 0 0 0 1, an orthonormal rotation with determinant +1), or ''."""
    T = np.asarray(T, np.float64)
    if not np.all(np.isfinite(T)):
        return "it holds NaN or Inf"
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        return f"its last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    Rm = T[:3, :3]
    if not np.allclose(Rm.T @ Rm, np.eye(3), atol=1e-3):
        return "its 3x3 part is not a rotation (columns not orthonormal: scaled, sheared or singular)"
    if np.linalg.det(Rm) < 0:
        return "its 3x3 part is a reflection (determinant -1)"
    return ""


def check_views(poses, fov, masks, where: str, box=((-1, -1, -1), (1, 1, 1)), tolerance=0.02) -> None:
    """RunError unless every view's mask has an inside pixel and the rays of
    its inside pixels pass through the grid's ``box`` (at most ``tolerance``
    of them missing it): otherwise the object is outside the box, or the
    poses follow another axis convention than Mitsuba's (camera looking
    along its local +z, +y up)."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    size = masks.shape[1]
    for i, (T, m) in enumerate(zip(poses, masks)):
        inside = np.asarray(m).reshape(-1) > 0.5
        if not inside.any():
            raise RunError(f"reference: view {i} of {where}: the mask is empty (no pixel above 0.5)")
        sensor = mi.load_dict(R.sensor_dict(T, size, fov))
        ray = R.pixel_rays(sensor)
        o = np.stack([np.asarray(c.numpy(), np.float64) for c in (ray.o.x, ray.o.y, ray.o.z)], 1)[inside]
        d = np.stack([np.asarray(c.numpy(), np.float64) for c in (ray.d.x, ray.d.y, ray.d.z)], 1)[inside]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - o) / d, (hi - o) / d
        t_near = np.nanmax(np.minimum(t0, t1), axis=1)
        t_far = np.nanmin(np.maximum(t0, t1), axis=1)
        miss = ~((t_far >= np.maximum(t_near, 0.0)) & (t_far > 0))
        if miss.mean() > tolerance:
            behind = float(np.dot(np.asarray(T)[:3, 2], (lo + hi) / 2 - np.asarray(T)[:3, 3])) <= 0
            hint = (" the box is behind the camera: cameras.json uses Mitsuba's convention (the camera "
                    "looks along its local +z); an OpenGL/Blender pose looks down -z"
                    if behind else " the object is not inside the grid's box [-1, 1]^3 as seen from this camera")
            raise RunError(f"reference: view {i} of {where}: {100 * miss.mean():.0f} % of the mask's pixels "
                           f"look past the grid's box;{hint}")


def render_references(vertices, faces, poses, size, fov, out_dir, spp=64):
    """Masks and depth of a reference mesh from each pose, written as EXR."""
    os.makedirs(out_dir, exist_ok=True)
    scene = mi.load_dict(R.mask_scene_dict(R.mesh_shape(vertices, faces), poses, size, fov))
    masks, depths = [], []
    for i in range(len(poses)):
        m = R.render_mask(scene, i, spp=spp, seed=i).numpy()
        dep, _ = R.render_depth(scene, i)
        dep = dep.numpy().reshape(size, size)
        R.write_exr(os.path.join(out_dir, f"view_{i:03d}.exr"), {"mask": m, "depth": dep}, size)
        masks.append(m)
        depths.append(dep)
        poll_interrupt()
    return np.stack(masks).astype(np.float32), np.stack(depths).astype(np.float32)


# -- losses -------------------------------------------------------------------
