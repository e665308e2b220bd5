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
Writes the tables to docs/benchmarks.md.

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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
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


def fmt(r, key="median_s", digits=3):
    if r is None:
        return "-"
    if "error" in r:
        return r["error"]
    return f"{r[key]:.{digits}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[64, 128, 256, 384])
    ap.add_argument("--shapes", nargs="+", default=["sphere", "cube"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--timeout", type=int, default=900)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "benchmarks.md"))
    ap.add_argument("--worker", nargs=4, metavar=("METHOD", "RES", "SHAPE", "REPEATS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.worker[0], int(a.worker[1]), a.worker[2], int(a.worker[3]))
        return 0
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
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
    lines = [
        "# Benchmarks",
        "",
        "## Extraction",
        "",
        "Written by `scripts/bench_extract.py` (" + time.strftime("%Y-%m-%d") + "); do not edit by hand.",
        "",
        f"Machine: {info}. Variant `llvm_ad_rgb` (CPU).",
        "",
        "Each number is the median of "
        f"{a.repeats} runs after one warm-up run (which compiles the kernels), each measurement in its own "
        "process, all in one run of the script. `extract` and `train` include evaluating every output "
        "(and every gradient). `train` uses random alpha, beta, gamma and deformation and "
        "`loss = sum |v|^2 + mean(L_dev)`; its parameters persist and their gradients are cleared after each "
        "step, as in an optimisation loop (all five gradients are dense: 1.7 GB at 256^3). Peak memory is the growth of the process's peak RSS during the "
        "measurement (the SDF grid and, for `train`, the input arrays are allocated before it).",
        "",
        "| res | SDF | faces | grid (s) | extract (s) | skimage MC (s) | extract / MC | train fwd+bwd (s) |"
        " peak MB extract | peak MB MC | peak MB train |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for res in a.res:
        for shape in a.shapes:
            g, i, s, t = (results[(res, shape, m)] for m in ("grid", "infer", "skimage", "train"))
            ratio = f"{i['median_s'] / s['median_s']:.2f}" if "error" not in i and "error" not in s else "-"
            lines.append(
                f"| {res}^3 | {shape} | {i.get('faces', '-')} | {fmt(g, digits=4)} | {fmt(i)} | {fmt(s)} | {ratio} | "
                f"{fmt(t)} | {fmt(i, 'peak_extra_mb', 0)} | {fmt(s, 'peak_extra_mb', 0)} | "
                f"{fmt(t, 'peak_extra_mb', 0)} |")
    lines += [
        "",
        "Targets: grid construction <= 0.1 s at 256^3; extraction at 256^3 within 1.5x of scikit-image's "
        "marching cubes; training forward + backward at 256^3 under 0.5 s. For reference, the PyTorch "
        "implementation in kaolin was reported on this kind of machine at about 50 s for grid construction at "
        "128^3 and about 8 s and 4 GB for training forward + backward at 256^3 (not measured by this script: "
        "torch is not a dependency).",
        "",
        "## Where the time goes",
        "",
        "Phase times of one extraction (the device is synchronised between phases, so the sum is a little "
        "above the totals above). `dense` is the only pass over all cubes (8 SDF gathers per cube, the "
        "configuration, one `compress`); `surface` (ambiguity check and the cube map), `vertices` (dual "
        "vertices, L_dev) and `quads` (quads and triangles) work on surface cubes only.",
        "",
        "| res | SDF | cubes | surface cubes | dual vertices | quads | mode | dense (s) | surface (s) |"
        " vertices (s) | quads (s) | dense share |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for res in a.res:
        for shape in a.shapes:
            r = results[(res, shape, "split")]
            if "error" in r:
                lines.append(f"| {res}^3 | {shape} | {res ** 3} | {r['error']} |  |  |  |  |  |  |  |  |")
                continue
            for mode in ("infer", "train"):
                ph = r[f"{mode}_phases"]
                tot = sum(ph.values())
                lines.append(
                    f"| {res}^3 | {shape} | {res ** 3} | {r['surface_cubes']} | {r['dual_vertices']} | "
                    f"{r['quads']} | {mode} forward | {ph.get('dense', 0):.4f} | {ph.get('surface', 0):.4f} | "
                    f"{ph.get('vertices', 0):.4f} | {ph.get('quads', 0):.4f} | {ph.get('dense', 0) / tot:.0%} |")
    from _bench_doc import write_section

    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    write_section("extract", "\n".join(lines[2:]), a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
