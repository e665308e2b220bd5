r"""Multi-view reconstruction: optimise a FlexiCubes shape against images.

Given a reference (a mesh, or a folder of masks with camera poses), the
FlexiCubes parameters (SDF, deformation, alpha, beta, gamma) of a
``flexicubes`` shape are optimised with ``mi.ad.Adam`` so that its renders
match the references:

.. math::
    L = \lambda_m \lVert M - \hat M \rVert_1 + \lambda_d L_{depth}(D, \hat D)
      + \lambda_{dev} \overline{L_{dev}} + \lambda_{sign}(t) L_{sign}
      + \lambda_w L_w \;[+\; \lambda_{sdf} L_{sdf}]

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
"""

from __future__ import annotations

import json
import os
import sys

import drjit as dr
import mitsuba as mi
import numpy as np

from . import render as R
from .closest_point import point_mesh_distance
from .grid import Grid, check_memory
from .mesh_sdf import inside_scene, is_closed, signed_distance
from .recon.losses import sign_regularizer, trilinear  # noqa: F401  (also reachable as fit.*)
from .recon.progress import Progress, deferred_interrupts, poll_interrupt
from .recon.cameras import Camera
from .recon.references import (check_views, load_image_folder, load_reference_mesh,  # noqa: F401
                               mask_iou, render_references, rigid_transform_problem,
                               training_views)
from .recon.rundir import (adam_moments, atomic_json, atomic_savez, checkpoint_iterations, file_digest,
                           set_adam_moments)
from .recon.config import (DEPTH_LOSSES, OUTPUT_OPTIONS, SDF_LOSSES, ConfigError, FitConfig,  # noqa: F401
                            RunError, as_dict, validate)  # DEPTH_LOSSES, SDF_LOSSES: also reachable as fit.*
from .shape import PARAMS, EmptySurfaceError


#: the columns of the loss history (``Reconstruction.loss_history()``,
#: losses.csv, metrics.json's ``final_losses``)
HISTORY_COLUMNS = ("iteration", "loss", "mask", "depth", "l_dev", "sign", "sdf")


def _run_difference(old, new) -> str:
    """What differs between two run identities (run.json's ``run``), named."""
    if not isinstance(old, dict) or not isinstance(old.get("config"), dict):
        return "its run.json is not one of mi-flexicubes"
    if old.get("reference") != new["reference"]:
        return f"reference {old.get('reference')!r}, not {new['reference']!r}"
    if old.get("reference_id") != new["reference_id"]:
        return (f"reference {new['reference']!r} changed since: content hash {old.get('reference_id')!r} "
                f"there, {new['reference_id']!r} now")
    a, b = old["config"], new["config"]
    missing = "(not recorded)"  # an option the older version did not have
    diff = [f"{k} {a.get(k, missing)!r} there, {b.get(k, missing)!r} here"
            for k in sorted(set(a) | set(b)) if a.get(k, missing) != b.get(k, missing)]
    return "options differ: " + "; ".join(diff) if diff else "different options"


# -- references ---------------------------------------------------------------



def _plugin_message(e: Exception) -> str:
    """The one line of an error raised inside the shape plugin's constructor
    (Mitsuba passes it on inside a longer message)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for ln in reversed(lines):
        for kind in ("ValueError: ", "MemoryError: ", "RuntimeError: "):
            if kind in ln:
                return ln.split(kind, 1)[1]
    return lines[-1] if lines else type(e).__name__


class Reconstruction:
    """One reconstruction run (see the module docstring). Use :func:`fit`."""

    def __init__(self, reference: str, out: str, cfg: FitConfig, resume: bool = False):
        try:
            cfg = validate(cfg)
        except ConfigError as e:
            raise RunError(str(e)) from e
        self.cfg, self.out, self.reference = cfg, out, reference
        if cfg.w_sdf > 0 and os.path.isdir(reference):
            raise RunError("w_sdf: the SDF loss needs a reference mesh, not images")
        self._check_out(resume)
        try:
            self._start(resume)
        except BaseException:
            # a run that could not start leaves no files behind in a folder
            # that was new or empty (so the same command can be run again)
            if self._fresh:
                self._discard_out()
            raise

    def _start(self, resume):
        cfg, reference, out = self.cfg, self.reference, self.out
        # the run's identity first: a start-up that is killed leaves a folder
        # that the same command (or --resume) takes up again
        self._write_run_json()
        try:
            check_memory(Grid.create(cfg.res), training=True, optimizer=True)
        except (ValueError, MemoryError) as e:
            raise RunError(str(e)) from None
        rig = R.load_rig(cfg.rig or None)
        self.ref_mesh = None
        self.closed = False
        if os.path.isdir(reference):
            views = load_image_folder(reference, cfg.image_size, cfg.bbox or None, cfg.masks)
            self.cameras, self.splits = views.cameras, views.splits
            self.ref_mask, self.ref_depth = views.masks, views.depths
            self.scale, self.center = views.scale, views.center
            check_views(self.cameras, self.ref_mask, reference, names=views.names)
        else:
            v, f, self.scale, self.center = load_reference_mesh(reference, cfg.bbox or None)
            self.ref_mesh = (v, f)
            self.closed = is_closed(v, f)
            self.cameras = [Camera(T, float(rig["fov"]), cfg.image_size, cfg.image_size) for T in
                            R.fibonacci_views(cfg.views, float(rig["distance"]), rig.get("up", (0, 1, 0)))]
            self.splits = ["train"] * len(self.cameras)
            self.ref_mask, self.ref_depth = render_references(
                v, f, self.cameras, out_dir=os.path.join(out, "references"))
        self.train, self.heldout = training_views(self.splits, cfg.holdout)
        if not len(self.train):
            raise RunError(f"holdout: no view of {reference} is left to train on")
        if cfg.w_sdf > 0:
            if self.ref_mesh is None:
                raise RunError("w_sdf: the SDF loss needs a reference mesh, not images")
            if not self.closed:
                raise RunError("w_sdf: the SDF loss needs a closed (watertight) reference mesh; "
                               f"{reference} is open: use the image losses only (w_sdf 0)")
            self._sdf_points()
        if not cfg.depth:
            self.ref_depth = None
        shape = {"type": "flexicubes", "resolution": cfg.res, "init": cfg.init, "training": True}
        try:
            self.scene = mi.load_dict(R.mask_scene_dict(shape, self.cameras))
        except (ValueError, RuntimeError) as e:
            raise RunError(_plugin_message(e)) from None
        self.shape = self.scene.shapes()[0]
        self.keys = [f"object.{k}" for k in PARAMS]
        self._new_optimizer()
        self.err_acc = None
        self._tri_cache = None  # (octree, corners, weights) of the SDF-loss points
        self.ref_mask_t = [mi.Float(m.ravel()) for m in self.ref_mask]
        self.ref_depth_t = None if self.ref_depth is None else [mi.Float(d.ravel()) for d in self.ref_depth]
        self.start, self.history = 0, []
        if resume and os.path.isfile(self._ckpt()):
            self._load_checkpoint()
        self._write_run_json()
        self._write_views()

    @property
    def poses(self) -> list:
        """The views' camera-to-world matrices (grid frame, Mitsuba's axes)."""
        return [c.to_world for c in self.cameras]

    @property
    def fov(self) -> float:
        """The first view's horizontal field of view (degrees)."""
        return float(self.cameras[0].fov)

    def frame(self) -> dict:
        """How the fit's grid frame maps to the reference's coordinates:
        ``x_reference = x_grid / scale + center`` (a mesh: its box or
        ``bbox``; an image folder: the box of its format, ``bbox`` or the
        masks' visual hull, :func:`.recon.references.load_image_folder`)."""
        return {"scale": float(self.scale), "center": [float(c) for c in self.center],
                "box": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]],
                "to_reference": "x_reference = x_grid / scale + center"}

    # ---- output folder guard
    def _run_id(self):
        cfg = as_dict(self.cfg)
        cfg.pop("iters")
        for k in OUTPUT_OPTIONS:
            cfg.pop(k)
        ref = os.path.abspath(self.reference)
        ident = file_digest(ref) if os.path.isfile(ref) else ref
        # through JSON, as run.json stores it (tuples become lists)
        return json.loads(json.dumps({"reference": ref, "reference_id": ident, "config": cfg}))

    def _check_out(self, resume):
        run = os.path.join(self.out, "run.json")
        if os.path.exists(self.out) and not os.path.isdir(self.out):
            raise RunError(f"out: {self.out} exists and is not a folder")
        if os.path.isfile(run):
            try:
                with open(run) as fh:
                    old = json.load(fh)
            except (OSError, ValueError) as e:
                raise RunError(f"out: {run} cannot be read ({e}); choose another folder "
                               "(nothing was changed)") from None
            old = old.get("run") if isinstance(old, dict) else None
            new = self._run_id()
            if old != new:
                raise RunError(f"out: {self.out} holds another run ({_run_difference(old, new)}); "
                               "choose another folder (nothing was changed)")
            if not os.path.isfile(self._ckpt()):
                # this run never reached its first checkpoint (its start-up
                # was interrupted): nothing to keep, start it again
                self._fresh_created = False
                self._discard_out()
            elif not resume:
                raise RunError(f"out: {self.out} already holds this run; pass --resume to continue it "
                               "or choose another folder (nothing was changed)")
            else:
                done = checkpoint_iterations(self._ckpt())
                if done is not None and done > self.cfg.iters:
                    raise RunError(f"iters: the run in {self.out} has done {done} iterations; set it to "
                                   f"{done} or more to continue or rewrite it, or choose another folder "
                                   "(nothing was changed)")
        elif os.path.isdir(self.out) and os.listdir(self.out):
            raise RunError(f"out: {self.out} is not empty and holds no run of mi-flexicubes; "
                           "choose an empty or new folder (nothing was changed)")
        self._fresh = not os.path.exists(self.out) or (os.path.isdir(self.out) and not os.listdir(self.out))
        self._fresh_created = not os.path.exists(self.out)
        os.makedirs(self.out, exist_ok=True)

    def _discard_out(self):
        import shutil

        if self._fresh_created:
            shutil.rmtree(self.out, ignore_errors=True)
            return
        for name in os.listdir(self.out):
            path = os.path.join(self.out, name)
            shutil.rmtree(path, ignore_errors=True) if os.path.isdir(path) else os.remove(path)

    def _write_run_json(self):
        data = {"run": self._run_id()}
        if hasattr(self, "scale"):
            data["frame"] = self.frame()
        atomic_json(os.path.join(self.out, "run.json"), data)

    # ---- checkpoints
    def _ckpt(self):
        return os.path.join(self.out, "checkpoint.npz")

    def save_checkpoint(self, it):
        arrays = {"iteration": np.int64(it), "history": np.asarray(self.history, np.float64).reshape(-1, len(HISTORY_COLUMNS)),
                  # x_reference = x_grid / frame_scale + frame_center
                  "frame_scale": np.float64(self.scale), "frame_center": np.asarray(self.center, np.float64)}
        for k in self.keys:
            name = k.split(".", 1)[1]
            arrays[f"p_{name}"] = np.asarray(self.opt[k].numpy())
            for part, a in adam_moments(self.opt, k).items():
                arrays[f"{part}_{name}"] = a
        tree = self.shape.octree
        if tree is not None:
            arrays.update(octree_levels=tree.levels, octree_coords=tree.coords)
        if self.err_acc is not None:
            arrays["err_acc"] = self.err_acc
        atomic_savez(self._ckpt(), **arrays)

    def _load_checkpoint(self):
        try:
            ck = np.load(self._ckpt())
        except Exception as e:  # a truncated or foreign file
            raise RunError(f"resume: cannot read {self._ckpt()}: {e}") from None
        if "octree_levels" in ck:
            from .octree import Octree

            old = self.shape.cells()
            try:
                tree = Octree(old.root_res, old.bbox, ck["octree_levels"], ck["octree_coords"])
            except ValueError as e:
                raise RunError(f"resume: the octree in {self._ckpt()} is invalid: {e}") from None
            if tree.n_vertices != len(ck["p_sdf"]):
                raise RunError(f"resume: {self._ckpt()} holds {len(ck['p_sdf'])} SDF values for an octree "
                               f"of {tree.n_vertices} vertices")
            self.shape.set_octree(tree, ck["p_sdf"])
            self._new_optimizer()
        if "err_acc" in ck:
            self.err_acc = np.asarray(ck["err_acc"])
        for k in self.keys:
            name = k.split(".", 1)[1]
            p = mi.Float(ck[f"p_{name}"])
            if dr.width(p) != dr.width(self.params[k]):
                raise RunError(f"resume: checkpoint {name} has {dr.width(p)} values, this run needs "
                               f"{dr.width(self.params[k])}")
            self.opt[k] = p
            set_adam_moments(self.opt, k, ck[f"t_{name}"], ck[f"m_{name}"], ck[f"v_{name}"])
        self.start = int(ck["iteration"]) + 1
        if self.start > self.cfg.iters:
            raise RunError(f"iters: the run in {self.out} has done {self.start} iterations; set it to "
                           f"{self.start} or more to continue or rewrite it, or choose another folder "
                           "(nothing was changed)")
        self.history = [list(r) for r in ck["history"]]

    # ---- one iteration
    def step(self, it, timer=None):
        """One iteration: extraction, ``batch`` random views rendered, one
        backward pass of the summed loss through the shape's parameters (as
        a Mitsuba user's loop does), one Adam step. Returns the loss.

        ``timer``, if given, is called as ``timer(phase)`` at the end of each
        phase ('extraction', 'render', 'backward', 'step') after the device
        finished it (for measurements: it synchronises)."""
        cfg = self.cfg

        def mark(phase):
            if timer is not None:
                dr.eval()
                dr.sync_thread()
                timer(phase)

        if cfg.lr_decay:
            self._set_learning_rates(10.0 ** (-cfg.lr_decay * it))
        self.params.update(self.opt)  # re-extracts the mesh (training split), one BVH rebuild
        mark("extraction")
        vb = self.shape.vertex_buffer()  # differentiable in the parameters; the renders use it
        rng = np.random.default_rng([cfg.seed, it])
        views = self.train[rng.choice(len(self.train), size=min(cfg.batch, len(self.train)), replace=False)]
        l_mask = l_depth = 0.0
        image_loss = mi.Float(0.0)
        for view in views:
            seed = int(rng.integers(0, 2**31 - 1))
            m = R.render_mask(self.scene, int(view), self.render_params, spp=cfg.spp, spp_grad=cfg.spp_grad,
                              seed=seed)
            lm = dr.mean(dr.abs(m.array - self.ref_mask_t[view]))
            image_loss = image_loss + cfg.w_mask * lm / len(views)
            if self.ref_depth_t is not None:
                d, hit = R.render_depth(self.scene, int(view), vb)
                ref = self.ref_depth_t[view]
                both = hit & (ref > 0)
                if cfg.depth_loss == "l2":
                    n = dr.maximum(dr.sum(dr.select(both, 1.0, 0.0)), 1.0)
                    ld = dr.sum(dr.select(both, dr.square(d - ref), 0.0)) / n
                else:
                    # the pixels outside ``both`` add constants (no gradient)
                    # in the paper's form; they are left out of the value
                    ld = dr.sum(dr.select(both, dr.sqrt(dr.square(d - ref) + 1e-8), 0.0)) / dr.width(d)
                image_loss = image_loss + cfg.w_depth * ld / len(views)
                l_depth += float(ld[0]) / len(views)
            l_mask += float(lm[0]) / len(views)
        mark("render")
        sdf = self.opt["object.sdf"]
        octree = self.shape.octree
        tracking = self._tracking(it)
        if tracking:
            # the image loss's gradient at the SDF, averaged for the next refinement
            dr.backward(image_loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            g_sdf = np.abs(np.asarray(dr.grad(sdf).numpy()))
            self.err_acc = g_sdf if self.err_acc is None or len(self.err_acc) != len(g_sdf) else self.err_acc + g_sdf
        # per-iteration scalars and sizes enter kernels as opaque values, or
        # every iteration would compile new kernels
        w_sign = dr.opaque(mi.Float, cfg.w_sign_start - (cfg.w_sign_start - cfg.w_sign_end)
                           * min(1.0, 4.0 * it / max(cfg.iters, 1)))
        l_dev_all = self.shape.l_dev  # read after any backward pass above (each one re-arms it)
        l_dev = dr.sum(l_dev_all) / dr.opaque(mi.Float, max(dr.width(l_dev_all), 1))
        # the octree's constrained SDF, once for the sign regulariser and the SDF loss
        s_c = None if octree is None else octree.constrained(sdf)[0]
        l_sign = sign_regularizer(self.shape.fc, sdf, octree, s_c)
        a, b = self.opt["object.alpha"], self.opt["object.beta"]
        l_w = (dr.sum(dr.abs(a)) + dr.sum(dr.abs(b))) / dr.opaque(mi.Float, dr.width(a) + dr.width(b))
        reg = cfg.w_dev * l_dev + w_sign * l_sign + cfg.w_weights * l_w
        l_sdf = 0.0
        if cfg.w_sdf > 0:
            ls = self._sdf_loss(rng, sdf, octree, s_c)
            reg = reg + cfg.w_sdf * ls
            l_sdf = float(ls[0])
        dr.backward(reg if tracking else image_loss + reg, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        mark("backward")
        self.opt.step()
        mark("step")
        total = l_mask * cfg.w_mask + l_depth * cfg.w_depth + float(reg[0])
        self.history.append([it, total, l_mask, l_depth, float(l_dev[0]), float(l_sign[0]), l_sdf])
        return total

    # ---- adaptive refinement
    def loss_history(self) -> dict:
        """The losses so far: column name (:data:`HISTORY_COLUMNS`) -> (iterations,) array."""
        h = np.asarray(self.history, np.float64).reshape(-1, len(HISTORY_COLUMNS))
        return {name: h[:, i] for i, name in enumerate(HISTORY_COLUMNS)}

    def _tracking(self, it):
        """Whether iteration ``it`` lies in the window before a refinement."""
        return any(0 <= r - it <= self.cfg.refine_window for r in self.cfg.refine_at)

    def refine(self):
        """Split the surface cells with the largest accumulated image-loss
        gradient (``refine_fraction`` of them), carry the parameters over and
        restart Adam on the new parameters (its moments do not transfer).
        Returns the number of cells split."""
        cfg = self.cfg
        tree = self.shape.cells()
        corners = tree.topology["leaf_corners"]
        s, _ = tree.constrained(self.shape.sdf)
        inside = np.asarray(s.numpy())[corners] < 0
        surface = np.nonzero(inside.any(1) & ~inside.all(1))[0]
        err = self.err_acc if self.err_acc is not None and len(self.err_acc) == tree.n_vertices \
            else np.zeros(tree.n_vertices)
        score = err[corners[surface]].max(1)
        k = int(np.ceil(cfg.refine_fraction * len(surface)))
        mask = np.zeros(tree.n_leaves, bool)
        mask[surface[np.argsort(-score, kind="stable")[:k]]] = True
        self.shape.refine(mask)
        self._new_optimizer()
        self.err_acc = None
        return k

    def _new_optimizer(self):
        cfg = self.cfg
        self.params = mi.traverse(self.scene)
        # the renders are given only the vertex buffer: ``mi.render`` turns
        # the parameters it gets into a dict on every call, and the scene's
        # full list grows with every camera of the rig (8 per sensor)
        self.render_params = mi.traverse(self.scene)
        self.render_params.keep(["object.vertex_positions"])
        self.opt = mi.ad.Adam(lr=cfg.lr_weights)
        for k in self.keys:
            self.opt[k] = self.params[k]
        self._set_learning_rates(1.0)

    def _set_learning_rates(self, factor: float):
        """Each parameter's learning rate (``lr_sdf``, ``lr_deform``,
        ``lr_weights``) times ``factor``."""
        cfg = self.cfg
        base = {"object.sdf": cfg.lr_sdf, "object.deform": cfg.lr_deform}
        self.opt.set_learning_rate({k: base.get(k, cfg.lr_weights) * factor for k in self.keys})

    def _octree_trilinear(self, octree, s, pick):
        """The octree's constrained SDF ``s`` interpolated at the SDF-loss points ``pick``."""
        if self._tri_cache is None or self._tri_cache[0] is not octree:
            self._tri_cache = (octree, *octree.trilinear_weights(self.sdf_pts))
        _, corners, weights = self._tri_cache
        idx = mi.UInt32(pick.astype(np.uint32))
        return sum((dr.gather(mi.Float, w, idx) * dr.gather(mi.Float, s, dr.gather(mi.UInt32, c, idx))
                    for c, w in zip(corners, weights)), mi.Float(0))

    def _sdf_loss(self, rng, sdf, octree, s_c):
        """Mean squared difference of the predicted and the reference SDF at
        random points of the pool (see :meth:`_sdf_points`); with the grid SDF,
        of ``s / sdf_scale`` and the reference."""
        cfg = self.cfg
        if cfg.sdf_loss == "mesh":
            half = len(self.sdf_pts) // 2
            k = cfg.sdf_samples // 2
            pick = np.concatenate([rng.choice(half, size=k, replace=False),
                                   half + rng.choice(len(self.sdf_pts) - half, size=cfg.sdf_samples - k,
                                                     replace=False)])
            p = mi.Point3f(*self.sdf_pts[pick].T.astype(np.float32))
            d = point_mesh_distance(self.shape.differentiable_vertices(), self.shape.result.faces, p)
            pred = dr.select(inside_scene(self.scene, p), -d, d)
        else:
            pick = rng.choice(len(self.sdf_pts), size=min(20000, len(self.sdf_pts)), replace=False)
            if octree is None:
                p = mi.Point3f(*self.sdf_pts[pick].T.astype(np.float32))
                pred = trilinear(self.shape.fc, sdf, p)
            else:
                pred = self._octree_trilinear(octree, s_c, pick)
            pred = pred * dr.opaque(mi.Float, 1.0 / cfg.sdf_scale)
        return dr.mean(dr.square(pred - mi.Float(self.sdf_vals[pick])))

    def _sdf_points(self):
        """The pool of SDF-loss points and the reference's SDF there. 'mesh'
        (as the paper's benchmark): 30k uniform in [-1, 1]^3, then 30k surface
        samples moved by N(0, 0.05^2) per axis; 'grid': 40k surface samples
        moved by N(0, 0.02^2), then 20k uniform."""

        v, f = self.ref_mesh
        rng = np.random.default_rng(self.cfg.seed)
        import trimesh

        tm = trimesh.Trimesh(vertices=v, faces=f, process=False)
        mesh_mode = self.cfg.sdf_loss == "mesh"
        n_near, sigma, n_box = (30000, 0.05, 30000) if mesh_mode else (40000, 0.02, 20000)
        near, _ = trimesh.sample.sample_surface(tm, n_near, seed=self.cfg.seed)
        near = near + rng.normal(0, sigma, near.shape)
        box = rng.uniform(-1, 1, (n_box, 3))
        pts = [box, near] if mesh_mode else [near, box]
        self.sdf_pts = np.clip(np.concatenate(pts), -0.999, 0.999)
        self.sdf_vals = signed_distance(v, f, self.sdf_pts).astype(np.float32)

    def snapshot(self, it):
        """The inference mesh of the current parameters, in the reference's
        coordinates, as ``snapshots/mesh_NNNNN.ply`` (for viewers and the
        frames of ``evolution.png``)."""
        import trimesh

        sh = self.shape
        cells = sh.fc if sh.octree is None else sh.octree
        with dr.suspend_grad():
            v, f = cells.extract(sh.sdf, alpha=sh.alpha, beta=sh.beta, gamma=sh.gamma, deform=sh.deform,
                                 training=False).numpy()
        d = os.path.join(self.out, "snapshots")
        os.makedirs(d, exist_ok=True)
        path = os.path.join(d, f"mesh_{it:05d}.ply")
        trimesh.Trimesh(vertices=v / self.scale + self.center, faces=f, process=False).export(path + ".tmp.ply")
        os.replace(path + ".tmp.ply", path)

    def _write_views(self):
        """``views.json``: the cameras of the run (each one's camera-to-world
        matrix in Mitsuba's convention and in the grid frame, see
        :meth:`frame`; field of view in degrees, film size, principal point
        offset: :meth:`.recon.cameras.Camera.as_json`), whether it was
        trained on or held out, and each view's reference image; ``fov`` and
        ``size`` at the top: the first view's."""
        images = (None if self.ref_mesh is None else
                  [os.path.join("references", f"view_{i:03d}.exr") for i in range(len(self.cameras))])
        held = set(int(i) for i in self.heldout)
        atomic_json(os.path.join(self.out, "views.json"), {
            "fov": float(self.cameras[0].fov), "size": int(max(self.cameras[0].width, self.cameras[0].height)),
            "frame": self.frame(),
            "views": [{**c.as_json(), "split": self.splits[i], "heldout": i in held,
                       **({"reference": images[i]} if images else {})}
                      for i, c in enumerate(self.cameras)]})

    def run(self, stop_after: int | None = None, progress: bool = True):
        cfg = self.cfg
        bar = Progress(cfg.iters, self.start) if progress else None
        for it in range(self.start, cfg.iters):
            poll_interrupt()
            if it in cfg.refine_at:
                n_split = self.refine()
                if progress:
                    print(("\n" if bar and bar.tty else "") + f"[fit] iteration {it}: split {n_split} surface "
                          f"cells; the octree has {self.shape.octree.n_leaves} leaves", file=sys.stderr, flush=True)
            try:
                loss = self.step(it)
            except EmptySurfaceError:
                kept = os.path.isfile(self._ckpt())
                raise RunError(f"the surface vanished at iteration {it} (the SDF has no sign change left); "
                               + ("the last checkpoint is kept; " if kept else "")
                               + "try a smaller learning rate (lr_sdf) or another init") from None
            if bar:
                bar.update(it, loss)
            if cfg.snapshot_every and it % cfg.snapshot_every == 0:
                self.snapshot(it)
            if (it + 1) % cfg.checkpoint_every == 0 or it + 1 == cfg.iters:
                self.save_checkpoint(it)
            if stop_after is not None and it + 1 >= stop_after and it + 1 < cfg.iters:
                raise KeyboardInterrupt(f"stopped after iteration {it + 1}")
        return self.finish()

    # ---- outputs
    def _final_sdf(self):
        """The SDF the final outputs are extracted from: the shape's, less
        its bubbles with ``drop_bubbles``."""
        sh = self.shape
        if not self.cfg.drop_bubbles:
            return sh.sdf
        from .bubbles import remove_bubbles

        return remove_bubbles(sh.fc.grid, sh.sdf)

    def _set_mesh(self, training: bool, sdf=None):
        """Extract with the given split (from ``sdf`` where given, else the
        shape's own) and rebuild the scene around it."""
        with dr.suspend_grad():
            res = self.shape.extract(training=training, sdf=sdf)
        self.shape.adapter.commit(self.params, "object.vertex_positions")
        return res

    def final_mesh(self):
        """The inference-mode mesh in the reference's coordinates: (V, 3), (F, 3)."""
        v, f = self._set_mesh(training=False, sdf=self._final_sdf()).numpy()
        self._set_mesh(training=True)
        return v / self.scale + self.center, f

    def finish(self):
        import trimesh

        # the shape still holds the parameters the last step started from (or,
        # for a finished run resumed, its initial ones): take the final ones
        self.params.update(self.opt)
        final_sdf = self._final_sdf()  # one for every output below
        v, f = self._set_mesh(training=False, sdf=final_sdf).numpy()  # the final mesh, also rendered below
        v = v / self.scale + self.center
        tm = trimesh.Trimesh(vertices=v, faces=f, process=False)
        for name in ("mesh.ply", "mesh.obj"):
            path = os.path.join(self.out, name)
            tmp = path + ".tmp" + os.path.splitext(name)[1]
            tm.export(tmp)
            os.replace(tmp, path)
        self._write_renders(((v - self.center) * self.scale, f))
        iou = self._mask_iou(self.train)
        heldout_iou = self._mask_iou(self.heldout) if len(self.heldout) else None
        self._set_mesh(training=True)
        report = {"iterations": self.cfg.iters, "history_columns": list(HISTORY_COLUMNS),
                  "final_losses": dict(zip(HISTORY_COLUMNS, self.history[-1])) if self.history else None,
                  "faces": int(len(f)), "vertices": int(len(v)), "config": as_dict(self.cfg)}
        if self.ref_mesh is not None:
            from .metrics import mesh_metrics

            rv, rf = self.ref_mesh
            vn = (v - self.center) * self.scale
            report["metrics"] = mesh_metrics(vn, f, rv, rf) if len(f) else None
            report["reference_closed"] = self.closed
        report["mask_iou"] = iou
        if heldout_iou is not None:
            report["heldout_mask_iou"] = heldout_iou
            report["heldout_views"] = [int(i) for i in self.heldout]
        report["frame"] = self.frame()
        # a fit this far from the training views is no result: the inputs are
        # wrong (poses, masks) or the optimisation diverged
        report["converged"] = bool(iou >= self.cfg.min_iou)
        if not report["converged"]:
            report["warning"] = (f"mask IoU {iou:.3f} on the training views is below min_iou "
                                 f"{self.cfg.min_iou}: check the camera poses and masks")
        if self.cfg.drop_bubbles:
            from .bubbles import count_bubbles

            report["bubbles_removed"] = count_bubbles(self.shape.fc.grid, self.shape.sdf)
        if self.cfg.tets:
            report["tets"] = self._write_tets(final_sdf)
        atomic_json(os.path.join(self.out, "metrics.json"), report)
        hist = np.asarray(self.history)
        np.savetxt(os.path.join(self.out, "losses.csv"), hist, delimiter=",",
                   header=",".join(report["history_columns"]), comments="")
        self._write_losses_png(hist, report["history_columns"])
        return report

    def _write_tets(self, sdf):
        """DIR/tets.msh from the final parameters and ``sdf`` (:meth:`_final_sdf`;
        inference mode, untangled)."""
        from .tetmesh import write_msh

        sh = self.shape
        with dr.suspend_grad():
            tm = sh.fc.extract(sdf, alpha=sh.alpha, beta=sh.beta, gamma=sh.gamma,
                               deform=sh.deform, tetmesh=True, untangle=False)
            tu = tm.untangle()
            v, t = tu.numpy()
        write_msh(os.path.join(self.out, "tets.msh"), v / self.scale + self.center, t)
        return {"file": "tets.msh", "vertices": int(len(v)), "tets": int(len(t)),
                "inverted_as_extracted": tm.num_inverted, "inverted_after_untangle": tu.num_inverted}

    def _mask_iou(self, views):
        """The mean mask IoU of the scene's current mesh on ``views``."""
        return mask_iou(self.scene, self.ref_mask, views)

    def _write_renders(self, mesh=None):
        """``renders/view_NNN.png`` (per view: reference and reconstruction
        shaded, mask difference, depth error; at least :data:`PICTURE_SIZE`
        pixels tall) and ``evolution.png`` (the snapshot meshes and the final
        one, shaded with their wireframe); ``mesh`` the final mesh
        ``(vertices, faces)`` in the grid frame (default: the scene's)."""
        from . import pictures as P

        if mesh is None:
            mesh = self.shape.result.numpy()
        v, f = (np.asarray(a) for a in mesh)
        d = os.path.join(self.out, "renders")
        os.makedirs(d, exist_ok=True)
        fit_caster = P._Caster(v, f)
        ref_caster = None if self.ref_mesh is None else P._Caster(*self.ref_mesh)
        for i, cam in enumerate(self.cameras):
            if cam.width != cam.height or cam.principal_point_offset_x or cam.principal_point_offset_y:
                continue  # the panels draw square, centred cameras only
            size = max(PICTURE_SIZE, int(cam.width))
            img = P.view_panels((v, f), cam.to_world, cam.fov, size, ref_mesh=self.ref_mesh,
                                ref_mask=self.ref_mask[i],
                                ref_depth=None if self.ref_depth is None else self.ref_depth[i],
                                title=f"view {i}", fit_caster=fit_caster, ref_caster=ref_caster)
            P.write_png(os.path.join(d, f"view_{i:03d}.png"), img)
        snaps = [(it, path) for it, path in P.snapshot_meshes(self.out) if it < self.cfg.iters]
        if snaps:
            frames = [(f"iteration {it}", path) for it, path in snaps]
            frames.append((f"final ({self.cfg.iters})", (v / self.scale + self.center, f)))
            P.write_png(os.path.join(self.out, "evolution.png"),
                        P.evolution(frames, self.center, self.scale, max_frames=EVOLUTION_FRAMES))

    def _write_losses_png(self, hist, columns):
        from . import pictures as P

        if len(hist):
            P.write_png(os.path.join(self.out, "losses.png"), P.losses_plot(hist, columns))


#: the least height of the pictures in ``renders/``; the most frames of ``evolution.png``
PICTURE_SIZE, EVOLUTION_FRAMES = 256, 8


def fit(reference: str, out: str, cfg: FitConfig | None = None, resume: bool = False,
        stop_after: int | None = None, progress: bool = True) -> dict:
    """Run (or resume) a reconstruction; returns the metrics report."""
    with deferred_interrupts():
        rec = Reconstruction(reference, out, cfg or FitConfig(), resume=resume)
        return rec.run(stop_after=stop_after, progress=progress)
