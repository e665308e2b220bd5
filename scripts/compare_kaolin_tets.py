#!/usr/bin/env python
"""Compare this package's tetrahedral meshes with kaolin's tet outputs.

For every fixture in tests/data/kaolin (kaolin_seed*), both tet meshes of the
same field (inference mode, kaolin's `tet_infer` and ours with the fixture's
weights and deformation, as extracted and after `untangle()`; and plain, ours only) are measured: share of
negatively oriented tets, total signed and absolute volume against the volume
the surface encloses, boundary triangles against surface triangles, and the
longest tet edge in cells. Writes a section of docs/benchmarks.md.
"""

import glob
import os
import sys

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
    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    from _bench_doc import write_section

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
        u["note"] = f"{len(bad)} inverted, {near_self_intersection(tu, bad, 1.0 / R)} of them at a self-intersection"
        plain = fc.extract(a["sdf"], tetmesh=True, untangle=False)
        p = measure(*plain.numpy(), *plain.surface.numpy(), 1.0 / R)
        for who, m in (("kaolin tet_infer", k), ("ours, same weights", o), ("ours, same weights, untangle()", u),
                       ("ours, plain", p)):
            rows.append(f"| {name} | {who} | {m['tets']} | {100 * m['neg']:.1f} | {m['zero']} | {m['vol']:.4f} | "
                        f"{m['absvol']:.4f} | {m['bnd']:.2f} | {m['edge']:.2f} | {m.get('note', '')} |")
    text = "\n".join([
        "## Tetrahedral meshes against kaolin's",
        "",
        "Written by `scripts/compare_kaolin_tets.py` on the kaolin fixtures (inference mode). Volumes are relative "
        "to the volume the surface encloses; boundary = boundary triangles of the tet mesh / surface triangles "
        "(1.00: bounded by exactly the surface). `untangle()` repairs the tets that the fixtures' strong "
        "deformation inverted (smoothing, flips, edge splits; `docs/tetmesh.md`); `remaining`: its inverted tets, "
        "and how many lie within 0.3 cells of a self-intersection of the extracted surface (where no positive "
        "tet mesh bounded by it exists). See `docs/tetmesh.md`.",
        "",
        "| field | mesh | tets | negative % | zero-volume | volume | abs. volume | boundary / surface | longest edge (cells) "
        "| remaining |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ])
    write_section("tets", text)
    print(text)


if __name__ == "__main__":
    main()
