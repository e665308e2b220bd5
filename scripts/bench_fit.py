#!/usr/bin/env python
"""Benchmark the reconstruction loop: time per iteration and final quality.

1. Seconds per iteration at 64^3 with 8 views of 128^2 and of 256^2 (all 8
   views rendered per iteration), split into extraction, scene update, render
   (forward) and backward (render adjoints, the extraction's backward and
   Adam), median of several iterations after warm-up.
2. Reconstruction quality (metrics of mi_flexicubes.metrics) after
   ``--iters`` iterations at 64^3 (``--res``) on the meshes of ../shared/meshes (where
   that folder exists; the bundled spot.obj otherwise), with and without the
   SDF loss, beside the paper's Table 2 FlexiCubes row at 64^3.

Writes its sections of docs/benchmarks.md.

    .venv/bin/python scripts/bench_fit.py [--iters 1000] [--meshes spot block ...] [--skip-quality]
    .venv/bin/python scripts/bench_fit.py --skip-timing --views 64 --batch 8 --sdf on --sdf-loss block featuretype
    .venv/bin/python scripts/bench_fit.py --skip-timing --views 64 --batch 8 --image-size 256 --meshes block featuretype
    .venv/bin/python scripts/bench_fit.py --skip-timing --views 64 --batch 8 --sdf on --sdf-loss none --w-dev 4

``--runs DIR`` keeps each quality run in ``DIR/<mesh>-sdf<weight>-<views>v``
(``-<size>px`` appended for ``--image-size`` other than 128, ``-depth-l2``
for ``--depth-loss l2``, ``-dev<W>`` for ``--w-dev W``);
``--rescore --runs DIR`` (same mesh and SDF options) fits nothing and
measures those runs' ``mesh.ply`` again with the current metrics (a run
whose recorded options or reference differ from the script's, or that
does not record one, is refused, so a run made with ``mi-flexicubes fit``
and the same options counts);
``--calibration`` measures each reference against itself;
``--edge-seeds N --runs DIR`` (same mesh and SDF options) fits nothing and
scores ECD/EF1 over N samplings: those runs, each reference against itself
and its exact SDF on the grid;
``--edge-sites N --runs DIR`` (same options) fits nothing and lists where
those runs' and the references' edge points lie, pooled over N samplings.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_meshes import SHARED, mesh_path  # noqa: E402

from mi_flexicubes import resources  # noqa: E402
from mi_flexicubes.recon.diagnostics import edge_sites  # noqa: E402

PAPER = dict(cd=4.87e-5, f1=0.70, ecd=0.71e-2, ef1=0.43, sa_lt_10deg_pct=1.97)


def plain_steps(size, batch, iters=6, rounds=3):
    """Median seconds per plain step (no instrumentation): ``rounds`` runs of
    ``iters`` steps after 2 warm-up ones; returns (median, per-round medians)."""
    import drjit as dr

    from mi_flexicubes import fit as F

    d = tempfile.mkdtemp()
    rec = F.Reconstruction(resources.demo_mesh(), os.path.join(d, "run"),
                           F.FitConfig(res=64, iters=1000, views=8, image_size=size, batch=batch,
                                       depth_loss=QUALITY_DEPTH))
    per_round, every = [], []
    it = 0
    for r in range(rounds):
        ts = []
        for k in range(iters + (2 if r == 0 else 0)):
            t = time.perf_counter()
            rec.step(it)
            dr.sync_thread()
            if r > 0 or k >= 2:
                ts.append(time.perf_counter() - t)
            it += 1
        per_round.append(statistics.median(ts))
        every += ts
    return statistics.median(every), per_round


def timing(size, iters=6):
    """Median seconds of each phase of ``Reconstruction.step`` (its
    ``timer`` hook synchronises the device after every phase)."""
    from mi_flexicubes import fit as F

    d = tempfile.mkdtemp()
    rec = F.Reconstruction(resources.demo_mesh(), os.path.join(d, "run"),
                           F.FitConfig(res=64, iters=1000, views=8, image_size=size, batch=8,
                                       depth_loss=QUALITY_DEPTH))
    names = ("extraction", "render", "backward", "step")
    phases = {k: [] for k in names + ("total",)}
    for it in range(2):  # warm-up
        rec.step(it)
    for it in range(2, iters + 2):
        marks = [time.perf_counter()]
        rec.step(it, timer=lambda phase: marks.append(time.perf_counter()))
        for k, a, b in zip(names, marks, marks[1:]):
            phases[k].append(b - a)
        phases["total"].append(marks[-1] - marks[0])
    return {k: statistics.median(v) for k, v in phases.items()}


#: the quality runs' image size unless --image-size says otherwise (the fit's
#: default); run folders and the docs section name any other size
QUALITY_RES = 64
QUALITY_SIZE = 128
#: the depth term of the quality runs unless --depth-loss says otherwise;
#: run folders and the docs section name the other one
QUALITY_DEPTH = "norm"


def _non_default(size, depth_loss, w_dev=None, res=QUALITY_RES):
    """``(suffix, title words)`` of each quality setting that differs from its
    default (``w_dev`` None: the fit's default): the suffix goes on run
    folders and the docs section's name, the words on its title (the grid's
    resolution is in the title's own words)."""
    out = []
    if res != QUALITY_RES:
        out.append((f"-res{res}", ""))
    if size != QUALITY_SIZE:
        out.append((f"-{size}px", f", {size}^2 images"))
    if depth_loss != QUALITY_DEPTH:
        out.append((f"-depth-{depth_loss}", f", depth loss `{depth_loss}`"))
    if w_dev is not None:
        out.append((f"-dev{w_dev:g}", f", L_dev weight {w_dev:g}"))
    return out


def run_name(name, w_sdf, views, size=QUALITY_SIZE, depth_loss=QUALITY_DEPTH, w_dev=None, res=QUALITY_RES):
    return f"{name}-sdf{int(w_sdf)}-{views}v" + "".join(s for s, _ in _non_default(size, depth_loss, w_dev, res))


def quality(mesh, cfg, run_dir=None):
    """One quality run of ``mesh`` with ``cfg`` (a FitConfig, see
    :func:`quality_config`), kept in ``run_dir`` if given."""
    from mi_flexicubes.fit import fit

    run_dir = run_dir or os.path.join(tempfile.mkdtemp(), "run")
    t = time.perf_counter()
    # a run already in --runs (same options, else fit refuses) is continued
    # from its checkpoint, or only finished again if it was complete
    rep = fit(mesh, run_dir, cfg, progress=False, resume=os.path.isdir(run_dir))
    rep["seconds"] = time.perf_counter() - t
    return rep


def quality_config(iters, w_sdf, views, batch, size, depth_loss, w_dev=None, res=QUALITY_RES):
    """The FitConfig of one quality run (``w_dev`` None: the default)."""
    from mi_flexicubes.fit import FitConfig

    extra = {} if w_dev is None else dict(w_dev=w_dev)
    return FitConfig(res=res, iters=iters, views=views, batch=batch, image_size=size, w_sdf=w_sdf,
                     depth_loss=depth_loss, **extra)


def rescore(mesh, run_dir, cfg):
    """The report of a finished run in ``run_dir`` with its metrics measured
    again (current mi_flexicubes.metrics) on its mesh.ply. The run's recorded
    options must be ``cfg`` (a FitConfig), wherever the run was made."""
    from mi_flexicubes.fit import load_reference_mesh
    from mi_flexicubes.metrics import mesh_metrics

    rep = checked_run(mesh, run_dir, cfg, "--rescore")
    rv, rf, scale, center = load_reference_mesh(mesh)
    rep["metrics"] = mesh_metrics(*run_mesh(run_dir, scale, center), rv, rf)
    return rep


def run_mesh(run_dir, scale, center):
    """``(vertices, faces)`` of the run's ``mesh.ply``, mapped into the fit's
    frame by the reference's ``x_norm = (x - center) * scale``."""
    import trimesh

    tm = trimesh.load(os.path.join(run_dir, "mesh.ply"), process=False)
    return (np.asarray(tm.vertices) - center) * scale, np.asarray(tm.faces)


def quality_runs(a, name):
    """``(w_sdf, run_dir, cfg)`` of each quality run of mesh ``name`` that
    the options ``a`` ask for (``run_dir`` None without ``--runs``)."""
    both = a.sdf_loss is None or name in a.sdf_loss
    for w_sdf in ([0.0, a.w_sdf] if both else [a.w_sdf] if a.sdf == "on" else [0.0]):
        run_dir = (os.path.join(a.runs, run_name(name, w_sdf, a.views, a.image_size, a.depth_loss, a.w_dev, a.res))
                   if a.runs else None)
        yield w_sdf, run_dir, quality_config(a.iters, w_sdf, a.views, a.batch, a.image_size, a.depth_loss,
                                             a.w_dev, a.res)


def section_name(prefix, a):
    """The docs section of ``prefix`` for the options ``a``: the number of
    views and every other non-default setting appended."""
    extra = _non_default(a.image_size, a.depth_loss, a.w_dev, a.res)
    return prefix + ("" if a.views == 8 else f"-{a.views}-views") + "".join(s for s, _ in extra)


def section_title(heading, a, grid=True):
    """The docs section's title: ``heading`` and each non-default setting of
    the options ``a`` (the grid, unless ``grid`` is False because the heading
    names it)."""
    extra = _non_default(a.image_size, a.depth_loss, a.w_dev, a.res)
    return (heading + ("" if not grid or a.res == QUALITY_RES else f", {a.res}^3 grid")
            + ("" if a.views == 8 else f", {a.views} views") + "".join(t for _, t in extra))


def finished_runs(a, option):
    """Per mesh of ``a.meshes``: ``(name, rv, rf, runs)``, the reference in the
    fit's frame and ``(label, v, f)`` of each of its finished quality runs in
    ``a.runs`` (checked by :func:`checked_run`, exiting naming ``option``)."""
    from mi_flexicubes.fit import load_reference_mesh

    for name in _mesh_list(a.meshes):
        path = mesh_path(name)
        rv, rf, scale, center = load_reference_mesh(path)
        runs = []
        for w_sdf, run_dir, cfg in quality_runs(a, name):
            checked_run(path, run_dir, cfg, option)
            runs.append((f"fit, SDF loss {f'{w_sdf:g}' if w_sdf else 'off'}", *run_mesh(run_dir, scale, center)))
        yield name, rv, rf, runs


def checked_run(mesh, run_dir, cfg, option):
    """The report (metrics.json) of the finished run in ``run_dir``, after
    checking that its recorded options are ``cfg`` (a FitConfig) and its
    reference is ``mesh``; exits naming ``option`` otherwise."""
    import dataclasses

    from mi_flexicubes.fit import OUTPUT_OPTIONS
    from mi_flexicubes.recon.rundir import file_digest

    if not os.path.isfile(os.path.join(run_dir, "mesh.ply")):
        sys.exit(f"{option}: no finished run in {run_dir} (run without {option}, same options, first)")
    with open(os.path.join(run_dir, "metrics.json")) as fh:
        rep = json.load(fh)
    want = json.loads(json.dumps(dataclasses.asdict(cfg)))  # as JSON stores it (tuples become lists)
    for k in OUTPUT_OPTIONS:  # extra outputs at the end, not part of the optimisation
        want.pop(k)
    have = rep.get("config", {})
    diff = [f"{k} {have[k]!r} there, {want[k]!r} here" for k in want if k in have and have[k] != want[k]]
    # an option the run's version did not record differs, unless it cannot
    # have acted (the SDF loss's scale in a run without the SDF loss)
    diff += [f"{k} (not recorded) there, {want[k]!r} here" for k in want if k not in have
             and not (k == "sdf_scale" and not have.get("w_sdf"))]
    run_json = os.path.join(run_dir, "run.json")
    if os.path.isfile(run_json):
        with open(run_json) as fh:
            ident, here = json.load(fh)["run"].get("reference_id"), file_digest(mesh)
        if ident is not None and ident != here:
            diff.append(f"reference {ident} there, {here} ({mesh}) here")
    if diff:
        sys.exit(f"{option}: the run in {run_dir} was made with other options: " + "; ".join(diff))
    return rep


def _mesh_list(names):
    if names:
        return names
    if os.path.isdir(SHARED):
        return sorted(os.path.splitext(f)[0] for f in os.listdir(SHARED) if f.endswith(".obj"))
    print(f"{SHARED} not found: using the bundled spot.obj only")
    return ["spot"]


def _fmt(x, p):
    return "-" if x is None else f"{x:.{p}}"


METRICS_TEXT = (
    "Metrics as defined in `mi_flexicubes/metrics.py`, in the frame of the evaluation protocol the paper's "
    "metrics come from (Neural Marching Cubes / Neural Dual Contouring): both meshes mapped by the similarity "
    "that gives the reference's bounding box a diagonal of 1; 100k points each; CD the sum of the two mean "
    "squared nearest-neighbour distances (CD L1 with plain distances); F1 at 0.003; edge points: samples "
    "with a neighbour within 0.004 whose normal is more than 78.5 degrees off (|cos| < 0.2); ECD squared "
    "like CD (the paper's ECD: the protocol's evaluation code squares the edge distances too), ECD L1 plain "
    "(no published counterpart), EF1 at 0.005; ECD/EF1 undefined ('-') where the reference has no edge "
    "points (that code scores such a shape ECD 0, EF1 1).")


def calibration(names, write_section):
    """Each normalised reference against itself with independent samples."""
    from mi_flexicubes.fit import load_reference_mesh
    from mi_flexicubes.metrics import mesh_metrics

    rows = []
    for name in _mesh_list(names):
        v, f, _, _ = load_reference_mesh(mesh_path(name))
        m = mesh_metrics(v, f, v, f)
        raw = mesh_metrics(v, f, v, f, normalize=None)
        side1 = mesh_metrics(v / 1.8, f, v / 1.8, f, normalize=None)
        print(name, json.dumps(m), flush=True)
        rows.append(f"| {name} | {m['edge_points_reference']} | {_fmt(m['cd'], '3g')} | {_fmt(m['f1'], '3f')} | "
                    f"{_fmt(m['ecd'], '3g')} | {_fmt(m['ecd_l1'], '3g')} | {_fmt(m['ef1'], '2f')} | "
                    f"{m['in_gt_5deg_pct']:.1f} | {m['sa_lt_10deg_pct']:.2f} | {m['self_intersecting_edges']} | "
                    f"{side1['f1']:.3f} | {raw['cd']:.3g} | {raw['f1']:.2f} |")
    write_section("fit-calibration", "\n".join([
        "## Metric floor: each reference against itself",
        "",
        "Written by `scripts/bench_fit.py --calibration`. The same mesh on both sides, sampled independently "
        "(100k points each): what the metrics report for a perfect reconstruction. " + METRICS_TEXT + " The "
        "frame matters: `F1, side 1` is F1 with the longest side scaled to 1 instead (Neural Marching Cubes' own "
        "unit cube), and the last two columns CD and F1 in the fit's frame (longest side 1.8, "
        "`normalize=None`), where F1 at 0.003 is bounded by the sampling density far below 1. With as few "
        "reference edge points as koala's and spot's, ECD and EF1 change with the seed: the sections "
        "\"ECD and EF1 across sampling seeds\" repeat them over ten.",
        "",
        "| mesh | reference edge points | CD | F1 | ECD | ECD L1 | EF1 | IN>5 % | SA<10 % | self-intersecting "
        "edges | F1, side 1 | CD, side 1.8 | F1, side 1.8 |",
        "|---|---:|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]))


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


def _spread(values, paper, lower):
    """``median | min to max | k/n`` of per-seed values (None where undefined)
    and how many meet the paper's value."""
    x = [v for v in values if v is not None]
    if not x:
        return "- | - | -"
    ok = sum(v <= paper if lower else v >= paper for v in x)
    lo, hi = min(x), max(x)
    p = "3g" if lower else "2f"
    return f"{statistics.median(x):.{p}} | {lo:.{p}} to {hi:.{p}} | {ok}/{len(values)}"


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


def edge_seeds(a, write_section):
    """ECD and EF1 of each reference against itself, of the exact SDF on the
    grid and of the finished runs in ``a.runs``, over ``a.edge_seeds``
    samplings."""
    from mi_flexicubes.metrics import edge_metrics

    rows = []
    for name, rv, rf, runs in finished_runs(a, "--edge-seeds"):
        scored = [("the reference itself", rv, rf), (f"exact SDF on the {a.res}^3 grid, default weights",
                                                     *exact_sdf_mesh(rv, rf, a.res))] + runs
        for label, v, f in scored:
            ms = [edge_metrics(v, f, rv, rf, seed=k) for k in range(a.edge_seeds)]
            counts = (statistics.median(m["edge_points_reconstruction"] for m in ms),
                      statistics.median(m["edge_points_reference"] for m in ms))
            wide = [x for x in (near_wide_creases(v, f, rv, rf, k) for k in range(a.edge_seeds)) if x is not None]
            print(name, label, json.dumps(ms), wide, flush=True)
            rows.append(f"| {name} | {label} | {counts[0]:g} / {counts[1]:g} | "
                        f"{_spread([m['ecd'] for m in ms], PAPER['ecd'], True)} | "
                        f"{_spread([m['ef1'] for m in ms], PAPER['ef1'], False)} | "
                        f"{f'{100 * statistics.median(wide):.0f}' if wide else '-'} |")
    write_section(section_name("fit-edge-seeds", a), "\n".join([
        section_title("## ECD and EF1 across sampling seeds", a),
        "",
        f"Written by `scripts/bench_fit.py --edge-seeds {a.edge_seeds}` ({time.strftime('%Y-%m-%d')}), on "
        f"finished runs made with the options of the quality section of the same name ({a.views} views, "
        f"{a.batch} per iteration, {a.image_size}^2, depth term `{a.depth_loss}`"
        + ("" if a.w_dev is None else f", L_dev weight {a.w_dev:g}") + "; they may be other runs than that "
        "section's: runs differ through the order of atomic floating-point sums). Each mesh is scored against the "
        "reference with `mi_flexicubes.metrics.edge_metrics` at seeds 0 to "
        f"{a.edge_seeds - 1} (seed k samples the scored mesh, seed k + 1 the reference; the quality tables "
        "use seed 0): the median, the range, and at how many seeds the paper's value (ECD "
        f"{PAPER['ecd']:.3g}, EF1 {PAPER['ef1']:.2f}) is met. `the reference itself` is a perfect "
        f"reconstruction; `exact SDF on the {a.res}^3 grid` is FlexiCubes with its default weights on the "
        "reference's signed distance at the grid's vertices (no fitting). `edge points`: medians, the scored "
        "mesh's / the reference's. `on wide creases %`: the median share of the scored mesh's edge points "
        "within 0.005 of the reference's points on creases found with twice the radius (normals more than "
        "78.5 degrees apart within 0.008 instead of 0.004; `near_wide_creases`). Where the reference has only a "
        "few edge points, the perfect reconstruction's ECD and EF1 swing with the sampling, and a table's one "
        "seed says little.",
        "",
        "| mesh | scored | edge points | ECD median | ECD range | seeds ECD <= paper | EF1 median | EF1 range | "
        "seeds EF1 >= paper | on wide creases % |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]))


def edge_sites_section(a, write_section, min_pct=5.0):
    """The sites of the finished runs' and the references' edge points
    (:func:`edge_sites` over ``a.edge_sites`` seeds)."""
    rows = []
    for name, rv, rf, runs in finished_runs(a, "--edge-sites"):
        for label, v, f in runs:
            sites = edge_sites(v, f, rv, rf, range(a.edge_sites))
            print(name, label, json.dumps(sites, default=lambda x: x.tolist()), flush=True)
            big = [max(s["mesh_pct"], s["reference_pct"]) >= min_pct for s in sites]
            shown = [s for s, b in zip(sites, big) if b]
            rest = [s for s, b in zip(sites, big) if not b]
            for s in shown:
                c = ", ".join(f"{x:.2f}" for x in s["center"])
                m = "-" if s["matched_pct"] is None else f"{s['matched_pct']:.0f}"
                rows.append(f"| {name} | {label} | ({c}) | {s['mesh_pct']:.0f} | {s['reference_pct']:.0f} | "
                            f"{s['turn_reference']:.0f} / {s['turn_mesh']:.0f} | {m} |")
            if rest:
                rows.append(f"| {name} | {label} | {len(rest)} other sites | "
                            f"{sum(s['mesh_pct'] for s in rest):.0f} | {sum(s['reference_pct'] for s in rest):.0f}"
                            " | - | - |")
    write_section(section_name("fit-edge-sites", a), "\n".join([
        section_title("## Where the edge points lie", a),
        "",
        f"Written by `scripts/bench_fit.py --edge-sites {a.edge_sites}` ({time.strftime('%Y-%m-%d')}), on "
        "the finished runs of the seeds section with the same options. The edge points of each fit and of "
        f"the reference, pooled over the samplings of `edge_metrics` at seeds 0 to {a.edge_sites - 1}, are "
        "joined into sites where they lie within 0.03 of each other (`edge_sites`; a 64^3 cell is about "
        "0.013 in this frame, whose box diagonal is 1). A site is listed where it holds at least "
        f"{min_pct:g} % of the fit's or of the reference's pooled edge points; `centre` is the mean of its "
        "points. `turn within 0.004`: the largest angle between the normals of two points of the surface "
        "within 0.004 of each other, near the site's points (400k samples; `largest_turn`): a point is an "
        "edge point where that angle exceeds 78.5 degrees. `matched %`: the share of the fit's points at the "
        "site within 0.005 (EF1's threshold) of a pooled reference edge point.",
        "",
        "| mesh | run | site centre | fit's edge points % | reference's edge points % | "
        "turn within 0.004, reference / fit (degrees) | matched % |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=1000)
    ap.add_argument("--res", type=int, default=QUALITY_RES,
                    help=f"grid resolution of the quality runs (default {QUALITY_RES}, the paper's table)")
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--skip-timing", action="store_true")
    ap.add_argument("--skip-quality", action="store_true")
    ap.add_argument("--sdf-loss", nargs="*", default=None,
                    help="meshes to run both with and without the SDF loss (default: all)")
    ap.add_argument("--sdf", choices=("off", "on"), default="off",
                    help="the SDF loss of the meshes not named by --sdf-loss (default off)")
    ap.add_argument("--w-sdf", dest="w_sdf", type=float, default=2000.0,
                    help="weight of the SDF loss in the runs that have it (default 2000, the paper's)")
    ap.add_argument("--views", type=int, default=8, help="views in the rig (default 8)")
    ap.add_argument("--batch", type=int, default=4, help="views rendered per iteration (default 4)")
    ap.add_argument("--image-size", dest="image_size", type=int, default=QUALITY_SIZE,
                    help=f"reference and render size of the quality runs (default {QUALITY_SIZE})")
    from mi_flexicubes.fit import DEPTH_LOSSES

    ap.add_argument("--depth-loss", dest="depth_loss", choices=DEPTH_LOSSES, default=QUALITY_DEPTH,
                    help=f"the fit's depth term in the quality runs (default {QUALITY_DEPTH}, the fit's default "
                         "and the paper's benchmark code; see docs/reconstruction.md)")
    ap.add_argument("--w-dev", dest="w_dev", type=float, default=None,
                    help="weight of L_dev in the quality runs (default: the fit's, the paper's 0.5)")
    ap.add_argument("--runs", default=None,
                    help="keep the quality runs in this folder (one sub-folder per mesh and setting; default: "
                         "temporary folders); runs already there are resumed (finished ones only re-measured)")
    ap.add_argument("--rescore", action="store_true",
                    help="no fitting: measure the finished runs in --runs again with the current metrics")
    ap.add_argument("--edge-seeds", dest="edge_seeds", type=int, default=0, metavar="N",
                    help="no fitting: ECD and EF1 over N samplings of the finished runs in --runs (same options), "
                         "of each reference against itself and of its exact SDF on the grid")
    ap.add_argument("--edge-sites", dest="edge_sites", type=int, default=0, metavar="N",
                    help="no fitting: where the edge points of the finished runs in --runs (same options) and of "
                         "the references lie, pooled over N samplings")
    ap.add_argument("--calibration", action="store_true",
                    help="only measure each reference against itself (the metrics' sampling floor)")
    a = ap.parse_args()
    if a.res < 2:
        ap.error(f"--res: expected a grid resolution of at least 2, got {a.res}")
    if a.image_size < 16:
        ap.error(f"--image-size: expected at least 16 pixels, got {a.image_size}")
    if not a.w_sdf > 0:
        ap.error(f"--w-sdf: expected a weight > 0, got {a.w_sdf}")
    if a.w_dev is not None and not (np.isfinite(a.w_dev) and a.w_dev >= 0):
        ap.error(f"--w-dev: expected a weight >= 0, got {a.w_dev}")
    if a.rescore and not a.runs:
        ap.error("--rescore needs --runs DIR (the folder of the finished runs)")
    for option in ("edge_seeds", "edge_sites"):
        n = getattr(a, option)
        if n < 0 or (n and not a.runs):
            ap.error(f"--{option.replace('_', '-')}: expected a number of seeds >= 1 and --runs DIR, got {n} "
                     f"and {a.runs!r}")
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    from _bench_doc import write_section
    from bench_extract import machine_info

    info = machine_info()
    if a.calibration:
        calibration(a.meshes, write_section)
        return 0
    if a.edge_seeds:
        edge_seeds(a, write_section)
        return 0
    if a.edge_sites:
        edge_sites_section(a, write_section)
        return 0
    if not a.skip_timing and not a.rescore:
        rows, plain = [], {}
        load = os.getloadavg()[0]
        for size in (128, 256):
            plain[size] = plain_steps(size, 8)
            ph = timing(size)
            print(size, plain[size], ph, flush=True)
            rounds = ", ".join(f"{x:.3f}" for x in plain[size][1])
            rows.append(f"| {size}^2 | {plain[size][0]:.3f} ({rounds}) | " + " | ".join(
                f"{ph[k]:.3f}" for k in ("extraction", "render", "backward", "step", "total")) + " |")
        batch4 = plain_steps(128, 4)
        met = plain[128][0] <= 0.5
        write_section("fit-timing", "\n".join([
            "## Reconstruction: seconds per iteration",
            "",
            f"Written by `scripts/bench_fit.py` ({time.strftime('%Y-%m-%d')}). Machine: {info}.",
            "",
            "64^3 grid, spot.obj, all 8 views rendered per iteration (`batch 8`), `prb_projective` with "
            f"sppi = sppc = 0, spp 4, spp_grad 1, sppp 1, guiding none, plus the differentiable depth pass "
            f"(depth term `{QUALITY_DEPTH}`). "
            "`step` is the plain time of one iteration: the median of 18 (3 rounds of 6 after 2 warm-up "
            "ones; the rounds' medians in brackets). The split is measured "
            "separately through the step's `timer` hook, which synchronises the device after every phase and so "
            "serialises work and inflates the sum: `extraction` is `params.update()` (the extraction, writing "
            "the mesh, the BVH), `render` the forward renders (mask and depth) and the regularisers' forward, "
            "`backward` the one backward pass (render adjoints and the extraction's), `Adam` the optimiser step.",
            "",
            "| image | step (s) | extraction (s) | render (s) | backward (s) | Adam (s) | "
            "instrumented total (s) |",
            "|---|---|---|---|---|---|---|",
            *rows,
            "",
            f"Target: <= 0.5 s per iteration at 128^2 with 8 views: {'met' if met else 'not met'} "
            f"({plain[128][0]:.3f} s). The default `batch 4` (half the views per iteration) takes "
            f"{batch4[0]:.3f} s per step. Load average (1 min) when the run started: {load:.2f}; this "
            "machine is shared and its speed varies from run to run: compare only numbers of one run.",
        ]))
    if a.skip_quality:
        return 0
    meshes = _mesh_list(a.meshes)
    rows = []
    results = {}
    for name in meshes:
        path = mesh_path(name)
        for w_sdf, run_dir, cfg in quality_runs(a, name):
            r = rescore(path, run_dir, cfg) if a.rescore else quality(path, cfg, run_dir)
            m = r["metrics"]
            results[(name, w_sdf)] = m
            print(name, w_sdf, json.dumps(m), flush=True)
            rows.append(f"| {name} | {f'{w_sdf:g}' if w_sdf else 'off'} | {_fmt(m['cd'], '3g')} | {_fmt(m['f1'], '3f')} | "
                        f"{_fmt(m['ecd'], '3g')} | {_fmt(m['ecd_l1'], '3g')} | {_fmt(m['ef1'], '2f')} | "
                        f"{m['in_gt_5deg_pct']:.1f} | {m['sa_lt_10deg_pct']:.2f} | "
                        f"{m['non_manifold_edges']} / {m['non_manifold_vertices']} | "
                        f"{m['edge_points_reconstruction']} / {m['edge_points_reference']} | {r['faces']} |")
    lower = dict(cd=True, f1=False, ecd=True, ef1=False, sa_lt_10deg_pct=True)
    names = dict(cd="CD", f1="F1", ecd="ECD", ef1="EF1", sa_lt_10deg_pct="SA<10")
    summary = []
    for k, low in lower.items():
        paper = PAPER[k]
        ok = sorted({f"{n}" + ("" if w else " (no SDF loss)") for (n, w), m in results.items()
                     if m[k] is not None and (m[k] <= paper if low else m[k] >= paper)})
        summary.append(f"- {names[k]} (paper {paper:.3g}): {', '.join(ok) if ok else 'none'}")
    from mi_flexicubes.fit import FitConfig

    section = section_name("fit-quality", a)
    title = section_title(f"## Reconstruction quality at {a.res}^3", a, grid=False)
    when = ("metrics measured again by `--rescore` on the meshes of runs with this script's options, "
            "checked against each run's recorded ones" if a.rescore
            else "runs")
    write_section(section, "\n".join([
        title,
        "",
        f"Written by `scripts/bench_fit.py` ({time.strftime('%Y-%m-%d')}; {when}), {a.iters} iterations, "
        f"{a.views} views of {a.image_size}^2 ({a.batch} per iteration), mask + depth losses "
        f"(depth term `{a.depth_loss}`) and the regularisers with their defaults (`mi_flexicubes/fit.py`)"
        + ("" if a.w_dev is None else f", except L_dev's weight, {a.w_dev:g} instead of {FitConfig.w_dev:g}")
        + "; "
        f"the SDF loss, where on, on the grid SDF fitted to {FitConfig.sdf_scale:g} times the reference's distance "
        "(`sdf_scale`); shapes scaled to a longest side of 1.8 in [-1, 1]^3 for the fit. "
        + METRICS_TEXT + " `edge points`: the reconstruction's / the reference's.",
        "",
        "| mesh | SDF loss | CD | F1 | ECD | ECD L1 | EF1 | IN>5 % | SA<10 % | non-manifold e / v | edge points | "
        "faces |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        f"| paper, Table 2, FlexiCubes 64^3 | yes | {PAPER['cd']:.3g} | {PAPER['f1']:.2f} | {PAPER['ecd']:.3g} "
        f"| - | {PAPER['ef1']:.2f} | - | {PAPER['sa_lt_10deg_pct']:.2f} | 0 / 0 | - | - |",
        "",
        "At or better than the paper's row, per metric (rows with the SDF loss unless marked):",
        "",
        *summary,
    ]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
