"""The BLAS behind NumPy: which library it is, and control of its thread pool.

The denoiser splits its work over its own threads or processes (parallel/); BLAS must then run one
thread per call, or each of our threads' matrix products would start a pool of its own and the
cores would be oversubscribed. NumPy has no API for this, so the BLAS that NumPy loaded is looked
up in the process's mapped libraries and driven through its C entry points (the approach of
threadpoolctl): OpenBLAS (pthreads or OpenMP builds, NumPy's wheels included), BLIS and MKL.
The reference BLAS (Debian's libblas3, what `apt-get install python3-numpy` pulls in) has no
threads at all: it cannot be oversubscribed, but it is several times slower than OpenBLAS.
"""
from __future__ import annotations

import ctypes
import os
import re
import threading
from contextlib import contextmanager
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional

import numpy as np

REFERENCE_FIX = ("install OpenBLAS (Debian / Raspberry Pi OS: sudo apt-get install libopenblas0-pthread), "
                 "or NumPy's PyPI wheel in a venv (pip install numpy)")


class Blas(NamedTuple):
    """The BLAS library NumPy loaded."""

    vendor: str  # "openblas", "blis", "mkl", "reference", "unknown"
    path: str  # the shared library's path ("" if none was found)
    threading: str  # "pthreads", "openmp", "single-threaded", "unknown"
    set_threads: Optional[Callable[[int], None]]
    get_threads: Optional[Callable[[], int]]

    @property
    def controllable(self) -> bool:
        return self.set_threads is not None and self.get_threads is not None

    @property
    def single_thread_only(self) -> bool:
        """Never runs more than one thread per call (nothing to control, nothing to oversubscribe)."""
        return self.threading == "single-threaded"


_OPENBLAS_NAMES = [(p + "openblas_", s) for p in ("scipy_", "") for s in ("64_", "")]
_lock = threading.Lock()
_depth = 0
_saved = 1


def _symbol(lib: ctypes.CDLL, name: str, argtypes: List, restype):
    fn = getattr(lib, name, None)
    if fn is not None:
        fn.argtypes, fn.restype = argtypes, restype
    return fn


def _mapped_libraries() -> List[str]:
    try:
        with open("/proc/self/maps") as f:
            maps = f.read()
    except OSError:
        return []
    return sorted(set(re.findall(r"(/\S+\.(?:so|dylib)[.\d]*)\s*$", maps, re.M)))


def _classify(path: str) -> Optional[Blas]:
    name = os.path.basename(path).lower()
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    if "openblas" in name:
        for prefix, suffix in _OPENBLAS_NAMES:
            set_fn = _symbol(lib, f"{prefix}set_num_threads{suffix}", [ctypes.c_int], None)
            get_fn = _symbol(lib, f"{prefix}get_num_threads{suffix}", [], ctypes.c_int)
            if set_fn is None or get_fn is None:
                continue
            parallel = _symbol(lib, f"{prefix}get_parallel{suffix}", [], ctypes.c_int)
            mode = {0: "single-threaded", 1: "pthreads", 2: "openmp"}.get(parallel(), "unknown") if parallel else \
                "unknown"
            return Blas("openblas", path, mode, set_fn, get_fn)
        return Blas("openblas", path, "unknown", None, None)
    if "blis" in name:
        set_fn = _symbol(lib, "bli_thread_set_num_threads", [ctypes.c_long], None)
        get_fn = _symbol(lib, "bli_thread_get_num_threads", [], ctypes.c_long)
        return Blas("blis", path, "unknown" if set_fn else "single-threaded", set_fn, get_fn)
    if "mkl_rt" in name:
        set_fn = _symbol(lib, "MKL_Set_Num_Threads", [ctypes.c_int], None)
        get_fn = _symbol(lib, "MKL_Get_Max_Threads", [], ctypes.c_int)
        return Blas("mkl", path, "openmp", set_fn, get_fn)
    if re.match(r"lib(c?blas)\.so", name) or name.startswith("libblas"):
        if hasattr(lib, "openblas_get_num_threads"):  # a libblas.so.3 alternative pointing at OpenBLAS
            return _classify_openblas_alias(path, lib)
        return Blas("reference", path, "single-threaded", None, None)
    return None


def _classify_openblas_alias(path: str, lib: ctypes.CDLL) -> Blas:
    set_fn = _symbol(lib, "openblas_set_num_threads", [ctypes.c_int], None)
    get_fn = _symbol(lib, "openblas_get_num_threads", [], ctypes.c_int)
    parallel = _symbol(lib, "openblas_get_parallel", [], ctypes.c_int)
    mode = {0: "single-threaded", 1: "pthreads", 2: "openmp"}.get(parallel(), "unknown") if parallel else "unknown"
    return Blas("openblas", path, mode, set_fn, get_fn)


def _find() -> Blas:
    np.dot(np.ones((2, 2)), np.ones((2, 2)))  # make sure NumPy's BLAS is loaded
    candidates = [p for p in _mapped_libraries() if re.search(r"blas|blis|mkl_rt", os.path.basename(p), re.I)]
    found = [b for b in map(_classify, candidates) if b is not None]
    rank = {"openblas": 0, "mkl": 1, "blis": 2, "reference": 3}  # an optimised BLAS shadows libblas
    found.sort(key=lambda b: (rank[b.vendor], not b.controllable))
    return found[0] if found else Blas("unknown", "", "unknown", None, None)


LOADED = _find()
_API = (LOADED.set_threads, LOADED.get_threads) if LOADED.controllable else None


def controllable() -> bool:
    """Whether the BLAS thread count can be set (OpenBLAS, BLIS or MKL found)."""
    return _API is not None


def oversubscription_safe() -> bool:
    """Whether our own threads or processes can share the cores without BLAS starting pools of its
    own: its thread count is controllable, or it never runs more than one thread."""
    return controllable() or LOADED.single_thread_only


def is_reference() -> bool:
    return LOADED.vendor == "reference"


def warning() -> Optional[str]:
    """One line for the user when NumPy's BLAS makes the runtime slow (the reference BLAS), else None."""
    if not is_reference():
        return None
    return f"warning: NumPy uses the reference BLAS ({LOADED.path}), several times slower; {REFERENCE_FIX}"


def describe() -> Dict[str, object]:
    """What `s2m info --system` prints about the BLAS."""
    current = None
    if _API is not None:
        try:
            current = int(_API[1]())
        except (OSError, ValueError):
            current = None
    return {"vendor": LOADED.vendor, "library": LOADED.path or None, "threading": LOADED.threading,
            "controllable": controllable(), "threads": current, "numpy": np.__version__}


def set_threads(n: int) -> None:
    """Set the BLAS thread count for good (a worker process that only ever runs one thread)."""
    if _API is not None:
        _API[0](n)


@contextmanager
def single_threaded() -> Iterator[None]:
    """BLAS runs one thread per call inside this block (re-entrant, thread-safe)."""
    global _depth, _saved
    if _API is None:
        yield
        return
    set_fn, get_fn = _API
    with _lock:
        if _depth == 0:
            _saved = get_fn()
            if _saved != 1:
                set_fn(1)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved != 1:
                set_fn(_saved)
