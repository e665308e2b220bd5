"""Where the benchmarks find their meshes: ../shared/meshes (where that folder
exists), else the package's own data (mi_flexicubes/resources: spot.obj);
and the thin shapes (``thin_plate``, ``thin_blade``, ``thin_wireframe``,
``thin_ring``: :func:`mi_flexicubes.sdf.thin_shapes`, parts 2 cells of a
64^3 grid thick), extracted once at 160^3 into ``out/thin_meshes/``; and
the open ones (``open_spot``, ``open_shell``: Spot with holes cut, as a
scan's, or with its underside cut off), written there too."""

import os

from mi_flexicubes import resources

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared", "meshes")
BUNDLED = os.path.dirname(resources.demo_mesh())
THIN = ("thin_plate", "thin_blade", "thin_wireframe", "thin_ring")
THIN_DIR = os.path.join(ROOT, "out", "thin_meshes")
THIN_RES = 160
OPEN = ("open_spot", "open_shell")

#: the open shapes: discs (centre on Spot's surface, radius) whose faces
#: are removed, or the faces below a height (the grid's y is up)
OPEN_CUTS = {"open_spot": dict(discs=[((0.336, 0.045, 0.115), 0.22), ((0.0, -0.446, 0.129), 0.22)]),
             "open_shell": dict(below=-0.25)}


def open_mesh(name: str) -> str:
    """The PLY of open shape ``name`` (:data:`OPEN_CUTS`): the bundled Spot
    with faces removed, written on first use. Its inside is seen through
    the openings, as a scan's with holes."""
    path = os.path.join(THIN_DIR, name + ".ply")
    if os.path.isfile(path):
        return path
    import numpy as np
    import trimesh

    m = trimesh.load(resources.demo_mesh(), process=True)
    c = m.triangles_center
    keep = np.ones(len(c), bool)
    cut = OPEN_CUTS[name]
    for p, r in cut.get("discs", ()):
        keep &= np.linalg.norm(c - np.asarray(p), axis=1) > r
    if "below" in cut:
        keep &= c[:, 1] > cut["below"]
    m = trimesh.Trimesh(m.vertices, m.faces[keep], process=False)
    m.remove_unreferenced_vertices()
    return _write(m, path)


def _write(mesh, path: str) -> str:
    """``mesh`` (a trimesh.Trimesh) written to ``path`` atomically; ``path``."""
    os.makedirs(THIN_DIR, exist_ok=True)
    tmp = path + ".tmp.ply"
    mesh.export(tmp)
    os.replace(tmp, path)
    return path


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
    return _write(trimesh.Trimesh(v, faces, process=False), path)


def mesh_path(name: str) -> str:
    """``name``.obj in the shared folder, a thin shape's PLY, else the
    bundled one's path (which may not exist: the caller's load then says
    so)."""
    if name in THIN:
        return thin_mesh(name)
    if name in OPEN:
        return open_mesh(name)
    path = os.path.join(SHARED, name + ".obj")
    return path if os.path.isfile(path) else os.path.join(BUNDLED, name + ".obj")
