"""Selecting a Mitsuba variant safely.

Dr.Jit's LLVM backend loads whatever ``libLLVM`` it finds first. Versions 14, 15
and 16 abort the whole process on the first kernel that uses ``fminimum``
(``LLVM ERROR: Cannot select ... fminimum``): no Python exception, just a dead
interpreter. :func:`select_variant` prevents that: before anything touches the
backend it looks for a libLLVM >= 17 on the system, points Dr.Jit at it through
``DRJIT_LIBLLVM_PATH`` when the default choice would be older, and after
initialisation checks the version Dr.Jit actually loaded, raising a
:class:`RuntimeError` that says what to install instead of crashing.
"""

from __future__ import annotations

import glob
import os
import re

MIN_LLVM = (17, 0, 0)

#: Where Dr.Jit itself looks for libLLVM on Linux (besides ``libLLVM.so`` on the
#: loader path); kept in step with drjit-core's search list.
_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    "/usr/local/opt/llvm/lib/libLLVM.dylib",
)

_INSTALL_HINT = (
    "Dr.Jit's LLVM backend needs libLLVM >= 17 (14, 15 and 16 abort with "
    "'LLVM ERROR: Cannot select ... fminimum'). On Debian 12 run "
    "'apt-get install -y libllvm19' (scripts/setup.sh does this), or set "
    "DRJIT_LIBLLVM_PATH to a libLLVM >= 17 shared library."
)


def _version_from_name(path: str):
    """Parse the LLVM major version from a library file name, or None."""
    name = os.path.basename(path)
    m = re.search(r"LLVM-(\d+)", name) or re.search(r"libLLVM\.so\.(\d+)", name)
    if m is None:
        m = re.search(r"llvm-(\d+)/", path)
    return int(m.group(1)) if m else None


def find_libllvm() -> list[tuple[int, str]]:
    """List ``(major_version, path)`` of the libLLVM shared libraries on this
    machine whose version can be read from the file name, newest first."""
    found = {}
    for pattern in _SEARCH_GLOBS:
        for path in glob.glob(pattern):
            ver = _version_from_name(path)
            if ver is not None and os.path.isfile(path):
                found.setdefault(ver, path)
    return sorted(found.items(), reverse=True)


def prepare_llvm_path() -> None:
    """Point Dr.Jit at the newest libLLVM >= 17 unless the user chose one."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    for ver, path in find_libllvm():
        if ver >= MIN_LLVM[0]:
            os.environ["DRJIT_LIBLLVM_PATH"] = path
            return


def llvm_version() -> tuple[int, int, int] | None:
    """The libLLVM version Dr.Jit's LLVM backend loaded, or None without one.

    Calling this initialises the backend; call :func:`select_variant` (or at
    least import this module) first so that a suitable library is chosen."""
    prepare_llvm_path()
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.LLVM):
        return None
    return tuple(int(x) for x in dr.detail.llvm_version())


def check_llvm() -> tuple[int, int, int]:
    """Raise :class:`RuntimeError` unless Dr.Jit runs on libLLVM >= 17."""
    ver = llvm_version()
    if ver is None:
        raise RuntimeError("Dr.Jit found no libLLVM shared library. " + _INSTALL_HINT)
    if ver < MIN_LLVM:
        raise RuntimeError(
            f"Dr.Jit loaded libLLVM {'.'.join(map(str, ver))}, which is too old. "
            + _INSTALL_HINT
        )
    return ver


def select_variant(variant: str | None = None) -> str:
    """Select a Mitsuba variant after checking that its backend can run.

    Args:
        variant: a Mitsuba variant name such as ``'llvm_ad_rgb'`` or
            ``'cuda_ad_rgb'``. ``None`` keeps the variant already set, or picks
            ``cuda_ad_rgb`` when a CUDA device is usable and ``llvm_ad_rgb``
            otherwise. The environment variable ``MI_FLEXICUBES_VARIANT``
            overrides the automatic choice.

    Returns:
        The name of the active variant.

    Raises:
        ValueError: ``variant`` is not a JIT AD variant of the installed
            Mitsuba, or a CUDA one without a usable CUDA device.
        RuntimeError: an LLVM variant was asked for and libLLVM is missing or
            older than 17 (instead of the process-killing LLVM crash).
    """
    prepare_llvm_path()
    import mitsuba as mi

    if variant is None:
        variant = os.environ.get("MI_FLEXICUBES_VARIANT") or mi.variant()
    if variant is None:
        import drjit as dr

        variant = "cuda_ad_rgb" if dr.has_backend(dr.JitBackend.CUDA) else "llvm_ad_rgb"
    usable = sorted(v for v in mi.variants() if v.split("_")[0] in ("llvm", "cuda") and "_ad_" in v)
    if variant not in usable:
        raise ValueError(f"variant: expected a JIT AD variant, one of {', '.join(usable)}; got {variant!r}")
    if variant.startswith("llvm"):
        check_llvm()
    if variant.startswith("cuda"):
        import drjit as dr

        if not dr.has_backend(dr.JitBackend.CUDA):
            raise ValueError(f"variant: {variant!r} needs a CUDA device and driver, and none is usable here; "
                             "use an llvm_ad_* variant")
    if mi.variant() != variant:
        mi.set_variant(variant)  # the package's variant callback registers the shape plugin
    return variant
