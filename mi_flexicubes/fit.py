r"""Multi-view reconstruction: optimise a FlexiCubes shape against images.

Given a reference (a mesh, or a folder of masks with camera poses), the
FlexiCubes parameters (SDF, deformation, alpha, beta, gamma) of a
``flexicubes`` shape are optimised with ``mi.ad.Adam`` so that its renders
match the references:

.. math::
    L = \lambda_m \lVert M - \hat M \rVert_1 + \lambda_d L_{depth}(D, \hat D)
      + \lambda_{dev} \overline{L_{dev}} + \lambda_{sign}(t) L_{sign}
      + \lambda_w L_w \;[+\; \lambda_{sdf} L_{sdf}] \;[+\; \lambda_{rgb} \lVert C - \hat C \rVert_1]

* masks ``M`` from ``prb_projective`` (silhouette gradients), depth ``D``
  through a differentiable ray-triangle intersection (:mod:`.render`), on
  pixels covered in both; ``depth_loss='norm'`` (default) is the paper's
  benchmark code, :math:`\frac{1}{HW}\sum_{p} \sqrt{(D_p - \hat D_p)^2 + 10^{-8}}`:
  the per-pixel norm of the difference of the surface points (on one
  camera ray, the difference of the distances along it), averaged over all
  pixels; ``'l2'`` the mean squared difference over the covered pixels;
* ``L_dev``: the paper's regulariser (mean over dual vertices);
* ``L_sign``: binary cross-entropy of each end of every grid edge whose ends
  differ in sign against the other end's sign (the FlexiCubes sign
  regulariser), weight decaying linearly from 0.2 to 0.01 over the first
  quarter of the iterations;
* ``L_w``: mean absolute raw (pre-activation) alpha and beta, as in the
  paper's benchmark (weight 0.1; keeps the weights near 1 where the images
  do not ask otherwise);
* ``L_sdf`` (optional, closed reference meshes only): mean squared
  difference of a predicted SDF and the reference SDF at random points (the
  paper's benchmark used weight 2000). ``sdf_loss='grid'`` (default) predicts
  with the grid SDF, trilinearly interpolated (20k points per iteration),
  as a multiple of the distance: :math:`\overline{(s(p)/k - d(p))^2}` with
  ``k = sdf_scale`` (default 4). The surface does not depend on the scale
  of the grid SDF (a zero crossing on a grid edge is at the ratio of its
  ends' values), but the optimisation does: the sign regulariser's logits
  and the size of an Adam step relative to the values change with it, and
  from the unit-scale initial SDF the values grow towards k times the
  distance during the run. Measured (docs/reconstruction.md): fits without
  the SDF loss end 2.8 to 3.5 times steeper than the distance near the
  surface; ``k = 4`` leaves fewer thin triangles at creases than ``k = 1``,
  and an initial SDF scaled by k as well does not;
  ``'mesh'`` with the signed distance to the extracted training mesh
  (:mod:`.closest_point`, sign by ray parity in the scene), as the paper's
  benchmark code does, at ``sdf_samples`` points (1000: half uniform in the
  box, half surface samples moved by N(0, 0.05^2)); its gradient reaches the
  parameters through the mesh vertices.

* with ``color``: the colour renders ``C`` of a diffuse colour field
  (:mod:`.recon.appearance`: one bounce of the white constant
  environment, ``prb_projective``) against the photos ``\hat C`` (linear
  RGB on white), weight ``w_rgb``; the field is optimised with the shape.

Adam with learning rates scaled by ``10^(-lr_decay it)`` (the paper's code:
``lr_decay`` = 2e-4; 0 keeps them constant).
Each iteration renders a random subset of the views. Every view's backward
pass accumulates into the (detached) vertex buffer; one surrogate backward
``sum(g . v)`` then carries that gradient through the extraction together
with the regularisers. Checkpoints (parameters, Adam state, loss history) are
written atomically every ``checkpoint_every`` iterations; ``resume`` continues
from the last one and reproduces an uninterrupted run (the per-iteration
randomness depends only on the seed and the iteration).

Outputs in ``out``: ``mesh.ply`` and ``mesh.obj`` (inference split, in the
reference's coordinates), ``metrics.json``, ``references/`` (EXR),
``renders/`` (PNG per view: reference and reconstruction shaded, mask
difference, depth error; :mod:`.pictures`), ``evolution.png`` (the snapshot
meshes shaded with their wireframe), ``losses.png``, ``losses.csv``,
``checkpoint.npz`` and ``run.json``.

This module is the public name of the reconstruction; the code lives in
:mod:`mi_flexicubes.recon`: :mod:`~.recon.run` (:class:`Reconstruction`,
:func:`fit`: start-up), :mod:`~.recon.loop` (the step, the loop, refinement,
learning rates, the loss history), :mod:`~.recon.losses` (the sign
regulariser, the SDF loss and its points), :mod:`~.recon.outputs` (what
:meth:`Reconstruction.finish` writes), :mod:`~.recon.rundir` (the output
folder's guard, ``run.json``, checkpoints), :mod:`~.recon.references`,
:mod:`~.recon.config` and :mod:`~.recon.progress`.
"""

from __future__ import annotations

from .recon.config import (DEPTH_LOSSES, OUTPUT_OPTIONS, SDF_LOSSES, ConfigError, DivergedError, FitConfig,
                           RunError, as_dict, validate)
from .recon.loop import HISTORY_COLUMNS, Loop
from .recon.losses import SDFLoss, sign_regularizer, trilinear
from .recon.outputs import EVOLUTION_FRAMES, PICTURE_SIZE
from .recon.progress import Progress, deferred_interrupts, poll_interrupt
from .recon.references import (check_views, load_image_folder, load_reference_mesh, render_references,
                               rigid_transform_problem)
from .recon.run import Reconstruction, fit
from .shape import PARAMS, EmptySurfaceError

__all__ = ["Reconstruction", "fit", "FitConfig", "HISTORY_COLUMNS", "RunError", "DivergedError", "ConfigError",
           "DEPTH_LOSSES",
           "SDF_LOSSES", "OUTPUT_OPTIONS", "as_dict", "validate", "Loop", "SDFLoss", "sign_regularizer",
           "trilinear", "PICTURE_SIZE", "EVOLUTION_FRAMES", "Progress", "deferred_interrupts", "poll_interrupt",
           "check_views", "load_image_folder", "load_reference_mesh", "render_references",
           "rigid_transform_problem", "PARAMS", "EmptySurfaceError"]
