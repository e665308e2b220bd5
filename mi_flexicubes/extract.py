r"""FlexiCubes surface extraction on a regular grid, as whole-array Dr.Jit code.

This module is a pure function of flat arrays (:func:`extract_surface`); the
user-facing checks and layouts live in :mod:`mi_flexicubes.flexicubes`.

Pipeline (``N`` grid cubes, ``S`` surface cubes, ``V`` dual vertices, ``Q`` quads)
-----------------------------------------------------------------------------
1. *Dense pass* (``N`` lanes): the sign configuration of every cube,
   ``case = sum_c [s_c < 0] 2^c`` (8 gathers of the SDF), and
   ``dr.compress`` of the cubes with ``0 < case < 255``. Nothing else touches
   all cubes; one scatter writes a cube -> surface-cube map for the ``S`` cubes.
2. *Ambiguity* (``S`` lanes): a flagged configuration (C16/C19, see
   :mod:`mi_flexicubes.tables`) whose neighbour across its ambiguous face is
   flagged too is replaced by its complement ``255 - case``. Steps 1-2 are
   :class:`SurfaceCubes`, which the octree's leaves use as well.
3. *Dual vertices* (``V`` lanes, numbered by an exclusive prefix sum of the
   per-cube counts in cube order). Dual vertex ``v`` of cube ``q`` owns edges
   ``E_v``; with activated weights :math:`\alpha` (corners), :math:`\beta`
   (edges) and deformed corner positions :math:`x`,

   .. math::
       u_e = \frac{s_1 \alpha_1 x_0 - s_0 \alpha_0 x_1}{s_1 \alpha_1 - s_0 \alpha_0},
       \qquad v = \frac{\sum_{e \in E_v} \beta_e u_e}{\sum_{e \in E_v} \beta_e}
   (paper eq. 2-3), and the regulariser (eq. 8) with the unweighted crossings
   :math:`z_e`, :math:`d_e = \lVert z_e - v \rVert`:
   :math:`L_{dev}(v) = \frac{1}{|E_v|}\sum_e |d_e - \bar d|`.
   Features are interpolated exactly like positions.
4. *Quads* (``Q`` lanes): every interior sign-change edge is found once, from
   the surface cube at its lower corner, and connects the dual vertices that
   own it in its four cubes, ordered counter-clockwise about the edge axis and
   reversed when the edge's lower end is outside, so normals point to s >= 0.
5. *Triangles*: inference splits along the diagonal with the larger product of
   the cubes' :math:`\gamma`; training adds the vertex
   :math:`c = (\gamma_{02} (v_0 + v_2)/2 + \gamma_{13} (v_1 + v_3)/2) /
   (\gamma_{02} + \gamma_{13})` and 4 triangles (paper eq. 4).

Inside means ``s < 0`` everywhere: for the case bits, the sign-change test and
the orientation, so exact zeros count as outside consistently.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import tables
from .kernels import compact, gather_var, per_variant, sel3

@per_variant
def device_tables():
    """The derived tables (:mod:`.tables`) as Dr.Jit arrays of the current
    variant: ``vert`` (packed dual vertex per edge and case), ``sc``
    (sign-change edge masks), ``nv`` (dual vertices per case) and ``amb``
    (the C16/C19 ambiguity code: 0, or 1 + 2 axis + side)."""
    amb = np.zeros(256, np.uint32)
    for c in np.nonzero(tables.AMBIGUOUS_FLAG)[0]:
        axis = int(np.nonzero(tables.AMBIGUOUS_DIRECTION[c])[0][0])
        side = int(tables.AMBIGUOUS_DIRECTION[c, axis] > 0)
        amb[c] = 1 + 2 * axis + side
    return dict(vert=mi.UInt32(tables.packed_edge_vertex()), sc=mi.UInt32(tables.sign_change_mask()),
                nv=mi.UInt32(tables.NUM_VERTICES.astype(np.uint32)), amb=mi.UInt32(amb))


def _cube_coords(grid, cube):
    rx, ry, _ = grid.res
    ix = cube % rx
    t = cube // rx
    return ix, t % ry, t // ry


def cube_corner0(grid, cube):
    """``(ix, iy, iz, v0)``: the coordinates of cube ``cube`` and the index of
    its corner 0, ``v0 = cube + iy + (rx + ry + 1) iz`` (see :mod:`.grid`)."""
    rx, ry, _ = grid.res
    ix, iy, iz = _cube_coords(grid, cube)
    return ix, iy, iz, cube + iy + (rx + ry + 1) * iz


def vertex_coords(grid, vid):
    """``(ix, iy, iz)`` of grid vertex ``vid``."""
    nx, ny = grid.res[0] + 1, grid.res[1] + 1
    ix = vid % nx
    t = vid // nx
    return ix, t % ny, t // ny


class SurfaceCubes:
    r"""The surface cubes of one extraction and the numbering of their dual
    vertices (steps 1-2 of the pipeline), for any complex of cubes: the
    uniform grid (:func:`extract_surface`) and the octree's leaves
    (:mod:`mi_flexicubes.octree`), which differ only in how a cube finds its
    corners and its neighbour across a face.

    ``SurfaceCubes(sdf, corners)`` (``sdf``: detached Float per vertex;
    ``corners``: the 8 corner vertex ids of every cube, UInt32 arrays of
    width N in the order of :data:`tables.CORNER_OFFSETS`):

    * ``case`` (N): :math:`\sum_c [s_c < 0]\, 2^c` (8 gathers);
    * ``surf`` (S): the cubes with ``0 < case < 255`` (``dr.compress``), and
      per surface cube ``case_s``, ``flag`` (a C16/C19 configuration) and
      ``face`` (``2 axis + side`` of its ambiguous face; 0 where not flagged);
      with no surface cube (``n_surf == 0``) only ``case``, ``surf`` and
      ``n_surf`` are set.

    Then :meth:`flagged_across` (the complement rule), :meth:`number` (the
    configuration used, vertex counts, their prefix sum, the cube map),
    :meth:`dual_slots` and :meth:`weights`.
    """

    def __init__(self, sdf, corners):
        UInt32 = mi.UInt32
        case = UInt32(0)
        for c in range(8):
            case |= dr.select(dr.gather(mi.Float, sdf, corners[c]) < 0, UInt32(1 << c), UInt32(0))
        dr.eval(case)
        self.n_cubes = dr.width(case)
        self.case = case
        self.surf = dr.compress((case != 0) & (case != 255))
        self.n_surf = dr.width(self.surf)
        if self.n_surf == 0:
            return
        self.case_s = dr.gather(UInt32, case, self.surf)
        amb = dr.gather(UInt32, device_tables()["amb"], self.case_s)
        self.flag = amb != 0
        self.face = dr.select(self.flag, amb - 1, 0)

    def flagged_across(self, neighbour, exists):
        """Bool (S): flagged cubes whose neighbour ``neighbour`` (cube index, S)
        across their ambiguous face exists (``exists``) and is flagged too;
        both use their complement ``255 - case`` (paper section 4.2)."""
        active = self.flag & exists
        ncase = dr.gather(mi.UInt32, self.case, neighbour, active)
        return active & (dr.gather(mi.UInt32, device_tables()["amb"], ncase, active) != 0)

    def number(self, invert, unmapped=None):
        """Fix the configurations: ``invert`` (Bool, S) the cubes that use
        their complement. Sets ``invert``, ``case_r = 255 - case_s`` there,
        ``nv`` (dual vertices per surface cube), ``vbase`` (their exclusive
        prefix sum: the first dual vertex of each) and ``cube_to_surf`` (N:
        each surface cube's index, one scatter; other entries ``unmapped``,
        left unwritten where None). Releases ``case`` (as large as the
        complex) before the map is written: read it first."""
        UInt32 = mi.UInt32
        self.invert = invert
        self.case_r = dr.select(invert, 255 - self.case_s, self.case_s)
        self.nv = dr.gather(UInt32, device_tables()["nv"], self.case_r)
        self.vbase = dr.prefix_sum(self.nv)
        dr.eval(self.case_s, self.case_r, self.nv, self.vbase)
        self.case = None
        if unmapped is None:
            self.cube_to_surf = dr.empty(UInt32, self.n_cubes)
        else:
            self.cube_to_surf = dr.full(UInt32, unmapped, self.n_cubes)
        dr.scatter(self.cube_to_surf, dr.arange(UInt32, self.n_surf), self.surf)

    def dual_slots(self):
        """``(s_of, k_of)`` per dual vertex (V lanes, in :attr:`vbase`'s
        order): its surface cube and which of the cube's vertices it is (the
        slots ``4 s + k``, ``k < nv``, compressed)."""
        slot = dr.arange(mi.UInt32, 4 * self.n_surf)
        dv = dr.compress((slot & 3) < dr.gather(mi.UInt32, self.nv, slot >> 2))
        return dv >> 2, dv & 3

    def weights(self, inp):
        """``(alpha_s, beta_s, gamma_s)``: the raw weights of ``inp`` copied
        per surface cube (:func:`.kernels.compact`; None stays None)."""
        return tuple(compact(inp[name], k, self.surf) for name, k in (("alpha", 8), ("beta", 12), ("gamma", 1)))


def _activate_weight(x, weight_scale):
    return dr.tanh(x) * weight_scale + 1.0


def _activate_gamma(x, weight_scale):
    return dr.rcp(1.0 + dr.exp(-x)) * weight_scale + (1.0 - weight_scale) * 0.5


def _safe_norm(v):
    return dr.sqrt(dr.squared_norm(v) + 1e-30)


def grid_position(grid, deform, ix, iy, iz, vid):
    """Deformed position of grid vertex ``vid`` = (ix, iy, iz) (UInt32 or Float
    coordinates): ``bbox_min + (i, j, k) cell + tanh(deform) cell / 2``."""
    lo = [float(x) for x in grid.bbox_min]
    cell = [float(x) for x in grid.cell]
    coords = []
    for a, c in enumerate((ix, iy, iz)):
        x = lo[a] + mi.Float(c) * cell[a]
        if deform is not None:
            x = x + dr.tanh(dr.gather(mi.Float, deform, vid * 3 + a)) * (0.5 * cell[a])
        coords.append(x)
    return mi.Point3f(*coords)


class Corners:
    """SDF, position, weight and features at the 8 corners of one cube per lane.

    ``vids``: the 8 corner vertex ids (UInt32 per lane); ``pos``: their 8
    positions; ``alpha_s``/``surf_index``: the per-surface-cube raw corner
    weights and each lane's surface cube (or None)."""

    def __init__(self, inp, vids, pos, surf_index, alpha_s):
        self.s, self.p, self.alpha, self.f = [], [], [], []
        nf = inp["n_features"]
        for c in range(8):
            vid = vids[c]
            self.s.append(dr.gather(mi.Float, inp["sdf"], vid))
            self.p.append(pos[c])
            if alpha_s is not None:
                self.alpha.append(_activate_weight(
                    gather_var(mi.Float, alpha_s, surf_index * 8 + c), inp["weight_scale"]))
            else:
                self.alpha.append(None)
            self.f.append([dr.gather(mi.Float, inp["features"], vid * nf + ch) for ch in range(nf)])

    @classmethod
    def of_grid(cls, grid, inp, cube, surf_index, alpha_s):
        """The corners of cube ``cube`` of a regular grid."""
        ix, iy, iz, v0 = cube_corner0(grid, cube)
        sx, sy, sz = grid.vertex_strides
        vids, pos = [], []
        for c in range(8):
            ox, oy, oz = (int(o) for o in tables.CORNER_OFFSETS[c])
            vid = v0 + (ox * sx + oy * sy + oz * sz)
            vids.append(vid)
            pos.append(grid_position(grid, inp["deform"], ix + ox, iy + oy, iz + oz, vid))
        return cls(inp, vids, pos, surf_index, alpha_s)


def dual_vertices(cor, dcase, k_of, s_of, beta_s, inp, grad_func=None, qef_reg_scale=1e-3):
    r"""Positions, features and L_dev of dual vertices (one per lane).

    Args:
        cor: :class:`Corners` of each lane's cube.
        dcase: the configuration whose table the cube uses; ``k_of``: which of
            its dual vertices the lane is; ``s_of``: its surface-cube index
            (for ``beta_s``, the per-surface-cube raw edge weights, or None).

    Returns:
        ``(verts, feats, l_dev, owned, zcross)``: Point3f, list of C Floats,
        Float, and per edge the ownership mask and unweighted crossing.
    """
    T = device_tables()
    Float = mi.Float
    nf, ws = inp["n_features"], inp["weight_scale"]
    vt = dr.gather(mi.UInt32, T["vert"], dcase)
    scm = dr.gather(mi.UInt32, T["sc"], dcase)
    wsum = Float(0)
    psum = mi.Vector3f(0)
    fsum = [Float(0) for _ in range(nf)]
    count = Float(0)
    owned, zcross = [], []
    for e in range(12):
        c0, c1 = (int(c) for c in tables.EDGE_CORNERS[e])
        act = (((scm >> e) & 1) == 1) & (((vt >> (2 * e)) & 3) == k_of)
        s0, s1 = cor.s[c0], cor.s[c1]
        w0 = s0 if cor.alpha[c0] is None else s0 * cor.alpha[c0]
        w1 = s1 if cor.alpha[c1] is None else s1 * cor.alpha[c1]
        den = dr.select(act, w1 - w0, 1.0)
        u = (cor.p[c0] * w1 - cor.p[c1] * w0) / den
        if beta_s is not None:
            b = _activate_weight(gather_var(Float, beta_s, s_of * 12 + e, act), ws)
        else:
            b = Float(1)
        b = dr.select(act, b, 0.0)
        wsum += b
        psum += b * dr.select(act, u, 0.0)
        for ch in range(nf):
            fu = (cor.f[c0][ch] * w1 - cor.f[c1][ch] * w0) / den
            fsum[ch] += b * dr.select(act, fu, 0.0)
        zden = dr.select(act, s1 - s0, 1.0)
        z = (cor.p[c0] * s1 - cor.p[c1] * s0) / zden
        count += dr.select(act, 1.0, 0.0)
        owned.append(act)
        zcross.append(z)
    wsum = dr.select(wsum > 0, wsum, 1.0)
    verts = psum / wsum
    feats = [f / wsum for f in fsum]
    if grad_func is not None:
        from .qef import qef_vertices

        verts = qef_vertices(verts, zcross, owned, grad_func, qef_reg_scale)
    dist = [_safe_norm(z - verts) for z in zcross]
    mean = sum(dr.select(a, d, 0.0) for a, d in zip(owned, dist)) / count
    l_dev = sum(dr.select(a, dr.abs(d - mean), 0.0) for a, d in zip(owned, dist)) / count
    return verts, feats, l_dev, owned, zcross


class _Timer:
    """Phase timings for benchmarks: syncs the device at each mark (only when asked)."""

    def __init__(self, out):
        import time

        self.out, self.clock = out, time.perf_counter
        self.last = self.clock() if out is not None else None

    def mark(self, name, *arrays):
        if self.out is None:
            return
        dr.eval(*arrays)
        dr.sync_thread()
        now = self.clock()
        self.out[name] = self.out.get(name, 0.0) + now - self.last
        self.last = now


def _empty(n_features):
    return dict(vertices=mi.Point3f(), faces=mi.Vector3u(), l_dev=mi.Float(),
                features=[mi.Float() for _ in range(n_features)], n_dual=0)


def extract_surface(grid, inp: dict, *, training: bool = False, grad_func=None,
                    qef_reg_scale: float = 1e-3, stats: dict | None = None,
                    timings: dict | None = None, keep: dict | None = None,
                    apex_split: bool = False, split: str = "gamma") -> dict:
    """Extract the FlexiCubes mesh.

    Args:
        grid: a :class:`mi_flexicubes.grid.Grid`.
        inp: flat ``mi.Float`` arrays (or None) ``sdf`` (N_v), ``alpha``
            (8 N_c), ``beta`` (12 N_c), ``gamma`` (N_c), ``deform`` (3 N_v),
            ``features`` (C N_v) with ``n_features`` = C, and ``weight_scale``.
        training: 4 triangles per quad around the gamma-weighted midpoint.
        grad_func: SDF gradient for QEF placement (see :mod:`mi_flexicubes.qef`).
        stats: if a dict, receives the counts S, V, Q of the extraction.
        timings: if a dict, receives seconds per phase (``dense``: the pass
            over all cubes; ``surface``: ambiguity and the cube map;
            ``vertices``; ``quads``: quads and triangles). Syncs the device
            between phases, so only for measurements.
        keep: if a dict, receives the intermediate arrays that the
            tetrahedral mesh builds on (:mod:`mi_flexicubes.tetmesh`).
        apex_split: split a quad along the diagonal that keeps both tets of
            its pyramid (to the inside end of its edge) positive where only
            one does; in training the quad's midpoint moves onto that
            diagonal (for tetrahedral output).
        split: at inference, how each quad's diagonal is chosen: ``"gamma"``
            (the paper's: the larger product of the cells' gamma, or the
            QEF scores with ``grad_func``) or ``"angle"`` (the diagonal whose
            two triangles have the larger smallest angle,
            :func:`angle_split_scores`). Training ignores it.

    Returns:
        dict with ``vertices`` (Point3f), ``faces`` (Vector3u), ``l_dev``
        (Float, one per dual vertex), ``features`` (list of C Floats, one
        per output vertex) and ``n_dual`` (V).
    """
    T = device_tables()
    UInt32 = mi.UInt32
    nf = inp["n_features"]
    ws = inp["weight_scale"]
    rx, ry, rz = grid.res
    sx, sy, sz = grid.vertex_strides
    n_cubes = grid.n_cubes
    timer = _Timer(timings)

    # 1. Dense pass: the configuration of every cube, then the surface cubes.
    v0 = cube_corner0(grid, dr.arange(UInt32, n_cubes))[3]
    corners = [v0 + sum(int(o) * st for o, st in zip(tables.CORNER_OFFSETS[c], (sx, sy, sz)))
               for c in range(8)]
    cubes = SurfaceCubes(dr.detach(inp["sdf"]), corners)
    n_surf = cubes.n_surf
    timer.mark("dense")
    if n_surf == 0:
        return _empty(nf)

    # 2. Ambiguous faces shared by two flagged cubes: invert both.
    surf, case_s = cubes.surf, cubes.case_s
    sx_, sy_, sz_ = _cube_coords(grid, surf)
    axis, side = cubes.face >> 1, cubes.face & 1
    coord = sel3(axis, sx_, sy_, sz_)
    extent = sel3(axis, UInt32(rx), UInt32(ry), UInt32(rz))
    cstride = sel3(axis, UInt32(1), UInt32(rx), UInt32(rx * ry))
    in_range = dr.select(side == 1, coord + 1 < extent, coord >= 1)
    neighbour = dr.select(side == 1, surf + cstride, surf - cstride)
    if keep is not None:
        keep.update(case=cubes.case)
    cubes.number(cubes.flagged_across(neighbour, in_range))
    case_r, vbase, cube_to_surf = cubes.case_r, cubes.vbase, cubes.cube_to_surf
    if keep is not None:
        keep.update(surf=surf, case_s=case_s, case_r=case_r, invert=cubes.invert, vbase=vbase,
                    cube_to_surf=cube_to_surf)
    # per-surface-cube copies of the weights (gradients written densely in one pass)
    alpha_s, beta_s, gamma_s = cubes.weights(inp)
    timer.mark("surface", cube_to_surf)

    # 3. Dual vertices: slot 4 s + k for dual vertex k of surface cube s.
    s_of, k_of = cubes.dual_slots()
    n_dual = dr.width(s_of)
    dcube = dr.gather(UInt32, surf, s_of)
    dcase = dr.gather(UInt32, case_r, s_of)
    cor = Corners.of_grid(grid, inp, dcube, s_of, alpha_s)
    verts, feats, l_dev, _, _ = dual_vertices(cor, dcase, k_of, s_of, beta_s, inp, grad_func, qef_reg_scale)
    dr.eval(verts, l_dev, *feats)
    timer.mark("vertices")
    if keep is not None:
        keep.update(verts=verts, n_dual=n_dual)

    # 4. Quads: the interior sign-change edge at each surface cube's lower corner.
    qslot = dr.arange(UInt32, 3 * n_surf)
    qs = qslot // 3
    qa = qslot - 3 * qs
    qcase = dr.gather(UInt32, case_s, qs)
    qscm = dr.gather(UInt32, T["sc"], qcase)
    qx, qy, qz = (dr.gather(UInt32, c, qs) for c in (sx_, sy_, sz_))
    cu = sel3(qa, qy, qz, qx)
    cv = sel3(qa, qz, qx, qy)
    has_quad = (((qscm >> (4 * qa)) & 1) == 1) & (cu >= 1) & (cv >= 1)
    quad = dr.compress(has_quad)
    n_quads = dr.width(quad)
    if stats is not None:
        stats.update(surface_cubes=n_surf, dual_vertices=n_dual, quads=n_quads)
    if n_quads == 0:
        out = _empty(nf)
        out.update(n_dual=n_dual)
        return out
    s2 = quad // 3
    a2 = quad - 3 * s2
    cube2 = dr.gather(UInt32, surf, s2)
    lower_inside = (dr.gather(UInt32, case_s, s2) & 1) == 1
    flip = ~lower_inside
    su = sel3(a2, UInt32(rx), UInt32(rx * ry), UInt32(1))
    sv = sel3(a2, UInt32(rx * ry), UInt32(1), UInt32(rx))
    # Counter-clockwise about +a: cubes at (du, dv) = (-1,-1), (0,-1), (0,0), (-1,0).
    qcubes = [cube2 - su - sv, cube2 - sv, cube2, cube2 - su]
    local = [3, 2, 0, 1]
    qv, qs = [], []
    for i in range(4):
        sq = s2 if i == 2 else dr.gather(UInt32, cube_to_surf, qcubes[i])
        cq = dr.gather(UInt32, case_r, sq)
        shift = 2 * (4 * a2 + local[i])
        qv.append(dr.gather(UInt32, vbase, sq) + ((dr.gather(UInt32, T["vert"], cq) >> shift) & 3))
        qs.append(sq)
    (r0, r1, r2, r3), g_main, g_anti = orient_quads(qv, qs, flip, verts, gamma_s, ws, grad_func)
    # On a tie take the diagonal kaolin takes, so both give the same mesh.
    tie_anti = flip ^ (a2 == 1)
    if split == "angle" and not training:
        g_main, g_anti = angle_split_scores(verts, (r0, r1, r2, r3))
    if apex_split:
        # For a tetrahedral mesh: the quad's two triangles and the inside end
        # of its edge form the pyramid's tets; where only one diagonal gives
        # both a positive volume, take it (it decides the surface split too;
        # in training the midpoint then sits on that diagonal, so the 4
        # triangles around it subdivide the 2 and their tets stay positive).
        v0 = cube_corner0(grid, cube2)[3]
        step = sel3(a2, UInt32(sx), UInt32(sy), UInt32(sz))
        apex_v = dr.select(lower_inside, v0, v0 + step)
        apex = grid_position(grid, inp["deform"], *vertex_coords(grid, apex_v), apex_v)
        P = [dr.gather(mi.Point3f, dr.detach(verts), r) for r in (r0, r1, r2, r3)]
        apex = dr.detach(apex)

        def vol(a, b, c):  # 6 x the volume of tet (a, c, b, apex): positive when apex is inside
            return dr.dot(c - a, dr.cross(b - a, apex - a))

        ok_main = (vol(P[0], P[1], P[2]) > 0) & (vol(P[0], P[2], P[3]) > 0)
        ok_anti = (vol(P[0], P[1], P[3]) > 0) & (vol(P[1], P[2], P[3]) > 0)
        only_main, only_anti = ok_main & ~ok_anti, ok_anti & ~ok_main
        g_main = dr.select(only_main, 1.0, dr.select(only_anti, 0.0, g_main))
        g_anti = dr.select(only_anti, 1.0, dr.select(only_main, 0.0, g_anti))
    if keep is not None:
        keep.update(quad_surf=s2, quad_axis=a2, quad_lower_inside=lower_inside, quad_r=(r0, r1, r2, r3))

    return triangulate(verts, feats, l_dev, (r0, r1, r2, r3), g_main, g_anti, tie_anti, training,
                       n_dual, keep=keep, timer=timer)


def orient_quads(qv, qs, flip, verts, gamma_s, weight_scale, grad_func):
    """Quads from the dual vertices ``qv`` of the 4 cells around each edge
    (counter-clockwise about it; ``qs`` their surface-cell indices), reversed
    where ``flip`` (the edge's lower end outside), and the weights of their two
    diagonals: QEF split scores with ``grad_func``, else the products of the
    cells' activated gamma (1 without gamma).

    Returns ``((r0, r1, r2, r3), g_main, g_anti)``."""
    r0, r2 = qv[0], qv[2]
    r1 = dr.select(flip, qv[3], qv[1])
    r3 = dr.select(flip, qv[1], qv[3])
    R4 = (r0, r1, r2, r3)
    if grad_func is not None:
        return (R4, *qef_split_scores(verts, R4, grad_func))
    if gamma_s is None:
        return R4, mi.Float(1), mi.Float(1)
    g = [_activate_gamma(gather_var(mi.Float, gamma_s, sq), weight_scale) for sq in qs]
    return R4, g[0] * g[2], g[1] * g[3]


SPLITS = ("gamma", "angle")


def angle_split_scores(verts, R4):
    r"""``(g_main, g_anti)`` for the ``"angle"`` split: each diagonal's score
    is the smallest angle of its two triangles, as :math:`1 - \max \cos`
    over their six corners (the angle falls as its cosine rises), so that
    :func:`triangulate` takes the diagonal with the better worst triangle. A
    degenerate corner (an edge of length zero) counts as an angle of zero."""
    P = [dr.gather(mi.Point3f, dr.detach(verts), r) for r in R4]

    def cos(a, b, c):  # cosine of the angle at a in triangle (a, b, c)
        u, w = b - a, c - a
        nu, nw = dr.norm(u), dr.norm(w)
        ok = (nu > 0) & (nw > 0)
        return dr.select(ok, dr.dot(u, w) / dr.select(ok, nu * nw, 1.0), 1.0)

    def worst(a, b, c):
        return dr.maximum(dr.maximum(cos(a, b, c), cos(b, c, a)), cos(c, a, b))

    main = dr.maximum(worst(P[0], P[1], P[2]), worst(P[0], P[2], P[3]))
    anti = dr.maximum(worst(P[0], P[1], P[3]), worst(P[1], P[2], P[3]))
    return 1.0 - main, 1.0 - anti


def qef_split_scores(verts, R4, grad_func):
    """``(g_main, g_anti)`` for QEF placement: how well each diagonal's two
    triangles face along the SDF gradient (:func:`mi_flexicubes.qef.split_scores`);
    where both do equally well (flat regions), kaolin's rule: the diagonal
    whose end gradients agree best."""
    from .qef import split_scores, vertex_normals

    dr.eval(*R4)
    f_main, f_anti = split_scores([dr.gather(mi.Point3f, verts, r) for r in R4], grad_func)
    nrm = vertex_normals(verts, grad_func)
    n = [dr.gather(mi.Vector3f, nrm, r) for r in R4]
    tie = dr.abs(f_main - f_anti) < 1e-3
    return dr.select(tie, dr.dot(n[0], n[2]), f_main), dr.select(tie, dr.dot(n[1], n[3]), f_anti)


def _drop_degenerate(faces):
    """Faces with three distinct vertices (a quad of the octree may repeat one)."""
    ok = (faces.x != faces.y) & (faces.y != faces.z) & (faces.z != faces.x)
    keep = dr.compress(ok)
    return mi.Vector3u(*[dr.gather(mi.UInt32, c, keep) for c in (faces.x, faces.y, faces.z)])


def triangulate(verts, feats, l_dev, R4, g_main, g_anti, tie_anti, training, n_dual, *,
                keep=None, timer=None, drop_degenerate=False):
    r"""Triangles of quads ``R4 = (r0, r1, r2, r3)`` (dual vertex ids, counter-clockwise).

    Inference: two triangles along the diagonal r0-r2 where ``g_main >
    g_anti`` (ties: r1-r3 where ``tie_anti``); training: the midpoint
    :math:`c = (g_{main} (v_0 + v_2)/2 + g_{anti} (v_1 + v_3)/2) / (g_{main} + g_{anti})`
    appended after the ``n_dual`` dual vertices, and 4 triangles around it.
    ``drop_degenerate`` removes triangles with a repeated vertex.
    """
    UInt32, Float = mi.UInt32, mi.Float
    timer = timer if timer is not None else _Timer(None)
    nf = len(feats)
    r0, r1, r2, r3 = R4
    n_quads = dr.width(r0)
    finish = _drop_degenerate if drop_degenerate else (lambda f: f)
    if not training:
        use_main = (dr.detach(g_main) > dr.detach(g_anti)) | (
            (dr.detach(g_main) == dr.detach(g_anti)) & ~tie_anti)
        dr.eval(r0, r1, r2, r3, use_main)
        if keep is not None:
            keep.update(quad_use_main=use_main)
        fid = dr.arange(UInt32, 2 * n_quads)
        q = fid >> 1
        second = (fid & 1) == 1
        R = [dr.gather(UInt32, r, q) for r in (r0, r1, r2, r3)]
        m = dr.gather(mi.Bool, use_main, q)
        # main diagonal r0-r2: (r0 r1 r2), (r0 r2 r3); other: (r0 r1 r3), (r1 r2 r3)
        f0 = dr.select(second, dr.select(m, R[0], R[1]), R[0])
        f1 = dr.select(second, R[2], R[1])
        f2 = dr.select(second, R[3], dr.select(m, R[2], R[3]))
        faces = finish(mi.Vector3u(f0, f1, f2))
        timer.mark("quads", faces)
        return dict(vertices=verts, faces=faces, l_dev=l_dev, features=feats, n_dual=n_dual)

    # Training: a gamma-weighted midpoint per quad and 4 triangles around it.
    wsum_q = g_main + g_anti + 1e-8
    p = [gather_var(mi.Point3f, verts, r) for r in (r0, r1, r2, r3)]
    center = ((p[0] + p[2]) * (0.5 * g_main) + (p[1] + p[3]) * (0.5 * g_anti)) / wsum_q
    fc = []
    for ch in range(nf):
        fq = [gather_var(Float, feats[ch], r) for r in (r0, r1, r2, r3)]
        fc.append(((fq[0] + fq[2]) * (0.5 * g_main) + (fq[1] + fq[3]) * (0.5 * g_anti)) / wsum_q)
    dr.eval(r0, r1, r2, r3, center, *fc)
    n_out = n_dual + n_quads
    # counts enter the kernels as opaque values: a literal would compile new
    # kernels for every new mesh size during an optimisation
    nd = dr.opaque(UInt32, n_dual)
    idx = dr.arange(UInt32, n_out)
    is_dual = idx < nd
    qi = idx - nd
    vertices = gather_var(mi.Point3f, verts, idx, is_dual) + gather_var(mi.Point3f, center, qi, ~is_dual)
    features = [gather_var(Float, feats[ch], idx, is_dual) + gather_var(Float, fc[ch], qi, ~is_dual)
                for ch in range(nf)]
    fid = dr.arange(UInt32, 4 * n_quads)
    q = fid >> 2
    j = fid & 3
    R = [dr.gather(UInt32, r, q) for r in (r0, r1, r2, r3)]
    a_ = dr.select(j == 0, R[0], dr.select(j == 1, R[1], dr.select(j == 2, R[2], R[3])))
    b_ = dr.select(j == 0, R[1], dr.select(j == 1, R[2], dr.select(j == 2, R[3], R[0])))
    faces = finish(mi.Vector3u(a_, b_, nd + q))
    timer.mark("quads", faces, vertices)
    return dict(vertices=vertices, faces=faces, l_dev=l_dev, features=features, n_dual=n_dual)
