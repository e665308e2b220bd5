#!/usr/bin/env python
"""Benchmark the colour fitted with the shape (``--color``): held-out PSNR,
and the geometry with and without the RGB loss.

Each mesh (``--meshes``, default spot and block; ../shared/meshes, else the
bundled spot) is painted with a smooth colour, a sine of the position per
channel in the fit's frame (:func:`paint`), and written once as a PLY with
vertex colours into ``out/color_meshes/``. It is fitted twice with masks
only (photographs have no depth), every ``--holdout``-th view held out: once
without the RGB loss, once with ``--color``. Every measurement is a row of
docs/results/fit_color.csv; the tables are generated from it:
docs/results/fit_color.md and the section ``fit-color`` of
docs/benchmarks.md.

    .venv/bin/python scripts/bench_color.py --runs RUNS
    .venv/bin/python scripts/bench_color.py --tables      # markdown from the CSV alone

``--runs DIR`` keeps each run in ``DIR/<mesh>-color|shape-...``; a run
already there is continued (resume) if it is the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_meshes import ROOT, mesh_path  # noqa: E402
from _bench_results import COLOR_OPTIONS, KINDS, cell, store, tables_only  # noqa: E402
from _bench_runs import add_output_options  # noqa: E402

COLOR_DIR = os.path.join(ROOT, "out", "color_meshes")


def paint(v_grid) -> np.ndarray:
    """(V, 3) sRGB colours in [0.1, 0.9] of points in the fit's frame (the
    box [-0.9, 0.9]^3): a sine of the position per channel, a few periods
    across the object."""
    x, y, z = (v_grid[:, a] for a in range(3))
    return np.clip(np.stack([0.55 + 0.35 * np.sin(4.0 * x + 0.3), 0.5 + 0.35 * np.sin(5.0 * y + 1.0),
                             0.45 + 0.35 * np.sin(3.0 * z + 2.0)], 1), 0.0, 1.0)


def colored_mesh(name: str) -> str:
    """The PLY of mesh ``name`` painted by :func:`paint` (its own
    coordinates, vertices merged), written on first use."""
    import trimesh

    from mi_flexicubes.mesh import read_mesh
    from mi_flexicubes.recon.references import load_reference_mesh

    path = os.path.join(COLOR_DIR, name + ".ply")
    if os.path.isfile(path):
        return path
    src = mesh_path(name)
    v, f = read_mesh(src, "mesh", merge=True)
    vg, _, _, _ = load_reference_mesh(src)
    colors = np.round(paint(vg) * 255).astype(np.uint8)
    os.makedirs(COLOR_DIR, exist_ok=True)
    tmp = path + ".tmp.ply"
    trimesh.Trimesh(v, f, vertex_colors=colors, process=False).export(tmp)
    os.replace(tmp, path)
    return path


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["spot", "block"], help="mesh names (default: spot block)")
    ap.add_argument("--runs", default=None, help="keep the runs in this folder (default: temporary folders)")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--iters", type=int, default=1000)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--image-size", dest="image_size", type=int, default=128)
    ap.add_argument("--holdout", type=int, default=4, help="hold every K-th view out (default: 4)")
    ap.add_argument("--only", choices=("shape", "color"), default=None,
                    help="fit only without (shape) or only with (color) the RGB loss")
    add_output_options(ap)
    a = ap.parse_args()
    if tables_only(a, "bench_color"):
        return 0
    import mi_flexicubes as mf
    from mi_flexicubes.fit import FitConfig, fit
    from mi_flexicubes.recon.config import ConfigError, validate

    mf.select_variant("llvm_ad_rgb")
    for name in a.meshes:
        path = colored_mesh(name)
        for color in (False, True):
            if a.only and (a.only == "color") != color:
                continue
            try:
                cfg = validate(FitConfig(res=a.res, iters=a.iters, views=a.views, batch=a.batch,
                                         image_size=a.image_size, holdout=a.holdout, depth=False, color=color))
            except ConfigError as e:
                ap.error(f"--{e.option.replace('_', '-')}: {e.expected}")
            label = (f"{name}-{'color' if color else 'shape'}-{a.views}v-h{a.holdout}-res{a.res}-"
                     f"{a.image_size}px-b{a.batch}-{a.iters}it")
            run_dir = os.path.join(a.runs, label) if a.runs else os.path.join(tempfile.mkdtemp(), "run")
            t = time.time()
            rep = fit(path, run_dir, cfg, progress=False, resume=os.path.isdir(run_dir))
            m = rep["metrics"]
            print(name, "color" if color else "shape", json.dumps({k: rep.get(k) for k in (
                "psnr", "heldout_psnr", "mask_iou", "heldout_mask_iou")}), m["cd"], m["f1"], flush=True)
            row = dict(date=time.strftime("%Y-%m-%d"), mesh=name, **{k: cell(getattr(cfg, k)) for k in COLOR_OPTIONS},
                       **{k: m[k] for k in ("cd", "f1", "sa_lt_10deg_pct", "non_manifold_edges",
                                            "non_manifold_vertices", "components")},
                       faces=rep["faces"], mask_iou=rep["mask_iou"], heldout_mask_iou=rep.get("heldout_mask_iou"),
                       psnr=rep.get("psnr"), heldout_psnr=rep.get("heldout_psnr"), seconds=round(time.time() - t, 1))
            store("fit_color", [row], ["mesh"] + COLOR_OPTIONS, a.results)
            tables_only(argparse.Namespace(tables=True, results=a.results, doc=a.doc), "bench_color")
    return 0


if __name__ == "__main__":
    sys.exit(main())
