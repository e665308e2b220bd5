"""Command line: ``mi-flexicubes demo | fit | extract | shapes | render | view``.

* ``demo``: a short reconstruction of the bundled Spot mesh (32^3, 300
  iterations, 8 views of 64^2 by default), with its mesh, renders and metrics
  under ``--out``;
* ``fit``: the full reconstruction (:mod:`mi_flexicubes.fit`); its flags are
  generated from :class:`~mi_flexicubes.recon.config.FitConfig`;
* ``extract``: sample a built-in SDF (``--shape``), a mesh's signed distance
  (``--mesh``, :mod:`mi_flexicubes.mesh_grid`), a user's SDF grid
  (``--grid``) or a fit's last checkpoint (``--run``), extract the FlexiCubes
  mesh (on an adaptive octree with ``--levels``, built-in shapes only), write
  a PLY and print its statistics (exit status 3 when the surface is empty);
* ``shapes``: ``extract`` for the torus, the sphere and (with QEF) the
  rotated cube;
* ``render``: a shaded PNG of a mesh file or of a run folder's final mesh
  (:mod:`mi_flexicubes.pictures`), optionally with its wireframe or as a
  turntable of views.
* ``view``: a mesh, a tet mesh or a run folder in the browser
  (:mod:`mi_flexicubes.view`, the ``[view]`` extra), or ``--html`` a
  self-contained static page.

Exit status: 0 done; 2 bad usage or input (a one-line message naming the
flag or file); 3 a result that is not usable (a fit that did not converge, an
empty surface), its outputs kept; 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

#: exit statuses (see the module docstring)
EXIT_USAGE, EXIT_FAILED, EXIT_INTERRUPTED = 2, 3, 130

DESCRIPTION = ("FlexiCubes isosurface extraction and multi-view reconstruction with Mitsuba 3 "
               "(Dr.Jit arrays, differentiable end to end).")
VARIANT_HELP = ("Mitsuba variant to run in (default: cuda_ad_rgb when a CUDA device is usable, else "
                "llvm_ad_rgb; or the MI_FLEXICUBES_VARIANT environment variable)")

#: the demo's options where they differ from the fit's (shown in its --help)
DEMO_DEFAULTS = dict(res=32, iters=300, views=8, image_size=64, checkpoint_every=50, snapshot_every=25)


class UsageError(Exception):
    """Bad usage: printed as one line, exit status 2."""


def _demo_mesh():
    from .resources import demo_mesh

    return demo_mesh()


DEMO_MESH = _demo_mesh()


def _stats(mesh, elapsed):
    import numpy as np

    from .metrics import count_components

    tm = mesh.to_trimesh()
    tm.merge_vertices()
    return dict(vertices=int(mesh.num_vertices), faces=int(mesh.num_faces),
                watertight=bool(tm.is_watertight), winding_consistent=bool(tm.is_winding_consistent),
                volume=float(tm.volume) if len(tm.faces) else 0.0,
                components=int(count_components(tm.vertices, tm.faces, merge=False)) if len(tm.faces) else 0,
                mean_l_dev=float(np.mean(mesh.l_dev.numpy())) if mesh.num_dual_vertices else 0.0,
                seconds=round(elapsed, 4))


def _select_variant(args):
    import mi_flexicubes as mf

    try:
        return mf.select_variant(getattr(args, "variant", None))
    except ValueError as e:
        raise UsageError(f"--{e}") from None


#: the built-in SDFs (``mi_flexicubes.sdf.SHAPES``; named here so that the
#: parser does not import Mitsuba)
SHAPE_NAMES = ("sphere", "torus", "cube", "plate", "blade", "wireframe", "ring")


def _extract(shape, res, qef, levels=0, tol=0.05, split="gamma"):
    import mitsuba as mi
    import numpy as np

    import mi_flexicubes as mf
    from mi_flexicubes import sdf as sdfs
    from mi_flexicubes.grid import Grid, check_memory

    try:
        check_memory(Grid.create(res), training=False)
    except (ValueError, MemoryError) as e:
        raise UsageError(f"--res: {str(e).split(': ', 1)[-1]}") from None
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
    mesh = cells.extract(values, grad_func=grad if qef else None, split=split)
    mesh.numpy()
    return mesh, time.perf_counter() - t


def _write(mesh, path):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as fh:
        fh.write(mesh.to_trimesh().export(file_type="ply"))
    os.replace(tmp, path)


def _load_mesh_file(path, flag="--mesh"):
    from .mesh import read_mesh

    try:
        return read_mesh(path, flag)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _extract_mesh(args):
    import mi_flexicubes as mf
    from mi_flexicubes import mesh_grid
    from mi_flexicubes.grid import Grid, check_memory

    v, f = _load_mesh_file(args.mesh)
    try:
        check_memory(Grid.create(args.res), training=False)
    except (ValueError, MemoryError) as e:
        raise UsageError(f"--res: {str(e).split(': ', 1)[-1]}") from None
    try:
        prepared = mesh_grid.prepare_mesh(v, f)
        bbox = mesh_grid.fitted_bbox(prepared[0], args.res, args.margin)
    except ValueError as e:
        raise UsageError(f"--mesh: {args.mesh}: {str(e).split(': ', 1)[-1]}") from None
    sdf, bbox, info = mesh_grid.grid_sdf(None, None, args.res, bbox=bbox, prepared=prepared)
    info["sdf_seconds"] = info.pop("seconds")
    fc = mf.FlexiCubes(args.res, bbox=bbox)
    grad = mesh_grid.mesh_grad_func(prepared[0], prepared[1]) if args.qef else None
    t = time.perf_counter()
    mesh = fc.extract(sdf, grad_func=grad, split=args.split)
    mesh.numpy()
    return mesh, time.perf_counter() - t, info


def _load_grid_file(path):
    import numpy as np

    if not os.path.isfile(path):
        raise UsageError(f"--grid: no such file: {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as e:
        raise UsageError(f"--grid: cannot read {path} as .npy/.npz: {e}") from None
    if isinstance(data, np.lib.npyio.NpzFile):
        keys = list(data.keys())
        if not keys:
            raise UsageError(f"--grid: {path} holds no arrays")
        key = "sdf" if "sdf" in keys else keys[0]
        arr = data[key]
    else:
        arr = data
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fiu":
        raise UsageError(f"--grid: {path}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float32)
    if arr.ndim == 1:
        n = int(round(len(arr) ** (1 / 3)))
        if n ** 3 != len(arr) or n < 2:
            raise UsageError(f"--grid: {path}: a flat array needs n^3 values (n >= 2), got {len(arr)}; "
                             "or save it with shape (nx, ny, nz)")
        arr = arr.reshape(n, n, n).transpose(2, 1, 0)  # x fastest -> [x, y, z]
    if arr.ndim != 3 or min(arr.shape) < 2:
        raise UsageError(f"--grid: {path}: expected shape (nx, ny, nz) with every n >= 2, or n^3 values, "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise UsageError(f"--grid: {path}: {int(np.sum(~np.isfinite(arr)))} values are NaN or Inf")
    return arr


def _extract_grid(args):
    import numpy as np

    import mi_flexicubes as mf

    arr = _load_grid_file(args.grid)
    b = args.bbox if args.bbox is not None else [-1, -1, -1, 1, 1, 1]
    lo, hi = np.asarray(b[:3], float), np.asarray(b[3:], float)
    if not np.all(np.isfinite(b)) or not np.all(hi > lo):
        raise UsageError(f"--bbox: expected XMIN YMIN ZMIN XMAX YMAX ZMAX with max > min, got {b}")
    res = tuple(int(s) - 1 for s in arr.shape)
    try:
        fc = mf.FlexiCubes(res, bbox=(tuple(lo), tuple(hi)))
    except ValueError as e:
        raise UsageError(f"--grid: {str(e)}") from None
    t = time.perf_counter()
    mesh = fc.extract(arr, split=args.split)
    mesh.numpy()
    return mesh, time.perf_counter() - t, dict(grid=list(arr.shape), bbox=[list(lo), list(hi)])


def _extract_run(args):
    import numpy as np

    import mi_flexicubes as mf

    path = args.run if args.run.endswith(".npz") else os.path.join(args.run, "checkpoint.npz")
    if not os.path.isfile(path):
        raise UsageError(f"--run: no checkpoint.npz in {args.run}")
    try:
        ck = dict(np.load(path, allow_pickle=False))
    except Exception as e:
        raise UsageError(f"--run: cannot read {path}: {e}") from None
    if "octree_levels" in ck:
        raise UsageError(f"--run: {path} is an adaptive-octree checkpoint (refine_at); re-extraction supports "
                         "uniform grids only: use that run's mesh.ply")
    need = ("p_sdf", "frame_scale", "frame_center")
    missing = [k for k in need if k not in ck]
    if missing:
        raise UsageError(f"--run: {path} is not a fit checkpoint (missing {', '.join(missing)})")
    n = int(round(len(ck["p_sdf"]) ** (1 / 3)))
    if n ** 3 != len(ck["p_sdf"]) or n < 2:
        raise UsageError(f"--run: {path}: {len(ck['p_sdf'])} SDF values are not a cubic grid's")
    fc = mf.FlexiCubes(n - 1)
    kw = {k: _float32(ck[f"p_{k}"]) for k in ("alpha", "beta", "gamma", "deform") if f"p_{k}" in ck}
    t = time.perf_counter()
    try:
        mesh = fc.extract(_float32(ck["p_sdf"]), split=args.split, **kw)
    except ValueError as e:
        raise UsageError(f"--run: {path}: {e}") from None
    v, f = mesh.numpy()
    scale, center = float(ck["frame_scale"]), np.asarray(ck["frame_center"], np.float64)
    mesh = _Mapped(mesh, v / scale + center, f)
    return mesh, time.perf_counter() - t, dict(checkpoint=path, iteration=int(ck.get("iteration", -1)) + 1,
                                               res=n - 1, frame_scale=scale, frame_center=center.tolist())


def _float32(a):
    """A flat ``mi.Float`` of a numpy array's values."""
    import mitsuba as mi
    import numpy as np

    return mi.Float(np.ascontiguousarray(np.asarray(a, np.float32).ravel()))


class _Mapped:
    """An extracted mesh with its vertices mapped to another frame (the
    attributes :func:`_stats` and :func:`_write` read)."""

    def __init__(self, mesh, v, f):
        self._m, self.v, self.f = mesh, v, f
        self.num_vertices, self.num_faces = len(v), len(f)
        self.num_dual_vertices, self.l_dev, self.is_empty = mesh.num_dual_vertices, mesh.l_dev, mesh.is_empty

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(vertices=self.v, faces=self.f, process=False)


def cmd_extract(args):
    if args.res < 1:
        raise UsageError(f"--res: expected an integer >= 1, got {args.res}")
    if args.levels < 0:
        raise UsageError(f"--levels: expected an integer >= 0, got {args.levels}")
    if not args.tol > 0:
        raise UsageError(f"--tol: expected a number > 0, got {args.tol}")
    sources = [k for k in ("shape", "mesh", "grid", "run") if getattr(args, k) is not None]
    if len(sources) > 1:
        raise UsageError(f"--{sources[1]}: give one of --shape, --mesh, --grid, --run (also got --{sources[0]})")
    source = sources[0] if sources else "shape"
    if args.bbox is not None and source != "grid":
        raise UsageError("--bbox: only with --grid (a mesh's box is fitted around it, a run's is its own)")
    if args.levels and source != "shape":
        raise UsageError(f"--levels: only with --shape (not --{source})")
    if args.qef and source in ("grid", "run"):
        raise UsageError(f"--qef: needs gradients: with --shape or --mesh, not --{source}")
    if source == "mesh" and args.margin < 0:
        raise UsageError(f"--margin: expected an integer >= 0, got {args.margin}")
    _select_variant(args)
    extra = {}
    if source == "mesh":
        mesh, el, extra = _extract_mesh(args)
        what = f"{args.mesh}'s signed distance"
    elif source == "grid":
        mesh, el, extra = _extract_grid(args)
        what = f"the SDF in {args.grid}"
    elif source == "run":
        mesh, el, extra = _extract_run(args)
        what = f"the checkpoint of {args.run}"
    else:
        shape = args.shape or "sphere"
        mesh, el = _extract(shape, args.res, args.qef, args.levels, args.tol, args.split)
        what = f"the {shape}"
    if mesh.is_empty:
        grid = f"a {args.res}^3 grid" if source in ("shape", "mesh") else "its grid"
        print(f"mi-flexicubes extract: EMPTY: {what} has no surface on {grid} (no cube has a sign change); "
              f"nothing written" + (": use a finer --res" if source in ("shape", "mesh") else ""),
              file=sys.stderr)
        return EXIT_FAILED
    _write(mesh, args.out)
    st = _stats(mesh, el)
    st["out"] = args.out
    if source == "mesh":
        from .metrics import manifold_defects

        # FlexiCubes' own vertex indices: closed even where QEF puts two dual
        # vertices at one position (a pinch once equal positions are merged)
        dv = manifold_defects(*mesh.numpy(), merge=False)
        st["closed_unmerged"] = dv["boundary_edges"] == 0 and dv["non_manifold_edges"] == 0
        st["input"] = extra.pop("mesh")
        st["repaired"] = st["input"].pop("repaired")
    st.update(extra)
    print(json.dumps(st, indent=2))
    return 0


def _flagged(message: str) -> str:
    """A library message that starts with an option's field name, with the
    command line's flag instead (``w_sdf: ...`` -> ``--w-sdf: ...``)."""
    from .recon.config import flag, is_option

    name, sep, rest = message.partition(": ")
    return f"{flag(name)}: {rest}" if sep and is_option(name) else message


def _run_fit(command, reference, out, cfg, resume):
    """Run a reconstruction; ``(report, 0)``, or ``(None, exit status)`` after
    printing why it stopped."""
    from .fit import DivergedError, RunError, fit

    try:
        return fit(reference, out, cfg, resume=resume), 0
    except DivergedError as e:  # the fit ran and diverged: a failed fit, not bad input
        print(f"mi-flexicubes {command}: FAILED: {_flagged(str(e))}", file=sys.stderr)
        return None, EXIT_FAILED
    except RunError as e:
        print(f"mi-flexicubes {command}: {_flagged(str(e))}", file=sys.stderr)
        return None, EXIT_USAGE
    except KeyboardInterrupt:
        if os.path.isfile(os.path.join(out, "checkpoint.npz")):
            hint = f"continue with the same command and --resume (the last checkpoint is in {out})"
        else:
            hint = "interrupted before the first checkpoint, nothing to continue: run the same command again"
        print(f"\nmi-flexicubes {command}: interrupted; {hint}", file=sys.stderr)
        return None, EXIT_INTERRUPTED


def _report_failure(command, report, out):
    if report.get("converged", True):
        return 0
    print(f"mi-flexicubes {command}: FAILED: {report.get('warning', 'the fit did not converge')} "
          f"(outputs kept in {out})", file=sys.stderr)
    return EXIT_FAILED


def cmd_demo(args):
    from .recon.config import ConfigError, from_arguments

    _select_variant(args)
    if not os.path.isfile(DEMO_MESH):
        raise UsageError(f"the bundled mesh {DEMO_MESH} is missing: reinstall mi-flexicubes")
    try:
        cfg = from_arguments(args, DEMO_DEFAULTS)
    except ConfigError as e:
        raise UsageError(_flagged(str(e))) from None
    print(f"reconstructing {DEMO_MESH} at {cfg.res}^3 from {cfg.views} rendered views "
          f"({cfg.iters} iterations) into {args.out}")
    report, rc = _run_fit("demo", DEMO_MESH, args.out, cfg, args.resume)
    if report is None:
        return rc
    m = report["metrics"]
    print(json.dumps({"faces": report["faces"], "mask_iou": round(report["mask_iou"], 4),
                      "cd": m["cd"], "f1": round(m["f1"], 3),
                      "non_manifold_edges": m["non_manifold_edges"]}, indent=2))
    print(f"mesh: {os.path.join(args.out, 'mesh.ply')}; renders: {os.path.join(args.out, 'renders')}; "
          f"metrics: {os.path.join(args.out, 'metrics.json')}")
    ok = m["non_manifold_edges"] == 0 and report["mask_iou"] > 0.8
    print("demo ok" if ok else "DEMO FAILED: the reconstruction did not converge")
    return 0 if ok else EXIT_FAILED


def cmd_shapes(args):
    _select_variant(args)
    if args.res < 2:
        raise UsageError(f"--res: expected an integer >= 2, got {args.res}")
    os.makedirs(args.out, exist_ok=True)
    report = {}
    for shape, qef in (("torus", False), ("sphere", False), ("cube", True)):
        mesh, el = _extract(shape, args.res, qef)
        path = os.path.join(args.out, f"{shape}{'_qef' if qef else ''}.ply")
        _write(mesh, path)
        report[os.path.basename(path)] = _stats(mesh, el)
        print(f"{path}: {report[os.path.basename(path)]}")
    with open(os.path.join(args.out, "stats.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    ok = all(r["watertight"] and r["winding_consistent"] and r["volume"] > 0 for r in report.values())
    print("all meshes closed and outward-wound" if ok else "DEFECT: a mesh is not closed")
    return 0 if ok else EXIT_FAILED


def cmd_view(args):
    from . import view

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port: expected a port number in 0..65535, got {args.port}")
    try:
        data = view.load(args.path)
        for note in data.notes:
            print(f"mi-flexicubes view: note: {note}", file=sys.stderr)
        options = dict(mode=args.mode, reference=args.reference, cameras=not args.no_cameras, up=args.up)
        if args.html:
            try:
                st = view.write_html(data, args.html, evolution=not args.no_evolution, **options)
            except OSError as e:
                raise UsageError(f"--html: cannot write {args.html}: {e.strerror or e}") from None
            print(json.dumps({k: st[k] for k in ("kind", "vertices", "faces", "tets", "reference", "cameras")}
                             | {"snapshots": len(st["snapshots"]), "html": args.html}, indent=2))
            return 0
        view.serve(data, host=args.host, port=args.port, open_browser=not args.no_browser, **options)
    except view.ViewError as e:
        raise UsageError(str(e)) from None
    return 0


def cmd_fit(args):
    from .recon.config import ConfigError, from_arguments

    _select_variant(args)
    try:
        cfg = from_arguments(args)
    except ConfigError as e:
        raise UsageError(_flagged(str(e))) from None
    report, rc = _run_fit("fit", args.reference, args.out, cfg, args.resume)
    if report is None:
        return rc
    summary = {k: report[k] for k in ("faces", "vertices", "mask_iou", "heldout_mask_iou", "psnr", "heldout_psnr",
                                      "converged")
               if k in report}
    if report.get("metrics"):
        summary.update({k: report["metrics"][k] for k in ("cd", "f1", "ecd", "ef1", "sa_lt_10deg_pct",
                                                           "non_manifold_edges", "non_manifold_vertices",
                                                           "components")})
        if report.get("reference_closed") is False:  # an open reference: how much of the fit lies off it
            summary["reference_closed"] = False
            summary["far_pct"] = report["metrics"]["far_pct"]
    if "bubbles_removed" in report:
        summary["bubbles_removed"] = report["bubbles_removed"]
    if report.get("floaters"):
        summary["floaters_removed"] = report["floaters"]["removed_components"]
    print(json.dumps(summary, indent=2))
    extra = f", {os.path.join(args.out, 'tets.msh')}" if report.get("tets") else ""
    print(f"wrote {os.path.join(args.out, 'mesh.ply')}{extra} and {os.path.join(args.out, 'metrics.json')}")
    return _report_failure("fit", report, args.out)


def cmd_render(args):
    if not 16 <= args.size <= 4096:
        raise UsageError(f"--size: expected an integer in [16, 4096], got {args.size}")
    if not 0 <= args.turntable <= 64:
        raise UsageError(f"--turntable: expected an integer in [0, 64] (0: one view), got {args.turntable}")
    if not args.out.lower().endswith(".png"):
        raise UsageError(f"--out: expected a .png file name, got {args.out}")
    path = args.path
    if not os.path.exists(path):
        raise UsageError(f"PATH: no such file or folder {path}")
    _select_variant(args)
    from . import pictures as P
    from .mesh import read_mesh

    mode = "normals" if args.normals else "shaded"
    try:
        if os.path.isdir(path):
            img = P.run_picture(path, args.size, args.wireframe, args.turntable, mode)
        else:
            v, f = read_mesh(path, "path")
            img = P.mesh_picture(P.normalize(v), f, args.size, args.wireframe, args.turntable, mode)
    except ValueError as e:
        raise UsageError(f"PATH: {e}") from None
    P.write_png(args.out, img)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit status 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .recon.config import add_arguments

    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = _Parser(prog="mi-flexicubes", description=DESCRIPTION, formatter_class=fmt)
    p.add_argument("--version", action="version", version=f"mi-flexicubes {__version__}")
    p.add_argument("--variant", default=None, help=VARIANT_HELP)
    # --variant after the subcommand too (it then overrides the one before)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--variant", default=argparse.SUPPRESS, help=VARIANT_HELP)
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND", parser_class=_Parser)

    e = sub.add_parser("extract", parents=[common], formatter_class=fmt,
                       help="extract a built-in SDF, a mesh, an SDF grid or a fit's checkpoint and write a PLY",
                       description="Sample a built-in SDF (--shape), a triangle mesh's signed distance (--mesh: "
                                   "sign by generalised winding numbers, robust to holes, flipped faces and "
                                   "self-intersections; the output is closed), a user's SDF grid (--grid) or "
                                   "re-extract a fit's last checkpoint (--run); extract its FlexiCubes mesh, "
                                   "write a PLY and print its statistics as JSON. Exit status 3 when the "
                                   "surface is empty (nothing written).")
    e.add_argument("--shape", default=None, choices=SHAPE_NAMES,
                   help="the built-in SDF (default sphere, when no --mesh, --grid or --run); plate, blade, "
                        "wireframe and ring have parts 2 cells of a 64^3 grid thick")
    e.add_argument("--mesh", default=None, metavar="IN", help="a triangle mesh file (.obj, .ply, .stl, ...)")
    e.add_argument("--grid", default=None, metavar="FILE",
                   help="SDF samples: .npy or .npz (key 'sdf' or its first array), shape (nx, ny, nz) indexed "
                        "[x, y, z] (numpy indexing='ij'), or n^3 values x fastest; negative inside")
    e.add_argument("--bbox", type=float, nargs=6, default=None, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="the box --grid's samples span (default -1 -1 -1 1 1 1)")
    e.add_argument("--run", default=None, metavar="DIR",
                   help="a fit's output folder: re-extract its checkpoint.npz, mapped to the reference's "
                        "coordinates (uniform grids only): the FlexiCubes extraction as the paper defines it, "
                        "the mesh.ply of fit --split gamma --keep-slivers --keep-floaters (--split angle: of "
                        "fit --keep-slivers --keep-floaters)")
    e.add_argument("--res", type=int, default=64, help="grid resolution: cubes per axis (--shape, --mesh)")
    e.add_argument("--margin", type=int, default=2, help="--mesh: empty cells between the mesh and the box")
    e.add_argument("--qef", action="store_true",
                   help="QEF placement with exact gradients (analytic for --shape, closest-point normals for "
                        "--mesh), to keep sharp features")
    e.add_argument("--levels", type=int, default=0,
                   help="refine an adaptive octree this many levels where the grid misses the SDF")
    e.add_argument("--tol", type=float, default=0.05, help="refinement tolerance, a fraction of a cell")
    e.add_argument("--split", default="gamma", choices=("gamma", "angle"),
                   help="how each quad is split into two triangles: gamma (the paper's rule: the larger product "
                        "of the cells' gamma weights, or the QEF's with --qef) or angle (the diagonal whose "
                        "triangles have the larger smallest angle)")
    e.add_argument("--out", default="out/mesh.ply", help="the PLY file to write")

    d = sub.add_parser("shapes", parents=[common], formatter_class=fmt,
                       help="extract the built-in shapes and print their statistics",
                       description="Extract the torus, the sphere and (with QEF) the rotated cube.")
    d.add_argument("--res", type=int, default=64, help="grid resolution: cubes per axis")
    d.add_argument("--out", default="out/shapes", help="the folder to write the PLY files and stats.json to")

    dm = sub.add_parser("demo", parents=[common],
                        help="a short reconstruction of the bundled Spot mesh",
                        description="Reconstruct the bundled Spot mesh from views rendered of it (a short form "
                                    "of `fit`); exit status 3 when it did not converge.")
    add_arguments(dm, DEMO_DEFAULTS, only=("res", "iters", "views", "image_size", "seed"))
    dm.add_argument("--out", default="out/demo", help="the output folder (default: out/demo)")
    dm.add_argument("--resume", action="store_true", help="continue an interrupted demo")

    fp = sub.add_parser("fit", parents=[common],
                        help="reconstruct a reference mesh or image folder by inverse rendering",
                        description="Optimise a FlexiCubes shape so that its renders match a reference mesh's "
                                    "(or a folder of masks with cameras: cameras.json, transforms*.json, COLMAP, "
                                    "IDR/NeuS cameras.npz); see docs/reconstruction.md and docs/photogrammetry.md. "
                                    "Exit status 3 when the fit did not converge (outputs kept).")
    fp.add_argument("reference", help="a mesh file (.obj, .ply, ...) or a folder of images or masks with "
                    "cameras (docs/photogrammetry.md)")
    fp.add_argument("--out", required=True, help="the output folder (new or empty, or this run's to --resume)")
    fp.add_argument("--resume", action="store_true", help="continue the run saved in --out (a finished run: "
                    "write its outputs again with the output options as given: --tets, --drop-bubbles, --keep-floaters, "
                    "--split, --keep-slivers, --min-iou; the others must be the run's)")
    add_arguments(fp)

    rp = sub.add_parser("render", parents=[common], formatter_class=fmt,
                        help="a shaded picture (PNG) of a mesh file or of a run's final mesh",
                        description="Render a mesh file, or the final mesh of a run folder (mesh.ply, in the "
                                    "run's frame), shaded from a default three-quarter camera, to a PNG.")
    rp.add_argument("path", metavar="PATH", help="a mesh file (.ply, .obj, ...) or a run folder of `fit`/`demo`")
    rp.add_argument("--out", required=True, help="the PNG file to write")
    rp.add_argument("--wireframe", action="store_true", help="overlay the visible edges of the triangulation")
    rp.add_argument("--normals", action="store_true", help="colour by the surface normals instead of shading")
    rp.add_argument("--turntable", type=int, default=0, metavar="N",
                    help="N views around the vertical axis in one picture (rows of at most 4); 0: one view")
    rp.add_argument("--size", type=int, default=512, help="width and height of each view in pixels")

    from .view import MODES, REFERENCE_PLACEMENTS, UP_DIRECTIONS  # numpy only: viser is imported when used

    vp = sub.add_parser("view", formatter_class=fmt,
                        help="show a mesh, a tet mesh or a run folder in the browser (the [view] extra)",
                        description="Show PATH in the browser (orbit, zoom; modes, the reference, the cameras "
                                    "and the snapshots from the panel) or write it as a self-contained static "
                                    "page with --html. Needs viser: pip install 'mi-flexicubes[view]'.")
    vp.add_argument("path", metavar="PATH", help="a mesh file (.ply, .obj, ...), a tet mesh (.msh) or a run "
                    "folder of `fit` / `demo`")
    vp.add_argument("--port", type=int, default=8080, help="the port to listen on (the next free one if taken)")
    vp.add_argument("--host", default="127.0.0.1", help="the address to listen on (0.0.0.0: every interface, "
                    "visible to the network)")
    vp.add_argument("--html", metavar="FILE", default=None,
                    help="write a self-contained static page (no external URLs) instead of serving")
    vp.add_argument("--mode", choices=MODES, default="shaded", help="the initial display mode")
    vp.add_argument("--reference", choices=REFERENCE_PLACEMENTS, default="beside",
                    help="a run's reference mesh: next to the result, over it (translucent) or hidden")
    vp.add_argument("--no-cameras", action="store_true", help="hide a run's input cameras")
    vp.add_argument("--up", choices=UP_DIRECTIONS, default="+y", help="the axis that points up")
    vp.add_argument("--no-evolution", action="store_true",
                    help="--html: show the final mesh only, no playback of the snapshots")
    vp.add_argument("--no-browser", action="store_true", help="do not open a browser; print the address only")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    commands = {"extract": cmd_extract, "shapes": cmd_shapes, "demo": cmd_demo, "fit": cmd_fit,
                "render": cmd_render, "view": cmd_view}
    try:
        return commands[args.cmd](args)
    except UsageError as e:
        print(f"mi-flexicubes {args.cmd}: {e}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # the reader of stdout left (``... | head``): not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as e:  # a full disk, a folder that cannot be written
        print(f"mi-flexicubes {args.cmd}: {e}", file=sys.stderr)
        return 1
    except RuntimeError as e:
        if "libLLVM" not in str(e):
            raise
        print(f"mi-flexicubes {args.cmd}: {e}", file=sys.stderr)  # the variant's backend cannot run
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
