"""Data files shipped inside the package: the camera rig (``rig.json``) and
the demo mesh, Spot the cow (``spot.obj``; source and licence in
``MANIFEST.md`` beside them).

``path(name)`` is a real filesystem path, valid for the life of the process.
"""

from __future__ import annotations

import atexit
import contextlib
from importlib import resources as _resources

#: the bundled files, by name
NAMES = ("rig.json", "spot.obj")

_stack = contextlib.ExitStack()
atexit.register(_stack.close)
_paths: dict[str, str] = {}


def path(name: str) -> str:
    """Filesystem path of the bundled file ``name`` (one of ``NAMES``).

    The path is returned whether or not the file is there (a copy of the
    package without its data): callers that need it check ``os.path.isfile``.
    """
    if name not in NAMES:
        raise ValueError(f"resources: no bundled file {name!r}; bundled are {', '.join(NAMES)}")
    if name not in _paths:
        ref = _resources.files(__name__).joinpath(name)
        # a no-op for an unzipped package; extracts to a temporary file otherwise
        _paths[name] = str(_stack.enter_context(_resources.as_file(ref)))
    return _paths[name]


def demo_mesh() -> str:
    """Path of ``spot.obj``, the demo's reference mesh."""
    return path("spot.obj")


def rig() -> str:
    """Path of ``rig.json``, the default camera rig."""
    return path("rig.json")
