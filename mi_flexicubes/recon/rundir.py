"""A run's folder: identity and guard, atomic writes, and checkpoints.

* :func:`run_identity`: what makes a run the same run (the reference, its
  content, the options that act on the optimisation), as ``run.json``
  stores it; :func:`run_difference` names what differs between two;
* :class:`RunFolder`: the output folder's guard (a folder of another run, or
  of other files, is never written into; one whose start-up was interrupted
  starts again), ``run.json``, and the files a failed start leaves removed;
* :func:`file_digest`: the reference file's identity (SHA-256 prefix);
* :func:`run_identity`: a run's identity (run.json's ``run``): two runs are
  the same run where their identities are equal;
* :func:`atomic_json`, :func:`atomic_savez`: write beside the target and
  rename, so a killed run never leaves half a file;
* :func:`save_checkpoint` / :func:`load_checkpoint` /
  :func:`restore_optimizer`: ``checkpoint.npz`` (iteration, loss history,
  frame, each parameter with its Adam moments, and the cells' and the
  refinement's state), and :func:`checkpoint_iterations`, how far one got;
* :func:`adam_moments` / :func:`set_adam_moments`: the one place that reads
  and writes the moments of a ``mi.ad.Adam`` (``drjit.opt.Adam``) for a
  checkpoint. drjit.opt has no public accessor for them; this relies on the
  layout of ``Optimizer.state[key]`` in Dr.Jit 1.5, ``(value, promoted, lr,
  (t, m_t, v_t, v_max))``, and raises instead of guessing when it differs
  (tests/test_fit.py checks the layout).
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from .config import OUTPUT_OPTIONS, RunError, as_dict

#: the file names in a run folder
RUN_JSON, CHECKPOINT = "run.json", "checkpoint.npz"


def file_digest(path) -> str:
    """The first 16 hex digits of the file's SHA-256 (a run's reference identity)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def checkpoint_iterations(path):
    """Iterations done by the run whose checkpoint is ``path`` (None if unreadable)."""
    try:
        with np.load(path) as ck:
            return int(ck["iteration"]) + 1
    except Exception:  # a truncated or foreign file: reported when it is loaded
        return None


def atomic_savez(path, **arrays):
    """``np.savez`` to ``path``, atomically."""
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def atomic_json(path, obj):
    """``obj`` as indented JSON at ``path``, atomically."""
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=2)
    os.replace(tmp, path)


def _entry(opt, key):
    entry = opt.state[key]
    if not (isinstance(entry, tuple) and len(entry) == 4 and isinstance(entry[3], tuple) and len(entry[3]) == 4):
        raise RuntimeError(f"checkpoint: the state of {type(opt).__name__} for {key!r} is not laid out as in "
                           "Dr.Jit 1.5 (value, promoted, lr, (t, m, v, vmax)); this version cannot checkpoint it")
    return entry


def adam_moments(opt, key) -> dict:
    """``{"t", "m", "v"}`` of parameter ``key`` of a ``mi.ad.Adam``, as numpy arrays."""
    _, _, _, (t, m, v, _) = _entry(opt, key)
    return {"t": np.asarray(t.numpy()), "m": np.asarray(m.numpy()), "v": np.asarray(v.numpy())}


def set_adam_moments(opt, key, t, m, v) -> None:
    """Restore what :func:`adam_moments` read (the value and learning rate stay)."""
    import mitsuba as mi

    value, promoted, lr, (t0, _, _, vmax) = _entry(opt, key)
    opt.state[key] = (value, promoted, lr, (type(t0)(t), mi.Float(m), mi.Float(v), vmax))


# ---- the run's identity and its folder
def run_identity(reference: str, cfg) -> dict:
    """What makes a run the same run, as ``run.json``'s ``run`` stores it:
    the reference's absolute path, its content hash (a folder: its path),
    and the options without ``iters`` and the output options
    (:data:`~mi_flexicubes.recon.config.OUTPUT_OPTIONS`)."""
    options = as_dict(cfg)
    options.pop("iters")
    for k in OUTPUT_OPTIONS:
        options.pop(k)
    ref = os.path.abspath(reference)
    ident = file_digest(ref) if os.path.isfile(ref) else ref
    # through JSON, as run.json stores it (tuples become lists)
    return json.loads(json.dumps({"reference": ref, "reference_id": ident, "config": options}))


#: options added after runs were first recorded: a run.json without one of
#: them ran with its value here (the behaviour before the option existed)
LATER_OPTIONS = {"color": False, "w_rgb": 1.0, "lr_color": 0.05}


def same_run(old, new) -> bool:
    """Whether the run identity ``old`` (read from a run.json) is ``new``
    (:func:`run_identity`), an option of :data:`LATER_OPTIONS` that ``old``
    does not record counting as its value there."""
    if not isinstance(old, dict) or not isinstance(old.get("config"), dict):
        return False
    filled = dict(old, config={**LATER_OPTIONS, **old["config"]})
    return filled == new


def run_difference(old, new) -> str:
    """What differs between two run identities (:func:`run_identity`), named."""
    if not isinstance(old, dict) or not isinstance(old.get("config"), dict):
        return "its run.json is not one of mi-flexicubes"
    if old.get("reference") != new["reference"]:
        return f"reference {old.get('reference')!r}, not {new['reference']!r}"
    if old.get("reference_id") != new["reference_id"]:
        return (f"reference {new['reference']!r} changed since: content hash {old.get('reference_id')!r} "
                f"there, {new['reference_id']!r} now")
    a, b = {**LATER_OPTIONS, **old["config"]}, new["config"]
    missing = "(not recorded)"  # an option the older version did not have

    def shown(d, k):
        return "auto (the flag left out)" if d.get(k, missing) is None else repr(d.get(k, missing))

    diff = [f"{k} {shown(a, k)} there, {shown(b, k)} here"
            for k in sorted(set(a) | set(b)) if a.get(k, missing) != b.get(k, missing)]
    return "options differ: " + "; ".join(diff) if diff else "different options"


class RunFolder:
    """The output folder ``out`` of the run ``identity`` (:func:`run_identity`).

    :meth:`check` is the guard, before anything is written; :attr:`fresh`
    then tells whether the folder was new or empty (a start that fails
    removes what it wrote there with :meth:`discard`)."""

    def __init__(self, out: str, identity: dict):
        self.out, self.identity = out, identity
        self.fresh = self.created = False

    @property
    def run_json(self) -> str:
        return os.path.join(self.out, RUN_JSON)

    @property
    def checkpoint(self) -> str:
        return os.path.join(self.out, CHECKPOINT)

    def check(self, resume: bool, iters: int) -> None:
        """RunError (nothing changed) unless the run may write into the
        folder: new or empty, or holding this run (with ``resume``, and at
        most ``iters`` iterations done); a folder of this run whose start-up
        never reached a checkpoint is emptied (started again). Creates it."""
        out, run = self.out, self.run_json
        if os.path.exists(out) and not os.path.isdir(out):
            raise RunError(f"out: {out} exists and is not a folder")
        if os.path.isfile(run):
            try:
                with open(run) as fh:
                    old = json.load(fh)
            except (OSError, ValueError) as e:
                raise RunError(f"out: {run} cannot be read ({e}); choose another folder "
                               "(nothing was changed)") from None
            old = old.get("run") if isinstance(old, dict) else None
            if not same_run(old, self.identity):
                advice = ("to continue it, repeat its options (run.json records them) with --resume"
                          if resume else "choose another folder")
                raise RunError(f"out: {out} holds another run ({run_difference(old, self.identity)}); "
                               f"{advice} (nothing was changed)")
            if not os.path.isfile(self.checkpoint):
                # this run never reached its first checkpoint (its start-up
                # was interrupted): nothing to keep, start it again
                self.created = False
                self.discard()
            elif not resume:
                raise RunError(f"out: {out} already holds this run; pass --resume to continue it "
                               "or choose another folder (nothing was changed)")
            else:
                done = checkpoint_iterations(self.checkpoint)
                if done is not None and done > iters:
                    raise RunError(f"iters: the run in {out} has done {done} iterations; set it to "
                                   f"{done} or more to continue or rewrite it, or choose another folder "
                                   "(nothing was changed)")
        elif os.path.isdir(out) and os.listdir(out):
            raise RunError(f"out: {out} is not empty and holds no run of mi-flexicubes; "
                           "choose an empty or new folder (nothing was changed)")
        self.fresh = not os.path.exists(out) or (os.path.isdir(out) and not os.listdir(out))
        self.created = not os.path.exists(out)
        os.makedirs(out, exist_ok=True)

    def discard(self) -> None:
        """Remove what the run wrote: the folder itself where the run created
        it, else everything in it."""
        import shutil

        if self.created:
            shutil.rmtree(self.out, ignore_errors=True)
            return
        for name in os.listdir(self.out):
            path = os.path.join(self.out, name)
            shutil.rmtree(path, ignore_errors=True) if os.path.isdir(path) else os.remove(path)

    def write_run_json(self, frame: dict | None = None) -> None:
        """``run.json``: the run's identity (and its frame, once known)."""
        data = {"run": self.identity}
        if frame is not None:
            data["frame"] = frame
        atomic_json(self.run_json, data)


# ---- checkpoints
def save_checkpoint(path, iteration: int, history, scale, center, opt, keys, state: dict | None = None) -> None:
    """``checkpoint.npz`` at ``path``, atomically: ``iteration``, ``history``
    (the loss history, (iterations, columns)), the frame (``frame_scale``,
    ``frame_center``: ``x_reference = x_grid / frame_scale + frame_center``),
    per parameter ``key`` of ``opt`` (``object.sdf``...) its value
    ``p_sdf`` and Adam moments ``t_sdf``, ``m_sdf``, ``v_sdf``, and the
    arrays of ``state`` (the cells': ``octree_levels``, ``octree_coords``;
    the refinement's ``err_acc``) under their own names."""
    arrays = {"iteration": np.int64(iteration), "history": np.asarray(history, np.float64),
              "frame_scale": np.float64(scale), "frame_center": np.asarray(center, np.float64)}
    for k in keys:
        name = k.split(".", 1)[1]
        arrays[f"p_{name}"] = np.asarray(opt[k].numpy())
        for part, a in adam_moments(opt, k).items():
            arrays[f"{part}_{name}"] = a
    arrays.update(state or {})
    atomic_savez(path, **arrays)


def load_checkpoint(path) -> dict:
    """The arrays of a checkpoint (name -> numpy array); RunError naming the
    file when it cannot be read."""
    try:
        with np.load(path) as ck:
            return {k: ck[k] for k in ck.files}
    except Exception as e:  # a truncated or foreign file
        raise RunError(f"resume: cannot read {path}: {e}") from None


def restore_optimizer(ck: dict, opt, keys, path) -> None:
    """Each parameter ``key`` of ``opt`` and its Adam moments from the
    checkpoint arrays ``ck`` (:func:`load_checkpoint` of ``path``); RunError
    where a parameter's size differs from the optimiser's."""
    import drjit as dr
    import mitsuba as mi

    for k in keys:
        name = k.split(".", 1)[1]
        p = mi.Float(ck[f"p_{name}"])
        if dr.width(p) != dr.width(opt[k]):
            raise RunError(f"resume: checkpoint {name} has {dr.width(p)} values, this run needs "
                           f"{dr.width(opt[k])}")
        opt[k] = p
        set_adam_moments(opt, k, ck[f"t_{name}"], ck[f"m_{name}"], ck[f"v_{name}"])
