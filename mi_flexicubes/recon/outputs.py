"""What a reconstruction writes into its folder.

* :func:`finish`: the final outputs, from the final parameters: ``mesh.ply``
  and ``mesh.obj`` (the inference split, in the reference's coordinates;
  without bubbles with ``drop_bubbles``; without the components no
  training view supports, and those smaller than the grid resolves,
  unless ``drop_floaters`` is off:
  :func:`remove_floaters`; quads split by ``split``; the short edges of
  needle triangles collapsed unless ``collapse_slivers`` is off:
  :func:`collapse_needles`), with ``tets`` ``tets.msh`` (of the field: its
  floaters stay), ``renders/`` and ``evolution.png``, ``metrics.json``
  (the mesh metrics against a reference mesh, the mask IoU on the training
  views and, where there are any, on the held-out ones; with ``color`` the
  PSNR of the colour renders likewise, ``psnr`` and ``heldout_psnr``,
  ``mesh.ply`` with vertex colours and ``renders/rgb_NNN.png``; ``converged``
  against ``min_iou`` with a ``warning`` below it, ``floaters``: the
  components, the unsupported ones, the supported ones too small
  (``too_small``) and those removed, with their faces;
  ``slivers``: the split, the edges collapsed and the share of triangles
  with an angle under 10 degrees after the split, before and after the
  collapse),
  ``losses.csv`` and ``losses.png``; returns the report of metrics.json;
* :func:`write_snapshot`: ``snapshots/mesh_NNNNN.ply`` during the run;
* :func:`write_views`: ``views.json``, the cameras; :func:`frame`, how the
  grid's frame maps to the reference's coordinates.

The functions over the run state take ``run``, a
:class:`~mi_flexicubes.recon.run.Reconstruction` (they read its ``cfg``,
``out``, ``shape``, ``scene``, ``params``, ``cameras``, ``train``, ``heldout``,
``ref_mask``, ``ref_depth``, ``ref_rgb``, ``appearance``, ``ref_mesh``, ``closed``, ``scale``, ``center``
and ``loop``); the others name what they need.
"""

from __future__ import annotations

import os

import drjit as dr
import numpy as np

from .config import as_dict
from .loop import HISTORY_COLUMNS
from .references import mask_iou
from .rundir import atomic_json

#: the least height of the pictures in ``renders/``; the most frames of ``evolution.png``
PICTURE_SIZE, EVOLUTION_FRAMES = 256, 8


def frame(scale, center) -> dict:
    """How the fit's grid frame maps to the reference's coordinates:
    ``x_reference = x_grid / scale + center`` (an image folder: identity)."""
    return {"scale": float(scale), "center": [float(c) for c in center],
            "box": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]],
            "to_reference": "x_reference = x_grid / scale + center"}


def write_views(path, cameras, splits, heldout, grid_frame: dict, images=None) -> None:
    """``views.json`` at ``path``: the cameras of a run (each one's
    camera-to-world matrix in Mitsuba's convention and in the grid frame,
    ``grid_frame`` from :func:`frame`; field of view in degrees, film size,
    principal point offset: :meth:`.cameras.Camera.as_json`), its split and
    whether it was held out of training, and, where given, each view's
    reference image (``images``, paths relative to the run folder); ``fov``
    and ``size`` at the top: the first view's."""
    held = set(int(i) for i in heldout)
    atomic_json(path, {
        "fov": float(cameras[0].fov), "size": int(max(cameras[0].width, cameras[0].height)), "frame": grid_frame,
        "views": [{**c.as_json(), "split": splits[i], "heldout": i in held,
                   **({"reference": images[i]} if images else {})}
                  for i, c in enumerate(cameras)]})


def write_snapshot(out, it: int, shape, scale, center, split: str = "gamma") -> str:
    """The inference mesh (quads split by ``split``) of ``shape``'s current parameters, in the
    reference's coordinates, as ``out/snapshots/mesh_NNNNN.ply`` (for
    viewers and the frames of ``evolution.png``); returns its path."""
    import trimesh

    v, f = shape.surface_mesh(training=False, split=split).numpy()
    d = os.path.join(out, "snapshots")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, f"mesh_{it:05d}.ply")
    trimesh.Trimesh(vertices=v / scale + center, faces=f, process=False).export(path + ".tmp.ply")
    os.replace(path + ".tmp.ply", path)
    return path


def final_sdf(shape, drop_bubbles: bool):
    """The SDF the final outputs are extracted from: the shape's, less its
    bubbles with ``drop_bubbles`` (the uniform grid)."""
    if not drop_bubbles:
        return shape.sdf
    from ..bubbles import remove_bubbles

    return remove_bubbles(shape.fc.grid, shape.sdf)


def set_mesh(shape, scene_params, training: bool, sdf=None, appearance=None, split: str = "gamma"):
    """Extract ``shape`` in training or inference mode (quads split by
    ``split`` at inference; from ``sdf`` where given, else its own) into
    the scene and rebuild the scene around it (``scene_params``:
    ``mi.traverse(scene)``), coloured by ``appearance`` where given (a
    :class:`~.appearance.ColorField`); returns the extraction."""
    with dr.suspend_grad():
        res = shape.extract(training=training, sdf=sdf, split=split)
        if appearance is not None:
            appearance.write(shape, dr.detach(appearance.raw))
    shape.commit(scene_params)
    return res


def final_mesh(run):
    """The inference-mode mesh of the run's current parameters (without
    bubbles with ``drop_bubbles``; split by ``split``, its needles collapsed
    with ``collapse_slivers``) in the reference's coordinates: (V, 3), (F, 3).
    The scene keeps the training mesh."""
    cfg = run.cfg
    v, f = set_mesh(run.shape, run.params, training=False, sdf=final_sdf(run.shape, cfg.drop_bubbles),
                    appearance=run.appearance, split=cfg.split).numpy()
    set_mesh(run.shape, run.params, training=True, appearance=run.appearance)
    if cfg.collapse_slivers and len(f):
        v, f, _ = collapse_needles(run, v, f)
    return v / run.scale + run.center, f


def cell_size(run) -> float:
    """The side of the finest cell, in the grid's frame (the grid spans
    [-1, 1]^3; an octree's smallest leaf once refined)."""
    tree = run.shape.octree
    if tree is None:
        return 2.0 / run.cfg.res
    return float(np.min(tree.root_cell) / 2.0 ** tree.max_level)


def collapse_needles(run, vertices, faces):
    """``(vertices, faces, report)``: the mesh (grid frame) with the short
    edges of its needle triangles collapsed (:func:`~mi_flexicubes.slivers.collapse_slivers`
    with the finest cell of the run's grid), and what that did: the edges
    collapsed and the share of triangles under 10 degrees before and after."""
    from ..slivers import collapse_slivers, sliver_share

    before = sliver_share(vertices, faces)
    v, f, n = collapse_slivers(vertices, faces, cell_size(run))
    return v, f, dict(collapsed_edges=int(n), sa_lt_10deg_pct_before=before, sa_lt_10deg_pct_after=sliver_share(v, f))


def write_mesh(out, vertices, faces, colors=None) -> None:
    """``mesh.ply`` and ``mesh.obj`` in ``out``, atomically; with ``colors``
    ((V, 3) linear RGB) as 8-bit sRGB vertex colours."""
    import trimesh

    from .appearance import linear_to_srgb

    vc = None if colors is None else np.round(linear_to_srgb(colors) * 255).astype(np.uint8)
    tm = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=vc, process=False)
    for name in ("mesh.ply", "mesh.obj"):
        path = os.path.join(out, name)
        tmp = path + ".tmp" + os.path.splitext(name)[1]
        tm.export(tmp)
        os.replace(tmp, path)


#: components whose bounding-box diagonal is below this many cells (the
#: finest leaf's side on an octree) are smaller than the grid resolves:
#: removed from mesh.ply with the floaters (:mod:`mi_flexicubes.floaters`)
MIN_COMPONENT_CELLS = 2.0


def remove_floaters(run, vertices, faces):
    """``(vertices, faces, report)``: the mesh (grid frame) without the
    components that no training view supports and those smaller than
    :data:`MIN_COMPONENT_CELLS` cells
    (:func:`~mi_flexicubes.floaters.drop_unsupported` over the training
    views' sensors and reference masks, and their depth where the fit uses
    it, within two cells)."""
    from ..floaters import drop_unsupported

    views = [int(i) for i in run.train]
    sensors = run.scene.sensors()
    depths = None if run.ref_depth is None else [run.ref_depth[i] for i in views]
    root = 2.0 / run.cfg.res  # the grid's cell (the octree's root cell)
    cell = root if run.shape.octree is None else float(run.shape.octree.leaf_sizes.min())
    return drop_unsupported(vertices, faces, [sensors[i] for i in views], [run.ref_mask[i] for i in views],
                            depths, depth_tolerance=2 * root, min_size=MIN_COMPONENT_CELLS * cell)


def write_tets(path, shape, sdf, scale, center) -> dict:
    """The tetrahedral mesh of ``shape``'s parameters with ``sdf`` (inference
    mode, untangled) at ``path`` (Gmsh MSH 2.2), in the reference's
    coordinates; returns its entry of metrics.json."""
    from ..tetmesh import write_msh

    tm = shape.tet_mesh(sdf, untangle=False)
    with dr.suspend_grad():
        tu = tm.untangle()
        v, t = tu.numpy()
    write_msh(path, v / scale + center, t)
    return {"file": os.path.basename(path), "vertices": int(len(v)), "tets": int(len(t)),
            "inverted_as_extracted": tm.num_inverted, "inverted_after_untangle": tu.num_inverted}


def write_renders(run, mesh=None) -> None:
    """``renders/view_NNN.png`` (per view: reference and reconstruction
    shaded, mask difference, depth error; at least :data:`PICTURE_SIZE`
    pixels tall) and ``evolution.png`` (the snapshot meshes and the final
    one, shaded with their wireframe); ``mesh`` the final mesh
    ``(vertices, faces)`` in the grid frame (default: the scene's)."""
    from .. import pictures as P

    if mesh is None:
        mesh = run.shape.result.numpy()
    v, f = (np.asarray(a) for a in mesh)
    d = os.path.join(run.out, "renders")
    os.makedirs(d, exist_ok=True)
    fit_caster = P.Caster(v, f)
    ref_caster = None if run.ref_mesh is None else P.Caster(*run.ref_mesh)
    for i, cam in enumerate(run.cameras):
        if cam.width != cam.height or cam.principal_point_offset_x or cam.principal_point_offset_y:
            continue  # the panels draw square, centred cameras only
        size = max(PICTURE_SIZE, int(cam.width))
        img = P.view_panels((v, f), cam.to_world, cam.fov, size, ref_mesh=run.ref_mesh, ref_mask=run.ref_mask[i],
                            ref_depth=None if run.ref_depth is None else run.ref_depth[i],
                            title=f"view {i}", fit_caster=fit_caster, ref_caster=ref_caster)
        P.write_png(os.path.join(d, f"view_{i:03d}.png"), img)
    iters = run.cfg.iters
    snaps = [(it, path) for it, path in P.snapshot_meshes(run.out) if it < iters]
    if snaps:
        frames = [(f"iteration {it}", path) for it, path in snaps]
        frames.append((f"final ({iters})", (v / run.scale + run.center, f)))
        P.write_png(os.path.join(run.out, "evolution.png"),
                    P.evolution(frames, run.center, run.scale, max_frames=EVOLUTION_FRAMES))


def color_scores(run, views, spp: int = 64) -> list:
    """PSNR (dB, :func:`~.appearance.psnr`) of the scene's colour renders
    against the reference photos, per view of ``views``; each render beside
    its photo in ``renders/rgb_NNN.png`` (sRGB, at least
    :data:`PICTURE_SIZE` pixels tall)."""
    import mitsuba as mi

    from .. import pictures as P
    from .. import render as R
    from .appearance import linear_to_srgb, psnr

    integrator = run.loop.color_integrator or mi.load_dict(R.color_integrator())
    d = os.path.join(run.out, "renders")
    os.makedirs(d, exist_ok=True)
    out, train = [], set(int(t) for t in run.train)
    with dr.suspend_grad():
        for i in views:
            img = np.asarray(R.render_color(run.scene, int(i), integrator, spp=spp, seed=int(i)).numpy(), np.float32)
            ref = np.asarray(run.ref_rgb[int(i)], np.float32)
            out.append(psnr(img, ref))
            k = max(1, -(-PICTURE_SIZE // ref.shape[0]))
            up = [np.round(np.repeat(np.repeat(linear_to_srgb(a), k, 0), k, 1) * 255).astype(np.uint8)
                  for a in (ref, img)]
            held = "" if int(i) in train else ", held out"
            panels = [P.label(up[0], f"photo, view {int(i)}{held}"), P.label(up[1], f"fit, PSNR {out[-1]:.1f} dB")]
            P.write_png(os.path.join(d, f"rgb_{int(i):03d}.png"), P.grid(panels, cols=2))
    return out


def write_losses(out, history) -> None:
    """``losses.csv`` (a header of :data:`HISTORY_COLUMNS`) and, after at
    least one iteration, ``losses.png`` in ``out``; ``history`` an
    (iterations, columns) array."""
    from .. import pictures as P

    hist = np.asarray(history, np.float64).reshape(-1, len(HISTORY_COLUMNS))
    np.savetxt(os.path.join(out, "losses.csv"), hist, delimiter=",", header=",".join(HISTORY_COLUMNS),
               comments="")
    if len(hist):
        P.write_png(os.path.join(out, "losses.png"), P.losses_plot(hist, list(HISTORY_COLUMNS)))


def finish(run) -> dict:
    """Write the final outputs (the module docstring) from the parameters of
    the last step (the optimiser's) and return the report of metrics.json."""
    cfg, shape, out = run.cfg, run.shape, run.out
    # the shape still holds the parameters the last step started from (or,
    # for a finished run resumed, its initial ones): take the final ones
    run.params.update(run.opt)
    if run.appearance is not None:
        run.loop.write_colors()  # the final colour field, the optimiser's
    sdf = final_sdf(shape, cfg.drop_bubbles)  # one for every output below
    v, f = set_mesh(shape, run.params, training=False, sdf=sdf, appearance=run.appearance,
                    split=cfg.split).numpy()  # also rendered
    floaters = None
    if len(f):  # found either way; removed unless drop_floaters is off
        v2, f2, floaters = remove_floaters(run, v, f)
        floaters["unsupported_components"] = floaters["removed_components"] - floaters["too_small"]
        if cfg.drop_floaters:
            v, f = v2, f2
        else:
            floaters.update(removed_components=0, removed_faces=0)
    slivers = dict(split=cfg.split, collapsed_edges=0)
    if len(f) and cfg.collapse_slivers:
        v, f, done = collapse_needles(run, v, f)
        slivers.update(done)
    elif len(f):
        from ..slivers import sliver_share

        sa = sliver_share(v, f)
        slivers.update(sa_lt_10deg_pct_before=sa, sa_lt_10deg_pct_after=sa)
    colors = None if run.appearance is None else run.appearance.vertex_colors(v)
    v = v / run.scale + run.center
    write_mesh(out, v, f, colors)
    write_renders(run, ((v - run.center) * run.scale, f))
    iou = mask_iou(run.scene, run.ref_mask, run.train)
    heldout_iou = mask_iou(run.scene, run.ref_mask, run.heldout) if len(run.heldout) else None
    psnr = heldout_psnr = None
    if run.appearance is not None:
        psnr = float(np.mean(color_scores(run, run.train)))
        heldout_psnr = float(np.mean(color_scores(run, run.heldout))) if len(run.heldout) else None
    set_mesh(shape, run.params, training=True, appearance=run.appearance)
    history = run.loop.history
    report = {"iterations": cfg.iters, "history_columns": list(HISTORY_COLUMNS),
              "final_losses": dict(zip(HISTORY_COLUMNS, history[-1])) if history else None,
              "faces": int(len(f)), "vertices": int(len(v)), "config": as_dict(cfg),
              # what the fit used (the config's views and depth describe a reference mesh's renders)
              "inputs": {"views": len(run.cameras), "training_views": int(len(run.train)),
                         "depth": run.ref_depth is not None, "color": run.appearance is not None}}
    if run.ref_mesh is not None:
        from ..metrics import mesh_metrics

        rv, rf = run.ref_mesh
        report["metrics"] = mesh_metrics((v - run.center) * run.scale, f, rv, rf) if len(f) else None
        report["reference_closed"] = run.closed
    report["mask_iou"] = iou
    if floaters is not None:
        report["floaters"] = floaters
    report["slivers"] = slivers
    if psnr is not None:
        report["psnr"] = psnr
    if heldout_psnr is not None:
        report["heldout_psnr"] = heldout_psnr
    if heldout_iou is not None:
        report["heldout_mask_iou"] = heldout_iou
        report["heldout_views"] = [int(i) for i in run.heldout]
    report["frame"] = frame(run.scale, run.center)
    # a fit this far from the training views is no result: the inputs are
    # wrong (poses, masks) or the optimisation diverged
    report["converged"] = bool(iou >= cfg.min_iou)
    if not report["converged"]:
        report["warning"] = (f"mask IoU {iou:.3f} on the training views is below min_iou "
                             f"{cfg.min_iou}: check the camera poses and masks")
    if cfg.drop_bubbles:
        from ..bubbles import count_bubbles

        report["bubbles_removed"] = count_bubbles(shape.fc.grid, shape.sdf)
    if cfg.tets:
        report["tets"] = write_tets(os.path.join(out, "tets.msh"), shape, sdf, run.scale, run.center)
    atomic_json(os.path.join(out, "metrics.json"), report)
    write_losses(out, history)
    return report
