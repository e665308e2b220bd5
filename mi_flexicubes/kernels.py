"""Small whole-array helpers that several extraction modules share.

* :func:`per_variant`: a cache of a zero-argument builder per Mitsuba
  variant (Dr.Jit arrays belong to one backend);
* :func:`gather_var`: ``dr.gather`` whose adjoint compiles once for every
  source width;
* :func:`sel3`: pick one of three arrays per lane;
* :func:`compact`: the per-surface-cube copy of a dense per-cube array,
  with a parallel adjoint (:class:`SurfaceCompact`).
"""

from __future__ import annotations

import functools

import drjit as dr
import mitsuba as mi


def per_variant(build):
    """Decorate a zero-argument function: its result is computed once per
    Mitsuba variant and cached (``fn.cache``, keyed by the variant name)."""
    cache: dict = {}

    @functools.wraps(build)
    def get():
        key = mi.variant()
        if key not in cache:
            cache[key] = build()
        return cache[key]

    get.cache = cache
    return get


def gather_var(dtype, source, index, active=True):
    """``dr.gather`` from an array whose width changes between extractions.

    The adjoint of a gather is a scatter-add; with Dr.Jit's default mode on
    the LLVM backend (``Expand``) the source's width becomes a literal of the
    compiled kernel, so an optimisation whose surface changes size would
    compile new kernels every step. ``Local`` (pre-reduced atomics) does not.
    """
    return dr.gather(dtype, source, index, active, mode=dr.ReduceMode.Local)


def sel3(a, x, y, z):
    """``(x, y, z)[a]`` for a per-lane axis index ``a``."""
    return dr.select(a == 0, x, dr.select(a == 1, y, z))


def surface_index(surf, k):
    """Dense index ``surf[s] k + j`` of entry j of surface cube s (width S k)."""
    idx = dr.arange(mi.UInt32, dr.width(surf) * k)
    s = idx // k
    return dr.gather(mi.UInt32, surf, s) * k + (idx - s * k)


def parallel_zeros(n):
    """A materialised zero array of width n, written by a parallel kernel
    (Dr.Jit's host memset is single-threaded: about 4x slower here)."""
    zero = dr.opaque(mi.Float, 0.0, 1)
    out = dr.gather(mi.Float, zero, dr.zeros(mi.UInt32, n))
    dr.eval(out)
    return out


class SurfaceCompact(dr.CustomOp):
    r"""Gather ``k`` values per surface cube from a dense per-cube array.

    ``out[s k + j] = src[surf[s] k + j]``. Surface cubes are distinct, so the
    adjoint is a plain scatter of ``grad_out`` into a zero array, which is
    written here by a parallel kernel instead of Dr.Jit's single-threaded
    memset: for alpha and beta at 256^3 that is 1.3 GB of gradient per step.
    """

    def eval(self, src, surf, k):
        self.k, self.n, self.surf = k, dr.width(src), surf
        return dr.gather(mi.Float, src, self._index())

    def _index(self):
        return surface_index(self.surf, self.k)

    def forward(self):
        self.set_grad_out(dr.gather(mi.Float, self.grad_in("src"), self._index()))

    def backward(self):
        g = parallel_zeros(self.n)
        dr.scatter(g, self.grad_out(), self._index())
        self.set_grad_in("src", g)

    def name(self):
        return "SurfaceCompact"


def compact(src, k, surf):
    """Per-surface-cube copy of a dense per-cube array (None stays None)."""
    if src is None:
        return None
    if not dr.grad_enabled(src):
        return dr.gather(mi.Float, src, surface_index(surf, k))
    return dr.custom(SurfaceCompact, src, surf, k)
