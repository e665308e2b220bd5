r"""FlexiCubes on an adaptive octree (paper section 4.6, supplement A.2).

The octree
----------
An :class:`Octree` covers a box with a root grid of ``root_res`` cubes per
axis; every leaf is a cube of some level ``l`` (side ``cell_0 / 2^l``) with
integer coordinates on its level's lattice. Refinement splits leaves into 8
children and is followed by *2:1 balancing*: leaves that touch (across a face,
an edge or a corner) differ by at most one level. The leaves' corners,
deduplicated, are the octree's vertices; they carry the SDF and the
deformation. Alpha (8), beta (12) and gamma (1) live on the leaves, in the
corner and edge order of :mod:`mi_flexicubes.tables`.

Hanging vertices
----------------
A vertex that is a corner of a fine leaf but lies inside an edge or a face of
a coarser neighbour ``D`` is *hanging*. Its SDF is not free: it is the linear
(edge midpoint) or bilinear (face centre) interpolation of ``D``'s corners,

.. math::
    s_h = \tfrac{1}{2}(s_a + s_b), \qquad
    s_h = \tfrac{1}{4}(s_{00} + s_{10} + s_{11} + s_{01}),

so signs and crossings agree across levels: a coarse edge with one sign
change has exactly one fine sub-edge with one. One exception keeps the
topology of the two sides equal on an *ambiguous* face (corners alternating
in sign): ``D``'s table separates the face's inside corners, so the centre is
clamped to ``max(s_h, 0)`` (outside), except where ``D`` is flagged (C16/C19)
with this face as its ambiguous one and all four edge midpoints are inside:
then the centre keeps its (negative) value, joins the inside corners, and
``D`` uses its complement's table, which joins them too. The position of a
hanging vertex is interpolated the same way from the deformed corners of ``D``
(it stays on the coarse face). Constraints are applied level by level, coarse
first, since ``D``'s corners may hang on an even coarser leaf. The ``sdf`` and
``deform`` entries of hanging vertices are ignored (they get zero gradient).

Extraction
----------
Each leaf is a FlexiCubes cell: its configuration comes from its 8 corners,
its dual vertices from its own 12 edges (paper eq. 2-3, exactly as on the
uniform grid). Faces come from *minimal edges*: lattice edges that no leaf
around them subdivides. A sign-changing minimal edge joins the dual vertices
of the leaves around it, counter-clockwise about the edge: four leaves give a
quad, three (a coarse leaf holds the edge in a face) a quad with a repeated
vertex, i.e. a triangle. A coarse leaf that holds the edge on one of its own
edges uses its dual vertex of that edge; one that holds it inside a face uses
the vertex of its patch on that face (on an ambiguous face: the patch of the
coarse edge at the fine edge's outer end, which the fine crossing belongs to).
Quads split as on the uniform grid.

C16/C19 across levels: two flagged leaves of the same level that share their
ambiguous face both invert, as on the uniform grid. A flagged coarse leaf
whose ambiguous face meets finer leaves would, with a flagged finer leaf on
that face (its ambiguous sub-face at an outside corner of the coarse face),
put one dual edge into four faces; the coarse leaf then inverts together with
the first such finer leaf, whose inverted table joins the two inside regions
across its sub-face exactly where the coarse table now joins them, and the
fine crossings inside the face go to the coarse patch of the opposite corner.
With these rules random fields on random octrees give closed, oriented
2-manifolds (tests/test_octree.py; docs/octree.md for the measured rates).

The structure (vertices, constraints, minimal edges, neighbours) is built in
numpy when the octree is created or refined; each extraction is whole-array
Dr.Jit code on those index arrays and is differentiable with respect to
``sdf``, ``alpha``, ``beta``, ``gamma`` and ``deform``.
"""

from __future__ import annotations

from functools import cached_property

import drjit as dr
import mitsuba as mi
import numpy as np

from . import tables
from .extract import (Corners, SurfaceCubes, angle_split_scores, device_tables, dual_vertices, orient_quads,
                      triangulate)
from .kernels import per_variant
from .flexicubes import require_ad_variant
from .inputs import extraction_inputs
from .mesh import FlexiCubesMesh

_NONE = np.uint32(0xFFFFFFFF)
_FINER = np.uint32(0xFFFFFFFE)
#: the 26 neighbour offsets of a cell
_NEIGHBOURS = np.array([(x, y, z) for z in (-1, 0, 1) for y in (-1, 0, 1) for x in (-1, 0, 1)
                        if (x, y, z) != (0, 0, 0)], np.int64)
#: quadrants about an edge, counter-clockwise about +axis: the cell at
#: ``P - du e_u - dv e_v`` for (du, dv) in this order (as on the uniform grid)
_QUADRANTS = ((1, 1), (0, 1), (0, 0), (1, 0))


def _octree_vertex_table() -> np.ndarray:
    """(256, 84) uint32: the dual vertex a leaf uses for an edge code.

    Codes 0..11: the cube's own edge ``e`` (:data:`tables.EDGE_VERTEX`).
    Code ``12 + 12 f + e``: a fine edge inside face ``f`` whose outer end lies
    on the cube's edge ``e`` of that face: the vertex owning ``e`` where ``e``
    changes sign, the face's single patch otherwise."""
    out = np.zeros((256, 84), np.uint32)
    ev = tables.EDGE_VERTEX
    out[:, :12] = np.maximum(ev, 0)
    for case in range(256):
        for f in range(6):
            segs = tables.face_segments(case, f)
            patch = ev[case, segs[0][0]] if segs else 0
            for e in tables.FACES[f][3]:
                out[case, 12 + 12 * f + e] = ev[case, e] if ev[case, e] >= 0 else patch
    return out


def _paired_vertex_table() -> np.ndarray:
    """(256, 6, 4) uint32: for a cube using table ``t`` (an inverted flagged
    cube) whose face ``f`` meets finer leaves and was paired with the finer
    leaf at the face's ``j``-th corner (``FACES[f][2][j]``): the dual vertex
    that owns the fine crossings inside the face, the patch around the
    face's opposite corner."""
    out = np.zeros((256, 6, 4), np.uint32)
    for f in range(6):
        axis, _, corners, edges = tables.FACES[f]
        in_face = 7 ^ (1 << axis)
        for j, c in enumerate(corners):
            opp = c ^ in_face
            e = next(e for e in edges if opp in tables.EDGE_CORNERS[e])
            out[:, f, j] = np.maximum(tables.EDGE_VERTEX[:, e], 0)
    return out


@per_variant
def _oct_table():
    return (mi.UInt32(_octree_vertex_table().ravel()), mi.UInt32(_paired_vertex_table().ravel()))


def _corner_weights(u) -> np.ndarray:
    """(n, 8) trilinear weights of the cube corners (order of
    :data:`tables.CORNER_OFFSETS`) at local coordinates ``u`` (n, 3) in [0, 1]."""
    o = tables.CORNER_OFFSETS[None]  # (1, 8, 3)
    return np.prod(np.where(o == 1, u[:, None, :], 1.0 - u[:, None, :]), axis=2)


def _gather3(src, index, active=True):
    """Point3f gathered per coordinate from a Point3f of arrays."""
    return mi.Point3f(*[dr.gather(mi.Float, src[a], index, active) for a in range(3)])


def _edge_index(axis, o_first, o_second):
    """Local edge ``4 a + o_u + 2 o_v`` (see :mod:`mi_flexicubes.tables`)."""
    return 4 * axis + o_first + 2 * o_second


class Octree:
    """An adaptive grid of cubic leaves over a box (see the module docs).

    Args:
        root_res: cubes per axis of the root grid (int or 3 ints).
        bbox: ``((xmin, ymin, zmin), (xmax, ymax, zmax))``.
        levels: (L,) int, the level of each leaf (None: the root grid).
        coords: (L, 3) int, each leaf's integer coordinates on its level's
            lattice (x, y, z).

    Use :meth:`uniform` and :meth:`refine`; leaves of :meth:`uniform` are
    numbered like the cubes of :class:`mi_flexicubes.FlexiCubes` (x fastest),
    so an unrefined octree extracts the same mesh as the uniform grid.

    Needs a JIT AD Mitsuba variant set beforehand (:class:`RuntimeError`
    otherwise; it never sets one), and refuses (:class:`ValueError`) a root
    grid or a leaf count beyond Dr.Jit's array size (:mod:`mi_flexicubes.grid`).
    """

    def __init__(self, root_res, bbox=((-1, -1, -1), (1, 1, 1)), levels=None, coords=None):
        from .grid import MAX_ARRAY_SIZE, check_size, parse_bbox, parse_resolution

        require_ad_variant("Octree")
        self.root_res = np.array(parse_resolution(root_res), np.int64)
        check_size(tuple(self.root_res))  # before the root grid's leaves are built
        lo, hi = parse_bbox(bbox)
        self.bbox_min, self.bbox_max = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if levels is None:
            rx, ry, rz = self.root_res
            z, y, x = np.meshgrid(np.arange(rz), np.arange(ry), np.arange(rx), indexing="ij")
            coords = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
            levels = np.zeros(len(coords), np.int64)
        self.levels = np.asarray(levels, np.int64)
        self.coords = np.asarray(coords, np.int64).reshape(-1, 3)
        if len(self.levels) != len(self.coords):
            raise ValueError(f"levels/coords: expected one level per leaf, got {len(self.levels)} levels "
                             f"for {len(self.coords)} leaves")
        if 12 * len(self.levels) > MAX_ARRAY_SIZE:
            raise ValueError(f"levels: {len(self.levels)} leaves need {12 * len(self.levels)} beta entries "
                             f"(12 per leaf), more than Dr.Jit's array limit of {MAX_ARRAY_SIZE}")
        self._index = {}
        for lv in np.unique(self.levels):
            ids = np.nonzero(self.levels == lv)[0]
            keys = self._key(int(lv), self.coords[ids])
            order = np.argsort(keys, kind="stable")
            self._index[int(lv)] = (keys[order], ids[order])
        if levels is not None:
            self._check_partition()

    def _check_partition(self):
        """ValueError unless the leaves tile the root grid exactly once."""
        if self.n_leaves == 0 or self.levels.min() < 0 or self.levels.max() > 20:
            raise ValueError("levels: expected levels in [0, 20] for at least one leaf")
        res = self.root_res[None] * (1 << self.levels)[:, None]
        if np.any((self.coords < 0) | (self.coords >= res)):
            raise ValueError("coords: a leaf lies outside the root grid")
        for lv, (keys, _) in self._index.items():
            if np.any(keys[1:] == keys[:-1]):
                raise ValueError(f"coords: two leaves of level {lv} share their coordinates")
        for lv in self._index:
            ids = np.nonzero(self.levels == lv)[0]
            for m in range(lv):
                if np.any(self._find(m, self.coords[ids] >> (lv - m)) >= 0):
                    raise ValueError(f"levels/coords: a leaf of level {lv} lies inside a leaf of level {m}")
        covered = np.sum(0.125 ** self.levels.astype(np.float64))
        if not np.isclose(covered, float(np.prod(self.root_res))):
            raise ValueError(f"levels/coords: the leaves cover {covered:g} root cells of "
                             f"{int(np.prod(self.root_res))}: they must tile the root grid")

    # ---- construction
    @classmethod
    def uniform(cls, root_res, bbox=((-1, -1, -1), (1, 1, 1))) -> "Octree":
        """The root grid, unrefined."""
        return cls(root_res, bbox)

    @property
    def n_leaves(self) -> int:
        return len(self.levels)

    @property
    def max_level(self) -> int:
        return int(self.levels.max()) if self.n_leaves else 0

    @property
    def bbox(self):
        return (tuple(self.bbox_min), tuple(self.bbox_max))

    @property
    def root_cell(self) -> np.ndarray:
        """(3,) side of a level-0 cube per axis."""
        return (self.bbox_max - self.bbox_min) / self.root_res

    @property
    def leaf_sizes(self) -> np.ndarray:
        """(L, 3) side of each leaf per axis (world units)."""
        return self.root_cell[None, :] / (2.0 ** self.levels)[:, None]

    @property
    def leaf_min(self) -> np.ndarray:
        """(L, 3) lower corner of each leaf."""
        return self.bbox_min[None, :] + self.coords * self.leaf_sizes

    @property
    def leaf_centers(self) -> np.ndarray:
        """(L, 3) centre of each leaf."""
        return self.leaf_min + 0.5 * self.leaf_sizes

    def refine(self, mask, balance: bool = True):
        """Split the leaves where ``mask`` (L,) is true into 8 children each.

        With ``balance`` (the default; extraction needs it) further leaves are
        split until neighbours differ by at most one level.

        Returns:
            ``(octree, parent)``: the new octree and, per new leaf, the index of
            the old leaf it lies in.
        """
        mask = np.asarray(mask)
        if mask.shape != (self.n_leaves,) or mask.dtype != bool:
            raise ValueError(f"mask: expected a boolean array of shape ({self.n_leaves},), "
                             f"got {mask.dtype} {mask.shape}")
        tree, parent = self._split(mask)
        while balance:
            need = tree._unbalanced()
            if not need.any():
                break
            tree, p2 = tree._split(need)
            parent = parent[p2]
        return tree, parent

    def refine_where(self, predicate, balance: bool = True):
        """:meth:`refine` the leaves for which ``predicate(leaf_min (L, 3),
        leaf_sizes (L, 3)) -> (L,) bool`` holds."""
        return self.refine(np.asarray(predicate(self.leaf_min, self.leaf_sizes), bool), balance)

    def refine_by_sdf(self, fn, tol: float = 0.02, max_level: int | None = None, balance: bool = True):
        """Refine leaves near the surface of ``fn`` that the leaf cannot represent.

        A leaf is split when the surface passes near it (``|fn|`` below the
        leaf's diagonal at one of its 27 half-lattice points) and the trilinear
        interpolation of its corner values misses ``fn`` at those points by
        more than ``tol`` times the leaf's side: curved or detailed regions.

        Args:
            fn: callable on an (n, 3) numpy array of points, returning (n,) SDF values.
            tol: relative error threshold (> 0).
            max_level: leaves at this level are not split (None: no limit).

        Returns:
            ``(octree, parent)`` as :meth:`refine`.
        """
        if not isinstance(tol, (int, float)) or not tol > 0:
            raise ValueError(f"tol: expected a number > 0, got {tol!r}")
        t = np.array([[x, y, z] for z in (0, .5, 1) for y in (0, .5, 1) for x in (0, .5, 1)])
        lo, size = self.leaf_min, self.leaf_sizes
        cand = np.ones(self.n_leaves, bool) if max_level is None else self.levels < max_level
        # near the surface by the corner values first (cheap), then all 27 points
        corner = np.asarray(fn(self.vertices), np.float64)[self.topology["leaf_corners"]]
        diag = np.linalg.norm(size, axis=1)
        cand &= np.min(np.abs(corner), axis=1) < 1.5 * diag
        ids = np.nonzero(cand)[0]
        pts = lo[ids, None, :] + t[None] * size[ids, None, :]
        vals = np.asarray(fn(pts.reshape(-1, 3)), np.float64).reshape(len(ids), 27)
        pred = corner[ids] @ _corner_weights(t).T  # (leaves, 27)
        near = np.min(np.abs(vals), axis=1) < diag[ids]
        err = np.max(np.abs(vals - pred), axis=1) / size[ids].min(axis=1)
        mask = np.zeros(self.n_leaves, bool)
        mask[ids[near & (err > tol)]] = True
        return self.refine(mask, balance)

    def _split(self, mask):
        keep = np.nonzero(~mask)[0]
        split = np.nonzero(mask)[0]
        off = tables.CORNER_OFFSETS
        child_coords = (self.coords[split, None, :] * 2 + off[None]).reshape(-1, 3)
        child_levels = np.repeat(self.levels[split] + 1, 8)
        levels = np.concatenate([self.levels[keep], child_levels])
        coords = np.concatenate([self.coords[keep], child_coords])
        parent = np.concatenate([keep, np.repeat(split, 8)])
        return Octree(self.root_res, self.bbox, levels, coords), parent

    def _unbalanced(self):
        """Leaves with a neighbour region subdivided two levels deeper."""
        need = np.zeros(self.n_leaves, bool)
        for lv in range(2, self.max_level + 1):
            ids = np.nonzero(self.levels == lv)[0]
            if len(ids) == 0:
                continue
            for d in _NEIGHBOURS:
                cov = self._cover(lv, self.coords[ids] + d)
                ok = cov >= 0
                coarse = cov[ok][self.levels[cov[ok]] < lv - 1]
                need[coarse] = True
        return need

    # ---- lookups
    def _res(self, level):
        return self.root_res * (1 << level)

    def _key(self, level, c):
        r = self._res(level)
        return c[..., 0] + r[0] * (c[..., 1] + r[1] * c[..., 2])

    def _find(self, level, c):
        """Leaf of exactly ``level`` at coordinates ``c`` (n, 3), or -1."""
        out = np.full(len(c), -1, np.int64)
        if level not in self._index:
            return out
        keys, ids = self._index[level]
        k = self._key(level, c)
        pos = np.clip(np.searchsorted(keys, k), 0, len(keys) - 1)
        hit = keys[pos] == k
        out[hit] = ids[pos[hit]]
        return out

    def _cover(self, level, c):
        """The leaf containing the level-``level`` cell ``c`` (n, 3): a leaf of
        that level or coarser; -2 where the cell is subdivided, -1 outside."""
        c = np.asarray(c, np.int64)
        inside = np.all((c >= 0) & (c < self._res(level)[None]), axis=1)
        out = np.full(len(c), -2, np.int64)
        out[~inside] = -1
        for m in range(level, -1, -1):
            todo = np.nonzero(out == -2)[0]
            if len(todo) == 0:
                break
            found = self._find(m, c[todo] >> (level - m))
            out[todo[found >= 0]] = found[found >= 0]
        return out

    # ---- structure
    @cached_property
    def topology(self) -> dict:
        """Index arrays of the extraction (numpy; see the module docs)."""
        return _build_topology(self)

    @property
    def n_vertices(self) -> int:
        return len(self.topology["vertex_coords"])

    @property
    def vertices(self) -> np.ndarray:
        """(Nv, 3) float64: undeformed vertex positions."""
        t = self.topology
        return self.bbox_min[None] + t["vertex_coords"] * (self.root_cell / (1 << t["lmax"]))[None]

    @property
    def hanging(self) -> np.ndarray:
        """(Nv,) bool: vertices whose SDF is constrained by a coarser leaf."""
        t = self.topology
        out = np.zeros(self.n_vertices, bool)
        for h, *_ in t["passes"]:
            out[h] = True
        return out

    @property
    def _dr(self) -> dict:
        """The topology as Dr.Jit arrays of the current variant (built once
        per variant: arrays of another variant's backend cannot be mixed in)."""
        cache = self.__dict__.setdefault("_dr_by_variant", {})
        if mi.variant() not in cache:
            cache[mi.variant()] = self._dr_arrays()
        return cache[mi.variant()]

    def _dr_arrays(self) -> dict:
        t = self.topology
        U = mi.UInt32
        d = dict(corners=[U(t["leaf_corners"][:, c].astype(np.uint32)) for c in range(8)],
                 nb=[U(t["neighbours"][:, f]) for f in range(6)],
                 finer=U(t["finer"].ravel()),
                 base=mi.Point3f(*[mi.Float(x) for x in self.vertices.T.astype(np.float32)]),
                 vcell=mi.Vector3f(*[mi.Float(x) for x in t["vertex_cell"].T.astype(np.float32)]),
                 passes=[], rows=None)
        for h, src, is_face, leaf, face in t["passes"]:
            slot = np.full(self.n_vertices, _NONE, np.uint32)
            slot[h] = np.arange(len(h), dtype=np.uint32)
            d["passes"].append((U(slot), [U(src[:, j].astype(np.uint32)) for j in range(4)],
                                mi.Bool(is_face),
                                [U(t["leaf_corners"][leaf, c].astype(np.uint32)) for c in range(8)],
                                U(face.astype(np.uint32))))
        r = t["rows"]
        if len(r["a"]):
            d["rows"] = dict(a=U(r["a"].astype(np.uint32)), b=U(r["b"].astype(np.uint32)),
                             axis=U(r["axis"].astype(np.uint32)),
                             leaf=[U(r["leaf"][:, i].astype(np.uint32)) for i in range(4)],
                             code=[U(r["code"][:, i].astype(np.uint32)) for i in range(4)])
        return d

    # ---- fields
    def constrained(self, sdf, deform=None):
        """``(sdf, positions)`` of all vertices with the hanging constraints
        applied (Dr.Jit, differentiable): Float (Nv,) and Point3f (Nv,)."""
        D = self._dr
        s = sdf
        p = D["base"]
        if deform is not None:
            d = mi.Vector3f(*[dr.gather(mi.Float, deform, dr.arange(mi.UInt32, self.n_vertices) * 3 + a)
                              for a in range(3)])
            p = mi.Point3f(p + dr.tanh(d) * (0.5 * D["vcell"]))
        T = device_tables()
        for slot, src, is_face, corners, face in D["passes"]:
            hang = slot != _NONE
            vals = [dr.gather(mi.Float, s, j) for j in src]
            mean = 0.25 * (vals[0] + vals[1] + vals[2] + vals[3])
            amb = is_face & ((vals[0] < 0) == (vals[2] < 0)) & ((vals[1] < 0) == (vals[3] < 0)) & (
                (vals[0] < 0) != (vals[1] < 0))
            # the coarse leaf's configuration; flagged with this face as its
            # ambiguous one and all four edge midpoints inside: the centre
            # joins them (the coarse leaf inverts, see _extract)
            case = mi.UInt32(0)
            for c in range(8):
                case |= dr.select(dr.detach(dr.gather(mi.Float, s, corners[c])) < 0, mi.UInt32(1 << c),
                                  mi.UInt32(0))
            mids_in = ((vals[0] + vals[1]) < 0) & ((vals[1] + vals[2]) < 0) & ((vals[2] + vals[3]) < 0) & (
                (vals[3] + vals[0]) < 0)
            joined = amb & mids_in & (dr.gather(mi.UInt32, T["amb"], case) == face + 1)
            h = dr.select(amb & ~joined, dr.maximum(mean, 0.0), mean)  # joined: mean < 0 already
            pm = mi.Point3f(0.25 * sum((_gather3(p, j) for j in src), mi.Point3f(0)))
            s = dr.select(hang, dr.gather(mi.Float, h, slot, hang), s)
            p = mi.Point3f(dr.select(hang, _gather3(pm, slot, hang), p))
        return s, p

    def constrained_features(self, features, n_features: int):
        """Per-vertex features (flat, ``vertex * C + channel``) with hanging
        vertices interpolated like positions; same layout, differentiable."""
        D = self._dr
        idx = dr.arange(mi.UInt32, self.n_vertices)
        channels = []
        for ch in range(n_features):
            f = dr.gather(mi.Float, features, idx * n_features + ch)
            for slot, src, *_ in D["passes"]:
                mean = 0.25 * sum((dr.gather(mi.Float, f, j) for j in src), mi.Float(0))
                hang = slot != _NONE
                f = dr.select(hang, dr.gather(mi.Float, mean, slot, hang), f)
            channels.append(f)
        flat = dr.arange(mi.UInt32, self.n_vertices * n_features)
        v, c = flat // n_features, flat % n_features
        return sum((dr.gather(mi.Float, channels[ch], v, c == ch) for ch in range(n_features)), mi.Float(0))

    def sample(self, fn) -> mi.Float:
        """``fn`` at the vertices, as mi.Float: a callable on an (Nv, 3) numpy
        array, or on an ``mi.Point3f`` as the SDFs of :mod:`mi_flexicubes.sdf`
        (tried when the numpy call fails)."""
        try:
            values = fn(self.vertices)
            return mi.Float(np.asarray(values, np.float32).ravel())
        except (TypeError, ValueError, RuntimeError, AttributeError) as e:
            first = e
        p = self.vertices.astype(np.float32)
        try:
            values = fn(mi.Point3f(p[:, 0], p[:, 1], p[:, 2]))
        except (TypeError, ValueError, RuntimeError):
            raise first from None
        return values if isinstance(values, mi.Float) else mi.Float(np.asarray(values, np.float32).ravel())

    def transfer(self, old: "Octree", parent, sdf, alpha=None, beta=None, gamma=None, deform=None):
        """Carry fields of ``old`` onto this octree after ``old.refine``.

        The SDF (and the raw deformation) of each vertex is ``old``'s
        trilinear interpolation (with its hanging constraints) in the old
        leaf that contains it, so the extracted surface keeps its shape;
        children take their parent's raw weights (``parent`` from
        :meth:`refine`). Returns ``dict(sdf, alpha, beta, gamma, deform)`` of
        mi.Float (None where not given)."""
        corners, weights = old.trilinear_weights(self.vertices)
        corners = [c.numpy() for c in corners]
        weights = [w.numpy()[:, None] for w in weights]

        def interp(values, k):
            vals = np.asarray(values, np.float64).reshape(old.n_vertices, k)
            out = sum(w * vals[c] for c, w in zip(corners, weights))
            return mi.Float(out.astype(np.float32).ravel())

        s_old, p_old = old.constrained(mi.Float(sdf), None if deform is None else mi.Float(deform))
        out = dict(sdf=interp(s_old.numpy(), 1), alpha=None, beta=None, gamma=None, deform=None)
        if deform is not None:
            # the displacement of the (constrained) deformed vertices, re-encoded
            # for the new vertices' cell sizes
            disp = np.asarray(p_old.numpy()).reshape(3, -1).T - old.vertices
            d = interp(disp.ravel(), 3).numpy().reshape(-1, 3)
            raw = np.arctanh(np.clip(d / (0.5 * self.topology["vertex_cell"]), -0.999, 0.999))
            out["deform"] = mi.Float(raw.astype(np.float32).ravel())
        for name, k, arr in (("alpha", 8, alpha), ("beta", 12, beta), ("gamma", 1, gamma)):
            if arr is not None:
                a = np.asarray(mi.Float(arr).numpy()).reshape(old.n_leaves, k)
                out[name] = mi.Float(a[np.asarray(parent)].ravel())
        return out

    @cached_property
    def edges(self):
        """``(a, b)`` mi.UInt32: the two vertices of every interior minimal
        edge (the lattice edges the extraction tests for sign changes)."""
        r = self.topology["rows"]
        return mi.UInt32(r["a"].astype(np.uint32)), mi.UInt32(r["b"].astype(np.uint32))

    def locate(self, points) -> np.ndarray:
        """(n,) int: the leaf containing each point (n, 3) of the box."""
        x = np.asarray(points, np.float64).reshape(-1, 3)
        lmax = self.max_level
        fres = self.root_res * (1 << lmax)
        cell = (x - self.bbox_min[None]) / (self.root_cell / (1 << lmax))[None]
        c = np.clip(np.floor(cell).astype(np.int64), 0, fres[None] - 1)
        return self._cover(lmax, c)

    def trilinear_weights(self, points):
        """``(corners, weights)``: per point the 8 corner vertex ids (UInt32)
        and trilinear weights (Float) in its leaf, for
        ``sum_c w_c s[corner_c]`` (use the constrained SDF)."""
        x = np.asarray(points, np.float64).reshape(-1, 3)
        leaf = self.locate(x)
        u = np.clip((x - self.leaf_min[leaf]) / self.leaf_sizes[leaf], 0.0, 1.0)
        lc = self.topology["leaf_corners"][leaf]
        w = _corner_weights(u)
        return ([mi.UInt32(lc[:, c].astype(np.uint32)) for c in range(8)],
                [mi.Float(w[:, c].astype(np.float32)) for c in range(8)])

    # ---- the interface the uniform grid shares (:class:`~mi_flexicubes.FlexiCubes`)
    def edge_ends(self, values):
        """Per-vertex ``values`` (a flat Float; the constrained SDF, see
        :meth:`constrained`) at the two ends of every interior minimal edge
        (:attr:`edges`): one group ``[(a, b, active)]``, as
        :meth:`FlexiCubes.edge_ends <mi_flexicubes.FlexiCubes.edge_ends>`."""
        ea, eb = self.edges
        return [(dr.gather(mi.Float, values, ea), dr.gather(mi.Float, values, eb), True)]

    def interpolate(self, sdf, points) -> mi.Float:
        """The constrained ``sdf`` (:meth:`constrained`: hanging vertices
        interpolated) trilinearly interpolated at ``points`` ((n, 3)) in the
        leaf containing each (:meth:`trilinear_weights`); differentiable in ``sdf``."""
        s, _ = self.constrained(sdf)
        corners, weights = self.trilinear_weights(points)
        return sum((w * dr.gather(mi.Float, s, c) for c, w in zip(corners, weights)), mi.Float(0))

    #: the checkpoint entries of :meth:`state`
    STATE_KEYS = ("octree_levels", "octree_coords")

    def state(self) -> dict:
        """The leaves as numpy arrays (``octree_levels``, ``octree_coords``)
        for a checkpoint; :meth:`from_state` builds the octree again."""
        return {"octree_levels": self.levels, "octree_coords": self.coords}

    @classmethod
    def from_state(cls, state, root_res, bbox=((-1, -1, -1), (1, 1, 1))) -> "Octree | None":
        """The octree of a :meth:`state` (a mapping holding its entries; others
        ignored) over the root grid ``root_res`` and ``bbox``, or None where
        ``state`` holds none (the uniform grid). ValueError for leaves that do
        not tile the root grid."""
        if cls.STATE_KEYS[0] not in state:
            return None
        return cls(root_res, bbox, np.asarray(state["octree_levels"]), np.asarray(state["octree_coords"]))

    # ---- extraction
    def extract(self, sdf, *, alpha=None, beta=None, gamma=None, deform=None, features=None,
                training: bool = False, grad_func=None, weight_scale: float = 0.99,
                qef_reg_scale: float = 1e-3, stats: dict | None = None,
                split: str = "gamma") -> FlexiCubesMesh:
        """Extract the FlexiCubes surface ``sdf = 0`` over the leaves.

        Args:
            sdf: (Nv,) one value per octree vertex (:attr:`vertices`; hanging
                entries are ignored).
            alpha, beta, gamma: 8, 12, 1 raw weights per leaf, or None.
            deform: 3 raw offsets per vertex (``tanh(d) * cell / 2`` with the
                side of the finest leaf at that vertex), or None.
            features: C values per vertex to interpolate (``(Nv, C)`` or a flat
                Float of ``Nv C``; hanging entries interpolated like the SDF), or None.
            training: 4 triangles per quad around its gamma-weighted midpoint.
            grad_func: SDF gradient ``f(mi.Point3f) -> mi.Vector3f`` for QEF
                placement (inference only), as in :meth:`FlexiCubes.extract`.
            weight_scale: in (0, 1), the range of the weight activations.
            qef_reg_scale: > 0, pull of the QEF towards the centroid.
            stats: if a dict, receives ``surface_leaves``, ``dual_vertices``, ``quads``.
            split: how inference splits each quad, as in :meth:`FlexiCubes.extract`.

        Returns:
            :class:`~mi_flexicubes.mesh.FlexiCubesMesh`.
        """
        from .flexicubes import check_options, result_mesh

        check_options(weight_scale, qef_reg_scale, grad_func, training, split)
        inp = extraction_inputs(self.n_vertices, self.n_leaves, None, None, sdf=sdf, alpha=alpha, beta=beta,
                                gamma=gamma, deform=deform, features=features, weight_scale=weight_scale)
        out = _extract(self, inp, training, stats, grad_func, float(qef_reg_scale), split)
        return result_mesh(out, features is not None)


def _build_topology(tree: Octree) -> dict:
    """The octree's index arrays (numpy): vertices (deduplicated leaf corners
    on the finest lattice), the leaves' corner ids, each vertex's finest cell
    size, the hanging constraints, face neighbours and minimal edges."""
    lmax = tree.max_level
    lv, co = tree.levels, tree.coords
    sc = (1 << (lmax - lv)).astype(np.int64)
    fres = tree.root_res * (1 << lmax)
    n1 = fres + 1
    off = tables.CORNER_OFFSETS

    def vkey(x):
        return x[..., 0] + n1[0] * (x[..., 1] + n1[1] * x[..., 2])

    corners_f = (co[:, None, :] + off[None]) * sc[:, None, None]
    uniq, inv = np.unique(vkey(corners_f).ravel(), return_inverse=True)
    leaf_corners = inv.reshape(-1, 8)
    vcoords = np.stack([uniq % n1[0], (uniq // n1[0]) % n1[1], uniq // (n1[0] * n1[1])], 1)
    nv = len(uniq)
    vlevel = np.zeros(nv, np.int64)
    np.maximum.at(vlevel, leaf_corners.ravel(), np.repeat(lv, 8))
    vertex_cell = tree.root_cell[None] / (2.0 ** vlevel)[:, None]

    def vid(x):
        return np.searchsorted(uniq, vkey(x))

    passes = _hanging_passes(tree, vcoords, leaf_corners, sc)
    neighbours, finer = _face_neighbours(tree)
    rows = _minimal_edges(tree, sc, vid)
    return dict(lmax=lmax, vertex_coords=vcoords, leaf_corners=leaf_corners, vertex_cell=vertex_cell,
                passes=passes, neighbours=neighbours, finer=finer, rows=rows)


def _hanging_passes(tree, vcoords, leaf_corners, sc):
    """Hanging vertices grouped by the level of the leaf that constrains them:
    a list of ``(vertex ids, 4 cyclic source corners, is_face, leaf, face)``."""
    lmax, lv, co = tree.max_level, tree.levels, tree.coords
    off = tables.CORNER_OFFSETS
    nv = len(vcoords)
    # not a corner of some adjacent leaf: the coarsest such leaf constrains it
    best = np.full(nv, -1, np.int64)
    for d in off - 1:
        cov = tree._cover(lmax, vcoords + d)
        ok = cov >= 0
        leaf = np.where(ok, cov, 0)
        rel = vcoords - co[leaf] * sc[leaf][:, None]
        corner = np.all((rel == 0) | (rel == sc[leaf][:, None]), axis=1)
        cand = ok & ~corner
        better = cand & ((best < 0) | (lv[leaf] < lv[np.maximum(best, 0)]))
        best[better] = leaf[better]
    passes = []
    hang = np.nonzero(best >= 0)[0]
    if len(hang):
        D = best[hang]
        t2 = 2 * (vcoords[hang] - co[D] * sc[D][:, None]) // sc[D][:, None]  # 0, 1 (half) or 2
        half = t2 == 1
        nhalf = half.sum(1)
        exact = np.all((2 * (vcoords[hang] - co[D] * sc[D][:, None])) % sc[D][:, None] == 0)
        if np.any((nhalf < 1) | (nhalf > 2)) or not exact:
            raise RuntimeError("octree: a hanging vertex is not an edge midpoint or face centre "
                               "(the octree is not 2:1 balanced)")
        fixed_bits = np.zeros(len(hang), np.int64)
        for a in range(3):
            fixed_bits |= np.where(t2[:, a] == 2, 1 << a, 0)
        is_face = nhalf == 2
        # for face centres: the face of D they lie on (2 axis + side)
        normal = np.argmax(~half, axis=1)
        face = np.where(is_face, 2 * normal + (np.take_along_axis(t2, normal[:, None], 1)[:, 0] == 2), 0)
        # the half axes first (p, q), so faces list their corners cyclically
        axes = np.argsort(~half, axis=1, kind="stable")  # half axes first
        p_ax, q_ax = axes[:, 0], axes[:, 1]
        b0 = fixed_bits
        bp = 1 << p_ax
        bq = np.where(is_face, 1 << q_ax, 0)
        local = np.stack([b0, b0 | bp, b0 | bp | bq, b0 | bq], 1)  # edge: (c0, c1, c1, c0)
        src = np.take_along_axis(leaf_corners[D], local, axis=1)
        # edge entries: sources (a, b, b, a) average to (a + b) / 2
        for level in np.unique(lv[D]):
            sel = lv[D] == level
            passes.append((hang[sel], src[sel], is_face[sel], D[sel], face[sel]))
    return passes


def _face_neighbours(tree):
    """(L, 6) uint32: the leaf of the same level across each face (face
    ``2 axis + side``), _FINER where finer leaves are, _NONE otherwise; and
    (L, 6, 4): those finer leaves, by the corner of the face they touch."""
    lv, co = tree.levels, tree.coords
    off = tables.CORNER_OFFSETS
    neighbours = np.full((tree.n_leaves, 6), _NONE, np.uint32)
    finer = np.full((tree.n_leaves, 6, 4), _NONE, np.uint32)
    for a in range(3):
        for side in (0, 1):
            delta = np.zeros(3, np.int64)
            delta[a] = 1 if side else -1
            for level in np.unique(lv):
                ids = np.nonzero(lv == level)[0]
                f = tree._cover(int(level), co[ids] + delta)
                same = f >= 0
                same[same] = lv[f[same]] == level
                neighbours[ids[same], 2 * a + side] = f[same].astype(np.uint32)
                neighbours[ids[f == -2], 2 * a + side] = _FINER
                # the 4 finer leaves across the face, by the corner of the face they touch
                fin = ids[f == -2]
                for j, c in enumerate(tables.FACES[2 * a + side][2]):
                    cell = 2 * co[fin] + off[c]
                    cell[:, a] = 2 * co[fin, a] + (2 if side else -1)
                    g = tree._find(int(level) + 1, cell)
                    if np.any(g < 0):
                        raise RuntimeError("octree: a face borders leaves more than one level finer "
                                           "(the octree is not 2:1 balanced)")
                    finer[fin, 2 * a + side, j] = g
    return neighbours, finer


def _minimal_edges(tree, sc, vid):
    """The interior minimal edges, each once (from the first leaf of its own
    level around it): end vertices ``a`` (lower), ``b``, ``axis``, and per
    quadrant (counter-clockwise) the leaf and its vertex code (see
    :func:`_octree_vertex_table`)."""
    lv, co = tree.levels, tree.coords
    off = tables.CORNER_OFFSETS
    rows = {k: [] for k in ("a", "b", "axis", "leaf", "code")}
    for level in np.unique(lv):
        level = int(level)
        ids = np.nonzero(lv == level)[0]
        for e in range(12):
            a = int(tables.EDGE_AXIS[e])
            u, v = (a + 1) % 3, (a + 2) % 3
            ou, ov = (int(o) for o in tables.EDGE_UV_OFFSET[e])
            P = co[ids] + off[int(tables.EDGE_CORNERS[e, 0])]
            eu = np.zeros(3, np.int64)
            ev = np.zeros(3, np.int64)
            eu[u] = 1
            ev[v] = 1
            qleaf, qcode = [], []
            ok = np.ones(len(ids), bool)
            canon = np.full(len(ids), -1, np.int64)
            for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
                cov = tree._cover(level, P - du * eu - dv * ev)
                ok &= cov >= 0
                same = (cov >= 0) & (lv[np.maximum(cov, 0)] == level)
                canon = np.where((canon < 0) & same, du + 2 * dv, canon)
            emit = ok & (canon == ou + 2 * ov)
            sel = ids[emit]
            if len(sel) == 0:
                continue
            P = P[emit]
            for du, dv in _QUADRANTS:
                cell = P - du * eu - dv * ev
                cov = tree._cover(level, cell)
                D = cov
                k = (1 << (level - lv[D])).astype(np.int64)
                ru = P[:, u] - co[D, u] * k
                rv = P[:, v] - co[D, v] * k
                on_u = (ru == 0) | (ru == k)
                on_v = (rv == 0) | (rv == k)
                edge_code = _edge_index(a, (ru // np.maximum(k, 1)).clip(0, 1), (rv // np.maximum(k, 1)).clip(0, 1))
                # inside a face: normal n (u where on_u), other in-face axis w; the fine
                # edge's outer end lies on D's edge along w at a-offset sa
                n_ax = np.where(on_u, u, v)
                side = np.where(on_u, ru // np.maximum(k, 1), rv // np.maximum(k, 1)).clip(0, 1)
                w_ax = np.where(on_u, v, u)
                sa = (P[:, a] - co[D, a] * k).clip(0, 1)
                # edge along w: offsets for ((w+1)%3, (w+2)%3) from {n: side, a: sa}
                w1 = (w_ax + 1) % 3
                o1 = np.where(w1 == n_ax, side, sa)
                o2 = np.where(w1 == n_ax, sa, side)
                face_code = 12 + 12 * (2 * n_ax + side) + 4 * w_ax + o1 + 2 * o2
                code = np.where(on_u & on_v, edge_code, face_code)
                qleaf.append(D)
                qcode.append(code)
            rows["a"].append(vid(P * sc[sel][:, None]))
            rows["b"].append(vid((P + np.eye(3, dtype=np.int64)[a]) * sc[sel][:, None]))
            rows["axis"].append(np.full(len(sel), a))
            rows["leaf"].append(np.stack(qleaf, 1))
            rows["code"].append(np.stack(qcode, 1))
    if rows["a"]:
        return {k: np.concatenate(x) for k, x in rows.items()}
    return dict(a=np.zeros(0, np.int64), b=np.zeros(0, np.int64), axis=np.zeros(0, np.int64),
                leaf=np.zeros((0, 4), np.int64), code=np.zeros((0, 4), np.int64))


def _empty(n_features=0):
    return dict(vertices=mi.Point3f(), faces=mi.Vector3u(), l_dev=mi.Float(),
                features=[mi.Float() for _ in range(n_features)], n_dual=0)


def _extract(tree: Octree, inp: dict, training: bool, stats, grad_func=None, qef_reg_scale=1e-3,
             split="gamma") -> dict:
    T = device_tables()
    U, Float = mi.UInt32, mi.Float
    D = tree._dr
    ws = inp["weight_scale"]
    s_eff, p_eff = tree.constrained(inp["sdf"], inp["deform"])
    dr.eval(s_eff, p_eff)
    s_d = dr.detach(s_eff)
    cubes = SurfaceCubes(s_d, D["corners"])
    n_surf = cubes.n_surf
    if n_surf == 0 or D["rows"] is None:
        return _empty(inp["n_features"])
    surf, case, flag, face = cubes.surf, cubes.case, cubes.flag, cubes.face
    nb = U(_NONE)
    for f in range(6):
        nb = dr.select(face == f, dr.gather(U, D["nb"][f], surf), nb)
    # A flagged leaf inverts (uses its complement's table) where its ambiguous
    # face meets a flagged leaf of the same level, which inverts too (as on
    # the uniform grid). Where that face meets finer leaves, the face's
    # constrained centre is outside, and a finer leaf whose own ambiguous face
    # lies on it (at an outside corner of the coarse face) is flagged too,
    # both patches would span both segments: the coarse leaf then inverts
    # with the first such finer leaf ("chosen"), which joins the two inside
    # regions across its sub-face as the inverted coarse table does.
    invert = cubes.flagged_across(nb, nb < _FINER)
    toward_finer = flag & (nb == _FINER)
    # all four edge midpoints of that face inside: its centre was constrained
    # inside, joining them; the coarse leaf inverts and nothing is paired
    mids_in = mi.Bool(False)
    for f in range(6):
        ok = mi.Bool(True)
        for e in tables.FACES[f][3]:
            c0, c1 = (int(c) for c in tables.EDGE_CORNERS[e])
            ok &= (dr.gather(Float, s_d, dr.gather(U, D["corners"][c0], surf), toward_finer)
                   + dr.gather(Float, s_d, dr.gather(U, D["corners"][c1], surf), toward_finer)) < 0
        mids_in |= (face == f) & ok
    joined = toward_finer & mids_in
    invert |= joined
    toward_finer &= ~joined
    chosen_leaf = U(_NONE)
    chosen_j = U(0)
    for j in range(3, -1, -1):
        fl = dr.gather(U, D["finer"], (surf * 6 + face) * 4 + j, toward_finer)
        fcase = dr.gather(U, case, fl, toward_finer)
        # the finer leaf's ambiguous face is the opposite one (code 1 + (face ^ 1))
        hit = toward_finer & (dr.gather(U, T["amb"], fcase, toward_finer) == (face ^ 1) + 1)
        chosen_leaf = dr.select(hit, fl, chosen_leaf)
        chosen_j = dr.select(hit, U(j), chosen_j)
    paired = toward_finer & (chosen_leaf != _NONE)
    invert |= paired
    chosen = dr.zeros(U, tree.n_leaves)
    dr.scatter(chosen, U(1), chosen_leaf, paired)
    invert |= dr.gather(U, chosen, surf) == 1
    cubes.number(invert, unmapped=_NONE)
    case_r, vbase, leaf_to_surf = cubes.case_r, cubes.vbase, cubes.cube_to_surf
    alpha_s, beta_s, gamma_s = cubes.weights(inp)

    # dual vertices
    s_of, k_of = cubes.dual_slots()
    n_dual = dr.width(s_of)
    dleaf = dr.gather(U, surf, s_of)
    vids = [dr.gather(U, D["corners"][c], dleaf) for c in range(8)]
    pos = [_gather3(p_eff, i) for i in vids]
    inp_c = dict(inp, sdf=s_eff)
    if inp["n_features"]:
        inp_c["features"] = tree.constrained_features(inp["features"], inp["n_features"])
    cor = Corners(inp_c, vids, pos, s_of, alpha_s)
    verts, feats, l_dev, _, _ = dual_vertices(cor, dr.gather(U, case_r, s_of), k_of, s_of, beta_s, inp,
                                              grad_func, qef_reg_scale)
    dr.eval(verts, l_dev)

    # faces from sign-changing minimal edges
    R = D["rows"]
    sa = dr.gather(Float, s_d, R["a"]) < 0
    sb = dr.gather(Float, s_d, R["b"]) < 0
    # A leaf around a sign-changing minimal edge is a surface leaf by the
    # constraints; a row where that fails (float underflow of a constrained
    # value to -0) is dropped rather than read out of bounds.
    ok = sa != sb
    for i in range(4):
        ok &= dr.gather(U, leaf_to_surf, R["leaf"][i]) != _NONE
    rows = dr.compress(ok)
    n_quads = dr.width(rows)
    if stats is not None:
        stats.update(surface_leaves=n_surf, dual_vertices=n_dual, quads=n_quads)
    if n_quads == 0:
        out = _empty(inp["n_features"])
        out.update(n_dual=n_dual)
        return out
    flip = ~dr.gather(mi.Bool, sa, rows)
    axis = dr.gather(U, R["axis"], rows)
    table, paired_table = _oct_table()
    # the vertex of a paired coarse leaf for fine crossings inside its paired face
    in_face = dr.select(paired, vbase + dr.gather(U, paired_table, (case_r * 6 + face) * 4 + chosen_j), _NONE)
    in_face_code = 12 + 12 * face
    qv, qs = [], []
    for i in range(4):
        leaf = dr.gather(U, R["leaf"][i], rows)
        sq = dr.gather(U, leaf_to_surf, leaf)
        code = dr.gather(U, R["code"][i], rows)
        t = dr.gather(U, case_r, sq)
        vq = dr.gather(U, vbase, sq) + dr.gather(U, table, t * 84 + code)
        fc = dr.gather(U, in_face_code, sq)
        override = dr.gather(U, in_face, sq)
        use = (override != _NONE) & (code >= fc) & (code < fc + 12)
        qv.append(dr.select(use, override, vq))
        qs.append(sq)
    R4, g_main, g_anti = orient_quads(qv, qs, flip, verts, gamma_s, ws, grad_func)
    tie_anti = flip ^ (axis == 1)
    if split == "angle" and not training:
        g_main, g_anti = angle_split_scores(verts, R4)
    return triangulate(verts, feats, l_dev, R4, g_main, g_anti, tie_anti, training, n_dual,
                       drop_degenerate=True)
