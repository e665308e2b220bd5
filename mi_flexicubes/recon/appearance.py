r"""The appearance optimised with the shape: a diffuse colour per point of
space, read at the surface.

A colour field :math:`c` lives on the grid's vertices (3 values each),
stored unconstrained (:math:`\rho`) and mapped into [0, 1] by the logistic
function, then read at each vertex :math:`x` of the extracted mesh by
trilinear interpolation in the grid cell containing it:

.. math::
    c(x) = \sum_{k=1}^{8} w_k(x)\, \sigma(\rho_k), \qquad \sigma(t) = \frac{1}{1 + e^{-t}},

(:math:`w_k` the trilinear weights of the cell's corners) and written as
the mesh's ``vertex_color`` attribute, the reflectance of a diffuse BSDF
(:func:`~mi_flexicubes.render.color_bsdf`). The mesh is lit by the
constant environment of radiance 1 the masks use (known lighting; a
photo's brightness is the colour's to match); an image is
:func:`~mi_flexicubes.render.render_color`'s one bounce, so the object's
own occlusion darkens its concavities as in a photo under diffuse light.
The colour's gradient comes from the RGB loss only; the positions enter
the interpolation detached (the shape is moved by the images'
silhouettes and shading through the renderer).

Photos are compared in linear RGB: :func:`srgb_to_linear` decodes 8- and
16-bit files, :func:`linear_to_srgb` encodes the outputs (vertex colours,
pictures). :func:`psnr` is measured on the encoded values in [0, 1], the
way image metrics of photos are reported, over the whole image (the
object composited on the white background; :func:`composite`).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import render as R


def srgb_to_linear(x):
    """The sRGB transfer function's inverse (IEC 61966-2-1), elementwise on
    values in [0, 1] (numpy)."""
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x):
    """The sRGB transfer function, elementwise (numpy; clamped to [0, 1])."""
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


def composite(rgb, mask, background: float = 1.0):
    """(H, W, 3) ``rgb`` (linear) over a constant ``background`` by ``mask``
    ((H, W) coverage in [0, 1]): ``mask * rgb + (1 - mask) * background``."""
    m = np.asarray(mask, np.float32)[..., None]
    return (m * np.asarray(rgb, np.float32) + (1.0 - m) * background).astype(np.float32)


def psnr(image, reference) -> float:
    r"""Peak signal-to-noise ratio (dB) of two linear RGB images ((H, W, 3)),
    both sRGB-encoded first: :math:`10 \log_{10}(1 / \mathrm{MSE})`."""
    a, b = linear_to_srgb(image), linear_to_srgb(reference)
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))


class ColorField:
    """The colour field of ``grid`` (a :class:`~mi_flexicubes.grid.Grid`):
    :attr:`raw`, 3 unconstrained values per grid vertex (x-fastest as the
    grid's vertices, channels interleaved), 0 (grey 0.5) at the start."""

    def __init__(self, grid, raw=None):
        self.grid = grid
        n = 3 * grid.n_vertices
        #: the optimised values, (3 N_v,) Float
        self.raw = dr.zeros(mi.Float, n) if raw is None else mi.Float(raw)
        if dr.width(self.raw) != n:
            raise ValueError(f"color: expected {n} values (3 per vertex of the {grid.res} grid), "
                             f"got {dr.width(self.raw)}")

    def colors(self, points: mi.Point3f, raw=None) -> mi.Point3f:
        """The colour at ``points`` (linear RGB in [0, 1]): trilinear in the
        cell containing each point (clamped to the grid's box) of the
        logistic of ``raw`` (default :attr:`raw`); differentiable in it."""
        raw = self.raw if raw is None else raw
        g = self.grid
        lo, cell = g.bbox_min, g.cell
        res = [int(r) for r in g.res]
        strides = [int(s) for s in g.vertex_strides]
        index, frac = mi.UInt32(0), []
        for a in range(3):
            u = (points[a] - float(lo[a])) / float(cell[a])
            i = dr.clip(mi.Int32(dr.floor(u)), 0, res[a] - 1)
            frac.append(dr.clip(u - mi.Float(i), 0.0, 1.0))
            index += mi.UInt32(i) * strides[a]
        out = [mi.Float(0.0), mi.Float(0.0), mi.Float(0.0)]
        for corner in range(8):
            bits = [(corner >> a) & 1 for a in range(3)]
            w = mi.Float(1.0)
            for a in range(3):
                w *= frac[a] if bits[a] else 1.0 - frac[a]
            v = index + sum(b * s for b, s in zip(bits, strides))
            for ch in range(3):
                value = dr.gather(mi.Float, raw, v * 3 + ch)
                out[ch] += w * (1.0 / (1.0 + dr.exp(-value)))
        return mi.Point3f(*out)

    def write(self, shape, raw=None) -> None:
        """Colour ``shape``'s mesh (the ``flexicubes`` shape, as last
        extracted): :data:`~mi_flexicubes.render.COLOR_ATTRIBUTE` at its
        vertices, differentiable in ``raw`` (default :attr:`raw`)."""
        points = dr.detach(shape.result.vertices)
        shape.adapter.write_attribute(R.COLOR_ATTRIBUTE, self.colors(points, raw))

    def vertex_colors(self, vertices) -> np.ndarray:
        """(V, 3) linear RGB at ``vertices`` ((V, 3), grid frame), numpy."""
        v = np.asarray(vertices, np.float32)
        if not len(v):
            return np.zeros((0, 3), np.float32)
        with dr.suspend_grad():
            c = self.colors(mi.Point3f(*[mi.Float(v[:, a]) for a in range(3)]), dr.detach(self.raw))
        return np.stack([np.asarray(c[a].numpy()) for a in range(3)], 1)
