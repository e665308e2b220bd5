"""The plugin in a Mitsuba user's own loop: what one iteration and one
``params.update()`` cost (section ``plugin`` of docs/benchmarks.md).

* ``params.update()`` after an Adam step: the extraction (training split),
  writing the mesh and the scene's BVH rebuild, at several resolutions;
* one iteration of the tutorial loop (update, ``mi.render`` per view with
  ``dr.backward`` each, Adam step) with ``prb_projective``'s defaults and
  with the mask settings of :func:`mi_flexicubes.render.mask_integrator`.

Run: ``.venv/bin/python scripts/bench_plugin.py`` (a few minutes).
"""

import os
import platform
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_doc import write_section  # noqa: E402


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
    import drjit as dr
    import mitsuba as mi

    import mi_flexicubes as mf
    from mi_flexicubes.render import mask_integrator, shaded_integrator

    variant = mf.select_variant(os.environ.get("MI_FLEXICUBES_VARIANT", "llvm_ad_rgb"))
    load = os.getloadavg()[0]
    rows_loop = []
    for kind, fast_integrator in (("mask", mask_integrator()), ("shaded", shaded_integrator())):
        for res, size, views in ((16, 32, 4), (64, 128, 4)):
            shaded = kind == "shaded"
            default = loop_seconds(res, size, views, {"type": "prb_projective"}, iters=2 if res > 16 else 3,
                                   warm=1, shaded=shaded)
            fast = loop_seconds(res, size, views, fast_integrator, shaded=shaded)
            rows_loop.append(f"| {kind} | {res}^3 | {size}^2 | {views} | {default:.2f} | {fast:.3f} | "
                             f"{default / fast:.0f}x |")
            print(rows_loop[-1], flush=True)
    summed = loop_seconds(64, 128, 4, mask_integrator(), summed=True)
    per_view = float(rows_loop[1].split("|")[6])
    rows_pattern = [f"| one `dr.backward` per view | {per_view:.3f} |",
                    f"| one `dr.backward` of the summed loss | {summed:.3f} |"]
    print(rows_pattern, flush=True)
    rows_update = []
    for res in (32, 64, 128):
        sec, nv = update_seconds(res)
        rows_update.append(f"| {res}^3 | {nv} | {sec * 1000:.1f} |")
        print(rows_update[-1], flush=True)
    info = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; {variant}, mitsuba "
            f"{mi.__version__}, drjit {dr.__version__}")
    write_section("plugin", "\n".join([
        "## The plugin in a Mitsuba user's loop (`scripts/bench_plugin.py`)",
        "",
        f"Written {time.strftime('%Y-%m-%d')}. Machine: {info}; load average (1 min) at the start {load:.2f}.",
        "",
        "One iteration of the tutorial loop: `params.update(opt)`, then per view `mi.render(scene, params, "
        "sensor=i, spp=4)` and `dr.backward` of its mean absolute difference to a grey image, then "
        "`opt.step()` on all five parameters. Median seconds per iteration, `prb_projective` with its "
        "defaults against the settings for the loss: `mask` is `mask_scene_dict` (a black object on a "
        "constant environment) with `mi_flexicubes.render.mask_integrator()` (camera rays only, "
        "`sppi = sppc = 0`); `shaded` is `shaded_scene_dict` (grey diffuse, directional light, ambient term) "
        "with `shaded_integrator()` (`direct_projective`, `sppi = 0`):",
        "",
        "| scene | grid | image | views | defaults (s) | settings for the loss (s) | ratio |",
        "|---|---|---|---|---|---|---|",
        *rows_loop,
        "",
        "The same mask loop at 64^3 and 128^2, 4 views, with one backward pass per view or one of the summed "
        "loss (each backward pass runs the extraction's adjoint once):",
        "",
        "| pattern | seconds per iteration |",
        "|---|---|",
        *rows_pattern,
        "",
        "What `params.update()` costs after an Adam step (the extraction in training mode, writing the "
        "mesh, the scene's BVH rebuild), median of 5:",
        "",
        "| grid | mesh vertices | update (ms) |",
        "|---|---|---|",
        *rows_update,
    ]))


if __name__ == "__main__":
    main()
