"""Images read as masks are scaled by their component format, not by their values."""

import mitsuba as mi
import numpy as np
import pytest

from mi_flexicubes import render as R

MASK = np.array([[0.0, 0.25, 0.5], [0.75, 1.0, 0.0]])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_png_scaled_by_bit_depth(tmp_path, dtype):
    full = np.iinfo(dtype).max
    path = str(tmp_path / "mask.png")
    mi.Bitmap(np.round(MASK * full).astype(dtype)).write(path)
    assert mi.Bitmap(path).component_format() == {np.uint8: mi.Struct.Type.UInt8,
                                                   np.uint16: mi.Struct.Type.UInt16}[dtype]
    y = R.read_exr(path)["Y"]
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, MASK, atol=0.5 / full)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_dim_integer_images_are_not_rescaled_by_their_max(tmp_path, dtype):
    """Values below 255 in a 16-bit image, or 0/1 in an 8-bit one, keep the format's scale."""
    path = str(tmp_path / "dim.png")
    raw = np.array([[0, 1], [200, 1]], dtype)
    mi.Bitmap(raw).write(path)
    np.testing.assert_allclose(R.read_exr(path)["Y"], raw / np.iinfo(dtype).max, rtol=1e-6)


def test_float_images_unscaled(tmp_path):
    path = str(tmp_path / "depth.exr")
    vals = np.array([[0.0, 3.5], [250.0, 1.0]], np.float32)
    mi.Bitmap(vals).write(path)
    np.testing.assert_array_equal(R.read_exr(path)["Y"], vals)
