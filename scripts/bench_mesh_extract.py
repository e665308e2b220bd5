#!/usr/bin/env python
"""Benchmark ``extract --mesh``: a mesh's signed distance on a grid
(:func:`mi_flexicubes.mesh_grid.grid_sdf`) extracted with FlexiCubes, beside
scikit-image's marching cubes on the same samples.

For each reference mesh of ../shared/meshes (the bundled Spot where that
folder is absent) and each resolution (smaller first): the time to sample
the SDF, the FlexiCubes extraction time, the marching-cubes time, and for
both meshes CD, F1, ECD, EF1 against the input (``mesh_metrics``, its
protocol frame: the input's bounding-box diagonal is 1), SA<10 and whether
the output is watertight. Each (mesh, resolution) runs in its own process
with a time limit; docs/results/mesh_extract.csv and the table generated
from it (``--tables``: from the CSV alone) are rewritten after every row,
so an interrupted run keeps what it measured.

    .venv/bin/python scripts/bench_mesh_extract.py [--res 64 128 256] [--meshes spot block ...]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
MESHES = ["spot", "bob_tri", "block", "featuretype", "koala"]
COLUMNS = ["date", "mesh", "faces_in", "res", "method", "sdf_s", "extract_s", "faces", "watertight", "cd", "f1", "ecd",
           "ef1", "sa_lt_10deg_pct", "note"]


def worker(name, res):
    import numpy as np
    import trimesh

    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    from skimage.measure import marching_cubes

    from _bench_meshes import mesh_path
    from mi_flexicubes import mesh_grid
    from mi_flexicubes.metrics import mesh_metrics

    tm = trimesh.load(mesh_path(name), process=False, force="mesh")
    t0 = time.perf_counter()
    prepared = mesh_grid.prepare_mesh(tm.vertices, tm.faces)
    sdf, bbox, info = mesh_grid.grid_sdf(None, None, res, prepared=prepared)
    t_sdf = time.perf_counter() - t0
    v_ref, f_ref = prepared[0], prepared[1]
    fc = mf.FlexiCubes(res, bbox=bbox)
    fc.extract(sdf).numpy()  # warm-up (kernel compilation)
    t0 = time.perf_counter()
    m = fc.extract(sdf)
    v, f = m.numpy()
    t_fc = time.perf_counter() - t0
    n = res + 1
    vol = sdf.reshape(n, n, n).transpose(2, 1, 0)  # [x, y, z]
    h = (bbox[1][0] - bbox[0][0]) / res
    t0 = time.perf_counter()
    mv, mfaces, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h))
    t_mc = time.perf_counter() - t0
    mv = mv + np.asarray(bbox[0])
    rows = []
    for method, (vv, ff, te) in (("flexicubes", (v, f, t_fc)), ("skimage_mc", (mv, mfaces, t_mc))):
        t = trimesh.Trimesh(vertices=vv, faces=ff, process=False)
        t.merge_vertices()
        mm = mesh_metrics(vv, ff, v_ref, f_ref) if len(ff) else {}
        rows.append(dict(mesh=name, faces_in=len(f_ref), res=res, method=method, sdf_s=round(t_sdf, 2),
                         extract_s=round(te, 3), faces=len(ff), watertight=bool(t.is_watertight),
                         cd=mm.get("cd"), f1=mm.get("f1"), ecd=mm.get("ecd"), ef1=mm.get("ef1"),
                         sa_lt_10deg_pct=mm.get("sa_lt_10deg_pct"),
                         note="; ".join(info["mesh"]["repaired"])))
    print("RESULT " + json.dumps(rows))


def run_worker(name, res, timeout):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", name, str(res)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"skipped: over {timeout} s"
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
    return f"failed: exit {p.returncode}: {tail[0][:100]}"


def _fmt(x, digits):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) < 1e-2 and x != 0 else f"{x:.{digits}f}" if digits <= 3 else f"{x:.3g}"
    return str(x)


#: the CSV's typed columns (the others are text)
INTS, FLOATS = ("faces_in", "res", "faces"), ("sdf_s", "extract_s", "cd", "f1", "ecd", "ef1", "sa_lt_10deg_pct")


def read_rows(path):
    """The rows of the CSV at ``path``, typed as the measurement wrote them."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k in INTS + FLOATS:
            r[k] = None if r[k] == "" else int(r[k]) if k in INTS else float(r[k])
        r["watertight"] = r["watertight"] == "True"
    return rows


def write_csv(rows, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in COLUMNS})
    os.replace(path + ".tmp", path)


def write_table(rows, doc):
    """The "mesh-extract" section of ``doc`` from the rows alone (a row
    without a method is a (mesh, resolution) not measured, its reason in
    ``note``)."""
    from _bench_doc import write_section

    missing = [f"{r['mesh']} at {r['res']}^3 ({r['note']})" for r in rows if not r["method"]]
    rows = [r for r in rows if r["method"]]
    meshes = sorted({r["mesh"] for r in rows})
    source = ("Meshes: `../shared/meshes` (see its MANIFEST.md)." if meshes != ["spot"] else
              "Mesh: spot only (the bundled one where `../shared/meshes` is absent).")
    when = ", ".join(sorted({r["date"] for r in rows})) or "-"
    lines = [
        "## Mesh extraction (`extract --mesh`)",
        "",
        f"Generated from `docs/results/mesh_extract.csv` by `scripts/bench_mesh_extract.py --tables` (measured "
        f"{when}); do not edit by hand. " + source,
        "",
        "Each input mesh's signed distance sampled on a `res`^3 grid fitted around it (two empty cells of "
        "margin; `mi_flexicubes.mesh_grid.grid_sdf`: exact closest-point distances within 1.5 cells of the "
        "surface, generalised-winding-number sign), then extracted by FlexiCubes (inference, no QEF) and by "
        "scikit-image's `marching_cubes` on the same samples. `sdf (s)`: sampling the field (shared by both); "
        "`extract (s)`: the extraction alone (FlexiCubes after one warm-up run). Metrics against the input "
        "mesh as defined in [metrics.md](metrics.md) (its frame: the input's bounding-box diagonal is 1). "
        "2 cores shared with other jobs: times are indicative.",
        "",
        "| mesh | input faces | res | method | sdf (s) | extract (s) | faces | watertight | CD | F1 | ECD | EF1 |"
        " SA<10 % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['mesh']} | {r['faces_in']} | {r['res']}^3 | {r['method']} | {r['sdf_s']:.2f} | "
                     f"{r['extract_s']:.3f} | {r['faces']} | {'yes' if r['watertight'] else 'NO'} | "
                     f"{_fmt(r['cd'], 6)} | {_fmt(r['f1'], 3)} | {_fmt(r['ecd'], 6)} | {_fmt(r['ef1'], 3)} | "
                     f"{_fmt(r['sa_lt_10deg_pct'], 1)} |")
    notes = sorted({f"{r['mesh']}: {r['note']}" for r in rows if r.get("note")})
    if notes:
        lines += ["", "Repairs reported for the inputs: " + "; ".join(notes) + "."]
    if missing:
        lines += ["", "Not measured: " + "; ".join(missing) + "."]
    write_section("mesh-extract", "\n".join(lines), doc)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--meshes", nargs="+", default=None)
    ap.add_argument("--timeout", type=int, default=300, help="seconds per (mesh, resolution)")
    from _bench_runs import add_output_options

    add_output_options(ap)
    ap.add_argument("--worker", nargs=2, metavar=("MESH", "RES"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.worker[0], int(a.worker[1]))
        return 0
    path = os.path.join(a.results, "mesh_extract.csv")
    if a.tables:
        write_table(read_rows(path), a.doc)
        print(f"wrote {a.doc} (mesh-extract)")
        return 0
    from _bench_meshes import SHARED

    if os.path.isdir(SHARED):
        names = a.meshes or MESHES
    else:
        names = ["spot"]
        print(f"{SHARED} not found (the shared benchmark meshes): measuring the bundled spot.obj only", flush=True)
    rows, day = [], time.strftime("%Y-%m-%d")
    for res in sorted(a.res):
        for name in names:
            r = run_worker(name, res, a.timeout)
            rows.extend([dict(date=day, mesh=name, res=res, method="", note=r)] if isinstance(r, str)
                        else [dict(x, date=day) for x in r])
            print(f"{name} {res}: {json.dumps(r)}", flush=True)
            write_csv(rows, path)
            write_table(rows, a.doc)
    print(f"wrote {a.doc} and {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
