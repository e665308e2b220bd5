r"""Floaters: connected components of a mesh that no view supports.

A fit from images constrains only what its cameras see. A piece of surface
hidden inside the object (a bubble, a leftover of the initial shape), or one
that some view sees where its reference says there is nothing, is not asked
for by any image; the regularisers do not remove it either. This module
finds such components by casting every view's pixel-centre rays at the mesh.

For each connected component :math:`C` (triangles sharing a vertex, vertices
merged by position) and each view :math:`k`, let :math:`P_k(C)` be the
pixels whose first hit lies on :math:`C`. A pixel :math:`p` *supports* its
component when the reference says there is surface there:

.. math::

    m_k(p) > 0.5 \quad\text{and, with depth,}\quad
    |t_k(p) - d_k(p)| \le \tau ,

with :math:`m_k` the reference mask, :math:`t_k` the hit distance,
:math:`d_k` the reference depth and :math:`\tau` the depth tolerance. A
component is **supported** when

.. math::

    \sum_k |\{p \in P_k(C) : p \text{ supports}\}| \;\ge\; n_\min
    \quad\text{and}\quad
    \frac{\sum_k |\{p \in P_k(C) : p \text{ supports}\}|}{\sum_k |P_k(C)|}
    \;\ge\; \rho ,

(``min_pixels`` :math:`n_\min`, ``min_share`` :math:`\rho`): it is seen, and
mostly where the reference has surface. Components hidden from every view
have no pixels and are never supported. A small real part that came off the
main body (the tip of a thin crossguard) is seen inside the masks and stays;
a floater that every view sees in front of the true surface stays too unless
depth tells it apart (masks alone cannot).

A component is also dropped when it is **smaller than the grid resolves**:
its bounding box's diagonal is below ``min_size`` (two cells in a fit). A
grid vertex of the other sign than all six of its neighbours makes a closed
12-triangle surface smaller than a cell (:mod:`mi_flexicubes.bubbles`), and
a few such vertices a surface of a few dozen triangles. Where that happens
at the true surface, between the fitted wall and the reference's, the views
see it inside their masks at the right depth and it passes the support
test; no real part of the object that small is represented by the grid.

:func:`component_support` measures, :func:`component_sizes` sizes,
:func:`drop_unsupported` removes. The best-supported component is always
kept, so the result is never empty.
"""

from __future__ import annotations

import numpy as np



def component_labels(vertices, faces) -> np.ndarray:
    """Per-face component label (F,) in ``0 .. n-1``: triangles joined by a
    shared vertex, vertices merged by position first."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0:
        return np.zeros(0, np.int64)
    # vertices merged by position; every face kept (labels align with faces)
    _, inv = np.unique(np.round(np.asarray(vertices, np.float64), 9), axis=0, return_inverse=True)
    f = inv.reshape(-1)[f]
    n = int(f.max()) + 1
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    _, lab = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    # renumber the labels of used vertices densely
    _, dense = np.unique(lab[f[:, 0]], return_inverse=True)
    return dense.astype(np.int64)


def first_hits(vertices, faces, sensors):
    """``(face, distance)`` per view, each (H*W,): the first triangle hit by
    each pixel-centre ray of each Mitsuba sensor (-1 where none) and its
    distance along the ray."""
    import drjit as dr
    import mitsuba as mi

    from .render import mesh_shape, pixel_rays

    scene = mi.load_dict({"type": "scene", "mesh": mesh_shape(vertices, faces)})
    out = []
    for s in sensors:
        si = scene.ray_intersect(pixel_rays(s))
        hit = si.is_valid()
        face = dr.select(hit, mi.Int32(si.prim_index), -1)
        out.append((np.asarray(face.numpy(), np.int64), np.asarray(dr.select(hit, si.t, 0.0).numpy())))
    return out


def component_support(vertices, faces, sensors, masks, depths=None, depth_tolerance: float = np.inf):
    """``(labels (F,), seen (n,), supported (n,))``: each face's component
    and, summed over the views, each component's first-hit pixels and those
    of them that the reference supports (module docstring). ``masks`` and
    ``depths`` hold one array per sensor, (H, W) or (H*W,) in the sensor's
    pixel order; depth 0 (a reference miss) never supports."""
    if len(sensors) != len(masks):
        raise ValueError(f"masks: expected one mask per sensor ({len(sensors)}), got {len(masks)}")
    if depths is not None and len(depths) != len(sensors):
        raise ValueError(f"depths: expected one depth image per sensor ({len(sensors)}), got {len(depths)}")
    labels = component_labels(vertices, faces)
    n = int(labels.max()) + 1 if len(labels) else 0
    seen = np.zeros(n, np.int64)
    supported = np.zeros(n, np.int64)
    for k, (face, t) in enumerate(first_hits(vertices, faces, sensors)):
        m = np.asarray(masks[k], np.float64).reshape(-1)
        if m.shape != face.shape:
            raise ValueError(f"masks[{k}]: expected {face.size} pixels (the sensor's film), got {m.size}")
        hit = face >= 0
        ok = hit & (m > 0.5)
        if depths is not None:
            d = np.asarray(depths[k], np.float64).reshape(-1)
            ok &= (d > 0) & (np.abs(t - d) <= depth_tolerance)
        comp = labels[face[hit]]
        seen += np.bincount(comp, minlength=n)
        supported += np.bincount(labels[face[ok]], minlength=n)
    return labels, seen, supported


def component_sizes(vertices, faces, labels) -> np.ndarray:
    """(n,) the bounding-box diagonal of each component of ``labels`` (F,)
    (:func:`component_labels`) of the mesh ``(vertices (V, 3), faces (F,
    3))``."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    labels = np.asarray(labels, np.int64)
    n = int(labels.max()) + 1 if len(labels) else 0
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    lab = np.repeat(labels, 3)
    p = v[f.reshape(-1)]
    np.minimum.at(lo, lab, p)
    np.maximum.at(hi, lab, p)
    return np.linalg.norm(hi - lo, axis=1)


def drop_unsupported(vertices, faces, sensors, masks, depths=None, depth_tolerance: float = np.inf,
                     min_pixels: int = 4, min_share: float = 0.5, min_size: float = 0.0):
    """``(vertices, faces, report)``: the mesh without its unsupported
    components and those whose bounding-box diagonal is below ``min_size``
    (module docstring; 0: none for size), unused vertices removed, and a
    report ``{"components": n, "removed_components": r, "removed_faces": k,
    "too_small": s}`` (``s`` of the ``r``: supported, removed for their
    size)."""
    v = np.asarray(vertices)
    f = np.asarray(faces, np.int64)
    if not min_size >= 0:
        raise ValueError(f"min_size: expected a size >= 0, got {min_size!r}")
    labels, seen, supported = component_support(v, f, sensors, masks, depths, depth_tolerance)
    n = len(seen)
    if n == 0:
        return v, f, {"components": 0, "removed_components": 0, "removed_faces": 0, "too_small": 0}
    share = supported / np.maximum(seen, 1)
    keep = (supported >= min_pixels) & (share >= min_share)
    small = component_sizes(v, f, labels) < min_size
    too_small = keep & small
    keep &= ~small
    best = int(np.argmax(supported))
    too_small[best] = False
    keep[best] = True
    kept = keep[labels]
    f2 = f[kept]
    used = np.zeros(len(v), bool)
    used[f2.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    report = {"components": int(n), "removed_components": int(n - keep.sum()),
              "removed_faces": int((~kept).sum()), "too_small": int(too_small.sum())}
    return v[used], remap[f2], report
