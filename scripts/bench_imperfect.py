#!/usr/bin/env python
"""Benchmark fits from data that is not perfect: masks and camera poses with
the errors of photographs, fitted from image folders.

Per mesh (``--meshes``, default spot and block) the reference is rendered
once at ``--source-size`` (square, default 512) from a Fibonacci rig of
``--views`` cameras at the fit's default rig's distance and fov (and, for
``intrinsics-mixed``, once more from cameras of other film sizes, fovs and
principal points); the masks are binarised (above 0.5: a photograph's cut-out
is binary). Per condition (``--conditions``, default all of
:data:`CONDITIONS`) the masks or cameras are corrupted
(``mi_flexicubes.recon.corrupt``, seeded by ``--corruption-seed``), written
as an image folder in the project's ``cameras.json`` format (8-bit PNG
masks, per-view ``to_world``, ``fov``, principal point) and fitted from it
with masks only (photographs have no depth), the folder's masks
area-resampled to ``--image-size`` by the library. The fit's ``mesh.ply`` is
scored against the reference as ``bench_fit_quality.py`` does
(``mi_flexicubes.metrics.mesh_metrics``): the folder's cameras are in the
reference's normalised frame (``load_reference_mesh``) and cameras.json's
scene frame is the identity, so ``mesh.ply`` is in that frame already.

Every measurement is a row of docs/results/fit_imperfect.csv; the tables are
generated from the CSV: docs/results/fit_imperfect.md and the section
``fit-imperfect`` of docs/benchmarks.md.

    .venv/bin/python scripts/bench_imperfect.py --runs RUNS
    .venv/bin/python scripts/bench_imperfect.py --tables     # markdown from the CSV alone

``--runs DIR`` keeps the source renders (``DIR/renders/``), the image
folders (``DIR/images/``) and the runs (one per mesh, condition and options);
a run already there is continued (resume) if it is the same run, as
``mi-flexicubes fit --resume`` decides.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import zlib

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_meshes import mesh_path  # noqa: E402
from _bench_results import IMPERFECT_CONDITIONS as CONDITIONS  # noqa: E402
from _bench_results import KINDS, store, write_tables  # noqa: E402
from _bench_runs import add_output_options  # noqa: E402

#: the films of ``intrinsics-mixed`` at a source size of 512 (width, height),
#: its horizontal fovs (degrees) and principal point offsets (film fractions)
MIXED_SIZES = [(384, 512), (512, 384), (640, 480)]
MIXED_FOV = (35.0, 50.0)
MIXED_OFFSET = 0.02

#: the fit's options this benchmark sets (FitConfig fields), and its defaults
FIT_FIELDS = ["res", "iters", "views", "batch", "image_size", "seed", "holdout", "init"]
FIT_DEFAULTS = dict(res=64, iters=500, views=32, batch=4, image_size=128, depth=False)

#: the CSV's key: a new measurement of these replaces the old one
KEY = ["mesh", "condition", "res", "iters", "views", "batch", "image_size", "source_size", "init"]


def _rng(seed, condition, view):
    """The generator of one view's corruption (independent of the other
    conditions and views)."""
    return np.random.default_rng([int(seed), zlib.crc32(condition.encode()), int(view)])


def rig_cameras(views, size):
    """The fit's default rig (``render.load_rig``: distance, fov, up) of
    ``views`` Fibonacci views with square films of ``size``."""
    from mi_flexicubes import render as R
    from mi_flexicubes.recon.cameras import Camera

    rig = R.load_rig(None)
    return [Camera(T, float(rig["fov"]), int(size), int(size))
            for T in R.fibonacci_views(views, float(rig["distance"]), rig.get("up", (0, 1, 0)))]


def mixed_cameras(cameras, size, seed):
    """``intrinsics-mixed``'s cameras: each rig camera with a film of
    :data:`MIXED_SIZES` (scaled by ``size / 512``), a horizontal fov in
    :data:`MIXED_FOV` and principal point offsets within
    :data:`MIXED_OFFSET`, moved along its optical axis (through the origin)
    so that the object fills the film's shorter side as much as in the
    rig's square film: distance ``d' = d tan(fov_rig / 2) / tan(fov_s / 2)``
    with ``tan(fov_s / 2) = tan(fov / 2) min(W, H) / W``."""
    from dataclasses import replace

    out = []
    for i, c in enumerate(cameras):
        rng = _rng(seed, "intrinsics-mixed", i)
        w, h = MIXED_SIZES[int(rng.integers(len(MIXED_SIZES)))]
        w, h = max(1, round(w * size / 512)), max(1, round(h * size / 512))
        fov = float(rng.uniform(*MIXED_FOV))
        ox, oy = (float(x) for x in rng.uniform(-MIXED_OFFSET, MIXED_OFFSET, 2))
        t_short = np.tan(np.radians(fov) / 2) * min(w, h) / w
        T = np.asarray(c.to_world, np.float64).copy()
        T[:3, 3] *= np.tan(np.radians(c.fov) / 2) / t_short
        out.append(replace(c, to_world=T, fov=fov, width=w, height=h, principal_point_offset_x=ox,
                           principal_point_offset_y=oy))
    return out


def source_renders(name, cameras, cache, spp):
    """The binary masks of mesh ``name`` (in its normalised frame) from
    ``cameras``, rendered once (``spp`` samples per pixel) and kept in
    ``cache`` (``masks.npz`` and the cameras they are of: rendered again
    where those differ)."""
    from mi_flexicubes.recon.references import load_reference_mesh, render_references
    from mi_flexicubes.recon.rundir import file_digest

    path = mesh_path(name)
    want = dict(mesh=os.path.abspath(path), mesh_id=file_digest(path), spp=int(spp),
                cameras=[c.as_json() for c in cameras])
    meta, data = os.path.join(cache, "renders.json"), os.path.join(cache, "masks.npz")
    if os.path.isfile(meta) and os.path.isfile(data):
        with open(meta) as fh:
            if json.load(fh) == json.loads(json.dumps(want)):
                with np.load(data) as z:
                    return [z[f"view_{i:03d}"] for i in range(len(cameras))]
    os.makedirs(cache, exist_ok=True)
    v, f, _, _ = load_reference_mesh(path)
    with tempfile.TemporaryDirectory() as tmp:
        masks, _ = render_references(v, f, cameras, out_dir=tmp, spp=spp)
    masks = [np.asarray(m).reshape(c.height, c.width) > 0.5 for m, c in zip(masks, cameras)]
    np.savez_compressed(data + ".tmp.npz", **{f"view_{i:03d}": m for i, m in enumerate(masks)})
    os.replace(data + ".tmp.npz", data)
    with open(meta, "w") as fh:
        json.dump(want, fh)
    return masks


def corrupted(condition, masks, cameras, seed):
    """``(masks, cameras)`` of ``condition`` from the true binary masks and
    cameras (for ``intrinsics-mixed``: the masks and cameras of its own
    renders, unchanged):

    * ``clean``: unchanged;
    * ``eroded-2px`` / ``dilated-2px``: each mask eroded / dilated by the
      disc of radius 2 px (the 5x5 diamond);
    * ``salt-pepper-1pct``: 1 % of each mask's pixels flipped;
    * ``missing-chunk``: a disc of 10 % of the object's pixels removed from
      each mask, centred on a random object pixel;
    * ``pose-0.5deg``: each camera rotated by 0.5 degrees about a random axis
      through its centre and moved by 0.5 % of its distance to the origin
      (the masks those of the true poses)."""
    from dataclasses import replace

    from mi_flexicubes.recon import corrupt

    rngs = [_rng(seed, condition, i) for i in range(len(masks))]
    if condition in ("clean", "intrinsics-mixed"):
        return masks, cameras
    if condition == "eroded-2px":
        return [corrupt.erode(m, 2) for m in masks], cameras
    if condition == "dilated-2px":
        return [corrupt.dilate(m, 2) for m in masks], cameras
    if condition == "salt-pepper-1pct":
        return [corrupt.salt_and_pepper(m, 0.01, r) for m, r in zip(masks, rngs)], cameras
    if condition == "missing-chunk":
        return [corrupt.remove_chunk(m, 0.1, r) for m, r in zip(masks, rngs)], cameras
    if condition == "pose-0.5deg":
        return masks, [replace(c, to_world=corrupt.perturb_pose(c.to_world, 0.5, 0.005, r))
                       for c, r in zip(cameras, rngs)]
    raise ValueError(f"condition: expected one of {', '.join(CONDITIONS)}, got {condition!r}")


def write_folder(folder, masks, cameras) -> None:
    """An image folder in the project's ``cameras.json`` format: one 8-bit
    PNG mask per view (0 or 255), its ``to_world``, ``fov`` and principal
    point offsets; written again in full (deterministic: the same inputs give
    the same files)."""
    from PIL import Image

    os.makedirs(folder, exist_ok=True)
    views = []
    for i, (m, c) in enumerate(zip(masks, cameras)):
        name = f"mask_{i:03d}.png"
        Image.fromarray(np.where(m, 255, 0).astype(np.uint8), "L").save(os.path.join(folder, name))
        views.append({"mask": name, "to_world": np.asarray(c.to_world, float).tolist(), "fov": float(c.fov),
                      "principal_point_offset_x": float(c.principal_point_offset_x),
                      "principal_point_offset_y": float(c.principal_point_offset_y)})
    tmp = os.path.join(folder, "cameras.json.tmp")
    with open(tmp, "w") as fh:
        json.dump({"fov": float(cameras[0].fov), "views": views}, fh, indent=1)
    os.replace(tmp, os.path.join(folder, "cameras.json"))


def fit_folder(folder, run_dir, cfg) -> tuple:
    """``(report, seconds)``: the fit of the image folder into ``run_dir``
    (the same run there is continued, or only finished again), and the
    seconds its fitting took over every call (``bench_seconds.json``)."""
    from mi_flexicubes.fit import fit

    done = os.path.isfile(os.path.join(run_dir, "metrics.json"))
    t0 = time.perf_counter()
    rep = fit(folder, run_dir, cfg, progress=False, resume=os.path.isdir(run_dir))
    spent = os.path.join(run_dir, "bench_seconds.json")
    seconds = 0.0
    if os.path.isfile(spent):
        with open(spent) as fh:
            seconds = float(json.load(fh)["seconds"])
    if not done:
        seconds += time.perf_counter() - t0
        with open(spent, "w") as fh:
            json.dump({"seconds": seconds}, fh)
    return rep, seconds


def score(name, run_dir) -> dict:
    """The metrics of the run's ``mesh.ply`` against the reference, both in
    the reference's normalised frame (``bench_fit_quality.py``'s)."""
    import trimesh

    from mi_flexicubes.metrics import mesh_metrics
    from mi_flexicubes.recon.references import load_reference_mesh

    rv, rf, _, _ = load_reference_mesh(mesh_path(name))
    tm = trimesh.load(os.path.join(run_dir, "mesh.ply"), process=False)
    v, f = np.asarray(tm.vertices), np.asarray(tm.faces)
    if not len(f):
        return dict(faces=0)
    return mesh_metrics(v, f, rv, rf)


def folder_label(name, condition, views, source_size, seed) -> str:
    """The image folder of a condition in ``--runs``/images."""
    return f"{name}-{condition}-src{source_size}-{views}v" + (f"-cseed{seed}" if seed else "")


def run_label(name, condition, cfg, source_size, seed) -> str:
    """The folder of a run in ``--runs``: its image folder's label, then the
    fit's options."""
    from mi_flexicubes.fit import FitConfig

    base = FitConfig()
    parts = [f"{folder_label(name, condition, cfg.views, source_size, seed)}-res{cfg.res}-{cfg.image_size}px"
             f"-b{cfg.batch}"]
    if cfg.seed != base.seed:
        parts.append(f"-seed{cfg.seed}")
    if cfg.holdout != base.holdout:
        parts.append(f"-holdout{cfg.holdout}")
    parts.append(f"-init{cfg.init}")
    return "".join(parts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["spot", "block"], help="mesh names (default: spot block)")
    ap.add_argument("--conditions", nargs="+", default=CONDITIONS, choices=CONDITIONS, metavar="CONDITION",
                    help=f"the conditions (default: all: {' '.join(CONDITIONS)})")
    ap.add_argument("--source-size", dest="source_size", type=int, default=512,
                    help="side of the reference renders in pixels, before the fit's resampling (default: 512)")
    ap.add_argument("--source-spp", dest="source_spp", type=int, default=16,
                    help="samples per pixel of the reference renders (default: 16)")
    ap.add_argument("--corruption-seed", dest="corruption_seed", type=int, default=0,
                    help="seed of the corruptions (default: 0)")
    ap.add_argument("--runs", default=None,
                    help="keep the renders, image folders and runs in this folder (default: a temporary one); "
                         "the same run already there is resumed (a finished one only re-measured)")
    add_output_options(ap)
    from mi_flexicubes.recon.config import ConfigError, add_arguments, flag, from_arguments

    add_arguments(ap, defaults=FIT_DEFAULTS, only=FIT_FIELDS)
    a = ap.parse_args()
    if a.tables:
        for p in write_tables(KINDS["bench_imperfect"], a.results, a.doc):
            print("wrote", p)
        return 0
    for opt in ("source_size", "source_spp"):
        if getattr(a, opt) < 1:
            ap.error(f"--{opt.replace('_', '-')}: expected an integer >= 1, got {getattr(a, opt)}")
    try:
        cfg = from_arguments(a, defaults=FIT_DEFAULTS)
    except ConfigError as e:
        ap.error(f"{flag(e.option)}: {e.expected}")
    if cfg.batch > cfg.views:
        ap.error(f"--batch: expected at most --views ({cfg.views}), got {cfg.batch}")
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    runs = a.runs or tempfile.mkdtemp(prefix="bench_imperfect_")
    for name in a.meshes:
        if not os.path.isfile(mesh_path(name)):
            ap.error(f"--meshes: no mesh {name!r} ({mesh_path(name)} not found)")
        rig = rig_cameras(cfg.views, a.source_size)
        tag = f"{name}-src{a.source_size}-{cfg.views}v-spp{a.source_spp}"
        true_masks = source_renders(name, rig, os.path.join(runs, "renders", tag), a.source_spp)
        for condition in a.conditions:
            if condition == "intrinsics-mixed":
                cams = mixed_cameras(rig, a.source_size, a.corruption_seed)
                ms = source_renders(name, cams, os.path.join(runs, "renders", f"{tag}-mixed{a.corruption_seed}"),
                                    a.source_spp)
            else:
                cams, ms = rig, true_masks
            ms, cams = corrupted(condition, ms, cams, a.corruption_seed)
            label = run_label(name, condition, cfg, a.source_size, a.corruption_seed)
            folder = os.path.join(runs, "images",
                                  folder_label(name, condition, cfg.views, a.source_size, a.corruption_seed))
            write_folder(folder, ms, cams)
            run_dir = os.path.join(runs, label)
            rep, seconds = fit_folder(folder, run_dir, cfg)
            m = score(name, run_dir)
            print(name, condition, json.dumps({k: m.get(k) for k in ("cd", "f1", "faces")}),
                  f"mask IoU {rep.get('mask_iou')}", flush=True)
            row = dict(date=time.strftime("%Y-%m-%d"), mesh=name, condition=condition, res=cfg.res,
                       iters=cfg.iters, views=cfg.views, batch=cfg.batch, image_size=cfg.image_size,
                       source_size=a.source_size, init=cfg.init, seconds=seconds, mask_iou=rep.get("mask_iou"),
                       heldout_mask_iou=rep.get("heldout_mask_iou"), faces=m.get("faces"),
                       **{k: m.get(k) for k in ("cd", "f1", "sa_lt_10deg_pct", "non_manifold_edges",
                                                "non_manifold_vertices", "components")})
            store("fit_imperfect", [row], KEY, a.results)
            write_tables(["fit_imperfect"], a.results, a.doc)
    print(f"wrote {a.results}/fit_imperfect.csv and its tables")
    return 0


if __name__ == "__main__":
    sys.exit(main())
