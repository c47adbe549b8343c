"""How many cores a model's steps use when nobody said (no `threads=`, `--threads` or $S2M_THREADS).

Every core is not always faster: a board running other software, or a model too small to pay for
the meetings between processes, can make two worker processes slower than one. So the model times
a live step on one core and on all of them (alternating rounds, medians) and keeps the faster. The
choice is cached per machine, BLAS, NumPy and model size in $XDG_CACHE_HOME/s2m/cores.json
(default ~/.cache/s2m/cores.json) for a day, so start-up pays for the measurement once; delete the
file to measure again. A cache that cannot be read or written is ignored: the measurement is
redone.
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable, Dict, Optional, Tuple

import numpy as np

from . import blas
from .atomic import atomic_file
from .errors import S2MError

CACHE_VERSION = 1
MAX_AGE_S = 24 * 3600.0  # a board's other load changes; a day-old figure is measured again
ROUNDS = 3  # 8 live steps in all with the warm-ups: about 5 s with the reference BLAS on x86


def cache_path() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "s2m" / "cores.json"


def machine_key(cores: int, model: str) -> str:
    """What the figure depends on: this machine, its cores, NumPy and its BLAS, the model's size."""
    return "|".join([platform.node(), platform.machine(), f"{cores} cores", f"numpy {np.__version__}",
                     f"{blas.LOADED.vendor} {blas.LOADED.threading}", model])


def _read() -> Dict[str, dict]:
    try:
        data = json.loads(cache_path().read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("version") != CACHE_VERSION or not isinstance(data.get("entries"), dict):
        return {}
    return {k: v for k, v in data["entries"].items() if isinstance(v, dict)}


def entries() -> Dict[str, dict]:
    """Every cached choice (key: machine_key)."""
    return _read()


def cached(key: str, cores: int) -> Optional[dict]:
    entry = _read().get(key)
    try:
        fresh = 0 <= time.time() - float(entry["measured_at"]) < MAX_AGE_S  # type: ignore[index]
        if fresh and int(entry["threads"]) in (1, cores):  # type: ignore[index]
            return entry
    except (TypeError, KeyError, ValueError):
        pass
    return None


def store(key: str, entry: dict) -> None:
    entries = _read()
    entries[key] = entry
    path = cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path, "w", "cores cache") as f:
            json.dump({"version": CACHE_VERSION, "entries": entries}, f, indent=1, sort_keys=True)
    except (OSError, S2MError):
        pass  # a read-only home: measured again next time


def measure(step: Callable[[int], None], cores: int, rounds: int = ROUNDS) -> Tuple[float, float]:
    """Median seconds of step(1) and step(cores), run alternately after one warm-up each."""
    step(1)
    step(cores)
    one, every = [], []
    for _ in range(rounds):
        for n, times in ((1, one), (cores, every)):
            started = time.perf_counter()
            step(n)
            times.append(time.perf_counter() - started)
    return statistics.median(one), statistics.median(every)


def choose(key: str, step: Callable[[int], None], cores: int) -> dict:
    """{"threads": 1 or cores, "one_ms", "all_ms", "source": "cached" or "measured"}."""
    entry = cached(key, cores)
    if entry is not None:
        return {**entry, "source": "cached"}
    one, every = measure(step, cores)
    entry = {"threads": cores if every < one else 1, "one_ms": round(one * 1e3, 3), "all_ms": round(every * 1e3, 3),
             "measured_at": time.time()}
    store(key, entry)
    return {**entry, "source": "measured"}
