#!/usr/bin/env python
"""Diagnose the edge metrics of finished quality fits: ECD and EF1 across
sampling seeds, and where the edge points lie.

Both modes fit nothing: they read the finished runs that
``scripts/bench_fit_quality.py --runs DIR`` made with the same options
(``--options NAME``, FitConfig flags, ``--sdf-weights``), each checked to be
that run by the library's run identity.

* ``--edge-seeds N``: ECD and EF1 (``mi_flexicubes.metrics.edge_metrics``)
  at seeds 0 to N - 1 of each run, of the reference against itself and of
  FlexiCubes on the reference's exact SDF on the grid (no fitting); rows of
  docs/results/edge_seeds.csv.
* ``--edge-sites N``: the runs' and the references' edge points pooled over
  N samplings and joined into sites (``mi_flexicubes.recon.diagnostics``);
  rows of docs/results/edge_sites.csv.

The tables docs/results/edge_seeds.md and edge_sites.md are generated from
the CSVs (``--tables``: from the CSVs alone).

    .venv/bin/python scripts/bench_edge_sites.py --options 64-views --meshes koala spot --runs RUNS --edge-seeds 10
    .venv/bin/python scripts/bench_edge_sites.py --options 64-views --meshes koala spot --runs RUNS --edge-sites 10
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_results import OPTIONS, PAPER, options_of, store, tables_only, write_tables  # noqa: E402
from _bench_runs import add_fit_options, add_output_options, configs, finished_runs  # noqa: E402


def exact_sdf_mesh(v, f, res=64):
    """``(vertices, faces)``: FlexiCubes with its default weights (Dual
    Marching Cubes) on the reference's exact signed distance at the vertices
    of a ``res``^3 grid over [-1, 1]^3; what a ``res``^3 grid holds of the
    reference without any fitting."""
    import mitsuba as mi

    import mi_flexicubes as mf
    from mi_flexicubes.closest_point import point_mesh_distance
    from mi_flexicubes.mesh_sdf import inside

    fc = mf.FlexiCubes(res)
    pts = fc.grid_vertices
    dist = point_mesh_distance(mi.Point3f(*(mi.Float(np.asarray(v[:, i], np.float32)) for i in range(3))),
                               mi.Vector3u(*(mi.UInt32(np.asarray(f[:, i], np.uint32)) for i in range(3))),
                               pts).numpy()
    sign = np.where(inside(v, f, np.stack([c.numpy() for c in pts], axis=1)), -1.0, 1.0)
    tm = fc.extract(mi.Float((sign * dist).astype(np.float32))).to_trimesh()
    return np.asarray(tm.vertices), np.asarray(tm.faces)


def near_wide_creases(v, f, rv, rf, seed, radius=0.008, tau=0.005):
    """Share of the edge points of ``(v, f)`` (from the samples
    :func:`mi_flexicubes.metrics.edge_metrics` takes at ``seed``) within
    ``tau`` of the reference's points on creases found with the wider
    ``radius``: turns of the normal by more than 78.5 degrees within
    ``radius`` rather than within 0.004 (None where either has none)."""
    from scipy.spatial import cKDTree

    from mi_flexicubes.metrics import edge_points, normalized_samples

    pa, na, pb, nb, _ = normalized_samples(v, f, rv, rf, seed=seed)
    ea, eb = edge_points(pa, na), edge_points(pb, nb, radius)
    if not ea.sum() or not eb.sum():
        return None
    return float(np.mean(cKDTree(pb[eb]).query(pa[ea])[0] < tau))


def _spread(values, paper, lower):
    """``{median, min, max, seeds_ok}`` of per-seed values (None where
    undefined) against the paper's value."""
    x = [v for v in values if v is not None]
    if not x:
        return dict(median=None, min=None, max=None, seeds_ok=None)
    return dict(median=statistics.median(x), min=min(x), max=max(x),
                seeds_ok=sum(v <= paper if lower else v >= paper for v in x))


def edge_seeds(a, cfgs):
    """Rows of ECD and EF1 over ``a.edge_seeds`` samplings: per mesh, the
    reference itself, the exact SDF on the grid and each finished run."""
    from mi_flexicubes.metrics import edge_metrics

    rows = []
    for name, rv, rf, runs in finished_runs(a.meshes, cfgs, a.runs, "--edge-seeds"):
        base = dict(options_of(cfgs[0]), w_sdf="", sdf_scale="")
        scored = [("reference", base, rv, rf), ("exact_sdf", base, *exact_sdf_mesh(rv, rf, cfgs[0].res))]
        scored += [("fit", dict(options_of(cfg), **({} if cfg.w_sdf else dict(sdf_scale=""))), v, f)
                   for cfg, v, f in runs]
        for label, opts, v, f in scored:
            ms = [edge_metrics(v, f, rv, rf, seed=k) for k in range(a.edge_seeds)]
            wide = [x for x in (near_wide_creases(v, f, rv, rf, k) for k in range(a.edge_seeds)) if x is not None]
            print(name, label, opts["w_sdf"], json.dumps(ms), wide, flush=True)
            e = _spread([m["ecd"] for m in ms], PAPER["ecd"], True)
            g = _spread([m["ef1"] for m in ms], PAPER["ef1"], False)
            rows.append(dict(date=time.strftime("%Y-%m-%d"), mesh=name, scored=label, **opts, seeds=a.edge_seeds,
                             edge_points_scored=statistics.median(m["edge_points_reconstruction"] for m in ms),
                             edge_points_reference=statistics.median(m["edge_points_reference"] for m in ms),
                             **{f"ecd_{k}": x for k, x in e.items()}, **{f"ef1_{k}": x for k, x in g.items()},
                             wide_creases_pct=round(100 * statistics.median(wide)) if wide else None))
    return rows


def edge_sites_rows(a, cfgs, min_pct=5.0):
    """Rows of the sites of the finished runs' and the references' edge
    points (``edge_sites`` over ``a.edge_sites`` seeds): sites holding at
    least ``min_pct`` % of either's points, the others summed in one row."""
    from mi_flexicubes.recon.diagnostics import edge_sites

    rows = []
    for name, rv, rf, runs in finished_runs(a.meshes, cfgs, a.runs, "--edge-sites"):
        for cfg, v, f in runs:
            sites = edge_sites(v, f, rv, rf, range(a.edge_sites))
            print(name, cfg.w_sdf, json.dumps(sites, default=lambda x: x.tolist()), flush=True)
            base = dict(date=time.strftime("%Y-%m-%d"), mesh=name, **options_of(cfg), seeds=a.edge_sites,
                        min_pct=min_pct)
            if not cfg.w_sdf:
                base["sdf_scale"] = ""
            big = [s for s in sites if max(s["mesh_pct"], s["reference_pct"]) >= min_pct]
            rest = [s for s in sites if max(s["mesh_pct"], s["reference_pct"]) < min_pct]
            for s in big:
                cx, cy, cz = (float(c) for c in s["center"])
                rows.append(dict(base, cx=cx, cy=cy, cz=cz, fit_pct=s["mesh_pct"], reference_pct=s["reference_pct"],
                                 turn_reference=s["turn_reference"], turn_fit=s["turn_mesh"],
                                 matched_pct=s["matched_pct"]))
            if rest:
                rows.append(dict(base, other_sites=len(rest), fit_pct=sum(s["mesh_pct"] for s in rest),
                                 reference_pct=sum(s["reference_pct"] for s in rest)))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=None, help="mesh names (default: every shared mesh)")
    ap.add_argument("--runs", default=None, help="the folder of the finished runs (bench_fit_quality.py --runs)")
    ap.add_argument("--edge-seeds", dest="edge_seeds", type=int, default=0, metavar="N",
                    help="ECD and EF1 over N samplings of the runs, the references and the exact SDF on the grid")
    ap.add_argument("--edge-sites", dest="edge_sites", type=int, default=0, metavar="N",
                    help="where the runs' and the references' edge points lie, pooled over N samplings")
    add_output_options(ap)
    add_fit_options(ap)
    a = ap.parse_args()
    if tables_only(a, "bench_edge_sites"):
        return 0
    cfgs = configs(ap, a)
    for option in ("edge_seeds", "edge_sites"):
        if getattr(a, option) < 0:
            ap.error(f"--{option.replace('_', '-')}: expected a number of seeds >= 1, got {getattr(a, option)}")
    if not (a.edge_seeds or a.edge_sites):
        ap.error("expected --edge-seeds N or --edge-sites N (or --tables)")
    if not a.runs:
        ap.error("--runs: expected the folder of the finished runs (scripts/bench_fit_quality.py --runs DIR)")
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    if a.edge_seeds:
        store("edge_seeds", edge_seeds(a, cfgs), ["mesh", "scored"] + OPTIONS, a.results)
        write_tables(["edge_seeds"], a.results, a.doc)
    if a.edge_sites:
        store("edge_sites", edge_sites_rows(a, cfgs), ["mesh"] + OPTIONS, a.results)
        write_tables(["edge_sites"], a.results, a.doc)
    print(f"wrote {a.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
