"""The user-facing extractor: :class:`FlexiCubes`.

Memory layout of the inputs (see :mod:`mi_flexicubes.grid` for the numbering;
all arrays are float32, x fastest):

=========  ===============  ==============================================
argument   items x channels  accepted shapes (besides a flat mi.Float)
=========  ===============  ==============================================
sdf        vertices x 1      ``(Nv,)``, ``(nx, ny, nz)``
deform     vertices x 3      ``(Nv, 3)``, ``(nx, ny, nz, 3)``, mi.Vector3f
features   vertices x C      ``(Nv, C)``, ``(nx, ny, nz, C)``, mi.Vector3f
alpha      cubes x 8         ``(Nc, 8)``, ``(rx, ry, rz, 8)``; corner order of
                             :data:`mi_flexicubes.tables.CORNER_OFFSETS`
beta       cubes x 12        ``(Nc, 12)``, ``(rx, ry, rz, 12)``; edge order of
                             :data:`mi_flexicubes.tables.EDGE_CORNERS`
gamma      cubes x 1         ``(Nc,)``, ``(rx, ry, rz)``
=========  ===============  ==============================================

``Nv = nx ny nz`` with ``n = r + 1`` per axis, ``Nc = rx ry rz``. The flat
forms (a flat ``mi.Float`` of width ``N C``, ``(N C,)``, ``(N, C)``) hold
items in grid order, x fastest (``index = item * C + channel``). The
grid-shaped forms, numpy arrays or ``mi.TensorXf``, are indexed
``[x, y, z]`` (``[x, y, z, c]``), numpy's ``indexing="ij"`` convention (that
of ``np.meshgrid(xs, ys, zs, indexing="ij")`` and of scikit-image), and are
re-ordered into grid order (a transpose for numpy, a differentiable gather
for a ``TensorXf``; :mod:`mi_flexicubes.inputs`). Weights are raw
(pre-activation) values: alpha and beta pass through ``tanh(x) * weight_scale
+ 1``, gamma through ``sigmoid(x) * weight_scale + (1 - weight_scale) / 2``;
an absent weight is 1. ``deform`` moves vertex ``i`` by ``tanh(deform_i) *
cell / 2``. Gradients flow to every Dr.Jit input that has them enabled.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import tables
from .extract import SPLITS, extract_surface, grid_position, vertex_coords
from .grid import Grid
from .inputs import as_flat, extraction_inputs
from .mesh import FlexiCubesMesh

_VARIANT_HINT = ("call mi_flexicubes.select_variant('llvm_ad_rgb') (or mi.set_variant with a *_ad_* variant) "
                 "first")


def require_ad_variant(owner: str) -> None:
    """RuntimeError (one line, naming ``owner``) unless a JIT AD Mitsuba
    variant (``llvm_ad_*``, ``cuda_ad_*``) is set; nothing is selected here,
    so the process-wide variant stays the caller's choice."""
    v = mi.variant()
    if v is None:
        raise RuntimeError(f"{owner}: no Mitsuba variant is set; {_VARIANT_HINT}")
    if not (dr.is_jit_v(mi.Float) and dr.is_diff_v(mi.Float)):
        raise RuntimeError(f"{owner}: the Mitsuba variant {v!r} is not a JIT AD variant; {_VARIANT_HINT}")


class FlexiCubes:
    """FlexiCubes isosurface extraction on a regular grid.

    Args:
        resolution: cubes per axis, an int or ``(rx, ry, rz)``.
        bbox: ``((xmin, ymin, zmin), (xmax, ymax, zmax))``, the box the grid spans.

    Needs a JIT AD Mitsuba variant (``llvm_ad_rgb``, ``cuda_ad_rgb``, ...),
    selected beforehand with :func:`mi_flexicubes.select_variant` or
    ``mi.set_variant``; raises :class:`RuntimeError` otherwise (it never sets
    one itself). Raises :class:`ValueError` naming ``resolution`` for a grid
    beyond Dr.Jit's array size (:mod:`mi_flexicubes.grid`).
    """

    def __init__(self, resolution, bbox=((-1, -1, -1), (1, 1, 1))):
        self.grid = Grid.create(resolution, bbox)
        require_ad_variant("FlexiCubes")
        self._grid_vertices = None

    @property
    def resolution(self) -> tuple[int, int, int]:
        return self.grid.res

    @property
    def n_vertices(self) -> int:
        """Number of grid vertices, ``(rx+1)(ry+1)(rz+1)``."""
        return self.grid.n_vertices

    @property
    def n_cubes(self) -> int:
        """Number of cubes, ``rx ry rz``."""
        return self.grid.n_cubes

    @property
    def grid_vertices(self) -> mi.Point3f:
        """(Nv,) ``mi.Point3f``: undeformed grid vertex positions, x fastest."""
        # built once per variant: another variant's arrays cannot be mixed in
        if self._grid_vertices is None or self._grid_vertices[0] != mi.variant():
            idx = dr.arange(mi.UInt32, self.grid.n_vertices)
            p = grid_position(self.grid, None, *vertex_coords(self.grid, idx), idx)
            dr.eval(p)
            self._grid_vertices = (mi.variant(), p)
        return self._grid_vertices[1]

    def deformed_vertices(self, deform) -> mi.Point3f:
        """Grid vertex positions moved by ``deform`` (raw, any accepted layout)."""
        g = self.grid
        d = as_flat("deform", deform, g.n_vertices, 3, g.vertex_shape)
        idx = dr.arange(mi.UInt32, g.n_vertices)
        return grid_position(g, d, *vertex_coords(g, idx), idx)

    # ---- fields on the cells (the interface :class:`~mi_flexicubes.octree.Octree` shares)
    def constrained(self, sdf, deform=None):
        """``(sdf, positions)`` of all vertices as the extraction sees them:
        on the uniform grid no vertex is constrained, so ``sdf`` as given and
        the (deformed) grid positions (lazy Dr.Jit arrays; as
        :meth:`Octree.constrained <mi_flexicubes.octree.Octree.constrained>`)."""
        g = self.grid
        if deform is not None:
            return sdf, self.deformed_vertices(deform)
        idx = dr.arange(mi.UInt32, g.n_vertices)
        return sdf, grid_position(g, None, *vertex_coords(g, idx), idx)

    def edge_ends(self, values):
        """Per-vertex ``values`` (a flat Float, one per vertex) at the two
        ends of every grid edge: a list of ``(a, b, active)`` groups, one per
        axis, ``a`` the values themselves and ``b`` those of each vertex's
        neighbour along the axis (``active`` false where there is none). The
        sign regulariser's edges (:func:`mi_flexicubes.recon.losses.sign_regularizer`)."""
        g = self.grid
        idx = dr.arange(mi.UInt32, g.n_vertices)
        out = []
        for axis, (coord, stride) in enumerate(zip(vertex_coords(g, idx), g.vertex_strides)):
            valid = coord < g.res[axis]
            out.append((values, dr.gather(mi.Float, values, idx + stride, valid), valid))
        return out

    def trilinear_weights(self, points):
        """``(corners, weights)``: per point of ``points`` ((n, 3) array or a
        ``mi.Point3f``, inside the box; clamped to it) the 8 vertex ids
        (UInt32) of the cube that contains it and their trilinear weights
        (Float), for ``sum_c weights[c] * sdf[corners[c]]``."""
        g = self.grid
        x = _points_numpy(points)
        res = np.asarray(g.res, np.int64)
        u = (x - g.bbox_min[None]) / g.cell[None]
        i = np.clip(np.floor(u).astype(np.int64), 0, res[None] - 1)
        t = np.clip(u - i, 0.0, 1.0)
        strides = np.asarray(g.vertex_strides, np.int64)
        o = tables.CORNER_OFFSETS  # (8, 3)
        base = i @ strides
        w = np.prod(np.where(o[None] == 1, t[:, None, :], 1.0 - t[:, None, :]), axis=2)
        return ([mi.UInt32((base + o[c] @ strides).astype(np.uint32)) for c in range(8)],
                [mi.Float(w[:, c].astype(np.float32)) for c in range(8)])

    def interpolate(self, sdf, points) -> mi.Float:
        """``sdf`` (one value per vertex) trilinearly interpolated at
        ``points`` in the cube containing each (see :meth:`trilinear_weights`);
        differentiable in ``sdf``."""
        corners, weights = self.trilinear_weights(points)
        return sum((w * dr.gather(mi.Float, sdf, c) for c, w in zip(corners, weights)), mi.Float(0))

    def state(self) -> dict:
        """What a checkpoint stores of the cells beyond the parameters: nothing
        for the uniform grid (its resolution is the run's), as numpy arrays
        (:meth:`Octree.state <mi_flexicubes.octree.Octree.state>` for the octree)."""
        return {}

    def extract(self, sdf, *, alpha=None, beta=None, gamma=None, deform=None, features=None,
                training: bool = False, grad_func=None, weight_scale: float = 0.99,
                qef_reg_scale: float = 1e-3, tetmesh: bool = False, untangle: bool = True,
                split: str = "gamma"):
        """Extract the surface ``sdf = 0`` (inside where ``sdf < 0``).

        Args:
            sdf: one value per grid vertex.
            alpha: 8 raw weights per cube (corners), or None.
            beta: 12 raw weights per cube (edges), or None.
            gamma: 1 raw weight per cube (quad split), or None.
            deform: 3 raw offsets per grid vertex, or None.
            features: C values per grid vertex to interpolate, or None.
            training: split each quad into 4 triangles around its
                gamma-weighted midpoint (differentiable in gamma); otherwise 2
                triangles along the diagonal with the larger gamma product.
            grad_func: optional callable ``f(mi.Point3f) -> mi.Vector3f`` giving
                the SDF gradient; vertices then come from a regularised QEF
                and quads split where the gradients agree best (sharp features
                of a fixed SDF; not differentiable, inference only).
            weight_scale: in (0, 1), the range of the weight activations.
            qef_reg_scale: > 0, pull of the QEF towards the centroid.
            tetmesh: return :meth:`extract_tets`'s tetrahedral mesh instead
                (the flag of kaolin's API; prefer :meth:`extract_tets`).
            untangle: with ``tetmesh``, repair the tets that deformation
                inverted (:meth:`~mi_flexicubes.tetmesh.FlexiCubesTetMesh.untangle`,
                :mod:`mi_flexicubes.untangle`; nothing to do, and no cost beyond a
                check, where none is); ``False`` gives the construction as the
                paper defines it.
            split: how inference splits each quad into 2 triangles:
                ``"gamma"`` (the paper's rule: the diagonal with the larger
                gamma product, or the QEF scores with ``grad_func``) or
                ``"angle"`` (the diagonal whose two triangles have the larger
                smallest angle: fewer thin triangles, the same vertices and
                quads). Training (4 triangles per quad) and ``tetmesh`` (whose
                split keeps its tets positive) ignore it.

        Returns:
            :class:`FlexiCubesMesh` (or :class:`~mi_flexicubes.tetmesh.FlexiCubesTetMesh`
            with ``tetmesh``); empty arrays when the field has no surface.

        Raises:
            ValueError: naming the argument, for wrong shapes or widths, NaN or
                Inf in ``sdf``, ``weight_scale`` outside (0, 1), a non-positive
                ``qef_reg_scale``, ``training`` with ``grad_func``, or a
                ``grad_func`` returning the wrong shape.
        """
        g = self.grid
        nv, nc = g.n_vertices, g.n_cubes
        vs, cs = g.vertex_shape, g.cube_shape
        check_options(weight_scale, qef_reg_scale, grad_func, training, split)
        if tetmesh and (grad_func is not None or features is not None):
            raise ValueError("tetmesh: tetrahedral output takes neither grad_func nor features")
        inp = extraction_inputs(nv, nc, vs, cs, sdf=sdf, alpha=alpha, beta=beta, gamma=gamma, deform=deform,
                                features=features, weight_scale=weight_scale)
        if tetmesh:
            return self._tets(inp, training, untangle)
        out = extract_surface(g, inp, training=training, grad_func=grad_func,
                              qef_reg_scale=float(qef_reg_scale), split=split)
        return result_mesh(out, features is not None)

    def extract_tets(self, sdf, *, alpha=None, beta=None, gamma=None, deform=None, training: bool = False,
                     weight_scale: float = 0.99, untangle: bool = True):
        """A tetrahedral mesh of the inside ``sdf < 0`` (:mod:`mi_flexicubes.tetmesh`).

        Returns a :class:`~mi_flexicubes.tetmesh.FlexiCubesTetMesh` whose
        boundary is exactly the triangle set of its ``surface``: render that
        surface with the tets (a simulation and a render then share one
        boundary). It is the FlexiCubes surface of the same inputs with, in
        the few quads where the tets need it, the other diagonal (see
        :mod:`mi_flexicubes.tetmesh`, "apex split"); the dual vertices and
        quads are :meth:`extract`'s (in training mode the midpoints of those
        quads lie on that diagonal). Arguments as :meth:`extract`; ``untangle``
        repairs the tets that deformation inverted, leaving the surface as it is.
        """
        g = self.grid
        check_options(weight_scale, 1e-3, None, training)
        inp = extraction_inputs(g.n_vertices, g.n_cubes, g.vertex_shape, g.cube_shape, sdf=sdf, alpha=alpha,
                                beta=beta, gamma=gamma, deform=deform, weight_scale=weight_scale)
        return self._tets(inp, training, untangle)

    def _tets(self, inp, training, untangle):
        from .tetmesh import FlexiCubesTetMesh, extract_tets

        tet, out = extract_tets(self.grid, inp, training=training)
        surface = result_mesh(out, False)
        if tet is None:
            return FlexiCubesTetMesh(vertices=mi.Point3f(), tets=mi.Vector4u(), num_surface_vertices=0,
                                     surface=surface)
        tm = FlexiCubesTetMesh(surface=surface, **tet)
        if untangle and tm.num_inverted:
            tm = tm.untangle()
        return tm


def _points_numpy(points) -> np.ndarray:
    """(n, 3) float64 of an (n, 3) array or a ``mi.Point3f``."""
    if dr.is_array_v(points) and dr.size_v(points) == 3:
        return np.stack([np.asarray(points[a].numpy(), np.float64) for a in range(3)], 1)
    return np.asarray(points, np.float64).reshape(-1, 3)


def result_mesh(out: dict, with_features: bool) -> FlexiCubesMesh:
    """The :class:`FlexiCubesMesh` of an extraction's output dict (features
    interleaved into a (V, C) tensor when they were given)."""
    feats = _interleave(out["features"], dr.width(out["vertices"])) if with_features else None
    return FlexiCubesMesh(vertices=out["vertices"], faces=out["faces"], l_dev=out["l_dev"],
                          features=feats, num_dual_vertices=out["n_dual"])


def check_options(weight_scale, qef_reg_scale, grad_func, training, split="gamma") -> None:
    """ValueError naming the argument for invalid extraction options."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {', '.join(map(repr, SPLITS))}, got {split!r}")
    if not isinstance(weight_scale, (int, float)) or not 0.0 < float(weight_scale) < 1.0:
        raise ValueError(f"weight_scale: expected a number in (0, 1), got {weight_scale!r}")
    if not isinstance(qef_reg_scale, (int, float)) or not float(qef_reg_scale) > 0.0:
        raise ValueError(f"qef_reg_scale: expected a number > 0, got {qef_reg_scale!r}")
    if grad_func is not None and not callable(grad_func):
        raise ValueError(f"grad_func: expected a callable or None, got {type(grad_func).__name__}")
    if grad_func is not None and training:
        raise ValueError("training: QEF placement (grad_func) is inference-only; pass training=False")


def _interleave(channels, n) -> mi.TensorXf:
    """Per-channel arrays of width n -> TensorXf of shape (n, C), differentiably."""
    nf = len(channels)
    if n == 0:
        return mi.TensorXf(mi.Float(), shape=(0, nf))
    idx = dr.arange(mi.UInt32, n * nf)
    v = idx // nf
    ch = idx - v * nf
    flat = mi.Float(0)
    for c, arr in enumerate(channels):
        flat += dr.gather(mi.Float, arr, v, ch == c, mode=dr.ReduceMode.Local)
    return mi.TensorXf(flat, shape=(n, nf))
