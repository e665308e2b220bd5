r"""A triangle mesh's signed distance on a FlexiCubes grid, robust to the
defects of real meshes (``mi-flexicubes extract --mesh``).

**Box.** :func:`fitted_bbox`: a cube centred on the mesh's bounding box, of
``res`` cells per axis, with cell size ``h = L / (res - 2 m)`` (``L`` the
mesh's largest extent, ``m`` the margin in cells, 2 by default): the mesh
stays at least ``m`` cells inside the box along its longest axis, so no
surface reaches the box and FlexiCubes' mesh of the field is closed.

**Distance.** Exact, ``d(p) = min_t |p - x_t(p)|`` over the triangles, from
:func:`mi_flexicubes.closest_point.closest_triangles` (whole-array Dr.Jit),
at every grid vertex within ``band`` (1.5) cells of the surface; farther out
(where the extraction never reads magnitudes) a distance transform within
1.4 cells of it (:func:`band_distance`; ``band=None``: exact everywhere).

**Sign.** The generalised winding number (Jacobson et al. 2013)

.. math::
    w(p) = \frac{1}{4\pi} \sum_t \Omega_t(p), \qquad
    \tan\frac{\Omega_t}{2} = \frac{a \cdot (b \times c)}
    {|a||b||c| + (a \cdot b)|c| + (b \cdot c)|a| + (c \cdot a)|b|}

(Van Oosterom and Strackee; ``a, b, c`` the triangle's corners minus ``p``)
is 1 inside and 0 outside a closed, consistently oriented surface, counts
overlaps of self-intersecting parts (``w >= 1``, still inside) and degrades
smoothly at holes (about 1/2 across a hole's opening). A point is inside
where ``|w| > 1/2``. Faces are first re-oriented consistently across their
edges (``trimesh.repair.fix_winding``: a face flipped against its
neighbours would otherwise subtract its solid angle).

Evaluating ``w`` costs one solid angle per (point, triangle); it is done
only where needed. Two adjacent grid vertices both farther than ``h/2`` from
the mesh are joined by a segment that the two balls of radius ``d`` cover,
so no surface crosses it and they have the same sign: the vertices with
``d > h/2`` are split into 6-connected components (``scipy.ndimage.label``)
and each component's sign is that of ``w`` at up to ``samples`` (64) of
its vertices (a component that touches the box is outside). The vertices
with ``d <= h/2`` (a band about one cell thick around the surface) get ``w``
each. A hole wider than about a cell can join an inside and an outside
region into one component: its samples then disagree (counted in
``leaky_components``), and its vertices within ``k sqrt(3)/2`` cells of the
surface get their own ``w``, the others the sign of ``w`` at the nearest
vertex of a lattice ``k`` = :data:`COARSE` (4) times coarser, which lies
closer than the surface. (A leak whose region none of the samples hits
goes unnoticed.)

**Gradients for QEF placement.** :func:`mesh_grad_func`: at a query ``p``
with closest point ``x``, ``n = s (p - x) / |p - x|`` with ``s = -1`` where
``|w(p)| > 1/2`` (inside) and ``+1`` outside, the exact SDF gradient
wherever the closest point is unique; within ``1e-7 L`` of the surface the
closest triangle's (re-oriented) normal.
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

#: points per winding-number kernel
WINDING_CHUNK = 1 << 20
#: coarsening of the lattice that signs the far vertices of leaky components
COARSE = 4


def _merge(vertices, faces):
    from .metrics import merge_by_position

    v, f = merge_by_position(vertices, faces)
    return v, f


def prepare_mesh(vertices, faces, self_intersections: bool = True):
    """Vertices merged by position, faces oriented consistently, and what
    was found and repaired.

    Returns ``(v (V, 3) float64, f (F, 3) int64, report dict)``; the report
    has ``vertices``, ``faces``, ``boundary_edges``, ``non_manifold_edges``,
    ``watertight``, ``winding_consistent``, ``faces_reoriented``,
    ``self_intersecting_edges`` (edges piercing a triangle, a lower bound)
    and ``repaired``, a list of one-line descriptions."""
    import trimesh

    v, f = _merge(vertices, faces)
    if len(f) == 0:
        raise ValueError("mesh: no non-degenerate triangles")
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    boundary, nonmanifold = int(np.sum(counts == 1)), int(np.sum(counts > 2))
    tm = trimesh.Trimesh(vertices=v, faces=f.copy(), process=False)
    consistent = bool(tm.is_winding_consistent)
    if not consistent:
        trimesh.repair.fix_winding(tm)
    f2 = np.asarray(tm.faces, np.int64)
    # orientation: outward where the enclosed (signed) volume is positive
    t = v[f2]
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0
    if vol < 0:
        f2 = f2[:, ::-1].copy()
    # a face counts as re-oriented when its cyclic order changed
    same = np.zeros(len(f), bool)
    for k in range(3):
        same |= np.all(np.roll(f2, k, axis=1) == f, axis=1)
    reoriented = int(np.sum(~same))
    rep = dict(vertices=int(len(v)), faces=int(len(f)), boundary_edges=boundary,
               non_manifold_edges=nonmanifold, watertight=boundary == 0 and nonmanifold == 0,
               winding_consistent=consistent, faces_reoriented=reoriented)
    repaired = []
    if boundary:
        repaired.append(f"input not watertight: {boundary} boundary edges (holes closed by the winding-number sign)")
    if nonmanifold:
        repaired.append(f"{nonmanifold} non-manifold edges")
    if reoriented:
        repaired.append(f"inconsistent winding: {reoriented} of {len(f)} faces re-oriented")
    if self_intersections:
        from .metrics import self_intersecting_edges

        n_si = self_intersecting_edges(v, f2)
        rep["self_intersecting_edges"] = int(n_si)
        if n_si:
            repaired.append(f"self-intersecting: {n_si} edges pierce a triangle (overlaps count as inside)")
    rep["repaired"] = repaired
    return v, f2, rep


#: the fitted box's offset from centred, in cells (see :func:`fitted_bbox`)
JITTER = (0.1234, 0.2345, 0.3456)


def fitted_bbox(vertices, res: int, margin: int = 2, jitter=JITTER):
    """``((lo), (hi))``: the cube of ``res`` cells around the mesh with
    ``margin`` empty cells along its longest axis (fewer when ``res`` is too
    small for them), moved off-centre by ``jitter`` cells: planes of CAD
    meshes at round coordinates would otherwise often pass exactly through
    grid vertices, where several dual vertices of FlexiCubes coincide (a
    closed mesh, but pinched once equal positions are merged)."""
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    length = float(np.max(hi - lo))
    if not length > 0:
        raise ValueError("mesh: its bounding box has zero size")
    m = max(0, min(int(margin), (int(res) - 1) // 2))
    h = length / (int(res) - 2 * m)
    c = (lo + hi) / 2 + h * np.asarray(jitter, np.float64) * (m > 0)
    half = h * res / 2
    return tuple(float(x) for x in c - half), tuple(float(x) for x in c + half)


def _tri_arrays(v, f):
    t = np.asarray(v, np.float32)[np.asarray(f)]
    return [mi.Point3f(*[mi.Float(np.ascontiguousarray(t[:, k, j])) for j in range(3)]) for k in range(3)]


def winding_numbers(vertices, faces, points, tris=None) -> np.ndarray:
    """(P,) generalised winding number of each point (numpy (P, 3)) with
    respect to the triangles (one solid angle per point and triangle, a
    Dr.Jit loop over the triangles, points in chunks of
    :data:`WINDING_CHUNK`)."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    out = np.zeros(len(pts), np.float64)
    if len(pts) == 0:
        return out
    A, B, C = tris if tris is not None else _tri_arrays(vertices, faces)
    n_f = dr.width(A)
    with dr.suspend_grad():
        for s in range(0, len(pts), WINDING_CHUNK):
            q = pts[s:s + WINDING_CHUNK]
            p = mi.Point3f(*[mi.Float(np.ascontiguousarray(q[:, j])) for j in range(3)])

            def body(i, acc, p=p):
                a = dr.gather(mi.Point3f, A, i) - p
                b = dr.gather(mi.Point3f, B, i) - p
                c = dr.gather(mi.Point3f, C, i) - p
                la, lb, lc = dr.norm(a), dr.norm(b), dr.norm(c)
                num = dr.dot(a, dr.cross(b, c))
                den = la * lb * lc + dr.dot(a, b) * lc + dr.dot(b, c) * la + dr.dot(c, a) * lb
                return i + 1, acc + dr.atan2(num, den)

            i = dr.zeros(mi.UInt32, len(q))
            acc = dr.zeros(mi.Float, len(q))
            i, acc = dr.while_loop((i, acc), lambda i, acc: i < n_f, body)
            out[s:s + len(q)] = acc.numpy() / (2.0 * np.pi)
    return out


def _points(x):
    x = np.asarray(x, np.float32)
    return mi.Point3f(*[mi.Float(np.ascontiguousarray(x[:, j])) for j in range(3)])


def unsigned_distance(vertices, faces, points, buckets: int | None = None, max_pairs: int = 1 << 25):
    """``(d (P,), x (P, 3), triangle (P,))``: exact distance of each point
    (numpy (P, 3)) to the triangles, the closest points and their triangles
    (``buckets``: default about 25 triangles per bucket, 4 to 16 per axis)."""
    if buckets is None:
        buckets = int(np.clip(round((len(faces) / 25) ** (1 / 3)), 4, 16))
    from .closest_point import closest_triangles

    vv = _points(vertices)
    ff = mi.Vector3u(*[mi.UInt32(np.ascontiguousarray(np.asarray(faces)[:, k])) for k in range(3)])
    p = points if isinstance(points, mi.Point3f) else _points(points)
    tri, bv, bw = closest_triangles(vv, ff, p, buckets=buckets, max_pairs=max_pairs)
    a, b, c = [dr.gather(mi.Point3f, vv, dr.gather(mi.UInt32, ff[k], tri)) for k in range(3)]
    x = a + (b - a) * bv + (c - a) * bw
    d = dr.norm(p - x)
    return d.numpy().astype(np.float64), np.stack([x.x.numpy(), x.y.numpy(), x.z.numpy()], 1), tri.numpy()


def band_distance(vertices, faces, points, h: float, band: float | None = 1.5, shape=None, lo=None):
    """``(d (P,), n_exact)``: the distance of each grid vertex to the mesh,
    exact (:func:`unsigned_distance`) within ``band`` cells of the surface
    and approximate (within 1.4 cells) beyond, where the extraction never
    reads it.

    The mesh is subdivided to edges under ``e <= h / 2``; the grid vertices
    nearest to its vertices are marked and ``D(p)``, the Euclidean distance
    transform to the marked set (``scipy.ndimage.distance_transform_edt``),
    bounds ``d(p)`` within ``D - (sqrt(3)/2 h + e) <= d <= D + sqrt(3)/2 h``.
    Points with ``D < (band + 1.37) h`` get their exact distance, the others
    ``D`` (they are at least ``band h`` from the surface; the extraction reads
    distances only at the ends of edges the surface crosses, within ``h``).
    ``points`` are the vertices of the grid of ``shape`` ``(n, n, n)`` (x
    fastest) from corner ``lo`` with spacing ``h``. ``band=None``: exact
    everywhere (slow far from the surface)."""
    import trimesh
    from scipy import ndimage

    pts = np.asarray(points, np.float64)
    if band is None:
        return unsigned_distance(vertices, faces, pts)[0], len(pts)
    sv, _ = trimesh.remesh.subdivide_to_size(np.asarray(vertices, np.float64), np.asarray(faces), h / 2,
                                             max_iter=30)
    n = shape[0]
    ijk = np.clip(np.rint((sv - np.asarray(lo)) / h).astype(np.int64), 0, n - 1)
    marked = np.ones((n, n, n), bool)  # [z, y, x]
    marked[ijk[:, 2], ijk[:, 1], ijk[:, 0]] = False
    dist = ndimage.distance_transform_edt(marked).ravel() * h
    sel = np.flatnonzero(dist < (band + 1.37) * h)
    d = dist.astype(np.float64)
    if len(sel):
        d[sel] = unsigned_distance(vertices, faces, pts[sel])[0]
    return d, len(sel)


def grid_sdf(vertices, faces, res: int, bbox=None, margin: int = 2, samples: int = 64, band: float | None = 1.5,
             prepared=None):
    """The signed distance of the mesh (negative inside) at the vertices of a
    ``res^3`` grid.

    Args:
        vertices, faces: the mesh (numpy (V, 3), (F, 3)); need not be closed
            nor consistently oriented.
        res: cells per axis.
        bbox: the grid's box; default :func:`fitted_bbox` with ``margin``.
        samples: winding numbers per far component (the majority decides).
        band: exact distances within this many cells of the surface (None:
            everywhere, much slower), see :func:`band_distance`.
        prepared: the result of :func:`prepare_mesh` when already computed.

    Returns:
        ``(sdf, bbox, info)``: ``sdf`` (res+1)^3 float32 values, x fastest
        (the flat layout of :class:`~mi_flexicubes.FlexiCubes`), the box,
        and ``info`` (the mesh report, sign statistics, timings).
    """
    from scipy import ndimage

    from .grid import Grid

    t0 = time.perf_counter()
    v, f, rep = prepared if prepared is not None else prepare_mesh(vertices, faces)
    if bbox is None:
        bbox = fitted_bbox(v, res, margin)
    g = Grid.create(res, bbox)
    n = int(res) + 1
    h = float(np.max((np.asarray(bbox[1]) - np.asarray(bbox[0])) / res))
    ax = [np.linspace(bbox[0][k], bbox[1][k], n) for k in range(3)]
    # x fastest: index i + n (j + n k)
    zz, yy, xx = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1)
    del xx, yy, zz
    t1 = time.perf_counter()
    d, n_exact = band_distance(v, f, pts, h, band, (n, n, n), bbox[0])
    t2 = time.perf_counter()
    tris = _tri_arrays(v, f)
    vol = d.reshape(n, n, n)  # [z, y, x]
    far = vol > 0.505 * h
    labels, n_comp = ndimage.label(far)
    lab = labels.ravel()
    inside = np.zeros(len(d), bool)
    near = np.flatnonzero(lab == 0)
    inside[near] = np.abs(winding_numbers(v, f, pts[near], tris)) > 0.5
    # components: up to `samples` random vertices of each
    leaky = 0
    if n_comp:
        idx = np.flatnonzero(lab)
        rng = np.random.default_rng(0)
        idx = idx[rng.permutation(len(idx))]
        idx = idx[np.argsort(lab[idx], kind="stable")]
        l_sorted = lab[idx]
        first = np.searchsorted(l_sorted, np.arange(1, n_comp + 1))
        rank = np.arange(len(idx)) - first[l_sorted - 1]
        pick = idx[rank < samples]
        w_in = np.abs(winding_numbers(v, f, pts[pick], tris)) > 0.5
        votes = np.bincount(lab[pick], weights=w_in, minlength=n_comp + 1)[1:]
        sizes = np.bincount(lab[pick], minlength=n_comp + 1)[1:]
        share = votes / np.maximum(sizes, 1)
        comp_in = share > 0.5
        border = np.zeros(n_comp + 1, bool)
        for sl in (labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]):
            border[np.unique(sl)] = True
        border = border[1:]
        bad = (share > 0) & (share < 1)  # inside and outside samples: joined through a hole
        leaky = int(np.sum(bad))
        comp_in &= ~border
        inside[idx] = comp_in[lab[idx] - 1]
        if leaky:
            # exact w within k sqrt(3)/2 cells of the surface, beyond it the
            # sign of the nearest vertex of a lattice k times coarser
            k = COARSE
            sel = idx[bad[lab[idx] - 1]]
            close = d[sel] <= k * 0.8661 * h
            inside[sel[close]] = np.abs(winding_numbers(v, f, pts[sel[close]], tris)) > 0.5
            rest = sel[~close]
            ci = np.rint(np.stack([rest % n, (rest // n) % n, rest // (n * n)], 1) / k).astype(np.int64) * k
            ci = np.minimum(ci, (n - 1) // k * k)
            key = ci[:, 0] + n * (ci[:, 1] + n * ci[:, 2])
            uk, inv = np.unique(key, return_inverse=True)
            inside[rest] = (np.abs(winding_numbers(v, f, pts[uk], tris)) > 0.5)[inv.ravel()]
    # the box's own vertices are outside: the surface never reaches the box
    on_box = np.zeros((n, n, n), bool)
    on_box[[0, -1]] = on_box[:, [0, -1]] = on_box[:, :, [0, -1]] = True
    inside &= ~on_box.ravel()
    t3 = time.perf_counter()
    sdf = np.where(inside, -d, d).astype(np.float32)
    info = dict(mesh=rep, bbox=[list(bbox[0]), list(bbox[1])], cell=h,
                exact_distance_vertices=int(n_exact),
                sign=dict(near_band_vertices=int(len(near)), far_components=int(n_comp),
                          leaky_components=leaky, inside_vertices=int(inside.sum())),
                seconds=dict(distance=round(t2 - t1, 3), sign=round(t3 - t2, 3), total=round(t3 - t0, 3)))
    del g
    return sdf, bbox, info


def mesh_grad_func(vertices, faces):
    """A ``grad_func`` for :meth:`~mi_flexicubes.FlexiCubes.extract` (QEF
    placement): the unit SDF gradient of the (prepared) mesh at query points,
    ``s (p - x) / |p - x|`` (``x`` the closest point, ``s`` the winding
    sign), the closest face's normal on the surface itself."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    t = v[f]
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    length = float(np.max(v.max(0) - v.min(0)))
    tris = _tri_arrays(v, f)

    def grad(points):
        p = np.stack([points.x.numpy(), points.y.numpy(), points.z.numpy()], 1).astype(np.float64)
        d, x, tri = unsigned_distance(v, f, p)
        s = np.where(np.abs(winding_numbers(v, f, p, tris)) > 0.5, -1.0, 1.0)
        n = s[:, None] * (p - x) / np.maximum(d, 1e-30)[:, None]
        n = np.where((d < 1e-7 * length)[:, None], fn[tri], n)
        return mi.Vector3f(*[mi.Float(np.ascontiguousarray(n[:, j], np.float32)) for j in range(3)])

    return grad
