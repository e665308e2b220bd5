"""The main job: `mi-flexicubes demo` and `extract`, and the README's commands."""

import json
import os
import re

import numpy as np
import pytest
import trimesh

from mi_flexicubes.cli import main

ROOT = os.path.dirname(os.path.dirname(__file__))


def test_shapes_writes_closed_meshes(tmp_path, capsys):
    assert main(["shapes", "--res", "16", "--out", str(tmp_path)]) == 0
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert set(stats) == {"torus.ply", "sphere.ply", "cube_qef.ply"}
    for name, st in stats.items():
        tm = trimesh.load(tmp_path / name, process=False)
        assert len(tm.faces) == st["faces"] > 0
        tm.merge_vertices()
        assert tm.is_watertight and tm.volume > 0
    assert "all meshes closed" in capsys.readouterr().out


def test_extract_command(tmp_path, capsys):
    out = tmp_path / "m.ply"
    assert main(["extract", "--shape", "torus", "--res", "12", "--out", str(out)]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["watertight"] and out.exists() and not (tmp_path / "m.ply.tmp").exists()
    # on an adaptive octree: more triangles where the torus curves, still closed
    assert main(["extract", "--shape", "torus", "--res", "12", "--levels", "1", "--tol", "0.02",
                 "--out", str(tmp_path / "a.ply")]) == 0
    sa = json.loads(capsys.readouterr().out)
    assert sa["watertight"] and sa["winding_consistent"] and sa["faces"] > st["faces"]
    exact = 2 * np.pi ** 2 * 0.5 * 0.2 ** 2  # the built-in torus: major 0.5, minor 0.2
    assert abs(sa["volume"] - exact) < 0.5 * abs(st["volume"] - exact)


def test_readme_commands_and_ci_agree():
    readme = open(os.path.join(ROOT, "README.md")).read()
    cmds = re.findall(r"^bash scripts/setup\.sh.*$", readme, re.M)
    assert len(cmds) == 2
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert cmds[1] in ci


@pytest.mark.slow

def test_demo_reconstructs(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--res", "24", "--iters", "100", "--image-size", "48", "--out", str(out)]) == 0
    assert "demo ok" in capsys.readouterr().out
    assert (out / "mesh.ply").exists() and (out / "metrics.json").exists()


def test_readme_python_snippet_runs(tmp_path, monkeypatch):
    readme = open(os.path.join(ROOT, "README.md")).read()
    code = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    assert (tmp_path / "sphere.ply").stat().st_size > 0
