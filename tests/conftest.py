import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

import mi_flexicubes as mf  # noqa: E402

VARIANT = os.environ.get("MI_FLEXICUBES_TEST_VARIANT", "llvm_ad_rgb")
mf.select_variant(VARIANT)

DATA = os.path.join(os.path.dirname(__file__), "data")


@pytest.fixture(scope="session")
def data_dir():
    return DATA
