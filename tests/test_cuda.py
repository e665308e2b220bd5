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
fc = mf.FlexiCubes(24)
rng = np.random.default_rng(0)
s = (dr.norm(fc.grid_vertices) - 0.6).numpy() + rng.normal(0, 0.02, fc.n_vertices)
w = dict(alpha=rng.normal(size=fc.n_cubes * 8), beta=rng.normal(size=fc.n_cubes * 12),
         gamma=rng.normal(size=fc.n_cubes), deform=rng.normal(size=fc.n_vertices * 3) * 0.3)
x = {k: mi.Float(v.astype(np.float32)) for k, v in w.items()}
sd = mi.Float(s.astype(np.float32))
for v in list(x.values()) + [sd]:
    dr.enable_grad(v)
m = fc.extract(sd, training=True, **x)
dr.backward(dr.sum(dr.squared_norm(m.vertices)) + dr.mean(m.l_dev))
v, f = m.numpy()
np.savez(sys.argv[2], v=v, f=f, g=dr.grad(sd).numpy(), ga=dr.grad(x["alpha"]).numpy())
"""


def test_cuda_matches_llvm(tmp_path):
    out = {}
    for variant in ("llvm_ad_rgb", "cuda_ad_rgb"):
        path = tmp_path / f"{variant}.npz"
        r = subprocess.run([sys.executable, "-c", SCRIPT, variant, str(path)], capture_output=True,
                           text=True, timeout=600, env=dict(os.environ))
        assert r.returncode == 0, r.stderr
        out[variant] = np.load(path)
    a, b = out["llvm_ad_rgb"], out["cuda_ad_rgb"]
    np.testing.assert_array_equal(a["f"], b["f"])
    np.testing.assert_allclose(a["v"], b["v"], atol=1e-5)
    np.testing.assert_allclose(a["g"], b["g"], atol=1e-4, rtol=1e-3)
    np.testing.assert_allclose(a["ga"], b["ga"], atol=1e-4, rtol=1e-3)
