"""Loading the compiled kernels (:mod:`integrator.kernels`) with numba, with an on-disk cache that survives FMUs.

numba keeps its cache next to the source file, keyed by the file's path and
modification time. An FMU's bundled code runs from a folder that fmpy deletes
after every run, so a cache there is lost (or fails: "no locator available")
and every run would pay the compilation again. So the kernel source is read
when this module is imported (an FMU's folder still exists then), written
once into a stable per-user folder named by its hash,
``~/.cache/stiffspring/kernels-<hash>/`` (``$STIFFSPRING_CACHE_DIR``, or
``$XDG_CACHE_HOME/stiffspring``, when set), and imported from there under a
module name unique to the hash; every function of it is given
``numba.njit(cache=True)``. Two FMUs, a test run and the study workers all
share one compiled copy per source version; a changed source has a new hash
and never meets a stale cache. If the folder cannot be written the kernels
compile into a temporary one (cached for that process only).

numba itself is imported at the first use, not with the package: scenes that
never step compiled (the particle's closed form) never pay for it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
import threading
from pathlib import Path

#: The kernel source, read now: an FMU's bundle folder may be gone at the first use.
KERNEL_SOURCE = Path(__file__).with_name("kernels.py").read_text(encoding="utf-8")
KERNEL_DIGEST = hashlib.sha256(KERNEL_SOURCE.encode("utf-8")).hexdigest()[:16]
MODULE_NAME = f"stiffspring_kernels_{KERNEL_DIGEST}"

_lock = threading.Lock()
_kernels = None


def cache_folder() -> Path:
    """The per-user folder of this kernel version's source copy and numba cache."""
    root = os.environ.get("STIFFSPRING_CACHE_DIR")
    if root:
        base = Path(root)
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "stiffspring"
    return base / f"kernels-{KERNEL_DIGEST}"


def _writable_copy() -> Path:
    """The kernel source in the cache folder (written once, atomically), or in a temporary folder."""
    for folder in (cache_folder(), None):
        try:
            if folder is None:
                folder = Path(tempfile.mkdtemp(prefix="stiffspring-kernels-"))
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"{MODULE_NAME}.py"
            if not path.exists() or path.read_text(encoding="utf-8") != KERNEL_SOURCE:
                partial = folder / f".{MODULE_NAME}.{os.getpid()}.tmp"
                partial.write_text(KERNEL_SOURCE, encoding="utf-8")
                os.replace(partial, path)  # another process may do the same: the same bytes either way
            probe = folder / "__pycache__"
            probe.mkdir(exist_ok=True)
            if os.access(probe, os.W_OK):
                return path
        except OSError:
            continue
    raise OSError("no writable folder for the compiled kernels")  # pragma: no cover - tempfile always works


def kernels():
    """The compiled kernels module (loaded and decorated once per process)."""
    global _kernels
    if _kernels is not None:
        return _kernels
    with _lock:
        if _kernels is None:
            _kernels = _load()
    return _kernels


def _load():
    from numba import njit  # the first compiled step pays for this import, nothing earlier

    path = _writable_copy()
    module = sys.modules.get(MODULE_NAME)
    if module is None:
        spec = importlib.util.spec_from_file_location(MODULE_NAME, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[MODULE_NAME] = module
        # Every function is compiled in the module's own namespace, so that the
        # kernels' calls to each other resolve to compiled functions. error_model
        # "numpy": a division by zero gives inf or nan (the kernels check for
        # non-finite results) instead of a Python exception and its checks.
        for name, function in list(vars(module).items()):
            if inspect.isfunction(function) and function.__module__ == MODULE_NAME:
                setattr(module, name, njit(cache=True, nogil=True, error_model="numpy")(function))
    return module


def assemble_springs(*args):
    """The springs' force and Jacobian values into CSR slots (:func:`integrator.kernels.assemble_springs`)."""
    return kernels().assemble_springs(*args)


def free_system_values(*args):
    """``M - h df/dv - h^2 df/dx`` on the free pattern (:func:`integrator.kernels.free_system_values`)."""
    return kernels().free_system_values(*args)
