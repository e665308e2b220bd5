"""The losses of a reconstruction beyond the images.

* :func:`sign_regularizer`: the FlexiCubes sign regulariser, the mean binary
  cross-entropy over the edges whose ends differ in sign of each end against
  the other end's sign, over the cells' edges (grid edges; the octree's
  minimal edges once refined: ``cells.edge_ends``);
* :class:`SDFLoss`: the optional SDF loss against a closed reference mesh,
  its pool of points with the reference's signed distance there, and its two
  predictions (``'grid'``: the cells' SDF interpolated; ``'mesh'``: the
  signed distance to the extracted mesh);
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
from ..mesh_sdf import inside_scene, signed_distance, unsigned_distance

#: points of the pool per grid SDF loss evaluation (``sdf_loss 'grid'``)
GRID_SAMPLES = 20000

#: the half-thickness of the shell the SDF loss fits around an open
#: reference, in cells (:class:`SDFLoss` ``shell``)
SHELL_CELLS = 0.75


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


class SDFLoss:
    r"""The SDF loss: the mean squared difference of a predicted SDF and the
    reference's signed distance at random points of a fixed pool.

    Args:
        vertices, faces: the reference mesh, in the grid's frame: closed,
            or open with ``shell``.
        mode: ``'grid'``: the cells' SDF interpolated in the cell containing
            each point, divided by ``scale`` (:data:`GRID_SAMPLES` points per
            evaluation); ``'mesh'`` (as the paper's benchmark code): the
            signed distance to the extracted mesh, at ``samples`` points.
        samples: points per evaluation in ``'mesh'`` mode, half from each
            half of the pool.
        scale: the multiple of the distance the grid SDF is fitted to.
        seed: of the pool.
        shell: None (a closed reference: its signed distance), or a
            half-thickness :math:`t` (grid units): an open reference (a scan
            with holes, a single sheet) has no inside, and the target is the
            shell of that half-thickness around its surface,
            :math:`\lvert d \rvert - t`, which a closed fit can hold: the
            inside its openings show is empty, and the fit's surface lies
            within :math:`t` of the reference on both sides.

    The pool (:attr:`points` (N, 3), :attr:`values` (N,), the reference's
    signed distance there): ``'mesh'``: 30k uniform in [-1, 1]^3, then 30k
    surface samples moved by N(0, 0.05^2) per axis; ``'grid'``: 40k surface
    samples moved by N(0, 0.02^2), then 20k uniform; clipped to
    [-0.999, 0.999]^3."""

    def __init__(self, vertices, faces, mode: str = "grid", samples: int = 1000, scale: float = 4.0,
                 seed: int = 0, shell: float | None = None):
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
        if shell is None:
            self.values = signed_distance(vertices, faces, self.points).astype(np.float32)
        else:
            self.values = (unsigned_distance(vertices, faces, self.points) - float(shell)).astype(np.float32)
        self.shell = shell
        self._weights = None  # (cells, corners, weights) of the whole pool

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
        if self._weights is None or self._weights[0] is not cells:
            self._weights = (cells, *cells.trilinear_weights(self.points))
        _, corners, weights = self._weights
        idx = mi.UInt32(np.asarray(pick).astype(np.uint32))
        return sum((dr.gather(mi.Float, w, idx) * dr.gather(mi.Float, s, dr.gather(mi.UInt32, c, idx))
                    for c, w in zip(corners, weights)), mi.Float(0))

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
