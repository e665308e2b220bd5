"""Closed, consistently outward 2-manifolds on random fields (property-based)."""

import numpy as np
from hypothesis import given, settings, strategies as st

import mi_flexicubes as mf
from helpers import edge_face_counts, is_closed_manifold, signed_volume
from mi_flexicubes import tables

RESOLUTIONS = [2, 3, 4, 6, 8, (3, 5, 4), (8, 2, 5), (1, 4, 6)]


def _field(res, seed, kind, boundary_positive=True):
    r = (res,) * 3 if isinstance(res, int) else res
    shape = (r[2] + 1, r[1] + 1, r[0] + 1)
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        s = rng.uniform(-1, 1, shape)
    elif kind == "binary":
        s = rng.choice([-1.0, 1.0], shape)
    else:  # union of random spheres, in grid units
        z, y, x = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
        s = np.full(shape, np.inf)
        for _ in range(rng.integers(1, 5)):
            c = rng.uniform(0, 1, 3) * np.array(shape[::-1])
            s = np.minimum(s, np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - rng.uniform(0.5, 3))
    if boundary_positive:
        s[0], s[-1], s[:, 0], s[:, -1], s[:, :, 0], s[:, :, -1] = 1, 1, 1, 1, 1, 1
    return r, s.astype(np.float32)


@settings(max_examples=60, deadline=None)
@given(res=st.sampled_from(RESOLUTIONS), seed=st.integers(0, 2**31 - 1),
       kind=st.sampled_from(["uniform", "binary", "spheres"]), training=st.booleans(),
       weighted=st.booleans())
def test_closed_outward_manifold(res, seed, kind, training, weighted):
    r, s = _field(res, seed, kind)
    fc = mf.FlexiCubes(r)
    kw = {}
    if weighted:
        rng = np.random.default_rng(seed + 1)
        kw = dict(alpha=rng.normal(size=(fc.n_cubes, 8)), beta=rng.normal(size=(fc.n_cubes, 12)),
                  gamma=rng.normal(size=fc.n_cubes), deform=rng.normal(size=(fc.n_vertices, 3)))
    mesh = fc.extract(s.ravel(), training=training, **kw)  # [z, y, x] C order: x fastest
    v, f = mesh.numpy()
    if (s < 0).sum() == 0:
        assert len(f) == 0 and len(v) == 0
        return
    assert is_closed_manifold(f)
    if not weighted:
        # strong random weights and deformation may turn a one-vertex blob
        # inside out geometrically; the winding (topology) stays outward
        assert signed_volume(v, f) > 0
    assert np.all(np.isfinite(v))
    # no degenerate index triples
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))


def test_uniform_fields_reach_every_ambiguous_configuration():
    """The random fields above exercise all 36 flagged cases and the inversion."""
    seen = set()
    inverted = 0
    for seed in range(40):
        r, s = _field(8, seed, "uniform")
        inside = s < 0
        cases = np.zeros((8, 8, 8), int)
        for c, (ox, oy, oz) in enumerate(tables.CORNER_OFFSETS):
            cases |= inside[oz:oz + 8, oy:oy + 8, ox:ox + 8].astype(int) << c
        flagged = tables.AMBIGUOUS_FLAG[cases]
        seen |= set(cases[flagged].tolist())
        for iz, iy, ix in zip(*np.nonzero(flagged)):
            dx, dy, dz = tables.AMBIGUOUS_DIRECTION[cases[iz, iy, ix]]
            j = (iz + dz, iy + dy, ix + dx)
            if all(0 <= j[k] < 8 for k in range(3)) and flagged[j]:
                inverted += 1
        mesh = mf.FlexiCubes(8).extract(s)
        assert is_closed_manifold(mesh.numpy()[1])
    assert len(seen) == 36
    assert inverted > 0


def test_without_inversion_the_mesh_would_be_non_manifold():
    """The C16/C19 rule matters: find a field with two flagged neighbours and
    check that the table without inversion gives a 4-face dual edge there."""
    from mi_flexicubes import extract

    for seed in range(200):
        _, s = _field(4, seed, "binary")
        mesh = mf.FlexiCubes(4).extract(s)
        assert is_closed_manifold(mesh.numpy()[1])
        saved = extract.device_tables.cache.copy()
        try:
            for key in extract.device_tables.cache:
                extract.device_tables.cache[key] = dict(extract.device_tables.cache[key],
                                                 amb=extract.mi.UInt32(np.zeros(256, np.uint32)))
            broken = mf.FlexiCubes(4).extract(s).numpy()[1]
        finally:
            extract.device_tables.cache.clear()
            extract.device_tables.cache.update(saved)
        counts, _ = edge_face_counts(broken)
        if np.any(counts > 2):
            return
    raise AssertionError("no field with a C16/C19 pair found")


@settings(max_examples=25, deadline=None)
@given(res=st.sampled_from([4, 6, (5, 3, 7)]), seed=st.integers(0, 2**31 - 1),
       kind=st.sampled_from(["uniform", "spheres"]))
def test_surface_ends_at_the_box(res, seed, kind):
    """A surface reaching the box is open exactly there, manifold elsewhere."""
    r, s = _field(res, seed, kind, boundary_positive=False)
    fc = mf.FlexiCubes(r, bbox=((0, 0, 0), r))
    v, f = fc.extract(s.ravel()).numpy()  # [z, y, x] C order: x fastest
    if len(f) == 0:
        return
    counts, dcounts = edge_face_counts(f)
    assert counts.max() <= 2 and dcounts.max() == 1
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    und, c = np.unique(np.sort(directed, 1), axis=0, return_counts=True)
    open_v = np.unique(und[c == 1])
    # dual vertices of the open border lie in cubes touching the box boundary
    near = np.any((v[open_v] < 1.0) | (v[open_v] > np.array(r) - 1.0), axis=1)
    assert np.all(near)
