"""The references a reconstruction fits: a mesh rendered from a rig of
cameras, or a folder of masks (and depth) with cameras in one of the
formats of :mod:`.formats`, brought into the grid's frame.

* :func:`load_reference_mesh`: a mesh file normalised into the grid's box;
* :func:`load_image_folder`: the frames of a folder (:func:`.formats.read_folder`),
  their masks and depth resampled to the fit's image size (area filtering,
  :func:`.cameras.area_resample`), the scene frame (:func:`scene_frame`) and
  the cameras in it (:class:`ImageViews`);
* :func:`visual_hull_box`: the box of the masks' visual hull, the default
  scene frame of formats that record none;
* :func:`check_views`: every view's mask is not empty and its pixel rays
  pass through the grid's box (the object inside it, the poses in
  Mitsuba's axis convention);
* :func:`render_references`: masks and depth of a mesh from each camera;
* :func:`training_views` (the views trained on and held out) and
  :func:`mask_iou` (the score of a scene's renders on some views).

The scene frame maps the user's coordinates to the grid's,
``x_grid = (x - center) * scale``, and back, ``x = x_grid / scale + center``;
a box ``lo, hi`` maps to a longest side of 1.8 centred at the origin
(:func:`frame_from_box`), as a reference mesh's bounding box does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from .. import render as R
from ..mesh import read_mesh
from .cameras import Camera, area_resample, resample_depth, rigid_transform_problem  # noqa: F401 (re-exported)
from .config import RunError
from .formats import read_folder
from .progress import poll_interrupt

#: the longest side of the object's box in the grid frame (the box [-1, 1]^3
#: keeps a margin of 0.1 on each side)
OBJECT_SIDE = 1.8


def frame_from_box(lo, hi) -> tuple:
    """``(scale, center)`` mapping the box ``lo, hi`` to a longest side of
    :data:`OBJECT_SIDE` centred at the origin."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return OBJECT_SIDE / float(np.max(hi - lo)), (lo + hi) / 2


def load_reference_mesh(path: str, bbox=None):
    """``(vertices, faces, scale, center)``: the mesh normalised to a longest
    side of 1.8 centred at the origin (``x_norm = (x - center) * scale``), or
    ``bbox`` (xmin ymin zmin xmax ymax zmax) mapped so where given."""
    try:
        v, f = read_mesh(path, "reference", merge=True)
    except ValueError as e:
        raise RunError(str(e)) from None
    scale, center = frame_from_box(*(np.reshape(bbox, (2, 3)) if bbox else (v.min(0), v.max(0))))
    return (v - center) * scale, f, scale, center


@dataclass
class ImageViews:
    """The views of an image folder in the grid frame: ``cameras`` (one per
    view, at the fit's image size), ``masks`` and ``depths`` (lists of
    (height, width) arrays, depth None without), ``splits`` ('train', 'val',
    'test'), the frame (``scale``, ``center``: ``x = x_grid / scale +
    center``), the folder's ``format`` and each view's file and frame
    (``names``, for messages)."""

    cameras: list
    masks: list
    depths: list | None
    splits: list
    scale: float
    center: np.ndarray
    format: str
    names: list | None = None
    #: with colour: (height, width, 3) linear RGB per view, composited on white by its mask
    images: list | None = None


def read_mask(path: str, channel, where: str) -> np.ndarray:
    """The mask of a frame: channel 'A' (alpha) or, with ``channel`` None,
    the one named ``mask`` (the fit's own references/view_NNN.exr, which also
    hold ``depth``) or else the first one, as float32 (8- and 16-bit files
    scaled to [0, 1])."""
    try:
        img = R.read_exr(path)
    except ValueError as e:
        raise RunError(f"reference: {where}: {e}") from None
    if channel is None:
        return (img["mask"] if "mask" in img else next(iter(img.values()))).astype(np.float32)
    if channel not in img:
        raise RunError(f"reference: {where}: image {path} has no alpha channel to take the mask from "
                       f"(channels {', '.join(img)}); give each frame a mask_path")
    alpha = img[channel].astype(np.float32)
    if alpha.min() > 0.5:
        raise RunError(f"reference: {where}: the alpha channel of {path} is opaque everywhere, so it is no "
                       "mask (background not cut out); give each frame a mask_path or images with a "
                       "transparent background")
    return alpha


def read_photo(path: str, mask, where: str) -> np.ndarray:
    """(H, W, 3) linear RGB of the photo at ``path`` composited on white by
    ``mask`` ((H, W) coverage): 8- and 16-bit files are decoded from sRGB,
    EXR taken as linear; a grey image gives three equal channels."""
    from .appearance import composite, srgb_to_linear

    try:
        img = R.read_exr(path)
    except ValueError as e:
        raise RunError(f"reference: {where}: {e}") from None
    chans = [img[k] for k in img if k not in ("A", "a", "alpha")]
    if len(chans) >= 3:
        rgb = np.stack(chans[:3], -1)
    else:
        rgb = np.repeat(chans[0][..., None], 3, -1)
    if rgb.shape[:2] != np.shape(mask):
        raise RunError(f"reference: {where}: image {path} is {rgb.shape[1]}x{rgb.shape[0]}, its mask "
                       f"{np.shape(mask)[1]}x{np.shape(mask)[0]}: they must match")
    if not path.lower().endswith(".exr"):
        rgb = srgb_to_linear(rgb)
    return composite(rgb, mask)


def load_image_folder(path: str, size: int | None = None, bbox=None, masks: str = "",
                      color: bool = False) -> ImageViews:
    """The views of the image folder ``path`` (any format of
    :func:`.formats.read_folder`; ``masks``: COLMAP's mask folder), each
    mask and depth checked against its image's size and resampled to the
    camera with the longest side ``size`` (default: the images' own),
    brought into the scene frame: ``bbox`` (xmin ymin zmin xmax ymax zmax)
    where given, else the box the format records (cameras.json: [-1, 1]^3,
    IDR: the scale matrix's sphere), else the masks' visual hull
    (:func:`visual_hull_box`). With ``color``, each frame's photo too
    (:func:`read_photo`, area-resampled: :attr:`ImageViews.images`)."""
    ds = read_folder(path, masks)
    cams, ms, ds_depth, photos = [], [], [], []
    for fr in ds.frames:
        m = read_mask(fr.mask, fr.mask_channel, fr.where)
        w, h = fr.source_size
        if m.shape != (h, w):
            raise RunError(f"reference: {fr.where}: mask {fr.mask} is {m.shape[1]}x{m.shape[0]}, "
                           f"its image is {w}x{h}: they must match")
        cam = fr.camera.resized(size) if size else fr.camera
        cams.append(cam)
        ms.append(np.clip(area_resample(m, cam.height, cam.width), 0.0, 1.0))
        if color:
            if fr.image is None:
                raise RunError(f"color: {fr.where} has a mask but no photo ({ds.format} lists masks only); "
                               "the colour needs the photos")
            rgb = read_photo(fr.image, m, fr.where)
            photos.append(np.stack([area_resample(rgb[..., c], cam.height, cam.width) for c in range(3)], -1))
        if fr.depth is not None:
            if not fr.depth.lower().endswith(".exr"):
                raise RunError(f"reference: {fr.where}: depth {fr.depth}: expected an EXR of the distance along "
                               "each pixel ray (0 off the object); integer depth images (e.g. 16-bit PNG in "
                               "millimetres) must be converted first")
            try:
                d = next(iter(R.read_exr(fr.depth).values()))
            except ValueError as e:
                raise RunError(f"reference: {fr.where}: {e}") from None
            if d.shape != (h, w):
                raise RunError(f"reference: {fr.where}: depth {fr.depth} is {d.shape[1]}x{d.shape[0]}, "
                               f"its image is {w}x{h}: they must match")
            ds_depth.append(resample_depth(d, cam.height, cam.width))
        poll_interrupt()
    if ds_depth and len(ds_depth) != len(ms):
        raise RunError("reference: give depth for every view or for none")
    splits = [fr.split for fr in ds.frames]
    if bbox:
        box = np.reshape(np.asarray(bbox, np.float64), (2, 3))
    elif ds.bbox is not None:
        box = ds.bbox
    else:
        train = [i for i, s in enumerate(splits) if s == "train"] or list(range(len(cams)))
        box = visual_hull_box([cams[i] for i in train], [ms[i] for i in train], path)
    scale, center = frame_from_box(*box)
    cams = [c.transformed(scale, center) for c in cams]
    depths = [d * np.float32(scale) for d in ds_depth] if ds_depth else None
    return ImageViews(cams, ms, depths, splits, scale, center, ds.format, [fr.where for fr in ds.frames],
                      photos if color else None)


def training_views(splits, holdout: int = 0) -> tuple:
    """``(train, heldout)`` index arrays of the views: held out are those of
    another split than 'train' (a transforms file's val and test) and, with
    ``holdout`` K >= 2, every K-th view (indices K-1, 2K-1, ...)."""
    i = np.arange(len(splits))
    held = np.array([s != "train" for s in splits], bool)
    if holdout >= 2:
        held |= i % holdout == holdout - 1
    return i[~held], i[held]


def mask_iou(scene, masks, views, spp: int = 16) -> float:
    """The mean over ``views`` (sensor indices of ``scene``) of the IoU of
    the rendered mask (``spp`` samples per pixel, above 0.5) and the
    reference mask ``masks[i]`` (above 0.5): the training views' score, and
    the held-out views' (``heldout_mask_iou``)."""
    ious = []
    for i in (int(j) for j in views):
        m = R.render_mask(scene, i, spp=spp, seed=1000 + i).numpy() > 0.5
        r = np.asarray(masks[i]) > 0.5
        ious.append(float((m & r).sum() / max((m | r).sum(), 1)))
    return float(np.mean(ious)) if ious else float("nan")


def _axes_meeting_point(cameras) -> np.ndarray:
    """The point nearest (least squares) to every camera's optical axis."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cameras:
        T = np.asarray(c.to_world, np.float64)
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ T[:3, 3]
    if np.linalg.cond(A) > 1e8:  # parallel axes: a point ahead of the cameras
        T = np.asarray(cameras[0].to_world, np.float64)
        return np.mean([c.center for c in cameras], 0) + T[:3, 2]
    return np.linalg.solve(A, b)


def _project_on_mask(camera, mask, p):
    """``(seen, on, ix, iy)`` for the points ``p`` (N, 3) in one view: seen
    (in front of the camera, within its image), on a mask pixel above 0.5
    (seen ones only), and their pixel columns and rows."""
    uv, z = camera.project(p)
    ix, iy = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    seen = (z > 0) & (ix >= 0) & (iy >= 0) & (ix < mask.shape[1]) & (iy < mask.shape[0])
    on = np.zeros(len(p), bool)
    on[seen] = mask[iy[seen], ix[seen]] > 0.5
    return seen, on, ix, iy


def _hull(cameras, masks, lo, hi, n):
    """Lattice points (n^3 in the box lo, hi) inside every view's mask (in
    front of the camera, in its image, on a pixel above 0.5)."""
    axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(p), bool)
    for c, m in zip(cameras, masks):
        _, ok, _, _ = _project_on_mask(c, np.asarray(m), p[keep])
        keep[np.nonzero(keep)[0][~ok]] = False
    return p[keep], (hi - lo) / (n - 1)


#: the depth carving of ``init="hull"``: what a vertex must lie in front of
#: the nearest depth within this many cells of its pixel to be carved (cells)
CARVE_MARGIN = 1.0

#: the vote of ``init="hull"``: the share of the views that see a vertex
#: which may place it off their mask and still leave it inside
HULL_TOLERANCE = 0.25


def visual_hull_sdf(cameras, masks, grid, depths=None, margin: float = CARVE_MARGIN,
                    tolerance: float = HULL_TOLERANCE) -> np.ndarray:
    r"""The initial SDF ``init="hull"``: the visual hull of the masks on the
    grid's vertices, carved in front of the depth where there is depth, as a
    signed distance (numpy, one value per vertex, grid order, in the grid's
    units).

    Each view that sees a vertex (in front of the camera, within its image)
    votes it out when its pixel's mask is at most 0.5; a vertex is outside
    when more than ``tolerance`` :math:`\tau` of the :math:`n` views that
    see it vote it out (:math:`\text{votes} > \tau n`). With
    :math:`\tau = 0` this is the visual hull; a larger :math:`\tau` keeps a
    part that a few masks miss (a pixel wrongly off the object, a chunk cut
    out, a pose slightly off) instead of carving a tunnel through it, and
    keeps a little more of the free space next to large flat faces, which
    the fit carves. A view that does not see a vertex does not vote. With
    ``depths`` (per view: (H, W) distances along the pixel rays, 0 off the
    object; or None), a view also carves a vertex it sees nearer than the
    surface there:

    .. math::
        \lVert p - o \rVert < \min_{W} d - m \, h,

    the least depth on the object in the window :math:`W` of pixels around
    the vertex's that spans ``margin`` :math:`m` cells each side at the
    object's median depth (at least 3x3), less :math:`m` cells: a surface
    seen at a grazing angle is not carved through, nor is one behind a
    wrong depth far beyond it (the window's least depth is the nearest).
    Depth carves the space the views see through that the masks do not:
    concavities, and the inside of an open scan seen through its openings,
    along the rays that pass more than the window from a surface nearer
    than the vertex. Carved space enclosed by the kept vertices is filled:
    no view can see it; the vertices on the box's faces are outside, so that
    the surface is closed. The distance is that of the inside and outside
    vertex sets to each other (a Euclidean distance transform on the
    lattice), half a cell off so that the surface lies between them:

    .. math::
        s = h \, (d_{out} - \tfrac12) \text{ outside}, \qquad
        s = -h \, (d_{in} - \tfrac12) \text{ inside},

    with :math:`h` the cell and :math:`d` in cells. The hull holds every part
    the masks see, thin ones included; the fit then carves what only depth
    or more views tell apart. RunError where no vertex is inside."""
    from scipy.ndimage import binary_fill_holes, distance_transform_edt, minimum_filter

    p = grid.vertex_positions_numpy()
    h = float(np.min(grid.cell))
    votes = np.zeros(len(p), np.int32)
    views = np.zeros(len(p), np.int32)
    carved = np.zeros(len(p), bool)
    for i, (c, m) in enumerate(zip(cameras, masks)):
        m = np.asarray(m)
        seen, on_mask, ix, iy = _project_on_mask(c, m, p)
        d = None if depths is None or depths[i] is None else np.asarray(depths[i], np.float64).reshape(m.shape)
        if d is not None and (d > 0).any():
            on = d > 0
            # the window: ``margin`` cells each side at the object's median depth, at least 3x3
            half = int(np.ceil(margin * h * float(c.focal) / float(np.median(d[on])))) if margin > 0 else 0
            near = minimum_filter(np.where(on, d, np.inf), size=2 * max(half, 1) + 1, mode="nearest")
            dist = np.linalg.norm(p[seen] - c.center, axis=1)
            carved[seen] |= dist < near[iy[seen], ix[seen]] - margin * h
        votes += seen & ~on_mask
        views += seen
    inside = (votes <= tolerance * views) & ~carved
    nx, ny, nz = (r + 1 for r in grid.res)
    occ = binary_fill_holes(inside.reshape(nz, ny, nx))
    # the box's faces outside, as the sphere's: a surface the grid can close
    occ[[0, -1], :, :] = occ[:, [0, -1], :] = occ[:, :, [0, -1]] = False
    if not occ.any():
        raise RunError("init: the masks' visual hull has no grid vertex inside (use init 'sphere')")
    cell = np.asarray(grid.cell, np.float64)[::-1]  # (z, y, x) spacing
    d_out = distance_transform_edt(~occ, sampling=cell)
    d_in = distance_transform_edt(occ, sampling=cell) if not occ.all() else np.full(occ.shape, np.inf)
    sdf = np.where(occ, -(d_in - 0.5 * h), d_out - 0.5 * h)
    return np.minimum(sdf, 1.0).reshape(-1).astype(np.float32)


def visual_hull_box(cameras, masks, where: str, n: int = 40) -> np.ndarray:
    """(2, 3) box around the masks' visual hull: lattice points kept where
    every camera sees them inside its mask, first on an ``n^3`` lattice
    over a cube around the point nearest to all optical axes (half-side the
    farthest camera's distance to it), then on an ``n^3`` lattice over that
    hull's box; the result grown by one lattice cell. RunError where no
    point survives (the cameras see no common region: another axis
    convention, or masks that do not match the poses)."""
    x0 = _axes_meeting_point(cameras)
    r = max(float(np.max([np.linalg.norm(c.center - x0) for c in cameras])), 1e-9)
    lo, hi = x0 - r, x0 + r
    for _ in range(2):
        pts, cell = _hull(cameras, masks, lo, hi, n)
        if not len(pts):
            raise RunError(f"reference: {where}: the cameras see no common region inside all masks (visual hull "
                           "empty): poses in another axis convention, or masks that do not match them; give --bbox "
                           "to place the object by hand")
        lo, hi = pts.min(0) - cell, pts.max(0) + cell
    return np.stack([lo, hi])


#: what each format's poses are, for the hint when the box is behind a camera
CONVENTIONS = {
    "cameras.json": "cameras.json poses are camera-to-world in Mitsuba's axes (looking along local +z, +y up); "
                    "an OpenGL/Blender pose looks down -z: write it as a transforms.json",
    "transforms": "transforms.json poses are read as OpenGL/Blender camera-to-world (looking down -z, +y up); "
                  "OpenCV poses (looking down +z, +y down) must be converted, or written as a COLMAP model",
    "colmap": "COLMAP poses are read as world-to-camera (qvec, tvec) in OpenCV axes (+z forward, +y down)",
    "idr": "cameras.npz is read as world_mat_i = K [R | t] (world to pixels) with scale_mat_i the object's box",
}


def check_views(cameras, masks, where: str, box=((-1, -1, -1), (1, 1, 1)), tolerance=0.02, names=None,
                format: str = "cameras.json", bbox_given: bool = False) -> None:
    """RunError unless every view's mask has an inside pixel and the rays of
    its inside pixels pass through the grid's ``box`` (at most ``tolerance``
    of them missing it): otherwise the object is outside the box, or the
    poses follow another axis convention than Mitsuba's (camera looking
    along its local +z, +y up). ``cameras``: :class:`.cameras.Camera` in the
    grid frame; ``masks`` one (height, width) array each; ``names`` how
    messages name each view (default: 'view i of where'); ``format`` and
    ``bbox_given`` choose the hint."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    for i, (cam, m) in enumerate(zip(cameras, masks)):
        name = names[i] if names else f"view {i} of {where}"
        inside = np.asarray(m).reshape(-1) > 0.5
        if not inside.any():
            raise RunError(f"reference: {name}: the mask is empty (no pixel above 0.5)")
        sensor = mi.load_dict(cam.sensor_dict())
        ray = R.pixel_rays(sensor)
        o = np.stack([np.asarray(c.numpy(), np.float64) for c in (ray.o.x, ray.o.y, ray.o.z)], 1)[inside]
        d = np.stack([np.asarray(c.numpy(), np.float64) for c in (ray.d.x, ray.d.y, ray.d.z)], 1)[inside]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - o) / d, (hi - o) / d
        t_near = np.nanmax(np.minimum(t0, t1), axis=1)
        t_far = np.nanmin(np.maximum(t0, t1), axis=1)
        miss = ~((t_far >= np.maximum(t_near, 0.0)) & (t_far > 0))
        if miss.mean() > tolerance:
            T = np.asarray(cam.to_world)
            behind = float(np.dot(T[:3, 2], (lo + hi) / 2 - T[:3, 3])) <= 0
            placed = "--bbox misses the object" if bbox_given else "the box from the masks' visual hull is wrong"
            convention = CONVENTIONS.get(format, CONVENTIONS["cameras.json"])
            hint = (f" the box is behind the camera: the poses follow another axis convention ({convention}), "
                    f"or {placed}" if behind else
                    f" this camera does not see the box: {placed}, or this view's pose and mask disagree "
                    "(a wrong pose, or a mask of another view)")
            raise RunError(f"reference: {name}: {100 * miss.mean():.0f} % of the mask's pixels "
                           f"look past the grid's box;{hint}")


def render_references(vertices, faces, views, size=None, fov=None, out_dir=None, spp=64, colors=None):
    """Masks and depth of a reference mesh from each view (a
    :class:`.cameras.Camera`, or a camera-to-world matrix with ``size`` and
    ``fov``), written as EXR into ``out_dir``; lists of (height, width)
    arrays. With ``colors`` ((V, 3) linear RGB per vertex), also the photos
    of the diffuse mesh under the constant environment
    (:func:`~mi_flexicubes.render.render_color`), (height, width, 3) each,
    as a third list (``rgb_NNN.exr``)."""
    cams = [v if isinstance(v, Camera) else Camera(np.asarray(v, np.float64), float(fov), int(size), int(size))
            for v in views]
    os.makedirs(out_dir, exist_ok=True)
    color = colors is not None
    scene = mi.load_dict(R.mask_scene_dict(R.mesh_shape(vertices, faces, colors), cams, color=color))
    integrator = mi.load_dict(R.color_integrator()) if color else None
    masks, depths, photos = [], [], []
    for i, c in enumerate(cams):
        m = R.render_mask(scene, i, spp=spp, seed=i).numpy()
        dep, _ = R.render_depth(scene, i)
        dep = dep.numpy().reshape(c.height, c.width)
        R.write_exr(os.path.join(out_dir, f"view_{i:03d}.exr"), {"mask": m, "depth": dep}, (c.height, c.width))
        masks.append(m.astype(np.float32))
        depths.append(dep.astype(np.float32))
        if color:
            rgb = np.asarray(R.render_color(scene, i, integrator, spp=4 * spp, seed=i).numpy(), np.float32)
            R.write_exr(os.path.join(out_dir, f"rgb_{i:03d}.exr"), {k: rgb[..., j] for j, k in enumerate("RGB")},
                        (c.height, c.width))
            photos.append(rgb)
        poll_interrupt()
    return (masks, depths, photos) if color else (masks, depths)


# -- losses -------------------------------------------------------------------
