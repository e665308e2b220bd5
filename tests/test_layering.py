"""The package's layers (docs/architecture.md): every module imports only
modules of its own or a lower layer, imports form no cycle, and no module
uses another's ``_private`` names."""

import ast
import os

import pytest

PKG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "mi_flexicubes")

#: lowest first; a module may import from its own layer and the ones before
LAYERS = [
    ("foundations", {"tables", "grid", "kernels", "resources", "sdf", "closest_point", "mesh_sdf", "qef", "mesh",
                     "untangle", "variant"}),
    ("inputs and images", {"inputs", "bubbles", "kaolin_layout", "render", "pictures", "floaters", "slivers"}),
    ("extraction", {"extract"}),
    ("tetrahedra", {"tetmesh"}),
    ("grid extractor", {"flexicubes"}),
    ("octree, metrics, viewer, mesh grids", {"octree", "metrics", "view", "mesh_grid"}),
    ("Mitsuba shape", {"shape"}),
    ("reconstruction: options, run folders, progress", {"recon", "recon.config", "recon.rundir",
                                                        "recon.progress"}),
    ("reconstruction: cameras, references, losses, appearance, diagnostics", {
        "recon.cameras", "recon.formats", "recon.appearance", "recon.references", "recon.losses",
        "recon.diagnostics", "recon.corrupt"}),
    ("reconstruction: the loop and the outputs", {"recon.loop", "recon.outputs"}),
    ("reconstruction: the run", {"recon.run"}),
    ("reconstruction", {"fit"}),
    ("entry points", {"cli", "__init__", "__main__"}),
]


def _modules():
    out = {}
    for root, _, files in os.walk(PKG):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(root, name)
                rel = os.path.relpath(path, PKG)[:-3].replace(os.sep, ".")
                out[rel[:-len(".__init__")] if rel.endswith(".__init__") else rel] = path
    return out


def _imports(module, path, modules):
    """``(imported module, names)`` for each import of a package module."""
    tree = ast.parse(open(path).read())
    package = module.split(".")[:-1] if not path.endswith("__init__.py") else module.split(".")
    package = [p for p in package if p != "__init__"]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            elif node.module and node.module.startswith("mi_flexicubes"):
                target = node.module[len("mi_flexicubes."):] if "." in node.module else ""
            else:
                continue
            names = [a.name for a in node.names]
            if not target or target not in modules:
                # ``from . import shape`` imports modules; ``from . import __version__`` a name
                for n in names:
                    sub = ".".join([t for t in (target, n) if t])
                    out.append((sub, []) if sub in modules else ("__init__", [n]))
            else:
                out.append((target, names))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("mi_flexicubes."):
                    out.append((a.name[len("mi_flexicubes."):], []))
    return out


def _layer_of():
    return {m: i for i, (_, ms) in enumerate(LAYERS) for m in ms}


def test_every_module_has_a_layer():
    assert set(_modules()) == set(_layer_of()), set(_modules()) ^ set(_layer_of())


def test_no_upward_imports_and_no_private_names():
    modules, layer = _modules(), _layer_of()
    problems = []
    for m, path in modules.items():
        for target, names in _imports(m, path, modules):
            if target == m:
                continue
            if layer.get(target, -1) > layer[m]:
                problems.append(f"{m} (layer {layer[m]}) imports {target} (layer {layer[target]})")
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                problems.append(f"{m} imports private names {private} from {target}")
    assert not problems, "\n".join(problems)


def test_no_import_cycles():
    modules = _modules()
    graph = {m: {t for t, _ in _imports(m, p, modules) if t != m and t in modules} for m, p in modules.items()}
    graph["__init__"] = set()  # the package's own namespace: everything may read its names
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for t in graph[m]:
            if state.get(t) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack + [m, t]))
            if t not in state:
                visit(t, stack + [m])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [])


def test_the_checks_catch_a_violation(tmp_path, monkeypatch):
    """An upward import and a private name are reported (the rule works)."""
    fake = {"grid": str(tmp_path / "grid.py"), "fit": str(tmp_path / "fit.py")}
    (tmp_path / "grid.py").write_text("from .fit import _helper\n")
    (tmp_path / "fit.py").write_text("")
    found = _imports("grid", fake["grid"], fake)
    assert found == [("fit", ["_helper"])]
    layer = _layer_of()
    assert layer["fit"] > layer["grid"]


def test_no_private_attributes_of_other_modules():
    """``from . import pictures as P`` then ``P._Caster``: a private name
    reached through a module imported whole is as private as an imported one."""
    modules = _modules()
    problems = []
    for m, path in modules.items():
        tree = ast.parse(open(path).read())
        package = [p for p in (m.split(".")[:-1] if not path.endswith("__init__.py") else m.split("."))]
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[:len(package) - (node.level - 1)]
                for a in node.names:
                    target = ".".join(base + ([node.module] if node.module else []) + [a.name])
                    if target in modules and target != m:
                        aliases[a.asname or a.name] = target
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                problems.append(f"{m}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not problems, "\n".join(problems)
