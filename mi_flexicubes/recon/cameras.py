r"""Cameras of a reconstruction: pose and intrinsics in Mitsuba's terms.

A :class:`Camera` is what Mitsuba's ``perspective`` sensor takes: a
camera-to-world matrix in Mitsuba's convention (the camera looks along its
local +z, +y is up, local +x points to the image's *left*), the horizontal
field of view in degrees, the film's width and height in pixels, and the
principal point offset ``principal_point_offset_x/y`` as Mitsuba applies it:
a fraction of the film's width / height added to the sample position before
the ray is generated, so the optical axis crosses the image at

.. math::
    c_x = W (\tfrac12 - o_x), \qquad c_y = H (\tfrac12 - o_y)

(pixel coordinates, x right, y down, pixel centres at +0.5: the centre of
the top-left pixel is (0.5, 0.5), COLMAP's convention). Mitsuba's pixels are
square: the focal length in pixels is :math:`f = \frac{W}{2 \tan(fov/2)}` on
both axes, and a world point at camera coordinates :math:`q` lands at

.. math::
    u = c_x - f \frac{q_x}{q_z}, \qquad v = c_y - f \frac{q_y}{q_z}

(:meth:`Camera.project`; verified against Mitsuba's own rays in
tests/test_cameras.py).

Calibrations with :math:`f_x \ne f_y` (non-square pixels) are brought to
square pixels by :meth:`Camera.from_intrinsics`: the image is resampled
vertically by :math:`f_x / f_y` (height :math:`H' = \mathrm{round}(H f_x / f_y)`,
:math:`c_y' = c_y H' / H`), which the views' masks and depth follow
(:func:`area_resample`); this keeps the horizontal resolution.

Axis conventions: an OpenGL / Blender camera (+x right, +y up, looking down
-z; NeRF-synthetic, nerfstudio, instant-ngp) becomes Mitsuba's by
``c2w @ diag(-1, 1, -1, 1)``, an OpenCV camera (+x right, +y down, +z
forward; COLMAP, IDR/NeuS) by ``c2w @ diag(-1, -1, 1, 1)``: both flip two
axes, so rotations stay rotations.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: right-multiplied into a camera-to-world matrix: OpenGL / Blender axes to
#: Mitsuba's (and back: each is its own inverse)
OPENGL_TO_MITSUBA = np.diag([-1.0, 1.0, -1.0, 1.0])
#: the same for OpenCV axes (COLMAP, IDR/NeuS)
OPENCV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])


def from_opengl(c2w) -> np.ndarray:
    """A camera-to-world matrix with OpenGL axes (+x right, +y up, looking
    down -z) in Mitsuba's convention."""
    return np.asarray(c2w, np.float64) @ OPENGL_TO_MITSUBA


def from_opencv(c2w) -> np.ndarray:
    """A camera-to-world matrix with OpenCV axes (+x right, +y down, +z
    forward) in Mitsuba's convention."""
    return np.asarray(c2w, np.float64) @ OPENCV_TO_MITSUBA


@dataclass(frozen=True)
class Camera:
    """One view: ``to_world`` (4, 4) camera to world (Mitsuba's axes),
    ``fov`` horizontal in degrees, ``width`` x ``height`` pixels, and
    Mitsuba's principal point offset (fractions of the film size; see the
    module docstring for the pixel it puts the optical axis at)."""

    to_world: np.ndarray
    fov: float
    width: int
    height: int
    principal_point_offset_x: float = 0.0
    principal_point_offset_y: float = 0.0

    @classmethod
    def from_intrinsics(cls, to_world, fx, fy, cx, cy, width, height) -> "Camera":
        """The camera of a pinhole calibration (focal lengths and principal
        point in pixels, pixel centres at +0.5) of a ``width`` x ``height``
        image; with ``fx != fy`` the camera of the image resampled to square
        pixels (its height scaled by ``fx / fy``, the module docstring)."""
        fx, fy, cx, cy = (float(a) for a in (fx, fy, cx, cy))
        w, h = int(width), int(height)
        hs = h if abs(fx - fy) <= 1e-9 * fx else max(1, int(round(h * fx / fy)))
        fov = float(np.degrees(2.0 * np.arctan(0.5 * w / fx)))
        return cls(np.asarray(to_world, np.float64), fov, w, hs, 0.5 - cx / w, 0.5 - cy / h)

    @property
    def focal(self) -> float:
        """The focal length in pixels (both axes)."""
        return float(0.5 * self.width / np.tan(np.radians(self.fov) / 2))

    @property
    def principal_point(self) -> tuple:
        """``(cx, cy)`` in pixels (pixel centres at +0.5)."""
        return (float(self.width * (0.5 - self.principal_point_offset_x)),
                float(self.height * (0.5 - self.principal_point_offset_y)))

    @property
    def center(self) -> np.ndarray:
        """The camera's position (3,)."""
        return np.asarray(self.to_world, np.float64)[:3, 3].copy()

    def resized(self, longest: int) -> "Camera":
        """The same camera with a film whose longest side is ``longest``
        pixels (aspect ratio kept up to rounding; fov and offsets, which are
        relative to the film, unchanged)."""
        s = int(longest) / max(self.width, self.height)
        return replace(self, width=max(1, int(round(self.width * s))), height=max(1, int(round(self.height * s))))

    def transformed(self, scale: float, center) -> "Camera":
        """The camera in the frame ``x' = (x - center) * scale`` (the grid
        frame of a fit: a uniform scale and a translation; depth along a ray
        scales by ``scale``)."""
        T = np.asarray(self.to_world, np.float64).copy()
        T[:3, 3] = (T[:3, 3] - np.asarray(center, np.float64)) * float(scale)
        return replace(self, to_world=T)

    def project(self, points):
        """Pixel coordinates (N, 2) (x right, y down, pixel centres at +0.5)
        and the depth along the optical axis (N,) of world ``points`` (N, 3);
        points behind the camera get depth <= 0."""
        inv = np.linalg.inv(np.asarray(self.to_world, np.float64))
        q = np.asarray(points, np.float64) @ inv[:3, :3].T + inv[:3, 3]
        z = np.where(np.abs(q[:, 2]) < 1e-12, 1e-12, q[:, 2])
        cx, cy = self.principal_point
        f = self.focal
        return np.stack([cx - f * q[:, 0] / z, cy - f * q[:, 1] / z], 1), q[:, 2]

    def sensor_dict(self) -> dict:
        """Mitsuba's ``perspective`` sensor of this camera (box filter, one
        luminance channel, as :func:`mi_flexicubes.render.sensor_dict`)."""
        import mitsuba as mi

        return {"type": "perspective", "fov": float(self.fov), "fov_axis": "x",
                "principal_point_offset_x": float(self.principal_point_offset_x),
                "principal_point_offset_y": float(self.principal_point_offset_y),
                "to_world": mi.ScalarTransform4f(np.asarray(self.to_world, np.float64).tolist()),
                "film": {"type": "hdrfilm", "width": int(self.width), "height": int(self.height),
                         "pixel_format": "luminance", "rfilter": {"type": "box"}, "sample_border": True}}

    def as_json(self) -> dict:
        """The camera as plain JSON values (views.json)."""
        return {"to_world": np.asarray(self.to_world, float).tolist(), "fov": float(self.fov),
                "width": int(self.width), "height": int(self.height),
                "principal_point_offset_x": float(self.principal_point_offset_x),
                "principal_point_offset_y": float(self.principal_point_offset_y)}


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


def _area_weights(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) weights of area (box) filtering: output pixel ``j``
    covers input interval ``[j n_in / n_out, (j + 1) n_in / n_out]``, weighted
    by the overlap with each input pixel, rows summing to 1."""
    edges_out = np.arange(n_out + 1) * (n_in / n_out)
    lo = np.maximum(edges_out[:-1, None], np.arange(n_in)[None, :])
    hi = np.minimum(edges_out[1:, None], np.arange(n_in)[None, :] + 1.0)
    w = np.clip(hi - lo, 0.0, None)
    return w / w.sum(1, keepdims=True)


def area_resample(image, height: int, width: int) -> np.ndarray:
    """An (H, W) image resampled to (height, width) by area filtering (each
    output pixel the mean of the input over its footprint; separable, two
    matrix products). Unchanged when the size is the same."""
    img = np.asarray(image, np.float64)
    if img.shape == (height, width):
        return img.astype(np.float32)
    return (_area_weights(height, img.shape[0]) @ img @ _area_weights(width, img.shape[1]).T).astype(np.float32)


def resample_depth(depth, height: int, width: int) -> np.ndarray:
    """Depth (0 off the object) resampled by area filtering of the covered
    pixels only: ``A(d) / A([d > 0])`` where at least half of an output
    pixel's footprint is covered, 0 elsewhere (mixing in the zeros would
    pull silhouette depths towards the camera)."""
    d = np.asarray(depth, np.float64)
    cov = area_resample((d > 0).astype(np.float64), height, width)
    num = area_resample(np.where(d > 0, d, 0.0), height, width)
    return np.where(cov >= 0.5, num / np.maximum(cov, 1e-12), 0.0).astype(np.float32)
