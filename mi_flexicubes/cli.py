"""Command line: ``mi-flexicubes demo | fit | extract | shapes``.

* ``demo``: a short reconstruction of the bundled Spot mesh (by default
  32^3, 300 iterations, 8 views of 64^2: a few minutes on two cores), with
  its mesh, renders and metrics under ``--out``;
* ``fit``: the full reconstruction (:mod:`mi_flexicubes.fit`);
* ``extract``: sample a built-in SDF, extract the FlexiCubes mesh (on an
  adaptive octree with ``--levels``), write a PLY and print its statistics;
* ``shapes``: ``extract`` for the torus, the sphere and (with QEF) the
  rotated cube.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _stats(mesh, elapsed):
    import numpy as np

    tm = mesh.to_trimesh()
    tm.merge_vertices()
    return dict(vertices=int(mesh.num_vertices), faces=int(mesh.num_faces),
                watertight=bool(tm.is_watertight), winding_consistent=bool(tm.is_winding_consistent),
                volume=float(tm.volume) if len(tm.faces) else 0.0,
                mean_l_dev=float(np.mean(mesh.l_dev.numpy())) if mesh.num_dual_vertices else 0.0,
                seconds=round(elapsed, 4))


def _extract(shape, res, qef, variant, levels=0, tol=0.05):
    import mi_flexicubes as mf

    mf.select_variant(variant)
    import mitsuba as mi
    import numpy as np

    from mi_flexicubes import sdf as sdfs

    f, grad = sdfs.get(shape)
    if levels:  # an adaptive octree refined where the grid misses the SDF

        def f_np(x):
            x = np.asarray(x, np.float32)
            return f(mi.Point3f(*[mi.Float(c) for c in x.T])).numpy()

        cells = mf.Octree.uniform(res)
        for _ in range(levels):
            cells, _ = cells.refine_by_sdf(f_np, tol=tol)
        values = cells.sample(f_np)
    else:
        cells = mf.FlexiCubes(res)
        values = f(cells.grid_vertices)
    t = time.perf_counter()
    mesh = cells.extract(values, grad_func=grad if qef else None)
    mesh.numpy()
    return mesh, time.perf_counter() - t


def _write(mesh, path):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as fh:
        fh.write(mesh.to_trimesh().export(file_type="ply"))
    os.replace(tmp, path)


def cmd_extract(args):
    if args.levels < 0 or not args.tol > 0:
        raise SystemExit("mi-flexicubes extract: --levels: expected an integer >= 0 and --tol a number > 0")
    mesh, el = _extract(args.shape, args.res, args.qef, args.variant, args.levels, args.tol)
    _write(mesh, args.out)
    st = _stats(mesh, el)
    st["out"] = args.out
    print(json.dumps(st, indent=2))
    return 0


def _run_fit(command, reference, out, cfg, resume):
    """Run a reconstruction; ``(report, 0)``, or ``(None, exit status)`` after
    printing why it stopped."""
    from .fit import RunError, fit

    try:
        return fit(reference, out, cfg, resume=resume), 0
    except RunError as e:
        print(f"mi-flexicubes {command}: {e}", file=sys.stderr)
        return None, 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: continue with the same command and --resume (checkpoints in {out})",
              file=sys.stderr)
        return None, 130


DEMO_MESH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                         "tests", "data", "meshes", "spot.obj")


def cmd_demo(args):
    import mi_flexicubes as mf

    mf.select_variant(args.variant)
    from .fit import FitConfig

    if not os.path.isfile(DEMO_MESH):
        print(f"mi-flexicubes demo: the bundled mesh {DEMO_MESH} is missing", file=sys.stderr)
        return 2
    cfg = FitConfig(res=args.res, iters=args.iters, views=8, image_size=args.image_size,
                    checkpoint_every=50, snapshot_every=25)
    print(f"reconstructing {DEMO_MESH} at {args.res}^3 from 8 rendered views "
          f"({args.iters} iterations) into {args.out}")
    report, rc = _run_fit("demo", DEMO_MESH, args.out, cfg, args.resume)
    if report is None:
        return rc
    m = report["metrics"]
    print(json.dumps({"faces": report["faces"], "mask_iou": round(report["mask_iou"], 4),
                      "chamfer": m["cd"], "f1": round(m["f1"], 3),
                      "non_manifold_edges": m["non_manifold_edges"]}, indent=2))
    print(f"mesh: {os.path.join(args.out, 'mesh.ply')}; renders: {os.path.join(args.out, 'renders')}; "
          f"metrics: {os.path.join(args.out, 'metrics.json')}")
    ok = m["non_manifold_edges"] == 0 and report["mask_iou"] > 0.8
    print("demo ok" if ok else "DEMO FAILED: the reconstruction did not converge")
    return 0 if ok else 1


def cmd_shapes(args):
    os.makedirs(args.out, exist_ok=True)
    report = {}
    for shape, qef in (("torus", False), ("sphere", False), ("cube", True)):
        mesh, el = _extract(shape, args.res, qef, args.variant)
        path = os.path.join(args.out, f"{shape}{'_qef' if qef else ''}.ply")
        _write(mesh, path)
        report[os.path.basename(path)] = _stats(mesh, el)
        print(f"{path}: {report[os.path.basename(path)]}")
    with open(os.path.join(args.out, "stats.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    ok = all(r["watertight"] and r["winding_consistent"] and r["volume"] > 0 for r in report.values())
    print("all meshes closed and outward-wound" if ok else "DEFECT: a mesh is not closed")
    return 0 if ok else 1


def cmd_fit(args):
    import mi_flexicubes as mf

    mf.select_variant(args.variant)
    from dataclasses import fields

    from .fit import FitConfig

    cfg = FitConfig(**{f.name: getattr(args, f.name) for f in fields(FitConfig)
                       if getattr(args, f.name, None) is not None})
    cfg.refine_at = tuple(cfg.refine_at)
    for name in ("res", "iters", "views", "image_size", "batch", "spp", "checkpoint_every"):
        if getattr(cfg, name) < 1:
            raise SystemExit(f"mi-flexicubes fit: --{name.replace('_', '-')}: expected an integer >= 1, "
                             f"got {getattr(cfg, name)}")
    report, rc = _run_fit("fit", args.reference, args.out, cfg, args.resume)
    if report is None:
        return rc
    summary = {k: report[k] for k in ("faces", "vertices", "mask_iou") if k in report}
    if report.get("metrics"):
        summary.update({k: report["metrics"][k] for k in ("cd", "f1", "ecd", "ef1", "sa_lt_10deg_pct",
                                                           "non_manifold_edges", "non_manifold_vertices",
                                                           "components")})
    if "bubbles_removed" in report:
        summary["bubbles_removed"] = report["bubbles_removed"]
    print(json.dumps(summary, indent=2))
    extra = f", {os.path.join(args.out, 'tets.msh')}" if report.get("tets") else ""
    print(f"wrote {os.path.join(args.out, 'mesh.ply')}{extra} and {os.path.join(args.out, 'metrics.json')}")
    return 0


def main(argv=None):
    from .fit import DEPTH_LOSSES, SDF_LOSSES

    p = argparse.ArgumentParser(prog="mi-flexicubes", description=__doc__.splitlines()[0])
    p.add_argument("--variant", default=None, help="Mitsuba variant (default: cuda_ad_rgb if available, else llvm_ad_rgb)")
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("extract", help="extract a built-in SDF and write a PLY")
    e.add_argument("--shape", default="sphere", choices=["sphere", "torus", "cube"])
    e.add_argument("--res", type=int, default=64)
    e.add_argument("--qef", action="store_true", help="QEF placement with the analytic gradient")
    e.add_argument("--levels", type=int, default=0,
                   help="refine an adaptive octree this many levels where the grid misses the SDF (default 0)")
    e.add_argument("--tol", type=float, default=0.05, help="refinement tolerance, a fraction of a cell (default 0.05)")
    e.add_argument("--out", default="out/mesh.ply")
    d = sub.add_parser("shapes", help="extract the built-in shapes and print their statistics")
    d.add_argument("--res", type=int, default=64)
    d.add_argument("--out", default="out/shapes")
    dm = sub.add_parser("demo", help="a short reconstruction of the bundled Spot mesh")
    dm.add_argument("--res", type=int, default=32)
    dm.add_argument("--iters", type=int, default=300)
    dm.add_argument("--image-size", dest="image_size", type=int, default=64)
    dm.add_argument("--out", default="out/demo")
    dm.add_argument("--resume", action="store_true", help="continue an interrupted demo")
    fp = sub.add_parser("fit", help="reconstruct a reference mesh or image folder by inverse rendering")
    fp.add_argument("reference", help="a mesh file (.obj, .ply, ...) or a folder with masks and cameras.json")
    fp.add_argument("--res", type=int, default=64)
    fp.add_argument("--iters", type=int, default=1000)
    fp.add_argument("--views", type=int, default=8)
    fp.add_argument("--image-size", dest="image_size", type=int, default=128)
    fp.add_argument("--batch", type=int, default=None, help="views rendered per iteration (default 4)")
    fp.add_argument("--seed", type=int, default=0)
    fp.add_argument("--spp", type=int, default=None)
    fp.add_argument("--init", default=None, help="sphere (default), random, or an SDF/mesh file")
    fp.add_argument("--w-sdf", dest="w_sdf", type=float, default=None,
                    help="weight of the SDF loss against a closed reference mesh (paper: 2000; default off)")
    fp.add_argument("--sdf-loss", dest="sdf_loss", choices=SDF_LOSSES, default=None,
                    help="what the SDF loss measures: the interpolated grid SDF (grid, the default) or the "
                         "signed distance to the extracted mesh (mesh, as the paper's benchmark code)")
    fp.add_argument("--sdf-samples", dest="sdf_samples", type=int, default=None,
                    help="SDF-loss points per iteration with --sdf-loss mesh (default 1000)")
    fp.add_argument("--sdf-scale", dest="sdf_scale", type=float, default=None,
                    help="with --sdf-loss grid: fit the grid SDF to this multiple of the reference's distance "
                         "(default in docs/reconstruction.md)")
    fp.add_argument("--w-dev", dest="w_dev", type=float, default=None,
                    help="weight of the L_dev regulariser (default 0.5, the paper's benchmark code; see "
                         "docs/reconstruction.md for the SDF loss)")
    fp.add_argument("--lr-decay", dest="lr_decay", type=float, default=None,
                    help="learning rates times 10^(-D * iteration) (default 2e-4, the paper's code; 0: constant)")
    fp.add_argument("--no-depth", dest="depth", action="store_false", default=None)
    fp.add_argument("--depth-loss", dest="depth_loss", choices=DEPTH_LOSSES, default=None,
                    help="depth term: the per-pixel |difference| averaged over all pixels (norm, the default, as "
                         "the paper's benchmark code) or the mean squared difference on pixels covered in both (l2)")
    fp.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=None)
    fp.add_argument("--refine-at", dest="refine_at", type=int, nargs="+", default=None,
                    help="iterations at which to refine the grid adaptively (an octree): the surface cells "
                         "with the largest running image-loss gradient are split")
    fp.add_argument("--refine-fraction", dest="refine_fraction", type=float, default=None,
                    help="share of the surface cells split at each refinement (default 0.3)")
    fp.add_argument("--tets", action="store_true", default=None,
                    help="also write OUT/tets.msh, a tetrahedral mesh of the result (Gmsh MSH 2.2)")
    fp.add_argument("--drop-bubbles", dest="drop_bubbles", action="store_true", default=None,
                    help="write the final outputs without bubbles (12-triangle closed surfaces around single grid "
                         "vertices of the other sign than all six neighbours; see docs/reconstruction.md)")
    fp.add_argument("--out", required=True)
    fp.add_argument("--resume", action="store_true", help="continue the run saved in --out (a finished run: "
                    "write its outputs again, with --tets and --drop-bubbles as given)")
    args = p.parse_args(argv)
    if getattr(args, "res", 1) < 1:
        p.error(f"--res: expected an integer >= 1, got {args.res}")
    return {"extract": cmd_extract, "shapes": cmd_shapes, "demo": cmd_demo, "fit": cmd_fit}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
