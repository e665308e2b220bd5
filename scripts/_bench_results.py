"""The reconstruction benchmarks' data: one CSV per kind of measurement in
docs/results/ (one row per measurement, its options and date in columns),
and the markdown tables generated from those CSVs alone: the full table of
each kind in docs/results/<kind>.md, the headline ones in sections of
docs/benchmarks.md. ``write_tables`` is what every script's ``--tables``
runs; a measurement adds or replaces its rows (``store``) and then writes
the tables the same way, so a table never holds anything its CSV lacks."""

from __future__ import annotations

import csv
import os

import numpy as np

from _bench_doc import DOC, write_section
from _bench_meshes import OPEN, THIN

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "docs", "results")
METRICS_DOC = "metrics.md"  # docs/metrics.md, relative to docs/ and docs/results/ as ../metrics.md

#: the paper's Table 2, FlexiCubes at 64^3 (docs/metrics.md)
PAPER = dict(cd=4.87e-5, f1=0.70, ecd=0.71e-2, ef1=0.43, sa_lt_10deg_pct=1.97)

#: the options of a fit recorded with each measurement (FitConfig fields)
OPTIONS = ["res", "iters", "views", "batch", "image_size", "depth", "depth_loss", "w_sdf", "sdf_scale", "w_dev",
           "init", "split", "collapse_slivers"]

#: the output options of the rows measured before they were recorded: the
#: mesh as extracted, by the paper's split
EXTRACTED = dict(split="gamma", collapse_slivers="False")

#: the options of the rows measured before they were recorded
BEFORE = dict(init="sphere", **EXTRACTED)

#: the fit's defaults among the recorded options: the start from the voting
#: visual hull, mesh.ply by the angle split with its needles collapsed
DEFAULTS = dict(init="hull", split="angle", collapse_slivers="True")

#: the options of the headline quality table (docs/benchmarks.md): 64 views,
#: 8 per iteration, the fit's other defaults
HEADLINE = dict(res="64", iters="1000", views="64", batch="8", image_size="128", depth="True", depth_loss="norm",
                w_dev="0.5", **DEFAULTS)

#: the options recorded with a colour measurement
COLOR_OPTIONS = ["res", "iters", "views", "batch", "image_size", "holdout", "depth", "color"]

COLUMNS = {
    "fit_timing": ["date", "machine", "load_1min", "mesh", "res", "views", "batch", "image_size", "depth_loss",
                   "step_s", "step_rounds_s", "extraction_s", "render_s", "backward_s", "adam_s",
                   "instrumented_total_s"],
    "fit_quality": ["date", "source", "mesh"] + OPTIONS + [
        "cd", "f1", "ecd", "ecd_l1", "ef1", "in_gt_5deg_pct", "sa_lt_10deg_pct", "non_manifold_edges",
        "non_manifold_vertices", "edge_points_reconstruction", "edge_points_reference", "faces", "components",
        "components_reference", "far_pct", "mask_iou"],
    "metric_floor": ["date", "mesh", "edge_points_reference", "cd", "f1", "ecd", "ecd_l1", "ef1",
                     "in_gt_5deg_pct", "sa_lt_10deg_pct", "self_intersecting_edges", "f1_side1", "cd_side18",
                     "f1_side18", "mask_iou_self"],
    "edge_seeds": ["date", "mesh", "scored"] + OPTIONS + [
        "seeds", "edge_points_scored", "edge_points_reference", "ecd_median", "ecd_min", "ecd_max",
        "ecd_seeds_ok", "ef1_median", "ef1_min", "ef1_max", "ef1_seeds_ok", "wide_creases_pct"],
    "extract": ["date", "machine", "repeats", "res", "shape", "faces", "grid_s", "extract_s", "mc_s", "extract_over_mc",
                "train_s", "peak_mb_extract", "peak_mb_mc", "peak_mb_train", "error"],
    "extract_phases": ["date", "res", "shape", "cubes", "surface_cubes", "dual_vertices", "quads", "mode", "dense_s",
                       "surface_s", "vertices_s", "quads_s", "dense_share", "error"],
    "octree": ["date", "machine", "mesh", "grid", "leaves", "vertices", "triangles", "surface_cd", "cd", "f1",
               "non_manifold", "boundary_edges", "extract_s"],
    "octree_fit": ["date", "mesh", "iters", "image_size", "grid", "triangles", "cd", "f1", "in_gt_5deg_pct",
                   "sa_lt_10deg_pct", "components", "mask_iou", "non_manifold", "seconds"],
    "untangle": ["date", "machine", "fields", "sd", "mode", "tets", "inverted", "vertices_moved", "after_untangle",
                 "at_self_intersection", "steiner_points", "longest_edge_cells", "untangle_s"],
    "kaolin_tets": ["date", "field", "mesh", "tets", "negative_pct", "zero_volume", "volume", "abs_volume",
                    "boundary_over_surface", "longest_edge_cells", "inverted_remaining", "at_self_intersection"],
    "plugin": ["date", "machine", "load_1min", "measurement", "scene", "res", "image_size", "views", "integrator",
               "pattern", "seconds", "vertices"],
    "fit_color": ["date", "mesh"] + COLOR_OPTIONS + [
        "cd", "f1", "sa_lt_10deg_pct", "non_manifold_edges", "non_manifold_vertices", "components", "faces",
        "mask_iou", "heldout_mask_iou", "psnr", "heldout_psnr", "seconds"],
    "fit_imperfect": ["date", "mesh", "condition", "res", "iters", "views", "batch", "image_size", "source_size",
                      "init",
                      "cd", "f1", "sa_lt_10deg_pct", "non_manifold_edges", "non_manifold_vertices", "components",
                      "faces", "mask_iou", "heldout_mask_iou", "seconds"],
    "edge_sites": ["date", "mesh"] + OPTIONS + [
        "seeds", "min_pct", "cx", "cy", "cz", "other_sites", "fit_pct", "reference_pct", "turn_reference",
        "turn_fit", "matched_pct"],
}

#: the kinds each script measures (its --tables regenerates them)
KINDS = {"bench_fit_timing": ["fit_timing"], "bench_fit_quality": ["fit_quality", "metric_floor"],
         "bench_edge_sites": ["edge_seeds", "edge_sites"], "bench_plugin": ["plugin"],
         "bench_extract": ["extract", "extract_phases"], "bench_octree": ["octree"],
         "bench_untangle": ["untangle"], "compare_kaolin_tets": ["kaolin_tets"],
         "bench_imperfect": ["fit_imperfect"], "bench_color": ["fit_color"]}


def csv_path(kind, results=RESULTS):
    return os.path.join(results, kind + ".csv")


def read_rows(kind, results=RESULTS) -> list[dict]:
    path = csv_path(kind, results)
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_rows(kind, rows, results=RESULTS) -> None:
    os.makedirs(results, exist_ok=True)
    path = csv_path(kind, results)
    with open(path + ".tmp", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS[kind], lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else r[k] for k in COLUMNS[kind]})
    os.replace(path + ".tmp", path)


def cell(x) -> str:
    """A value as the CSV stores it: numbers in full (``repr``), None empty."""
    if x is None:
        return ""
    if hasattr(x, "item"):  # a numpy scalar
        x = x.item()
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, float):
        return repr(x)
    return str(x)


def options_of(cfg) -> dict:
    """The recorded options (:data:`OPTIONS`) of a FitConfig, as CSV cells."""
    return {k: cell(getattr(cfg, k)) for k in OPTIONS}


def store(kind, new, key, results=RESULTS) -> None:
    """Add the rows ``new`` to ``kind``'s CSV. Old rows with the same values
    in the columns ``key`` as a new one are replaced: the new rows take the
    place of the first of them, or go at the end."""
    new = [{k: v if isinstance(v, str) else cell(v) for k, v in r.items()} for r in new]
    ident = lambda r: tuple(r.get(k, "") for k in key)  # noqa: E731
    keys = {ident(r) for r in new}
    out, placed = [], False
    for r in read_rows(kind, results):
        if ident(r) not in keys:
            out.append(r)
        elif not placed:
            out += new
            placed = True
    write_rows(kind, out if placed else out + new, results)


# -- formatting -----------------------------------------------------------------

def _num(s):
    return None if s in ("", None, "-") else float(s)


def fmt(s, spec) -> str:
    """A CSV cell in the table: ``-`` where empty, else ``format(float, spec)``."""
    x = _num(s)
    return "-" if x is None else format(x, spec)


def _same(a, b) -> bool:
    """Two CSV cells hold the same value (numbers compared as numbers)."""
    try:
        return float(a) == float(b)
    except ValueError:
        return a == b


def _int(s) -> str:
    return "-" if s in ("", None) else str(int(float(s)))


def _g(s) -> str:
    return "-" if s in ("", None) else f"{float(s):g}"


def options_label(r) -> str:
    """The options of a row, compactly: grid, views (per iteration), image
    size, depth term (or masks only), L_dev weight, iterations (the SDF loss: :func:`sdf_label`)."""
    depth = f"depth `{r['depth_loss']}`" if r.get("depth", "True") != "False" else "masks only (no depth)"
    out, init = output_label(r), r.get("init") or "sphere"
    return (f"{r['res']}^3, {r['views']} views ({r['batch']} per it.), {r['image_size']}^2, {depth}, "
            f"L_dev {_g(r['w_dev'])}, {r['iters']} it., init {init}"
            + ("" if out == "as extracted" else f"; mesh.ply: {out}"))


def output_label(r) -> str:
    """How a row's mesh.ply was written: ``as extracted`` (the paper's split,
    nothing collapsed) or the split and the collapse of needle edges."""
    split, collapsed = r.get("split") or "gamma", (r.get("collapse_slivers") or "False") == "True"
    if split == "gamma" and not collapsed:
        return "as extracted"
    return f"{split} split" + (", needles collapsed" if collapsed else "")


def sdf_label(r) -> str:
    """The SDF loss of a row: ``off``, or its weight and scale."""
    w = _num(r["w_sdf"])
    return f"{w:g}, scale {_g(r['sdf_scale'])}" if w else "off"


_sdf = sdf_label


def _table(header, rows) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(r) + " |" for r in rows]


# -- the tables of each kind ----------------------------------------------------

QUALITY_HEADER = ["mesh", "SDF loss", "CD", "F1", "ECD", "ECD L1", "EF1", "IN>5 %", "SA<10 %",
                  "non-manifold e / v", "edge points", "faces"]


def _quality_cells(r):
    return [r["mesh"], _sdf(r), fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"), fmt(r["ecd"], ".3g"),
            fmt(r["ecd_l1"], ".3g"), fmt(r["ef1"], ".2f"), fmt(r["in_gt_5deg_pct"], ".1f"),
            fmt(r["sa_lt_10deg_pct"], ".2f"), f"{_int(r['non_manifold_edges'])} / {_int(r['non_manifold_vertices'])}",
            f"{_int(r['edge_points_reconstruction'])} / {_int(r['edge_points_reference'])}", _int(r["faces"])]


def _paper_row(n_lead):
    return ["paper, Table 2, FlexiCubes 64^3"] + [""] * (n_lead - 1) + [
        "yes", f"{PAPER['cd']:.3g}", f"{PAPER['f1']:.2f}", f"{PAPER['ecd']:.3g}", "-", f"{PAPER['ef1']:.2f}", "-",
        f"{PAPER['sa_lt_10deg_pct']:.2f}", "0 / 0", "-", "-"]


def quality_table(rows) -> str:
    body = [[options_label(r), r["date"], r["source"]] + _quality_cells(r) for r in rows]
    lines = [
        "# Reconstruction quality",
        "",
        "Generated from `fit_quality.csv` by `scripts/bench_fit_quality.py --tables`; do not edit by hand. "
        "Fits of the shared meshes (`mi_flexicubes.fit.fit`), scored against their references with the metrics "
        f"of [metrics.md](../{METRICS_DOC}). `options`: the grid, the views of the rig (rendered per iteration), "
        "the image size, the depth term, L_dev's weight and the iterations; the other options at the fit's "
        "defaults of the measurement's date. `SDF loss`: off, or its weight and scale (`sdf_scale`: the grid "
        "SDF fitted to that multiple of the reference's distance). "
        "`source`: `fit` measured right after the "
        "run, `rescore` measured again later on the run's `mesh.ply` (`--rescore`). `edge points`: the "
        "reconstruction's / the reference's.",
        "",
        *_table(["options", "date", "source"] + QUALITY_HEADER, body + [_paper_row(4)]),
    ]
    return "\n".join(lines) + "\n"


def _quality_source(when) -> str:
    """The first words of a generated section of fit_quality.csv: where it
    comes from and the dates of its rows."""
    return ("Generated from `docs/results/fit_quality.csv` by `scripts/bench_fit_quality.py --tables` "
            f"(measured {', '.join(when) or '-'}). ")


def quality_headline(rows, results=RESULTS) -> str:
    # the open references have their own section (their far share)
    pick = [r for r in rows if all(_same(r[k], v) for k, v in HEADLINE.items()) and r["mesh"] not in OPEN]
    # each mesh's rows together: the shared meshes, then the thin shapes
    order = {m: (m in THIN, THIN.index(m) if m in THIN else 0, i)
             for i, m in enumerate(dict.fromkeys(r["mesh"] for r in pick))}
    pick.sort(key=lambda r: (order[r["mesh"]], float(r["w_sdf"] or 0)))
    when = sorted({r["date"] for r in pick})
    lines = [
        "## Reconstruction quality at the recommended options",
        "",
        _quality_source(when)
        + (options_label(pick[0]) if pick else "") + "; SDF loss off or at the weight given. Metrics: "
        f"[metrics.md]({METRICS_DOC}); every option set: [results/fit_quality.md](results/fit_quality.md).",
        "",
        *_table(QUALITY_HEADER, [_quality_cells(r) for r in pick] + [_paper_row(1)]),
    ]
    return "\n".join(lines)


def floor_table(rows) -> str:
    body = [[r["mesh"], r["date"], _int(r["edge_points_reference"]), fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"),
             fmt(r["ecd"], ".3g"), fmt(r["ecd_l1"], ".3g"), fmt(r["ef1"], ".2f"), fmt(r["in_gt_5deg_pct"], ".1f"),
             fmt(r["sa_lt_10deg_pct"], ".2f"), _int(r["self_intersecting_edges"]), fmt(r["f1_side1"], ".3f"),
             fmt(r["cd_side18"], ".3g"), fmt(r["f1_side18"], ".2f"), fmt(r.get("mask_iou_self"), ".3f")]
            for r in rows]
    lines = [
        "# Metric floor: each reference against itself",
        "",
        "Generated from `metric_floor.csv` by `scripts/bench_fit_quality.py --tables`; do not edit by hand "
        "(measured by `scripts/bench_fit_quality.py --calibration`). The same mesh on both sides, sampled "
        "independently: what the metrics of [metrics.md](../metrics.md) report for a perfect reconstruction. "
        "`F1, side 1`: F1 with the longest side scaled to 1 instead of the box diagonal (Neural Marching Cubes' "
        "own unit cube); the last two columns: CD and F1 in the fit's frame (longest side 1.8, "
        "`normalize=None`), where F1 at 0.003 is bounded by the sampling density far below 1. Where the "
        "reference has few edge points (koala, spot), ECD and EF1 change with the sampling seed: "
        "[edge_seeds.md](edge_seeds.md) repeats them over ten. `mask IoU`: the reference itself rendered "
        "again (another sampling seed) against its references at the fit's default rig (8 views, 128^2), "
        "the score a perfect fit gets; parts a few pixels wide lower it.",
        "",
        *_table(["mesh", "date", "reference edge points", "CD", "F1", "ECD", "ECD L1", "EF1", "IN>5 %", "SA<10 %",
                 "self-intersecting edges", "F1, side 1", "CD, side 1.8", "F1, side 1.8", "mask IoU"], body),
    ]
    return "\n".join(lines) + "\n"


def _scored(r):
    if r["scored"] == "reference":
        return "the reference itself"
    if r["scored"] == "exact_sdf":
        return f"exact SDF on the {r['res']}^3 grid, default weights"
    return f"fit, SDF loss {_sdf(r)}"


def _spread(r, name, spec):
    if r[f"{name}_median"] in ("", None):
        return ["-", "-", "-"]
    return [fmt(r[f"{name}_median"], spec), f"{fmt(r[f'{name}_min'], spec)} to {fmt(r[f'{name}_max'], spec)}",
            f"{_int(r[f'{name}_seeds_ok'])}/{_int(r['seeds'])}"]


def seeds_table(rows) -> str:
    body = [[options_label(r), r["date"], r["mesh"], _scored(r),
             f"{_g(r['edge_points_scored'])} / {_g(r['edge_points_reference'])}", *_spread(r, "ecd", ".3g"),
             *_spread(r, "ef1", ".2f"), _int(r["wide_creases_pct"])] for r in rows]
    lines = [
        "# ECD and EF1 across sampling seeds",
        "",
        "Generated from `edge_seeds.csv` by `scripts/bench_edge_sites.py --tables`; do not edit by hand "
        "(measured by `scripts/bench_edge_sites.py --edge-seeds N` on finished runs with the options of the "
        "row; they may be other runs than the quality table's: runs differ through the order of atomic "
        "floating-point sums). Each mesh is scored against the reference with "
        "`mi_flexicubes.metrics.edge_metrics` ([metrics.md](../metrics.md)) at seeds 0 to N - 1 (seed k "
        "samples the scored mesh, seed k + 1 the reference; the quality tables use seed 0): the median, the "
        f"range, and at how many seeds the paper's value (ECD {PAPER['ecd']:.3g}, EF1 {PAPER['ef1']:.2f}) is "
        "met. `the reference itself` is a perfect reconstruction; `exact SDF on the grid` is FlexiCubes with "
        "its default weights on the reference's signed distance at the grid's vertices (no fitting). `edge "
        "points`: medians, the scored mesh's / the reference's. `on wide creases %`: the median share of the "
        "scored mesh's edge points within 0.005 of the reference's points on creases found with twice the "
        "radius (normals more than 78.5 degrees apart within 0.008 instead of 0.004). Where the reference has "
        "only a few edge points, the perfect reconstruction's ECD and EF1 swing with the sampling, and a "
        "table's one seed says little.",
        "",
        *_table(["options", "date", "mesh", "scored", "edge points", "ECD median", "ECD range",
                 "seeds ECD <= paper", "EF1 median", "EF1 range", "seeds EF1 >= paper", "on wide creases %"],
                body),
    ]
    return "\n".join(lines) + "\n"


def sites_table(rows) -> str:
    body = []
    for r in rows:
        if r["other_sites"] not in ("", None):
            site, turn, matched = f"{_int(r['other_sites'])} other sites", "-", "-"
        else:
            site = "(" + ", ".join(fmt(r[c], ".2f") for c in ("cx", "cy", "cz")) + ")"
            turn = f"{fmt(r['turn_reference'], '.0f')} / {fmt(r['turn_fit'], '.0f')}"
            matched = fmt(r["matched_pct"], ".0f")
        body.append([options_label(r), r["date"], r["mesh"], f"fit, SDF loss {_sdf(r)}", site,
                     fmt(r["fit_pct"], ".0f"), fmt(r["reference_pct"], ".0f"), turn, matched])
    lines = [
        "# Where the edge points lie",
        "",
        "Generated from `edge_sites.csv` by `scripts/bench_edge_sites.py --tables`; do not edit by hand "
        "(measured by `scripts/bench_edge_sites.py --edge-sites N`, on finished runs with the options of the "
        "row). The edge points of each fit and of the reference ([metrics.md](../metrics.md)), pooled over "
        "the samplings of `edge_metrics` at seeds 0 to N - 1, are joined into sites where they lie within 0.03 "
        "of each other (`mi_flexicubes.recon.diagnostics.edge_sites`; a 64^3 cell is about 0.013 in this frame, "
        "whose box diagonal is 1). A site is listed where it holds at least `min_pct` (5) % of the fit's or of "
        "the reference's pooled edge points, the others summed in one row; `centre` is the mean of its points. "
        "`turn within 0.004`: the largest angle between the normals of two points of the surface within 0.004 "
        "of each other, near the site's points (400k samples; `largest_turn`): a point is an edge point where "
        "that angle exceeds 78.5 degrees. `matched %`: the share of the fit's points at the site within 0.005 "
        "(EF1's threshold) of a pooled reference edge point.",
        "",
        *_table(["options", "date", "mesh", "run", "site centre", "fit's edge points %",
                 "reference's edge points %", "turn within 0.004, reference / fit (degrees)", "matched %"], body),
    ]
    return "\n".join(lines) + "\n"


def timing_headline(rows, results=RESULTS) -> str:
    if not rows:
        return "## Reconstruction: seconds per iteration\n\nNot measured yet (`scripts/bench_fit_timing.py`)."
    last = max(r["date"] for r in rows)
    pick = [r for r in rows if r["date"] == last]
    body = [[f"{r['res']}^3", f"{r['image_size']}^2", r["batch"], fmt(r["step_s"], ".3f")
             + (f" ({', '.join(f'{float(x):.3f}' for x in r['step_rounds_s'].split())})" if r["step_rounds_s"] else ""),
             *(fmt(r[k], ".3f") for k in ("extraction_s", "render_s", "backward_s", "adam_s", "instrumented_total_s"))]
            for r in pick]
    r0 = pick[0]
    lines = [
        "## Reconstruction: seconds per iteration",
        "",
        f"Generated from `docs/results/fit_timing.csv` by `scripts/bench_fit_timing.py --tables` (measured {last}). "
        f"Machine: {r0['machine']}; load average (1 min) at the start {fmt(r0['load_1min'], '.2f')}.",
        "",
        f"{r0['mesh']}.obj, {r0['views']} views, `prb_projective` with sppi = sppc = 0, spp 4, spp_grad 1, "
        f"sppp 1, guiding none, plus the differentiable depth pass (depth term `{r0['depth_loss']}`); "
        "`batch`: views rendered per iteration. `step` is the plain time of one iteration: the median over "
        "rounds of steps after 2 warm-up ones (each round's median in brackets). The split is measured separately "
        "through `Reconstruction.step(it, timer=...)`, which synchronises the device after every phase and so "
        "serialises work and inflates the sum: `extraction` is `params.update()` (the extraction, writing the "
        "mesh, the BVH), `render` the forward renders (mask and depth) and the regularisers' forward, "
        "`backward` the one backward pass (render adjoints and the extraction's), `Adam` the optimiser step. "
        "The machine is shared and its speed varies from run to run: compare only numbers of one date.",
        "",
        *_table(["grid", "image", "batch", "step (s)", "extraction (s)", "render (s)", "backward (s)", "Adam (s)",
                 "instrumented total (s)"], body),
    ]
    return "\n".join(lines)


def _cell_or_error(r, key, spec):
    return r["error"] if r.get("error") else fmt(r[key], spec)


def extract_headline(rows, results=RESULTS) -> str:
    if not rows:
        return "## Extraction\n\nNot measured yet (`scripts/bench_extract.py`)."
    last = max(r["date"] for r in rows)
    pick = [r for r in rows if r["date"] == last]
    body = [[f"{r['res']}^3", r["shape"], _int(r["faces"]), _cell_or_error(r, "grid_s", ".4f"),
             _cell_or_error(r, "extract_s", ".3f"), _cell_or_error(r, "mc_s", ".3f"), fmt(r["extract_over_mc"], ".2f"),
             _cell_or_error(r, "train_s", ".3f"), fmt(r["peak_mb_extract"], ".0f"), fmt(r["peak_mb_mc"], ".0f"),
             fmt(r["peak_mb_train"], ".0f")] for r in pick]
    r0 = pick[0]
    lines = [
        "## Extraction",
        "",
        f"Generated from `docs/results/extract.csv` by `scripts/bench_extract.py --tables` (measured {last}).",
        "",
        f"Machine: {r0['machine']}. Variant `llvm_ad_rgb` (CPU).",
        "",
        f"Each number is the median of {r0['repeats']} runs after one warm-up run (which compiles the kernels), "
        "each measurement in its own process, all in one run of the script. `extract` and `train` include "
        "evaluating every output (and every gradient). `train` uses random alpha, beta, gamma and deformation "
        "and `loss = sum |v|^2 + mean(L_dev)`; its parameters persist and their gradients are cleared after "
        "each step, as in an optimisation loop (all five gradients are dense: 1.7 GB at 256^3). Peak memory is "
        "the growth of the process's peak RSS during the measurement (the SDF grid and, for `train`, the input "
        "arrays are allocated before it). Where the time goes, phase by phase: "
        "[results/extract_phases.md](results/extract_phases.md).",
        "",
        *_table(["res", "SDF", "faces", "grid (s)", "extract (s)", "skimage MC (s)", "extract / MC",
                 "train fwd+bwd (s)", "peak MB extract", "peak MB MC", "peak MB train"], body),
        "",
        "Targets: grid construction <= 0.1 s at 256^3; extraction at 256^3 within 1.5x of scikit-image's "
        "marching cubes; training forward + backward at 256^3 under 0.5 s. For reference, the PyTorch "
        "implementation in kaolin was reported on this kind of machine at about 50 s for grid construction at "
        "128^3 and about 8 s and 4 GB for training forward + backward at 256^3 (not measured by this script: "
        "torch is not a dependency).",
    ]
    return "\n".join(lines)


def extract_phases_table(rows) -> str:
    body = []
    for r in rows:
        if r.get("error"):
            body.append([r["date"], f"{r['res']}^3", r["shape"], _int(r["cubes"]), r["error"]] + [""] * 8)
            continue
        body.append([r["date"], f"{r['res']}^3", r["shape"], _int(r["cubes"]), _int(r["surface_cubes"]),
                     _int(r["dual_vertices"]), _int(r["quads"]), f"{r['mode']} forward", fmt(r["dense_s"], ".4f"),
                     fmt(r["surface_s"], ".4f"), fmt(r["vertices_s"], ".4f"), fmt(r["quads_s"], ".4f"),
                     fmt(float(r["dense_share"]) * 100, ".0f") + "%"])
    lines = [
        "# Where the extraction's time goes",
        "",
        "Generated from `extract_phases.csv` by `scripts/bench_extract.py --tables`; do not edit by hand. "
        "Phase times of one extraction (the device is synchronised between phases, so the sum is a little "
        "above the totals of the extraction table in [benchmarks.md](../benchmarks.md#extraction)). `dense` is "
        "the only pass over all cubes (8 SDF gathers per cube, the configuration, one `compress`); `surface` "
        "(ambiguity check and the cube map), `vertices` (dual vertices, L_dev) and `quads` (quads and "
        "triangles) work on surface cubes only.",
        "",
        *_table(["date", "res", "SDF", "cubes", "surface cubes", "dual vertices", "quads", "mode", "dense (s)",
                 "surface (s)", "vertices (s)", "quads (s)", "dense share"], body),
    ]
    return "\n".join(lines) + "\n"


def octree_section(rows, results=RESULTS) -> str:
    """The octree section: the extraction rows of ``rows`` and the fits of
    octree_fit.csv, each of its latest date."""
    def latest(rs):
        last = max((r["date"] for r in rs), default=None)
        return [r for r in rs if r["date"] == last], last
    pick, when = latest(rows)
    machine = pick[0]["machine"] if pick else "-"
    lines = [
        "## Adaptive octree versus uniform grids (`scripts/bench_octree.py`)",
        "",
        f"Generated from `docs/results/octree.csv` and `octree_fit.csv` by `scripts/bench_octree.py --tables` "
        f"(measured {when or '-'}). Machine: {machine}, llvm_ad_rgb. Each mesh scaled to a longest "
        "side of 1.8; its signed distance (mi_flexicubes.mesh_sdf) sampled at the free vertices and extracted "
        "in inference mode, no optimisation. Octrees: a 32^3 root refined by `Octree.refine_by_sdf` "
        "(leaves near the surface whose trilinear interpolation misses the SDF by more than tol times "
        "their side), 2:1 balanced. CD and F1 (threshold 0.003) as in mi_flexicubes.metrics but in these "
        "units (`normalize=None`; 100k points each, point to point: its floor, a mesh against itself, is "
        "2.7-5.2e-5 here, see [results/metric_floor.md](results/metric_floor.md)); surface CD: the same points "
        "against the other mesh's surface (point to surface, no such floor), which is what separates the grids "
        "here; non-manifold = non-manifold edges + vertices by index; extraction time the median of 3 after a "
        "warm-up, measured side by side in this run.",
        "",
        "| mesh | grid | leaves | vertices | triangles | surface CD | CD | F1 | non-manifold | boundary edges "
        "| extract (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [f"| {r['mesh']} | {r['grid']} | {_int(r['leaves'])} | {_int(r['vertices'])} | {_int(r['triangles'])} | "
              f"{fmt(r['surface_cd'], '.3e')} | {fmt(r['cd'], '.3e')} | {fmt(r['f1'], '.3f')} | "
              f"{_int(r['non_manifold'])} | {_int(r['boundary_edges'])} | {fmt(r['extract_s'], '.3f')} |" for r in pick]
    lines += ["", "The paper's Figure 14 (reconstruction, other units): uniform 32^3 2.1k triangles at CD 4.3, "
              "adaptive 64^3 4.5k at CD 2.5."]
    floors = {r["mesh"]: r for r in read_rows("metric_floor", results)}
    series = {}
    for r in read_rows("octree_fit", results):
        series.setdefault((r["mesh"], r["iters"], r["image_size"]), []).append(r)
    for (mesh, iters, size), fits in series.items():
        fits = sorted(fits, key=lambda r: _num(r["triangles"]) or 0)  # by size: compare at a face count
        dates = sorted({r["date"] for r in fits})
        lines += ["", f"In the reconstruction loop (`mi-flexicubes fit` of {mesh}, 8 views of {size}^2 with depth, "
                  f"{iters} iterations, batch 4, the fit's other defaults; measured {', '.join(dates)}): a refined "
                  f"grid splits, at iteration {int(iters) // 2}, the half of its surface cells with the largest "
                  "running image-loss gradient (`--refine-at`, `--refine-fraction 0.5`). Final mesh.ply against "
                  "the reference as in its `metrics.json` (the frame of the reference's unit diagonal; IN>5: "
                  "share of the surface whose normal is more than 5 degrees off the reference's, which is what a "
                  "faceted surface raises); seconds: the fit's wall time (empty where the finished run was only "
                  "measured again). Sorted by triangles:", "",
                  "| grid | triangles | CD | F1 | IN>5 % | SA<10 % | components | mask IoU | non-manifold | seconds |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['grid']} | {_int(r['triangles'])} | {fmt(r['cd'], '.3e')} | {fmt(r['f1'], '.3f')} | "
                  f"{fmt(r['in_gt_5deg_pct'], '.1f')} | {fmt(r['sa_lt_10deg_pct'], '.2f')} | "
                  f"{_int(r['components'])} | {fmt(r['mask_iou'], '.3f')} | {_int(r['non_manifold'])} | "
                  f"{fmt(r['seconds'], '.0f')} |" for r in fits]
        floor = floors.get(mesh)
        if floor:
            lines += ["", f"{mesh} against itself (a perfect fit's score, "
                      f"[results/metric_floor.md](results/metric_floor.md)): CD {fmt(floor['cd'], '.3e')}, "
                      f"F1 {fmt(floor['f1'], '.3f')}, IN>5 {fmt(floor['in_gt_5deg_pct'], '.1f')} %."]
    return "\n".join(lines)


def untangle_section(rows, results=RESULTS) -> str:
    last = max((r["date"] for r in rows), default="-")
    pick = [r for r in rows if r["date"] == last]
    machine = pick[0]["machine"] if pick else "-"
    body = [[r["fields"], r["sd"], r["mode"], _int(r["tets"]), _int(r["inverted"]), _int(r["vertices_moved"]),
             _int(r["after_untangle"]), _int(r["at_self_intersection"]), _int(r["steiner_points"]),
             fmt(r["longest_edge_cells"], ".2f"), fmt(r["untangle_s"], ".1f")] for r in pick]
    lines = [
        "## Repairing deformed tets (`untangle()`)",
        "",
        f"Generated from `docs/results/untangle.csv` by `scripts/bench_untangle.py --tables` (measured {last}). "
        f"Machine: {machine}. "
        "12 fields per row (unions of spheres, uniform and binary random signs), raw deformation drawn with "
        "standard deviation `sd` (FlexiCubes bounds it to half a cell with a tanh); `vertices moved` is "
        "`untangle(flips=False, steiner=False)` (smoothing and per-vertex placement only), `untangle()` the full "
        "repair (also 3-2/4-4 flips and edge splits; `mi_flexicubes/untangle.py`). Every repaired mesh was "
        "checked: bounded by exactly the surface, no face in three tets, total volume unchanged. `at "
        "self-intersection`: remaining inverted tets within 0.3 cells of a place where the extracted surface "
        "intersects itself, where no positively oriented tet mesh bounded by that surface exists.",
        "",
        "| fields | sd | mode | tets | inverted | vertices moved | after untangle() | of those at self-intersection | "
        "Steiner points | longest edge (cells) | untangle() s (all meshes) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        *("| " + " | ".join(c) + " |" for c in body),
    ]
    return "\n".join(lines)


def kaolin_tets_section(rows, results=RESULTS) -> str:
    last = max((r["date"] for r in rows), default="-")
    body = []
    for r in (r for r in rows if r["date"] == last):
        note = ("" if r["inverted_remaining"] in ("", None) else
                f"{_int(r['inverted_remaining'])} inverted, {_int(r['at_self_intersection'])} of them at a "
                "self-intersection")
        body.append([r["field"], r["mesh"], _int(r["tets"]), fmt(r["negative_pct"], ".1f"), _int(r["zero_volume"]),
                     fmt(r["volume"], ".4f"), fmt(r["abs_volume"], ".4f"), fmt(r["boundary_over_surface"], ".2f"),
                     fmt(r["longest_edge_cells"], ".2f"), note])
    lines = [
        "## Tetrahedral meshes against kaolin's",
        "",
        "Generated from `docs/results/kaolin_tets.csv` by `scripts/compare_kaolin_tets.py --tables` (measured "
        f"{last}) on the kaolin fixtures (inference mode). Volumes are relative "
        "to the volume the surface encloses; boundary = boundary triangles of the tet mesh / surface triangles "
        "(1.00: bounded by exactly the surface). `untangle()` repairs the tets that the fixtures' strong "
        "deformation inverted (smoothing, flips, edge splits; `docs/tetmesh.md`); `remaining`: its inverted tets, "
        "and how many lie within 0.3 cells of a self-intersection of the extracted surface (where no positive "
        "tet mesh bounded by it exists). See `docs/tetmesh.md`.",
        "",
        "| field | mesh | tets | negative % | zero-volume | volume | abs. volume | boundary / surface | longest edge (cells) "
        "| remaining |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *("| " + " | ".join(c) + " |" for c in body),
    ]
    return "\n".join(lines)


def plugin_headline(rows, results=RESULTS) -> str:
    if not rows:
        return "## The plugin in a Mitsuba user's loop (`scripts/bench_plugin.py`)\n\nNot measured yet."
    last = max(r["date"] for r in rows)
    pick = [r for r in rows if r["date"] == last]
    loop = {}
    for r in pick:
        if r["measurement"] == "loop":
            loop.setdefault((r["scene"], r["res"], r["image_size"], r["views"]), {})[r["integrator"]] = r["seconds"]
    body_loop = []
    for (scene, res, size, views), t in loop.items():
        d, f = t.get("defaults"), t.get("settings")
        ratio = f"{float(d) / float(f):.0f}x" if d and f else "-"
        body_loop.append([scene, f"{res}^3", f"{size}^2", views, fmt(d, ".2f"), fmt(f, ".3f"), ratio])
    names = {"per_view": "one `dr.backward` per view", "summed": "one `dr.backward` of the summed loss"}
    patterns = [r for r in pick if r["measurement"] == "pattern"]
    body_pattern = [[names.get(r["pattern"], r["pattern"]), fmt(r["seconds"], ".3f")] for r in patterns]
    pattern_setting = (patterns[0]["res"], patterns[0]["image_size"], patterns[0]["views"]) if patterns else "---"
    body_update = [[f"{r['res']}^3", _int(r["vertices"]), fmt(float(r["seconds"]) * 1000, ".1f")] for r in pick
                   if r["measurement"] == "update"]
    r0 = pick[0]
    lines = [
        "## The plugin in a Mitsuba user's loop (`scripts/bench_plugin.py`)",
        "",
        f"Generated from `docs/results/plugin.csv` by `scripts/bench_plugin.py --tables` (measured {last}). "
        f"Machine: {r0['machine']}; load average (1 min) at the start {fmt(r0['load_1min'], '.2f')}.",
        "",
        "One iteration of the tutorial loop: `params.update(opt)`, then per view `mi.render(scene, params, "
        "sensor=i, spp=4)` and `dr.backward` of its mean absolute difference to a grey image, then "
        "`opt.step()` on all five parameters. Median seconds per iteration, `prb_projective` with its "
        "defaults against the settings for the loss: `mask` is `mask_scene_dict` (a black object on a "
        "constant environment) with `mi_flexicubes.render.mask_integrator()` (camera rays only, "
        "`sppi = sppc = 0`); `shaded` is `shaded_scene_dict` (grey diffuse, directional light, ambient term) "
        "with `shaded_integrator()` (`direct_projective`, `sppi = 0`):",
        "",
        *_table(["scene", "grid", "image", "views", "defaults (s)", "settings for the loss (s)", "ratio"], body_loop),
        "",
        "The same mask loop at {}^3 and {}^2, {} views, with one backward pass per view or one of the summed "
        "loss (each backward pass runs the extraction's adjoint once):".format(*pattern_setting),
        "",
        *_table(["pattern", "seconds per iteration"], body_pattern),
        "",
        "What `params.update()` costs after an Adam step (the extraction in training mode, writing the "
        "mesh, the scene's BVH rebuild), median of 5:",
        "",
        *_table(["grid", "mesh vertices", "update (ms)"], body_update),
    ]
    return "\n".join(lines)


# -- fits from imperfect data (scripts/bench_imperfect.py) ------------------------

#: the conditions of the imperfect-data benchmark, in the tables' order
IMPERFECT_CONDITIONS = ["clean", "eroded-2px", "dilated-2px", "salt-pepper-1pct", "missing-chunk", "pose-0.5deg",
                        "intrinsics-mixed"]

#: what each condition does to the masks or cameras written
IMPERFECT_MEANING = {
    "clean": "the true binary masks and poses",
    "eroded-2px": "each mask eroded by a disc of radius 2 px (the 5x5 diamond)",
    "dilated-2px": "each mask dilated by the same disc",
    "salt-pepper-1pct": "1 % of each mask's pixels flipped",
    "missing-chunk": "a disc of 10 % of the object's pixels removed from each mask, at a random object pixel",
    "pose-0.5deg": "each camera rotated by 0.5 degrees about a random axis through its centre and moved by "
                   "0.5 % of its distance to the origin (masks of the true poses)",
    "intrinsics-mixed": "each view its own film (384x512, 512x384 or 640x480 at a source size of 512), "
                        "horizontal fov in 35-50 degrees, principal point offsets within 2 % of the film, "
                        "rendered from that camera (moved along its axis to frame the object as the rig does)",
}

#: the options of the headline imperfect-data table (docs/benchmarks.md)
IMPERFECT_HEADLINE = dict(res="64", iters="500", views="32", batch="4", image_size="128", source_size="512")
_IMPERFECT_OPTIONS = ["res", "iters", "views", "batch", "image_size", "source_size", "init"]


def _imperfect_options(r) -> str:
    return (f"{r['res']}^3, {r['views']} views ({r['batch']} per it.), {r['source_size']}^2 masks fitted at "
            f"{r['image_size']}^2, {r['iters']} it.")


def _imperfect_sorted(rows) -> list:
    """The rows by options and mesh (in the order they first appear), then
    condition (:data:`IMPERFECT_CONDITIONS`)."""
    first = {}
    for i, r in enumerate(rows):
        first.setdefault(tuple(r[k] for k in _IMPERFECT_OPTIONS), len(first))
        first.setdefault(("mesh", r["mesh"]), len(first))
    order = {c: i for i, c in enumerate(IMPERFECT_CONDITIONS)}
    return sorted(rows, key=lambda r: (first[tuple(r[k] for k in _IMPERFECT_OPTIONS)], first[("mesh", r["mesh"])],
                                       order.get(r["condition"], len(order)), r["condition"]))


def _imperfect_cells(r, rows) -> list:
    """A row's cells, with CD / CD_clean and F1 - F1_clean against the clean
    row of the same mesh and options."""
    clean = next((c for c in rows if c["condition"] == "clean" and c["mesh"] == r["mesh"]
                  and all(_same(c[k], r[k]) for k in _IMPERFECT_OPTIONS)), None)
    cd, f1 = _num(r["cd"]), _num(r["f1"])
    cd0, f10 = (_num(clean["cd"]), _num(clean["f1"])) if clean else (None, None)
    ratio = "-" if cd is None or not cd0 else f"{cd / cd0:.2f}"
    diff = "-" if f1 is None or f10 is None else f"{f1 - f10:+.3f}"
    return [r["mesh"], r.get("init") or "sphere", r["condition"], fmt(r["cd"], ".3g"), ratio, fmt(r["f1"], ".3f"), diff,
            fmt(r["sa_lt_10deg_pct"], ".2f"), f"{_int(r['non_manifold_edges'])} / {_int(r['non_manifold_vertices'])}",
            _int(r["components"]), _int(r["faces"]), fmt(r["mask_iou"], ".3f"), fmt(r["heldout_mask_iou"], ".3f")]


IMPERFECT_HEADER = ["mesh", "init", "condition", "CD", "CD / clean", "F1", "F1 - clean", "SA<10 %", "non-manifold e / v",
                    "components", "faces", "mask IoU", "held-out IoU"]


def _imperfect_text(doc_prefix) -> str:
    meaning = "; ".join(f"`{c}`: {IMPERFECT_MEANING[c]}" for c in IMPERFECT_CONDITIONS)
    return (
        "Each mesh is rendered once from a Fibonacci rig at the fit's default rig's distance and fov, at "
        "the source size (square), its masks binarised (a photograph's cut-out is binary); each condition "
        "corrupts the masks or the cameras (`mi_flexicubes.recon.corrupt`, seeded), writes them as an image "
        "folder in the project's `cameras.json` format (8-bit PNG masks) and fits from it with masks only "
        "(no depth: photographs have none), the library area-resampling the masks to the fit's image size; "
        "`init`: the fit's start, the voting visual hull of the masks (`hull`, the default) or `sphere`; the "
        "`sphere` rows were measured on mesh.ply as extracted (before the angle split and the collapse of "
        "needles were the default), the `hull` rows on mesh.ply as the fit now writes it (SA<10 is not "
        "comparable between the two). "
        "`clean` thus also measures images much larger than the fit's (e.g. 512^2 masks fitted at 128^2). "
        f"Conditions: {meaning}. Scored against the reference with the metrics of "
        f"[metrics.md]({doc_prefix}{METRICS_DOC}); `CD / clean` and `F1 - clean` against the `clean` row of the "
        "same mesh and options; `mask IoU` on the training views against the (corrupted) masks fitted, "
        "`held-out IoU` where views were held out (`--holdout`).")


def imperfect_table(rows) -> str:
    lines = ["# Fits from imperfect data", "",
             "Generated from `fit_imperfect.csv` by `scripts/bench_imperfect.py --tables`; do not edit by hand. "
             + _imperfect_text("../"), ""]
    if not rows:
        lines.append("Not measured yet (`scripts/bench_imperfect.py --runs RUNS`).")
    else:
        body = [[_imperfect_options(r), r["date"]] + _imperfect_cells(r, rows) + [fmt(r["seconds"], ".0f")]
                for r in _imperfect_sorted(rows)]
        lines += _table(["options", "date"] + IMPERFECT_HEADER + ["seconds"], body)
    return "\n".join(lines) + "\n"


def imperfect_headline(rows, results=RESULTS) -> str:
    title = "## Fits from imperfect masks and cameras"
    pick = [r for r in rows if all(_same(r[k], v) for k, v in IMPERFECT_HEADLINE.items())]
    if not pick:
        return (f"{title}\n\nNot measured yet at {_imperfect_options(IMPERFECT_HEADLINE)} "
                "(`scripts/bench_imperfect.py --runs RUNS`); other options: "
                "[results/fit_imperfect.md](results/fit_imperfect.md).")
    when = sorted({r["date"] for r in pick})
    lines = [title, "",
             "Generated from `docs/results/fit_imperfect.csv` by `scripts/bench_imperfect.py --tables` "
             f"(measured {', '.join(when)}). {_imperfect_options(pick[0])} " + _imperfect_text("")
             + " Every option set: [results/fit_imperfect.md](results/fit_imperfect.md).", "",
             *_table(IMPERFECT_HEADER, [_imperfect_cells(r, pick) for r in _imperfect_sorted(pick)])]
    return "\n".join(lines)


# -- masks only against masks and depth (scripts/bench_fit_quality.py) --------------

#: the options of the masks-only table besides views, batch and depth
MASKS_ONLY_FIXED = dict(res="64", iters="1000", image_size="128", depth_loss="norm", w_dev="0.5", w_sdf="0")

#: the starts and outputs of that table: the earlier defaults and the fit's
MASKS_ONLY_STARTS = (BEFORE, DEFAULTS)

#: the (views, batch) of each view count in that table
MASKS_ONLY_RIGS = {("8", "4"), ("32", "8"), ("64", "8")}

#: the options of the masks-only option comparison besides batch and L_dev
MASKS_ONLY_OPTIONS_FIXED = dict(res="64", iters="1000", views="64", image_size="128", depth="False", w_sdf="0",
                                **BEFORE)


def _start(r) -> int | None:
    """The index in :data:`MASKS_ONLY_STARTS` of a row's start and output, or None."""
    for i, opts in enumerate(MASKS_ONLY_STARTS):
        if all(_same(r.get(k) or BEFORE[k], v) for k, v in opts.items()):
            return i
    return None


def _start_label(i: int) -> str:
    o = MASKS_ONLY_STARTS[i]
    return f"{o['init']}, {output_label(o)}"


def masks_only_headline(rows, results=RESULTS) -> str:
    """Per mesh with a masks-only fit: each view count measured, masks only
    beside masks and depth (the SDF loss off: photographs have no reference
    mesh), from the sphere as extracted (the earlier defaults) and from the
    hull with the fit's output (the defaults now)."""
    fixed = lambda r: (all(_same(r[k], v) for k, v in MASKS_ONLY_FIXED.items())  # noqa: E731
                       and _start(r) is not None)
    meshes = []
    for r in rows:
        if r.get("depth") == "False" and r["mesh"] not in THIN and r["mesh"] not in OPEN and fixed(r):
            if r["mesh"] not in meshes:
                meshes.append(r["mesh"])
    pick = [r for r in rows if r["mesh"] in meshes and fixed(r) and (r["views"], r["batch"]) in MASKS_ONLY_RIGS]
    title = "## Masks only against masks and depth"
    if not pick:
        return f"{title}\n\nNot measured yet (`scripts/bench_fit_quality.py --options masks-only`, and `8-views-masks-only`, `32-views-masks-only`)."
    views = sorted({int(r["views"]) for r in pick})
    order = {m: i for i, m in enumerate(meshes)}
    pick.sort(key=lambda r: (order[r["mesh"]], int(r["views"]), _start(r), r.get("depth") == "False"))
    body = [[r["mesh"], f"{r['views']} ({r['batch']})", "masks only" if r.get("depth") == "False" else
             "masks + depth", _start_label(_start(r)), fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"), fmt(r["ecd"], ".3g"),
             fmt(r["ef1"], ".2f"), fmt(r["sa_lt_10deg_pct"], ".2f"),
             f"{_int(r['non_manifold_edges'])} / {_int(r['non_manifold_vertices'])}", _int(r["faces"])] for r in pick]
    means = []
    for v in views:
        for i in range(len(MASKS_ONLY_STARTS)):
            for depth in ("True", "False"):
                sel = [r for r in pick if int(r["views"]) == v and r.get("depth", "True") == depth and _start(r) == i]
                if len({r["mesh"] for r in sel}) == len(meshes):
                    mean = lambda k: f"{np.mean([float(r[k]) for r in sel]):.3g}"  # noqa: E731
                    means.append([f"mean of {len(meshes)}", str(v), "masks only" if depth == "False" else
                                  "masks + depth", _start_label(i), mean("cd"),
                                  f"{np.mean([float(r['f1']) for r in sel]):.3f}", "-", "-",
                                  f"{np.mean([float(r['sa_lt_10deg_pct']) for r in sel]):.2f}", "-", "-"])
    when = sorted({r["date"] for r in pick if r.get("depth") == "False"})
    lines = [
        title, "",
        "Generated from `docs/results/fit_quality.csv` by `scripts/bench_fit_quality.py --tables` (masks-only "
        f"fits measured {', '.join(when)}; the masks + depth rows: the fits of the same options with depth). "
        "64^3, 1000 iterations, 128^2 images, L_dev 0.5, no SDF loss; `views (batch)`: the rig's views and "
        "those rendered per iteration; `start, mesh.ply`: from the sphere with the mesh as extracted (the "
        "defaults of the earlier fits, `--init sphere --split gamma --keep-slivers`) or from the masks' "
        "voting visual hull with the angle split and needles collapsed (the fit's defaults). Metrics: "
        "[metrics.md](metrics.md) (ECD and EF1 count only on the shapes with enough reference edge points; "
        "spot has 9). A silhouette cannot see a concavity that no view sees through (the visual hull's "
        "limit): without depth, those stay filled; [photogrammetry.md](photogrammetry.md#masks-only) shows "
        "where. A mean is given where every mesh has the row.", "",
        *_table(["mesh", "views (batch)", "images", "start, mesh.ply", "CD", "F1", "ECD", "EF1", "SA<10 %",
                 "non-manifold e / v", "faces"], body + means)]
    return "\n".join(lines)


def masks_only_options_headline(rows, results=RESULTS) -> str:
    """Masks-only fits at 64 views with each batch and L_dev weight
    measured, on the meshes measured with more than one: what the
    masks-only defaults (``config.AUTO``) were chosen from."""
    pick = [r for r in rows if r["mesh"] not in THIN and r["mesh"] not in OPEN
            and all(_same(r[k], v) for k, v in MASKS_ONLY_OPTIONS_FIXED.items())]
    opts = lambda r: (int(r["batch"]), float(r["w_dev"]))  # noqa: E731
    per_mesh = {}
    for r in pick:
        per_mesh.setdefault(r["mesh"], set()).add(opts(r))
    meshes = [m for m in dict.fromkeys(r["mesh"] for r in pick) if len(per_mesh[m]) > 1]
    pick = [r for r in pick if r["mesh"] in meshes]
    title = "## Masks-only options"
    if not pick:
        return (f"{title}\n\nNot measured yet (`scripts/bench_fit_quality.py --options masks-only --sdf-weights 0`, "
                "with `--batch` or `--w-dev`).")
    order = {m: i for i, m in enumerate(meshes)}
    pick.sort(key=lambda r: (opts(r), order[r["mesh"]]))
    body = [[r["mesh"], r["batch"], _g(r["w_dev"]), fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"),
             fmt(r["sa_lt_10deg_pct"], ".2f"), f"{_int(r['non_manifold_edges'])} / {_int(r['non_manifold_vertices'])}",
             _int(r["faces"])] for r in pick]
    # per option set measured on every mesh: the means of CD, F1, SA<10
    mean = {}
    for o in sorted({opts(r) for r in pick}):
        sel = [r for r in pick if opts(r) == o]
        if len({r["mesh"] for r in sel}) == len(meshes):
            mean[o] = {k: np.mean([float(r[k]) for r in sel]) for k in ("cd", "f1", "sa_lt_10deg_pct")}
    means = [[f"mean of {len(meshes)}", str(o[0]), f"{o[1]:g}", f"{m['cd']:.3g}", f"{m['f1']:.3f}",
              f"{m['sa_lt_10deg_pct']:.2f}", "-", "-"] for o, m in mean.items()]
    best = min(mean, key=lambda o: mean[o]["cd"], default=None)
    best_f1 = max(mean, key=lambda o: mean[o]["f1"], default=None)
    when = sorted({r["date"] for r in pick})
    return "\n".join([
        title, "",
        _quality_source(when) + "Masks only (no depth), 64 views, 64^3, 1000 iterations, 128^2 images, no SDF loss, from the sphere (`--init sphere`, the default when they were measured); "
        "`batch`: the views rendered per iteration, `L_dev`: its weight. "
        + (f"The highest mean F1: batch {best_f1[0]}, L_dev {best_f1[1]:g}; the lowest mean CD: batch {best[0]}, "
           f"L_dev {best[1]:g} (block's CD is mostly its pockets, which no silhouette sees). " if best else "")
        + "The masks-only defaults: batch 8 (`config.AUTO`), L_dev 0.5 (the fit's).", "",
        *_table(["mesh", "batch", "L_dev", "CD", "F1", "SA<10 %", "non-manifold e / v", "faces"], body + means)])


# -- thin shapes and thin triangles (scripts/bench_fit_quality.py) -------------------

#: the options of the thin-shape table besides the rig, the images, the SDF loss and L_dev
THIN_FIXED = dict(res="64", iters="1000", image_size="128", depth_loss="norm")


def _thin_options(r):
    return (int(r["views"]), int(r["batch"]), r.get("depth", "True") == "False", float(r["w_sdf"] or 0),
            float(r["w_dev"]), r.get("init") or "sphere", output_label(r) != "as extracted")


def _components(r) -> str:
    a, b = r.get("components"), r.get("components_reference")
    return f"{_int(a)} / {_int(b)}" if a else "-"


def thin_headline(rows, results=RESULTS) -> str:
    """The thin shapes under each option set measured, as extracted and as
    written (the angle split, needles collapsed), beside the means of the
    shared meshes at the same options where all were measured."""
    base = [r for r in rows if all(_same(r[k], v) for k, v in THIN_FIXED.items()) and r["mesh"] not in OPEN]
    thin = [r for r in base if r["mesh"] in THIN]
    title = "## Thin shapes and thin triangles"
    if not thin:
        return f"{title}\n\nNot measured yet (`scripts/bench_fit_quality.py --meshes {' '.join(THIN)}`)."
    shared = sorted({r["mesh"] for r in base if r["mesh"] not in THIN})
    order = {m: i for i, m in enumerate(THIN)}
    thin.sort(key=lambda r: (_thin_options(r), order[r["mesh"]]))

    def label(r):
        return [f"{r['views']} ({r['batch']})", "masks only" if r.get("depth") == "False" else "masks + depth",
                _sdf(r), _g(r["w_dev"]), r.get("init") or "sphere", output_label(r)]

    body = [[r["mesh"]] + label(r) + [fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"), fmt(r["sa_lt_10deg_pct"], ".2f"),
                                      _components(r), fmt(r.get("mask_iou"), ".3f"), _int(r["faces"])] for r in thin]
    means, f1_ratio = [], []
    for o in sorted({_thin_options(r) for r in thin}):
        sel_t = [r for r in thin if _thin_options(r) == o]
        sel_s = [r for r in base if r["mesh"] not in THIN and _thin_options(r) == o]
        rep = sel_t[0]
        for name, sel, n in (("thin", sel_t, len(THIN)), ("shared", sel_s, len(shared))):
            if len({r["mesh"] for r in sel}) == n and n:
                mean = lambda k: np.mean([float(r[k]) for r in sel])  # noqa: E731
                means.append([f"mean of {n} {name}"] + label(rep) + [
                    f"{mean('cd'):.3g}", f"{mean('f1'):.3f}", f"{mean('sa_lt_10deg_pct'):.2f}", "-", "-", "-"])
        if len({r["mesh"] for r in sel_t}) == len(THIN) and len({r["mesh"] for r in sel_s}) == len(shared) and shared:
            ft = np.mean([float(r["f1"]) for r in sel_t])
            fs = np.mean([float(r["f1"]) for r in sel_s])
            lb = label(rep)
            f1_ratio.append(f"{lb[0]} {lb[1]}, SDF loss {lb[2]}, L_dev {lb[3]}, init {lb[4]}, {lb[5]}: "
                            f"{100 * (ft / fs - 1):+.1f} %")
    when = sorted({r["date"] for r in thin})
    lines = [
        title, "",
        _quality_source(when) + "The thin shapes of `mi_flexicubes.sdf.thin_shapes` (parts 2 cells of the 64^3 grid "
        "thick, tilted off its axes: a plate, a sword's blade and crossguard, a cube's wire frame, a ring), "
        "fitted at 64^3, 1000 iterations, 128^2 images; `views (batch)`: the rig and the views per iteration; "
        "`init`: the initial SDF (`hull`, the default: the training masks' visual hull by a vote, a vertex carved "
        "where more than a quarter of the views that see it place it off their mask, and carved in front of "
        "their depth where the fit has depth; or `sphere`); "
        "`mesh.ply`: `as extracted` is the FlexiCubes mesh of the paper's inference split (the larger gamma "
        "product), the fit's default writes it with the `angle` split and its needle edges collapsed "
        "(`mi_flexicubes.slivers`; `--split gamma --keep-slivers` for the other). `components`: the fit's / "
        "the reference's; `mask IoU`: on the training views. The means of the shared meshes are at the same "
        "options, where all were measured. Metrics: [metrics.md](metrics.md).", "",
        *_table(["mesh", "views (batch)", "images", "SDF loss", "L_dev", "init", "mesh.ply", "CD", "F1", "SA<10 %",
                 "components", "mask IoU", "faces"], body + means + [
            ["paper, Table 2, FlexiCubes 64^3", "", "", "yes", "", "", "", f"{PAPER['cd']:.3g}", f"{PAPER['f1']:.2f}",
             f"{PAPER['sa_lt_10deg_pct']:.2f}", "-", "-", "-"]])]
    if f1_ratio:
        lines += ["", "Mean F1 of the thin shapes against the shared meshes' at the same options: "
                  + "; ".join(f1_ratio) + "."]
    floor = {r["mesh"]: r.get("mask_iou_self") for r in read_rows("metric_floor", results)}
    own = [f"{m} {float(floor[m]):.3f}" for m in THIN if floor.get(m)]
    if own:
        lines += ["", "The mask IoU of each thin reference itself, rendered again at 8 views "
                  "([results/metric_floor.md](results/metric_floor.md)), the score of a perfect fit: "
                  + ", ".join(own) + ": on a part about 3 pixels wide most pixels lie on its rim, where a "
                  "coverage near one half flips between two renders."]
    return "\n".join(lines)


# -- open references (scripts/bench_fit_quality.py) -------------------------------------


def open_headline(rows, results=RESULTS) -> str:
    """The open shapes (``_bench_meshes.OPEN``) under each option set
    measured: how much of the fit lies far from the reference (the inside
    its openings show, filled), beside CD, F1 and the rest."""
    sel = [r for r in rows if r["mesh"] in OPEN and all(_same(r[k], v) for k, v in THIN_FIXED.items())]
    title = "## Open references"
    if not sel:
        return f"{title}\n\nNot measured yet (`scripts/bench_fit_quality.py --meshes {' '.join(OPEN)}`)."
    order = {m: i for i, m in enumerate(OPEN)}
    sel.sort(key=lambda r: (order[r["mesh"]], _thin_options(r)))
    body = [[r["mesh"], f"{r['views']} ({r['batch']})", "masks only" if r.get("depth") == "False" else
             "masks + depth", _sdf(r), _g(r["w_dev"]), r.get("init") or "sphere", output_label(r),
             fmt(r.get("far_pct"), ".1f"), fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"), fmt(r["sa_lt_10deg_pct"], ".2f"),
             _components(r), fmt(r.get("mask_iou"), ".3f"), _int(r["faces"])] for r in sel]
    when = sorted({r["date"] for r in sel})
    return "\n".join([
        title, "",
        _quality_source(when) + "Open references, as a scan with holes: `open_spot` (Spot with two discs of its "
        "surface cut away, on its flank and under its belly) and `open_shell` (Spot with everything below its "
        "belly cut away: the legs gone, the inside seen from below). The fit is closed, so it must close the "
        "openings somewhere; `far %`: the share of the fit's area more than 0.01 from the reference (a filled "
        "inside). `init`: `hull` (the default: the training masks' voting visual hull carved in front "
        "of the depth) or `sphere`. `SDF loss`: off, or the shell of 3/4 of a cell on each side of the open reference "
        "(`--w-sdf`). 64^3, 1000 iterations, 128^2 images. Columns as in the thin-shape table; metrics: "
        "[metrics.md](metrics.md).", "",
        *_table(["mesh", "views (batch)", "images", "SDF loss", "L_dev", "init", "mesh.ply", "far %", "CD", "F1",
                 "SA<10 %",
                 "components", "mask IoU", "faces"], body)])


# -- colour (scripts/bench_color.py) --------------------------------------------------



def _color_cells(r) -> list:
    return [r["mesh"], "yes" if r["color"] == "True" else "no", fmt(r["cd"], ".3g"), fmt(r["f1"], ".3f"),
            fmt(r["sa_lt_10deg_pct"], ".2f"), f"{_int(r['non_manifold_edges'])} / {_int(r['non_manifold_vertices'])}",
            _int(r["components"]), fmt(r["mask_iou"], ".3f"), fmt(r["heldout_mask_iou"], ".3f"),
            fmt(r["psnr"], ".2f"), fmt(r["heldout_psnr"], ".2f"), fmt(r["seconds"], ".0f")]


COLOR_HEADER = ["mesh", "RGB loss", "CD", "F1", "SA<10 %", "non-manifold e / v", "components", "mask IoU",
                "held-out IoU", "PSNR", "held-out PSNR", "seconds"]


def _color_text(rows) -> str:
    r = rows[0]
    return (f"{r['res']}^3, {r['iters']} iterations, {r['views']} views (every {r['holdout']}th held out: "
            f"trained on the others, {r['batch']} per iteration), {r['image_size']}^2, masks only (no depth) with "
            "and without the RGB loss (`--color`). The references: the shared meshes with a smooth colour "
            "painted on (`scripts/bench_color.py`: a sine of the position per channel), rendered diffuse under "
            "the white constant environment; PSNR on sRGB images, the whole image (the object on white), "
            "rendered at 64 samples per pixel. `mask IoU` and `PSNR` on the training views, `held-out` on "
            "the others. Without the RGB loss the colour is not fitted, so its PSNR is not measured.")


def color_table(rows) -> str:
    lines = ["# Colour fitted with the shape", "",
             "Generated from `fit_color.csv` by `scripts/bench_color.py --tables`; do not edit by hand.", ""]
    if not rows:
        return "\n".join(lines + ["Not measured yet (`scripts/bench_color.py --runs RUNS`)."]) + "\n"
    lines += [_color_text(rows), "", *_table(["date"] + COLOR_HEADER, [[r["date"]] + _color_cells(r) for r in rows])]
    return "\n".join(lines) + "\n"


def color_headline(rows, results=RESULTS) -> str:
    title = "## Colour: held-out PSNR and the geometry with and without the RGB loss"
    if not rows:
        return f"{title}\n\nNot measured yet (`scripts/bench_color.py --runs RUNS`)."
    when = sorted({r["date"] for r in rows})
    return "\n".join([title, "", "Generated from `docs/results/fit_color.csv` by `scripts/bench_color.py --tables` "
                      f"(measured {', '.join(when)}). " + _color_text(rows), "",
                      *_table(COLOR_HEADER, [_color_cells(r) for r in rows])])


#: kind -> (docs/results/<kind>.md generator or None, [(benchmarks.md section, generator)])
TABLES = {
    "fit_timing": (None, [("fit-timing", timing_headline)]),
    "fit_quality": (quality_table, [("fit-quality", quality_headline), ("fit-masks-only", masks_only_headline),
                                    ("fit-masks-only-options", masks_only_options_headline),
                                    ("fit-thin", thin_headline), ("fit-open", open_headline)]),
    "metric_floor": (floor_table, []),
    "edge_seeds": (seeds_table, []),
    "edge_sites": (sites_table, []),
    "plugin": (None, [("plugin", plugin_headline)]),
    "extract": (None, [("extract", extract_headline)]),
    "extract_phases": (extract_phases_table, []),
    "octree": (None, [("octree", octree_section)]),
    "untangle": (None, [("tets-untangle", untangle_section)]),
    "kaolin_tets": (None, [("tets", kaolin_tets_section)]),
    "fit_imperfect": (imperfect_table, [("fit-imperfect", imperfect_headline)]),
    "fit_color": (color_table, [("fit-color", color_headline)]),
}


def tables_only(args, script: str) -> bool:
    """With ``--tables``: regenerate ``script``'s tables from its CSVs (no
    measuring), say which files were written, and return True."""
    if not args.tables:
        return False
    for p in write_tables(KINDS[script], args.results, args.doc):
        print("wrote", p)
    return True


def write_tables(kinds, results=RESULTS, doc=DOC) -> list[str]:
    """Regenerate the markdown of ``kinds`` from their CSVs in ``results``;
    returns the paths written."""
    written = []
    for kind in kinds:
        rows = read_rows(kind, results)
        full, sections = TABLES[kind]
        if full is not None:
            path = os.path.join(results, kind + ".md")
            with open(path + ".tmp", "w") as fh:
                fh.write(full(rows))
            os.replace(path + ".tmp", path)
            written.append(path)
        for name, gen in sections:
            write_section(name, gen(rows, results), doc)
            written.append(f"{doc} ({name})")
    return written
