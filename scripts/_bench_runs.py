"""The reconstruction benchmarks' runs: which meshes, where a run is kept
(``--runs DIR``), and whether a folder holds the finished run of given
options. "Is this the same run?" has one answer, the library's:
run.json's identity equals :func:`mi_flexicubes.recon.rundir.run_identity`
of the mesh and options (what ``mi-flexicubes fit`` checks before it
resumes), and the run did the iterations asked for."""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from _bench_meshes import OPEN, SHARED, THIN, mesh_path


def mesh_names(names=None) -> list[str]:
    """``names``, else every mesh of the shared folder, the thin shapes and
    the open ones (``_bench_meshes.THIN``, ``OPEN``); the bundled Spot, the
    thin and the open shapes, with a message, where that folder is absent."""
    if names:
        missing = [n for n in names if n not in THIN and not os.path.isfile(mesh_path(n))]
        if missing:
            where = SHARED if os.path.isdir(SHARED) else f"{SHARED} (absent here: only the bundled spot)"
            sys.exit(f"--meshes: expected meshes of {where}, got {', '.join(missing)}")
        return list(names)
    if os.path.isdir(SHARED):
        shared = sorted(os.path.splitext(f)[0] for f in os.listdir(SHARED) if f.endswith(".obj"))
        return shared + list(THIN) + list(OPEN)
    print(f"{SHARED} not found (the shared benchmark meshes): measuring the bundled spot.obj, the thin "
          f"and the open shapes only", flush=True)
    return ["spot", *THIN, *OPEN]


def run_name(mesh, cfg) -> str:
    """The folder of ``mesh``'s run with ``cfg`` in ``--runs``: the mesh, the
    SDF weight, the views, then each other recorded option that differs from
    the fit's default (names as earlier versions of the benchmark gave them);
    not the output options: those make the same run, written again."""
    from mi_flexicubes.fit import OUTPUT_OPTIONS, FitConfig

    from _bench_results import OPTIONS

    base = FitConfig()
    short = dict(res=lambda v: f"-res{v}", image_size=lambda v: f"-{v}px", depth_loss=lambda v: f"-depth-{v}",
                 w_dev=lambda v: f"-dev{v:g}", depth=lambda v: "-masks-only")
    parts = [f"{mesh}-sdf{int(cfg.w_sdf)}-{cfg.views}v"]
    for k in OPTIONS:
        if k in ("w_sdf", "views", "iters", "batch") or k in OUTPUT_OPTIONS or getattr(cfg, k) == getattr(base, k):
            continue
        if k == "sdf_scale" and not cfg.w_sdf:
            continue
        v = getattr(cfg, k)
        parts.append(short[k](v) if k in short else f"-{k.replace('_', '-')}{v:g}" if isinstance(v, float)
                     else f"-{k.replace('_', '-')}{v}")
    return "".join(parts)


def finished_run(mesh, run_dir, cfg, option) -> dict:
    """The report (metrics.json) of the finished run of ``cfg`` on ``mesh``
    in ``run_dir``; exits naming ``option`` where the folder holds no
    finished run, another run, or one of other iterations."""
    from mi_flexicubes.recon.rundir import run_identity, same_run

    run_json, report = os.path.join(run_dir, "run.json"), os.path.join(run_dir, "metrics.json")
    if not (os.path.isfile(run_json) and os.path.isfile(report) and os.path.isfile(os.path.join(run_dir, "mesh.ply"))):
        sys.exit(f"{option}: no finished run in {run_dir} (run without {option}, same options, first)")
    with open(run_json) as fh:
        have = json.load(fh).get("run")
    want = run_identity(mesh, cfg)
    if not same_run(have, want):
        diff = ([k for k in ("reference", "reference_id") if have.get(k) != want[k]] if isinstance(have, dict)
                else ["run.json"])
        a, b = (have or {}).get("config", {}), want["config"]
        diff += [f"{k} {a.get(k, '(not recorded)')!r} there, {b.get(k, '(not recorded)')!r} here"
                 for k in sorted(set(a) | set(b)) if a.get(k, "(not recorded)") != b.get(k, "(not recorded)")]
        sys.exit(f"{option}: {run_dir} holds another run than these options' ({'; '.join(diff)})")
    with open(report) as fh:
        rep = json.load(fh)
    if rep.get("iterations") != cfg.iters:
        sys.exit(f"{option}: the run in {run_dir} did {rep.get('iterations')} iterations, not --iters {cfg.iters}")
    return rep


def run_mesh(run_dir, scale, center):
    """``(vertices, faces)`` of the run's ``mesh.ply``, mapped into the fit's
    frame by the reference's ``x_norm = (x - center) * scale``."""
    import trimesh

    tm = trimesh.load(os.path.join(run_dir, "mesh.ply"), process=False)
    return (np.asarray(tm.vertices) - center) * scale, np.asarray(tm.faces)


def finished_runs(names, configs, runs, option):
    """Per mesh of ``names``: ``(name, rv, rf, [(cfg, v, f)])``, the reference
    in the fit's frame and the mesh of its finished run in ``runs`` for each
    FitConfig of ``configs`` (checked by :func:`finished_run`)."""
    from mi_flexicubes.recon.references import load_reference_mesh

    for name in mesh_names(names):
        path = mesh_path(name)
        rv, rf, scale, center = load_reference_mesh(path)
        found = []
        for cfg in configs:
            run_dir = os.path.join(runs, run_name(name, cfg))
            finished_run(path, run_dir, cfg, option)
            found.append((cfg, *run_mesh(run_dir, scale, center)))
        yield name, rv, rf, found


#: named option sets of the quality fits (FitConfig fields; the others at the
#: fit's defaults); a FitConfig flag overrides its field
OPTION_SETS = {
    "defaults": {},
    "depth-l2": dict(depth_loss="l2"),
    "64-views": dict(views=64, batch=8),
    "64-views-depth-l2": dict(views=64, batch=8, depth_loss="l2"),
    "64-views-256px": dict(views=64, batch=8, image_size=256),
    "64-views-dev4": dict(views=64, batch=8, w_dev=4.0),
    "64-views-res128": dict(views=64, batch=8, res=128),
    # the fit's masks-only defaults (config.AUTO: 64 views, 8 per iteration)
    "masks-only": dict(depth=False),
    "8-views-masks-only": dict(views=8, batch=4, depth=False),
    "32-views": dict(views=32, batch=8),
    "32-views-masks-only": dict(views=32, batch=8, depth=False),
    "64-views-masks-only": dict(views=64, batch=8, depth=False),
}


def add_fit_options(ap) -> None:
    """The fits' options: ``--options NAME`` (:data:`OPTION_SETS`),
    ``--sdf-weights`` (each mesh is fitted once per weight) and every
    FitConfig flag but ``--w-sdf``, generated from the dataclass."""
    from dataclasses import fields

    from mi_flexicubes.fit import FitConfig
    from mi_flexicubes.recon.config import add_arguments

    ap.add_argument("--options", choices=sorted(OPTION_SETS), default="defaults",
                    help="a named set of fit options (default: the fit's defaults); flags below override it")
    ap.add_argument("--sdf-weights", dest="sdf_weights", type=float, nargs="+", default=[0.0, 2000.0],
                    metavar="W", help="SDF-loss weights, one fit per mesh each; 0 is off (default: 0 2000, the "
                                      "paper's weight)")
    add_arguments(ap, only=[f.name for f in fields(FitConfig) if f.name != "w_sdf"])


def configs(ap, a) -> list:
    """The FitConfig of each SDF weight for the parsed options ``a``
    (``ap.error`` naming the flag where one is out of its bounds)."""
    from mi_flexicubes.recon.config import ConfigError, flag, from_arguments, resolved

    out = []
    for w in a.sdf_weights:
        try:
            # "auto" options at their values for the fit's depth (a mesh reference)
            out.append(resolved(from_arguments(a, defaults={**OPTION_SETS[a.options], "w_sdf": w})))
        except ConfigError as e:
            ap.error(f"{'--sdf-weights' if e.option == 'w_sdf' else flag(e.option)}: {e.expected}")
    return out


def add_output_options(ap) -> None:
    """``--tables``, ``--results DIR``, ``--doc PATH``: where the CSVs and the
    generated tables are."""
    from _bench_doc import DOC
    from _bench_results import RESULTS

    ap.add_argument("--tables", action="store_true",
                    help="measure nothing: regenerate this script's markdown tables from the CSVs alone")
    ap.add_argument("--results", default=RESULTS,
                    help="folder of the CSVs and the full tables (default: docs/results)")
    ap.add_argument("--doc", default=DOC, help="the page of the headline tables (default: docs/benchmarks.md)")
