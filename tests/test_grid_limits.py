"""Grids beyond Dr.Jit's 2^32 array limit or the memory available are refused before anything is allocated."""

import time

import pytest

import mi_flexicubes as mf
from mi_flexicubes.grid import MAX_ARRAY_SIZE, MAX_CUBIC_RESOLUTION, Grid, check_memory


def _rss():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS:"))


def test_largest_cubic_resolution():
    assert MAX_CUBIC_RESOLUTION == 710
    assert 12 * 710**3 <= MAX_ARRAY_SIZE < 12 * 711**3


@pytest.mark.parametrize("make", [mf.FlexiCubes, mf.Octree.uniform, Grid.create])
def test_over_the_array_limit_is_refused(make):
    rss, t = _rss(), time.perf_counter()
    with pytest.raises(ValueError, match=r"^resolution: .*beta \(12 per cube\).* 4294967295.* 710$"):
        make(2000)
    with pytest.raises(ValueError, match="resolution: .*deform"):
        make((1, 1, 2**31))
    assert time.perf_counter() - t < 1.0 and _rss() - rss < 50 * 2**20
    make(2)  # small grids are fine


def test_memory_estimate_grows_with_the_work():
    g = Grid.create(64)
    infer, train, adam = (g.memory_estimate(False), g.memory_estimate(True, False), g.memory_estimate())
    assert infer < train < adam
    params = 4 * (4 * g.n_vertices + 21 * g.n_cubes)
    assert adam > 7 * params  # parameters, gradients, moments, the step's new values
    assert Grid.create(128).memory_estimate() > 5 * adam  # 8x the cubes


def test_memory_check_refuses_quickly():
    rss, t = _rss(), time.perf_counter()
    fc = mf.FlexiCubes(700)  # within the array limit; nothing is allocated yet
    with pytest.raises(MemoryError, match=r"^resolution: training with Adam on a 700x700x700 grid needs about "
                                          r"[0-9.]+ GiB, more than the 24.0 GiB of memory available$"):
        check_memory(fc, available=24 * 2**30)
    with pytest.raises(MemoryError, match="resolution: extraction"):
        check_memory(fc.grid, training=False, available=24 * 2**30)
    assert time.perf_counter() - t < 1.0 and _rss() - rss < 50 * 2**20
    assert check_memory(Grid.create(16)) == Grid.create(16).memory_estimate()
    with pytest.raises(ValueError, match="grid"):
        check_memory(64)
