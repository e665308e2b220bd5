"""Packaging: runtime dependencies declared, package data shipped and found."""

import ast
import fnmatch
import functools
import hashlib
import importlib.metadata
import json
import os
import re
import sys
import tomllib

import pytest

from mi_flexicubes import resources

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, "mi_flexicubes")
with open(os.path.join(ROOT, "pyproject.toml"), "rb") as _fh:
    PYPROJECT = tomllib.load(_fh)

#: import name -> distribution name, where they differ and the distribution
#: may not be installed here to say so itself
IMPORT_TO_DIST = {"PIL": "pillow", "yaml": "pyyaml", "cv2": "opencv-python", "skimage": "scikit-image",
                  "sklearn": "scikit-learn", "Imath": "openexr", "charset_normalizer": "charset-normalizer"}
#: distributions that runtime code needs without importing them itself:
#: trimesh imports them to load OBJ files with UVs (pillow) and text files
#: that are not UTF-8 (charset-normalizer)
INDIRECT = ("pillow", "charset-normalizer")
#: modules whose imports may come from an optional extra (imported only where
#: used, with a message naming the extra when missing)
EXTRA_MODULES = {"view.py": "view"}


def _norm(name):
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared(extra=None):
    deps = list(PYPROJECT["project"]["dependencies"])
    if extra:
        deps += PYPROJECT["project"]["optional-dependencies"][extra]
    return {_norm(re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", d).group()) for d in deps}


def _sources():
    for d, _, files in os.walk(PKG):
        for f in sorted(files):
            if f.endswith(".py"):
                yield os.path.join(d, f)


def _imports(path):
    """Top-level names of the absolute imports in ``path``, anywhere in it."""
    with open(path, encoding="utf-8") as fh:
        tree = ast.parse(fh.read(), path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            yield node.module.split(".")[0], node.lineno


@functools.cache
def _installed():
    return importlib.metadata.packages_distributions()


def _dists(name):
    found = _installed().get(name, [])
    return {_norm(d) for d in found} | {_norm(IMPORT_TO_DIST.get(name, name))}


def test_runtime_imports_are_declared():
    missing = {}  # import name -> first place
    for path in _sources():
        extra = EXTRA_MODULES.get(os.path.relpath(path, PKG))
        declared = _declared(extra)
        for name, line in _imports(path):
            if name in sys.stdlib_module_names or name == "mi_flexicubes":
                continue
            if not _dists(name) & declared:
                missing.setdefault(name, f"{os.path.relpath(path, ROOT)}:{line}")
    assert not missing, "not in [project.dependencies]: " + ", ".join(f"{n} ({p})" for n, p in missing.items())


def test_extras_are_imported_lazily():
    """An extra's imports sit inside functions: the module imports without it."""
    for rel, extra in EXTRA_MODULES.items():
        with open(os.path.join(PKG, rel), encoding="utf-8") as fh:
            tree = ast.parse(fh.read())
        extra_names = _declared(extra) - _declared()
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        names = {_norm((a.name if isinstance(n, ast.Import) else n.module or "").split(".")[0])
                 for n in top for a in n.names}
        assert not names & extra_names, f"{rel} imports {names & extra_names} at module level"


def test_indirect_runtime_dependencies_are_declared():
    missing = [d for d in INDIRECT if d not in _declared()]
    assert not missing, f"not in [project.dependencies]: {', '.join(missing)}"


def test_reference_meshes_load(tmp_path):
    from mi_flexicubes.fit import load_reference_mesh

    v, f, _, _ = load_reference_mesh(resources.demo_mesh())  # UVs: pillow
    assert len(f) == 5856
    latin1 = tmp_path / "latin1.obj"  # not UTF-8: charset-normalizer
    latin1.write_bytes(b"# caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    v, f, _, _ = load_reference_mesh(str(latin1))
    assert v.shape == (4, 3) and f.shape == (4, 3)


def _packaged(name):
    """Whether setuptools' package list or discovery in pyproject takes ``name``."""
    cfg = PYPROJECT["tool"]["setuptools"]
    if "packages" in cfg and isinstance(cfg["packages"], list):
        return name in cfg["packages"]
    find = cfg.get("packages", {}).get("find", {})
    include, exclude = find.get("include", ["*"]), find.get("exclude", [])
    if not find.get("namespaces", True) and not os.path.isfile(os.path.join(ROOT, *name.split("."), "__init__.py")):
        return False
    return any(fnmatch.fnmatch(name, p) for p in include) and not any(fnmatch.fnmatch(name, p) for p in exclude)


def test_every_package_folder_ships():
    folders = {os.path.relpath(d, ROOT).replace(os.sep, ".") for d, _, files in os.walk(PKG)
               if any(f.endswith(".py") for f in files)}
    assert "mi_flexicubes.resources" in folders
    missing = sorted(f for f in folders if not _packaged(f))
    assert not missing, f"not packaged by pyproject's [tool.setuptools]: {', '.join(missing)}"


def test_resources_are_package_data():
    patterns = PYPROJECT["tool"]["setuptools"].get("package-data", {}).get("mi_flexicubes.resources", [])
    here = os.path.dirname(resources.__file__)
    data = [f for f in os.listdir(here) if not f.endswith(".py") and f != "__pycache__"]
    assert set(resources.NAMES) <= set(data)
    undeclared = [f for f in data if not any(fnmatch.fnmatch(f, p) for p in patterns)]
    assert not undeclared, f"not in [tool.setuptools.package-data]: {', '.join(undeclared)}"


def test_resource_paths():
    assert os.path.basename(resources.demo_mesh()) == "spot.obj" and os.path.isfile(resources.demo_mesh())
    assert os.path.basename(resources.rig()) == "rig.json"
    with open(resources.rig()) as fh:
        assert json.load(fh)["layout"] == "fibonacci"
    for name in resources.NAMES:
        assert os.path.isfile(resources.path(name))
    with pytest.raises(ValueError, match="no bundled file 'nope.obj'"):
        resources.path("nope.obj")


def test_demo_mesh_matches_manifest():
    with open(os.path.join(os.path.dirname(resources.__file__), "MANIFEST.md"), encoding="utf-8") as fh:
        listed = re.search(r"`spot.obj`.*sha256 `([0-9a-f]{64})`", fh.read()).group(1)
    with open(resources.demo_mesh(), "rb") as fh:
        assert hashlib.sha256(fh.read()).hexdigest() == listed


def test_runtime_paths_stay_inside_the_package():
    """Paths into the source tree (tests/, scenes/) do not exist where the
    package is installed: runtime code reaches its data through resources."""
    bad = []
    for path in _sources():
        with open(path, encoding="utf-8") as fh:
            tree = ast.parse(fh.read(), path)
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "join":
                if any(isinstance(a, ast.Constant) and a.value in ("tests", "scenes") for a in node.args):
                    bad.append(f"{os.path.relpath(path, ROOT)}:{node.lineno}")
    assert not bad, f"paths outside the package: {', '.join(bad)}"


def test_ci_runs_the_demo_runtime_only_and_from_a_wheel():
    with open(os.path.join(ROOT, ".ci", "run")) as fh:
        ci = fh.read()
    tests = ci.index("bash scripts/setup.sh --test")
    runtime = re.search(r"^bash scripts/setup\.sh$", ci, re.M)
    assert runtime and runtime.start() < tests, "CI runs no runtime-only `bash scripts/setup.sh` before the tests"
    assert "pip wheel" in ci[:tests] and "pip install" in ci[:tests], "CI installs no wheel before the tests"
    demos = re.findall(r"bin/mi-flexicubes\"? .*demo", ci[:tests])
    assert len(demos) >= 2, "CI runs the demo from .venv and from the wheel before the tests"
