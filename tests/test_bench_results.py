"""The benchmarks' data (docs/results/*.csv) and the tables generated from
it: regenerating from the CSVs alone reproduces the committed tables, and
the run identity the benchmarks compare runs by is the library's."""

import filecmp
import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "docs", "results")
DOC = os.path.join(ROOT, "docs", "benchmarks.md")
#: the scripts whose --tables write the tables generated from docs/results
SCRIPTS = ("bench_extract.py", "bench_mesh_extract.py", "bench_fit_timing.py", "bench_fit_quality.py",
           "bench_edge_sites.py", "bench_plugin.py", "bench_octree.py", "bench_untangle.py", "compare_kaolin_tets.py",
           "bench_imperfect.py", "bench_color.py")


def _regenerate(tmp_path):
    results, doc = tmp_path / "results", tmp_path / "benchmarks.md"
    results.mkdir()
    for name in os.listdir(RESULTS):
        if name.endswith(".csv"):
            shutil.copy(os.path.join(RESULTS, name), results / name)
    shutil.copy(DOC, doc)
    env = dict(os.environ, PYTHONPATH=ROOT)
    for script in SCRIPTS:
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", script), "--tables", "--results", str(results),
                        "--doc", str(doc)], check=True, env=env, capture_output=True, text=True)
    return results, doc


def test_tables_are_what_the_csvs_give(tmp_path):
    results, doc = _regenerate(tmp_path)
    tables = sorted(n for n in os.listdir(results) if n.endswith(".md"))
    committed = sorted(n for n in os.listdir(RESULTS) if n.endswith(".md"))
    assert tables == committed and tables, (tables, committed)
    for name in tables:
        assert filecmp.cmp(results / name, os.path.join(RESULTS, name), shallow=False), \
            f"docs/results/{name} is not what its CSV gives: run the script's --tables"
    assert doc.read_text() == open(DOC).read(), "docs/benchmarks.md's generated sections differ from the CSVs'"


def test_a_changed_measurement_changes_its_tables(tmp_path):
    path = os.path.join(RESULTS, "fit_quality.csv")
    lines = open(path).read().splitlines()
    header = lines[0].split(",")
    # a row of the headline options: its CD shows in both tables
    i = next(k for k, ln in enumerate(lines[1:], 1) if ln.split(",")[header.index("views")] == "64"
             and ln.split(",")[header.index("depth_loss")] == "norm" and ln.split(",")[header.index("w_dev")] == "0.5")
    cells = lines[i].split(",")
    cells[header.index("cd")] = "0.000123456"
    lines[i] = ",".join(cells)
    (tmp_path / "src").mkdir()
    changed = tmp_path / "src" / "fit_quality.csv"
    changed.write_text("\n".join(lines) + "\n")
    results, doc = tmp_path / "results", tmp_path / "benchmarks.md"
    results.mkdir()
    shutil.copy(changed, results / "fit_quality.csv")
    shutil.copy(DOC, doc)
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "bench_fit_quality.py"), "--tables", "--results",
                    str(results), "--doc", str(doc)], check=True, env=dict(os.environ, PYTHONPATH=ROOT),
                   capture_output=True)
    assert "0.000123" in (results / "fit_quality.md").read_text()
    assert "0.000123" in doc.read_text() and "0.000123" not in open(DOC).read()


@pytest.mark.slow
def test_run_identity_is_what_a_run_records(tmp_path):
    from mi_flexicubes import resources
    from mi_flexicubes.fit import FitConfig, fit
    from mi_flexicubes.recon.rundir import run_identity

    cfg = FitConfig(res=8, iters=2, views=2, image_size=16, batch=1, spp=1, snapshot_every=0, checkpoint_every=1)
    out = tmp_path / "run"
    fit(resources.demo_mesh(), str(out), cfg, progress=False)
    recorded = json.loads((out / "run.json").read_text())["run"]
    assert recorded == run_identity(resources.demo_mesh(), cfg)
    # iterations and output options are not part of it; an optimisation option is
    assert recorded == run_identity(resources.demo_mesh(), FitConfig(**{**cfg.__dict__, "iters": 7, "tets": True}))
    assert recorded != run_identity(resources.demo_mesh(), FitConfig(**{**cfg.__dict__, "seed": 1}))


@pytest.mark.parametrize("args, flag", [(["--fit-grids", "64", "64x"], "--fit-grids"),
                                        (["--fit-grids", "1r"], "--fit-grids"),
                                        (["--fit-mesh", "no_such_mesh"], "--fit-mesh"),
                                        (["--fit-image-size", "4"], "--fit-image-size"),
                                        (["--fit-iters", "-5"], "--fit-iters"),
                                        (["--meshes", "no_such_mesh"], "--meshes")])
def test_octree_benchmark_refuses_bad_fit_options_in_one_line(args, flag):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "bench_octree.py"), *args],
                       env=dict(os.environ, PYTHONPATH=ROOT), capture_output=True, text=True, timeout=120)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert last.startswith("bench_octree.py: error: " + flag) and "expected" in last, last
