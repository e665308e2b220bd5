"""The thin built-in shapes: closed, one piece, the analytic volume, and
parts as thin as stated."""

import numpy as np
import pytest

import mi_flexicubes as mf
from mi_flexicubes import sdf as sdfs
from mi_flexicubes.cli import SHAPE_NAMES
from mi_flexicubes.metrics import count_components


def test_the_command_line_names_every_built_in_shape():
    assert set(SHAPE_NAMES) == set(sdfs.SHAPES)


@pytest.mark.parametrize("name", ["plate", "blade", "wireframe", "ring"])
def test_thin_shapes_extract_closed_and_in_one_piece(name):
    import mitsuba as mi
    import trimesh

    fc = mf.FlexiCubes(96)
    f, grad = sdfs.get(name)
    s = f(fc.grid_vertices)
    v, faces = fc.extract(s, training=False, grad_func=grad).numpy()
    m = trimesh.Trimesh(v, faces, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert count_components(v, faces) == 1
    # inside the fit's box of longest side 1.8
    assert np.all(np.abs(v) < 0.95)
    # the gradient is the SDF's: a finite difference at points near the surface
    rng = np.random.default_rng(0)
    p = v[rng.choice(len(v), 200)] + rng.normal(0, 0.01, (200, 3))
    P = mi.Point3f(*[mi.Float(c) for c in p.T])
    g = np.stack([c.numpy() for c in grad(P)], 1)
    h = 1e-3
    fd = np.stack([(f(P + mi.Vector3f(*(float(x) for x in np.eye(3)[k] * h))).numpy() - f(P - mi.Vector3f(*(float(x) for x in np.eye(3)[k] * h))).numpy())
                   / (2 * h) for k in range(3)], 1)
    close = np.linalg.norm(g - fd, axis=1) < 1e-2
    assert close.mean() > 0.9  # away from the creases, where the SDF has no gradient


def test_the_plate_is_as_thick_as_stated():
    plate = sdfs.thin_shapes(0.0625)["plate"]
    import mitsuba as mi

    R = plate.rotation
    normal = R[:, 2]  # the plate's local z in world space
    t = np.linspace(-0.05, 0.05, 1001)
    p = np.outer(t, normal)
    d = plate(mi.Point3f(*[mi.Float(c) for c in p.T])).numpy()
    inside = t[d < 0]
    assert inside.max() - inside.min() == pytest.approx(0.0625, abs=2e-4)
    # the volume of the extracted plate is that of the box
    fc = mf.FlexiCubes(128)
    v, faces = fc.extract(plate(fc.grid_vertices), training=False, grad_func=plate.grad).numpy()
    import trimesh

    assert trimesh.Trimesh(v, faces).volume == pytest.approx(1.6 * 1.1 * 0.0625, rel=0.02)
