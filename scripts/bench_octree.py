#!/usr/bin/env python
"""Benchmark the adaptive octree: triangles and Chamfer distance versus uniform grids.

For each mesh (from ../shared/meshes where that folder exists, the bundled
spot.obj otherwise; scaled to a longest side of 1.8 in [-1, 1]^3) the mesh's
signed distance is sampled on

* uniform grids of 32^3 and 64^3 (and 128^3 with ``--fine``),
* octrees with a 32^3 root refined by :meth:`Octree.refine_by_sdf` (leaves
  near the surface whose trilinear interpolation misses the SDF by more than
  ``tol`` cells) to one and two extra levels,

and extracted in inference mode (no optimisation: the SDF is exact at the
free vertices). Reports triangles, the Chamfer distance to the reference
(mi_flexicubes.metrics, 100k points each), manifold checks, and the median
extraction time side by side in this run. Writes rows of
docs/results/octree.csv and octree_fit.csv, and the section of
docs/benchmarks.md generated from them (``--tables``: from the CSVs alone).

    .venv/bin/python scripts/bench_octree.py [--meshes spot bob_tri] [--tol 0.02]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_meshes import BUNDLED, SHARED, mesh_path  # noqa: E402


def _timed(fn, repeats=3):
    import drjit as dr

    ts = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        out = fn()
        dr.eval(out.vertices, out.faces)
        dr.sync_thread()
        ts.append(time.perf_counter() - t)
    return out, statistics.median(ts[1:])


def surface_cd(v, f, v_ref, f_ref, n=100_000):
    """Two-sided mean squared point-to-surface distance: 100k points of each
    mesh against the other's signed distance (no point-to-point floor)."""
    import numpy as np

    from mi_flexicubes import metrics
    from mi_flexicubes.mesh_sdf import signed_distance

    pa, _ = metrics.sample_surface(v, f, n, 0)
    pb, _ = metrics.sample_surface(v_ref, f_ref, n, 1)
    da = signed_distance(v_ref, f_ref, pa)
    db = signed_distance(v, f, pb)
    return float(np.mean(da ** 2) + np.mean(db ** 2))


def run(names, tols, fine):
    import numpy as np

    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    from mi_flexicubes import metrics
    from mi_flexicubes.recon.references import load_reference_mesh
    from mi_flexicubes.mesh_sdf import signed_distance

    rows = []
    for name in names:
        path = mesh_path(name)
        if not os.path.isfile(path):
            print(f"[bench_octree] {name}: not found in {SHARED} or {BUNDLED}; skipped")
            continue
        ref = load_reference_mesh(path)
        v_ref, f_ref = ref[0], ref[1]

        def sdf(x):
            return signed_distance(v_ref, f_ref, np.asarray(x, np.float64))

        configs = [("uniform 32^3", 32, 0, None), ("uniform 48^3", 48, 0, None), ("uniform 64^3", 64, 0, None)]
        if fine:
            configs.append(("uniform 128^3", 128, 0, None))
        configs += [(f"octree 32^3 + 1 level, tol {t}", 32, 1, t) for t in tols]
        configs += [(f"octree 32^3 + 2 levels, tol {tols[-1]}", 32, 2, tols[-1])]
        for label, res, levels, tol in configs:
            tree = mf.Octree.uniform(res)
            for _ in range(levels):
                tree, _ = tree.refine_by_sdf(sdf, tol=tol)
            s = tree.sample(sdf)
            if levels == 0:
                fc = mf.FlexiCubes(res)
                mesh, sec = _timed(lambda: fc.extract(s))
            else:
                mesh, sec = _timed(lambda: tree.extract(s))
            v, f = mesh.numpy()
            m = metrics.mesh_metrics(v, f, v_ref, f_ref, normalize=None)
            d = metrics.manifold_defects(v, f, merge=False)
            rows.append(dict(mesh=name, config=label, leaves=tree.n_leaves, vertices=tree.n_vertices,
                             faces=len(f), cd=m["cd"], f1=m["f1"], scd=surface_cd(v, f, v_ref, f_ref), nm=d["non_manifold_edges"] + d["non_manifold_vertices"],
                             boundary=d["boundary_edges"], seconds=sec))
            print(f"[bench_octree] {name:12s} {label:24s} leaves {tree.n_leaves:7d} faces {len(f):7d} "
                  f"CD {m['cd']:.3e} surface CD {rows[-1]['scd']:.3e} F1 {m['f1']:.3f} non-manifold {rows[-1]['nm']} {sec:.3f} s", flush=True)
    return rows


def parse_grid(token: str):
    """``(res, refine)`` of a ``--fit-grids`` token: ``N`` the uniform
    N^3 grid, ``Nr`` the N^3 grid refined at half the iterations."""
    refine = token.endswith("r")
    n = token[:-1] if refine else token
    if not n.isdigit() or int(n) < 2:
        raise ValueError(f"--fit-grids: expected N (a uniform N^3 grid) or Nr (N^3 refined at half the "
                         f"iterations), N >= 2, got {token!r}")
    return int(n), refine


def fit_rows(name, iters, image_size, grids, runs=None):
    """Reconstructions of ``name`` from 8 masks + depth at ``image_size``^2
    (the fit's defaults otherwise), one per grid of ``grids`` (tokens of
    :func:`parse_grid`): a refined grid splits half of its surface cells at
    half the iterations (--refine-at, --refine-fraction 0.5). Runs are kept
    in ``runs`` where given (a finished run there is only measured again:
    its seconds are then unknown)."""
    import tempfile

    from mi_flexicubes.fit import FitConfig, fit

    out = []
    path = mesh_path(name)
    for token in grids:
        res, refine = parse_grid(token)
        label = f"{res}^3, refined at iteration {iters // 2}" if refine else f"uniform {res}^3"
        cfg = FitConfig(res=res, iters=iters, image_size=image_size,
                        **(dict(refine_at=(iters // 2,), refine_fraction=0.5) if refine else {}))
        run_dir = (os.path.join(runs, f"{name}-{image_size}px-{iters}it-{token}") if runs
                   else os.path.join(tempfile.mkdtemp(), "run"))
        fresh = not os.path.isdir(run_dir)
        t = time.perf_counter()
        rep = fit(path, run_dir, cfg, progress=False, resume=not fresh)
        seconds = time.perf_counter() - t if fresh else None
        m = rep["metrics"]
        out.append(dict(config=label, faces=rep["faces"], cd=m["cd"], f1=m["f1"], normals=m["in_gt_5deg_pct"],
                        slivers=m["sa_lt_10deg_pct"], components=m["components"],
                        nm=m["non_manifold_edges"] + m["non_manifold_vertices"], iou=rep["mask_iou"],
                        seconds=seconds))
        print(f"[bench_octree] fit {name} {label:32s} faces {rep['faces']:7d} CD {m['cd']:.3e} F1 {m['f1']:.3f} "
              f"IN>5 {m['in_gt_5deg_pct']:.1f} % IoU {rep['mask_iou']:.3f}"
              + (f" {seconds:.0f} s" if seconds is not None else " (measured again)"), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", nargs="+", default=None,
                    help="meshes of the extraction comparison (default: spot bob_tri, those present)")
    ap.add_argument("--tol", type=float, nargs="+", default=[0.1, 0.05, 0.03],
                    help="refine_by_sdf tolerances of its octrees (default: 0.1 0.05 0.03)")
    ap.add_argument("--fine", action="store_true", help="also the uniform 128^3 grid")
    ap.add_argument("--fit-iters", type=int, default=300,
                    help="iterations of the reconstruction comparison (0: skip it; default: 300)")
    ap.add_argument("--fit-mesh", default="spot", help="the mesh of the reconstruction comparison (default: spot)")
    ap.add_argument("--fit-image-size", type=int, default=128,
                    help="width and height of its views in pixels (default: 128)")
    ap.add_argument("--fit-grids", nargs="+", default=["32", "32r", "64"], metavar="GRID",
                    help="its grids: N (uniform N^3) or Nr (N^3 refined at half the iterations) (default: 32 32r "
                         "64)")
    ap.add_argument("--fit-only", action="store_true", help="only the reconstruction comparison")
    ap.add_argument("--fit-runs", default=None,
                    help="keep the comparison's runs in this folder (a finished run there is measured again)")
    from _bench_results import KINDS, store, tables_only, write_tables
    from _bench_runs import add_output_options

    add_output_options(ap)
    a = ap.parse_args()
    if tables_only(a, "bench_octree"):
        return 0
    try:
        grids = [parse_grid(token) for token in a.fit_grids]
    except ValueError as e:
        ap.error(str(e))
    if a.fit_iters < 0:
        ap.error(f"--fit-iters: expected 0 (no fits) or more iterations, got {a.fit_iters}")
    if a.fit_iters == 1 and any(refine for _, refine in grids):
        ap.error("--fit-iters: expected at least 2 iterations (a refined grid splits at half of them), got 1")
    missing = [m for m in a.meshes or () if not os.path.isfile(mesh_path(m))]
    if missing:
        ap.error(f"--meshes: expected meshes of {SHARED} or the bundled spot, got {', '.join(missing)}")
    if a.meshes is None:  # the defaults that are here (the bundled spot only without the shared folder)
        a.meshes = [m for m in ("spot", "bob_tri") if os.path.isfile(mesh_path(m))]
    if a.fit_image_size < 8:
        ap.error(f"--fit-image-size: expected at least 8 pixels, got {a.fit_image_size}")
    if not os.path.isfile(mesh_path(a.fit_mesh)):
        ap.error(f"--fit-mesh: expected a mesh of {SHARED} or the bundled spot, got {a.fit_mesh!r}")
    if not os.path.isdir(SHARED):
        print(f"[bench_octree] {SHARED} is absent: using the bundled spot.obj only")
    import platform

    day, machine = time.strftime("%Y-%m-%d"), f"{platform.machine()}, {os.cpu_count()} cores"
    rows = [dict(date=day, machine=machine, mesh=r["mesh"], grid=r["config"], leaves=r["leaves"],
                 vertices=r["vertices"], triangles=r["faces"], surface_cd=r["scd"], cd=r["cd"], f1=r["f1"],
                 non_manifold=r["nm"], boundary_edges=r["boundary"], extract_s=r["seconds"])
            for r in ([] if a.fit_only else run(a.meshes, a.tol, a.fine))]
    if rows:
        store("octree", rows, ["date", "mesh", "grid"], a.results)
    if a.fit_iters:
        import mi_flexicubes as mf

        mf.select_variant("llvm_ad_rgb")
        fits = [dict(date=day, mesh=a.fit_mesh, iters=a.fit_iters, image_size=a.fit_image_size, grid=r["config"],
                     triangles=r["faces"], cd=r["cd"], f1=r["f1"], in_gt_5deg_pct=r["normals"],
                     sa_lt_10deg_pct=r["slivers"], components=r["components"], mask_iou=r["iou"],
                     non_manifold=r["nm"], seconds=r["seconds"])
                for r in fit_rows(a.fit_mesh, a.fit_iters, a.fit_image_size, a.fit_grids, a.fit_runs)]
        store("octree_fit", fits, ["mesh", "iters", "image_size", "grid"], a.results)
    for p in write_tables(KINDS["bench_octree"], a.results, a.doc):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
