"""Pictures of meshes and runs: shaded renders, wireframes, labelled panels,
loss plots, as RGB ``uint8`` arrays and PNG files (written atomically).

Renders are Mitsuba ray casts: one ray per sub-pixel (``ss`` x ``ss`` per
pixel, averaged) through a perspective camera (``to_world`` a 4x4
camera-to-world matrix in Mitsuba's convention, the camera looking along its
local +z, ``fov`` the horizontal field of view in degrees, square images),
shaded as a grey diffuse surface under a directional light fixed to the camera
(from the upper left, behind the viewer) plus an ambient term, two-sided, with
flat (per-triangle) normals, or with the normals as colour
(``(n + 1) / 2``, world frame). The wireframe projects every edge of the mesh
with the same camera and draws the points of it that pass a depth test
against the ray-cast depth, so hidden edges stay hidden.

Everything here takes numpy arrays (vertices ``(V, 3)``, faces ``(F, 3)``) and
needs a Mitsuba variant to be set (:func:`mi_flexicubes.select_variant`).
Drawing is Pillow's.
"""

from __future__ import annotations

import os

import numpy as np

from .mesh import read_mesh

#: background, wireframe and label colours (RGB, 0-255)
BACKGROUND = (24, 24, 28)
WIRE = (20, 24, 36)
TEXT = (235, 235, 235)
#: mask difference colours: reference only (missing in the fit), fit only (extra)
MISSING = (230, 60, 60)
EXTRA = (60, 140, 240)
BOTH = (110, 110, 110)

DEFAULT_FOV = 40.0
DEFAULT_DISTANCE = 3.6
#: the longest side objects are scaled to (as in a reconstruction)
OBJECT_SIZE = 1.8


# -- cameras ------------------------------------------------------------------

def orbit_camera(azimuth: float = 130.0, elevation: float = 20.0, distance: float = DEFAULT_DISTANCE,
                 target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A camera-to-world matrix on a sphere around ``target`` (degrees; +y up,
    azimuth 0 on +z)."""
    from .render import look_at

    a, e = np.radians(azimuth), np.radians(elevation)
    o = np.asarray(target, float) + distance * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
    return look_at(o, target)


def default_camera() -> np.ndarray:
    """The camera of :func:`mesh_picture` and ``evolution.png``: a three-quarter
    view from slightly above (azimuth 130 degrees from +z, elevation 20), a
    little farther than the rig's cameras so that objects of size 1.8 at the
    origin fit a 40-degree image whole."""
    return orbit_camera()


def normalize(vertices, center=None, scale=None):
    """Vertices moved to ``center`` 0 and scaled by ``scale`` (by default the
    bounding box's centre and the scale giving a longest side of 1.8)."""
    v = np.asarray(vertices, np.float64)
    if center is None or scale is None:
        lo, hi = (v.min(0), v.max(0)) if len(v) else (np.zeros(3), np.ones(3))
        center = (lo + hi) / 2 if center is None else center
        scale = OBJECT_SIZE / max(float(np.max(hi - lo)), 1e-12) if scale is None else scale
    return (v - np.asarray(center, np.float64)) * float(scale)


def _camera_rays(to_world, fov, size, ss=1):
    """Origins (3,) and unit directions (N, 3) of the ``size*ss`` squared
    sub-pixel centres, row-major from the top-left (Mitsuba's convention:
    local +x to the left of the image, +y up)."""
    T = np.asarray(to_world, np.float64)
    n = int(size) * int(ss)
    t = np.tan(np.radians(fov) / 2)
    c = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid(t * (1 - 2 * c), t * (1 - 2 * c))
    d = np.stack([x.ravel(), y.ravel(), np.ones(n * n)], 1).astype(np.float32) @ T[:3, :3].T.astype(np.float32)
    d /= np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
    return T[:3, 3].copy(), d


def project(points, to_world, fov, size):
    """Pixel coordinates (N, 2) (x right, y down; pixel centres at +0.5) and
    the distance from the camera (N,) of world ``points``; points behind the
    camera get distance <= 0."""
    T = np.asarray(to_world, np.float64)
    inv = np.linalg.inv(T)
    p = np.asarray(points, np.float64) @ inv[:3, :3].T + inv[:3, 3]
    t = np.tan(np.radians(fov) / 2)
    z = np.where(np.abs(p[:, 2]) < 1e-12, 1e-12, p[:, 2])
    u = (1 - p[:, 0] / (z * t)) / 2 * size
    v = (1 - p[:, 1] / (z * t)) / 2 * size
    dist = np.linalg.norm(p, axis=1) * np.sign(p[:, 2])
    return np.stack([u, v], 1), dist


# -- ray casting ----------------------------------------------------------------

class Caster:
    """A Mitsuba scene holding one mesh, for ray casts from any camera."""

    def __init__(self, vertices, faces):
        import mitsuba as mi

        from .render import mesh_shape

        self.empty = len(faces) == 0 or len(vertices) == 0
        if not self.empty:
            self.scene = mi.load_dict({"type": "scene", "object": mesh_shape(vertices, faces)})
            self.face_normals = _face_normals(vertices, faces)
        self._last = (None, None)

    def cast(self, to_world, fov, size, ss=1):
        """Per sub-pixel: hit mask, distance, world normal of the hit face
        (flat), each flattened, and the ray directions (the last camera's
        kept: shading, coverage and depth of one view share a cast)."""
        key = (np.asarray(to_world, np.float64).tobytes(), float(fov), int(size), int(ss))
        if self._last[0] != key:
            self._last = (key, self._cast(to_world, fov, size, ss))
        return self._last[1]

    def _cast(self, to_world, fov, size, ss):
        import drjit as dr
        import mitsuba as mi

        T = np.asarray(to_world, np.float64)
        n = int(size) * int(ss)
        if self.empty:
            _, d = _camera_rays(to_world, fov, size, ss)
            return np.zeros(n * n, bool), np.zeros(n * n, np.float32), np.zeros((n * n, 3), np.float32), d
        # the rays of _camera_rays, generated in the kernel that casts them
        idx = dr.arange(mi.UInt32, n * n)
        row = idx // n
        col = idx - row * n
        t = float(np.tan(np.radians(fov) / 2))
        lx = t * (1.0 - 2.0 * (mi.Float(col) + 0.5) / n)
        ly = t * (1.0 - 2.0 * (mi.Float(row) + 0.5) / n)
        Rm = T[:3, :3]
        d = dr.normalize(mi.Vector3f(*[float(Rm[k, 0]) * lx + float(Rm[k, 1]) * ly + float(Rm[k, 2])
                                       for k in range(3)]))
        ray = mi.Ray3f(mi.Point3f(*[float(c) for c in T[:3, 3]]), d)
        si = self.scene.ray_intersect(ray)
        hit_j = si.is_valid()
        nd_j = dr.select(hit_j, dr.dot(si.n, d), 0.0)
        dr.eval(hit_j, si.t, si.prim_index, d, nd_j)
        hit = np.asarray(hit_j.numpy(), bool)
        tt = np.where(hit, np.asarray(si.t.numpy(), np.float32), 0.0).astype(np.float32)
        prim = np.asarray(si.prim_index.numpy(), np.int64)
        nrm = np.zeros((n * n, 3), np.float32)
        nrm[hit] = self.face_normals[prim[hit]]
        dd = np.stack([np.asarray(c.numpy(), np.float32) for c in (d.x, d.y, d.z)], 1)
        return hit, tt, nrm, dd


def _face_normals(vertices, faces):
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(ln > 0, ln, 1.0)).astype(np.float32)


def _downsample(a, ss):
    if ss == 1:
        return a
    out = a[0::ss, 0::ss].astype(np.float32)
    for i in range(ss):
        for j in range(ss):
            if i or j:
                out += a[i::ss, j::ss]
    return out * np.float32(1.0 / (ss * ss))


def depth_image(vertices, faces, to_world, fov, size, caster=None):
    """Distance along each pixel-centre ray to the mesh (0 where it misses),
    and the hit mask, each (size, size)."""
    caster = caster or Caster(vertices, faces)
    hit, t, _, _ = caster.cast(to_world, fov, size, 1)
    return t.reshape(size, size), hit.reshape(size, size)


def coverage_image(vertices, faces, to_world, fov, size, ss=3, caster=None):
    """(size, size) share of each pixel covered by the mesh (``ss`` squared rays per pixel)."""
    caster = caster or Caster(vertices, faces)
    hit, _, _, _ = caster.cast(to_world, fov, size, ss)
    return _downsample(hit.reshape(size * ss, size * ss).astype(np.float64), ss)


def shaded(vertices, faces, to_world, fov=DEFAULT_FOV, size=256, mode="shaded", wireframe=False, ss=2,
           ambient=0.18, albedo=0.75, light=(-0.45, 0.55, -0.7), caster=None) -> np.ndarray:
    """(size, size, 3) uint8: the mesh from the camera ``to_world``, grey
    diffuse under a directional light fixed to the camera (``light``: the
    direction towards it in camera coordinates, x left, y up, z forward) plus
    ``ambient``, or ``mode='normals'`` (world normals as colour), on
    :data:`BACKGROUND`; ``wireframe`` overlays the visible edges."""
    if mode not in ("shaded", "normals"):
        raise ValueError(f"mode: expected 'shaded' or 'normals', got {mode!r}")
    caster = caster or Caster(vertices, faces)
    n_px = size * ss
    hit, t, nrm, d = caster.cast(to_world, fov, size, ss)
    if mode == "normals":
        col = (nrm + 1.0) / 2.0
    else:
        T = np.asarray(to_world, np.float64)
        lw = (T[:3, :3] @ (np.asarray(light, np.float64) / np.linalg.norm(light))).astype(np.float32)
        nd = np.einsum("ij,ij->i", nrm, d)
        flip = np.where(nd > 0, -1.0, 1.0).astype(np.float32)  # two-sided
        lam = np.clip((nrm @ lw) * flip, 0.0, None)
        # a little view-dependent term keeps faces turned from the light readable
        view = np.abs(nd)
        g = ambient + albedo * lam * 0.85 + 0.12 * view
        col = np.repeat(np.clip(g, 0, 1)[:, None], 3, 1)
    bg = np.asarray(BACKGROUND, np.float32) / 255
    img = np.where(hit[:, None], col.astype(np.float32), bg).reshape(n_px, n_px, 3)
    if wireframe and not caster.empty:
        wire = _wire_coverage(vertices, faces, to_world, fov, n_px, t.reshape(n_px, n_px), hit.reshape(n_px, n_px),
                              width=max(1, ss // 2 + (ss > 1)))
        a = 0.75 * wire[..., None]
        img = img * (1 - a) + a * (np.asarray(WIRE, np.float32) / 255)
    return (np.clip(_downsample(img, ss), 0, 1) * 255 + 0.5).astype(np.uint8)


def edges(faces) -> np.ndarray:
    """The unique undirected edges (E, 2) of a triangle list."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return np.zeros((0, 2), np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def _wire_coverage(vertices, faces, to_world, fov, n, depth, hit, width=1):
    """(n, n) in [0, 1]: the mesh's edges that pass the depth test, sampled
    every half pixel and drawn ``width`` pixels wide."""
    v = np.asarray(vertices, np.float64)
    e = edges(faces)
    uv, dist = project(v, to_world, fov, n)
    a, b = e[:, 0], e[:, 1]
    keep = (dist[a] > 0) & (dist[b] > 0)
    a, b = a[keep], b[keep]
    if len(a) == 0:
        return np.zeros((n, n))
    length = np.linalg.norm(uv[a] - uv[b], axis=1)
    ok = np.isfinite(length) & (length < 4 * n)
    a, b, length = a[ok], b[ok], length[ok]
    k = np.maximum(2, np.ceil(2 * length).astype(np.int64) + 1)
    edge = np.repeat(np.arange(len(a)), k)
    start = np.cumsum(k) - k
    s = (np.arange(k.sum()) - start[edge]) / (k[edge] - 1)
    p = v[a[edge]] * (1 - s)[:, None] + v[b[edge]] * s[:, None]
    puv, pd = project(p, to_world, fov, n)
    x, y = np.floor(puv[:, 0]).astype(np.int64), np.floor(puv[:, 1]).astype(np.int64)
    inside = (x >= 0) & (x < n) & (y >= 0) & (y < n) & (pd > 0)
    x, y, pd = x[inside], y[inside], pd[inside]
    # the surface near an edge is at the edge's depth: the farthest hit in a
    # 3x3 neighbourhood (grazing faces, silhouettes) with a relative margin
    far = np.where(hit, depth, np.inf)
    pad = np.pad(far, 1, mode="edge")
    nb = pad[1:n + 1, 1:n + 1].copy()
    for i in range(3):
        for j in range(3):
            np.maximum(nb, pad[i:i + n, j:j + n], out=nb)
    visible = pd <= nb[y, x] * 1.004 + 1e-4
    out = np.zeros((n, n), np.float32)
    out[y[visible], x[visible]] = 1.0
    for _ in range(width - 1):
        grown = out.copy()
        grown[1:, :] = np.maximum(grown[1:, :], out[:-1, :])
        grown[:, 1:] = np.maximum(grown[:, 1:], out[:, :-1])
        out = grown
    return out


# -- drawing --------------------------------------------------------------------

def font(size: int = 14):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        return ImageFont.load_default()


def label(img, text, xy=(6, 4), size=None, color=TEXT):
    """``img`` (H, W, 3 uint8) with ``text`` drawn at ``xy`` on a dark box."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(np.ascontiguousarray(img))
    dr = ImageDraw.Draw(im)
    f = font(size or max(11, img.shape[0] // 18))
    box = dr.textbbox(xy, text, font=f)
    dr.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
    dr.text(xy, text, fill=color, font=f)
    return np.asarray(im)


def grid(images, cols=None, gap=2, fill=(0, 0, 0)):
    """Equal-sized (H, W, 3) images in rows of ``cols`` (default: one row)."""
    images = list(images)
    cols = cols or len(images)
    rows = -(-len(images) // cols)
    h, w = images[0].shape[:2]
    out = np.empty((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), np.uint8)
    out[:] = fill
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = im
    return out


def write_png(path, img) -> None:
    """Write an (H, W) or (H, W, 3) image (uint8, or float in [0, 1]) as PNG, atomically."""
    from PIL import Image

    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp.png"
    Image.fromarray(np.ascontiguousarray(a)).save(tmp, format="PNG", compress_level=3)
    os.replace(tmp, path)


# colour map (a perceptually ordered dark-blue -> purple -> orange -> yellow ramp, like 'inferno')
_RAMP = np.array([[0, 0, 4], [40, 11, 84], [101, 21, 110], [159, 42, 99], [212, 72, 66],
                  [245, 125, 21], [250, 193, 39], [252, 255, 164]], np.float64) / 255


def colormap(x) -> np.ndarray:
    """Values in [0, 1] to RGB floats (..., 3) on :data:`_RAMP`."""
    x = np.clip(np.asarray(x, np.float64), 0, 1) * (len(_RAMP) - 1)
    i = np.minimum(np.floor(x).astype(np.int64), len(_RAMP) - 2)
    t = (x - i)[..., None]
    return _RAMP[i] * (1 - t) + _RAMP[i + 1] * t


def mask_difference(ref, fit) -> np.ndarray:
    """(H, W, 3) uint8 from two coverage images in [0, 1]: both in grey,
    reference only (missing) in :data:`MISSING`, fit only (extra) in
    :data:`EXTRA`, neither background; fractional coverage blended."""
    r, f = np.clip(ref, 0, 1)[..., None], np.clip(fit, 0, 1)[..., None]
    both = np.minimum(r, f)
    miss = np.clip(r - f, 0, 1)
    extra = np.clip(f - r, 0, 1)
    none = np.clip(1 - both - miss - extra, 0, 1)
    c = lambda k: np.asarray(k, np.float64)  # noqa: E731
    img = both * c(BOTH) + miss * c(MISSING) + extra * c(EXTRA) + none * c(BACKGROUND)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def depth_error(ref_depth, ref_hit, fit_depth, fit_hit, scale=None, unit=OBJECT_SIZE, ss=1):
    """(H, W, 3) uint8: ``|fit - ref|`` depth where both hit, as a percentage
    of ``unit`` (the object's size) on :func:`colormap` up to ``scale`` (the
    99th percentile by default), a dark grey where only one hits, with a
    colour bar and its range drawn in; inputs at ``ss`` times the output's
    size (averaged down). Returns ``(image, scale)``."""
    from PIL import Image, ImageDraw

    both = ref_hit & fit_hit
    err = np.abs(fit_depth - ref_depth) / unit * 100
    if scale is None:
        scale = float(np.percentile(err[both], 99)) if both.any() else 1.0
        scale = max(scale, 1e-3)
    img = np.empty(err.shape + (3,))
    img[:] = np.asarray(BACKGROUND, np.float64) / 255
    img[ref_hit ^ fit_hit] = 0.3
    img[both] = colormap(err[both] / scale)
    img = _downsample(img, ss)
    h, w = img.shape[:2]
    out = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    # the colour bar, bottom right
    bw, bh = max(8, w // 24), h // 2
    x0, y0 = w - bw - 8, h - bh - 10
    ramp = colormap(np.linspace(1, 0, bh))[:, None, :].repeat(bw, 1)
    out[y0:y0 + bh, x0:x0 + bw] = (ramp * 255 + 0.5).astype(np.uint8)
    im = Image.fromarray(out)
    dr = ImageDraw.Draw(im)
    f = font(max(10, h // 22))
    dr.rectangle((x0 - 1, y0 - 1, x0 + bw, y0 + bh), outline=TEXT)
    for val, yy in ((scale, y0), (scale / 2, y0 + bh // 2), (0.0, y0 + bh)):
        txt = f"{val:.2g}%"
        tb = dr.textbbox((0, 0), txt, font=f)
        dr.text((x0 - 4 - (tb[2] - tb[0]), yy - (tb[3] - tb[1]) // 2 - tb[1]), txt, fill=TEXT, font=f)
    return np.asarray(im), scale


def upsample(img, size) -> np.ndarray:
    """Nearest-neighbour resize of an (h, h[, C]) image to (size, size[, C])."""
    img = np.asarray(img)
    idx = (np.arange(size) * img.shape[0]) // size
    return img[idx][:, idx]


# -- meshes and runs ----------------------------------------------------------------

def mesh_picture(vertices, faces, size=512, wireframe=False, turntable=0, mode="shaded", to_world=None,
                 fov=DEFAULT_FOV, labels=None) -> np.ndarray:
    """A normalised mesh (see :func:`normalize`: the caller's job) from the
    default camera, or ``turntable`` views around the y axis in a grid of at
    most 4 columns (each ``size`` wide and labelled with its azimuth)."""
    caster = Caster(vertices, faces)
    if not turntable:
        T = default_camera() if to_world is None else to_world
        img = shaded(vertices, faces, T, fov, size, mode, wireframe, caster=caster)
        return label(img, labels[0]) if labels else img
    frames = []
    for i in range(int(turntable)):
        az = 130.0 + 360.0 * i / turntable
        img = shaded(vertices, faces, orbit_camera(az), fov, size, mode, wireframe, caster=caster)
        frames.append(label(img, f"{az % 360:.0f}°"))
    return grid(frames, cols=_columns(len(frames)))


def _columns(n, most=4):
    """Columns for ``n`` frames: all in one row up to ``most``, else the
    count from ``most`` down to 3 that leaves the fewest empty cells."""
    if n <= most:
        return n
    return min(range(most, 2, -1), key=lambda c: (-n) % c)


def run_frame(run_dir):
    """``(center, scale)`` of a run folder (``views.json`` or ``run.json``), or None."""
    import json

    for name in ("views.json", "run.json"):
        p = os.path.join(run_dir, name)
        try:
            with open(p) as fh:
                fr = json.load(fh).get("frame")
            return np.asarray(fr["center"], np.float64), float(fr["scale"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
    return None


def snapshot_meshes(run_dir):
    """``[(iteration, path)]`` of ``snapshots/mesh_NNNNN.ply``, by iteration."""
    d = os.path.join(run_dir, "snapshots")
    out = []
    if os.path.isdir(d):
        for name in os.listdir(d):
            if name.startswith("mesh_") and name.endswith(".ply") and name[5:-4].isdigit():
                out.append((int(name[5:-4]), os.path.join(d, name)))
    return sorted(out)


def pick_evenly(items, n):
    """At most ``n`` of ``items``, evenly spaced, the first and the last included."""
    items = list(items)
    if len(items) <= n:
        return items
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[i] for i in idx]


def evolution(frames, center, scale, size=256, max_frames=8, to_world=None, fov=DEFAULT_FOV, cols=4):
    """The surface over a run: ``frames`` ``[(label, (vertices, faces) or a
    mesh path)]`` (reference coordinates, mapped with ``center``, ``scale``
    to the normalised frame), at most ``max_frames`` evenly spaced, shaded with
    the wireframe from one camera, each labelled; rows of ``cols``."""
    frames = pick_evenly(frames, max_frames)
    T = default_camera() if to_world is None else to_world
    imgs = []
    for text, mesh in frames:
        v, f = read_mesh(mesh, "path") if isinstance(mesh, str) else mesh
        v = normalize(v, center, scale)
        imgs.append(label(shaded(v, f, T, fov, size, wireframe=True), text))
    return grid(imgs, cols=_columns(len(imgs), cols))


def view_panels(fit_mesh, to_world, fov, size, ref_mesh=None, ref_mask=None, ref_depth=None, title=None,
                fit_caster=None, ref_caster=None):
    """One view of a run, four labelled (size, size) panels in a row: the
    reference shaded (its mesh's render, else its mask upsampled), the
    reconstruction shaded, the mask difference (missing / extra) and the
    depth error (where the reference has depth). Meshes in the normalised
    frame; ``ref_mask`` / ``ref_depth`` (h, h) images at the fit's size;
    the casters (one scene per mesh) may be given to be reused over views."""
    fv, ff = fit_mesh
    ss = 2
    n = size * ss
    fc = fit_caster or Caster(fv, ff)
    fit_img = shaded(fv, ff, to_world, fov, size, ss=ss, caster=fc)
    fit_hit, fit_d, _, _ = fc.cast(to_world, fov, size, ss)
    fit_hit, fit_d = fit_hit.reshape(n, n), fit_d.reshape(n, n)
    fit_cov = _downsample(fit_hit.astype(np.float32), ss)
    if ref_mesh is not None:
        rc = ref_caster or Caster(*ref_mesh)
        ref_img = shaded(*ref_mesh, to_world, fov, size, ss=ss, caster=rc)
        ref_hit, ref_d, _, _ = rc.cast(to_world, fov, size, ss)
        ref_hit, ref_d = ref_hit.reshape(n, n), ref_d.reshape(n, n)
        ref_cov = _downsample(ref_hit.astype(np.float32), ss)
        ref_name = "reference"
    else:
        m = np.clip(upsample(ref_mask, size), 0, 1)[..., None]
        ref_img = (np.asarray(BACKGROUND) * (1 - m) + 200.0 * m + 0.5).astype(np.uint8)
        ref_cov = upsample(ref_mask, size).astype(np.float32)
        ref_name = "reference mask"
        if ref_depth is not None:
            ref_d = upsample(ref_depth, n).astype(np.float32)
            ref_hit = ref_d > 0
        else:
            ref_d = ref_hit = None
    diff = mask_difference(ref_cov, fit_cov)
    lab = max(11, size // 18)
    diff = label(diff, "missing", (6, 4 + 1.6 * lab), lab, MISSING)
    diff = label(diff, "extra", (6, 4 + 3.0 * lab), lab, EXTRA)
    if ref_d is not None:
        err, _ = depth_error(ref_d, ref_hit, fit_d, fit_hit, ss=ss)
        err_name = "|depth error|, % of size"
    else:
        err = np.empty((size, size, 3), np.uint8)
        err[:] = BACKGROUND
        err_name = "no reference depth"
    panels = [label(ref_img, title + ": " + ref_name if title else ref_name),
              label(fit_img, "reconstruction"), label(diff, "mask difference"), label(err, err_name)]
    return grid(panels, gap=2)


def losses_plot(path_or_array, columns=None, size=(720, 420)) -> np.ndarray:
    """(H, W, 3) uint8: the loss terms over iterations (log scale) from
    ``losses.csv`` (or an array whose first column is the iteration), one
    coloured line per term with positive values, with axes, decade ticks and
    a legend."""
    from PIL import Image, ImageDraw

    if isinstance(path_or_array, str):
        with open(path_or_array) as fh:
            header = fh.readline().strip().split(",")
        data = np.loadtxt(path_or_array, delimiter=",", skiprows=1, ndmin=2)
        columns = columns or header
    else:
        data = np.asarray(path_or_array, np.float64)
        data = data.reshape(len(data), -1) if data.size else np.zeros((0, 1))
        columns = columns or ["iteration"] + [f"c{i}" for i in range(1, data.shape[1])]
    W, H = size
    im = Image.new("RGB", (W, H), (255, 255, 255))
    dr = ImageDraw.Draw(im)
    f = font(13)
    left, right, top, bottom = 64, 130, 30, 44
    x0, x1, y0, y1 = left, W - right, top, H - bottom
    dr.text((left, 8), "losses", fill=(0, 0, 0), font=f)
    series = []
    if data.size and data.shape[1] > 1:
        it = data[:, 0]
        for k in range(1, data.shape[1]):
            y = data[:, k]
            if np.any(np.isfinite(y) & (y > 0)):
                series.append((columns[k] if k < len(columns) else f"c{k}", y))
    if not series:
        dr.text((x0 + 10, (y0 + y1) // 2), "no losses recorded", fill=(0, 0, 0), font=f)
        dr.rectangle((x0, y0, x1, y1), outline=(0, 0, 0))
        return np.asarray(im)
    pos = np.concatenate([y[np.isfinite(y) & (y > 0)] for _, y in series])
    lo, hi = np.floor(np.log10(pos.min())), np.ceil(np.log10(pos.max()))
    if hi <= lo:
        hi = lo + 1
    xa, xb = float(it.min()), float(it.max())
    if xb <= xa:
        xb = xa + 1
    sx = lambda x: x0 + (x - xa) / (xb - xa) * (x1 - x0)  # noqa: E731
    sy = lambda y: y1 - (np.log10(y) - lo) / (hi - lo) * (y1 - y0)  # noqa: E731
    # grid and ticks
    step = max(1, int(np.ceil((hi - lo) / 8)))
    for e in np.arange(lo, hi + 1, step):
        yy = sy(10.0 ** e)
        dr.line((x0, yy, x1, yy), fill=(225, 225, 225))
        dr.line((x0 - 5, yy, x0, yy), fill=(0, 0, 0))
        txt = f"1e{int(e)}"
        tb = dr.textbbox((0, 0), txt, font=f)
        dr.text((x0 - 8 - (tb[2] - tb[0]), yy - (tb[3] - tb[1]) / 2 - tb[1]), txt, fill=(0, 0, 0), font=f)
    for xv in _nice_ticks(xa, xb):
        xx = sx(xv)
        dr.line((xx, y0, xx, y1), fill=(235, 235, 235))
        dr.line((xx, y1, xx, y1 + 5), fill=(0, 0, 0))
        txt = f"{xv:g}"
        tb = dr.textbbox((0, 0), txt, font=f)
        dr.text((xx - (tb[2] - tb[0]) / 2, y1 + 8), txt, fill=(0, 0, 0), font=f)
    dr.rectangle((x0, y0, x1, y1), outline=(0, 0, 0))
    tb = dr.textbbox((0, 0), "iteration", font=f)
    dr.text(((x0 + x1 - (tb[2] - tb[0])) / 2, H - 18), "iteration", fill=(0, 0, 0), font=f)
    palette = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
               (140, 86, 75), (227, 119, 194), (127, 127, 127)]
    for i, (name, y) in enumerate(series):
        c = palette[i % len(palette)]
        ok = np.isfinite(y) & (y > 0)
        pts = [(float(sx(a)), float(sy(b))) for a, b, k in zip(it, y, ok) if k]
        if len(pts) > 1:
            dr.line(pts, fill=c, width=2)
        elif pts:
            dr.ellipse((pts[0][0] - 2, pts[0][1] - 2, pts[0][0] + 2, pts[0][1] + 2), fill=c)
        ly = y0 + 8 + 20 * i
        dr.line((x1 + 12, ly + 7, x1 + 34, ly + 7), fill=c, width=3)
        dr.text((x1 + 40, ly), name, fill=(0, 0, 0), font=f)
    return np.asarray(im)


def _nice_ticks(a, b, n=6):
    span = b - a
    raw = span / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 5, 10) if m * mag >= raw), default=raw)
    start = np.ceil(a / step) * step
    return [float(x) for x in np.arange(start, b + step * 1e-9, step)]


def run_picture(run_dir, size=512, wireframe=False, turntable=0, mode="shaded"):
    """:func:`mesh_picture` of a run folder's final mesh (``mesh.ply``, in the
    run's frame when it records one)."""
    path = os.path.join(run_dir, "mesh.ply")
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir} holds no mesh.ply (not a finished run of mi-flexicubes)")
    v, f = read_mesh(path, "path")
    fr = run_frame(run_dir)
    v = normalize(v, *fr) if fr else normalize(v)
    return mesh_picture(v, f, size, wireframe, turntable, mode)
