r"""FlexiCubes as a differentiable Mitsuba shape: ``<shape type="flexicubes">``.

The shape is a ``mi.Mesh`` whose triangles are re-extracted from its
FlexiCubes parameters whenever they change. The plugin is registered for
every JIT AD variant (``llvm_ad_*``, ``cuda_ad_*``) that is set, before or
after ``import mi_flexicubes``.

.. list-table::
   :header-rows: 1

   * - property
     - type
     - default
     - meaning
   * - ``resolution``
     - integer >= 1
     - 32
     - cubes per axis
   * - ``bbox_min``, ``bbox_max``
     - point
     - (-1, -1, -1), (1, 1, 1)
     - the grid's box
   * - ``init``
     - string
     - ``sphere``
     - ``sphere`` (radius 0.6 of the half-box), ``random`` (uniform in
       +-1 cell), a ``.npy``/``.npz`` file with one SDF value per grid
       vertex (flat, x fastest, or an ``(nx, ny, nz)`` array indexed
       ``[x, y, z]``; key ``sdf`` in an ``.npz``), or a mesh file
       (``.ply``/``.obj``/``.stl``, converted to its signed distance)
   * - ``training``
     - boolean
     - true
     - 4 triangles per quad around a gamma-weighted midpoint
       (differentiable in gamma); false: 2 triangles along the better
       diagonal
   * - ``capacity``
     - integer >= 0
     - 0 (automatic)
     - initial vertex capacity of the padded vertex buffer

Parameters in ``mi.traverse(scene)``: ``<id>.sdf``, ``<id>.alpha``,
``<id>.beta``, ``<id>.gamma``, ``<id>.deform`` (raw values, layout of
:mod:`mi_flexicubes.flexicubes`), all differentiable. ``params.update()``
re-extracts the mesh when one of them changed; gradients of any rendering
loss flow back to them.

**Gradients.** The mesh's vertex buffer is the output of a custom operation
(:class:`_ExtractOp`) of the five parameters; its adjoint carries a vertex
gradient through a private copy of the extraction's graph,

.. math::
    \frac{\partial L}{\partial \theta} =
    \Big(\frac{\partial v}{\partial \theta}\Big)^{\!\top} \frac{\partial L}{\partial v},

and then *re-arms* the buffer (a new output of the operation, the same
values and memory). Dr.Jit's ``dr.backward`` deletes the edges it traverses,
so a graph from the parameters to the vertices could be differentiated only
once; re-arming makes every backward pass reach the parameters (forward
mode, ``dr.forward_to``, pushes tangents through the same graph). All the
usual loops are therefore correct: one ``dr.backward`` per view after
``mi.render(scene, params, sensor=i)``, one backward of a summed loss, or
several renders per step. ``shape.l_dev`` (the L_dev regulariser of each
dual vertex) is a second output of the same operation; read it (and
:meth:`differentiable_vertices`) after the backward passes that precede its
use, since each pass re-arms them.

``shape.refine(mask)`` turns the grid into an adaptive octree
(:mod:`mi_flexicubes.octree`) with the masked cubes (leaves) split, carries
the parameters over and re-extracts; the parameters then hold one value per
octree vertex / leaf, so traverse the scene again and restart the optimiser.
``shape.extractor`` is what the surface is extracted on (the grid's
:class:`~mi_flexicubes.FlexiCubes`, then the octree); both offer the methods a
fit needs (``constrained``, ``edge_ends``, ``interpolate``, ``state``), so
code over them has no case for each. ``state()`` / ``load_state()`` carry the
cells through a checkpoint; ``surface_mesh()`` and ``tet_mesh()`` extract
without touching the Mitsuba mesh.

Writing into Mitsuba's mesh happens in one place, :class:`MeshAdapter`: the
vertex buffer is padded to a capacity that only grows (in steps of 1.5x), so
that the kernels of ``prb_projective`` are not recompiled for every new vertex
count; the padding vertices repeat the first vertex and no face uses them.
Change the parameters through the *scene's* ``mi.traverse`` and
``params.update()``: the scene then rebuilds its acceleration structure after
the mesh changed. docs/mitsuba.md shows the patterns.
"""

from __future__ import annotations

import os
import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from .flexicubes import FlexiCubes
from .grid import check_memory
from .kernels import per_variant
from .mesh import FlexiCubesMesh
from .octree import Octree

PARAMS = ("sdf", "alpha", "beta", "gamma", "deform")

#: the shape's properties and their defaults (see the module docstring)
PROPERTIES = ("resolution", "bbox_min", "bbox_max", "init", "training", "capacity")

#: the least SDF that :meth:`closed_sdf` leaves on the box's faces: outside,
#: by less than any step moves a vertex
BOX_FACE_SDF = 1e-4


class EmptySurfaceError(RuntimeError):
    """The FlexiCubes SDF has no sign change: there is no surface to write."""


class MeshAdapter:
    """Writes an extracted mesh into a ``mi.Mesh`` with padded capacity."""

    GROWTH = 1.5

    def __init__(self, mesh: mi.Mesh, capacity: int = 0):
        self.mesh = mesh
        self.capacity = int(capacity)
        self.vertex_count = 0
        #: the names of the attributes written (:meth:`write_attribute`)
        self.attributes = set()

    def padded(self, vertices: mi.Point3f) -> mi.Float:
        """The flat padded buffer of ``vertices`` (differentiable), growing
        the capacity when needed."""
        n = dr.width(vertices)
        if n == 0:
            raise EmptySurfaceError("the FlexiCubes surface is empty: no vertex of the SDF is negative, "
                                    "or none is positive")
        if n > self.capacity:
            self.capacity = max(int(n * self.GROWTH), 64)
        i = dr.arange(mi.UInt32, self.capacity)
        # Local mode: the default adjoint would make n a kernel literal (see kernels.gather_var)
        padded = dr.gather(mi.Point3f, vertices, dr.select(i < dr.opaque(mi.UInt32, n), i, 0),
                           mode=dr.ReduceMode.Local)
        return dr.ravel(padded)

    def write(self, flat: mi.Float, faces: mi.Vector3u, n: int) -> None:
        """Write a padded buffer (from :meth:`padded`, for ``n`` vertices) and
        the faces, and let the mesh update its derived state."""
        if n == 0 or dr.width(faces) == 0:
            raise EmptySurfaceError("the FlexiCubes surface is empty: no vertex of the SDF is negative, "
                                    "or none is positive")
        params = mi.traverse(self.mesh)
        params["vertex_positions"] = flat
        params["faces"] = dr.ravel(faces)
        params.update()
        self.vertex_count = n

    def write_attribute(self, name: str, values: mi.Point3f) -> None:
        """Write the per-vertex ``values`` (one 3-vector per vertex of the
        mesh written last; differentiable) as the mesh attribute ``name``
        (e.g. ``vertex_color``), padded to the capacity; a mesh-level update
        only (the scene's acceleration structure does not depend on it)."""
        flat = self.padded(values)
        if name not in self.attributes:
            self.mesh.add_attribute(name, 3, dr.detach(flat))
            self.attributes.add(name)
        params = mi.traverse(self.mesh)
        params[name] = flat
        params.update()

    def arm(self, flat: mi.Float) -> None:
        """Point the mesh at ``flat``, a buffer with the values last written
        (the same memory; another AD variable), without an update: nothing
        but the gradients' path changes."""
        params = mi.traverse(self.mesh)
        params["vertex_positions"] = flat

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


class _Link:
    """The private AD graph of one extraction: detached, grad-enabled copies
    of the attached parameters, and the padded vertex buffer and ``l_dev``
    computed from them. :meth:`vjp` differentiates it as often as asked
    (interior gradients are cleared after each pass, edges kept)."""

    def __init__(self, shape, params: dict, private: dict, flat: mi.Float, l_dev: mi.Float):
        # weak: the outputs' AD nodes hold the operation, which holds this
        # link; a strong reference back would keep every extraction alive
        self.shape = weakref.ref(shape)
        self.params, self.private = params, private
        self.flat, self.l_dev = flat, l_dev
        self.buffer = dr.detach(flat)  # the same memory as the mesh's buffer
        self.l_dev_value = dr.detach(l_dev)

    def arm(self, write: bool = True) -> mi.Float:
        """New outputs ``(buffer, l_dev)`` of :class:`_ExtractOp` for the
        current values; when this is still the shape's current extraction,
        they become the shape's (``shape.armed``) and, with ``write``, the
        mesh's buffer. Returns the new buffer."""
        p = self.params
        armed = dr.custom(_ExtractOp, self, p["sdf"], p["alpha"], p["beta"], p["gamma"], p["deform"])
        shape = self.shape()
        if shape is not None and shape._link is self:
            shape.armed = armed
            if write:
                shape.adapter.arm(armed[0])
        return armed[0]

    def vjp(self, g_buffer, g_l_dev) -> dict:
        """The parameters' gradients for output gradients ``g_buffer``,
        ``g_l_dev`` (either may be empty or of another width: no gradient)."""
        with dr.resume_grad():
            seeds = []
            for out, g in ((self.flat, g_buffer), (self.l_dev, g_l_dev)):
                if g is not None and dr.width(g) == dr.width(out) and dr.grad_enabled(out):
                    dr.set_grad(out, g)
                    seeds.append(out)
            if not seeds:
                return {}
            dr.enqueue(dr.ADMode.Backward, *seeds)
            dr.traverse(dr.ADMode.Backward, flags=dr.ADFlag.ClearInterior | dr.ADFlag.AllowNoGrad)
            for out in seeds:
                dr.clear_grad(out)
            grads = {}
            for k, v in self.private.items():
                grads[k] = dr.grad(v)
                dr.clear_grad(v)
            return grads


    def jvp(self, g_params: dict):
        """``(buffer, l_dev)`` tangents for the parameters' tangents ``g_params``
        (name -> array; those of other widths, or absent, count as zero)."""
        with dr.resume_grad():
            seeds = []
            for k, v in self.private.items():
                g = g_params.get(k)
                if g is not None and dr.width(g) == dr.width(v):
                    dr.set_grad(v, g)
                    seeds.append(v)
            if not seeds:
                return dr.zeros(mi.Float, dr.width(self.flat)), dr.zeros(mi.Float, dr.width(self.l_dev))
            dr.enqueue(dr.ADMode.Forward, *seeds)
            dr.traverse(dr.ADMode.Forward, flags=dr.ADFlag.ClearInterior | dr.ADFlag.AllowNoGrad)
            out = (dr.grad(self.flat), dr.grad(self.l_dev))
            for v in seeds + [self.flat, self.l_dev]:
                dr.clear_grad(v)
            return out


class _ExtractOp(dr.CustomOp):
    """``(vertex buffer, l_dev)`` of the shape as a function of its five
    parameters; see the module docstring ("Gradients")."""

    def eval(self, link, sdf, alpha, beta, gamma, deform):
        self.link = link
        return link.buffer, link.l_dev_value

    def forward(self):
        self.set_grad_out(self.link.jvp({k: self.grad_in(k) for k in self.link.private}))
        self.link.arm()

    def backward(self):
        g_buffer, g_l_dev = self.grad_out()
        for name, g in self.link.vjp(g_buffer, g_l_dev).items():
            self.set_grad_in(name, g)
        self.link.arm()

    def name(self):
        return "FlexiCubesExtract"


def _detached_mesh(m: FlexiCubesMesh) -> FlexiCubesMesh:
    return FlexiCubesMesh(vertices=dr.detach(m.vertices), faces=m.faces, l_dev=dr.detach(m.l_dev),
                          features=None, num_dual_vertices=m.num_dual_vertices)


def _point(props, name, default):
    if name not in props:
        return default
    v = props.get(name)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (float(v),) * 3
    try:
        p = tuple(float(x) for x in v)
    except TypeError:
        p = ()
    if len(p) != 3:
        raise ValueError(f"{name}: expected a point (<point name=\"{name}\" x=\"..\" y=\"..\" z=\"..\"/>), "
                         f"got {v!r}")
    return p


def _integer(props, name, default, minimum):
    if name not in props:
        return default
    v = props.get(name)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name}: expected an integer (<integer name=\"{name}\" value=\"..\"/>), "
                         f"got {type(v).__name__} {v!r}")
    if v < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {v}")
    return v


def _boolean(props, name, default):
    if name not in props:
        return default
    v = props.get(name)
    if not isinstance(v, bool):
        raise ValueError(f"{name}: expected a boolean (<boolean name=\"{name}\" value=\"false\"/>), "
                         f"got {type(v).__name__} {v!r}")
    return v


def initial_sdf(fc: FlexiCubes, init: str) -> np.ndarray:
    """The initial SDF (numpy, one value per grid vertex, flat) for an ``init`` string."""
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
        from .inputs import as_flat

        with open(init, "rb") as fh:
            magic = fh.read(6)
        if magic != b"\x93NUMPY" and magic[:2] != b"PK":  # neither a .npy nor a zip (.npz)
            raise ValueError(f"init: {init} is not a numpy {ext} file")
        try:
            arr = np.load(init, allow_pickle=False)
        except Exception as e:  # numpy raises several types for foreign files
            raise ValueError(f"init: cannot read {init}: {e}") from None
        if ext == ".npz":
            if "sdf" not in arr:
                raise ValueError(f"init: {init} has no array 'sdf' (keys: {list(arr.keys())})")
            arr = arr["sdf"]
        try:
            flat = as_flat("init", np.asarray(arr, np.float32), g.n_vertices, 1, g.vertex_shape)
        except ValueError as e:
            raise ValueError(f"{e} (in {init}: one value per vertex of a {g.res} grid)") from None
        out = np.asarray(flat.numpy(), np.float32)
        if not np.all(np.isfinite(out)):
            raise ValueError(f"init: {init} holds NaN or Inf")
        return out
    from .mesh import read_mesh
    from .mesh_sdf import signed_distance

    v, f = read_mesh(init, "init", merge=True)
    return signed_distance(v, f, p).astype(np.float32)


def _check_has_surface(sdf: np.ndarray, res, init: str) -> None:
    if np.any(sdf < 0) and np.any(sdf >= 0):
        return
    where = "outside" if np.all(sdf >= 0) else "inside"
    raise ValueError(f"resolution: the initial SDF ({init!r}) has no surface on a {res[0]}x{res[1]}x{res[2]} "
                     f"grid (every grid vertex is {where}); use a finer resolution or another init")


@per_variant
def shape_class():
    """The ``FlexiCubesShape`` class for the active variant (a ``mi.Mesh``
    subclass; Mitsuba's classes differ per variant)."""
    class FlexiCubesShape(mi.Mesh):
        """A ``mi.Mesh`` driven by FlexiCubes parameters (see the module docstring)."""

        def __init__(self, props: mi.Properties):
            unknown = [k for k in props.keys() if k not in PROPERTIES and not k.startswith("_")
                       and k not in ("to_world", "id") and not isinstance(props.get(k), mi.Object)]
            if unknown:
                raise ValueError(f"{unknown[0]}: not a property of the flexicubes shape "
                                 f"(expected {', '.join(PROPERTIES)})")
            res = _integer(props, "resolution", 32, 1)
            lo = _point(props, "bbox_min", (-1.0, -1.0, -1.0))
            hi = _point(props, "bbox_max", (1.0, 1.0, 1.0))
            init = props.get("init", "sphere") if "init" in props else "sphere"
            if not isinstance(init, str):
                raise ValueError(f"init: expected a string (<string name=\"init\" value=\"sphere\"/>), "
                                 f"got {type(init).__name__} {init!r}")
            self.training = _boolean(props, "training", True)
            capacity = _integer(props, "capacity", 0, 0)
            self.fc = FlexiCubes(res, bbox=(lo, hi))
            check_memory(self.fc, training=True, optimizer=False)  # before allocating anything
            s0 = initial_sdf(self.fc, init)
            _check_has_surface(s0, self.fc.resolution, init)
            super().__init__(props.id() or "flexicubes", 3, 1, props, False, False)
            nc = self.fc.n_cubes
            self.sdf = mi.Float(s0)
            self.alpha = dr.zeros(mi.Float, 8 * nc)
            self.beta = dr.zeros(mi.Float, 12 * nc)
            self.gamma = dr.zeros(mi.Float, nc)
            self.deform = dr.zeros(mi.Float, 3 * self.fc.n_vertices)
            self.adapter = MeshAdapter(self, capacity)
            #: the last extraction (detached: for inspection and outputs)
            self.result = None
            self._link = None
            #: the current outputs (buffer, l_dev) of :class:`_ExtractOp`, or None
            self.armed = None
            #: the adaptive octree once refined (None: the uniform grid)
            self.octree = None
            self._uniform_tree = None  # cells() of the grid, built when asked
            self._box_face = None  # (cells, mi.Bool per vertex) of closed_sdf
            self.extract()

        def extract(self, training: bool | None = None, sdf=None, split: str = "gamma"):
            """Re-extract the surface from the current parameters and write
            it (from ``sdf`` instead of the shape's own SDF where given;
            the shape's parameters stay as they are; ``split`` as in
            :meth:`FlexiCubes.extract <mi_flexicubes.FlexiCubes.extract>`).
            Returns the detached :class:`~mi_flexicubes.mesh.FlexiCubesMesh`."""
            training = self.training if training is None else training
            cells = self.extractor
            params = {k: getattr(self, k) for k in PARAMS}
            if sdf is not None:
                params["sdf"] = sdf
            attached = [k for k, v in params.items() if dr.grad_enabled(v)]
            private = {}
            for k in attached:
                private[k] = dr.detach(params[k])
                dr.enable_grad(private[k])
            inputs = {k: private.get(k, dr.detach(v)) for k, v in params.items()}
            with dr.resume_grad(when=bool(attached)):
                res = cells.extract(inputs["sdf"], alpha=inputs["alpha"], beta=inputs["beta"],
                                    gamma=inputs["gamma"], deform=inputs["deform"], training=training,
                                    split=split)
                flat = self.adapter.padded(res.vertices)
            self.result = _detached_mesh(res)
            self._link = self.armed = None
            buffer = dr.detach(flat)
            if attached:
                self._link = _Link(self, params, private, flat, res.l_dev)
                buffer = self._link.arm(write=False)
            # written attached: the mesh builds what its silhouette
            # sampling needs (prb_projective) only for a buffer with gradients
            self.adapter.write(buffer, res.faces, res.num_vertices)
            return self.result

        @property
        def l_dev(self) -> mi.Float:
            """L_dev of each dual vertex of the last extraction,
            differentiable in the parameters (see "Gradients")."""
            return self.result.l_dev if self.armed is None else self.armed[1]

        def vertex_buffer(self) -> mi.Float:
            """The mesh's flat, padded vertex buffer, differentiable in
            the parameters (the one the renders use)."""
            return self.adapter.padded(self.result.vertices) if self.armed is None else self.armed[0]

        def differentiable_vertices(self) -> mi.Point3f:
            """The last extraction's vertices, differentiable in the parameters."""
            buf = self.vertex_buffer()
            i = dr.arange(mi.UInt32, self.result.num_vertices) * 3
            return mi.Point3f(*[dr.gather(mi.Float, buf, i + a, mode=dr.ReduceMode.Local)
                                for a in range(3)])

        @property
        def extractor(self):
            """What the surface is extracted on: :attr:`fc` (the uniform
            grid, a :class:`~mi_flexicubes.FlexiCubes`) until refined, then
            :attr:`octree`. Both offer the same methods for a fit:
            ``extract``, ``constrained(sdf)`` (the SDF the extraction sees;
            the identity on the grid), ``edge_ends(values)`` (values at
            both ends of every edge: the sign regulariser),
            ``trilinear_weights(points)`` / ``interpolate(sdf, points)``
            (trilinear in the cell containing each point) and ``state()``
            (for a checkpoint, see :meth:`load_state`)."""
            return self.fc if self.octree is None else self.octree

        def surface_mesh(self, training: bool = False, sdf=None, split: str = "gamma"):
            """The surface of the current parameters (from ``sdf`` instead
            of the shape's own SDF where given), detached, without writing
            it into the Mitsuba mesh: inference split by default (``split``
            as in :meth:`FlexiCubes.extract <mi_flexicubes.FlexiCubes.extract>`)."""
            sdf = self.sdf if sdf is None else sdf
            with dr.suspend_grad():
                return self.extractor.extract(sdf, alpha=self.alpha, beta=self.beta, gamma=self.gamma,
                                              deform=self.deform, training=training, split=split)

        def tet_mesh(self, sdf=None, untangle: bool = True):
            """The tetrahedral mesh of the inside of the current parameters
            (from ``sdf`` where given; inference mode; detached), see
            :meth:`FlexiCubes.extract_tets <mi_flexicubes.FlexiCubes.extract_tets>`.
            The uniform grid only: ValueError once refined."""
            if self.octree is not None:
                raise ValueError("tet_mesh: tetrahedral meshes need the uniform grid; this shape is refined "
                                 "(an octree)")
            sdf = self.sdf if sdf is None else sdf
            with dr.suspend_grad():
                return self.fc.extract_tets(sdf, alpha=self.alpha, beta=self.beta, gamma=self.gamma,
                                            deform=self.deform, untangle=untangle)

        def commit(self, scene_params, key: str | None = None) -> None:
            """After :meth:`extract` was called directly (not through the
            scene's ``params.update()``): make the scene rebuild its
            acceleration structure around the mesh written last.
            ``scene_params``: ``mi.traverse(scene)``; ``key`` the mesh's
            ``vertex_positions`` entry there (default ``<id>.vertex_positions``)."""
            key = f"{self.id()}.vertex_positions" if key is None else key
            if key not in scene_params:
                raise KeyError(f"commit: {key!r} is not a parameter of the scene; pass the shape's "
                               "vertex_positions key")
            self.adapter.commit(scene_params, key)

        def state(self) -> dict:
            """The cells' state for a checkpoint (numpy arrays; empty for
            the uniform grid): ``extractor.state()``."""
            return self.extractor.state()

        def load_state(self, state, sdf) -> bool:
            """Take up the cells a checkpoint's :meth:`state` describes (a
            mapping holding its entries; others ignored), with ``sdf`` one
            value per vertex of them and the other parameters zero. Returns
            whether the cells changed (the parameters then change size:
            traverse the scene again); ValueError for an invalid state."""
            g = self.fc.grid
            try:
                tree = Octree.from_state(state, g.res, (tuple(g.bbox_min), tuple(g.bbox_max)))
            except ValueError as e:
                raise ValueError(f"the octree is invalid: {e}") from None
            if tree is None:
                return False
            if tree.n_vertices != len(sdf):
                raise ValueError(f"{len(sdf)} SDF values for an octree of {tree.n_vertices} vertices")
            self.set_octree(tree, sdf)
            return True

        def cells(self):
            """The shape's cells as an :class:`~mi_flexicubes.octree.Octree`
            (for the uniform grid, the unrefined octree with the same numbering)."""
            if self.octree is not None:
                return self.octree
            if self._uniform_tree is None:
                g = self.fc.grid
                self._uniform_tree = Octree.uniform(g.res, (tuple(g.bbox_min), tuple(g.bbox_max)))
            return self._uniform_tree

        def closed_sdf(self, sdf, value: float = BOX_FACE_SDF):
            """``sdf`` (one value per vertex of :meth:`cells`) with the
            vertices on the box's faces raised to ``value`` where they are
            below it. The extracted surface is closed only where it stays
            inside the box; one that reaches a face is open there. In an
            optimisation loop, after each step::

                opt["object.sdf"] = shape.closed_sdf(opt["object.sdf"])
                params.update(opt)

            (the assignment keeps Adam's state for the parameter). ``sdf``
            may also be a numpy array (then the result is a new ``mi.Float``).
            ValueError when it has another size."""
            if not isinstance(sdf, mi.Float):
                sdf = mi.Float(np.asarray(sdf, np.float32).reshape(-1))
            cells = self.cells()
            if self._box_face is None or self._box_face[0] is not cells:
                v = cells.vertices
                lo, hi = v.min(0), v.max(0)
                tol = 1e-6 * float(np.max(hi - lo))
                self._box_face = (cells, mi.Bool(np.any((v <= lo + tol) | (v >= hi - tol), axis=1)))
            face = self._box_face[1]
            if dr.width(sdf) != dr.width(face):
                raise ValueError(f"closed_sdf: sdf has {dr.width(sdf)} values; the shape's cells have "
                                 f"{dr.width(face)} vertices")
            return dr.select(face, dr.maximum(sdf, value), sdf)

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
            elif set(keys) == {"vertex_positions"} and self._link is not None:
                # the buffer was re-armed by a backward pass: same values
                return
            else:
                super().parameters_changed(keys)

        def to_string(self):
            leaves = "" if self.octree is None else f", octree leaves={self.octree.n_leaves}"
            return (f"FlexiCubesShape[resolution={self.fc.resolution}{leaves}, "
                    f"vertices={self.adapter.vertex_count}]")

    return FlexiCubesShape


def is_jit_ad_variant(variant: str | None) -> bool:
    """Whether ``variant`` is one the shape runs in (``llvm_ad_*``, ``cuda_ad_*``)."""
    return bool(variant) and variant.split("_")[0] in ("llvm", "cuda") and "_ad_" in variant


def register() -> None:
    """Register ``flexicubes`` as a shape plugin for the active variant (if
    it is a JIT AD variant; again after every switch, see :func:`on_variant_change`)."""
    if not is_jit_ad_variant(mi.variant()):
        return
    cls = shape_class()
    mi.register_shape("flexicubes", lambda props: cls(props))


def on_variant_change(old, new) -> None:
    """Mitsuba's variant callback (``mi.detail.add_variant_callback``):
    registers the plugin in the new variant."""
    register()
