"""The same code in cuda_ad_rgb (skipped where no CUDA device is usable)."""

import os
import subprocess
import sys

import numpy as np
import pytest

import drjit as dr

pytestmark = pytest.mark.skipif(not dr.has_backend(dr.JitBackend.CUDA), reason="no CUDA device")

SCRIPT = r"""
import sys, numpy as np
import mi_flexicubes as mf
mf.select_variant(sys.argv[1])
import drjit as dr, mitsuba as mi
if sys.argv[3] == "grid":
    fc = mf.FlexiCubes(24)
    nv, nc, pts = fc.n_vertices, fc.n_cubes, fc.grid_vertices.numpy().T
else:  # an octree refined in half of the box
    fc, _ = mf.Octree.uniform(12).refine_where(lambda lo, size: lo[:, 0] < 0)
    nv, nc, pts = fc.n_vertices, fc.n_leaves, fc.vertices
rng = np.random.default_rng(0)
s = np.linalg.norm(pts, axis=1) - 0.6 + rng.normal(0, 0.02, nv)
w = dict(alpha=rng.normal(size=nc * 8), beta=rng.normal(size=nc * 12),
         gamma=rng.normal(size=nc), deform=rng.normal(size=nv * 3) * 0.3)
x = {k: mi.Float(v.astype(np.float32)) for k, v in w.items()}
sd = mi.Float(s.astype(np.float32))
for v in list(x.values()) + [sd]:
    dr.enable_grad(v)
m = fc.extract(sd, training=True, **x)
dr.backward(dr.sum(dr.squared_norm(m.vertices)) + dr.mean(m.l_dev))
v, f = m.numpy()
np.savez(sys.argv[2], v=v, f=f, g=dr.grad(sd).numpy(), ga=dr.grad(x["alpha"]).numpy())
"""


@pytest.mark.parametrize("kind", ["grid", "octree"])
def test_cuda_matches_llvm(tmp_path, kind):
    out = {}
    for variant in ("llvm_ad_rgb", "cuda_ad_rgb"):
        path = tmp_path / f"{variant}.npz"
        r = subprocess.run([sys.executable, "-c", SCRIPT, variant, str(path), kind], capture_output=True,
                           text=True, timeout=600, env=dict(os.environ))
        assert r.returncode == 0, r.stderr
        out[variant] = np.load(path)
    a, b = out["llvm_ad_rgb"], out["cuda_ad_rgb"]
    np.testing.assert_array_equal(a["f"], b["f"])
    np.testing.assert_allclose(a["v"], b["v"], atol=1e-5)
    np.testing.assert_allclose(a["g"], b["g"], atol=1e-4, rtol=1e-3)
    np.testing.assert_allclose(a["ga"], b["ga"], atol=1e-4, rtol=1e-3)
