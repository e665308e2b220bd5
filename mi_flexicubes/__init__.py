"""mi_flexicubes: FlexiCubes isosurface extraction in Dr.Jit, for Mitsuba 3.

Shen et al., "Flexible Isosurface Extraction for Gradient-Based Mesh
Optimization", SIGGRAPH 2023. See ``docs/algorithm.md`` for the equations and
``docs/architecture.md`` for the modules.

Importing the package prepares Dr.Jit to load a libLLVM >= 17 (see
:mod:`mi_flexicubes.variant`); select a variant with :func:`select_variant`
(or ``mi.set_variant`` with a ``*_ad_*`` variant) before building arrays:
:class:`FlexiCubes` and :class:`Octree` raise RuntimeError without one. The
``flexicubes`` shape plugin is registered in every JIT AD variant, whenever it
is set.
"""

from .variant import prepare_llvm_path

prepare_llvm_path()

from . import render  # noqa: E402,F401  (mask_integrator, mask_scene_dict, render_mask, render_depth)
from . import sdf, slivers  # noqa: E402,F401  (built-in SDFs; collapse_slivers)
from .flexicubes import FlexiCubes  # noqa: E402
from .kaolin_layout import from_kaolin_layout, to_kaolin_layout  # noqa: E402
from .mesh import FlexiCubesMesh  # noqa: E402
from .octree import Octree  # noqa: E402
from .variant import check_llvm, select_variant  # noqa: E402

import mitsuba as _mi  # noqa: E402

from . import shape as _shape  # noqa: E402

# the plugin is registered in every JIT AD variant, whichever is set first
# and after every later switch (as Mitsuba reloads its own Python plugins)
_mi.detail.add_variant_callback(_shape.on_variant_change)
_shape.register()

__all__ = ["FlexiCubes", "FlexiCubesMesh", "Octree", "from_kaolin_layout", "to_kaolin_layout",
           "select_variant", "check_llvm"]
__version__ = "0.1.0"
