"""The result of an extraction: a triangle mesh as Dr.Jit arrays."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np


@dataclass
class FlexiCubesMesh:
    """A triangle mesh extracted by :meth:`mi_flexicubes.FlexiCubes.extract`.

    Attributes:
        vertices: (V,) ``mi.Point3f``, positions in the grid's coordinates;
            differentiable with respect to every input but the grid itself.
            In training mode the first ``num_dual_vertices`` are dual vertices
            and the rest are the quad midpoints.
        faces: (F,) ``mi.Vector3u``, counter-clockwise seen from outside
            (normals point towards positive SDF).
        l_dev: (num_dual_vertices,) ``mi.Float``, the L_dev regulariser of each
            dual vertex (mean absolute deviation of its distances to its edges'
            zero crossings); ``dr.mean(mesh.l_dev)`` is the paper's loss term.
        features: ``mi.TensorXf`` of shape (V, C), the per-vertex features
            interpolated like the positions, or None when none were given.
        num_dual_vertices: number of dual vertices.
    """

    vertices: mi.Point3f
    faces: mi.Vector3u
    l_dev: mi.Float
    features: mi.TensorXf | None
    num_dual_vertices: int

    @property
    def num_vertices(self) -> int:
        return dr.width(self.vertices)

    @property
    def num_faces(self) -> int:
        return dr.width(self.faces)

    @property
    def is_empty(self) -> bool:
        return self.num_faces == 0

    def numpy(self):
        """``(vertices (V, 3) float32, faces (F, 3) int64)`` as numpy arrays."""
        v = np.asarray(dr.detach(self.vertices).numpy(), dtype=np.float32).reshape(3, -1).T
        f = np.asarray(self.faces.numpy(), dtype=np.int64).reshape(3, -1).T
        return np.ascontiguousarray(v.reshape(-1, 3)), np.ascontiguousarray(f.reshape(-1, 3))

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` (vertices kept as extracted, not merged)."""
        import trimesh

        v, f = self.numpy()
        return trimesh.Trimesh(vertices=v, faces=f, process=False)

    def write_ply(self, path) -> None:
        """Write the mesh as a binary PLY file."""
        self.to_trimesh().export(str(path))


def read_mesh(path, what: str = "mesh", merge: bool = False):
    """``(vertices (V, 3) float64, faces (F, 3) int64)`` of a triangle mesh
    file (any format trimesh reads), with ``merge`` its vertices merged by
    position. ``ValueError`` starting with ``what`` (the argument's name) for a
    missing or unreadable file, one without triangles, or NaN/Inf coordinates."""
    import os

    import trimesh

    path = str(path)
    if not os.path.isfile(path):
        raise ValueError(f"{what}: no such file {path}")
    try:
        tm = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for bad files
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{what}: cannot read mesh {path}: {why}") from None
    if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
        raise ValueError(f"{what}: {path} holds no triangles")
    if not np.all(np.isfinite(tm.vertices)):
        raise ValueError(f"{what}: {path} has NaN or Inf vertex coordinates")
    if merge:
        tm.merge_vertices()
    return np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64)



def read_vertex_colors(path, what: str = "mesh", merge: bool = False):
    """(V, 3) float32 colours in [0, 1] as the file stores them (sRGB for
    8-bit colours) of the vertices :func:`read_mesh` returns for the same
    ``merge``: the file's vertex colours, or its texture sampled at the
    vertices' UVs; None where the file has neither."""
    import trimesh

    tm = trimesh.load(str(path), force="mesh", process=False)
    kind = getattr(tm.visual, "kind", None)
    if kind == "texture":
        try:
            tm.visual = tm.visual.to_color()
        except Exception:  # a material without an image
            return None
    elif kind != "vertex":
        return None
    if merge:
        tm.merge_vertices()
    c = np.asarray(tm.visual.vertex_colors)[:, :3]
    return (c.astype(np.float32) / 255.0) if c.dtype == np.uint8 else c.astype(np.float32)
