"""Floaters: components that no view supports are found and removed; real
parts seen inside the masks stay."""

import numpy as np
import pytest
import trimesh

from mi_flexicubes.floaters import component_labels, component_sizes, component_support, drop_unsupported


@pytest.fixture(scope="module")
def views():
    import mitsuba as mi

    from mi_flexicubes import render as R

    poses = R.fibonacci_views(6, 3.5)
    return [mi.load_dict(R.sensor_dict(T, 48, 40.0)) for T in poses]


def _sphere(center, radius, sub=2):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces)


def _join(*parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def _masks(views, v, f):
    from mi_flexicubes.floaters import first_hits

    return [(face >= 0).astype(np.float32) for face, _ in first_hits(v, f, views)]


def test_labels_follow_the_faces_with_vertices_merged_by_position():
    v, f = _join(_sphere((0, 0, 0), 0.5), _sphere((2, 0, 0), 0.3))
    lab = component_labels(v, f)
    assert lab.shape == (len(f),) and set(lab.tolist()) == {0, 1}
    # a split copy of the vertices (unwelded) is still one component per sphere
    w = v[f.reshape(-1)]
    assert len(set(component_labels(w, np.arange(len(w)).reshape(-1, 3)).tolist())) == 2


def test_hidden_and_outside_components_go_seen_parts_stay(views):
    body = _sphere((0, 0, 0), 0.6)
    part = _sphere((0.85, 0, 0), 0.12, sub=1)  # a real piece, apart from the body
    ref = _join(body, part)
    masks = _masks(views, *ref)
    inside = _sphere((0.1, 0.05, 0), 0.2, sub=1)  # a bubble no view sees
    outside = _sphere((0, 0.95, 0.0), 0.1, sub=1)  # seen where the masks are empty
    v, f = _join(body, part, inside, outside)
    labels, seen, supported = component_support(v, f, views, masks)
    assert len(seen) == 4
    by_part = [labels[0], labels[len(body[1])], labels[len(body[1]) + len(part[1])], labels[-1]]
    # the bubble has no pixel; the outside piece is seen, mostly off the masks
    # (views from above see it in front of the body, inside its silhouette)
    assert seen[by_part[2]] == 0 and seen[by_part[3]] > 0
    assert supported[by_part[3]] < 0.5 * seen[by_part[3]]
    assert supported[by_part[0]] > 0 and supported[by_part[1]] > 0
    v2, f2, report = drop_unsupported(v, f, views, masks)
    assert report == {"components": 4, "removed_components": 2,
                      "removed_faces": len(inside[1]) + len(outside[1]), "too_small": 0}
    assert len(f2) == len(body[1]) + len(part[1])
    assert np.allclose(np.sort(v2, axis=0), np.sort(np.concatenate([body[0], part[0]]), axis=0))
    assert f2.max() == len(v2) - 1


def test_depth_tells_a_floater_in_front_of_the_surface_apart(views):
    from mi_flexicubes.floaters import first_hits

    body = _sphere((0, 0, 0), 0.6)
    depths = [t for _, t in first_hits(*body, views)]
    # a small sphere just off the body, inside masks that show it (as where
    # a concavity's opening is seen): masks alone cannot tell it apart
    front = _sphere((0, 0, 0.72), 0.08, sub=1)
    v, f = _join(body, front)
    masks = _masks(views, v, f)
    _, _, r = drop_unsupported(v, f, views, masks)
    assert r["removed_components"] == 0  # masks alone cannot tell
    v2, f2, r = drop_unsupported(v, f, views, masks, depths=depths, depth_tolerance=0.05)
    assert r["removed_components"] == 1 and len(f2) == len(body[1])


def test_the_best_supported_component_always_stays(views):
    body = _sphere((0, 0, 0), 0.5)
    empty = [np.zeros(48 * 48, np.float32) for _ in views]
    v2, f2, r = drop_unsupported(*body, views, empty)
    assert len(f2) == len(body[1]) and r["removed_components"] == 0
    with pytest.raises(ValueError, match="masks"):
        component_support(*body, views, empty[:2])


def test_a_supported_piece_smaller_than_min_size_goes(views):
    """A bubble on the surface (seen inside the masks, at the right depth)
    passes the support test; below ``min_size`` it goes, a real part above
    it stays, and the best-supported component stays whatever its size."""
    from mi_flexicubes.floaters import first_hits

    body = _sphere((0, 0, 0), 0.6)
    part = _sphere((0.85, 0, 0), 0.12, sub=1)  # diagonal about 0.42
    bubble = _sphere((0, 0, 0.62), 0.03, sub=1)  # diagonal about 0.1, half out of the body
    ref = _join(body, part)
    v, f = _join(body, part, bubble)
    masks, depths = _masks(views, v, f), [t for _, t in first_hits(v, f, views)]
    labels = component_labels(v, f)
    sizes = component_sizes(v, f, labels)
    assert sizes[labels[-1]] == pytest.approx(np.linalg.norm(np.ptp(bubble[0], axis=0)))
    _, _, r = drop_unsupported(v, f, views, masks, depths, depth_tolerance=0.05)
    assert r["removed_components"] == 0 and r["too_small"] == 0  # supported
    v2, f2, r = drop_unsupported(v, f, views, masks, depths, depth_tolerance=0.05, min_size=0.2)
    assert r == {"components": 3, "removed_components": 1, "removed_faces": len(bubble[1]), "too_small": 1}
    assert len(f2) == len(ref[1])
    _, f3, r = drop_unsupported(*body, views, _masks(views, *body), min_size=10.0)
    assert len(f3) == len(body[1]) and r["too_small"] == 0
    with pytest.raises(ValueError, match="min_size"):
        drop_unsupported(v, f, views, masks, min_size=-1.0)
