"""The viewer: ``mi-flexicubes view PATH`` in the browser, or a static page.

``PATH`` is a mesh file (anything trimesh reads), a tetrahedral mesh
(``.msh``, Gmsh 2.2 ASCII: its boundary surface is shown) or a run folder of
:func:`mi_flexicubes.fit.fit` (``mesh.ply``, ``views.json``, ``run.json``,
``snapshots/mesh_NNNNN.ply``). What is shown is described once, as plain data
(:func:`load` reads PATH into a :class:`ViewData`, :func:`scene_nodes` turns
it into a list of :class:`Node`), so it can be inspected without a browser;
:func:`build_scene` adds the nodes to a viser scene, :func:`serve` runs the
interactive viewer (orbit and zoom, a mode, the reference, the cameras and
the snapshots from its panel) and :func:`write_html` a self-contained static
page (viser's own client inlined with the scene: no external URLs).

Coordinates: everything is shown in the reference's coordinates. A run's
``mesh.ply`` and snapshots are in them already; its reference mesh (named in
``run.json``) is read as it is; its cameras (``views.json``: Mitsuba's
convention, the camera looking along its local +z with +y up, in the grid
frame) are mapped with the run's frame, ``x_ref = x_grid / scale + center``.

viser is an optional dependency (``pip install 'mi-flexicubes[view]'``),
imported only where a scene is built.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from dataclasses import dataclass, field

import numpy as np

EXTRA_HINT = "pip install 'mi-flexicubes[view]'"
#: display modes: the shaded surface; with its triangle edges; coloured by its normals with normal whiskers
MODES = ("shaded", "wireframe", "normals")
#: where a run's reference mesh goes: next to the result, over it (translucent), or hidden
REFERENCE_PLACEMENTS = ("beside", "overlay", "off")
UP_DIRECTIONS = ("+x", "+y", "+z", "-x", "-y", "-z")

MESH_COLOR = (196, 170, 130)
REFERENCE_COLOR = (120, 160, 210)
EDGE_COLOR = (25, 25, 30)
CAMERA_COLOR = (220, 60, 40)
WHISKER_COLOR = (60, 60, 70)
#: normal whiskers drawn per surface at most
MAX_WHISKERS = 1500
#: seconds per snapshot in the static page's playback and the live play button
FRAME_SECONDS = 0.5


class ViewError(ValueError):
    """PATH cannot be shown (missing, unreadable, no triangles) or the viewer's extra is missing."""


# -- what is shown ------------------------------------------------------------

@dataclass
class Surface:
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64

    @property
    def bounds(self):
        return self.vertices.min(0), self.vertices.max(0)


@dataclass
class Camera:
    fov: float  # horizontal, degrees
    to_world: np.ndarray  # 4x4, Mitsuba's convention (looks along local +z, +y up), reference coordinates
    aspect: float = 1.0  # width / height


@dataclass
class ViewData:
    """What PATH holds, in the reference's coordinates."""

    kind: str  # 'mesh', 'tets' or 'run'
    path: str
    mesh: Surface
    reference: Surface | None = None
    reference_path: str | None = None
    cameras: list = field(default_factory=list)
    snapshots: list = field(default_factory=list)  # [(iteration, Surface)], by iteration
    tets: int = 0  # tetrahedra of a .msh
    notes: list = field(default_factory=list)  # what was missing (shown without it)


def _read_mesh(path: str, what: str) -> Surface:
    from .mesh import read_mesh

    try:
        return Surface(*read_mesh(path, what))
    except ValueError as e:
        raise ViewError(str(e)) from None


def tet_boundary(vertices, tets) -> np.ndarray:
    """The boundary triangles of a tet mesh (faces of one tet only), wound
    counter-clockwise seen from outside."""
    v, t = np.asarray(vertices, np.float64), np.asarray(tets, np.int64)
    if len(t) == 0:
        return np.zeros((0, 3), np.int64)
    # each face with the tet's fourth vertex
    faces = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]])
    opposite = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 3]])
    key = np.sort(faces, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = count[inv.reshape(-1)] == 1
    faces, opposite = faces[once], opposite[once]
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), v[opposite] - a) > 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def _load_run(path: str, notes: list) -> ViewData:
    from .pictures import snapshot_meshes

    snapshots = [(it, _read_mesh(p, "snapshot")) for it, p in snapshot_meshes(path)]
    mesh_path = os.path.join(path, "mesh.ply")
    if os.path.isfile(mesh_path):
        mesh = _read_mesh(mesh_path, "PATH")
    elif snapshots:  # a run in progress: its latest snapshot
        mesh = snapshots[-1][1]
        notes.append(f"{mesh_path} not written yet: showing the snapshot of iteration {snapshots[-1][0]}")
    else:
        raise ViewError(f"PATH: {path} is a folder without mesh.ply or snapshots/: not a run folder of mi-flexicubes")
    data = ViewData("run", path, mesh, snapshots=snapshots)
    run_json = os.path.join(path, "run.json")
    if os.path.isfile(run_json):
        try:
            with open(run_json) as fh:
                ref = json.load(fh)["run"]["reference"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            ref = None
            notes.append(f"{run_json} cannot be read ({e}): no reference shown")
        if isinstance(ref, str):
            if not os.path.isabs(ref):
                ref = os.path.join(path, ref)
            if os.path.isfile(ref):
                try:
                    data.reference = _read_mesh(ref, "reference")
                    data.reference_path = ref
                except ViewError as e:
                    notes.append(f"{e}: no reference shown")
            elif os.path.isdir(ref):
                notes.append(f"the reference {ref} is an image folder: no reference mesh shown")
            else:
                notes.append(f"the reference {ref} named in run.json is not there: no reference shown")
    views_json = os.path.join(path, "views.json")
    if os.path.isfile(views_json):
        try:
            data.cameras = read_views(views_json)
        except ViewError as e:
            notes.append(f"{e}: no cameras shown")
    data.notes = notes
    return data


def read_views(path: str) -> list:
    """The cameras of a run's ``views.json``, mapped from the grid frame to the
    reference's coordinates (``x_ref = x_grid / scale + center``)."""
    try:
        with open(path) as fh:
            meta = json.load(fh)
        fov = float(meta["fov"])
        frame = meta.get("frame") or {"scale": 1.0, "center": [0.0, 0.0, 0.0]}
        scale, center = float(frame["scale"]), np.asarray(frame["center"], np.float64).reshape(3)
        poses = [np.asarray(v["to_world"], np.float64).reshape(4, 4) for v in meta["views"]]
        # per view (runs of image folders): its own fov and film aspect
        fovs = [float(v.get("fov", fov)) for v in meta["views"]]
        aspects = [float(v["width"]) / float(v["height"]) if "width" in v and "height" in v else 1.0
                   for v in meta["views"]]
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError) as e:
        raise ViewError(f"{path} is not a valid views.json ({e})") from None
    if not (np.isfinite(scale) and scale > 0):
        raise ViewError(f"{path}: frame scale must be > 0, got {scale}")
    cams = []
    for T, f, a in zip(poses, fovs, aspects):
        M = T.copy()
        M[:3, 3] = T[:3, 3] / scale + center  # rotations are unchanged by a uniform scale
        cams.append(Camera(f, M, a))
    return cams


def load(path: str) -> ViewData:
    """Read PATH (a mesh file, a ``.msh`` tet mesh or a run folder); ViewError
    naming it when it cannot be shown."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ViewError(f"PATH: no such file or folder {path}")
    if os.path.isdir(path):
        return _load_run(path, [])
    if path.lower().endswith(".msh"):
        from .tetmesh import read_msh

        try:
            v, t = read_msh(path)
        except (OSError, ValueError) as e:
            raise ViewError(f"PATH: {str(e).removeprefix('path: ')}") from None
        if len(t) == 0:
            raise ViewError(f"PATH: {path} holds no tetrahedra")
        return ViewData("tets", path, Surface(np.asarray(v, np.float64), tet_boundary(v, t)), tets=len(t))
    return ViewData("mesh", path, _read_mesh(path, "PATH"))


# -- the scene as data --------------------------------------------------------

@dataclass
class Node:
    """One scene node. ``kind``: 'mesh' (``color`` or per-vertex ``colors``),
    'wireframe' (a mesh's edges), 'lines' (``points`` (N, 2, 3)) or 'frustum'.
    ``group`` is the surface it belongs to ('mesh', 'snapshot/NNNNN',
    'reference/beside', 'reference/overlay', 'cameras'); ``role`` the mode
    it draws ('surface', 'wireframe', 'normals', 'normal_lines'; '' for cameras)."""

    name: str
    kind: str
    group: str
    role: str = ""
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    color: tuple = MESH_COLOR
    colors: np.ndarray | None = None
    points: np.ndarray | None = None
    opacity: float | None = None
    position: tuple = (0.0, 0.0, 0.0)
    wxyz: tuple = (1.0, 0.0, 0.0, 0.0)
    fov: float = 0.0  # frustum: vertical, radians (viser's convention)
    aspect: float = 1.0
    scale: float = 1.0
    visible: bool = True


def _roles(mode: str) -> set:
    return {"shaded": {"surface"}, "wireframe": {"surface", "wireframe"},
            "normals": {"normals", "normal_lines"}}[mode]


def vertex_normals(s: Surface) -> np.ndarray:
    """Area-weighted unit vertex normals."""
    v, f = s.vertices, s.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _surface_nodes(prefix, group, s: Surface, color, length, offset=(0.0, 0.0, 0.0), opacity=None):
    v, f = s.vertices.astype(np.float32), s.faces.astype(np.uint32)
    # whiskers on at most MAX_WHISKERS faces (evenly spread over the face list)
    pick = np.unique(np.linspace(0, len(s.faces) - 1, min(len(s.faces), MAX_WHISKERS)).astype(np.int64))
    fv = s.vertices[s.faces[pick]]
    centers = fv.mean(1)
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    whiskers = np.stack([centers, centers + length * fn], 1).astype(np.float32)
    normal_colors = np.round((vertex_normals(s) * 0.5 + 0.5) * 255).astype(np.uint8)
    return [
        Node(f"{prefix}/surface", "mesh", group, "surface", v, f, color=color, opacity=opacity, position=offset),
        Node(f"{prefix}/wireframe", "wireframe", group, "wireframe", v, f, color=EDGE_COLOR, position=offset),
        Node(f"{prefix}/normals", "mesh", group, "normals", v, f, colors=normal_colors, opacity=opacity,
             position=offset),
        Node(f"{prefix}/normal_lines", "lines", group, "normal_lines", points=whiskers, color=WHISKER_COLOR,
             position=offset),
    ]


def _quaternion(Rm) -> tuple:
    """(w, x, y, z) of a rotation matrix."""
    Rm = np.asarray(Rm, np.float64)
    w = np.sqrt(max(0.0, 1.0 + np.trace(Rm))) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + Rm[0, 0] - Rm[1, 1] - Rm[2, 2])) / 2, Rm[2, 1] - Rm[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - Rm[0, 0] + Rm[1, 1] - Rm[2, 2])) / 2, Rm[0, 2] - Rm[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - Rm[0, 0] - Rm[1, 1] + Rm[2, 2])) / 2, Rm[1, 0] - Rm[0, 1])
    q = np.array([w, x, y, z])
    return tuple(float(c) for c in q / np.linalg.norm(q))


#: Mitsuba's camera axes (+x left in the image, +y up, +z forward) to OpenCV's
#: (viser's: +x right, +y down, +z forward)
_MITSUBA_TO_OPENCV = np.diag([-1.0, -1.0, 1.0])


def frustum_node(i: int, cam: Camera, scale: float) -> Node:
    Rm = np.asarray(cam.to_world, np.float64)[:3, :3] @ _MITSUBA_TO_OPENCV
    vfov = 2 * np.arctan(np.tan(np.radians(cam.fov) / 2) / cam.aspect)
    return Node(f"/cameras/{i:03d}", "frustum", "cameras", fov=float(vfov), aspect=float(cam.aspect),
                scale=float(scale), wxyz=_quaternion(Rm), color=CAMERA_COLOR,
                position=tuple(float(c) for c in np.asarray(cam.to_world)[:3, 3]))


def _extent(data: ViewData):
    lo, hi = data.mesh.bounds
    if data.reference is not None:
        rlo, rhi = data.reference.bounds
        lo, hi = np.minimum(lo, rlo), np.maximum(hi, rhi)
    return lo, hi


def _axes(up: str):
    """(up, right, towards the viewer) axis indices and the up sign."""
    if up not in UP_DIRECTIONS:
        raise ViewError(f"--up: expected one of {', '.join(UP_DIRECTIONS)}, got {up!r}")
    a = "xyz".index(up[1])
    return a, (a + 2) % 3, (a + 1) % 3, (1.0 if up[0] == "+" else -1.0)


def beside_offset(data: ViewData, up: str = "+y") -> tuple:
    """Where the reference goes in 'beside' placement: one object width and a
    gap to the right of the result (seen from the initial camera)."""
    lo, hi = _extent(data)
    right = _axes(up)[1]
    off = [0.0, 0.0, 0.0]
    off[right] = float(1.2 * (hi[right] - lo[right]))
    return tuple(off)


def scene_nodes(data: ViewData, mode: str = "shaded", reference: str = "beside", cameras: bool = True,
                snapshot: int | None = None, up: str = "+y") -> list:
    """Every node of the scene of ``data``, each with its initial visibility:
    ``mode`` (one of :data:`MODES`), the reference's placement (one of
    :data:`REFERENCE_PLACEMENTS`), the cameras shown or not, and
    ``snapshot`` the index into ``data.snapshots`` shown instead of the final
    mesh (None: the final mesh)."""
    if mode not in MODES:
        raise ViewError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if reference not in REFERENCE_PLACEMENTS:
        raise ViewError(f"--reference: expected one of {', '.join(REFERENCE_PLACEMENTS)}, got {reference!r}")
    lo, hi = _extent(data)
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    length = 0.02 * diag
    nodes = _surface_nodes("/mesh", "mesh", data.mesh, MESH_COLOR, length)
    for it, s in data.snapshots:
        nodes += _surface_nodes(f"/snapshots/{it:05d}", f"snapshot/{it:05d}", s, MESH_COLOR, length)
    if data.reference is not None:
        nodes += _surface_nodes("/reference/beside", "reference/beside", data.reference, REFERENCE_COLOR,
                                length, offset=beside_offset(data, up))
        nodes += _surface_nodes("/reference/overlay", "reference/overlay", data.reference, REFERENCE_COLOR,
                                length, opacity=0.35)
    nodes += [frustum_node(i, c, 0.12 * diag) for i, c in enumerate(data.cameras)]
    set_visibility(nodes, data, mode, reference, cameras, snapshot)
    return nodes


def active_groups(data: ViewData, reference: str, cameras: bool, snapshot: int | None) -> set:
    groups = {"mesh" if snapshot is None else f"snapshot/{data.snapshots[snapshot][0]:05d}"}
    if reference != "off" and data.reference is not None:
        groups.add(f"reference/{reference}")
    if cameras:
        groups.add("cameras")
    return groups


def set_visibility(nodes, data, mode, reference, cameras, snapshot) -> None:
    groups, roles = active_groups(data, reference, cameras, snapshot), _roles(mode)
    for n in nodes:
        if n.group not in groups:
            n.visible = False
        elif n.kind == "frustum":
            n.visible = True
        elif n.group == "reference/overlay":  # translucent, in every mode
            n.visible = n.role == "surface"
        else:
            n.visible = n.role in roles


def summary(data: ViewData, nodes) -> dict:
    """Counts of what the scene holds (for the command's output and tests)."""
    return {"kind": data.kind, "path": data.path, "vertices": int(len(data.mesh.vertices)),
            "faces": int(len(data.mesh.faces)), "tets": data.tets,
            "reference": data.reference_path, "cameras": len(data.cameras),
            "snapshots": [it for it, _ in data.snapshots], "nodes": len(nodes),
            "visible": sorted(n.name for n in nodes if n.visible)}


def initial_camera(data: ViewData, reference: str, fov: float = np.radians(50.0), up: str = "+y"):
    """(position, look_at) framing the mesh (and the reference beside it)."""
    lo, hi = data.mesh.bounds
    if data.reference is not None and reference == "beside":
        rlo, rhi = data.reference.bounds
        off = np.asarray(beside_offset(data, up))
        lo, hi = np.minimum(lo, rlo + off), np.maximum(hi, rhi + off)
    elif data.reference is not None and reference == "overlay":
        rlo, rhi = data.reference.bounds
        lo, hi = np.minimum(lo, rlo), np.maximum(hi, rhi)
    center = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    axis, right, front, sign = _axes(up)
    # a view from the front, a little to the right and above
    d = np.zeros(3)
    d[axis] = 0.4 * sign
    d[front] = 1.0
    d[right] = 0.3
    d /= np.linalg.norm(d)
    dist = 1.05 * radius / np.sin(fov / 2)
    return tuple(float(c) for c in center + dist * d), tuple(float(c) for c in center)


# -- viser ----------------------------------------------------------------------

def _server(viser, host, port):
    """A ViserServer without viser's own banner (the command prints the address)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        return viser.ViserServer(host=host, port=port, verbose=False)


def _stop(server):
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def _viser():
    try:
        import viser
    except ImportError:
        raise ViewError(f"the viewer needs viser, which is not installed: {EXTRA_HINT}") from None
    return viser


def _add_node(scene, n: Node):
    if n.kind == "frustum":
        return scene.add_camera_frustum(n.name, fov=n.fov, aspect=n.aspect, scale=n.scale, color=n.color,
                                        wxyz=n.wxyz, position=n.position, visible=n.visible,
                                        thickness=0.01 * n.scale)
    if n.kind == "lines":
        return scene.add_line_segments(n.name, n.points, colors=n.color, position=n.position,
                                       visible=n.visible, thickness=1.0, thickness_units="screen")
    if n.kind == "wireframe":
        return scene.add_mesh_simple(n.name, n.vertices, n.faces, color=n.color, wireframe=True,
                                     position=n.position, visible=n.visible)
    if n.colors is not None:  # per-vertex colours: through trimesh (a GLB)
        import trimesh

        tm = trimesh.Trimesh(n.vertices, n.faces, vertex_colors=n.colors, process=False)
        return scene.add_mesh_trimesh(n.name, tm, position=n.position, visible=n.visible)
    return scene.add_mesh_simple(n.name, n.vertices, n.faces, color=n.color, opacity=n.opacity,
                                 side="double", flat_shading=False, position=n.position, visible=n.visible)


def build_scene(server, data: ViewData, mode="shaded", reference="beside", cameras=True, snapshot=None,
                up="+y") -> tuple:
    """Add the scene of ``data`` to a ``viser.ViserServer``; ``(nodes, handles)``
    (handles by node name)."""
    nodes = scene_nodes(data, mode, reference, cameras, snapshot, up)
    server.scene.set_up_direction(up)
    handles = {n.name: _add_node(server.scene, n) for n in nodes}
    pos, look = initial_camera(data, reference, up=up)
    server.initial_camera.fov = float(np.radians(50.0))
    server.initial_camera.position = pos
    server.initial_camera.look_at = look
    return nodes, handles


def _apply(nodes, handles, data, state) -> None:
    set_visibility(nodes, data, state["mode"], state["reference"], state["cameras"], state["snapshot"])
    for n in nodes:
        h = handles[n.name]
        if h.visible != n.visible:
            h.visible = n.visible


def write_html(data: ViewData, out: str, mode="shaded", reference="beside", cameras=True, up="+y",
               evolution=True) -> dict:
    """A self-contained static page of the scene (viser's client and the
    scene inlined): orbit and zoom, the chosen mode and reference placement;
    for a run with snapshots and ``evolution``, a playback (play button and
    time slider) from the first snapshot to the final mesh."""
    viser = _viser()
    server = _server(viser, "127.0.0.1", _free_port())
    try:
        play = evolution and bool(data.snapshots)
        nodes, handles = build_scene(server, data, mode, reference, cameras, 0 if play else None, up)
        serializer = server.get_scene_serializer()
        if play:
            state = dict(mode=mode, reference=reference, cameras=cameras, snapshot=0)
            for k in list(range(1, len(data.snapshots))) + [None]:
                serializer.insert_sleep(FRAME_SECONDS)
                state["snapshot"] = k
                _apply(nodes, handles, data, state)
            serializer.insert_sleep(3 * FRAME_SECONDS)  # the final mesh stays a while before the loop
        page = serializer.as_html()
    finally:
        _stop(server)
    if re.search(r"""(src|href)=["']?(https?:)?//""", page):
        raise RuntimeError("the static page would load an external URL")  # viser's client is meant to be inline
    d = os.path.dirname(os.path.abspath(out))
    os.makedirs(d, exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(page)
    os.replace(tmp, out)
    return summary(data, nodes)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gui(server, nodes, handles, data, state) -> dict:
    """The live viewer's panel; its controls by name (mode, reference,
    cameras, snapshot, play), which change ``state`` and the handles'
    visibility."""
    gui = server.gui
    lock = threading.Lock()

    def update(_=None):
        with lock:
            _apply(nodes, handles, data, state)

    mode = gui.add_dropdown("Mode", MODES, initial_value=state["mode"])
    controls = {"mode": mode}

    @mode.on_update
    def _(_):
        state["mode"] = mode.value
        update()

    if data.reference is not None:
        ref = controls["reference"] = gui.add_dropdown("Reference", REFERENCE_PLACEMENTS,
                                                       initial_value=state["reference"])

        @ref.on_update
        def _(_):
            state["reference"] = ref.value
            update()

    if data.cameras:
        cams = controls["cameras"] = gui.add_checkbox(f"Cameras ({len(data.cameras)})",
                                                      initial_value=state["cameras"])

        @cams.on_update
        def _(_):
            state["cameras"] = cams.value
            update()

    if data.snapshots:
        n = len(data.snapshots)
        label = gui.add_text("Iteration", initial_value="final", disabled=True)
        slider = gui.add_slider("Snapshot", min=0, max=n, step=1, initial_value=n)
        play = gui.add_button("Play")
        controls.update(snapshot=slider, play=play)
        playing = threading.Event()

        @slider.on_update
        def _(_):
            k = int(slider.value)
            state["snapshot"] = None if k >= n else k
            label.value = "final" if k >= n else str(data.snapshots[k][0])
            update()

        def run():
            if int(slider.value) >= n:
                slider.value = 0
            while playing.is_set() and int(slider.value) < n:
                time.sleep(FRAME_SECONDS)
                if playing.is_set():
                    slider.value = int(slider.value) + 1
            playing.clear()
            play.label = "Play"

        @play.on_click
        def _(_):
            if playing.is_set():
                playing.clear()
                return
            playing.set()
            play.label = "Pause"
            threading.Thread(target=run, daemon=True).start()

    return controls


def serve(data: ViewData, host="127.0.0.1", port=8080, mode="shaded", reference="beside", cameras=True,
          up="+y", open_browser=True, ready=None):
    """Run the interactive viewer until interrupted (Ctrl-C). ``ready(url)``
    is called once it listens (default: print the address)."""
    viser = _viser()
    try:
        server = _server(viser, host, port)
    except OSError as e:
        raise ViewError(f"--port: cannot listen on {host}:{port} ({e.strerror or e})") from None
    try:
        nodes, handles = build_scene(server, data, mode, reference, cameras, None, up)
        state = dict(mode=mode, reference=reference, cameras=cameras, snapshot=None)
        _gui(server, nodes, handles, data, state)
        url = f"http://{host}:{server.get_port()}"
        (ready or (lambda u: print(f"viewer on {u} (Ctrl-C to stop)", flush=True)))(url)
        if open_browser:
            import webbrowser

            try:
                webbrowser.open(url)
            except Exception:  # no browser on this machine: the address is printed
                pass
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        _stop(server)
