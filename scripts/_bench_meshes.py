"""Where the benchmarks find their meshes: ../shared/meshes (where that folder
exists), else the package's own data (mi_flexicubes/resources: spot.obj)."""

import os

from mi_flexicubes import resources

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared", "meshes")
BUNDLED = os.path.dirname(resources.demo_mesh())


def mesh_path(name: str) -> str:
    """``name``.obj in the shared folder, else the bundled one's path (which
    may not exist: the caller's load then says so)."""
    path = os.path.join(SHARED, name + ".obj")
    return path if os.path.isfile(path) else os.path.join(BUNDLED, name + ".obj")
