"""FlexiCubes as a differentiable Mitsuba shape: ``<shape type="flexicubes">``.

The shape is a ``mi.Mesh`` whose triangles are re-extracted from its
FlexiCubes parameters whenever they change. Registered (for the active
variant) by :func:`mi_flexicubes.select_variant` or on importing the package
with a variant set.

Properties:

=============  ==========  ===================================================
name           type        meaning
=============  ==========  ===================================================
resolution     integer     cubes per axis (default 32)
bbox_min/max   point       the grid's box (default -1 and 1)
init           string      ``sphere`` (default, radius 0.6 of the box),
                           ``random`` (uniform in +-1 cell), a ``.npy``/``.npz``
                           file with one SDF value per grid vertex (x fastest;
                           key ``sdf`` in an ``.npz``), or a mesh file
                           (``.ply``/``.obj``/``.stl``, converted to its SDF)
training       boolean     4-triangle split (default true); false: 2 triangles
capacity       integer     initial vertex capacity (default 0: automatic)
=============  ==========  ===================================================

Parameters in ``mi.traverse(scene)``: ``<id>.sdf``, ``<id>.alpha``,
``<id>.beta``, ``<id>.gamma``, ``<id>.deform`` (raw values, layout of
:mod:`mi_flexicubes.flexicubes`), all differentiable. ``params.update()``
re-extracts the mesh; gradients of any rendering loss flow back to them.

``shape.refine(mask)`` turns the grid into an adaptive octree
(:mod:`mi_flexicubes.octree`) with the masked cubes (leaves) split, carries
the parameters over and re-extracts; the parameters then hold one value per
octree vertex / leaf, so traverse the scene again and restart the optimiser.

Writing into Mitsuba's mesh happens in one place, :class:`MeshAdapter`: the
vertex buffer is padded to a capacity that only grows (in steps of 1.5x), so
that the kernels of ``prb_projective`` are not recompiled for every new vertex
count; the padding vertices repeat the first vertex and no face uses them.
Change the parameters through the *scene's* ``mi.traverse`` and
``params.update()``: the scene then rebuilds its acceleration structure after
the mesh changed.
"""

from __future__ import annotations

import os

import drjit as dr
import mitsuba as mi
import numpy as np

from .flexicubes import FlexiCubes
from .octree import Octree

PARAMS = ("sdf", "alpha", "beta", "gamma", "deform")


class MeshAdapter:
    """Writes an extracted mesh into a ``mi.Mesh`` with padded capacity."""

    GROWTH = 1.5

    def __init__(self, mesh: mi.Mesh, capacity: int = 0):
        self.mesh = mesh
        self.capacity = int(capacity)
        self.vertex_count = 0
        #: write a detached, grad-enabled copy of the vertices (``leaf``)
        #: instead of the differentiable ones: renderers then accumulate
        #: their gradient there, and the caller carries it through the
        #: extraction itself (see :mod:`mi_flexicubes.fit`)
        self.detach = False
        self.leaf = None

    def write(self, vertices: mi.Point3f, faces: mi.Vector3u) -> None:
        n = dr.width(vertices)
        if n == 0 or dr.width(faces) == 0:
            raise RuntimeError("the FlexiCubes surface is empty: no vertex of the SDF is negative, "
                               "or none is positive (check the initialisation and the learning rate)")
        if n > self.capacity:
            self.capacity = max(int(n * self.GROWTH), 64)
        i = dr.arange(mi.UInt32, self.capacity)
        # Local mode: the default adjoint would make n a kernel literal (see extract._gather_var)
        padded = dr.gather(mi.Point3f, vertices, dr.select(i < dr.opaque(mi.UInt32, n), i, 0),
                           mode=dr.ReduceMode.Local)
        flat = dr.ravel(padded)
        if self.detach:
            flat = dr.detach(flat)
            dr.enable_grad(flat)
        self.leaf = flat if self.detach else None
        params = mi.traverse(self.mesh)
        params["vertex_positions"] = flat
        params["faces"] = dr.ravel(faces)
        params.update()
        self.vertex_count = n

    def commit(self, scene_params, key: str) -> None:
        """Make the scene rebuild its acceleration structure around the mesh
        written last, when that write happened outside a scene-level
        ``params.update()`` (``key``: the mesh's ``vertex_positions`` key in
        ``scene_params``)."""
        # marked dirty explicitly: assigning the buffer the parameters already
        # point to is a no-op in ``SceneParameters``, and the scene would keep
        # an acceleration structure over the previous mesh's buffers
        scene_params.set_dirty(key)
        scene_params.update()


def _point(props, name, default):
    if name in props:
        v = props.get(name)
        return tuple(float(x) for x in (v if not hasattr(v, "x") else (v.x, v.y, v.z)))
    return default


def initial_sdf(fc: FlexiCubes, init: str) -> np.ndarray:
    """The initial SDF (numpy, one value per grid vertex) for an ``init`` string."""
    g = fc.grid
    p = fc.grid_vertices.numpy().T
    center = (g.bbox_min + g.bbox_max) / 2
    if init == "sphere":
        r = 0.6 * float(np.min(g.bbox_max - g.bbox_min)) / 2
        return (np.linalg.norm(p - center, axis=1) - r).astype(np.float32)
    if init == "random":
        rng = np.random.default_rng(0)
        return rng.uniform(-1, 1, g.n_vertices).astype(np.float32) * float(g.cell.max())
    if not os.path.isfile(init):
        raise ValueError(f"init: expected 'sphere', 'random' or an existing file, got {init!r}")
    ext = os.path.splitext(init)[1].lower()
    if ext in (".npy", ".npz"):
        arr = np.load(init)
        if ext == ".npz":
            if "sdf" not in arr:
                raise ValueError(f"init: {init} has no array 'sdf' (keys: {list(arr.keys())})")
            arr = arr["sdf"]
        arr = np.asarray(arr, np.float32)
        if arr.size != g.n_vertices:
            raise ValueError(f"init: {init} holds {arr.size} values, expected {g.n_vertices} "
                             f"(one per vertex of a {g.res} grid)")
        return arr.ravel()
    import trimesh

    from .mesh_sdf import signed_distance

    try:
        tm = trimesh.load(init, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types
        raise ValueError(f"init: cannot read mesh {init}: {e}") from None
    tm.merge_vertices()
    return signed_distance(tm.vertices, tm.faces, p).astype(np.float32)


_CLASSES: dict = {}


def shape_class():
    """The ``FlexiCubesShape`` class for the active variant (a ``mi.Mesh``
    subclass; Mitsuba's classes differ per variant)."""
    v = mi.variant()
    if v not in _CLASSES:
        class FlexiCubesShape(mi.Mesh):
            """A ``mi.Mesh`` driven by FlexiCubes parameters (see the module docstring)."""

            def __init__(self, props: mi.Properties):
                res = props.get("resolution", 32)
                lo = _point(props, "bbox_min", (-1.0, -1.0, -1.0))
                hi = _point(props, "bbox_max", (1.0, 1.0, 1.0))
                self.fc = FlexiCubes(int(res), bbox=(lo, hi))
                self.training = bool(props.get("training", True))
                init = str(props.get("init", "sphere"))
                super().__init__(props.id() or "flexicubes", 3, 1, props, False, False)
                nc = self.fc.n_cubes
                self.sdf = mi.Float(initial_sdf(self.fc, init))
                self.alpha = dr.zeros(mi.Float, 8 * nc)
                self.beta = dr.zeros(mi.Float, 12 * nc)
                self.gamma = dr.zeros(mi.Float, nc)
                self.deform = dr.zeros(mi.Float, 3 * self.fc.n_vertices)
                self.adapter = MeshAdapter(self, int(props.get("capacity", 0)))
                self.result = None
                #: the adaptive octree once refined (None: the uniform grid)
                self.octree = None
                self._uniform_tree = None  # cells() of the grid, built when asked
                self.extract()

            def extract(self, training: bool | None = None, sdf=None):
                """Re-extract the surface from the current parameters and write
                it (from ``sdf`` instead of the shape's own SDF where given;
                the shape's parameters stay as they are)."""
                training = self.training if training is None else training
                cells = self.fc if self.octree is None else self.octree
                self.result = cells.extract(self.sdf if sdf is None else sdf, alpha=self.alpha, beta=self.beta,
                                            gamma=self.gamma, deform=self.deform, training=training)
                self.adapter.write(self.result.vertices, self.result.faces)
                return self.result

            def cells(self):
                """The shape's cells as an :class:`~mi_flexicubes.octree.Octree`
                (for the uniform grid, the unrefined octree with the same numbering)."""
                if self.octree is not None:
                    return self.octree
                if self._uniform_tree is None:
                    g = self.fc.grid
                    self._uniform_tree = Octree.uniform(g.res, (tuple(g.bbox_min), tuple(g.bbox_max)))
                return self._uniform_tree

            def refine(self, mask):
                """Split the leaves (cubes) where ``mask`` holds, carry the
                parameters over (:meth:`Octree.transfer`) and re-extract. The
                parameters change size: traverse the scene again afterwards."""
                old = self.cells()
                new, parent = old.refine(np.asarray(mask, bool))
                out = new.transfer(old, parent, self.sdf, alpha=self.alpha, beta=self.beta,
                                   gamma=self.gamma, deform=self.deform)
                self.set_octree(new, **out)
                return new

            def set_octree(self, tree, sdf, alpha=None, beta=None, gamma=None, deform=None):
                """Use octree ``tree`` with the given parameters (zeros where None)."""
                self.octree = tree
                self.sdf = mi.Float(sdf)
                self.alpha = dr.zeros(mi.Float, 8 * tree.n_leaves) if alpha is None else mi.Float(alpha)
                self.beta = dr.zeros(mi.Float, 12 * tree.n_leaves) if beta is None else mi.Float(beta)
                self.gamma = dr.zeros(mi.Float, tree.n_leaves) if gamma is None else mi.Float(gamma)
                self.deform = dr.zeros(mi.Float, 3 * tree.n_vertices) if deform is None else mi.Float(deform)
                self.extract()

            def traverse(self, cb):
                super().traverse(cb)
                for name in PARAMS:
                    cb.put(name, getattr(self, name), mi.ParamFlags.Differentiable)

            def parameters_changed(self, keys):
                if not keys or any(k in PARAMS for k in keys):
                    self.extract()
                else:
                    super().parameters_changed(keys)

            def to_string(self):
                leaves = "" if self.octree is None else f", octree leaves={self.octree.n_leaves}"
                return (f"FlexiCubesShape[resolution={self.fc.resolution}{leaves}, "
                        f"vertices={self.adapter.vertex_count}]")

        _CLASSES[v] = FlexiCubesShape
    return _CLASSES[v]


_REGISTERED: set = set()


def register() -> None:
    """Register ``flexicubes`` as a shape plugin for the active variant."""
    v = mi.variant()
    if v is None or v in _REGISTERED:
        return
    cls = shape_class()
    mi.register_shape("flexicubes", lambda props: cls(props))
    _REGISTERED.add(v)
