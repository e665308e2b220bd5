"""A run's folder: identity, atomic writes, and the optimiser's state in
checkpoints.

* :func:`file_digest`: the reference file's identity (SHA-256 prefix);
* :func:`run_identity`: a run's identity (run.json's ``run``): two runs are
  the same run where their identities are equal;
* :func:`atomic_json`, :func:`atomic_savez`: write beside the target and
  rename, so a killed run never leaves half a file;
* :func:`checkpoint_iterations`: how far a checkpoint got;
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


def file_digest(path) -> str:
    """The first 16 hex digits of the file's SHA-256 (a run's reference identity)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def run_identity(reference: str, cfg) -> dict:
    """The identity of a run of ``cfg`` (a FitConfig) on ``reference``, as
    run.json stores it under ``run``: the reference's absolute path, its
    content hash (:func:`file_digest`; a folder: its path again) and the
    options that act on the optimisation (all but ``iters`` and the output
    options), through JSON (tuples become lists)."""
    from .config import OUTPUT_OPTIONS, as_dict

    config = as_dict(cfg)
    config.pop("iters")
    for k in OUTPUT_OPTIONS:
        config.pop(k)
    ref = os.path.abspath(reference)
    ident = file_digest(ref) if os.path.isfile(ref) else ref
    return json.loads(json.dumps({"reference": ref, "reference_id": ident, "config": config}))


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
