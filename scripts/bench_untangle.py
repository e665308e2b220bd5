#!/usr/bin/env python
"""Benchmark FlexiCubesTetMesh.untangle(): how many deformed tets it repairs.

Families of fields (12 each, as in tests/test_manifold.py: unions of spheres,
uniform and binary random signs), extracted with tetmesh=True under random
deformation (normal, standard deviation `sd`, before the tanh that bounds it
to half a cell), some with random alpha/beta/gamma in training mode; and the
final parameters of a short reconstruction of the bundled spot.obj. For each:
tets, inverted tets as extracted, after moving vertices alone (smoothing
and placement: `untangle(flips=False, steiner=False)`) and after the full
repair, Steiner
points added, how many of the remaining inverted tets lie within 0.3 cells
of a self-intersection of the extracted surface (where no positive tet mesh
bounded by it exists), the longest tet edge and the seconds untangle() took.
Conformity (boundary = surface, no face in three tets, total volume) is
checked on every mesh. Writes rows of docs/results/untangle.csv and the
`tets-untangle` section of docs/benchmarks.md generated from it
(``--tables``: from the CSV alone).

    .venv/bin/python scripts/bench_untangle.py
"""

import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_tets import near_self_intersection  # noqa: E402


def measure(meshes, cell):
    from mi_flexicubes.tetmesh import tet_mesh_stats

    def tet_stats(tm, cell):
        return tet_mesh_stats(*tm.numpy(), *tm.surface.numpy(), cell)

    acc = dict(n=0, before=0, smooth=0, after=0, steiner=0, near=0, edge=0.0, seconds=0.0)
    for tm in meshes:
        if tm.num_tets == 0:
            continue
        st0 = tet_stats(tm, cell)
        acc["before"] += int(np.sum(st0["vol"] <= 0))
        acc["smooth"] += tm.untangle(flips=False, steiner=False).num_inverted
        t = time.perf_counter()
        tu = tm.untangle()
        acc["seconds"] += time.perf_counter() - t
        st = tet_stats(tu, cell)
        assert st["extra_boundary"] == 0 and st["missing_surface"] == 0 and st["overfull_faces"] == 0
        assert abs(st["volume"] / st0["volume"] - 1) < 1e-5
        bad = np.nonzero(st["vol"] <= 0)[0]
        acc["n"] += st["n"]
        acc["after"] += len(bad)
        acc["steiner"] += tu.num_vertices - tm.num_vertices
        acc["near"] += near_self_intersection(tu, bad, cell)
        acc["edge"] = max(acc["edge"], st["max_edge_cells"])
    return acc


def random_field(res, seed, kind):
    """``(resolution, flat SDF)``: uniform or binary random values, or a union
    of random spheres in grid units, positive on the box boundary."""
    r = (res,) * 3 if isinstance(res, int) else tuple(res)
    n = tuple(x + 1 for x in r[::-1])  # (nz, ny, nx): C order is x fastest
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        s = rng.uniform(-1, 1, n)
    elif kind == "binary":
        s = rng.choice([-1.0, 1.0], n)
    else:
        z, y, x = np.meshgrid(*[np.arange(k) for k in n], indexing="ij")
        s = np.full(n, np.inf)
        for _ in range(rng.integers(1, 5)):
            c = rng.uniform(0, 1, 3) * np.array(n[::-1])
            s = np.minimum(s, np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - rng.uniform(0.5, 3))
    s[0], s[-1], s[:, 0], s[:, -1], s[:, :, 0], s[:, :, -1] = 1, 1, 1, 1, 1, 1
    return r, s.astype(np.float32).ravel()


def field_meshes(kind, res, sd, training, weighted, seeds=12):
    import mitsuba as mi

    import mi_flexicubes as mf

    for seed in range(seeds):
        r, s = random_field(res, seed, kind)
        fc = mf.FlexiCubes(r)
        rng = np.random.default_rng(seed)
        kw = dict(deform=mi.Float(rng.normal(0, sd, 3 * fc.n_vertices).astype(np.float32)))
        if weighted:
            kw.update(alpha=rng.normal(0, 1, fc.n_cubes * 8).astype(np.float32),
                      beta=rng.normal(0, 1, fc.n_cubes * 12).astype(np.float32),
                      gamma=rng.normal(0, 1, fc.n_cubes).astype(np.float32))
        yield fc.extract(s, tetmesh=True, training=training, untangle=False, **kw)


def reconstruction_meshes(res=48, iters=300):
    import mi_flexicubes as mf
    from mi_flexicubes import resources
    from mi_flexicubes.fit import FitConfig, fit

    out = os.path.join(tempfile.mkdtemp(), "run")
    fit(resources.demo_mesh(), out,
        FitConfig(res=res, iters=iters, views=8, image_size=128), progress=False)
    c = np.load(os.path.join(out, "checkpoint.npz"))
    fc = mf.FlexiCubes(res)
    for training in (False, True):
        yield fc.extract(c["p_sdf"], alpha=c["p_alpha"], beta=c["p_beta"], gamma=c["p_gamma"],
                         deform=c["p_deform"], tetmesh=True, training=training, untangle=False)


def main():
    import argparse

    from _bench_results import KINDS, store, tables_only, write_tables
    from _bench_runs import add_output_options

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the first field case, no fit (a check)")
    add_output_options(ap)
    args = ap.parse_args()
    if tables_only(args, "bench_untangle"):
        return 0
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    from _bench_doc import machine_info

    cases = [
        ("spheres 16^3", "spheres", 16, 0.3, False, False),
        ("spheres 16^3", "spheres", 16, 0.6, False, False),
        ("spheres 16^3", "spheres", 16, 1.0, False, False),
        ("spheres 16^3", "spheres", 16, 1.0, True, False),
        ("spheres 16^3, random weights", "spheres", 16, 1.0, True, True),
        ("uniform 12^3", "uniform", 12, 0.6, False, False),
        ("binary 12^3", "binary", 12, 0.6, True, False),
    ]
    if args.quick:
        cases = cases[:1]
    rows = []
    for name, kind, res, sd, training, weighted in cases:
        a = measure(field_meshes(kind, res, sd, training, weighted), 1.0 / res * 2)
        rows.append((name, f"{sd}", "training" if training else "inference", a))
        print(rows[-1], flush=True)
    if not args.quick:
        a = measure(reconstruction_meshes(), 2.0 / 48)
        rows.append(("spot.obj fit, 48^3, 300 iterations (both modes)", "optimised", "both", a))
        print(rows[-1], flush=True)
    day, machine = time.strftime("%Y-%m-%d"), machine_info()
    store("untangle", [dict(date=day, machine=machine, fields=n, sd=sd, mode=mode, tets=a["n"], inverted=a["before"],
                            vertices_moved=a["smooth"], after_untangle=a["after"], at_self_intersection=a["near"],
                            steiner_points=a["steiner"], longest_edge_cells=a["edge"], untangle_s=a["seconds"])
                       for n, sd, mode, a in rows], ["date", "fields", "sd", "mode"], args.results)
    for p in write_tables(KINDS["bench_untangle"], args.results, args.doc):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
