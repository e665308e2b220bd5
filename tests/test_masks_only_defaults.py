"""Masks-only fits have defaults of their own (``config.AUTO``): views and
batch left at "auto" take their values from whether the fit uses depth,
for a reference mesh (``--no-depth``) and for an image folder without
depth; what the user gives is kept, and the same command resumes."""

import argparse
import json
from dataclasses import replace

import numpy as np
import pytest

from mi_flexicubes import resources
from mi_flexicubes.fit import FitConfig, Reconstruction, RunError
from mi_flexicubes.recon.config import AUTO, add_arguments, from_arguments, resolved, validate

SPOT = resources.demo_mesh()


def small(**kw):
    base = dict(res=16, iters=2, image_size=32, spp=1, checkpoint_every=1, snapshot_every=0)
    base.update(kw)
    return FitConfig(**base)


def test_auto_options_resolve_by_depth():
    cfg = validate(FitConfig())
    assert cfg.views is None and cfg.batch is None  # validation keeps "auto"
    with_depth, masks_only = resolved(cfg), resolved(replace(cfg, depth=False))
    assert (with_depth.views, with_depth.batch) == (8, 4)
    assert (masks_only.views, masks_only.batch) == (64, 8)
    assert resolved(cfg, depth=False).batch == 8  # an image folder without depth
    # given values are kept whatever the depth
    given = replace(cfg, depth=False, views=5, batch=2)
    assert (resolved(given).views, resolved(given).batch) == (5, 2)
    assert set(AUTO) == {"views", "batch"}


def test_auto_options_in_the_command_line():
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    helps = {a.dest: a.help for a in ap._actions}
    assert "(default: 8 with depth, 64 masks only)" in helps["views"]
    assert "8 masks only" in helps["batch"]
    assert from_arguments(ap.parse_args([])).views is None
    assert from_arguments(ap.parse_args(["--views", "12"])).views == 12
    with pytest.raises(ValueError, match="views: expected an integer >= 1"):
        from_arguments(ap.parse_args(["--views", "0"]))


@pytest.mark.slow
def test_masks_only_fit_of_a_mesh_uses_its_defaults_and_resumes(tmp_path):
    out = tmp_path / "run"
    rec = Reconstruction(SPOT, str(out), small(depth=False))
    assert len(rec.cameras) == 64 and rec.cfg.views == 64 and rec.cfg.batch == 8
    assert rec.loop.cfg.batch == 8
    rec.run(progress=False)
    rec.finish()
    # run.json keeps the options as given, metrics.json the values used
    assert json.loads((out / "run.json").read_text())["run"]["config"]["batch"] is None
    rep = json.loads((out / "metrics.json").read_text())
    assert rep["config"]["views"] == 64 and rep["config"]["batch"] == 8
    again = Reconstruction(SPOT, str(out), small(depth=False, iters=3), resume=True)
    assert again.loop.start == 2 and again.cfg.batch == 8
    # the value the auto option took, given as a flag, is another run: the
    # message says the run left it to the default
    with pytest.raises(RunError, match=r"batch auto \(the flag left out\) there, 8 here"):
        Reconstruction(SPOT, str(out), small(depth=False, iters=3, batch=8), resume=True)
    # with depth the defaults stay those of the paper's benchmark
    rec = Reconstruction(SPOT, str(tmp_path / "depth"), small())
    assert len(rec.cameras) == 8 and rec.cfg.batch == 4


@pytest.mark.slow
def test_image_folder_without_depth_is_fitted_with_the_masks_only_batch(tmp_path):
    first = tmp_path / "first"
    from helpers import mask_folder

    first_rec = Reconstruction(SPOT, str(first), small(views=10))
    folder = mask_folder(first_rec, tmp_path / "images")
    fitted = Reconstruction(str(folder), str(tmp_path / "out"), small())
    assert fitted.ref_depth is None and fitted.cfg.batch == 8
    # the config records what the folder gave: its views, no depth
    assert fitted.cfg.views == 10 and fitted.cfg.depth is False
    # the masks of the fit's own references (channels depth and mask) are their mask channel
    assert np.allclose(fitted.ref_mask[2], first_rec.ref_mask[2])
    given = Reconstruction(str(folder), str(tmp_path / "given"), small(batch=3))
    assert given.cfg.batch == 3
    # no more views per iteration than there are to train on
    assert Reconstruction(str(folder), str(tmp_path / "many"), small(batch=100)).cfg.batch == 10
