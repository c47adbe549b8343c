"""Control of the BLAS thread pool behind NumPy (OpenBLAS), found in the loaded libraries.

The denoiser splits its work over its own threads (model.py); BLAS must then run one thread
per call, or each of our threads' matrix products would start a pool of its own and the two
cores would be oversubscribed. NumPy has no API for this, so the OpenBLAS that NumPy loaded is
looked up and driven through its C entry points (the approach of threadpoolctl).
"""
from __future__ import annotations

import ctypes
import re
import threading
from contextlib import contextmanager
from typing import Callable, Iterator, Optional, Tuple

import numpy as np

_SYMBOLS = (  # (setter, getter) as NumPy's wheels and distributions name them
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)
_lock = threading.Lock()
_depth = 0
_saved = 1


def _find() -> Optional[Tuple[Callable[[int], None], Callable[[], int]]]:
    np.dot(np.ones((2, 2)), np.ones((2, 2)))  # make sure NumPy's BLAS is loaded
    try:
        maps = open("/proc/self/maps").read()
    except OSError:
        return None
    for path in sorted(set(re.findall(r"(/\S*openblas\S*\.(?:so|dylib)\S*)", maps))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for setter, getter in _SYMBOLS:
            if hasattr(lib, setter) and hasattr(lib, getter):
                set_fn, get_fn = getattr(lib, setter), getattr(lib, getter)
                set_fn.argtypes, get_fn.restype = [ctypes.c_int], ctypes.c_int
                return set_fn, get_fn
    return None


_API = _find()


def controllable() -> bool:
    """Whether the BLAS thread count can be set (OpenBLAS found)."""
    return _API is not None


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
