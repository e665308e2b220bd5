"""Signed distance of a triangle mesh at query points (for initialisation,
the optional SDF loss and tests).

Distance: to a dense sample of the surface (scipy's cKDTree), corrected by the
point's distance to the sampled triangle's plane where that is smaller.
Sign: inside where rays cast along three axes cross the surface an odd number
of times in the majority (Mitsuba ray casting), which needs a closed mesh;
:func:`is_closed` says whether the sign can be trusted.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def is_closed(vertices, faces) -> bool:
    """Every edge shared by exactly two faces (after merging equal positions)."""
    import trimesh

    tm = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    tm.merge_vertices()
    return bool(tm.is_watertight)


def _scene(vertices, faces):
    mesh = mi.Mesh("ref", len(vertices), len(faces))
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    p.update()
    return mi.load_dict({"type": "scene", "mesh": mesh})


def inside(vertices, faces, points, max_hits: int = 64) -> np.ndarray:
    """(n,) bool: whether each point is inside the closed mesh (parity, 3 axes)."""
    pts = np.asarray(points, np.float32)
    o = mi.Point3f(pts[:, 0], pts[:, 1], pts[:, 2])
    return inside_scene(_scene(vertices, faces), o, max_hits).numpy()


def inside_scene(scene: mi.Scene, points: mi.Point3f, max_hits: int = 64) -> mi.Bool:
    """(n,) whether each point is inside the closed surface of ``scene``'s
    shapes: an odd number of crossings along a ray, in the majority of the
    three axis directions (detached; one ray cast per crossing found)."""
    points = dr.detach(points)
    with dr.suspend_grad():
        votes = mi.UInt32(0)
        for axis in range(3):
            d = [0.0, 0.0, 0.0]
            d[axis] = 1.0
            direction = mi.Vector3f(*d)
            o = mi.Point3f(points)
            count = mi.UInt32(0)
            active = dr.full(mi.Bool, True, dr.width(points))
            for _ in range(max_hits):
                si = scene.ray_intersect(mi.Ray3f(o, direction), active)
                hit = active & si.is_valid()
                count += dr.select(hit, 1, 0)
                o = dr.select(hit, si.p + direction * 1e-5, o)
                active = hit
                if not dr.any(active):
                    break
            votes += count & 1
        return votes >= 2


def unsigned_distance(vertices, faces, points, n_samples: int = 400_000, seed: int = 0) -> np.ndarray:
    """(n,) approximate distance of each point to the surface."""
    import trimesh
    from scipy.spatial import cKDTree

    tm = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    samples, fid = trimesh.sample.sample_surface(tm, n_samples, seed=seed)
    d, j = cKDTree(samples).query(np.asarray(points, np.float64))
    # point-to-plane distance of the nearest sample's triangle, when nearer
    n = tm.face_normals[fid[j]]
    plane = np.abs(np.einsum("ij,ij->i", np.asarray(points) - samples[j], n))
    spacing = np.sqrt(tm.area / n_samples)
    return np.where(d < 2 * spacing, np.minimum(d, plane), d)


def signed_distance(vertices, faces, points, **kw) -> np.ndarray:
    """(n,) signed distance (negative inside) of points to a closed mesh."""
    d = unsigned_distance(vertices, faces, points, **kw)
    return np.where(inside(vertices, faces, points), -d, d)
