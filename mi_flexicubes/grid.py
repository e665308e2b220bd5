r"""The regular grid: sizes, arithmetic indices, positions and memory.

A grid of resolution ``(rx, ry, rz)`` over the box ``[bbox_min, bbox_max]``
has ``(rx+1)(ry+1)(rz+1)`` vertices and ``rx ry rz`` cubes. Both are numbered
with x fastest, as in Mitsuba's ``VolumeGrid``:

.. math::

    \mathrm{vertex}(i, j, k) = i + (r_x+1)\,(j + (r_y+1)\,k), \qquad
    \mathrm{cube}(i, j, k) = i + r_x\,(j + r_y\,k).

Grid-shaped arrays are indexed ``[i, j, k] = [x, y, z]`` (numpy's
``indexing="ij"``): shape :attr:`Grid.vertex_shape` ``= (nx, ny, nz)`` per
vertex (``n = r + 1``) and :attr:`Grid.cube_shape` ``= (rx, ry, rz)`` per cube;
their C order is z fastest, the transpose of the flat numbering above
(:mod:`mi_flexicubes.inputs` re-orders them).

Cube ``(i, j, k)`` has corner ``c`` at vertex ``(i + c_x, j + c_y, k + c_z)``
with ``(c_x, c_y, c_z)`` from :data:`mi_flexicubes.tables.CORNER_OFFSETS`.
Vertex ``(i, j, k)`` sits at ``bbox_min + (i, j, k) * cell``, with
``cell = (bbox_max - bbox_min) / (rx, ry, rz)``; deformation moves it by at
most half a cell along each axis.

Size limits: Dr.Jit arrays hold at most :data:`MAX_ARRAY_SIZE` ``= 2^32 - 1``
entries (32-bit indices), and the largest flat arrays of an extraction are
beta (12 per cube) and the deformation (3 per vertex), so a grid needs
``max(12 rx ry rz, 3 (rx+1)(ry+1)(rz+1)) <= 2^32 - 1``: at most 710 cubes per
axis for a cubic grid. :meth:`Grid.create` refuses larger grids.

Memory: :meth:`Grid.memory_estimate` gives the bytes an extraction needs at
its peak, beyond the process's own footprint (Python, Mitsuba, compiled
kernels). With ``P = 4 (4 N_v + 21 N_c)`` bytes of float32 parameters (sdf 1
and deform 3 per vertex; alpha 8, beta 12 and gamma 1 per cube) and ``o = 1``
when an optimiser (Adam) is stepped, ``o = 0`` otherwise,

.. math::

    M = M_0 + \mu \max\big((1 + 2o)\,P + D\,N_c,\;
                           [\mathrm{training}]\,((2 + 5o)\,P + T\,N_c)\big):

the extraction holds the parameters (and Adam's two moments) and its dense
per-cube pass (``D`` bytes per cube: configurations, compaction, the cached
grid positions); a backward pass holds the parameters and their gradients
(and the moments), and an Adam step writes new parameters and moments beside
the old ones (``T`` bytes per cube of AD temporaries). ``D``, ``T`` and
``M_0`` were measured on the LLVM backend (peak resident memory of an
extraction, its backward pass and Adam steps), ``\mu`` is a safety margin.
:func:`check_memory` compares ``M`` with the memory available.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

#: the most entries of one Dr.Jit array (32-bit sizes and indices)
MAX_ARRAY_SIZE = 2**32 - 1
#: the memory model of :meth:`Grid.memory_estimate` (module docstring): ``D``
#: and ``T`` in bytes per cube, ``M_0`` in bytes, the margin ``mu``
_DENSE_BYTES_PER_CUBE = 115
_BACKWARD_BYTES_PER_CUBE = 30
_BASE_BYTES = 64 * 2**20
_MARGIN = 1.2


def parse_resolution(resolution) -> tuple[int, int, int]:
    if isinstance(resolution, (int, np.integer)) and not isinstance(resolution, bool):
        res = (int(resolution),) * 3
    else:
        try:
            res = tuple(resolution)
        except TypeError:
            res = ()
        if len(res) != 3 or not all(
            isinstance(r, (int, np.integer)) and not isinstance(r, bool) for r in res
        ):
            raise ValueError(
                f"resolution: expected an int or a tuple of 3 ints (rx, ry, rz), got {resolution!r}"
            )
        res = tuple(int(r) for r in res)
    if min(res) < 1:
        raise ValueError(f"resolution: every entry must be >= 1, got {res}")
    return res


def parse_bbox(bbox) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bbox)
    except (TypeError, ValueError):
        raise ValueError(f"bbox: expected ((xmin, ymin, zmin), (xmax, ymax, zmax)), got {bbox!r}") from None
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"bbox: expected two points of 3 coordinates, got {bbox!r}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"bbox: coordinates must be finite, got {bbox!r}")
    if np.any(lo >= hi):
        raise ValueError(f"bbox: expected min < max on every axis, got min={lo.tolist()} max={hi.tolist()}")
    return lo, hi


def largest_flat_array(res) -> tuple[int, str]:
    """``(entries, name)`` of the largest flat array of an extraction on a
    grid of resolution ``res``: beta (12 per cube) or deform (3 per vertex)."""
    rx, ry, rz = (int(r) for r in res)
    beta, deform = 12 * rx * ry * rz, 3 * (rx + 1) * (ry + 1) * (rz + 1)
    return (beta, "beta (12 per cube)") if beta >= deform else (deform, "deform (3 per vertex)")


def _largest_cubic_resolution() -> int:
    r = int(round((MAX_ARRAY_SIZE / 12) ** (1 / 3))) + 2
    while largest_flat_array((r,) * 3)[0] > MAX_ARRAY_SIZE:
        r -= 1
    return r


#: the largest ``r`` for which an ``r x r x r`` grid fits :data:`MAX_ARRAY_SIZE`
MAX_CUBIC_RESOLUTION = _largest_cubic_resolution()


def check_size(res) -> None:
    """ValueError naming ``resolution`` when a grid's largest flat array
    would exceed :data:`MAX_ARRAY_SIZE` entries (checked before anything is
    allocated)."""
    n, name = largest_flat_array(res)
    if n > MAX_ARRAY_SIZE:
        raise ValueError(
            f"resolution: a {'x'.join(str(int(r)) for r in res)} grid needs {n} entries for {name}, more than "
            f"Dr.Jit's array limit of {MAX_ARRAY_SIZE}; the largest cubic resolution that fits is "
            f"{MAX_CUBIC_RESOLUTION}")


@dataclass(frozen=True)
class Grid:
    """Sizes and index arithmetic of a regular grid (see the module docstring)."""

    res: tuple[int, int, int]
    bbox_min: np.ndarray
    bbox_max: np.ndarray

    def __post_init__(self):
        check_size(self.res)

    @staticmethod
    def create(resolution, bbox=((-1, -1, -1), (1, 1, 1))) -> "Grid":
        lo, hi = parse_bbox(bbox)
        return Grid(parse_resolution(resolution), lo, hi)

    @property
    def cell(self) -> np.ndarray:
        """(3,) float: edge lengths of one cube."""
        return (self.bbox_max - self.bbox_min) / np.array(self.res, dtype=np.float64)

    @property
    def vertex_shape(self) -> tuple[int, int, int]:
        """``(nx, ny, nz)``: the shape of a per-vertex grid array, indexed ``[x, y, z]``."""
        rx, ry, rz = self.res
        return (rx + 1, ry + 1, rz + 1)

    @property
    def cube_shape(self) -> tuple[int, int, int]:
        """``(rx, ry, rz)``: the shape of a per-cube grid array, indexed ``[x, y, z]``."""
        return tuple(self.res)

    @property
    def n_vertices(self) -> int:
        return int(np.prod(self.vertex_shape))

    @property
    def n_cubes(self) -> int:
        return int(np.prod(self.cube_shape))

    @property
    def vertex_strides(self) -> tuple[int, int, int]:
        rx, ry, _ = self.res
        return (1, rx + 1, (rx + 1) * (ry + 1))

    @property
    def cube_strides(self) -> tuple[int, int, int]:
        rx, ry, _ = self.res
        return (1, rx, rx * ry)

    def vertex_positions_numpy(self) -> np.ndarray:
        """((nx ny nz), 3) float64: undeformed vertex positions in grid order."""
        axes = [self.bbox_min[a] + np.arange(self.res[a] + 1) * self.cell[a] for a in range(3)]
        z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)

    def memory_estimate(self, training: bool = True, optimizer: bool = True) -> int:
        """Bytes an extraction on this grid needs at its peak (see the module
        docstring): inference, or with ``training`` a differentiable
        extraction and its backward pass, and with ``optimizer`` (only with
        ``training``) Adam steps on all five parameters. Allocates nothing."""
        nv, nc = self.n_vertices, self.n_cubes
        params = 4 * (4 * nv + 21 * nc)
        o = 1 if (training and optimizer) else 0
        peak = (1 + 2 * o) * params + _DENSE_BYTES_PER_CUBE * nc
        if training:
            peak = max(peak, (2 + 5 * o) * params + _BACKWARD_BYTES_PER_CUBE * nc)
        return int(_BASE_BYTES + _MARGIN * peak)


def available_memory() -> int | None:
    """Bytes of memory available to new allocations: ``MemAvailable`` of
    ``/proc/meminfo``, else the free physical pages (``os.sysconf``); None
    where neither is known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(grid, training: bool = True, optimizer: bool = True, available: int | None = None) -> int:
    """Raise :class:`MemoryError` (one line naming ``resolution``) when
    :meth:`Grid.memory_estimate` exceeds the memory available
    (:func:`available_memory`, or ``available`` bytes where given); return
    the estimate otherwise. ``grid``: a :class:`Grid` or an object holding
    one as ``.grid`` (a :class:`~mi_flexicubes.FlexiCubes`). Allocates nothing."""
    g = getattr(grid, "grid", grid)
    if not isinstance(g, Grid):
        raise ValueError(f"grid: expected a Grid or a FlexiCubes, got {type(grid).__name__}")
    need = g.memory_estimate(training, optimizer)
    avail = available_memory() if available is None else int(available)
    if avail is not None and need > avail:
        what = "training with Adam" if training and optimizer else ("training" if training else "extraction")
        raise MemoryError(
            f"resolution: {what} on a {'x'.join(map(str, g.res))} grid needs about {need / 2**30:.1f} GiB, "
            f"more than the {avail / 2**30:.1f} GiB of memory available")
    return need
