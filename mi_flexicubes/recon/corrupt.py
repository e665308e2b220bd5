r"""Imperfect inputs: the errors of photographed masks and estimated poses,
applied to perfect ones (the benchmark of masks and cameras with errors,
``scripts/bench_imperfect.py``). NumPy only, deterministic given ``rng``.

Masks are (H, W) arrays read as binary (above 0.5: the object); every
function returns a new boolean array of the same shape.

* :func:`erode` / :func:`dilate`: morphology with the disc of radius ``px``,
  :math:`D_r = \{(d_y, d_x) \in \mathbb{Z}^2 : d_y^2 + d_x^2 \le r^2\}`:
  :math:`(M \ominus D_r)(p) = \bigwedge_{d \in D_r} M(p + d)`,
  :math:`(M \oplus D_r)(p) = \bigvee_{d \in D_r} M(p + d)`, outside the image
  counting as background (for r = 2: the 13 offsets of a 5x5 diamond);
* :func:`salt_and_pepper`: ``round(share * H * W)`` distinct pixels flipped;
* :func:`remove_chunk`: a disc centred on a random object pixel removed,
  its radius the one whose removed object pixels come closest to
  ``share`` of the object's;
* :func:`perturb_pose`: a camera-to-world matrix rotated about its own
  centre and moved (the error of an estimated pose).
"""

from __future__ import annotations

import numpy as np


def _binary(mask, name="mask") -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) array, got shape {m.shape}")
    return m > 0.5 if m.dtype != bool else m.copy()


def _px(px) -> int:
    if not (isinstance(px, (int, np.integer)) and px >= 0):
        raise ValueError(f"px: expected an integer >= 0, got {px!r}")
    return int(px)


def _share(share) -> float:
    s = float(share)
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"share: expected a fraction in [0, 1], got {share!r}")
    return s


def disc_offsets(px: int) -> np.ndarray:
    """(K, 2) integer offsets ``(dy, dx)`` of the disc
    :math:`d_y^2 + d_x^2 \\le px^2` (the structuring element)."""
    r = _px(px)
    d = np.arange(-r, r + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    keep = dy ** 2 + dx ** 2 <= r * r
    return np.stack([dy[keep], dx[keep]], 1)


def _shifted(m, px, combine, start):
    """``combine`` over the disc's offsets of ``m`` shifted by each (outside:
    background)."""
    r = _px(px)
    h, w = m.shape
    pad = np.zeros((h + 2 * r, w + 2 * r), bool)
    pad[r:r + h, r:r + w] = m
    out = np.full((h, w), start, bool)
    for dy, dx in disc_offsets(r):
        combine(out, pad[r + dy:r + dy + h, r + dx:r + dx + w], out=out)
    return out


def erode(mask, px: int) -> np.ndarray:
    """The mask eroded by the disc of radius ``px``: a pixel stays object
    where every pixel within distance ``px`` is object (the boundary ring of
    width ``px`` removed)."""
    return _shifted(_binary(mask), px, np.logical_and, True)


def dilate(mask, px: int) -> np.ndarray:
    """The mask dilated by the disc of radius ``px``: a pixel becomes object
    where any pixel within distance ``px`` is (a ring of width ``px`` added
    around the object)."""
    return _shifted(_binary(mask), px, np.logical_or, False)


def salt_and_pepper(mask, share: float, rng) -> np.ndarray:
    """The mask with ``round(share * H * W)`` distinct pixels, drawn
    uniformly by ``rng`` (a ``numpy.random.Generator``), flipped (object to
    background and back)."""
    m = _binary(mask)
    n = int(round(_share(share) * m.size))
    flat = m.reshape(-1)
    idx = rng.choice(m.size, size=n, replace=False)
    flat[idx] = ~flat[idx]
    return m


def remove_chunk(mask, share: float, rng) -> np.ndarray:
    """The mask with a disc removed: centred on an object pixel drawn
    uniformly by ``rng``, of the radius that
    removes the count of object pixels closest to ``share`` of the object's
    area (pixels whose centres lie within the radius of the centre's). An
    empty mask is returned unchanged."""
    m = _binary(mask)
    s = _share(share)
    ys, xs = np.nonzero(m)
    if not len(ys):
        return m
    k = int(rng.integers(len(ys)))
    d2 = (ys - ys[k]) ** 2 + (xs - xs[k]) ** 2
    target = s * len(ys)
    # the object pixels removed at radius r: #(d2 <= r^2), a step function
    # of r; each distinct distance is a radius with its count
    radii2, n_at = np.unique(d2, return_counts=True)
    counts = np.cumsum(n_at)
    j = int(np.argmin(np.abs(counts - target)))
    if abs(counts[j] - target) >= target:  # removing nothing is closer
        return m
    r2 = int(radii2[j])
    h, w = m.shape
    yy, xx = np.mgrid[0:h, 0:w]
    m[(yy - ys[k]) ** 2 + (xx - xs[k]) ** 2 <= r2] = False
    return m


def rotation(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about the unit vector ``axis``
    (Rodrigues: :math:`R = I + \\sin\\theta K + (1 - \\cos\\theta) K^2`, ``K``
    the cross-product matrix of the axis)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(float(degrees))
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def perturb_pose(to_world, degrees: float, share: float, rng) -> np.ndarray:
    """The (4, 4) camera-to-world matrix ``to_world`` with the error of an
    estimated pose: its orientation rotated by ``degrees`` about an axis
    through the camera's centre ``c`` (uniform on the sphere, from ``rng``),
    :math:`R' = R_a R`, and the centre moved by ``share`` of its distance to
    the origin in a uniform direction ``u``,
    :math:`c' = c + \\mathrm{share}\\,\\lVert c \\rVert\\, u`. Still a rigid
    transform (the angle between ``R'`` and ``R`` is ``degrees``,
    :math:`\\lVert c' - c \\rVert = \\mathrm{share}\\,\\lVert c \\rVert`)."""
    T = np.asarray(to_world, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"to_world: expected a (4, 4) matrix, got shape {T.shape}")
    if not np.isfinite(float(degrees)):
        raise ValueError(f"degrees: expected a finite angle, got {degrees!r}")
    s = float(share)
    if not (np.isfinite(s) and s >= 0):
        raise ValueError(f"share: expected a fraction >= 0, got {share!r}")
    out = T.copy()
    out[:3, :3] = rotation(_unit(rng), degrees) @ T[:3, :3]
    c = T[:3, 3]
    out[:3, 3] = c + s * np.linalg.norm(c) * _unit(rng)
    return out
