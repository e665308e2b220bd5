"""The plugin in a Mitsuba user's own loop: what one iteration and one
``params.update()`` cost: rows of docs/results/plugin.csv, and the section
``plugin`` of docs/benchmarks.md generated from it (``--tables``: from the
CSV alone).

* ``params.update()`` after an Adam step: the extraction (training split),
  writing the mesh and the scene's BVH rebuild, at several resolutions;
* one iteration of the tutorial loop (update, ``mi.render`` per view with
  ``dr.backward`` each, Adam step) with ``prb_projective``'s defaults and
  with the mask settings of :func:`mi_flexicubes.render.mask_integrator`.

Run: ``.venv/bin/python scripts/bench_plugin.py`` (a few minutes).
"""

import argparse
import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_results import KINDS, store, tables_only, write_tables  # noqa: E402
from _bench_runs import add_output_options  # noqa: E402


def _scene(res, size, views, integrator, shaded=False):
    import mitsuba as mi

    from mi_flexicubes import render as R

    make = R.shaded_scene_dict if shaded else R.mask_scene_dict
    d = make({"type": "flexicubes", "resolution": res}, R.fibonacci_views(views, 3.2), size, 40.0)
    d["integrator"] = integrator
    scene = mi.load_dict(d)
    params = mi.traverse(scene)
    opt = mi.ad.Adam(lr=0.01)
    for k in ("sdf", "deform", "alpha", "beta", "gamma"):
        opt[f"object.{k}"] = params[f"object.{k}"]
    params.update(opt)
    return scene, params, opt


def loop_seconds(res, size, views, integrator, iters=4, warm=2, shaded=False, summed=False):
    import drjit as dr
    import mitsuba as mi

    scene, params, opt = _scene(res, size, views, integrator, shaded)
    ts = []
    for it in range(warm + iters):
        t = time.perf_counter()
        total = mi.Float(0.0)
        for i in range(views):
            img = mi.render(scene, params, sensor=i, spp=4, seed=it * views + i)
            if summed:
                total = total + dr.mean(dr.abs(img - 0.5)).array
            else:
                dr.backward(dr.mean(dr.abs(img - 0.5)))
        if summed:
            dr.backward(total)
        opt.step()
        params.update(opt)
        dr.sync_thread()
        if it >= warm:
            ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def update_seconds(res, iters=5):
    import drjit as dr

    scene, params, opt = _scene(res, 64, 1, {"type": "prb_projective"})
    ts = []
    for it in range(iters + 2):
        opt["object.sdf"] = opt["object.sdf"] + 1e-4
        dr.eval(opt["object.sdf"])
        t = time.perf_counter()
        params.update(opt)
        dr.sync_thread()
        if it >= 2:
            ts.append(time.perf_counter() - t)
    return statistics.median(ts), scene.shapes()[0].adapter.vertex_count


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the 16^3 loops and a 32^3 update (a check)")
    add_output_options(ap)
    a = ap.parse_args()
    if tables_only(a, "bench_plugin"):
        return 0
    import drjit as dr
    import mitsuba as mi

    import mi_flexicubes as mf
    from mi_flexicubes.render import mask_integrator, shaded_integrator

    variant = mf.select_variant(os.environ.get("MI_FLEXICUBES_VARIANT", "llvm_ad_rgb"))
    load = os.getloadavg()[0]
    info = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; {variant}, mitsuba "
            f"{mi.__version__}, drjit {dr.__version__}")
    base = dict(date=time.strftime("%Y-%m-%d"), machine=info, load_1min=f"{load:.2f}")
    sizes = ((16, 32, 4),) if a.quick else ((16, 32, 4), (64, 128, 4))
    rows = []
    for kind, fast_integrator in (("mask", mask_integrator()), ("shaded", shaded_integrator())):
        for res, size, views in sizes:
            shaded = kind == "shaded"
            default = loop_seconds(res, size, views, {"type": "prb_projective"}, iters=2 if res > 16 else 3,
                                   warm=1, shaded=shaded)
            fast = loop_seconds(res, size, views, fast_integrator, shaded=shaded)
            for integrator, sec in (("defaults", default), ("settings", fast)):
                rows.append(dict(base, measurement="loop", scene=kind, res=res, image_size=size, views=views,
                                 integrator=integrator, seconds=sec))
            print(kind, res, size, views, default, fast, flush=True)
            if kind == "mask" and res == sizes[-1][0]:
                rows.append(dict(base, measurement="pattern", scene=kind, res=res, image_size=size, views=views,
                                 integrator="settings", pattern="per_view", seconds=fast))
    res, size, views = sizes[-1]
    summed = loop_seconds(res, size, views, mask_integrator(), summed=True)
    rows.append(dict(base, measurement="pattern", scene="mask", res=res, image_size=size, views=views,
                     integrator="settings", pattern="summed", seconds=summed))
    print("summed", summed, flush=True)
    for res in ((32,) if a.quick else (32, 64, 128)):
        sec, nv = update_seconds(res)
        rows.append(dict(base, measurement="update", res=res, image_size=64, views=1, integrator="defaults",
                         seconds=sec, vertices=nv))
        print("update", res, nv, sec, flush=True)
    store("plugin", rows, ["date", "measurement", "scene", "res", "image_size", "views", "integrator", "pattern"],
          a.results)
    for p in write_tables(KINDS["bench_plugin"], a.results, a.doc):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
