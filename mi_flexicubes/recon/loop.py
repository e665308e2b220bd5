"""The optimisation of a reconstruction: one step, the loop over the
iterations, adaptive refinement and the learning rates.

:class:`Loop` holds what changes from step to step: the scene's parameters
and the ``mi.ad.Adam`` over the shape's five (restarted on new parameters
after a refinement), the loss history (:data:`HISTORY_COLUMNS`;
:meth:`Loop.loss_history` by name), and the image loss's gradient at the SDF
summed over the iterations before a refinement (:attr:`Loop.image_gradient`).
The losses are the module docstring's of :mod:`mi_flexicubes.fit`; the
regularisers beyond the images are :mod:`.losses`. The shape's cells (the
grid or the octree, ``shape.extractor``) enter only through their shared
methods, so nothing here has a case for each.
"""

from __future__ import annotations

import os
import sys

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import render as R
from ..shape import PARAMS, EmptySurfaceError
from .config import DivergedError
from .losses import sign_regularizer
from .progress import Progress, poll_interrupt

#: the columns of the loss history (:meth:`Loop.loss_history`, losses.csv,
#: metrics.json's ``final_losses``)
HISTORY_COLUMNS = ("iteration", "loss", "mask", "depth", "l_dev", "sign", "sdf", "rgb")

#: the optimiser's key of the colour field (:class:`~.appearance.ColorField`)
COLOR_KEY = "appearance.color"


class Loop:
    """The optimisation of ``shape`` (the ``flexicubes`` shape of ``scene``)
    against the reference masks ``ref_mask`` (views, H, W) and depth
    ``ref_depth`` (or None: masks only), one sensor of ``scene`` per view,
    with the options ``cfg`` and the SDF loss ``sdf_loss``
    (:class:`~.losses.SDFLoss`, or None); each step draws its views from
    ``train`` (sensor indices; default all: held-out views are never drawn).
    With ``appearance`` (a :class:`~.appearance.ColorField`) and ``ref_rgb``
    (views, H, W, 3: linear RGB on white), the colour is optimised too
    (Adam key :data:`COLOR_KEY`) against the RGB loss."""

    def __init__(self, scene, shape, cfg, ref_mask, ref_depth=None, sdf_loss=None, train=None, appearance=None,
                 ref_rgb=None):
        self.scene, self.shape, self.cfg, self.sdf_loss = scene, shape, cfg, sdf_loss
        self.appearance = appearance
        self.ref_rgb_t = None if ref_rgb is None else [mi.Float(np.asarray(c, np.float32).ravel()) for c in ref_rgb]
        self.color_integrator = None if appearance is None else mi.load_dict(R.color_integrator())
        self.train = np.arange(len(ref_mask)) if train is None else np.asarray(train, np.int64)
        self.n_views = len(self.train)
        #: the optimised parameters' keys in ``mi.traverse(scene)``
        self.keys = [self.key(k) for k in PARAMS] + ([COLOR_KEY] if appearance is not None else [])
        self.ref_mask_t = [mi.Float(np.asarray(m).ravel()) for m in ref_mask]
        self.ref_depth_t = None if ref_depth is None else [mi.Float(np.asarray(d).ravel()) for d in ref_depth]
        #: the first iteration :meth:`run` does (after a checkpoint: the next one)
        self.start = 0
        #: one row per iteration done, :data:`HISTORY_COLUMNS`
        self.history = []
        #: |d image loss / d sdf| summed over the iterations before a
        #: refinement (one per SDF value), or None
        self.image_gradient = None
        self.new_optimizer()

    # ---- optimiser
    def key(self, name: str) -> str:
        """The key of the shape's parameter ``name`` (``sdf``...) in ``mi.traverse(scene)``."""
        return f"{self.shape.id()}.{name}"

    def new_optimizer(self) -> None:
        """Traverse the scene again and start a new Adam on the shape's
        parameters (at start-up, and after their sizes changed)."""
        self.params = mi.traverse(self.scene)
        # the renders are given only the vertex buffer: ``mi.render`` turns
        # the parameters it gets into a dict on every call, and the scene's
        # full list grows with every camera of the rig (8 per sensor)
        self.render_params = mi.traverse(self.scene)
        self.render_params.keep([self.key("vertex_positions")] + (
            [self.key(R.COLOR_ATTRIBUTE)] if self.appearance is not None else []))
        self.opt = mi.ad.Adam(lr=self.cfg.lr_weights)
        for k in self.keys:
            self.opt[k] = self.appearance.raw if k == COLOR_KEY else self.params[k]
        self.set_learning_rates(1.0)

    def keep_faces_outside(self) -> None:
        """The projection after each Adam step: the SDF of the vertices on the
        box's faces raised to ``shape.BOX_FACE_SDF`` where it fell below
        (``shape.closed_sdf``; the optimiser's state is kept). A surface that
        reached the box's faces would be open there."""
        k = self.key("sdf")
        self.opt[k] = self.shape.closed_sdf(self.opt[k])

    def set_learning_rates(self, factor: float) -> None:
        """Each parameter's learning rate (``lr_sdf``, ``lr_deform``,
        ``lr_weights``) times ``factor``."""
        cfg = self.cfg
        base = {"sdf": cfg.lr_sdf, "deform": cfg.lr_deform, "color": cfg.lr_color}
        self.opt.set_learning_rate({k: base.get(k.split(".", 1)[1], cfg.lr_weights) * factor for k in self.keys})

    # ---- one iteration
    def step(self, it: int, timer=None) -> float:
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
            self.set_learning_rates(10.0 ** (-cfg.lr_decay * it))
        self.params.update(self.opt)  # re-extracts the mesh (training split), one BVH rebuild
        self.write_colors()
        mark("extraction")
        # the per-iteration randomness depends only on the seed and the
        # iteration: a resumed run draws what an uninterrupted one does
        rng = np.random.default_rng([cfg.seed, it])
        image_loss, l_mask, l_depth, l_rgb = self._image_loss(rng)
        mark("render")
        sdf = self.opt[self.key("sdf")]
        tracking = self.tracking(it)
        if tracking:
            # the image loss's gradient at the SDF, summed for the next refinement
            dr.backward(image_loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            g = np.abs(np.asarray(dr.grad(sdf).numpy()))
            acc = self.image_gradient
            self.image_gradient = g if acc is None or len(acc) != len(g) else acc + g
        reg, l_dev, l_sign, l_sdf = self._regularisers(it, sdf, rng)
        dr.backward(reg if tracking else image_loss + reg, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        mark("backward")
        self.opt.step()
        self.keep_faces_outside()
        mark("step")
        total = l_mask * cfg.w_mask + l_depth * cfg.w_depth + l_rgb * cfg.w_rgb + float(reg[0])
        self.history.append([it, total, l_mask, l_depth, float(l_dev[0]), float(l_sign[0]), l_sdf, l_rgb])
        return total

    def write_colors(self) -> None:
        """Colour the mesh as last extracted from the optimiser's colour
        field (differentiable in it; nothing without an appearance)."""
        if self.appearance is not None:
            self.appearance.raw = self.opt[COLOR_KEY]
            self.appearance.write(self.shape)

    def _image_loss(self, rng):
        """``(loss, mask, depth, rgb)``: the weighted image loss of ``batch``
        random views (differentiable) and its mask, depth and RGB terms' values."""
        cfg = self.cfg
        vb = self.shape.vertex_buffer()  # differentiable in the parameters; the renders use it
        views = self.train[rng.choice(self.n_views, size=min(cfg.batch, self.n_views), replace=False)]
        l_mask = l_depth = l_rgb = 0.0
        loss = mi.Float(0.0)
        for view in views:
            seed = int(rng.integers(0, 2**31 - 1))
            m = R.render_mask(self.scene, int(view), self.render_params, spp=cfg.spp, spp_grad=cfg.spp_grad,
                              seed=seed)
            lm = dr.mean(dr.abs(m.array - self.ref_mask_t[view]))
            loss = loss + cfg.w_mask * lm / len(views)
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
                loss = loss + cfg.w_depth * ld / len(views)
                l_depth += float(ld[0]) / len(views)
            if self.ref_rgb_t is not None:
                c = R.render_color(self.scene, int(view), self.color_integrator, self.render_params, spp=cfg.spp,
                                   spp_grad=cfg.spp_grad, seed=seed + 1)
                lc = dr.mean(dr.abs(c.array - self.ref_rgb_t[view]))
                loss = loss + cfg.w_rgb * lc / len(views)
                l_rgb += float(lc[0]) / len(views)
            l_mask += float(lm[0]) / len(views)
        return loss, l_mask, l_depth, l_rgb

    def _regularisers(self, it, sdf, rng):
        """``(reg, l_dev, l_sign, l_sdf)``: the weighted sum of the
        regularisers (differentiable), its terms L_dev and L_sign (read after
        the step) and the SDF loss's value."""
        cfg = self.cfg
        # per-iteration scalars and sizes enter kernels as opaque values, or
        # every iteration would compile new kernels
        w_sign = dr.opaque(mi.Float, cfg.w_sign_start - (cfg.w_sign_start - cfg.w_sign_end)
                           * min(1.0, 4.0 * it / max(cfg.iters, 1)))
        l_dev_all = self.shape.l_dev  # read after any backward pass before (each one re-arms it)
        l_dev = dr.sum(l_dev_all) / dr.opaque(mi.Float, max(dr.width(l_dev_all), 1))
        # the SDF as the extraction sees it (the octree's hanging vertices
        # constrained), once for the sign regulariser and the SDF loss
        cells = self.shape.extractor
        s = cells.constrained(sdf)[0]
        l_sign = sign_regularizer(cells, s)
        a, b = self.opt[self.key("alpha")], self.opt[self.key("beta")]
        l_w = (dr.sum(dr.abs(a)) + dr.sum(dr.abs(b))) / dr.opaque(mi.Float, dr.width(a) + dr.width(b))
        reg = cfg.w_dev * l_dev + w_sign * l_sign + cfg.w_weights * l_w
        l_sdf = 0.0
        if cfg.w_sdf > 0:
            ls = self.sdf_loss(rng, self.shape, self.scene, s)
            reg = reg + cfg.w_sdf * ls
            l_sdf = float(ls[0])
        return reg, l_dev, l_sign, l_sdf

    def loss_history(self) -> dict:
        """The losses so far: column name (:data:`HISTORY_COLUMNS`) -> (iterations,) array."""
        h = self.history_array()
        return {name: h[:, i] for i, name in enumerate(HISTORY_COLUMNS)}

    def history_array(self) -> np.ndarray:
        """The loss history as an (iterations, :data:`HISTORY_COLUMNS`) array."""
        return np.asarray(self.history, np.float64).reshape(-1, len(HISTORY_COLUMNS))

    # ---- adaptive refinement
    def tracking(self, it: int) -> bool:
        """Whether iteration ``it`` lies in the window before a refinement
        (its image-loss gradient is summed into :attr:`image_gradient`)."""
        return any(0 <= r - it <= self.cfg.refine_window for r in self.cfg.refine_at)

    def refine(self) -> int:
        """Split the surface cells with the largest summed image-loss
        gradient (``refine_fraction`` of them), carry the parameters over and
        restart Adam on the new parameters (its moments do not transfer).
        Returns the number of cells split."""
        cfg = self.cfg
        tree = self.shape.cells()  # the cells as an octree (the grid: unrefined)
        corners = tree.topology["leaf_corners"]
        s, _ = tree.constrained(self.shape.sdf)
        inside = np.asarray(s.numpy())[corners] < 0
        surface = np.nonzero(inside.any(1) & ~inside.all(1))[0]
        err = self.image_gradient
        err = err if err is not None and len(err) == tree.n_vertices else np.zeros(tree.n_vertices)
        score = err[corners[surface]].max(1)
        k = int(np.ceil(cfg.refine_fraction * len(surface)))
        mask = np.zeros(tree.n_leaves, bool)
        mask[surface[np.argsort(-score, kind="stable")[:k]]] = True
        self.shape.refine(mask)
        self.new_optimizer()
        self.image_gradient = None
        return k

    # ---- the loop
    def run(self, stop_after: int | None = None, progress: bool = True, snapshot=None, checkpoint=None,
            checkpoint_file: str | None = None) -> None:
        """Iterations :attr:`start` to ``iters``: refinements at ``refine_at``,
        :meth:`step`, ``snapshot(it)`` every ``snapshot_every`` and
        ``checkpoint(it)`` every ``checkpoint_every`` iterations, at the
        end and when interrupted between iterations (``checkpoint_file``:
        the file it writes, named in errors), a
        progress bar. KeyboardInterrupt after iteration ``stop_after`` (and
        at SIGINT, :func:`~.progress.deferred_interrupts`); DivergedError (a RunError) when
        the surface vanishes."""
        cfg = self.cfg
        bar = Progress(cfg.iters, self.start) if progress else None
        saved = self.start - 1  # the last iteration a checkpoint holds (or the start's)
        for it in range(self.start, cfg.iters):
            try:
                poll_interrupt()
            except KeyboardInterrupt:
                # interrupted between iterations: keep what was done since
                # the last checkpoint (the state is that of a finished step)
                if checkpoint is not None and it - 1 > saved:
                    checkpoint(it - 1)
                raise
            if it in cfg.refine_at:
                n_split = self.refine()
                if progress:
                    print(("\n" if bar and bar.tty else "") + f"[fit] iteration {it}: split {n_split} surface "
                          f"cells; the octree has {self.shape.cells().n_leaves} leaves", file=sys.stderr,
                          flush=True)
            try:
                loss = self.step(it)
            except EmptySurfaceError:
                kept = checkpoint_file is not None and os.path.isfile(checkpoint_file)
                raise DivergedError(f"the surface vanished at iteration {it} (the SDF has no sign change left); "
                               + ("the last checkpoint is kept; " if kept else "")
                               + "try a smaller learning rate (lr_sdf, --lr-sdf)"
                               + ("" if cfg.init == "hull" else " or init 'hull' (--init hull: every part the masks "
                                  "see is there from the start)")) from None
            if bar:
                bar.update(it, loss)
            if snapshot is not None and cfg.snapshot_every and it % cfg.snapshot_every == 0:
                snapshot(it)
            if checkpoint is not None and ((it + 1) % cfg.checkpoint_every == 0 or it + 1 == cfg.iters):
                checkpoint(it)
                saved = it
            if stop_after is not None and it + 1 >= stop_after and it + 1 < cfg.iters:
                raise KeyboardInterrupt(f"stopped after iteration {it + 1}")
