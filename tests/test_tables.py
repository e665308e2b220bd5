"""Invariants of the tables derived in mi_flexicubes.tables."""

import itertools

import numpy as np

from mi_flexicubes import tables as t


def _rotations():
    """The 24 rotations of the cube as (perm, flips) acting on corner offsets."""
    out = []
    for perm in itertools.permutations(range(3)):
        for flips in itertools.product((0, 1), repeat=3):
            m = np.zeros((3, 3), int)
            for i, p in enumerate(perm):
                m[i, p] = -1 if flips[i] else 1
            if round(np.linalg.det(m)) == 1:
                out.append((perm, flips))
    assert len(out) == 24
    return out


def _map_corner(c, perm, flips):
    off = t.CORNER_OFFSETS[c]
    new = [off[perm[i]] ^ flips[i] for i in range(3)]
    return new[0] | (new[1] << 1) | (new[2] << 2)


def _edge_of(c0, c1):
    pair = {c0, c1}
    return next(e for e in range(12) if set(t.EDGE_CORNERS[e]) == pair)


def _partition(case, edge_vertex):
    return {frozenset(np.nonzero(edge_vertex == k)[0]) for k in range(edge_vertex.max() + 1)}


def test_geometry():
    # 12 distinct edges, each joining corners that differ in exactly its axis bit
    assert len({frozenset(p) for p in t.EDGE_CORNERS.tolist()}) == 12
    for e, (c0, c1) in enumerate(t.EDGE_CORNERS):
        assert c0 ^ c1 == 1 << t.EDGE_AXIS[e] and c0 < c1
    for axis, side, corners, edges in t.FACES:
        assert len(corners) == 4 and len(edges) == 4


def test_every_sign_change_edge_owned_once():
    for case in range(256):
        inside = [(case >> c) & 1 for c in range(8)]
        for e, (c0, c1) in enumerate(t.EDGE_CORNERS):
            crosses = inside[c0] != inside[c1]
            assert (t.EDGE_VERTEX[case, e] >= 0) == crosses
        # dual vertices are numbered 0..n-1 without gaps
        used = set(t.EDGE_VERTEX[case][t.EDGE_VERTEX[case] >= 0])
        assert used == set(range(t.NUM_VERTICES[case]))


def test_each_patch_is_one_closed_polygon():
    """Each dual vertex's edges are joined by face segments into one cycle."""
    for case in range(256):
        segs = [s for f in range(6) for s in t.face_segments(case, f)]
        for k in range(t.NUM_VERTICES[case]):
            edges = set(np.nonzero(t.EDGE_VERTEX[case] == k)[0])
            assert len(edges) >= 3
            mine = [s for s in segs if s[0] in edges or s[1] in edges]
            # segments never join two patches, and each edge has degree 2
            assert all(a in edges and b in edges for a, b in mine)
            deg = {e: sum(e in s for s in mine) for e in edges}
            assert set(deg.values()) == {2}
            assert len(mine) == len(edges)  # a single cycle through all of them
            # connected: walk it
            start = min(edges)
            seen, frontier = {start}, [start]
            while frontier:
                x = frontier.pop()
                for a, b in mine:
                    for y in ((b,) if a == x else (a,) if b == x else ()):
                        if y not in seen:
                            seen.add(y)
                            frontier.append(y)
            assert seen == edges


def test_counts_match_published_tables():
    assert np.bincount(t.NUM_VERTICES).tolist() == [2, 162, 82, 8, 2]
    assert int(t.AMBIGUOUS_FLAG.sum()) == 36
    differ = sum(_partition(c, t.EDGE_VERTEX[c]) != _partition(255 - c, t.EDGE_VERTEX[255 - c])
                 for c in range(256))
    assert differ == 120


def test_rotation_equivariance():
    """Rotating a configuration rotates its patches (no dependence on index order)."""
    for perm, flips in _rotations():
        cmap = [_map_corner(c, perm, flips) for c in range(8)]
        emap = [_edge_of(cmap[a], cmap[b]) for a, b in t.EDGE_CORNERS]
        for case in range(256):
            rcase = sum(1 << cmap[c] for c in range(8) if (case >> c) & 1)
            mapped = {frozenset(emap[e] for e in p) for p in _partition(case, t.EDGE_VERTEX[case])}
            assert mapped == _partition(rcase, t.EDGE_VERTEX[rcase])
            assert t.AMBIGUOUS_FLAG[case] == t.AMBIGUOUS_FLAG[rcase]


def test_flagged_configurations():
    for case in np.nonzero(t.AMBIGUOUS_FLAG)[0]:
        d = t.AMBIGUOUS_DIRECTION[case]
        assert np.abs(d).sum() == 1
        axis = int(np.nonzero(d)[0][0])
        face = 2 * axis + int(d[axis] > 0)
        segs = t.face_segments(case, face)
        assert len(segs) == 2
        ev = t.EDGE_VERTEX[case]
        assert ev[segs[0][0]] == ev[segs[1][0]]  # one patch: the problem
        # inverted, the same face splits into two patches
        inv = 255 - case
        segs_inv = t.face_segments(inv, face)
        ev_inv = t.EDGE_VERTEX[inv]
        assert ev_inv[segs_inv[0][0]] != ev_inv[segs_inv[1][0]]
        # the complement does not carry the flag, and the neighbour across the
        # face sees the same ambiguous face from the other side
        assert not t.AMBIGUOUS_FLAG[inv]
        # exactly one ambiguous face: inverting changes no other face's pairing
        n_amb = sum(len(t.face_segments(case, f)) == 2 for f in range(6))
        assert n_amb == 1


def test_corner_vertex_mask():
    for case in range(256):
        for c in range(8):
            expect = 0
            for e in range(12):
                if c in t.EDGE_CORNERS[e] and t.EDGE_VERTEX[case, e] >= 0:
                    expect |= 1 << t.EDGE_VERTEX[case, e]
            assert t.CORNER_VERTEX_MASK[case, c] == expect


def test_packed_tables_round_trip():
    packed = t.packed_edge_vertex()
    sc = t.sign_change_mask()
    for case in range(256):
        for e in range(12):
            has = (sc[case] >> e) & 1
            assert has == (t.EDGE_VERTEX[case, e] >= 0)
            if has:
                assert (packed[case] >> (2 * e)) & 3 == t.EDGE_VERTEX[case, e]
