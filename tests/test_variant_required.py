"""FlexiCubes and Octree never set the process-wide Mitsuba variant; they refuse to run without a JIT AD one."""

import subprocess
import sys

SCRIPT = r"""
import mitsuba as mi
import mi_flexicubes as mf

def refused(make):
    try:
        make()
    except RuntimeError as e:
        return str(e)
    return None

for name, make in (("FlexiCubes", lambda: mf.FlexiCubes(4)), ("Octree", lambda: mf.Octree.uniform(2))):
    msg = refused(make)
    assert msg == (f"{name}: no Mitsuba variant is set; call mi_flexicubes.select_variant('llvm_ad_rgb') "
                   "(or mi.set_variant with a *_ad_* variant) first"), msg
    assert mi.variant() is None, mi.variant()
mi.set_variant("scalar_rgb")
for name, make in (("FlexiCubes", lambda: mf.FlexiCubes(4)), ("Octree", lambda: mf.Octree.uniform(2))):
    msg = refused(make)
    assert msg is not None and msg.startswith(f"{name}: the Mitsuba variant 'scalar_rgb' is not a JIT AD variant; "
                                              "call mi_flexicubes.select_variant('llvm_ad_rgb')"), msg
    assert "\n" not in msg and mi.variant() == "scalar_rgb"
mf.select_variant("llvm_ad_rgb")
assert mf.FlexiCubes(4).n_cubes == 64 and mf.Octree.uniform(2).n_leaves == 8
print("OK")
"""


def test_no_variant_side_effect():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "OK", r.stdout + r.stderr
