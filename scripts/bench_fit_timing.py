#!/usr/bin/env python
"""Benchmark the reconstruction loop's speed: seconds per iteration.

For each image size of ``--sizes`` and batch of ``--batches`` (views
rendered per iteration), on the bundled spot.obj: the plain time of one
``Reconstruction.step`` (the median over ``--rounds`` rounds of ``--steps``
steps after 2 warm-up ones), and its split into phases measured separately
through ``Reconstruction.step(it, timer=...)`` (the hook synchronises the
device after each phase). One row per (size, batch) in
docs/results/fit_timing.csv; the headline section of docs/benchmarks.md is
generated from the CSV (the latest date's rows).

    .venv/bin/python scripts/bench_fit_timing.py [--sizes 128 256] [--batches 8 4] [--res 64]
    .venv/bin/python scripts/bench_fit_timing.py --tables      # markdown from the CSV alone
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_results import KINDS, store, tables_only, write_tables  # noqa: E402
from _bench_runs import add_output_options  # noqa: E402

PHASES = ("extraction", "render", "backward", "step")


def reconstruction(cfg):
    from mi_flexicubes import resources
    from mi_flexicubes.fit import Reconstruction

    return Reconstruction(resources.demo_mesh(), os.path.join(tempfile.mkdtemp(), "run"), cfg)


def plain_steps(cfg, steps, rounds):
    """``(median, per-round medians)`` of plain steps (no timer)."""
    import drjit as dr

    rec = reconstruction(cfg)
    per_round, every, it = [], [], 0
    for r in range(rounds):
        ts = []
        for k in range(steps + (2 if r == 0 else 0)):
            t = time.perf_counter()
            rec.step(it)
            dr.sync_thread()
            if r > 0 or k >= 2:
                ts.append(time.perf_counter() - t)
            it += 1
        per_round.append(statistics.median(ts))
        every += ts
    return statistics.median(every), per_round


def phases(cfg, steps):
    """Median seconds of each phase of ``Reconstruction.step`` (its timer
    hook is called at the end of each phase) and of their sum."""
    rec = reconstruction(cfg)
    times = {k: [] for k in PHASES + ("total",)}
    for it in range(2):  # warm-up
        rec.step(it)
    for it in range(2, steps + 2):
        marks = [time.perf_counter()]
        rec.step(it, timer=lambda phase: marks.append(time.perf_counter()))
        for k, a, b in zip(PHASES, marks, marks[1:]):
            times[k].append(b - a)
        times["total"].append(marks[-1] - marks[0])
    return {k: statistics.median(v) for k, v in times.items()}


def main():
    from mi_flexicubes.recon.config import ConfigError, add_arguments, flag, from_arguments

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256], help="image sizes (default: 128 256)")
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 4],
                    help="views rendered per iteration (default: 8 4)")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per round (default 6)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of plain steps (default 3)")
    add_output_options(ap)
    add_arguments(ap, defaults=dict(views=8), only=("res", "views", "depth_loss", "spp", "spp_grad"))
    a = ap.parse_args()
    if tables_only(a, "bench_fit_timing"):
        return 0
    for name in ("steps", "rounds"):
        if getattr(a, name) < 1:
            ap.error(f"--{name}: expected at least 1, got {getattr(a, name)}")
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    from _bench_doc import machine_info

    info, load = machine_info(), os.getloadavg()[0]
    rows = []
    for size in a.sizes:
        for batch in a.batches:
            try:
                cfg = from_arguments(a, defaults=dict(views=8, iters=1000, image_size=size, batch=batch))
            except ConfigError as e:
                ap.error(f"{flag(e.option)}: {e.expected}")
            plain, rounds = plain_steps(cfg, a.steps, a.rounds)
            ph = phases(cfg, a.steps)
            print(size, batch, plain, rounds, ph, flush=True)
            rows.append(dict(date=time.strftime("%Y-%m-%d"), machine=info, load_1min=f"{load:.2f}", mesh="spot",
                             res=cfg.res, views=cfg.views, batch=batch, image_size=size, depth_loss=cfg.depth_loss,
                             step_s=f"{plain:.3f}", step_rounds_s=" ".join(f"{x:.3f}" for x in rounds),
                             extraction_s=f"{ph['extraction']:.3f}", render_s=f"{ph['render']:.3f}",
                             backward_s=f"{ph['backward']:.3f}", adam_s=f"{ph['step']:.3f}",
                             instrumented_total_s=f"{ph['total']:.3f}"))
    store("fit_timing", rows, ["date", "res", "views", "batch", "image_size", "depth_loss"], a.results)
    for p in write_tables(KINDS["bench_fit_timing"], a.results, a.doc):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
