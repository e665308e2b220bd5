"""Converting arrays between kaolin's FlexiCubes layout and this package's.

kaolin (``kaolin.ops.conversions.FlexiCubes``) numbers grid vertices and cubes
with z fastest, ``vertex = (ix (ny) + iy) nz + iz`` and
``cube = (ix ry + iy) rz + iz``, while this package numbers them with x
fastest (:mod:`mi_flexicubes.grid`). Cube corners are the same in both
(corner ``c`` at ``(c & 1, (c >> 1) & 1, (c >> 2) & 1)``). kaolin's 12 cube
edges are the corner pairs :data:`KAOLIN_EDGES`; they map onto this package's
edges (:data:`mi_flexicubes.tables.EDGE_CORNERS`) by their corners.
kaolin's z-fastest order is the C order of an array indexed ``[x, y, z]``, so
its sdf, deform, features, alpha and gamma reshaped to
:attr:`~mi_flexicubes.grid.Grid.vertex_shape` / ``cube_shape`` (plus the
channel axis) are also valid grid-shaped inputs as they are; beta needs the
edge permutation of :func:`from_kaolin_layout`, which returns flat arrays in
this package's order.

Both use the same activations for alpha, beta and gamma, and a deformation of
``tanh(d) * cell / 2`` (kaolin's examples: ``(1 - 1e-8) / (2 R) * tanh(d)`` on
the unit box), so raw weights and deformations carry over unchanged: weights
produced for kaolin's FlexiCubes (GET3D, TRELLIS, ...) drive this one.
"""

from __future__ import annotations

import numpy as np

from . import tables
from .grid import parse_resolution

#: kaolin's cube edges as corner pairs, in its edge order.
KAOLIN_EDGES = np.array([(0, 1), (1, 5), (4, 5), (0, 4), (2, 3), (3, 7), (6, 7), (2, 6),
                         (2, 0), (3, 1), (7, 5), (6, 4)], dtype=np.int64)


def _edge_permutation() -> np.ndarray:
    """perm[e] = kaolin edge index of this package's edge e."""
    ours = [frozenset(map(int, p)) for p in tables.EDGE_CORNERS]
    theirs = [frozenset(map(int, p)) for p in KAOLIN_EDGES]
    return np.array([theirs.index(p) for p in ours], dtype=np.int64)


_EDGE_PERM = _edge_permutation()
_PER_VERTEX = ("sdf", "deform", "features")
_PER_CUBE = {"alpha": 8, "beta": 12, "gamma": 1}


def _convert(name, value, res, to_ours: bool):
    arr = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value)
    rx, ry, rz = res
    dims = (rx + 1, ry + 1, rz + 1) if name in _PER_VERTEX else (rx, ry, rz)
    n = int(np.prod(dims))
    ch = 1 if arr.ndim == 1 else arr.shape[-1]
    if arr.ndim not in (1, 2) or arr.shape[0] != n:
        raise ValueError(f"{name}: expected shape ({n},) or ({n}, C) for resolution {res}, got {arr.shape}")
    if name in _PER_CUBE and ch != _PER_CUBE[name]:
        raise ValueError(f"{name}: expected {_PER_CUBE[name]} values per cube, got {ch}")
    if name == "deform" and ch != 3:
        raise ValueError(f"deform: expected 3 values per vertex, got {ch}")
    a = arr.reshape(n, ch)
    if to_ours:
        a = a.reshape(dims + (ch,)).transpose(2, 1, 0, 3).reshape(n, ch)
        if name == "beta":
            a = a[:, _EDGE_PERM]
    else:
        if name == "beta":
            inv = np.empty(12, np.int64)
            inv[_EDGE_PERM] = np.arange(12)
            a = a[:, inv]
        a = a.reshape(dims[::-1] + (ch,)).transpose(2, 1, 0, 3).reshape(n, ch)
    return a.reshape(arr.shape)


def from_kaolin_layout(resolution, **arrays) -> dict:
    """Re-order kaolin-layout arrays into this package's layout.

    Args:
        resolution: the grid resolution (int or ``(rx, ry, rz)``).
        **arrays: any of ``sdf`` ((Nv,)), ``deform`` ((Nv, 3)), ``features``
            ((Nv, C) or (Nv,)), ``alpha`` ((Nc, 8)), ``beta`` ((Nc, 12)),
            ``gamma`` ((Nc,)), as numpy arrays (or torch tensors) in kaolin's
            order. None values are passed through.

    Returns:
        dict of the same names with numpy arrays of the same shapes, in this
        package's order, ready for :meth:`FlexiCubes.extract`.
    """
    return _convert_all(resolution, arrays, True)


def to_kaolin_layout(resolution, **arrays) -> dict:
    """The inverse of :func:`from_kaolin_layout`."""
    return _convert_all(resolution, arrays, False)


def _convert_all(resolution, arrays, to_ours):
    res = parse_resolution(resolution)
    out = {}
    for name, value in arrays.items():
        if name not in _PER_VERTEX and name not in _PER_CUBE:
            raise ValueError(f"{name}: unknown array; expected one of {_PER_VERTEX + tuple(_PER_CUBE)}")
        out[name] = None if value is None else _convert(name, value, res, to_ours)
    return out
