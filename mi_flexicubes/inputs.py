"""Checking and flattening the per-vertex and per-cube input arrays.

Every input becomes one flat ``mi.Float`` in the package's layout (item
fastest-varying last: ``index = item * channels + channel``, items in grid
order, x fastest). Accepted forms, for ``n`` items of ``ch`` channels on a grid
whose per-item array shape is ``grid_shape`` (``(nz, ny, nx)`` for vertices,
``(rz, ry, rx)`` for cubes):

* a flat Dr.Jit ``Float`` of width ``n * ch`` (kept as is, gradients included);
* a Dr.Jit ``TensorXf`` or a numpy array of shape ``(n * ch,)``, ``(n, ch)``,
  ``grid_shape + (ch,)`` or, with ``ch == 1``, ``grid_shape``;
* with ``ch == 3``, a Dr.Jit 3-vector (``mi.Vector3f``, ``mi.Point3f``) of width ``n``.

Anything else raises :class:`ValueError` naming the argument.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np


def _shapes(n: int, ch: int, grid_shape: tuple | None) -> list[tuple]:
    shapes = [(n * ch,), (n, ch)]
    if grid_shape is None:  # items without a grid layout (octree vertices and leaves)
        return shapes if ch > 1 else shapes + [(n,)]
    shapes.append(tuple(grid_shape) + (ch,))
    if ch == 1:
        shapes.append(tuple(grid_shape))
    return shapes


def _describe(shapes) -> str:
    return " or ".join(str(s) for s in dict.fromkeys(shapes))


def as_flat(name: str, value, n: int, ch: int, grid_shape: tuple):
    """Convert ``value`` to a flat ``mi.Float`` of width ``n * ch``."""
    shapes = _shapes(n, ch, grid_shape)
    if isinstance(value, mi.TensorXf):
        if tuple(value.shape) not in shapes:
            raise ValueError(f"{name}: expected shape {_describe(shapes)}, got {tuple(value.shape)}")
        flat = value.array
    elif isinstance(value, mi.Float):
        if dr.width(value) != n * ch:
            raise ValueError(f"{name}: expected a Float of width {n * ch} ({n} x {ch}), got width {dr.width(value)}")
        flat = value
    elif dr.is_array_v(value) and dr.size_v(value) == 3 and dr.depth_v(value) == 2:
        if ch != 3:
            raise ValueError(f"{name}: expected {ch} channel(s) per item, got a 3-vector")
        if dr.width(value) != n:
            raise ValueError(f"{name}: expected {n} vectors, got {dr.width(value)}")
        flat = dr.ravel(mi.Vector3f(value))
    elif dr.is_array_v(value):
        raise ValueError(f"{name}: unsupported Dr.Jit type {type(value).__name__}; use mi.Float, mi.TensorXf or numpy")
    else:
        try:
            arr = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected an array of numbers, got {type(value).__name__}") from None
        if arr.shape not in shapes:
            raise ValueError(f"{name}: expected shape {_describe(shapes)}, got {arr.shape}")
        flat = mi.Float(np.ascontiguousarray(arr).ravel())
    return flat


def feature_channels(name: str, value, n: int, grid_shape: tuple) -> int:
    """Infer the channel count of a per-vertex feature array."""
    if isinstance(value, mi.TensorXf) or isinstance(value, np.ndarray) or isinstance(value, (list, tuple)):
        shape = tuple(value.shape) if hasattr(value, "shape") else np.asarray(value).shape
        if len(shape) == 2 and shape[0] == n:
            return int(shape[1])
        if grid_shape is None:  # octree vertices: no grid layout
            if shape == (n,):
                return 1
            raise ValueError(f"{name}: expected shape ({n}, C) or ({n},), got {shape}")
        if len(shape) == 4 and shape[:3] == tuple(grid_shape):
            return int(shape[3])
        if shape in ((n,), tuple(grid_shape)):
            return 1
        raise ValueError(
            f"{name}: expected shape ({n}, C), {tuple(grid_shape) + ('C',)} or ({n},), got {shape}"
        )
    if isinstance(value, mi.Float):
        if dr.width(value) % n != 0 or dr.width(value) == 0:
            raise ValueError(f"{name}: a flat Float must have a width that is a multiple of {n}, got {dr.width(value)}")
        return dr.width(value) // n
    if dr.is_array_v(value) and dr.depth_v(value) == 2 and dr.size_v(value) == 3:
        return 3
    raise ValueError(f"{name}: expected mi.TensorXf, mi.Float, a 3-vector or numpy, got {type(value).__name__}")


def extraction_inputs(n_vertices: int, n_cells: int, vertex_shape, cell_shape, *, sdf, alpha=None, beta=None,
                      gamma=None, deform=None, features=None, weight_scale: float = 0.99) -> dict:
    """The checked, flat inputs of an extraction (``vertex_shape`` /
    ``cell_shape``: the grid layouts also accepted, None where there is none):
    ``sdf``, ``alpha``, ``beta``, ``gamma``, ``deform``, ``features`` (flat
    ``mi.Float`` or None), ``n_features`` and ``weight_scale``."""
    nv, nc, vs, cs = n_vertices, n_cells, vertex_shape, cell_shape
    inp = dict(
        sdf=as_flat("sdf", sdf, nv, 1, vs),
        alpha=None if alpha is None else as_flat("alpha", alpha, nc, 8, cs),
        beta=None if beta is None else as_flat("beta", beta, nc, 12, cs),
        gamma=None if gamma is None else as_flat("gamma", gamma, nc, 1, cs),
        deform=None if deform is None else as_flat("deform", deform, nv, 3, vs),
        features=None, n_features=0, weight_scale=float(weight_scale),
    )
    if features is not None:
        nf = feature_channels("features", features, nv, vs)
        inp["features"] = as_flat("features", features, nv, nf, vs)
        inp["n_features"] = nf
    _check_finite({k: inp[k] for k in ("sdf", "alpha", "beta", "gamma", "deform", "features") if inp[k] is not None})
    return inp


def _check_finite(arrays: dict) -> None:
    """Raise naming the first of ``arrays`` (name -> flat ``mi.Float``) that
    holds NaN or Inf; the counts are evaluated together, one synchronisation."""
    arrays = {k: v for k, v in arrays.items() if dr.width(v) > 0}
    if not arrays:
        return
    counts = {k: dr.count(~dr.isfinite(dr.detach(v))) for k, v in arrays.items()}
    dr.eval(*counts.values())
    for name, c in counts.items():
        bad = int(c[0] if dr.is_array_v(c) else c)
        if bad > 0:
            raise ValueError(f"{name}: expected finite values, found {bad} NaN or Inf")
