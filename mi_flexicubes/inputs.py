r"""Checking and flattening the per-vertex and per-cube input arrays.

Every input becomes one flat ``mi.Float`` in the package's layout (item
fastest-varying last: ``index = item * channels + channel``, items in grid
order, x fastest: item ``i + nx (j + ny k)`` is vertex or cube ``(i, j, k)``).
Accepted forms, for ``n`` items of ``ch`` channels on a grid whose per-item
array shape is ``grid_shape`` (``(nx, ny, nz)`` for vertices, ``(rx, ry, rz)``
for cubes, :attr:`mi_flexicubes.grid.Grid.vertex_shape` and
:attr:`~mi_flexicubes.grid.Grid.cube_shape`):

* a flat Dr.Jit ``Float`` of width ``n * ch`` (kept as is, gradients included);
* a Dr.Jit ``TensorXf`` or a numpy array of shape ``(n * ch,)`` or ``(n, ch)``,
  items in grid order (kept as is);
* a Dr.Jit ``TensorXf`` or a numpy array of shape ``grid_shape + (ch,)`` or,
  with ``ch == 1``, ``grid_shape``, indexed ``[x, y, z]`` (``[x, y, z, c]``):
  numpy's ``indexing="ij"`` convention, as from
  ``np.meshgrid(xs, ys, zs, indexing="ij")`` or scikit-image. Its C order is
  z fastest, so it is re-ordered,

  .. math::

      \mathrm{out}[(i + n_x (j + n_y k))\,ch + c] = a[((i\,n_y + j)\,n_z + k)\,ch + c],

  by a transpose for numpy and by a Dr.Jit gather (differentiable: its
  adjoint scatters the gradient back to the tensor's entries) for a
  ``TensorXf``. A flat numpy array ``f`` in grid order is
  ``f.reshape(nz, ny, nx).transpose(2, 1, 0)`` in this layout;
* with ``ch == 3``, a Dr.Jit 3-vector (``mi.Vector3f``, ``mi.Point3f``) of width ``n``.

Anything else raises :class:`ValueError` naming the argument.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .grid import MAX_ARRAY_SIZE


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
    if n * ch > MAX_ARRAY_SIZE:
        raise ValueError(f"{name}: {n} items x {ch} channels = {n * ch} values, more than Dr.Jit's "
                         f"array limit of {MAX_ARRAY_SIZE}")
    if isinstance(value, mi.TensorXf):
        if tuple(value.shape) not in shapes:
            raise ValueError(f"{name}: expected shape {_describe(shapes)}, got {tuple(value.shape)}")
        flat = value.array if len(value.shape) <= 2 else _xyz_to_flat(value.array, grid_shape, ch)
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
        if arr.ndim > 2:  # [x, y, z(, c)] -> [z, y, x(, c)]: C order is then x fastest
            arr = arr.transpose((2, 1, 0) + tuple(range(3, arr.ndim)))
        flat = mi.Float(np.ascontiguousarray(arr).ravel())
    return flat


def _xyz_to_flat(src, grid_shape: tuple, ch: int):
    """The entries of a C-order ``(nx, ny, nz, ch)`` array (flat ``src``,
    z fastest) in the package's layout (x fastest), by one differentiable
    gather (see the module docstring); the indices are a permutation, so the
    adjoint is a plain scatter."""
    nx, ny, nz = (int(d) for d in grid_shape)
    idx = dr.arange(mi.UInt32, nx * ny * nz * ch)
    item, c = (idx, 0) if ch == 1 else (idx // ch, idx % ch)
    i = item % nx
    t = item // nx
    j, k = t % ny, t // ny
    return dr.gather(mi.Float, src, ((i * ny + j) * nz + k) * ch + c, mode=dr.ReduceMode.Permute)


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
    ``cell_shape``: the ``[x, y, z]`` grid shapes also accepted, ``(nx, ny, nz)``
    and ``(rx, ry, rz)``, None where there is none):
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
