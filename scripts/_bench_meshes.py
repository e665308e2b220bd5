"""Where the benchmarks find their meshes: ../shared/meshes (where that folder
exists), else the package's own data (mi_flexicubes/resources: spot.obj);
and the thin shapes (``thin_plate``, ``thin_blade``, ``thin_wireframe``,
``thin_ring``: :func:`mi_flexicubes.sdf.thin_shapes`, parts 2 cells of a
64^3 grid thick), extracted once at 160^3 into ``out/thin_meshes/``."""

import os

from mi_flexicubes import resources

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared", "meshes")
BUNDLED = os.path.dirname(resources.demo_mesh())
THIN = ("thin_plate", "thin_blade", "thin_wireframe", "thin_ring")
THIN_DIR = os.path.join(ROOT, "out", "thin_meshes")
THIN_RES = 160


def thin_mesh(name: str) -> str:
    """The PLY of thin shape ``name`` (``thin_`` + a :func:`thin_shapes`
    key), written on first use: the analytic SDF extracted at 160^3 (QEF
    placement from its gradient for the flat-sided ones: sharp edges)."""
    path = os.path.join(THIN_DIR, name + ".ply")
    if os.path.isfile(path):
        return path
    import mitsuba as mi
    import trimesh

    import mi_flexicubes as mf
    from mi_flexicubes import sdf as sdfs
    from mi_flexicubes.variant import select_variant

    if mi.variant() is None:
        select_variant()
    shape = name[len("thin_"):]
    f, grad = sdfs.get(shape)
    fc = mf.FlexiCubes(THIN_RES)
    v, faces = fc.extract(f(fc.grid_vertices), training=False,
                          grad_func=None if shape == "ring" else grad).numpy()
    os.makedirs(THIN_DIR, exist_ok=True)
    tmp = path + ".tmp.ply"
    trimesh.Trimesh(v, faces, process=False).export(tmp)
    os.replace(tmp, path)
    return path


def mesh_path(name: str) -> str:
    """``name``.obj in the shared folder, a thin shape's PLY, else the
    bundled one's path (which may not exist: the caller's load then says
    so)."""
    if name in THIN:
        return thin_mesh(name)
    path = os.path.join(SHARED, name + ".obj")
    return path if os.path.isfile(path) else os.path.join(BUNDLED, name + ".obj")
