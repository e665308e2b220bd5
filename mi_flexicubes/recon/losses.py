"""The losses of a reconstruction beyond the images.

* :func:`sign_regularizer`: the FlexiCubes sign regulariser, the mean binary
  cross-entropy over the edges whose ends differ in sign of each end against
  the other end's sign, over the cells' edges (grid edges; the octree's
  minimal edges once refined: ``cells.edge_ends``);
* :class:`SDFLoss`: the optional SDF loss against a closed reference mesh,
  its pool of points with the reference's signed distance there, and its two
  predictions (``'grid'``: the cells' SDF interpolated; ``'mesh'``: the
  signed distance to the extracted mesh);
* :class:`FreeSpaceLoss`: the optional free-space term, which keeps outside
  the space that the reference views see through;
* :func:`trilinear`: the grid SDF trilinearly interpolated at points.

``cells`` is a shape's :attr:`extractor` (a :class:`~mi_flexicubes.FlexiCubes`
or an :class:`~mi_flexicubes.octree.Octree`): both offer ``edge_ends``,
``trilinear_weights`` and ``interpolate``, so nothing here depends on which.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..closest_point import point_mesh_distance
from ..mesh_sdf import inside_scene, signed_distance

#: points of the pool per grid SDF loss evaluation (``sdf_loss 'grid'``)
GRID_SAMPLES = 20000

#: the free-space term: points of its pool, points per evaluation, and the
#: margin kept in front of the surface a pixel sees (in cells, along the ray)
FREE_POOL = 200000
FREE_SAMPLES = 20000
FREE_MARGIN = 1.0


def sign_regularizer(cells, s):
    """Mean BCE over the edges of ``cells`` whose ends differ in sign (see the
    module docstring), of the SDF ``s`` as the extraction sees it
    (``cells.constrained(sdf)[0]``: the octree's hanging vertices constrained;
    the SDF itself on the grid)."""
    total, count = mi.Float(0), mi.Float(0)
    for a, b, active in cells.edge_ends(s):
        t, c = _sign_change_bce(a, b, active)
        total += t
        count += c
    return total / dr.maximum(count, 1.0)


def _sign_change_bce(a, b, valid=True):
    """``(sum, count)`` over edges ``(a, b)`` whose ends differ in sign of
    each end's BCE against the other end's sign."""
    change = valid & ((a < 0) != (b < 0))
    bce = _bce_logits(a, dr.select(b > 0, 1.0, 0.0)) + _bce_logits(b, dr.select(a > 0, 1.0, 0.0))
    return dr.sum(dr.select(change, bce, 0.0)), dr.sum(dr.select(change, 1.0, 0.0))


def _bce_logits(x, z):
    return dr.maximum(x, 0.0) - x * z + dr.log(1.0 + dr.exp(-dr.abs(x)))


def trilinear(fc, sdf, p):
    """The grid SDF trilinearly interpolated at points ``p`` (inside the box):
    ``fc.interpolate(sdf, p)``."""
    return fc.interpolate(sdf, p)


def _pool_values(cache, cells, points, s, pick):
    """``s`` trilinear in the cell of ``cells`` containing each of
    ``points[pick]``; the weights of all ``points`` are computed once per
    ``cells`` and kept in ``cache`` (a one-element list)."""
    if not cache or cache[0][0] is not cells:
        cache[:] = [(cells, *cells.trilinear_weights(points))]
    _, corners, weights = cache[0]
    idx = mi.UInt32(np.asarray(pick).astype(np.uint32))
    return sum((dr.gather(mi.Float, w, idx) * dr.gather(mi.Float, s, dr.gather(mi.UInt32, c, idx))
                for c, w in zip(corners, weights)), mi.Float(0))


def _box_segments(o, d, lo=-0.999, hi=0.999):
    """``(t0, t1)`` per ray ``o + t d`` ((n, 3) arrays): where it lies in the
    box [lo, hi]^3 (t1 <= t0 where it misses), t0 >= 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        a, b = (lo - o) * inv, (hi - o) * inv
    return np.maximum(np.minimum(a, b).max(1), 0.0), np.maximum(a, b).min(1)


def _neighbourhood(img, op):
    """``op`` (np.maximum or np.minimum) of each pixel of ``img`` (H, W)
    and its 8 neighbours (the border repeated)."""
    p = np.pad(img, 1, mode="edge")
    h, w = img.shape
    out = img.copy()
    for dy in range(3):
        for dx in range(3):
            out = op(out, p[dy:dy + h, dx:dx + w])
    return out


class FreeSpaceLoss:
    """The free-space term: space that a reference view sees through is
    outside the object.

    A pixel-centre ray ``o + t d`` of a training view crosses empty space
    before the surface it sees: for ``t < D - m``, with ``D`` the smallest
    reference depth of the pixel and its 8 neighbours (so a ray that grazes
    a nearer part's silhouette keeps its distance from it) and ``m``
    :data:`FREE_MARGIN` cells; and the whole way through the box where the
    mask of the pixel and of its 8 neighbours is empty (below 0.5). The pool
    (:attr:`points`, :data:`FREE_POOL`) holds points drawn uniformly on
    those segments, the same number from each view. At
    :data:`FREE_SAMPLES` random points ``p`` of it, with ``s`` the SDF
    (negative inside) trilinear in the cell containing ``p``,

        L_free = mean_p max(0, -s(p)),

    zero where the fit agrees and growing with how far inside it has put
    seen-through space. It reaches where the mask loss cannot: the mask
    loss acts on the silhouettes only, so a region that every view sees
    past a nearer part, or through an opening (the inside of an open scan,
    a pocket that depth sees), gets no gradient from it.

    Args:
        scene: the fit's scene (one sensor per view, their pixel rays).
        views: the training views (sensor indices).
        masks: per view the reference mask (H, W, or flat H * W).
        depths: per view the reference depth (distance along the ray; 0
            where nothing is hit), or None (masks only: the empty rays alone).
        cell: the grid's cell size (the margin's unit).
        seed: of the pool.
    """

    def __init__(self, scene, views, masks, depths, cell: float, seed: int = 0):
        from .. import render as R

        rng = np.random.default_rng([seed, 7])
        per_view = max(1, FREE_POOL // max(len(views), 1))
        margin = FREE_MARGIN * float(cell)
        pts = []
        for v in views:
            sensor = scene.sensors()[int(v)]
            w, h = (int(x) for x in sensor.film().crop_size())
            ray = R.pixel_rays(sensor)
            o = np.stack([np.asarray(ray.o[a].numpy()) for a in range(3)], 1).astype(np.float64)
            d = np.stack([np.asarray(ray.d[a].numpy()) for a in range(3)], 1).astype(np.float64)
            t0, t1 = _box_segments(o, d)
            m = np.asarray(masks[int(v)], np.float32).reshape(h, w)
            free = (_neighbourhood(m, np.maximum) < 0.5).ravel()
            if depths is not None:
                dep = np.asarray(depths[int(v)], np.float32).reshape(h, w)
                near = _neighbourhood(np.where(dep > 0, dep, np.inf), np.minimum).ravel()
                seen = ~free & np.isfinite(near)
                t1 = np.where(seen, np.minimum(t1, near - margin), t1)
                free = free | seen
            ok = np.nonzero(free & (t1 > t0))[0]
            if not len(ok):
                continue
            i = ok[rng.integers(0, len(ok), per_view)]
            t = t0[i] + rng.random(per_view) * (t1[i] - t0[i])
            pts.append(o[i] + t[:, None] * d[i])
        self.points = (np.clip(np.concatenate(pts), -0.999, 0.999) if pts else np.zeros((0, 3))).astype(np.float32)
        self._cache = []

    def __call__(self, rng, cells, s) -> mi.Float:
        """The term (a Float of width 1) of ``s`` (per vertex of ``cells``, as
        the extraction sees it) at :data:`FREE_SAMPLES` pool points drawn
        from ``rng``; differentiable in ``s``."""
        n = len(self.points)
        if not n:
            return mi.Float(0.0)
        pick = rng.choice(n, size=min(FREE_SAMPLES, n), replace=False)
        return dr.mean(dr.maximum(-_pool_values(self._cache, cells, self.points, s, pick), 0.0))


class SDFLoss:
    """The SDF loss: the mean squared difference of a predicted SDF and the
    reference's signed distance at random points of a fixed pool.

    Args:
        vertices, faces: the closed reference mesh, in the grid's frame.
        mode: ``'grid'``: the cells' SDF interpolated in the cell containing
            each point, divided by ``scale`` (:data:`GRID_SAMPLES` points per
            evaluation); ``'mesh'`` (as the paper's benchmark code): the
            signed distance to the extracted mesh, at ``samples`` points.
        samples: points per evaluation in ``'mesh'`` mode, half from each
            half of the pool.
        scale: the multiple of the distance the grid SDF is fitted to.
        seed: of the pool.

    The pool (:attr:`points` (N, 3), :attr:`values` (N,), the reference's
    signed distance there): ``'mesh'``: 30k uniform in [-1, 1]^3, then 30k
    surface samples moved by N(0, 0.05^2) per axis; ``'grid'``: 40k surface
    samples moved by N(0, 0.02^2), then 20k uniform; clipped to
    [-0.999, 0.999]^3."""

    def __init__(self, vertices, faces, mode: str = "grid", samples: int = 1000, scale: float = 4.0,
                 seed: int = 0):
        import trimesh

        self.mode, self.samples, self.scale = mode, int(samples), float(scale)
        rng = np.random.default_rng(seed)
        tm = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        mesh_mode = mode == "mesh"
        n_near, sigma, n_box = (30000, 0.05, 30000) if mesh_mode else (40000, 0.02, 20000)
        near, _ = trimesh.sample.sample_surface(tm, n_near, seed=seed)
        near = near + rng.normal(0, sigma, near.shape)
        box = rng.uniform(-1, 1, (n_box, 3))
        pts = [box, near] if mesh_mode else [near, box]
        self.points = np.clip(np.concatenate(pts), -0.999, 0.999)
        self.values = signed_distance(vertices, faces, self.points).astype(np.float32)
        self._weights = []  # [(cells, corners, weights)] of the whole pool

    def pick(self, rng) -> np.ndarray:
        """The indices of the pool points of one evaluation, drawn from ``rng``."""
        n = len(self.points)
        if self.mode == "mesh":
            half, k = n // 2, self.samples // 2
            return np.concatenate([rng.choice(half, size=k, replace=False),
                                   half + rng.choice(n - half, size=self.samples - k, replace=False)])
        return rng.choice(n, size=min(GRID_SAMPLES, n), replace=False)

    def interpolate(self, cells, s, pick) -> mi.Float:
        """``s`` (per vertex of ``cells``, as the extraction sees it:
        ``cells.constrained(sdf)[0]``) at the pool points ``pick``, trilinear in
        the cell containing each; differentiable in ``s``. The weights of the
        whole pool are computed once per ``cells``."""
        return _pool_values(self._weights, cells, self.points, s, pick)

    def __call__(self, rng, shape, scene, s) -> mi.Float:
        """The loss (a Float of width 1) at the points :meth:`pick` draws from
        ``rng``: in ``'grid'`` mode of ``s`` (see :meth:`interpolate`) on the
        ``shape``'s cells (its :attr:`extractor`), in ``'mesh'`` mode of the
        signed distance to the shape's last extraction (differentiable in its
        vertices; inside by ray parity in ``scene``)."""
        pick = self.pick(rng)
        if self.mode == "mesh":
            p = mi.Point3f(*self.points[pick].T.astype(np.float32))
            d = point_mesh_distance(shape.differentiable_vertices(), shape.result.faces, p)
            pred = dr.select(inside_scene(scene, p), -d, d)
        else:
            pred = self.interpolate(shape.extractor, s, pick) * dr.opaque(mi.Float, 1.0 / self.scale)
        return dr.mean(dr.square(pred - mi.Float(self.values[pick])))
