#!/usr/bin/env python
"""Where a masks-only fit stays filled: the finished runs of
``bench_fit_quality.py --options masks-only`` (64 views; and the 8- and 32-view sets)
drawn with the surface more than 0.01 from the reference in red.

For each mesh (``--meshes``) and each view count whose masks-only run is in
``--runs``, the run's mesh.ply is drawn from two cameras (grey diffuse, the
pictures module's); a pixel whose surface point lies more than ``--far``
(0.01, in the evaluation frame: the reference's bounding-box diagonal 1)
from the reference is tinted red. Each panel is labelled with the share of
the fitted surface's area that far (100k samples). Written to
``docs/images/masks_only.png`` (``--out``).

    .venv/bin/python scripts/figure_masks_only.py --runs RUNS --meshes spot block koala
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_meshes import ROOT, mesh_path  # noqa: E402
from _bench_runs import run_mesh, run_name  # noqa: E402


def distances(points, rv, rf):
    """Distance of each point ((n, 3)) to the mesh ``rv, rf`` (numpy)."""
    import mitsuba as mi

    from mi_flexicubes.closest_point import point_mesh_distance

    rv, rf, points = (np.ascontiguousarray(x) for x in (rv, rf, points))
    d = point_mesh_distance(mi.Point3f(*[mi.Float(np.ascontiguousarray(rv[:, a], np.float32)) for a in range(3)]),
                            mi.Vector3u(*[mi.UInt32(np.ascontiguousarray(rf[:, a], np.uint32)) for a in range(3)]),
                            mi.Point3f(*[mi.Float(np.ascontiguousarray(points[:, a], np.float32)) for a in range(3)]))
    d = d[0] if isinstance(d, tuple) else d
    return np.asarray(d.numpy())


def panel(v, f, rv, rf, diag, far, to_world, size, label):
    from mi_flexicubes import pictures as P

    img = P.shaded(v, f, to_world, size=size, ss=1).astype(np.float32) / 255
    hit, t, _, d = P.Caster(v, f).cast(to_world, P.DEFAULT_FOV, size, 1)
    origin = np.asarray(to_world, np.float64)[:3, 3]
    pts = origin[None] + t[:, None] * d
    mask = np.zeros(size * size, bool)
    if hit.any():
        mask[hit] = distances(pts[hit], rv, rf) / diag > far
    red = np.array([0.85, 0.1, 0.1], np.float32)
    flat = img.reshape(-1, 3)
    flat[mask] = 0.35 * flat[mask] + 0.65 * red
    return P.label((np.clip(flat.reshape(size, size, 3), 0, 1) * 255).astype(np.uint8), label)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="the folder of bench_fit_quality.py's runs")
    ap.add_argument("--meshes", nargs="+", default=["spot", "block", "koala"])
    ap.add_argument("--far", type=float, default=0.01)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "images", "masks_only.png"))
    a = ap.parse_args()
    import mi_flexicubes as mf
    from mi_flexicubes import pictures as P
    from mi_flexicubes.fit import FitConfig
    from mi_flexicubes.metrics import sample_surface
    from mi_flexicubes.recon.references import load_reference_mesh

    mf.select_variant("llvm_ad_rgb")
    rows = []
    for name in a.meshes:
        rv, rf, scale, center = load_reference_mesh(mesh_path(name))
        diag = float(np.linalg.norm(rv.max(0) - rv.min(0)))
        row = []
        for views, batch in ((8, 4), (32, 8), (64, 8)):
            cfg = FitConfig(views=views, batch=batch, depth=False)
            run_dir = os.path.join(a.runs, run_name(name, cfg))
            if not os.path.isfile(os.path.join(run_dir, "metrics.json")):
                print(f"{run_dir}: no finished run, skipped", flush=True)
                continue
            v, f = run_mesh(run_dir, scale, center)
            pts = sample_surface(v, f, 100_000, seed=0)[0]
            share = float(np.mean(distances(pts, rv, rf) / diag > a.far))
            print(name, views, f"{100 * share:.1f} % of the area farther than {a.far}", flush=True)
            for az in (130.0, 310.0):
                T = P.orbit_camera(azimuth=az, elevation=-15.0)
                row.append(panel(v, f, rv, rf, diag, a.far, T, a.size,
                                 f"{name}, {views} views: {100 * share:.1f} % far"))
        if row:
            rows.append(row)
    if not rows:
        sys.exit(f"--runs: no finished masks-only run in {a.runs}")
    cols = max(len(r) for r in rows)
    imgs = [im for r in rows for im in r + [np.zeros_like(r[0])] * (cols - len(r))]
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    P.write_png(a.out, P.grid(imgs, cols=cols))
    print("wrote", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
