"""Variant selection refuses libLLVM < 17 with a clear error, never the LLVM crash."""

import os
import subprocess
import sys

import pytest

from mi_flexicubes.variant import find_libllvm

CHECK = ("import mi_flexicubes as mf\n"
         "try:\n    mf.select_variant('llvm_ad_rgb')\nexcept RuntimeError as e:\n    print('ERR', e)\n"
         "else:\n    import drjit as dr, mitsuba as mi\n    print('OK', dr.minimum(mi.Float([1, 3]), 2.0))\n")


def _run(env_path):
    env = dict(os.environ)
    env["DRJIT_LIBLLVM_PATH"] = env_path
    return subprocess.run([sys.executable, "-c", CHECK], env=env, capture_output=True, text=True, timeout=300)


def test_old_llvm_is_refused():
    old = [p for v, p in find_libllvm() if v < 17]
    if not old:
        pytest.skip("no libLLVM < 17 on this machine")
    r = _run(old[0])
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ERR") and "libllvm19" in r.stdout and "too old" in r.stdout


def test_missing_llvm_is_refused(tmp_path):
    r = _run(str(tmp_path / "libLLVM-99.so"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ERR") and "no libLLVM" in r.stdout


def test_default_choice_runs():
    env = {k: v for k, v in os.environ.items() if k != "DRJIT_LIBLLVM_PATH"}
    r = subprocess.run([sys.executable, "-c", CHECK], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("OK [1, 2]"), r.stdout


SWITCH = """
import numpy as np, mitsuba as mi
import mi_flexicubes as mf
from mi_flexicubes.octree import Octree
mf.select_variant('llvm_ad_rgb')
fc, tree = mf.FlexiCubes(4), Octree.uniform(3)
a = fc.grid_vertices.numpy()
va, fa = tree.extract(tree.sample(mf.sdf.sphere)).numpy()
mi.set_variant('llvm_ad_mono')
p = fc.grid_vertices
assert type(p) is mi.Point3f, type(p)
assert np.array_equal(p.numpy(), a)
vb, fb = tree.extract(tree.sample(mf.sdf.sphere)).numpy()
assert np.allclose(va, vb) and np.array_equal(fa, fb)
print('OK')
"""


def test_cached_arrays_follow_a_variant_change():
    """FlexiCubes' grid vertices and an Octree's topology arrays are built
    again in a new variant, not reused from the old one's backend."""
    r = subprocess.run([sys.executable, "-c", SWITCH], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-2000:]
