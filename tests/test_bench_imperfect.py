"""The corruptions of the imperfect-data benchmark (mi_flexicubes.recon.corrupt)
on small synthetic masks and poses: each does what it says."""

import numpy as np
import pytest

from mi_flexicubes.recon import corrupt
from mi_flexicubes.recon.cameras import rigid_transform_problem
from mi_flexicubes.render import look_at


def _square(n=40, lo=10, hi=30):
    m = np.zeros((n, n), bool)
    m[lo:hi, lo:hi] = True
    return m


def _disc(n=64, r=20.0):
    yy, xx = np.mgrid[0:n, 0:n]
    return (yy - n / 2 + 0.5) ** 2 + (xx - n / 2 + 0.5) ** 2 <= r * r


def _distance_to(mask):
    """Each pixel's Euclidean distance to the nearest pixel of ``mask`` (brute force)."""
    ys, xs = np.nonzero(mask)
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    return np.sqrt(np.min((yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2, axis=-1))


def test_the_structuring_element_is_the_5x5_diamond_for_2px():
    off = corrupt.disc_offsets(2)
    assert len(off) == 13 and np.all(np.abs(off).sum(1) <= 2)


@pytest.mark.parametrize("px", [1, 2, 3])
def test_erosion_removes_the_boundary_ring(px):
    m = _disc()
    e = corrupt.erode(m, px)
    assert e.dtype == bool and e.shape == m.shape and not (e & ~m).any()
    # kept exactly where the background is farther than px
    far = _distance_to(~m) > px
    assert np.array_equal(e, far)
    # the square loses a ring px wide on each side
    s = corrupt.erode(_square(), px)
    assert np.array_equal(s, _square(lo=10 + px, hi=30 - px))


@pytest.mark.parametrize("px", [1, 2, 3])
def test_dilation_adds_the_boundary_ring(px):
    m = _disc()
    d = corrupt.dilate(m, px)
    assert not (m & ~d).any()
    assert np.array_equal(d, _distance_to(m) <= px)
    # dilation and erosion are dual (away from the image's border)
    inner = (slice(px, -px), slice(px, -px))
    assert np.array_equal(corrupt.erode(~m, px)[inner], ~d[inner])
    assert np.array_equal(corrupt.dilate(_square(), px)[10:30, 10 - px:30 + px], np.ones((20, 20 + 2 * px), bool))


def test_zero_pixels_change_nothing_and_float_masks_are_thresholded():
    m = _disc().astype(np.float32) * 0.9
    assert np.array_equal(corrupt.erode(m, 0), m > 0.5)
    assert np.array_equal(corrupt.dilate(m, 0), m > 0.5)
    with pytest.raises(ValueError, match="px"):
        corrupt.erode(m, 1.5)
    with pytest.raises(ValueError, match="mask"):
        corrupt.dilate(np.zeros(5), 1)


def test_salt_and_pepper_flips_one_percent():
    m = _disc(100)
    out = corrupt.salt_and_pepper(m, 0.01, np.random.default_rng(0))
    assert int((out != m).sum()) == 100
    # both ways: some object pixels lost, some background gained
    assert (m & ~out).any() and (~m & out).any()
    again = corrupt.salt_and_pepper(m, 0.01, np.random.default_rng(0))
    assert np.array_equal(out, again)
    with pytest.raises(ValueError, match="share"):
        corrupt.salt_and_pepper(m, 1.5, np.random.default_rng(0))


@pytest.mark.parametrize("seed", range(5))
def test_the_chunk_removes_a_tenth_of_the_object(seed):
    m = _disc(96, 30.0)
    out = corrupt.remove_chunk(m, 0.1, np.random.default_rng(seed))
    assert not (out & ~m).any(), "only object pixels are removed"
    removed = m & ~out
    share = removed.sum() / m.sum()
    assert 0.09 <= share <= 0.11, share
    # one disc: the removed pixels are the object's within some radius of one of them
    ys, xs = np.nonzero(removed)
    yy, xx = np.mgrid[0:m.shape[0], 0:m.shape[1]]
    found = False
    for cy, cx in zip(ys, xs):
        d2 = (yy - cy) ** 2 + (xx - cx) ** 2
        found = found or np.array_equal(removed, m & (d2 <= d2[removed].max()))
    assert found


def test_the_chunk_of_an_empty_mask_is_nothing():
    m = np.zeros((8, 8), bool)
    assert not corrupt.remove_chunk(m, 0.1, np.random.default_rng(0)).any()


@pytest.mark.parametrize("seed", range(5))
def test_pose_noise_has_the_stated_angle_and_translation(seed):
    T = look_at(np.array([1.0, 2.0, 2.5]))
    u, _, vt = np.linalg.svd(T[:3, :3])  # orthonormal to float64 precision
    T[:3, :3] = u @ vt
    rng = np.random.default_rng(seed)
    P = corrupt.perturb_pose(T, 0.5, 0.005, rng)
    assert rigid_transform_problem(P) == ""
    dR = P[:3, :3] @ T[:3, :3].T
    skew = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
    angle = np.degrees(np.arctan2(np.linalg.norm(skew), (np.trace(dR) - 1) / 2))
    assert angle == pytest.approx(0.5, abs=1e-6)
    dist = np.linalg.norm(T[:3, 3])
    assert np.linalg.norm(P[:3, 3] - T[:3, 3]) == pytest.approx(0.005 * dist, rel=1e-9)
    assert np.array_equal(P[3], [0, 0, 0, 1])
    again = corrupt.perturb_pose(T, 0.5, 0.005, np.random.default_rng(seed))
    assert np.array_equal(P, again)


def test_pose_noise_names_its_arguments():
    with pytest.raises(ValueError, match="to_world"):
        corrupt.perturb_pose(np.eye(3), 0.5, 0.005, np.random.default_rng(0))
    with pytest.raises(ValueError, match="share"):
        corrupt.perturb_pose(np.eye(4), 0.5, -1, np.random.default_rng(0))
