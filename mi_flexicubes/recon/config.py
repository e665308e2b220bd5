"""The options of a reconstruction, declared once.

:class:`FitConfig` is a dataclass whose fields carry their help text and
bounds (``dataclasses.field(metadata=...)``). From them come

* :func:`validate`, the only validator, used by the library
  (:class:`~mi_flexicubes.fit.Reconstruction`), the command line and the
  benchmark scripts; it raises :class:`ConfigError` naming the option;
* :func:`add_arguments`, the command line's flags (``--image-size`` for
  ``image_size``, ``--no-depth`` for ``depth``), each with its help and the
  default it shows;
* :func:`from_arguments`, the config of parsed flags.

An option's entry in ``metadata``: ``help``; ``kind`` one of ``int``,
``float``, ``choice``, ``bool``, ``str``, ``ints`` (a list of integers),
``floats`` (``count`` numbers, or none);
``min`` / ``max`` (inclusive) or ``gt`` (exclusive lower bound);
``choices``; ``flag`` (a flag name other than the field's); ``auto`` (the
default is None, "auto": a value that depends on whether the fit uses depth,
described by this text and given by :func:`resolved`).

Masks-only fits (no depth) have defaults of their own, :data:`AUTO`: without
depth the only signal is the silhouettes, so more views see more of the
surface, and more of them per iteration steady its gradient
(docs/benchmarks.md, "Masks only against masks and depth").
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields, replace

from ..grid import MAX_CUBIC_RESOLUTION
from ..extract import SPLITS

#: the accepted values of ``FitConfig.depth_loss`` and ``FitConfig.sdf_loss``
#: (the first is the default)
DEPTH_LOSSES = ("norm", "l2")
SDF_LOSSES = ("grid", "mesh")

#: options that act only on the outputs written at the end, not on the
#: optimisation: a finished run resumed with other values writes them again
OUTPUT_OPTIONS = ("tets", "drop_bubbles", "drop_floaters", "min_iou", "split", "collapse_slivers")


#: the options whose default depends on the depth: (with depth, masks only)
AUTO = {"views": (8, 64), "batch": (4, 8)}


def _opt(default, help, kind=None, **meta):
    kind = kind or {bool: "bool", int: "int", float: "float", str: "str"}[type(default)]
    if kind in ("ints", "floats"):
        return field(default_factory=lambda: tuple(default), metadata=dict(help=help, kind=kind, **meta))
    return field(default=default, metadata=dict(help=help, kind=kind, **meta))


@dataclass
class FitConfig:
    """Options of a reconstruction (:func:`mi_flexicubes.fit.fit`); each
    field's help is the command line's (``mi-flexicubes fit --help``)."""

    res: int = _opt(64, "grid resolution: cubes per axis", min=2, max=MAX_CUBIC_RESOLUTION)
    iters: int = _opt(1000, "optimisation iterations", min=1)
    views: int = _opt(None, "views rendered of a reference mesh (a Fibonacci sphere of cameras)", kind="int",
                      min=1, auto="8 with depth, 64 masks only")
    image_size: int = _opt(128, "width and height of the rendered reference views, in pixels; for an image "
                           "folder the longest side its masks and depth are resampled to (area filtering, "
                           "aspect ratio kept)", min=8, max=4096)
    batch: int = _opt(None, "views rendered per iteration (random subset)", kind="int", min=1,
                      auto="4 with depth, 8 masks only (--no-depth, or an image folder without depth)")
    seed: int = _opt(0, "seed of every random choice (views, samples); the same seed makes the same choices "
                     "(parallel floating-point sums still make two runs differ in the last digits)",
                     min=0, max=2**32 - 1)
    spp: int = _opt(4, "samples per pixel of the mask renders", min=1)
    spp_grad: int = _opt(1, "samples per pixel of the mask renders' gradient", min=1)
    lr_sdf: float = _opt(0.01, "Adam learning rate of the SDF", gt=0.0)
    lr_deform: float = _opt(0.01, "Adam learning rate of the grid deformation", gt=0.0)
    lr_weights: float = _opt(0.01, "Adam learning rate of the weights alpha, beta, gamma", gt=0.0)
    lr_decay: float = _opt(2e-4, "learning rates times 10^(-D * iteration) (the paper's code; 0: constant)",
                           min=0.0)
    w_mask: float = _opt(1.0, "weight of the mask loss (mean absolute difference)", min=0.0)
    w_depth: float = _opt(10.0, "weight of the depth loss", min=0.0)
    depth_loss: str = _opt("norm", "depth term: the per-pixel |difference| averaged over all pixels (norm, "
                           "as the paper's benchmark code) or the mean squared difference on pixels covered "
                           "in both (l2)", kind="choice", choices=DEPTH_LOSSES)
    w_dev: float = _opt(0.5, "weight of the L_dev regulariser (the paper's benchmark code: 0.5; see "
                        "docs/reconstruction.md for the SDF loss)", min=0.0)
    w_sign_start: float = _opt(0.2, "weight of the sign regulariser at the start (decays linearly over the "
                               "first quarter of the iterations)", min=0.0)
    w_sign_end: float = _opt(0.01, "weight of the sign regulariser after the first quarter", min=0.0)
    w_weights: float = _opt(0.1, "weight of the mean |raw alpha, beta| (the paper's benchmark: 0.1)", min=0.0)
    w_sdf: float = _opt(0.0, "weight of the SDF loss against the reference mesh (an open one: the "
                        "shell around it, 3/4 of a cell each side; the paper's benchmark: 2000; 0: off)", min=0.0)
    sdf_loss: str = _opt("grid", "what the SDF loss measures: the interpolated grid SDF (grid) or the signed "
                         "distance to the extracted mesh (mesh, as the paper's benchmark code)",
                         kind="choice", choices=SDF_LOSSES)
    sdf_samples: int = _opt(1000, "SDF-loss points per iteration with --sdf-loss mesh", min=2, max=30000)
    sdf_scale: float = _opt(4.0, "with --sdf-loss grid: fit the grid SDF to this multiple of the reference's "
                            "distance", gt=0.0)
    init: str = _opt("hull", "initial SDF: hull (the visual hull of the training masks, by a vote that a few "
                     "wrong masks do not tunnel through, carved in front of the depth where the fit has depth: "
                     "every part they see, thin ones included, is there from the start), sphere, random, or a "
                     ".npy/.npz SDF file or a mesh file")
    checkpoint_every: int = _opt(100, "iterations between checkpoints (also written at the end)", min=1)
    snapshot_every: int = _opt(50, "iterations between the snapshots of evolution.png (0: none)", min=0)
    depth: bool = _opt(True, "use the depth of the references", flag="no-depth",
                       flag_help="fit the masks only, without the references' depth")
    rig: str = _opt("", "camera rig JSON for a reference mesh (default: the bundled rig)")
    refine_at: tuple = _opt((), "iterations at which to refine the grid adaptively (an octree): the surface "
                            "cells with the largest running image-loss gradient are split", kind="ints")
    refine_fraction: float = _opt(0.3, "share of the surface cells split at each refinement", gt=0.0, max=1.0)
    refine_window: int = _opt(20, "iterations of image-loss gradient averaged before each refinement", min=1)
    tets: bool = _opt(False, "also write OUT/tets.msh, a tetrahedral mesh of the result (Gmsh MSH 2.2)")
    drop_bubbles: bool = _opt(False, "write the final outputs without bubbles (12-triangle closed surfaces "
                              "around single grid vertices of the other sign than all six neighbours)")
    drop_floaters: bool = _opt(True, "write mesh.ply without the connected components that no training view "
                               "supports, nor those smaller than two cells", flag="keep-floaters",
                               flag_help="keep in mesh.ply the connected components that no training view "
                               "supports and those smaller than two cells (removed by default: hidden from every "
                               "view, or seen mostly where the reference masks, and its depth where used, say "
                               "there is no surface; or a bounding box under two cells across, a bubble)")
    split: str = _opt("angle", "how mesh.ply splits each quad into two triangles: angle (the diagonal whose "
                      "triangles have the larger smallest angle) or gamma (the paper's: the larger product of "
                      "the cells' gamma weights)", kind="choice", choices=SPLITS)
    collapse_slivers: bool = _opt(True, "write mesh.ply with the short edges of needle triangles (an angle "
                                  "under 10 degrees, an edge under a quarter cell) collapsed, where the mesh stays "
                                  "a closed manifold (mi_flexicubes.slivers)", flag="keep-slivers",
                                  flag_help="write mesh.ply as extracted, without collapsing the short edges of "
                                  "needle triangles")
    bbox: tuple = _opt((), "the object's box in the reference's coordinates, xmin ymin zmin xmax ymax zmax, "
                       "mapped into the grid's box [-1, 1]^3 with a margin (default: a mesh's bounding box; for "
                       "an image folder the box its format records, else the masks' visual hull)",
                       kind="floats", count=6)
    holdout: int = _opt(0, "hold every K-th view out of training and score the fit's mask IoU on them "
                        "(heldout_mask_iou; 0: none; the val/test splits of transforms files are held out "
                        "always)", min=0)
    masks: str = _opt("", "mask folder of a COLMAP model (default: masks/ next to images/)")
    color: bool = _opt(False, "fit a diffuse colour with the shape, against the photos' RGB (an image folder's "
                       "images; a reference mesh's vertex colours): writes mesh.ply with vertex colours and "
                       "reports PSNR (docs/photogrammetry.md)")
    w_rgb: float = _opt(1.0, "with --color: weight of the RGB loss (mean absolute difference in linear RGB, "
                        "the object on a white background)", min=0.0)
    lr_color: float = _opt(0.05, "with --color: Adam learning rate of the colour field", gt=0.0)
    min_iou: float = _opt(0.3, "the fit fails (exit status 3, outputs kept) when the final mask IoU on the "
                          "training views is below this", min=0.0, max=1.0)


class RunError(ValueError):
    """A reconstruction that cannot start (bad options or reference, output
    folder in use...): one line, naming what is wrong."""


class DivergedError(RunError):
    """A reconstruction that started and lost its result (the surface
    vanished): not the input's fault; the last checkpoint is kept."""


class ConfigError(RunError):
    """An option out of its bounds; ``option`` is the field's name, the
    message starts with it (the command line names the flag instead)."""

    def __init__(self, option: str, expected: str):
        super().__init__(f"{option}: {expected}")
        self.option, self.expected = option, expected


def is_option(name: str) -> bool:
    """Whether ``name`` is a field of :class:`FitConfig`."""
    return name in _FIELDS


def flag(name: str) -> str:
    """The command-line flag of option ``name``."""
    f = _FIELDS[name]
    return "--" + f.metadata.get("flag", name.replace("_", "-"))


def _check_field(f, x) -> None:
    m = f.metadata
    kind = m["kind"]
    if x is None and "auto" in m:
        return
    if kind == "bool":
        if not isinstance(x, bool):
            raise ConfigError(f.name, f"expected True or False, got {x!r}")
        return
    if kind in ("str", "choice"):
        if not isinstance(x, str):
            raise ConfigError(f.name, f"expected a string, got {x!r}")
        if kind == "choice" and x not in m["choices"]:
            raise ConfigError(f.name, f"expected one of {', '.join(map(repr, m['choices']))}, got {x!r}")
        return
    if kind == "ints":
        if not isinstance(x, (tuple, list)) or not all(isinstance(i, int) and not isinstance(i, bool) for i in x):
            raise ConfigError(f.name, f"expected a list of integers, got {x!r}")
        return
    if kind == "floats":
        n = m["count"]
        if not isinstance(x, (tuple, list)) or len(x) not in (0, n) or not all(
                isinstance(i, (int, float)) and not isinstance(i, bool) and math.isfinite(i) for i in x):
            raise ConfigError(f.name, f"expected {n} finite numbers (or none), got {x!r}")
        return
    if kind == "int" and (isinstance(x, bool) or not isinstance(x, int)):
        raise ConfigError(f.name, f"expected an integer, got {x!r}")
    if kind == "float" and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
        raise ConfigError(f.name, f"expected a finite number, got {x!r}")
    lo, hi, gt = (m.get(k) if m.get(k) is None else f"{m.get(k):g}" if kind == "float" else m.get(k)
                  for k in ("min", "max", "gt"))
    what = "an integer" if kind == "int" else "a number"
    if gt is not None and not x > m["gt"]:
        raise ConfigError(f.name, f"expected {what} > {gt}" + (f" and <= {hi}" if hi is not None else "")
                          + f", got {x!r}")
    if lo is not None and x < m["min"] or hi is not None and x > m["max"]:
        bounds = f"in [{lo}, {hi}]" if lo is not None and hi is not None else (
            f">= {lo}" if lo is not None else f"<= {hi}")
        raise ConfigError(f.name, f"expected {what} {bounds}, got {x!r}")


def validate(cfg: FitConfig) -> FitConfig:
    """Check every option and the rules between them; returns ``cfg`` with
    ``refine_at`` as a sorted tuple. Raises :class:`ConfigError`."""
    if not isinstance(cfg, FitConfig):
        raise ConfigError("cfg", f"expected a FitConfig, got {type(cfg).__name__}")
    for f in fields(FitConfig):
        _check_field(f, getattr(cfg, f.name))
    cfg = replace(cfg, refine_at=tuple(sorted(int(r) for r in cfg.refine_at)),
                  bbox=tuple(float(b) for b in cfg.bbox))
    if cfg.bbox and not all(cfg.bbox[k + 3] > cfg.bbox[k] for k in range(3)):
        raise ConfigError("bbox", f"expected xmin ymin zmin xmax ymax zmax with each max > its min, "
                          f"got {list(cfg.bbox)}")
    if cfg.holdout == 1:
        raise ConfigError("holdout", "expected 0 (none) or K >= 2 (every K-th view held out), got 1: "
                          "that holds out every view")
    if cfg.masks and not os.path.isdir(cfg.masks):
        raise ConfigError("masks", f"expected an existing folder of masks, got {cfg.masks!r}")
    if any(r < 1 or r >= cfg.iters for r in cfg.refine_at):
        raise ConfigError("refine_at", f"expected iterations in [1, {cfg.iters}) (iters {cfg.iters}), "
                          f"got {list(cfg.refine_at)}")
    if len(set(cfg.refine_at)) != len(cfg.refine_at):
        raise ConfigError("refine_at", f"expected distinct iterations, got {list(cfg.refine_at)}")
    if cfg.init not in ("sphere", "random", "hull") and not os.path.isfile(cfg.init):
        raise ConfigError("init", f"expected 'sphere', 'random', 'hull' or an existing .npy/.npz or mesh file, "
                          f"got {cfg.init!r}")
    if cfg.rig and not os.path.isfile(cfg.rig):
        raise ConfigError("rig", f"expected an existing camera rig JSON file, got {cfg.rig!r}")
    if cfg.sdf_loss == "mesh" and cfg.sdf_scale != FitConfig.sdf_scale:
        raise ConfigError("sdf_scale", "applies to the grid SDF loss (sdf_loss 'grid'); the mesh SDF loss "
                          "compares distances to the extracted mesh")
    if cfg.drop_bubbles and cfg.refine_at:
        raise ConfigError("drop_bubbles", "needs the uniform grid (six axis neighbours per vertex); on the "
                          "octree of refine_at it is not implemented")
    if cfg.color and cfg.refine_at:
        raise ConfigError("color", "the colour field lives on the uniform grid; with an octree (refine_at, "
                          "--refine-at) it is not implemented")
    for name in ("w_rgb", "lr_color"):
        if not cfg.color and getattr(cfg, name) != getattr(FitConfig, name):
            raise ConfigError(name, f"acts only with color (--color); got {getattr(cfg, name)!r} without it")
    if cfg.tets and cfg.refine_at:
        raise ConfigError("tets", "tetrahedral output needs the uniform grid; on the octree of refine_at "
                          "it is not implemented")
    return cfg


def resolved(cfg: FitConfig, depth: bool | None = None) -> FitConfig:
    """``cfg`` with each option left at None ("auto", :data:`AUTO`) given
    its value for a fit with depth (``depth`` True) or masks only; ``depth``
    defaults to ``cfg.depth`` (right for a reference mesh; an image folder
    without depth images is fitted masks only whatever ``cfg.depth``)."""
    depth = cfg.depth if depth is None else depth
    return replace(cfg, **{k: v[0 if depth else 1] for k, v in AUTO.items() if getattr(cfg, k) is None})


def add_arguments(parser, defaults: dict | None = None, only=None) -> None:
    """Add the options' flags to an argparse ``parser`` (``defaults``: other
    defaults than the config's, shown in the help; ``only``: the option names
    to add, all by default). Parsed values stay None unless given, so
    :func:`from_arguments` can tell them apart."""
    defaults = defaults or {}
    for f in fields(FitConfig):
        if only is not None and f.name not in only:
            continue
        m = f.metadata
        default = defaults.get(f.name, () if m["kind"] in ("ints", "floats") else f.default)
        shown = {(): "none", "": "none"}.get(default, default) if not isinstance(default, bool) else None
        if default is None and "auto" in m:
            shown = m["auto"]
        text = m.get("flag_help", m["help"]) if isinstance(default, bool) and default else m["help"]
        if shown is not None and "(default:" not in text:
            text += f" (default: {shown})"
        kw = dict(dest=f.name, default=None, help=text.replace("%", "%%"))
        if m["kind"] == "bool":
            kw["action"] = "store_false" if default else "store_true"
        elif m["kind"] == "ints":
            kw.update(type=int, nargs="+", metavar="IT")
        elif m["kind"] == "floats":
            kw.update(type=float, nargs=m["count"], metavar="X")
        elif m["kind"] == "choice":
            kw.update(choices=m["choices"])
        else:
            kw.update(type={"int": int, "float": float, "str": str}[m["kind"]],
                      metavar=f.name.upper())
        parser.add_argument(flag(f.name), **kw)


def from_arguments(args, defaults: dict | None = None) -> FitConfig:
    """The :class:`FitConfig` of parsed flags (unset flags take ``defaults``,
    then the config's own), validated."""
    values = dict(defaults or {})
    for f in fields(FitConfig):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = tuple(v) if f.metadata["kind"] in ("ints", "floats") else v
    return validate(FitConfig(**values))


def as_dict(cfg: FitConfig) -> dict:
    """The options as a JSON-ready dict (``refine_at`` a list)."""
    d = asdict(cfg)
    d["refine_at"] = list(d["refine_at"])
    d["bbox"] = list(d["bbox"])
    return d


_FIELDS = {f.name: f for f in fields(FitConfig)}
