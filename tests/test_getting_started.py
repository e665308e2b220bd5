"""docs/getting-started.md: its commands run as written (at smaller sizes),
each exits 0 and writes what the page says."""

import os
import re
import shlex
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGE = os.path.join(ROOT, "docs", "getting-started.md")

#: the sizes the test runs at instead of the page's (same flags, smaller values)
SMALLER = {"demo": ["--iters", "100", "--res", "24", "--image-size", "48"],
           "fit": ["--res", "16", "--iters", "20", "--views", "4", "--image-size", "32"],
           "extract": ["--res", "24"]}


def _commands():
    blocks = re.findall(r"```bash\n(.*?)```", open(PAGE).read(), re.S)
    return [ln.strip() for b in blocks for ln in b.splitlines() if ln.strip()]


def _smaller(argv):
    cmd = argv[0]
    out, i = [], 0
    replace = dict(zip(SMALLER.get(cmd, [])[::2], SMALLER.get(cmd, [])[1::2]))
    while i < len(argv):
        if argv[i] in replace:
            out += [argv[i], replace.pop(argv[i])]
            i += 2
        else:
            out.append(argv[i])
            i += 1
    for flag, value in replace.items():
        out += [flag, value]
    return out


def test_the_page_lists_the_steps():
    cmds = _commands()
    assert cmds[0] == "bash scripts/setup.sh"
    assert any(c.startswith(".venv/bin/mi-flexicubes demo") for c in cmds)
    assert any(" view " in c for c in cmds) and any(" render " in c for c in cmds)


@pytest.mark.slow
def test_the_commands_run(tmp_path):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    ran = 0
    for line in _commands():
        if line.startswith(".venv/bin/python -c "):
            os.makedirs(tmp_path / "out", exist_ok=True)
            r = subprocess.run([sys.executable, "-c", shlex.split(line)[2]], cwd=tmp_path, env=env,
                               capture_output=True, text=True, timeout=300)
            assert r.returncode == 0, (line, r.stderr[-2000:])
            continue
        if not line.startswith(".venv/bin/mi-flexicubes"):
            continue  # the install steps: this environment is installed
        argv = _smaller(shlex.split(line)[1:])
        argv = [os.path.join(ROOT, a) if a.startswith("mi_flexicubes/") else a for a in argv]
        if argv[0] == "view" and "--html" not in argv:
            continue  # serves until stopped
        if argv[0] == "view":
            try:
                import viser  # noqa: F401
            except ImportError:
                continue  # the optional extra; tests/test_view.py says so
        r = subprocess.run([sys.executable, "-m", "mi_flexicubes", *argv], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, (line, r.stderr[-2000:])
        ran += 1
    assert ran >= 4
    out = tmp_path / "out"
    for name in ("demo/mesh.ply", "demo/evolution.png", "demo/losses.png", "demo/renders/view_000.png",
                 "demo/turntable.png", "mine/mesh.ply", "spot_fc.ply", "ellipsoid.ply"):
        assert (out / name).is_file(), name
