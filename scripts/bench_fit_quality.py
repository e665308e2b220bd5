#!/usr/bin/env python
"""Benchmark the reconstruction's quality: fits of the shared meshes under a
named option set, scored with the metrics of docs/metrics.md.

Each mesh of ../shared/meshes (the bundled spot.obj where that folder is
absent; ``--meshes`` to choose) is fitted once per ``--sdf-weights`` weight
(0: SDF loss off) with the options of ``--options NAME`` (a named set, see
``--help``), any FitConfig flag overriding its field. Every measurement is a
row of docs/results/fit_quality.csv (its options, date and whether it was
measured right after the fit or again by ``--rescore``); the tables are then
generated from the CSV: docs/results/fit_quality.md (every option set) and
the headline section of docs/benchmarks.md (the recommended options).

    .venv/bin/python scripts/bench_fit_quality.py --options 64-views --runs RUNS
    .venv/bin/python scripts/bench_fit_quality.py --options 64-views --runs RUNS --rescore
    .venv/bin/python scripts/bench_fit_quality.py --calibration      # the metric floor
    .venv/bin/python scripts/bench_fit_quality.py --tables           # markdown from the CSVs alone

``--runs DIR`` keeps each run in ``DIR/<mesh>-sdf<weight>-<views>v`` (plus
each other non-default option); a run already there is continued (resume) if
it is the same run, as ``mi-flexicubes fit --resume`` decides: run.json's
identity (``mi_flexicubes.recon.rundir.run_identity``). ``--rescore`` fits
nothing and measures those runs' ``mesh.ply`` again, refusing a folder that
holds another run or one of other iterations. ``--calibration`` measures
each reference against itself (docs/results/metric_floor.csv).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_meshes import mesh_path  # noqa: E402
from _bench_results import KINDS, OPTIONS, options_of, store, write_tables  # noqa: E402
from _bench_runs import (add_fit_options, add_output_options, configs, finished_run, mesh_names,  # noqa: E402
                         run_mesh, run_name)


def quality(mesh, cfg, run_dir=None):
    """The report of one fit of ``mesh`` with ``cfg``, kept in ``run_dir`` if
    given (a run already there is continued from its checkpoint, or only
    finished again if it was complete; another run there is refused)."""
    from mi_flexicubes.fit import fit

    run_dir = run_dir or os.path.join(tempfile.mkdtemp(), "run")
    return fit(mesh, run_dir, cfg, progress=False, resume=os.path.isdir(run_dir))


def rescore(mesh, run_dir, cfg):
    """The report of the finished run of ``cfg`` in ``run_dir`` with its
    metrics measured again (current mi_flexicubes.metrics) on its mesh.ply."""
    from mi_flexicubes.metrics import mesh_metrics
    from mi_flexicubes.recon.references import load_reference_mesh

    rep = finished_run(mesh, run_dir, cfg, "--rescore")
    rv, rf, scale, center = load_reference_mesh(mesh)
    v, f = run_mesh(run_dir, scale, center)
    rep["metrics"] = mesh_metrics(v, f, rv, rf)
    rep["faces"] = int(len(f))
    return rep


QUALITY_METRICS = ["cd", "f1", "ecd", "ecd_l1", "ef1", "in_gt_5deg_pct", "sa_lt_10deg_pct", "non_manifold_edges",
                   "non_manifold_vertices", "edge_points_reconstruction", "edge_points_reference"]


def own_mask_iou(name) -> float:
    """The mask IoU of the reference mesh itself, rendered again (another
    sampling seed) against its references at the fit's default rig: the
    score of a perfect fit (``mask_iou``, training views)."""
    import mitsuba as mi

    from mi_flexicubes import render as R
    from mi_flexicubes.fit import FitConfig
    from mi_flexicubes.recon.references import mask_iou
    from mi_flexicubes.recon.run import Reconstruction

    with tempfile.TemporaryDirectory() as d:
        rec = Reconstruction(mesh_path(name), os.path.join(d, "run"), FitConfig(iters=1, init="sphere"))
        v, f = rec.ref_mesh  # the grid's frame, as the fit's mesh
        scene = mi.load_dict(R.mask_scene_dict(R.mesh_shape(v, f), rec.cameras))
        return mask_iou(scene, rec.ref_mask, rec.train)


def calibration(names):
    """Rows of the metric floor: each normalised reference against itself."""
    from mi_flexicubes.metrics import mesh_metrics
    from mi_flexicubes.recon.references import load_reference_mesh

    rows = []
    for name in mesh_names(names):
        v, f, _, _ = load_reference_mesh(mesh_path(name))
        m = mesh_metrics(v, f, v, f)
        raw = mesh_metrics(v, f, v, f, normalize=None)
        side1 = mesh_metrics(v / 1.8, f, v / 1.8, f, normalize=None)
        iou = own_mask_iou(name)
        print(name, json.dumps(m), f"mask IoU {iou:.4f}", flush=True)
        rows.append(dict(date=time.strftime("%Y-%m-%d"), mesh=name, f1_side1=side1["f1"], cd_side18=raw["cd"],
                         f1_side18=raw["f1"], mask_iou_self=iou, **{k: m[k] for k in (
                             "edge_points_reference", "cd", "f1", "ecd", "ecd_l1", "ef1", "in_gt_5deg_pct",
                             "sa_lt_10deg_pct", "self_intersecting_edges")}))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=None, help="mesh names (default: every shared mesh)")
    ap.add_argument("--runs", default=None,
                    help="keep the runs in this folder (one sub-folder per mesh and options; default: temporary "
                         "folders); the same run already there is resumed (a finished one only re-measured)")
    ap.add_argument("--rescore", action="store_true",
                    help="no fitting: measure the finished runs in --runs again with the current metrics")
    ap.add_argument("--calibration", action="store_true",
                    help="no fitting: measure each reference against itself (the metrics' floor)")
    add_output_options(ap)
    add_fit_options(ap)
    a = ap.parse_args()
    here = KINDS["bench_fit_quality"]
    if a.tables:
        for p in write_tables(here, a.results, a.doc):
            print("wrote", p)
        return 0
    cfgs = configs(ap, a)
    if a.rescore and not a.runs:
        ap.error("--rescore: expected --runs DIR (the folder of the finished runs)")
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    if a.calibration:
        store("metric_floor", calibration(a.meshes), ["mesh"], a.results)
        write_tables(["metric_floor"], a.results, a.doc)
        return 0
    for name in mesh_names(a.meshes):
        path = mesh_path(name)
        for cfg in cfgs:
            run_dir = os.path.join(a.runs, run_name(name, cfg)) if a.runs else None
            rep = rescore(path, run_dir, cfg) if a.rescore else quality(path, cfg, run_dir)
            m = rep["metrics"]
            print(name, cfg.w_sdf, json.dumps(m), flush=True)
            row = dict(date=time.strftime("%Y-%m-%d"), source="rescore" if a.rescore else "fit", mesh=name,
                       faces=rep["faces"], **options_of(cfg), **{k: m[k] for k in QUALITY_METRICS},
                       components=m.get("components"), components_reference=m.get("components_reference"),
                       far_pct=m.get("far_pct"), mask_iou=rep.get("mask_iou"))
            if not cfg.w_sdf:
                row["sdf_scale"] = ""  # does not act without the SDF loss
            store("fit_quality", [row], ["mesh"] + OPTIONS, a.results)
            write_tables(["fit_quality"], a.results, a.doc)
    print(f"wrote {a.results}/fit_quality.csv and its tables")
    return 0


if __name__ == "__main__":
    sys.exit(main())
