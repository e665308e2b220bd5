r"""Repairing tets that deformation inverted (:meth:`FlexiCubesTetMesh.untangle`).

A FlexiCubes tet mesh is conforming and bounded by the extracted surface by
construction, and its signed volumes add up to the volume the surface
encloses. Grid deformation can still invert tets: an inside grid vertex or
an inside cube's centre moved past the surface, or a cell folded, cannot be
used with positive volume. The local operations of tet mesh improvement
(smoothing, vertex placement, topological flips, vertex insertion) repair
them without touching the surface (its vertices and triangles stay exactly
as extracted), in rounds, on the tets around the inverted ones:

* smoothing: a tet's volume is linear in each of its vertices,
  :math:`6V = (b - a) \cdot ((c - a) \times (d - a))`, with gradient
  :math:`\nabla_b 6V = (c - a) \times (d - a)` (and cyclically,
  :math:`\nabla_a = -\sum` of the others). Interior vertices of inverted
  tets and their neighbours take normalised ascent steps on
  :math:`\sum_t \max(0, \tau - V_t)`, each kept within ``max_move`` of where
  it started (Dr.Jit);
* vertex placement: each interior vertex of a tet still inverted goes, its
  neighbours fixed, to the point furthest inside the planes of its star's
  opposite faces within the same distance of its start (a linear programme
  per vertex, after Freitag and Plassmann), unless that inverts more tets;
* edge removal: an interior edge :math:`(e_0, e_1)` of an inverted tet whose
  star is the 3 or 4 tets :math:`(e_0, e_1, r_i, r_{i+1})` around a ring
  :math:`r` is replaced by :math:`(e_0, t)` and :math:`(e_1, \bar t)` over the
  triangles :math:`t` of a triangulation of the ring (the 3-2 and 4-4 flips)
  where that raises the star's smallest volume, and only where the new
  triangle (3-2) or diagonal (4-4) is not already in the mesh;
* edge splits, in a round where no flip applies: the longest interior edge
  of each inverted tet gets a new interior vertex at its midpoint; every tet
  around the edge becomes two.

Each operation replaces a set of tets by others with the same boundary, so
the mesh stays conforming and its total signed volume is unchanged. If every
tet is then positive, the mesh is a valid tetrahedralisation of the inside:
every inside point is covered by tets whose signed volumes add up to the
enclosed volume, hence exactly once. Where the extracted surface itself
intersects itself no such mesh exists, and tets there stay inverted.

The topological passes work on whole numpy arrays (the tets around the
inverted ones), the placement solves one small programme per vertex of an
inverted tet (scipy's HiGHS); the repair runs once per mesh, outside any gradient path
(connectivity is discrete; the caller carries gradients through the moved
vertices).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def repair(V, T, num_surface_vertices, surface_faces, iterations=200, target=0.01, max_move=1.0,
           flips=True, steiner=True, rounds=20):
    """Repair inverted tets (module docstring). ``V`` (n, 3) float64, ``T``
    (m, 4) int64, ``surface_faces`` (F, 3) indexing the first
    ``num_surface_vertices`` vertices (never moved). ``target``: the volume
    smoothing aims for, times the mean tet volume; ``max_move``: the furthest a
    vertex moves, in mean tet edges. Returns ``(V', T', splits)``: the new
    positions (new vertices appended), the tets (``T`` itself when nothing
    changed) and a list of (k, 2) arrays, one per split round, whose row
    ``i`` is the edge whose midpoint is the next new vertex. Of all states
    reached, the one with the fewest inverted tets is returned.
    """
    ns = num_surface_vertices
    V0 = V.copy()
    vol = _np_volumes(V, T)
    mean_vol = float(np.mean(np.abs(vol)))
    edge = float(np.mean(np.linalg.norm(V[T[:, 1]] - V[T[:, 0]], axis=1)))
    h = 0.01 * (6.0 * mean_vol) ** (1.0 / 3.0)
    tau = target * mean_vol
    f = np.asarray(surface_faces, np.int64)
    boundary = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    # a tet counts as inverted where its volume, computed in float64 from the
    # float32 coordinates the mesh will have, is <= 0
    splits = []
    best = (_n_inverted(vol), V, T, 0)  # the state with the fewest inverted tets
    for _ in range(rounds):
        n_bad = _n_inverted(vol)
        if n_bad == 0:
            break
        V, vol = _moved(V, _smooth_near(V, V0, T, ns, vol, iterations, h, tau, max_move * edge), T, vol)
        V, vol = _moved(V, _place_vertices(V, V0, T, ns, max_move * edge, vol), T, vol)
        changed = 0
        if flips and np.any(vol <= 0):
            T, changed = edge_removal_pass(V, T, ns, vol)
            if changed:
                vol = _np_volumes(V, T)
        if changed == 0:
            best = _fewer_inverted(best, vol, V, T, len(splits))  # before any split of this round
            if steiner and np.any(vol <= 0):
                T, pairs = edge_split_pass(V, T, boundary, vol)
                if len(pairs):
                    mid = (0.5 * (V[pairs[:, 0]] + V[pairs[:, 1]])).astype(np.float32).astype(np.float64)
                    V, V0 = np.concatenate([V, mid]), np.concatenate([V0, mid])
                    splits.append(pairs)
                    changed = len(pairs)
                    vol = _np_volumes(V, T)
        best = _fewer_inverted(best, vol, V, T, len(splits))
        if changed == 0 and _n_inverted(vol) >= n_bad:
            break
    # splits can leave more inverted tets than they started from
    n_bad, V, T, n_splits = best
    # last, the optimal placement alone, which never adds an inverted tet
    for _ in range(3):
        if n_bad == 0:
            break
        V = _place_vertices(V, V0[:len(V)], T, ns, max_move * edge)
        n_now = _n_inverted(_np_volumes(V, T))
        if n_now >= n_bad:
            break
        n_bad = n_now
    return V, T, splits[:n_splits]


def _n_inverted(vol) -> int:
    return int(np.sum(vol <= 0))


def _fewer_inverted(best, vol, V, T, n_splits):
    """``best`` or, if it has fewer inverted tets, the state ``(V, T, n_splits)``."""
    n = _n_inverted(vol)
    return (n, V, T, n_splits) if n < best[0] else best


def _moved(V, V_new, T, vol):
    """``(V_new, vol)`` with the volumes of the tets around the vertices that
    moved from ``V`` recomputed."""
    moved = np.any(V != V_new, axis=1)
    if not moved.any():
        return V_new, vol
    rows = np.nonzero(np.any(moved[T], 1))[0]
    vol = vol.copy()
    vol[rows] = _np_volumes(V_new, T[rows])
    return V_new, vol


def _smooth_near(V, V0, T, ns, vol, iterations, h, tau, max_move):
    r"""Smoothing (see :meth:`FlexiCubesTetMesh.untangle`) restricted to the
    interior vertices of inverted tets (volume ``<= 0``) and their
    interior neighbours, over the tets around them. ``V``, ``V0`` (n, 3),
    ``T`` (m, 4) numpy; returns the new ``V``."""
    low = vol <= 0
    if not low.any() or iterations == 0:
        return V
    n_v = len(V)
    seed = np.zeros(n_v, bool)
    seed[T[low].ravel()] = True
    ring = np.zeros(n_v, bool)
    ring[T[np.any(seed[T], 1)].ravel()] = True
    movable = ring & (np.arange(n_v) >= ns)
    sub = np.any(movable[T], 1)
    Ts = T[sub]
    local = np.full(n_v, -1, np.int64)
    ids = np.nonzero(np.bincount(Ts.ravel(), minlength=n_v))[0]
    local[ids] = np.arange(len(ids))
    Tl = local[Ts]
    as_pt = lambda a: mi.Point3f(*np.ascontiguousarray(a.T, dtype=np.float32))
    tets = mi.Vector4u(*np.ascontiguousarray(Tl.T, dtype=np.uint32))
    v = _smooth(as_pt(V[ids]), as_pt(V0[ids]), tets, mi.Bool(movable[ids]), iterations, h, tau, max_move)
    out = V.copy()
    out[ids] = np.asarray(v.numpy(), np.float64).T.reshape(-1, 3)
    return out


def _place_vertices(V, V0, T, ns, radius, vol=None):
    r"""Optimal placement of single vertices (after Freitag and Plassmann's
    untangling): for each interior vertex of an inverted tet, with the
    others fixed, every tet of its star has :math:`6V_t(x) = g_t \cdot x + b_t`
    (linear in the vertex), and :math:`d_t(x) = (g_t \cdot x + b_t) / |g_t|`
    is the vertex's signed distance from the plane of the opposite face. The
    linear programme

    .. math:: \max_{x, s} s \quad\text{s.t.}\quad d_t(x) \ge s,
              \quad |x - x^0|_\infty \le r

    gives the position furthest inside all those planes within ``radius``
    of the vertex's start ``V0`` (all tets positive where :math:`s > 0`). The
    vertex moves there unless that leaves more of its tets inverted.
    Vertices are placed one after the other (Gauss-Seidel); there are as
    many programmes as vertices of inverted tets, a few per thousand tets.
    Returns the new ``V``."""
    from scipy.optimize import linprog

    vol = _np_volumes(V, T) if vol is None else vol
    cand = np.unique(T[vol <= 0].ravel())
    cand = cand[cand >= ns]
    if len(cand) == 0:
        return V
    V = V.copy()
    is_cand = np.zeros(len(V), bool)
    is_cand[cand] = True
    rows = np.nonzero(np.any(is_cand[T], 1))[0]
    Ts = T[rows]
    for a in cand:
        tt, slot = np.nonzero(Ts == a)
        P = V[Ts[tt]]  # (k, 4, 3)
        g = [np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]), np.cross(P[:, 3] - P[:, 0], P[:, 1] - P[:, 0]),
             np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])]
        grads = np.stack([-(g[0] + g[1] + g[2])] + g, 1)  # d(6V)/d(vertex k), independent of that vertex
        G = grads[np.arange(len(tt)), slot]
        x0 = V[a]
        six_v = _np_volumes(V, Ts[tt]) * 6.0
        B = six_v - G @ x0
        # rows as signed distances to the planes of the opposite faces, the
        # unknowns as the offset from the start in units of the radius: a
        # well-scaled programme whatever the tets' sizes
        norm = np.maximum(np.linalg.norm(G, axis=1), 1e-300)
        c0 = V0[a]
        A = np.hstack([-G / norm[:, None], np.ones((len(G), 1))])
        b = (G @ c0 + B) / norm / radius
        res = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=A, b_ub=b,
                      bounds=[(-1.0, 1.0)] * 3 + [(None, None)], method="highs")
        if res.status != 0:
            continue
        res.x[:3] = c0 + radius * res.x[:3]
        x = res.x[:3].astype(np.float32).astype(np.float64)
        new = G @ x + B
        n_new, n_old = np.sum(new <= 0), np.sum(six_v <= 0)
        if n_new < n_old or (n_new == n_old and new.min() > six_v.min()):
            V[a] = x
    return V


def _smooth(v, v0, tets, movable, iterations, h, tau, max_move):
    r"""At most ``iterations`` normalised ascent steps of length ``h`` on
    :math:`\sum_t \max(0, \tau - V_t)` for the ``movable`` vertices, each kept
    within ``max_move`` of ``v0``, until no tet is inverted (Dr.Jit)."""
    idx = [tets.x, tets.y, tets.z, tets.w]
    n_v = dr.width(v)
    vol = tet_volumes(v, tets)
    for it in range(iterations):
        if it % 10 == 0 and not dr.any(vol <= 0)[0]:
            break
        act = vol < tau
        P = [dr.gather(mi.Point3f, v, i) for i in idx]
        gb = dr.cross(P[2] - P[0], P[3] - P[0])
        gc = dr.cross(P[3] - P[0], P[1] - P[0])
        gd = dr.cross(P[1] - P[0], P[2] - P[0])
        grads = [-(gb + gc + gd), gb, gc, gd]
        acc = dr.zeros(mi.Vector3f, n_v)
        for i, g in zip(idx, grads):
            dr.scatter_reduce(dr.ReduceOp.Add, acc, mi.Vector3f(g), i, act)
        n = dr.norm(acc)
        step = dr.select(movable & (n > 0), acc / dr.maximum(n, 1e-30), 0.0) * h
        moved = mi.Vector3f(v + step - v0)
        r = dr.norm(moved)
        v = mi.Point3f(v0 + moved * dr.select(r > max_move, max_move / dr.maximum(r, 1e-30), 1.0))
        vol = tet_volumes(v, tets)
    return v


#: the 6 edges of a tet (a0, a1, a2, a3) as even permutations (i, j, k, l):
#: (a_i, a_j, a_k, a_l) has the tet's orientation
_EDGE_SLOTS = np.array([(0, 1, 2, 3), (0, 2, 3, 1), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 2, 0), (2, 3, 0, 1)])


def _np_volumes(V, T):
    a, b, c, d = (V[T[..., i]] for i in range(4))
    return np.einsum("...j,...j->...", b - a, np.cross(c - a, d - a)) / 6.0


def edge_removal_pass(V, T, num_fixed: int = 0, vol=None):
    r"""One pass of edge removal around the edges of inverted tets.

    ``V`` (n, 3) float, ``T`` (m, 4) int. For each edge :math:`(e_0, e_1)` of
    an inverted tet whose star is 3 or 4 tets :math:`(e_0, e_1, p_i, q_i)`
    (oriented like the tets) with :math:`q_i = p_{i+1}` closing into one ring
    (so the edge is interior), the star's tets are replaced by
    :math:`(e_0, t)` and :math:`(e_1, \bar t)` over the triangles :math:`t`
    of a triangulation of the ring (one for 3 points; two for 4, of which the
    better is taken), where the smallest volume grows. Stars that share a tet
    are resolved by the larger gain. Tets of volume ``<= 0`` count as
    inverted; a flip may not create an inverted tet whose vertices are all
    among the first ``num_fixed`` (surface vertices: smoothing could never
    repair it). Whole-array numpy; returns the new ``T`` and the number of
    edges removed. ``vol``: the tets' volumes, if known.
    """
    bad = (_np_volumes(V, T) if vol is None else vol) <= 0
    if not bad.any():
        return T, 0
    n_v = np.int64(len(V))
    # the stars of the candidate edges lie among the tets touching an inverted one
    touch = np.zeros(len(V), bool)
    touch[T[bad].ravel()] = True
    near = np.nonzero(np.any(touch[T], 1))[0]
    Tn = T[near]
    a, b = Tn[:, _EDGE_SLOTS[:, 0]], Tn[:, _EDGE_SLOTS[:, 1]]
    p, q = Tn[:, _EDGE_SLOTS[:, 2]], Tn[:, _EDGE_SLOTS[:, 3]]
    swap = a > b  # (lo, hi, p, q) keeps the orientation when p, q swap with the ends
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    p, q = np.where(swap, q, p), np.where(swap, p, q)
    key = lo * n_v + hi  # (m', 6)
    cand = np.unique(key[bad[near]])
    pos = np.minimum(np.searchsorted(cand, key), len(cand) - 1)
    ti, si = np.nonzero(cand[pos] == key)
    c = pos[ti, si]
    order = np.argsort(c, kind="stable")
    ti, si, c = ti[order], si[order], c[order]
    count = np.bincount(c, minlength=len(cand))
    first = np.cumsum(count) - count
    new_parts, stars, gains, adds = [], [], [], []
    for k in (3, 4):
        sel = np.nonzero(count == k)[0]
        if len(sel) == 0:
            continue
        rows = first[sel][:, None] + np.arange(k)  # (S, k) entries
        tt, ss = ti[rows], si[rows]  # rows of Tn
        P, Q = p[tt, ss], q[tt, ss]
        e0, e1 = lo[tt[:, 0], ss[:, 0]], hi[tt[:, 0], ss[:, 0]]
        # the ring: r_0 = P_0, r_{i+1} = Q of the entry whose P is r_i
        ring = [P[:, 0]]
        ok = np.ones(len(sel), bool)
        cur = P[:, 0]
        for _ in range(k):
            m = P == cur[:, None]
            ok &= m.sum(1) == 1
            cur = Q[np.arange(len(sel)), np.argmax(m, 1)]
            ring.append(cur)
        ok &= ring[k] == ring[0]
        R = np.stack(ring[:k], 1)
        ok &= np.all(np.sort(R, 1)[:, 1:] != np.sort(R, 1)[:, :-1], 1)
        old_min = _np_volumes(V, Tn[tt]).min(1)
        # what a flip adds must be new to the mesh, or faces would be shared
        # by three tets: the 3-2 flip's triangle, the 4-4 flip's diagonal
        in_ring = np.zeros(len(V), bool)
        in_ring[R.ravel()] = True
        holds = T[np.any(in_ring[T], 1)]  # the only tets that can hold R's faces or edges
        if k == 3:
            ok &= ~_rows_exist(np.sort(R, 1), _tet_faces(holds))
            options = [([(0, 1, 2)], None)]
        else:
            options = [([(0, 1, 2), (0, 2, 3)], (0, 2)), ([(1, 2, 3), (1, 3, 0)], (1, 3))]
        best, best_min, best_diag = None, np.full(len(sel), -np.inf), None
        for tri, diag in options:
            cand_t = []
            for (i, j, l) in tri:
                cand_t.append(np.stack([e0, R[:, i], R[:, j], R[:, l]], 1))
                cand_t.append(np.stack([e1, R[:, l], R[:, j], R[:, i]], 1))
            cand_t = np.stack(cand_t, 1)  # (S, 2 (k - 2), 4)
            cv = _np_volumes(V, cand_t)
            stuck = np.any(np.all(cand_t < num_fixed, 2) & (cv <= 0), 1)
            mn = np.where(stuck, -np.inf, cv.min(1))
            if diag is not None:
                d = np.sort(R[:, list(diag)], 1)
                mn = np.where(_rows_exist(d, _tet_edges(holds)), -np.inf, mn)
                best_diag = d if best_diag is None else np.where((mn > best_min)[:, None], d, best_diag)
            best = cand_t if best is None else np.where((mn > best_min)[:, None, None], cand_t, best)
            best_min = np.maximum(best_min, mn)
        added = np.sort(R, 1) if k == 3 else best_diag
        take = ok & (best_min > old_min)
        if take.any():
            new_parts.append(best[take])
            stars.append(near[tt[take]])
            gains.append((best_min - old_min)[take])
            adds.append(np.pad(added[take], ((0, 0), (0, 3 - added.shape[1])), constant_values=-1))
    if not stars:
        return T, 0
    # conflicts: a tet in several improving stars goes to the star with the largest gain
    n_new = [len(x) for x in stars]
    gain = np.concatenate(gains)
    rank = np.empty(len(gain), np.int64)
    rank[np.argsort(-gain, kind="stable")] = np.arange(len(gain))
    star_id = np.concatenate([np.repeat(np.arange(len(x)) + off, x.shape[1])
                              for x, off in zip(stars, np.cumsum([0] + n_new[:-1]))])
    star_tets = np.concatenate([x.ravel() for x in stars])
    owner = np.full(len(T), len(gain), np.int64)
    np.minimum.at(owner, star_tets, rank[star_id])
    won = np.ones(len(gain), bool)
    np.logical_and.at(won, star_id, owner[star_tets] == rank[star_id])
    # two flips must not add the same edge or triangle
    add = np.concatenate(adds)
    _, first_use = np.unique(add[won], axis=0, return_index=True)
    w_idx = np.nonzero(won)[0]
    won[:] = False
    won[w_idx[first_use]] = True
    keep = np.ones(len(T), bool)
    keep[star_tets[won[star_id]]] = False
    out = [T[keep]]
    off = 0
    for x in new_parts:
        w = won[off:off + len(x)]
        out.append(x[w].reshape(-1, 4))
        off += len(x)
    return np.concatenate(out), int(won.sum())


def _tet_edges(T):
    return np.sort(np.concatenate([T[:, _EDGE_SLOTS[i, :2]] for i in range(6)]), 1)


def _tet_faces(T):
    return np.sort(np.concatenate([T[:, [0, 1, 2]], T[:, [0, 1, 3]], T[:, [0, 2, 3]], T[:, [1, 2, 3]]]), 1)


def _rows_exist(rows, table):
    """Whether each row of ``rows`` (sorted entries) is a row of ``table``."""
    if len(rows) == 0:
        return np.zeros(0, bool)
    both = np.concatenate([table, rows])
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    present = np.zeros(inv.max() + 1, bool)
    present[inv[:len(table)]] = True
    return present[inv[len(table):]]


def edge_split_pass(V, T, boundary_edges, vol=None):
    r"""Split, at its midpoint, the longest interior edge of each inverted tet.

    ``V`` (n, 3), ``T`` (m, 4), ``boundary_edges`` (k, 2): the surface's
    edges, never split; tets of volume ``<= 0`` (``vol``, if known) count
    as inverted. Every tet around a split edge
    :math:`(u, w)` becomes the two tets with :math:`w`, resp. :math:`u`,
    replaced by the new vertex :math:`n + i` (orientations kept). Edges that
    share a tet are resolved by length. Returns the new ``T`` and the split
    edges ``(k, 2)``: new vertex ``n + i`` is the midpoint of row ``i``.
    """
    n_v = np.int64(len(V))
    bad = np.nonzero((_np_volumes(V, T) if vol is None else vol) <= 0)[0]
    if len(bad) == 0:
        return T, np.zeros((0, 2), np.int64)
    boundary_keys = np.sort(boundary_edges.min(1) * n_v + boundary_edges.max(1))
    ea = T[bad][:, _EDGE_SLOTS[:, 0]]
    eb = T[bad][:, _EDGE_SLOTS[:, 1]]
    lo, hi = np.minimum(ea, eb), np.maximum(ea, eb)
    length = np.linalg.norm(V[lo] - V[hi], axis=-1)
    key = lo * n_v + hi
    if len(boundary_keys):
        pos = np.minimum(np.searchsorted(boundary_keys, key), len(boundary_keys) - 1)
        length = np.where(boundary_keys[pos] == key, -1.0, length)
    pick = np.argmax(length, 1)
    ok = length[np.arange(len(bad)), pick] > 0
    cand, first = np.unique(key[np.arange(len(bad)), pick][ok], return_index=True)
    if len(cand) == 0:
        return T, np.zeros((0, 2), np.int64)
    cand_len = length[np.arange(len(bad)), pick][ok][first]
    # every tet containing a candidate edge
    a, b = T[:, _EDGE_SLOTS[:, 0]], T[:, _EDGE_SLOTS[:, 1]]
    tkey = np.minimum(a, b) * n_v + np.maximum(a, b)
    pos = np.minimum(np.searchsorted(cand, tkey), len(cand) - 1)
    ti, si = np.nonzero(cand[pos] == tkey)
    c = pos[ti, si]
    # a tet holds at most one split: the longest candidate edge wins
    rank = np.empty(len(cand), np.int64)
    rank[np.argsort(-cand_len, kind="stable")] = np.arange(len(cand))
    owner = np.full(len(T), len(cand), np.int64)
    np.minimum.at(owner, ti, rank[c])
    won = np.ones(len(cand), bool)
    np.logical_and.at(won, c, owner[ti] == rank[c])
    new_id = np.cumsum(won) - 1 + n_v
    sel = won[c]
    ti, si, c = ti[sel], si[sel], c[sel]
    u, w = _EDGE_SLOTS[si, 0], _EDGE_SLOTS[si, 1]
    t1, t2 = T[ti].copy(), T[ti].copy()
    rows = np.arange(len(ti))
    t1[rows, w] = new_id[c]
    t2[rows, u] = new_id[c]
    keep = np.ones(len(T), bool)
    keep[ti] = False
    pairs = np.stack([cand[won] // n_v, cand[won] % n_v], 1)
    return np.concatenate([T[keep], t1, t2]), pairs


def tet_volumes(v, tets):
    """(T,) signed volumes of ``tets`` (``mi.Vector4u``) over ``v`` (``mi.Point3f``)."""
    a, b, c, d = (dr.gather(mi.Point3f, v, i) for i in (tets.x, tets.y, tets.z, tets.w))
    return dr.dot(b - a, dr.cross(c - a, d - a)) / 6.0
