"""Keep freed memory in the process (glibc), so a denoising step does not page-fault.

Every step allocates the same temporaries (attention scores, projections, FFN activations:
0.3-1.5 MB each) and frees them. With glibc's defaults, blocks that size are either mmap'ed
and unmapped on free, or trimmed off the heap's top, and the next step touches fresh pages:
~800 page faults per step at the authors' config, measured with `perf stat`, 6-15 % of the
step. Raising the mmap and trim thresholds keeps those blocks for reuse. Peak memory is
unchanged (the blocks are the same); only their return to the OS is deferred.
"""
from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1  # glibc malloc.h
_M_MMAP_THRESHOLD = -3
_THRESHOLD = 256 << 20  # larger than any temporary of any supported model size
_done = False


def keep_freed_memory() -> bool:
    """Apply once per process; False where the C library is not glibc (nothing changes)."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the C library the interpreter runs on
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(_M_MMAP_THRESHOLD, _THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, _THRESHOLD))
    return _done
