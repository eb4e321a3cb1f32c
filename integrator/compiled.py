"""Loading the compiled kernels (the package :mod:`integrator.kernels`) with numba, with an on-disk
cache that survives FMUs.

numba keeps its cache next to the source file, keyed by the file's path and
modification time. An FMU's bundled code runs from a folder that fmpy deletes
after every run, so a cache there is lost (or fails: "no locator available")
and every run would pay the compilation again. So the kernel sources are read
when this module is imported (an FMU's folder still exists then), written
once into a stable per-user folder named by one hash of them all,
``~/.cache/stiffspring/kernels-<hash>/stiffspring_kernels_<hash>/``
(``$STIFFSPRING_CACHE_DIR``, or ``$XDG_CACHE_HOME/stiffspring``, when set), and
imported from there as a package of that name; every function of every module
of it is given ``numba.njit(cache=True)``. Two FMUs, a test run and the study
workers all share one compiled copy per source version. A changed source has
a new hash and never meets a stale cache: numba's cache of a function checks
only its own file, while its compiled code holds the functions of the other
files it calls. If the folder cannot be written the kernels compile into a
temporary one (cached for that process only).

numba itself is imported at the first use, not with the package: scenes that
never step compiled (the particle's closed form) never pay for it.

The kernels a module lists in its ``PARALLEL`` (the multigrid's block products and sweeps) run on
all the threads numba may use (``NUMBA_NUM_THREADS``, the cores by default), compiled with
``parallel=True``, where numba has a thread-safe threading layer: TBB (the ``tbb`` wheel's
library, loaded from the environment's ``lib``) or else OpenMP. The default layer's fallback,
the workqueue, aborts the process when two threads launch parallel kernels at once, as two FMU
instances stepped by a threaded master do; where only it is found, those kernels compile as
plain loops, to the same results (:func:`parallel_kernels`).
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import operator
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

#: The kernel package's sources by file name, read now: an FMU's bundle folder may be gone at the first use.
KERNEL_SOURCES = {path.name: path.read_text(encoding="utf-8")
                  for path in sorted(Path(__file__).with_name("kernels").glob("*.py"))}


def _digest(sources: dict) -> str:
    digest = hashlib.sha256()
    for name, source in sources.items():
        for part in (name, source):
            data = part.encode("utf-8")
            digest.update(len(data).to_bytes(8, "little") + data)  # (length first: no two splits hash alike)
    return digest.hexdigest()[:16]


KERNEL_DIGEST = _digest(KERNEL_SOURCES)
PACKAGE_NAME = f"stiffspring_kernels_{KERNEL_DIGEST}"

_lock = threading.Lock()
_kernels = None

#: The kernels Python calls, once per interval (the others are called only by kernels):
#: :class:`RepeatedCall` skips numba's typing of their arguments.
DRIVERS = ("halving_interval", "adaptive_interval", "explicit_fixed", "explicit_rk_fixed", "bdf2_fixed",
           "interval_growth", "observables")
#: Entry points kept per driver before the oldest are forgotten (each pins a scene's arrays).
MAX_ENTRY_POINTS = 64
#: The drivers' parameters made once per system or method and never changed (see :class:`RepeatedCall`).
BUILT_ONCE = frozenset({"scene", "layout", "rosenbrock", "butcher", "extrapolation", "esdirk", "startup", "tableau"})


def cache_folder() -> Path:
    """The per-user folder of this kernel version's source copy and numba cache."""
    root = os.environ.get("STIFFSPRING_CACHE_DIR")
    if root:
        base = Path(root)
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "stiffspring"
    return base / f"kernels-{KERNEL_DIGEST}"


def _writable_copy(threaded: bool) -> Path:
    """The kernel package in the cache folder (each file written once, atomically), or in a temporary folder.

    Threaded and plain builds of the ``PARALLEL`` kernels get folders of their own: numba's cache
    index is keyed by a function's source and types, not by its ``parallel`` option."""
    for folder in (cache_folder(), None):
        try:
            if folder is None:
                folder = Path(tempfile.mkdtemp(prefix="stiffspring-kernels-"))
            package = folder / (PACKAGE_NAME if threaded else f"{PACKAGE_NAME}_serial")
            package.mkdir(parents=True, exist_ok=True)
            for name, source in KERNEL_SOURCES.items():
                path = package / name
                # (an unchanged file is left alone: numba's cache index holds its modification time)
                if not path.exists() or path.read_text(encoding="utf-8") != source:
                    partial = package / f".{name}.{os.getpid()}.tmp"
                    partial.write_text(source, encoding="utf-8")
                    os.replace(partial, path)  # another process may do the same: the same bytes either way
            probe = package / "__pycache__"
            probe.mkdir(exist_ok=True)
            if os.access(probe, os.W_OK):
                return package
        except OSError:
            continue
    raise OSError("no writable folder for the compiled kernels")  # pragma: no cover - tempfile always works


def kernels():
    """The compiled kernel package (loaded and decorated once per process).

    Its attributes are the kernel functions (numba dispatchers), the status
    codes, storage kinds and named tuples of :mod:`integrator.kernels.data`.
    """
    global _kernels
    if _kernels is not None:
        return _kernels
    with _lock:
        if _kernels is None:
            _kernels = _load()
    return _kernels


#: Whether the ``PARALLEL`` kernels run threaded in this process (set when the kernels are loaded).
_threaded = None


def parallel_kernels() -> bool:
    """Whether the kernels marked ``PARALLEL`` run on several threads here (TBB or OpenMP found)."""
    kernels()
    return bool(_threaded)


class _BlasOnOneThread:
    """While the threaded kernels run, the BLAS library (numpy's OpenBLAS) on one thread; its own count after.

    OpenBLAS's threads spin for a while after each call (the dot products of scipy's CG, on
    vectors of 3e5 entries), on the cores the threaded kernels' threads need: at cloth:316 a CG
    iteration took 54 ms on two threads as on one, 42 ms with OpenBLAS on one thread. Nested and
    concurrent uses (two instances solving at once) share one limit, set by the first to enter and
    lifted by the last to leave (threadpoolctl's limits are process-wide)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._users = 0
        self._controller = self._limit = None

    def __enter__(self):
        with self._lock:
            if self._users == 0:
                if self._controller is None:
                    from threadpoolctl import ThreadpoolController  # (a scan of the loaded libraries: once)

                    self._controller = ThreadpoolController()
                self._limit = self._controller.limit(limits=1, user_api="blas")
            self._users += 1
        return self

    def __exit__(self, *exception):
        with self._lock:
            self._users -= 1
            if self._users == 0:
                self._limit.restore_original_limits()
                self._limit = None


#: Enter around a solve whose products and sweeps run threaded (:class:`_BlasOnOneThread`).
blas_on_one_thread = _BlasOnOneThread()


def _thread_safe_layer() -> bool:
    """Start numba's threads on a thread-safe layer (TBB, else OpenMP); False where there is none.

    A layer another library of the process started already stays (numba has one per process): it
    serves where it is TBB or OpenMP. ``NUMBA_THREADING_LAYER`` set by the user is respected."""
    import ctypes

    import numba
    from numba.np.ufunc import parallel

    if not parallel._is_initialized:
        library = Path(sys.prefix, "lib", "libtbb.so.12")  # (the tbb wheel's, not on the loader's path)
        if library.exists():
            try:
                ctypes.CDLL(str(library), mode=ctypes.RTLD_GLOBAL)
            except OSError:
                pass
        chosen = numba.config.THREADING_LAYER
        if chosen == "default":
            numba.config.THREADING_LAYER = "threadsafe"
        try:
            parallel._launch_threads()
        except (ImportError, OSError, ValueError):
            numba.config.THREADING_LAYER = chosen
            return False
    return numba.threading_layer() in ("tbb", "omp")


def chunk_bounds(count: int, most: int, fewest: int):
    """The bounds of at most ``most`` chunks of ``count`` items (rows, springs), each of at least ``fewest`` (one
    chunk where there are fewer): how a parallel kernel splits its work, from the count alone, so that its bits
    do not depend on the thread count."""
    chunks = max(1, min(most, count // fewest))
    return np.linspace(0, count, chunks + 1).round().astype(np.int64)


def limit_threads(threads: int) -> None:
    """Run the parallel kernels the calling thread launches on at most ``threads`` threads
    (``numba.set_num_threads``, which holds for that thread), numba's threads started on the thread-safe
    layer first: started by ``set_num_threads`` they would come up on numba's default layer."""
    import numba

    _thread_safe_layer()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


def _load():
    global _threaded
    import numba
    from numba import njit  # the first compiled step pays for this import, nothing earlier

    package = sys.modules.get(PACKAGE_NAME)
    if package is not None:  # another copy of this project in the process (a second FMU) loaded it
        _threaded = package.THREADED
        return package
    _threaded = _thread_safe_layer()
    folder = _writable_copy(_threaded)
    spec = importlib.util.spec_from_file_location(PACKAGE_NAME, folder / "__init__.py",
                                                  submodule_search_locations=[str(folder)])
    package = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE_NAME] = package  # (before it runs: its relative imports look it up there)
    try:
        spec.loader.exec_module(package)
    except BaseException:
        for name in [name for name in sys.modules if name.split(".")[0] == PACKAGE_NAME]:
            del sys.modules[name]
        raise
    modules = [module for name, module in sys.modules.items() if name.split(".")[0] == PACKAGE_NAME]
    # error_model "numpy": a division by zero gives inf or nan (the kernels check for
    # non-finite results) instead of a Python exception and its checks.
    parallel = {getattr(module, name) for module in modules for name in getattr(module, "PARALLEL", ())}
    # a module's INLINE: small per-item functions several kernels share, inlined into each (numba's IR): called,
    # the guard's per-spring test made a chain's substep 8% slower
    inlined = {getattr(module, name) for module in modules for name in getattr(module, "INLINE", ())}
    package.THREADED = _threaded
    if _threaded:
        for module in modules:
            if hasattr(module, "PARALLEL"):
                module.prange = numba.prange
    compiled = {function: njit(cache=True, nogil=True, error_model="numpy", parallel=_threaded and function in parallel,
                               inline="always" if function in inlined else "never")(function)
                for module in modules for function in vars(module).values()
                if inspect.isfunction(function) and function.__module__ == module.__name__}
    # numba resolves a called function from the caller's module globals when it compiles:
    # every name bound to a kernel function, where it is defined and where it is imported
    # (the other modules, the package's re-exports), must name the compiled one.
    for module in modules:
        for name, value in list(vars(module).items()):
            if inspect.isfunction(value) and value in compiled:
                setattr(module, name, compiled[value])
    for name in DRIVERS:  # (after the loop above: no kernel calls a driver, so no kernel sees the wrapper)
        setattr(package, name, RepeatedCall(getattr(package, name)))
    return package


class RepeatedCall:
    """A driver (a numba dispatcher) called with the same scene, layout and coefficients every interval.

    numba's dispatcher types a named tuple in Python, field by field: some 6 us per call for a
    scene, its layout and a method's coefficients, a quarter of a small chain's interval (a plain
    tuple it fingerprints in C, 0.15 us per array). Those arguments (:data:`BUILT_ONCE`) are made
    once per system and method and never change, so the compiled entry point chosen for them once
    is chosen again by their identity (each held in the entry, so that no other object can take
    its ``id``) and by the fingerprint numba itself gives the others (an array's dtype, dimensions,
    layout and writability; a number's type; a control tuple's field types). A new combination
    goes through the dispatcher, which compiles or loads what it needs.
    """

    def __init__(self, dispatcher):
        from numba._dispatcher import compute_fingerprint  # (what the dispatcher keys its own C fast path on)

        self.dispatcher = dispatcher
        self._fingerprint = compute_fingerprint
        parameters = inspect.signature(dispatcher.py_func).parameters.values()
        self._parameters = [(parameter.name, parameter.default) for parameter in parameters]
        self._pickers: dict[int, tuple] = {}  # per number of positional arguments
        self._entries: dict[tuple, tuple] = {}

    def __getattr__(self, name):  # the dispatcher's own attributes (``stats``, ``signatures``, ...)
        return getattr(self.dispatcher, name)

    def _pick(self, count: int) -> tuple:
        """Two functions of ``count`` positional arguments: those built once, and the others."""
        built_once = [i for i, (name, _) in enumerate(self._parameters[:count]) if name in BUILT_ONCE]
        varying = [i for i in range(count) if i not in built_once]
        return _picker(built_once), _picker(varying)

    def _key(self, args, keywords) -> tuple:
        count = len(args)
        pickers = self._pickers.get(count)
        if pickers is None:
            pickers = self._pickers[count] = self._pick(count)
        key = (count, *map(id, pickers[0](args)), *map(self._fingerprint, pickers[1](args)))
        if keywords:
            key += tuple((name, id(value) if name in BUILT_ONCE else self._fingerprint(value))
                         for name, value in keywords.items())
        return key

    def __call__(self, *args, **keywords):
        key = self._key(args, keywords)
        found = self._entries.get(key)
        if found is None:
            result = self.dispatcher(*args, **keywords)
            self._remember(key, args, keywords)
            return result
        entry_point, later = found[0], found[1]
        # parameters after the given ones, by keyword or left out: the entry point takes them all
        # in order (a left-out one is numba's omitted argument: its value is not read)
        return entry_point(*args, *[keywords.get(name, default) for name, default in later])

    def _remember(self, key, args, keywords) -> None:
        dispatcher = self.dispatcher
        types = [dispatcher.typeof_pyval(value) for value in args]
        keyword_types = {name: dispatcher.typeof_pyval(value) for name, value in keywords.items()}
        _, signature = dispatcher.fold_argument_types(types, keyword_types)
        compiled = dispatcher.overloads.get(tuple(signature))
        if compiled is None:  # (a conversion numba made on the way: leave such calls to the dispatcher)
            return
        if len(self._entries) >= MAX_ENTRY_POINTS:
            self._entries.clear()
        held = [*self._pickers[len(args)][0](args), *(value for name, value in keywords.items() if name in BUILT_ONCE)]
        self._entries[key] = (compiled.entry_point, self._parameters[len(args):], held)


    def prepared(self, **fixed) -> "PreparedCall":
        """Calls of this driver with the arguments named in ``fixed`` fixed; each call gives the others."""
        return PreparedCall(self, fixed)


class PreparedCall:
    """One driver's calls with its scene, layout and coefficients fixed, the other arguments given per call.

    A co-simulation steps the same system with the same method every communication step:
    :class:`RepeatedCall`'s look-up (the fixed arguments' identities, the others'
    fingerprints, the parameters after the given ones) then costs a few microseconds of
    Python each time. Here the fixed arguments are placed once, and the entry point found by
    the first call is called again while the given arguments' fingerprint (numba's own, one
    C call for their tuple) is the same; any other fingerprint goes through the
    :class:`RepeatedCall`, so a call never reaches compiled code typed for other arguments.

    A call gives the parameters that are neither fixed nor have a default, in the driver's
    order. The driver is called as it would be by hand: those and the fixed parameters
    without a default by position, fixed ones with a default by keyword, the rest left out
    (numba types a left-out argument apart from one passed as its default).
    """

    def __init__(self, repeated: RepeatedCall, fixed: dict):
        parameters = repeated._parameters
        unknown = set(fixed) - {name for name, _ in parameters}
        if unknown:
            raise TypeError(f"{repeated.dispatcher.__name__} has no parameter {sorted(unknown)}")
        required = [name for name, default in parameters if default is inspect.Parameter.empty]
        self._repeated = repeated
        self._template = [fixed.get(name) for name in required]
        self._slots = [i for i, name in enumerate(required) if name not in fixed]
        self._keywords = {name: value for name, value in fixed.items() if name not in required}
        self._fingerprint = self._entry_point = None
        self._trailing: list = []

    def __call__(self, *given):
        args = self._template.copy()
        for slot, value in zip(self._slots, given, strict=True):
            args[slot] = value
        fingerprint = self._repeated._fingerprint(given)
        if fingerprint == self._fingerprint:
            return self._entry_point(*args, *self._trailing)
        result = self._repeated(*args, **self._keywords)
        found = self._repeated._entries.get(self._repeated._key(args, self._keywords))
        if found is not None:  # (else the dispatcher converted an argument: every call goes through it)
            self._entry_point, later = found[0], found[1]
            self._trailing = [self._keywords.get(name, default) for name, default in later]
            self._fingerprint = fingerprint
        return result


def _picker(indices: list[int]):
    """A function returning the arguments at ``indices`` as a tuple (``itemgetter`` returns one alone bare)."""
    if len(indices) > 1:
        return operator.itemgetter(*indices)
    if indices:
        index = indices[0]
        return lambda args: (args[index],)
    return lambda args: ()


def _forwarded(name: str):
    """``integrator.kernels``' function ``name``, compiled at its first call (numba is imported then, not here)."""

    def call(*args):
        return getattr(kernels(), name)(*args)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = f"The compiled :func:`integrator.kernels.{name}` (loaded at the first call)."
    return call


#: The kernels the numpy path calls directly (the model's assembly and products of large scenes).
(assemble_springs, free_system_values, csr_product, spring_terms, spring_dfdx_times, free_block_values,
 scatter_spring_blocks, spring_energies, linearization_misses) = map(
    _forwarded, ("assemble_springs", "free_system_values", "csr_product", "spring_terms", "spring_dfdx_times",
                 "free_block_values", "scatter_spring_blocks", "spring_energies", "linearization_misses"))
