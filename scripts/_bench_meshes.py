"""Where the benchmarks find their meshes: ../shared/meshes (where that folder
exists), else the bundled tests/data/meshes."""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(ROOT), "shared", "meshes")
BUNDLED = os.path.join(ROOT, "tests", "data", "meshes")


def mesh_path(name: str) -> str:
    """``name``.obj in the shared folder, else the bundled one's path (which
    may not exist: the caller's load then says so)."""
    path = os.path.join(SHARED, name + ".obj")
    return path if os.path.isfile(path) else os.path.join(BUNDLED, name + ".obj")
