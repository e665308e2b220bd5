"""Write one named section of docs/benchmarks.md, keeping the others; the
machine a measurement ran on (`machine_info`)."""

import os
import platform
import re

DOC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "benchmarks.md")


def write_section(name: str, text: str, path: str = DOC) -> None:
    begin, end = f"<!-- begin {name} -->", f"<!-- end {name} -->"
    old = open(path).read() if os.path.isfile(path) else "# Benchmarks\n"
    block = f"{begin}\n{text.rstrip()}\n{end}"
    pat = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    new = pat.sub(lambda _: block, old) if pat.search(old) else old.rstrip() + "\n\n" + block + "\n"
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(new if new.endswith("\n") else new + "\n")
    os.replace(tmp, path)


def machine_info():
    import drjit as dr
    import mitsuba as mi
    import numpy as np
    import skimage

    import mi_flexicubes as mf

    mf.select_variant("llvm_ad_rgb")
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB; Python {platform.python_version()}, "
            f"mitsuba {mi.__version__}, drjit {dr.__version__}, libLLVM {'.'.join(map(str, mf.check_llvm()))}, "
            f"numpy {np.__version__}, scikit-image {skimage.__version__}")
