#!/usr/bin/env python
"""Benchmark FlexiCubes extraction against scikit-image's marching cubes.

For each resolution and each of two sampled SDFs (a sphere and the rotated
cube), measures side by side in one run:

* grid construction (``FlexiCubes(R)`` and its ``grid_vertices``);
* inference extraction (``extract(sdf)``, evaluated);
* training forward + backward: random alpha, beta, gamma and deformation,
  ``loss = sum |v|^2 + mean(L_dev)``, ``dr.backward``, all gradients evaluated;
* ``skimage.measure.marching_cubes`` on the same grid;
* how inference and training forward time split between the dense pass over
  all cubes and the work on surface cubes.

Each measurement runs in its own process (so its peak memory is its own),
warms up once (kernel compilation), then reports the median of ``--repeats``.
Writes rows of docs/results/extract.csv and extract_phases.csv, and the
tables generated from them (the "extract" section of docs/benchmarks.md,
docs/results/extract_phases.md; ``--tables``: from the CSVs alone).

    .venv/bin/python scripts/bench_extract.py [--res 64 128 256 384] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

METHODS = ["grid", "infer", "skimage", "train", "split"]


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(method, res, shape, repeats):
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from mi_flexicubes import sdf as sdfs
    from mi_flexicubes.extract import extract_surface

    f, _ = sdfs.get(shape)
    fc = mf.FlexiCubes(res)
    sdf = f(fc.grid_vertices)
    dr.eval(sdf)
    sdf_np = None
    if method == "skimage":
        sdf_np = sdf.numpy().reshape(fc.grid.vertex_shape[::-1]).transpose(2, 1, 0)  # [x, y, z]
    fc._grid_vertices = None
    out = {}

    def run_grid():
        g = mf.FlexiCubes(res)
        dr.eval(g.grid_vertices)
        dr.sync_thread()

    def run_infer():
        m = fc.extract(sdf)
        dr.eval(m.vertices, m.faces)
        dr.sync_thread()
        out["faces"] = m.num_faces

    def run_skimage():
        from skimage.measure import marching_cubes

        _, faces, _, _ = marching_cubes(sdf_np, 0.0)
        out["faces"] = len(faces)

    train_in = {}
    if method in ("train", "split"):
        def rnd(n, seed):
            r = mi.PCG32(size=n, initstate=seed)
            return (r.next_float32() - 0.5) * 0.4
        train_in = dict(alpha=rnd(fc.n_cubes * 8, 1), beta=rnd(fc.n_cubes * 12, 2),
                        gamma=rnd(fc.n_cubes, 3), deform=rnd(fc.n_vertices * 3, 4))
        dr.eval(*train_in.values())

    s_train = mi.Float(sdf)
    if method == "train":
        # parameters persist and their gradients are cleared each step, as in
        # an optimisation loop
        for v in list(train_in.values()) + [s_train]:
            dr.enable_grad(v)

    def run_train():
        x = train_in
        m = fc.extract(s_train, training=True, **x)
        loss = dr.sum(dr.squared_norm(m.vertices)) + dr.mean(m.l_dev)
        dr.backward(loss)
        dr.eval(dr.grad(s_train), *[dr.grad(v) for v in x.values()])
        dr.sync_thread()
        for v in list(x.values()) + [s_train]:
            dr.clear_grad(v)
        out["faces"] = m.num_faces

    def run_split():
        inp = dict(sdf=sdf, alpha=None, beta=None, gamma=None, deform=None, features=None,
                   n_features=0, weight_scale=0.99)
        t_inf, t_tr = {}, {}
        extract_surface(fc.grid, inp, timings=t_inf)
        extract_surface(fc.grid, dict(inp, **train_in), training=True, timings=t_tr)
        return t_inf, t_tr

    fn = dict(grid=run_grid, infer=run_infer, skimage=run_skimage, train=run_train, split=run_split)[method]
    base_rss = _rss_mb()
    t0 = time.perf_counter()
    first = fn()
    out["first_s"] = time.perf_counter() - t0
    times, splits = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = fn()
        times.append(time.perf_counter() - t0)
        if method == "split":
            splits.append(r)
    out["median_s"] = statistics.median(times)
    out["min_s"] = min(times)
    out["peak_extra_mb"] = max(_rss_mb() - base_rss, 0.0)
    out["peak_rss_mb"] = _rss_mb()
    if method == "split":
        out["infer_phases"] = {k: statistics.median(s[0][k] for s in splits) for k in splits[0][0]}
        out["train_phases"] = {k: statistics.median(s[1][k] for s in splits) for k in splits[0][1]}
        stats = {}
        extract_surface(fc.grid, dict(sdf=sdf, alpha=None, beta=None, gamma=None, deform=None,
                                      features=None, n_features=0, weight_scale=0.99), stats=stats)
        out.update(stats)
    del first
    print("RESULT " + json.dumps(out))


def run_worker(method, res, shape, repeats, timeout):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", method, str(res), shape, str(repeats)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s"}
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
    return {"error": f"exit {p.returncode}: {tail[0][:120]}" + (" (out of memory?)" if p.returncode in (-9, 137) else "")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[64, 128, 256, 384])
    ap.add_argument("--shapes", nargs="+", default=["sphere", "cube"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--timeout", type=int, default=900)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _bench_runs import add_output_options

    add_output_options(ap)
    ap.add_argument("--worker", nargs=4, metavar=("METHOD", "RES", "SHAPE", "REPEATS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.worker[0], int(a.worker[1]), a.worker[2], int(a.worker[3]))
        return 0
    if a.tables:
        from _bench_results import KINDS, write_tables

        for p in write_tables(KINDS["bench_extract"], a.results, a.doc):
            print("wrote", p)
        return 0
    from _bench_doc import machine_info

    info = machine_info()
    print(info, flush=True)
    results = {}
    for res in a.res:
        for shape in a.shapes:
            for method in METHODS:
                r = run_worker(method, res, shape, a.repeats, a.timeout)
                results[(res, shape, method)] = r
                print(f"{res:4d} {shape:7s} {method:8s} {json.dumps(r)}", flush=True)
    from _bench_results import KINDS, store, write_tables

    day = time.strftime("%Y-%m-%d")
    rows, phases = [], []
    for res in a.res:
        for shape in a.shapes:
            g, i, s, t = (results[(res, shape, m)] for m in ("grid", "infer", "skimage", "train"))
            errors = "; ".join(f"{m}: {r['error']}" for m, r in zip(("grid", "extract", "MC", "train"), (g, i, s, t))
                               if "error" in r)
            ok = lambda r, k: None if "error" in r else r[k]  # noqa: E731
            rows.append(dict(date=day, machine=info, repeats=a.repeats, res=res, shape=shape, faces=i.get("faces"),
                             grid_s=ok(g, "median_s"), extract_s=ok(i, "median_s"), mc_s=ok(s, "median_s"),
                             extract_over_mc=(i["median_s"] / s["median_s"] if "error" not in i and "error" not in s
                                              else None),
                             train_s=ok(t, "median_s"), peak_mb_extract=ok(i, "peak_extra_mb"),
                             peak_mb_mc=ok(s, "peak_extra_mb"), peak_mb_train=ok(t, "peak_extra_mb"), error=errors))
            r = results[(res, shape, "split")]
            if "error" in r:
                phases.append(dict(date=day, res=res, shape=shape, cubes=res ** 3, error=r["error"]))
                continue
            for mode in ("infer", "train"):
                ph = r[f"{mode}_phases"]
                phases.append(dict(date=day, res=res, shape=shape, cubes=res ** 3, surface_cubes=r["surface_cubes"],
                                   dual_vertices=r["dual_vertices"], quads=r["quads"], mode=mode,
                                   dense_s=ph.get("dense", 0), surface_s=ph.get("surface", 0),
                                   vertices_s=ph.get("vertices", 0), quads_s=ph.get("quads", 0),
                                   dense_share=ph.get("dense", 0) / sum(ph.values())))
    store("extract", rows, ["date", "res", "shape"], a.results)
    store("extract_phases", phases, ["date", "res", "shape", "mode"], a.results)
    for p in write_tables(KINDS["bench_extract"], a.results, a.doc):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
