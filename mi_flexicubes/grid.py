r"""The regular grid: sizes, arithmetic indices and positions.

A grid of resolution ``(rx, ry, rz)`` over the box ``[bbox_min, bbox_max]``
has ``(rx+1)(ry+1)(rz+1)`` vertices and ``rx ry rz`` cubes. Both are numbered
with x fastest, as in Mitsuba's ``VolumeGrid`` (an array of shape
``(nz, ny, nx)`` indexed ``[z, y, x]``):

.. math::

    \mathrm{vertex}(i, j, k) = i + (r_x+1)\,(j + (r_y+1)\,k), \qquad
    \mathrm{cube}(i, j, k) = i + r_x\,(j + r_y\,k).

Cube ``(i, j, k)`` has corner ``c`` at vertex ``(i + c_x, j + c_y, k + c_z)``
with ``(c_x, c_y, c_z)`` from :data:`mi_flexicubes.tables.CORNER_OFFSETS`.
Vertex ``(i, j, k)`` sits at ``bbox_min + (i, j, k) * cell``, with
``cell = (bbox_max - bbox_min) / (rx, ry, rz)``; deformation moves it by at
most half a cell along each axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _parse_resolution(resolution) -> tuple[int, int, int]:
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


def _parse_bbox(bbox) -> tuple[np.ndarray, np.ndarray]:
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


@dataclass(frozen=True)
class Grid:
    """Sizes and index arithmetic of a regular grid (see the module docstring)."""

    res: tuple[int, int, int]
    bbox_min: np.ndarray
    bbox_max: np.ndarray

    @staticmethod
    def create(resolution, bbox=((-1, -1, -1), (1, 1, 1))) -> "Grid":
        lo, hi = _parse_bbox(bbox)
        return Grid(_parse_resolution(resolution), lo, hi)

    @property
    def cell(self) -> np.ndarray:
        """(3,) float: edge lengths of one cube."""
        return (self.bbox_max - self.bbox_min) / np.array(self.res, dtype=np.float64)

    @property
    def vertex_shape(self) -> tuple[int, int, int]:
        """``(nz, ny, nx)``: the shape of a per-vertex grid array, x fastest."""
        rx, ry, rz = self.res
        return (rz + 1, ry + 1, rx + 1)

    @property
    def cube_shape(self) -> tuple[int, int, int]:
        """``(rz, ry, rx)``: the shape of a per-cube grid array, x fastest."""
        rx, ry, rz = self.res
        return (rz, ry, rx)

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
