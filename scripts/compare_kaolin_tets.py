#!/usr/bin/env python
"""Compare this package's tetrahedral meshes with kaolin's tet outputs.

For every fixture in tests/data/kaolin (kaolin_seed*), both tet meshes of the
same field (inference mode, kaolin's `tet_infer` and ours with the fixture's
weights and deformation, as extracted and after `untangle()`; and plain, ours only) are measured: share of
negatively oriented tets, total signed and absolute volume against the volume
the surface encloses, boundary triangles against surface triangles, and the
longest tet edge in cells. Writes rows of docs/results/kaolin_tets.csv and
the `tets` section of docs/benchmarks.md generated from it (``--tables``:
from the CSV alone).
"""

import glob
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def measure(v, T, surf_v, surf_f, cell):
    """The table's columns from :func:`helpers.tet_mesh_stats` (volumes and
    boundary triangles relative to the surface's)."""
    from mi_flexicubes.tetmesh import tet_mesh_stats

    st = tet_mesh_stats(v, T, surf_v, surf_f, cell)
    vol, sv = st["vol"], st["surface_volume"]
    return dict(tets=st["n"], neg=float(np.mean(vol < 0)), zero=int(np.sum(np.abs(vol) < 1e-12)),
                vol=st["volume"] / sv, absvol=np.abs(vol).sum() / sv, bnd=st["boundary_faces"] / len(surf_f),
                edge=st["max_edge_cells"])


def main():
    import argparse

    from _bench_results import KINDS, store, tables_only, write_tables
    from _bench_runs import add_output_options

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_output_options(ap)
    args = ap.parse_args()
    if tables_only(args, "compare_kaolin_tets"):
        return 0
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    rows = []
    for path in sorted(glob.glob(os.path.join(ROOT, "tests", "data", "kaolin", "kaolin_seed*.npz"))):
        d = np.load(path)
        R = int(d["res"])
        if len(d["tet_infer_faces"]) == 0:
            continue
        fc = mf.FlexiCubes(R, bbox=((-0.5,) * 3, (0.5,) * 3))
        a = mf.from_kaolin_layout(R, sdf=d["sdf"], alpha=d["alpha"], beta=d["beta"], gamma=d["gamma"],
                                  deform=d["deform"])
        ours = fc.extract(a["sdf"], alpha=a["alpha"], beta=a["beta"], gamma=a["gamma"], deform=a["deform"],
                          tetmesh=True, untangle=False)
        sv, sf = ours.surface.numpy()
        name = os.path.basename(path)[:-4].replace("kaolin_seed0_", "")
        k = measure(d["tet_infer_vertices"], d["tet_infer_faces"], d["weighted_infer_vertices"],
                    d["weighted_infer_faces"], 1.0 / R)
        o = measure(*ours.numpy(), sv, sf, 1.0 / R)
        tu = ours.untangle()
        u = measure(*tu.numpy(), sv, sf, 1.0 / R)
        from _bench_tets import near_self_intersection

        bad = np.nonzero(tu.signed_volumes().numpy() <= 0)[0]
        plain = fc.extract(a["sdf"], tetmesh=True, untangle=False)
        p = measure(*plain.numpy(), *plain.surface.numpy(), 1.0 / R)
        for who, m in (("kaolin tet_infer", k), ("ours, same weights", o), ("ours, same weights, untangle()", u),
                       ("ours, plain", p)):
            n_bad, n_near = (len(bad), near_self_intersection(tu, bad, 1.0 / R)) if m is u else (None, None)
            rows.append(dict(date=time.strftime("%Y-%m-%d"), field=name, mesh=who, tets=m["tets"],
                             negative_pct=100 * m["neg"], zero_volume=m["zero"], volume=m["vol"],
                             abs_volume=m["absvol"], boundary_over_surface=m["bnd"], longest_edge_cells=m["edge"],
                             inverted_remaining=n_bad, at_self_intersection=n_near))
    store("kaolin_tets", rows, ["date", "field", "mesh"], args.results)
    for p in write_tables(KINDS["compare_kaolin_tets"], args.results, args.doc):
        print("wrote", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
