"""One reconstruction run: :class:`Reconstruction` and :func:`fit` (the
losses and outputs are described in :mod:`mi_flexicubes.fit`, which
re-exports both).

A run starts by guarding its output folder (:class:`~.rundir.RunFolder`),
loads or renders its references (:mod:`.references`), builds the scene
around a ``flexicubes`` shape and the optimisation (:class:`~.loop.Loop`),
and on ``resume`` takes up its checkpoint. :meth:`Reconstruction.run` then
iterates (:meth:`.loop.Loop.run`) with snapshots and checkpoints, and
:meth:`Reconstruction.finish` writes the outputs (:mod:`.outputs`).
"""

from __future__ import annotations

import os
from dataclasses import replace

import mitsuba as mi

from .. import render as R
from ..grid import Grid, check_memory
from ..mesh import read_vertex_colors
from ..mesh_sdf import is_closed
from ..variant import select_variant
from . import outputs
from .config import ConfigError, FitConfig, RunError, resolved, validate
from .appearance import ColorField, srgb_to_linear
from .loop import HISTORY_COLUMNS, Loop
from .losses import SHELL_CELLS, SDFLoss
from .progress import deferred_interrupts
from .cameras import Camera
from .references import (check_views, load_image_folder, load_reference_mesh, render_references,
                         training_views, visual_hull_sdf)
from .rundir import RunFolder, load_checkpoint, restore_optimizer, run_identity, save_checkpoint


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
    """One reconstruction run of ``reference`` (a mesh file, or a folder of
    masks with ``cameras.json``) into the folder ``out`` with the options
    ``cfg``; ``resume`` continues from the folder's checkpoint. Raises
    :class:`RunError` (one line) for what keeps it from starting; a start
    that fails leaves a folder that was new or empty as it was. Use :func:`fit`.

    The references: ``cameras`` (:class:`~.cameras.Camera`, one per view;
    ``poses`` and ``fov`` from them), ``splits``, ``train`` / ``heldout``
    (view indices), ``ref_mask``,
    ``ref_depth``, ``ref_rgb`` (with ``color``: linear RGB on white per
    view, else None), ``ref_mesh`` (in the grid frame, or None), ``closed``,
    ``scale``, ``center`` (:meth:`frame`). The optimisation: ``scene``,
    ``shape``, ``loop`` (:class:`~.loop.Loop`: ``opt``, ``params``,
    ``keys``, ``history``, ``start`` are its), ``appearance``
    (:class:`~.appearance.ColorField` with ``color``, else None), ``sdf_loss``
    (:class:`~.losses.SDFLoss` or None)."""

    def __init__(self, reference: str, out: str, cfg: FitConfig, resume: bool = False):
        try:
            cfg = validate(cfg)
        except ConfigError as e:
            raise RunError(str(e)) from e
        if mi.variant() is None:
            select_variant()  # as the command line does: CUDA where usable, else LLVM
        self._cfg, self.out, self.reference = cfg, out, reference
        self.loop = None
        if cfg.w_sdf > 0 and os.path.isdir(reference):
            raise RunError("w_sdf: the SDF loss needs a reference mesh, not images")
        self.folder = RunFolder(out, run_identity(reference, cfg))
        self.folder.check(resume, cfg.iters)
        try:
            self._start(resume)
        except BaseException:
            # a run that could not start leaves no files behind in a folder
            # that was new or empty (so the same command can be run again)
            if self.folder.fresh:
                self.folder.discard()
            raise

    def _start(self, resume):
        cfg, reference, out = self.cfg, self.reference, self.out
        # the run's identity first: a start-up that is killed leaves a folder
        # that the same command (or --resume) takes up again
        self.folder.write_run_json()
        try:
            check_memory(Grid.create(cfg.res), training=True, optimizer=True)
        except (ValueError, MemoryError) as e:
            raise RunError(str(e)) from None
        rig = R.load_rig(cfg.rig or None)
        self.ref_mesh = None
        self.closed = False
        self.ref_rgb = None
        if os.path.isdir(reference):
            views = load_image_folder(reference, cfg.image_size, cfg.bbox or None, cfg.masks, color=cfg.color)
            if cfg.views is not None and cfg.views != len(views.cameras):
                raise RunError(f"views: {reference} holds {len(views.cameras)} views; --views chooses how many "
                               "a reference mesh is rendered from: leave it out for an image folder")
            self.cameras, self.splits = views.cameras, views.splits
            self.ref_rgb = views.images
            self.ref_mask, self.ref_depth = views.masks, views.depths
            self.scale, self.center = views.scale, views.center
            check_views(self.cameras, self.ref_mask, reference, names=views.names, format=views.format,
                        bbox_given=bool(cfg.bbox))
        else:
            v, f, self.scale, self.center = load_reference_mesh(reference, cfg.bbox or None)
            self.ref_mesh = (v, f)
            self.closed = is_closed(v, f)
            self.cameras = [Camera(T, float(rig["fov"]), cfg.image_size, cfg.image_size) for T in
                            R.fibonacci_views(resolved(cfg).views, float(rig["distance"]), rig.get("up", (0, 1, 0)))]
            self.splits = ["train"] * len(self.cameras)
            colors = None
            if cfg.color:
                colors = read_vertex_colors(reference, "reference", merge=True)
                if colors is None or len(colors) != len(v):
                    raise RunError(f"color: {reference} has no vertex colours or texture to render the "
                                   "reference's photos from (fit its images instead, or leave --color out)")
                colors = srgb_to_linear(colors)
            refs = render_references(v, f, self.cameras, out_dir=os.path.join(out, "references"), colors=colors)
            self.ref_mask, self.ref_depth = refs[0], refs[1]
            self.ref_rgb = refs[2] if cfg.color else None
        self.train, self.heldout = training_views(self.splits, cfg.holdout)
        if not len(self.train):
            raise RunError(f"holdout: no view of {reference} is left to train on")
        self.sdf_loss = None
        if cfg.w_sdf > 0:
            if self.ref_mesh is None:
                raise RunError("w_sdf: the SDF loss needs a reference mesh, not images")
            # an open reference: the shell of SHELL_CELLS cells around it (the grid spans [-1, 1])
            shell = None if self.closed else SHELL_CELLS * 2.0 / cfg.res
            self.sdf_loss = SDFLoss(*self.ref_mesh, mode=cfg.sdf_loss, samples=cfg.sdf_samples,
                                    scale=cfg.sdf_scale, seed=cfg.seed, shell=shell)
        if not cfg.depth:
            self.ref_depth = None
        self._cfg = cfg = self._as_used(cfg)
        hull = cfg.init == "hull"
        shape = {"type": "flexicubes", "resolution": cfg.res, "init": "sphere" if hull else cfg.init,
                 "training": True}
        try:
            self.scene = mi.load_dict(R.mask_scene_dict(shape, self.cameras, color=cfg.color))
        except (ValueError, RuntimeError) as e:
            raise RunError(_plugin_message(e)) from None
        self.shape = self.scene.shapes()[0]
        if hull:  # before the optimiser takes the parameters
            depths = None if self.ref_depth is None else [self.ref_depth[i] for i in self.train]
            sdf = visual_hull_sdf([self.cameras[i] for i in self.train], [self.ref_mask[i] for i in self.train],
                                  self.shape.fc.grid, depths)
            params = mi.traverse(self.scene)
            params["object.sdf"] = mi.Float(sdf)
            params.update()
        self.appearance = ColorField(self.shape.fc.grid) if cfg.color else None
        if self.appearance is not None:
            self.appearance.write(self.shape)
        self.loop = Loop(self.scene, self.shape, cfg, self.ref_mask, self.ref_depth, self.sdf_loss,
                         train=self.train, appearance=self.appearance, ref_rgb=self.ref_rgb)
        if resume and os.path.isfile(self.folder.checkpoint):
            self._load_checkpoint()
        self.folder.write_run_json(self.frame())
        images = (None if self.ref_mesh is None else
                  [os.path.join("references", f"view_{i:03d}.exr") for i in range(len(self.cameras))])
        outputs.write_views(os.path.join(out, "views.json"), self.cameras, self.splits, self.heldout, self.frame(),
                            images)

    @property
    def poses(self) -> list:
        """The views' camera-to-world matrices (grid frame, Mitsuba's axes)."""
        return [c.to_world for c in self.cameras]

    @property
    def fov(self) -> float:
        """The first view's horizontal field of view (degrees)."""
        return float(self.cameras[0].fov)

    # ---- the run's state
    @property
    def cfg(self) -> FitConfig:
        """The options (setting them sets the loop's too: the output options
        act on :meth:`finish`)."""
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: FitConfig) -> None:
        self._cfg = cfg if self.loop is None else self._as_used(cfg)
        if self.loop is not None:
            self.loop.cfg = self._cfg

    def _as_used(self, cfg: FitConfig) -> FitConfig:
        """``cfg`` as the loaded references make it: the options left at
        "auto" at their values with depth or masks only (an image folder
        without depth is the latter); an image folder's views and depth;
        no more views per iteration than there are to train on. run.json
        keeps the options as given, so the same command resumes."""
        cfg = resolved(cfg, depth=self.ref_depth is not None)
        if self.ref_mesh is None:
            cfg = replace(cfg, views=len(self.cameras), depth=self.ref_depth is not None)
        return replace(cfg, batch=min(cfg.batch, len(self.train)))

    opt = property(lambda self: self.loop.opt, doc="the ``mi.ad.Adam`` of the shape's parameters")
    params = property(lambda self: self.loop.params, doc="``mi.traverse(scene)``")
    keys = property(lambda self: self.loop.keys, doc="the optimised parameters' keys")
    history = property(lambda self: self.loop.history, doc="the loss history (rows of HISTORY_COLUMNS)")
    start = property(lambda self: self.loop.start, doc="the first iteration :meth:`run` does")

    def frame(self) -> dict:
        """How the fit's grid frame maps to the reference's coordinates:
        ``x_reference = x_grid / scale + center`` (an image folder: identity)."""
        return outputs.frame(self.scale, self.center)

    # ---- the optimisation
    def step(self, it: int, timer=None) -> float:
        """One iteration (:meth:`.loop.Loop.step`); returns the loss."""
        return self.loop.step(it, timer)

    def refine(self) -> int:
        """One adaptive refinement (:meth:`.loop.Loop.refine`); returns the cells split."""
        return self.loop.refine()

    def loss_history(self) -> dict:
        """The losses so far: column name (``HISTORY_COLUMNS``) -> (iterations,) array."""
        return self.loop.loss_history()

    def run(self, stop_after: int | None = None, progress: bool = True) -> dict:
        """The iterations left (with snapshots and checkpoints), then
        :meth:`finish`; returns its report. KeyboardInterrupt after iteration
        ``stop_after`` (the checkpoints written are kept)."""
        self.loop.run(stop_after, progress, snapshot=self.snapshot, checkpoint=self.save_checkpoint,
                      checkpoint_file=self.folder.checkpoint)
        return self.finish()

    # ---- checkpoints
    def save_checkpoint(self, it: int) -> None:
        """``checkpoint.npz`` after iteration ``it`` (:func:`.rundir.save_checkpoint`)."""
        loop = self.loop
        state = dict(self.shape.state())
        if loop.image_gradient is not None:
            state["err_acc"] = loop.image_gradient
        save_checkpoint(self.folder.checkpoint, it, loop.history_array(), self.scale, self.center, loop.opt,
                        loop.keys, state)

    def _load_checkpoint(self):
        path, loop = self.folder.checkpoint, self.loop
        ck = load_checkpoint(path)
        try:
            changed = self.shape.load_state(ck, ck["p_sdf"])
        except ValueError as e:
            raise RunError(f"resume: {path}: {e}") from None
        if changed:
            loop.new_optimizer()
        if "err_acc" in ck:
            loop.image_gradient = ck["err_acc"]
        restore_optimizer(ck, loop.opt, loop.keys, path)
        loop.start = int(ck["iteration"]) + 1
        if loop.start > self.cfg.iters:
            raise RunError(f"iters: the run in {self.out} has done {loop.start} iterations; set it to "
                           f"{loop.start} or more to continue or rewrite it, or choose another folder "
                           "(nothing was changed)")
        # a checkpoint of a version with fewer loss columns: the new ones 0
        width = len(HISTORY_COLUMNS)
        loop.history = [list(r) + [0.0] * (width - len(r)) for r in ck["history"]]
        loop.write_colors()

    # ---- outputs
    def snapshot(self, it: int) -> None:
        """``snapshots/mesh_NNNNN.ply``: the inference mesh of the current
        parameters in the reference's coordinates (:func:`.outputs.write_snapshot`)."""
        outputs.write_snapshot(self.out, it, self.shape, self.scale, self.center, self.cfg.split)

    def final_mesh(self):
        """The inference-mode mesh in the reference's coordinates, split by
        ``cfg.split`` and its needle edges collapsed with ``cfg.collapse_slivers``
        (floaters kept): (V, 3), (F, 3)."""
        return outputs.final_mesh(self)

    def finish(self) -> dict:
        """Write the final outputs from the final parameters; returns the
        report of metrics.json (:func:`.outputs.finish`)."""
        return outputs.finish(self)


def fit(reference: str, out: str, cfg: FitConfig | None = None, resume: bool = False,
        stop_after: int | None = None, progress: bool = True) -> dict:
    """Run (or resume) a reconstruction; returns the metrics report."""
    with deferred_interrupts():
        rec = Reconstruction(reference, out, cfg or FitConfig(), resume=resume)
        return rec.run(stop_after=stop_after, progress=progress)
