"""The crease diagnostics of mi_flexicubes.recon.diagnostics (``largest_turn``,
``edge_sites``) on shapes whose creases are known."""

import numpy as np
import trimesh

from mi_flexicubes.metrics import sample_surface
from mi_flexicubes.recon.diagnostics import edge_sites, largest_turn


def test_largest_turn_is_the_dihedral_angle_at_a_crease_and_zero_on_a_face():
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    p, n = sample_surface(box.vertices, box.faces, 200_000, seed=0)
    assert abs(largest_turn(p, n, np.array([[0.5, 0.0, 0.0]]), near=0.02) - 0.0) < 1e-6
    # the middle of an edge of the box: the faces' normals are 90 degrees apart
    assert abs(largest_turn(p, n, np.array([[0.5, 0.5, 0.0]]), near=0.02) - 90.0) < 1e-3
    # a point far from any sample turns nowhere
    assert largest_turn(p, n, np.array([[5.0, 5.0, 5.0]])) == 0.0


def test_edge_sites_separate_matched_and_unmatched_creases():
    # the reference: a unit box; the "fit": the same box with a spike of
    # sharp creases on the top face, far from the box's own edges
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    spike = trimesh.creation.cone(0.08, 0.15, sections=4)
    spike.apply_translation([0.0, 0.0, 0.5])
    fit = trimesh.util.concatenate([box, spike])
    sites = edge_sites(fit.vertices, fit.faces, box.vertices, box.faces, seeds=range(2), dense=100_000)
    assert sum(s["reference_pct"] for s in sites) > 99.9 and sum(s["mesh_pct"] for s in sites) > 99.9
    # the box's 12 edges form one connected site shared by both; the spike
    # (its centre at the top face's centre) is a site of the fit alone
    shared = [s for s in sites if s["reference_pct"] > 0]
    assert len(shared) == 1 and shared[0]["reference_pct"] > 99.9
    assert abs(shared[0]["turn_reference"] - 90.0) < 1.0 and shared[0]["matched_pct"] > 50
    alone = [s for s in sites if s["reference_pct"] == 0 and s["mesh_pct"] > 1]
    assert len(alone) == 1
    # the metrics' frame: the box's diagonal is 1, so its top face lies at 0.5 / sqrt(3)
    assert np.allclose(alone[0]["center"][:2], 0.0, atol=0.02)
    assert 0.5 / np.sqrt(3) - 0.01 < alone[0]["center"][2] < (0.5 + 0.15) / np.sqrt(3)
    assert alone[0]["matched_pct"] == 0.0 and alone[0]["turn_reference"] < 1.0
    assert alone[0]["turn_mesh"] > 78.5
