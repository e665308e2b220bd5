r"""Rendering masks and depth for reconstruction, with Mitsuba.

Masks: ``prb_projective`` with ``max_depth = 1`` (camera rays only, no
indirect or interior sampling: ``sppi = sppc = 0``), a black object and a
constant environment of radiance 1, so a pixel is ``1 - coverage``: an exact
binary mask whose gradients come from projective (silhouette) sampling.

Depth: pixel-centre rays are intersected with the scene (no gradient), then the
hit triangle's intersection distance is recomputed with the Moeller-Trumbore
formula from the differentiable vertex buffer:

.. math::
    t = \frac{(s \times e_1) \cdot e_2}{(d \times e_2) \cdot e_1},\quad
    s = o - v_0,\ e_1 = v_1 - v_0,\ e_2 = v_2 - v_0,

whose derivative is exact inside the silhouette; the silhouette itself is the
mask's business. The default camera rig is the bundled ``resources/rig.json``.
"""

from __future__ import annotations

import json
import os

import drjit as dr
import mitsuba as mi
import numpy as np

from . import resources

RIG_PATH = resources.rig()


def load_rig(path: str | None = None) -> dict:
    """The camera rig description (the bundled ``resources/rig.json`` by default)."""
    path = path or RIG_PATH
    if not os.path.isfile(path):
        raise ValueError(f"rig: camera rig file {path} not found")
    with open(path) as fh:
        return json.load(fh)


def look_at(origin, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(4, 4) camera-to-world matrix (Mitsuba's convention: +z forward)."""
    o, t = np.asarray(origin, np.float64), np.asarray(target, np.float64)
    up = np.asarray(up, np.float64)
    d = (t - o) / np.linalg.norm(t - o)
    if abs(np.dot(d, up)) > 0.999:
        up = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    return np.array(mi.ScalarTransform4f().look_at(origin=o.tolist(), target=t.tolist(),
                                                    up=up.tolist()).matrix, np.float64)


def fibonacci_views(n: int, distance: float, up=(0.0, 1.0, 0.0)) -> list[np.ndarray]:
    """``n`` camera-to-world matrices spread evenly on a sphere."""
    out = []
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for i in range(n):
        y = 1.0 - 2.0 * (i + 0.5) / n
        r = np.sqrt(max(0.0, 1.0 - y * y))
        phi = golden * i
        out.append(look_at(distance * np.array([r * np.cos(phi), y, r * np.sin(phi)]), up=up))
    return out


def sensor_dict(to_world, size: int, fov: float) -> dict:
    """A square ``perspective`` sensor (``fov`` horizontal, degrees); other
    cameras give their own (``recon.cameras.Camera.sensor_dict``)."""
    return {"type": "perspective", "fov": float(fov), "to_world": mi.ScalarTransform4f(np.asarray(to_world).tolist()),
            "film": {"type": "hdrfilm", "width": int(size), "height": int(size), "pixel_format": "luminance",
                     "rfilter": {"type": "box"}, "sample_border": True}}


def mask_integrator(sppp: int = 1) -> dict:
    """``prb_projective`` settings for mask (silhouette) losses: camera rays
    only (``max_depth`` 1), projective sampling of the primarily visible
    silhouettes (``sppp`` per pixel), no sampling of interior or indirect
    discontinuities (``sppi = sppc = 0``: a black object on a constant
    environment has none). Many times faster than the defaults
    (docs/benchmarks.md, "The plugin in a Mitsuba user's loop")."""
    return {"type": "prb_projective", "max_depth": 1, "sppi": 0, "sppc": 0, "sppp": int(sppp), "guiding": "none"}


def color_integrator(sppp: int = 1) -> dict:
    """``prb_projective`` settings for colour losses: a diffuse object under
    a constant environment, one bounce (``max_depth`` 2: the environment's
    light reaching the surface directly, the object's own occlusion
    included, interreflections not), the continuous derivative (``sppc``:
    ``mi.render``'s ``spp_grad``) and the primarily visible silhouettes
    (``sppp``), no sampling of occlusion discontinuities on the object
    (``sppi = 0``)."""
    return {"type": "prb_projective", "max_depth": 2, "sppi": 0, "sppp": int(sppp), "guiding": "none"}


#: the mesh attribute holding each vertex's diffuse colour (linear RGB)
COLOR_ATTRIBUTE = "vertex_color"


def color_bsdf() -> dict:
    """A diffuse BSDF whose reflectance is each vertex's colour
    (:data:`COLOR_ATTRIBUTE`, interpolated over the triangles)."""
    return {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": COLOR_ATTRIBUTE}}


def render_color(scene, sensor: int, integrator, params=None, spp: int = 4, spp_grad: int = 1,
                 seed: int = 0) -> mi.TensorXf:
    """(H, W, 3) linear RGB of ``scene`` (:func:`mask_scene_dict` with
    ``color``) from ``sensor`` with ``integrator`` (a loaded
    :func:`color_integrator`), differentiable through ``params``."""
    return mi.render(scene, params, sensor=sensor, integrator=integrator, spp=spp, spp_grad=spp_grad, seed=seed)


def shaded_integrator() -> dict:
    """``direct_projective`` settings for shaded losses (a diffuse object
    under a directional light and a constant ambient term): direct
    illumination only, the continuous derivative (``sppc``) and the primarily
    visible silhouettes (``sppp``; both take ``mi.render``'s ``spp``), no
    sampling of shadow and occlusion discontinuities (``sppi = 0``: exact
    where the object shadows or occludes no part of itself, biased
    elsewhere)."""
    return {"type": "direct_projective", "sppc": 1, "sppp": 1, "sppi": 0, "guiding": "none"}


def view_sensor(view, size=None, fov=None) -> dict:
    """The sensor dict of one view: a camera-to-world matrix (with the
    square ``size`` and ``fov`` of :func:`sensor_dict`), a sensor dict, or
    an object with a ``sensor_dict()`` method (``recon.cameras.Camera``:
    per-view size, fov and principal point)."""
    if isinstance(view, dict):
        return view
    if hasattr(view, "sensor_dict"):
        return view.sensor_dict()
    if size is None or fov is None:
        raise ValueError("views: a camera-to-world matrix needs the size and fov of its sensor")
    return sensor_dict(view, size, fov)


def shaded_scene_dict(shape, views, size: int | None = None, fov: float | None = None, light_direction=(-0.3, -0.7, -0.6),
                      irradiance: float = 2.5, ambient: float = 0.15, albedo: float = 0.6) -> dict:
    """A scene rendering ``shape`` (a plugin dict or a loaded ``mi.Mesh``),
    grey diffuse, lit by a directional light (``light_direction``, the
    direction the light travels) and a constant ambient term, on a black
    background: one sensor per camera-to-world matrix of ``views``;
    :func:`shaded_integrator`'s settings."""
    grey = {"type": "diffuse", "reflectance": {"type": "rgb", "value": float(albedo)}}
    if isinstance(shape, dict):
        obj = dict(shape, bsdf=grey)
    else:
        shape.set_bsdf(mi.load_dict(grey))
        obj = shape
    d = {"type": "scene", "integrator": shaded_integrator(),
         "sun": {"type": "directional", "direction": [float(x) for x in light_direction],
                 "irradiance": {"type": "rgb", "value": float(irradiance)}},
         "object": obj}
    if ambient > 0:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": float(ambient)}}
    for i, T in enumerate(views):
        d[f"view_{i:03d}"] = view_sensor(T, size, fov)
    return d


def mask_scene_dict(shape, views, size: int | None = None, fov: float | None = None, sppp: int = 1,
                    color: bool = False) -> dict:
    """A scene rendering ``1 - mask`` of ``shape`` (a plugin dict or a loaded
    ``mi.Mesh``) from each view (one sensor each, :func:`view_sensor`: a
    matrix with ``size`` and ``fov``, or a camera of its own) on a
    constant environment of radiance 1. With ``color``, the object is
    :func:`color_bsdf` (its mesh needs the attribute before a render) and
    the films RGB, for :func:`render_color` too; the mask render
    (:func:`mask_integrator`: camera rays only) never looks at the BSDF."""
    black = color_bsdf() if color else {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
    if isinstance(shape, dict):
        obj = dict(shape, bsdf=black)
    else:
        shape.set_bsdf(mi.load_dict(black))
        obj = shape
    d = {"type": "scene",
         "integrator": mask_integrator(sppp),
         "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
         "object": obj}
    for i, T in enumerate(views):
        d[f"view_{i:03d}"] = view_sensor(T, size, fov)
        if color:
            d[f"view_{i:03d}"] = dict(d[f"view_{i:03d}"], film=dict(d[f"view_{i:03d}"]["film"], pixel_format="rgb"))
    return d


def mesh_shape(vertices, faces, colors=None) -> mi.Mesh:
    """A ``mi.Mesh`` from numpy arrays (``colors``: (V, 3) linear RGB, the
    :data:`COLOR_ATTRIBUTE` of :func:`color_bsdf`)."""
    mesh = mi.Mesh("reference", len(vertices), len(faces))
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    p.update()
    if colors is not None:
        mesh.add_attribute(COLOR_ATTRIBUTE, 3, mi.Float(np.asarray(colors, np.float32).ravel()))
    return mesh


def render_mask(scene, sensor: int, params=None, spp: int = 4, spp_grad: int = 1, seed: int = 0) -> mi.TensorXf:
    """(H, W) coverage in [0, 1], differentiable through ``params``."""
    img = mi.render(scene, params, sensor=sensor, spp=spp, spp_grad=spp_grad, seed=seed)
    return 1.0 - img[..., 0]


def pixel_rays(sensor) -> mi.Ray3f:
    """One ray through each pixel centre, row-major from the top-left."""
    w, h = (int(x) for x in sensor.film().crop_size())
    idx = dr.arange(mi.UInt32, w * h)
    y = idx // w
    x = idx - y * w
    pos = mi.Point2f((mi.Float(x) + 0.5) / w, (mi.Float(y) + 0.5) / h)
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    return mi.Ray3f(ray)


def render_depth(scene, sensor: int, vertex_buffer=None):
    """Depth (distance along the pixel-centre ray) and hit mask, each (H*W,).

    With ``vertex_buffer`` (the shape's flat, grad-enabled vertex positions)
    the depth of hit pixels is differentiable with respect to it.
    """
    s = scene.sensors()[sensor]
    ray = pixel_rays(s)
    si = scene.ray_intersect(ray)
    hit = si.is_valid()
    if vertex_buffer is None:
        return dr.select(hit, si.t, 0.0), hit
    shape = scene.shapes()[0]
    fi = si.prim_index
    faces = shape.faces_buffer()
    v = [_vertex(vertex_buffer, dr.gather(mi.UInt32, faces, fi * 3 + k, hit), hit) for k in range(3)]
    e1, e2 = v[1] - v[0], v[2] - v[0]
    pvec = dr.cross(ray.d, e2)
    det = dr.dot(e1, pvec)
    tvec = ray.o - v[0]
    qvec = dr.cross(tvec, e1)
    det = dr.select(hit & (dr.abs(det) > 1e-12), det, 1.0)
    t = dr.dot(e2, qvec) / det
    return dr.select(hit, t, 0.0), hit


def _vertex(flat, index, active):
    """Vertex ``index`` of a flat (x0, y0, z0, x1, ...) buffer, differentiably.

    One gather per coordinate in ``Local`` mode: gathers of whole 3-vectors
    from an unravelled buffer lost two thirds of the gradient here (their
    scatter-adds into one target under Dr.Jit's default LLVM mode)."""
    return mi.Point3f(*[dr.gather(mi.Float, flat, index * 3 + a, active, mode=dr.ReduceMode.Local)
                        for a in range(3)])


def write_exr(path: str, channels: dict, size) -> None:
    """Write named single-channel (H*W,) or (H, W) arrays as one EXR,
    atomically; ``size`` the side of a square image or ``(H, W)``."""
    names = list(channels)
    h, w = (size, size) if np.isscalar(size) else (int(size[0]), int(size[1]))
    arr = np.stack([np.asarray(channels[k], np.float32).reshape(h, w) for k in names], axis=-1)
    bmp = mi.Bitmap(arr, mi.Bitmap.PixelFormat.MultiChannel, names)
    tmp = path + ".tmp.exr"
    bmp.write(tmp)
    os.replace(tmp, path)


def read_exr(path: str) -> dict:
    """Channels of an EXR (or PNG, JPEG, ..., as 'Y'/'R'...) as float32 (H, W)
    arrays. Integer images are scaled by their component format's range
    (8-bit: / 255, 16-bit: / 65535, 32-bit: / (2^32 - 1)), whatever their
    values, so 1 is full intensity; float images are returned as stored."""
    try:
        bmp = mi.Bitmap(path)
    except Exception as e:  # Mitsuba raises RuntimeError for unreadable files
        raise ValueError(f"image: cannot read {path}: {e}") from None
    full = {mi.Struct.Type.UInt8: 255.0, mi.Struct.Type.UInt16: 65535.0,
            mi.Struct.Type.UInt32: 4294967295.0}.get(bmp.component_format())
    arr = np.asarray(bmp, dtype=np.float64 if full else np.float32)
    if full:
        arr = (arr / full).astype(np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    names = [f.name for f in bmp.struct_()]
    if len(names) != arr.shape[-1]:
        names = [f"c{i}" for i in range(arr.shape[-1])]
    return {n: arr[..., i] for i, n in enumerate(names)}
