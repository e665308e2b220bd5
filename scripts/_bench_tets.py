"""What the tet benchmarks share: where inverted tets lie against the
surface's self-intersections."""

import numpy as np


def near_self_intersection(tm, bad, cell):
    """How many of the tets ``bad`` have their centroid within 0.3 cells of
    a self-intersection of ``tm.surface``."""
    from mi_flexicubes.metrics import self_intersections

    if len(bad) == 0:
        return 0
    e, t = self_intersections(*tm.surface.numpy())
    if len(e) == 0:
        return 0
    pts = np.concatenate([e.reshape(-1, 3), t.reshape(-1, 3)])
    V, T = tm.numpy()
    c = V[T[bad]].mean(1)
    d = np.min(np.linalg.norm(c[:, None, :] - pts[None, :, :], axis=2), axis=1)
    return int(np.sum(d < 0.3 * cell))
