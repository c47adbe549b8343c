"""How one network call of the denoiser runs: in the calling thread, or split over cores.

A call is B windows of N token rows each. Everything in a transformer layer but self-attention
is row-local, so a call splits two ways (`plan`):
- by windows, when they divide evenly into equal work: each core takes whole windows, from
  inputs to outputs, and nobody waits for anybody;
- by token rows (a live window, B = 1, or a guided pair whose conditioned half costs more):
  each core takes a block of rows of every window, and the cores meet once per layer, when
  every row's keys and values are in the call's shared buffers.
One core is the first way with one share. The model supplies `Work`, one share of a call
computed on a `Call`'s buffers; `Execution` decides the shares and who runs them: the calling
thread, a crew of threads (crew.py) or forked worker processes (processes.py), whose calls
are built in an arena of shared memory so that the children read them in place.
"""
from __future__ import annotations

import collections
import os
import statistics
import struct
import time
import warnings
import weakref
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import blas
from ..errors import S2MError
from .crew import Crew, Rendezvous
from .processes import Arena, Meeting, WorkerProcesses

F32 = np.float32
MODES = ("processes", "threads")
# Windows per core in one call shared with worker processes: three give each process's matrix
# products 900 rows at the authors' size and a sequence a third fewer calls (60 s offline at 50
# steps, eight interleaved rounds: 9.18-10.28 s against 9.32-11.53 s with two; with the older,
# slower elementwise kernels two had been best). Larger calls run in groups.
WINDOWS_PER_CORE = 3
MIN_ROWS_PER_CORE = 64  # below this a share's products are too small to pay for a meeting per layer


KIND_ROWS = 8  # calls whose last layers start within this many frames of each other are one kind


class CoreChooser:
    """All cores or one, per kind of call, from the calls' own times: the cheaper one, and the other
    `keep` calls in a row every `probe` calls so that its figure stays current.

    A call split by token rows meets once per layer, so it runs only as fast as its slowest
    process is scheduled: while other programs keep the cores busy, each meeting waits for a
    process that is off its CPU. Measured on the 2-core VM with other programs running (50-step
    windows, d 256): 79.6 ms median per step on two processes against 45.3 ms on one, and on a
    quiet machine 7 against 13 ms (docs/performance.md). Each choice's figure is the median of its
    last `keep` calls, so that one lucky or unlucky call does not flip the choice, and the choice
    changes only when the other is `margin` faster. A probe is `keep` calls in a row (every 240
    calls: the same share of the calls as one every 48) and replaces
    the other's figure: probed one call at a time, the figure of the choice left behind kept the
    calls that made it lose for `keep` probes, and a live session whose two-process calls were slowed
    for a moment (a burst of input, another program) stayed on one core for hundreds of calls at
    the authors' size, its windows taking 0.25 s where two processes take 0.16 s.
    """

    def __init__(self, cores: int, probe: int = 240, keep: int = 5, margin: float = 0.75) -> None:
        self.cores, self.probe, self.keep, self.margin = cores, probe, keep, margin
        # kind -> [choice, {cores: the last `keep` seconds}, calls, calls left in the probe]
        self._kinds: Dict[Tuple[int, int, int], List[Any]] = {}
        self.calls = self.one_core_calls = 0

    def pick(self, kind: Tuple[int, int, int]) -> int:
        state = self._kinds.setdefault(kind, [self.cores, {}, 0, 0])
        choice, seen, calls, probing = state
        state[2] = calls + 1
        other = 1 if choice == self.cores else self.cores
        if probing:
            state[3] = probing - 1
            return other
        # the first calls measure both (two of the preferred first: a first call warms caches up),
        # then every `probe` calls the other again, afresh
        if (other not in seen and calls >= 2) or (calls and calls % self.probe == 0):
            seen.pop(other, None)
            state[3] = self.keep - 1
            return other
        return choice

    def record(self, kind: Tuple[int, int, int], n: int, seconds: float) -> None:
        self.calls += 1
        self.one_core_calls += n == 1
        state = self._kinds[kind]
        seen = state[1]
        seen.setdefault(n, collections.deque(maxlen=self.keep)).append(seconds)
        choice = state[0]
        other = 1 if choice == self.cores else self.cores
        if state[3] == 0 and other in seen and choice in seen and statistics.median(seen[other]) < \
                self.margin * statistics.median(seen[choice]):
            state[0] = other

    def choices(self) -> Dict[Tuple[int, int, int], int]:
        return {k: v[0] for k, v in self._kinds.items()}


def parallel_mode(requested: Optional[str]) -> str:
    """How a call uses several cores: `requested`, else $S2M_PARALLEL, else processes where
    the OS can fork (Linux, macOS), threads elsewhere."""
    mode = requested or os.environ.get("S2M_PARALLEL") or ("processes" if hasattr(os, "fork") else "threads")
    if mode not in MODES:
        raise S2MError(f"parallel mode {mode!r} unknown; use one of {', '.join(MODES)}")
    if mode == "processes" and not hasattr(os, "fork"):
        raise S2MError("parallel mode 'processes' needs os.fork (Linux, macOS); use 'threads'")
    return mode


@dataclass(frozen=True)
class Share:
    """One core's part of a call of `windows` windows, the first `conditioned` of them with the
    insole condition, whose last layer computes frames keep_from.. only: part `index` of `parts`,
    by whole windows or (`by_rows`) by token rows of every window."""

    windows: int
    conditioned: int
    keep_from: int
    index: int = 0
    parts: int = 1
    by_rows: bool = False

    _RECORD = struct.Struct("<6q")  # how a share travels to a worker process

    def pack(self) -> bytes:
        return self._RECORD.pack(self.windows, self.conditioned, self.keep_from, self.index, self.parts,
                                 int(self.by_rows))

    @classmethod
    def unpack(cls, raw: bytes) -> Share:
        B, c, keep_from, i, n, by_rows = cls._RECORD.unpack(raw)
        return cls(B, c, keep_from, i, n, bool(by_rows))

    def _part(self, n: int) -> slice:
        return slice(n * self.index // self.parts, n * (self.index + 1) // self.parts)

    @property
    def window_slice(self) -> slice:
        """The windows this share computes."""
        return slice(0, self.windows) if self.by_rows else self._part(self.windows)

    def row_slice(self, rows: int) -> slice:
        """The token rows of each of its windows this share computes, of `rows`."""
        return self._part(rows) if self.by_rows else slice(0, rows)

    def part_of(self, rows: np.ndarray) -> np.ndarray:
        """Its part of the rows every window's last layer computes."""
        return rows[self._part(len(rows))] if self.by_rows else rows


def plan(B: int, N: int, conditioned: int, keep_from: int, cores: int) -> List[Share]:
    """The shares of a call of B windows of N token rows on at most `cores` cores."""
    n = max(1, min(cores, max(B, N // MIN_ROWS_PER_CORE)))
    by_rows = not (B % n == 0 and conditioned in (0, B))  # whole windows only when that is equal work
    return [Share(B, conditioned, keep_from, i, n, by_rows) for i in range(n)]


@dataclass(frozen=True)
class CallShape:
    """What a call's buffers hold, per window: W frames of `pose` values in and out, N = 3W token
    rows of width d, keys and values of `heads` heads in each of `layers` layers, and the
    condition's keys and values (`cross_heads` heads of dk) for every layer."""

    layers: int
    window: int
    tokens: int
    width: int
    heads: int
    cross_heads: int
    pose: int = 63
    folded: int = 2  # columns a folded LayerNorm appends to a row (kernels.FOLDED_COLS)

    def shapes(self, B: int) -> dict:
        L, W, N, d, H, C = self.layers, self.window, self.tokens, self.width, self.heads, self.cross_heads
        return {"x": (B, W, self.pose), "out": (B, W, self.pose), "h": (B, N, d),
                "kv": (L, 2, B, H, N, d // H), "y": (B, N, d + self.folded),
                "cond_k": (L, B, C, W, d // C), "cond_v": (L, B, C, W, d // C)}


@dataclass
class Call:
    """The buffers of one call of B windows. The model's `Work` reads x, t and the condition's
    keys and values and writes h (token rows), then out (frames keep_from.. of every window);
    `kv` (each layer's keys and values) and `y` (the last layer's normalized rows) are where
    token-row shares meet (None when the shares are whole windows)."""

    x: np.ndarray  # [B, W, 63]
    t: np.ndarray  # [B] int64 diffusion steps
    h: np.ndarray  # [B, N, d]
    out: np.ndarray  # [B, W, 63]
    cond_keys: Sequence[np.ndarray]  # per layer [c, 8, W, dk], c conditioned windows
    cond_values: Sequence[np.ndarray]
    kv: Optional[np.ndarray] = None  # [L, 2, B, H, N, e]
    y: Optional[np.ndarray] = None  # [B, N, d + 2]

    @classmethod
    def in_arena(cls, arena: Arena, share: Share) -> Call:
        """The call `share` belongs to, in the worker processes' shared arena."""
        B, c = share.windows, share.conditioned
        L = arena["cond_k"].shape[0]
        return cls(arena["x"][:B], arena["t"][:B], arena["h"][:B], arena["out"][:B],
                   [arena["cond_k"][l, :c] for l in range(L)], [arena["cond_v"][l, :c] for l in range(L)],
                   arena["kv"][:, :, :B], arena["y"][:B])


Work = Callable[[Call, Share, Optional[Callable[[], None]]], None]  # one share: (call, share, meet)


class Execution:
    """Runs a model's calls on its cores: serially (one core), or split between the calling thread
    and a crew of threads (`mode` "threads") or forked worker processes ("processes")."""

    def __init__(self, work: Work, shape: CallShape, cores: int, mode: str = "none", adaptive: bool = False) -> None:
        self.work, self.shape, self.mode = work, shape, mode
        self.cores = cores if mode != "none" else 1
        # calls whose caller did not say how many cores: all or one, whichever runs faster now
        self.chooser = CoreChooser(self.cores) if adaptive and self.cores > 1 else None
        # windows per call that use every core best (a sequence's default chunk)
        self.call_windows = WINDOWS_PER_CORE * self.cores if mode == "processes" else 2
        self.crew: Optional[Crew] = None
        self.workers: Optional[WorkerProcesses] = None
        if mode == "threads":
            self.crew = Crew(self.cores)
            weakref.finalize(self, self.crew.close)  # its threads end with the model
        elif mode == "processes":
            # allocated before forking: the children use it as it is
            self._arena = Arena(shape.shapes(self.call_windows), {"t": (self.call_windows,)})
            self._arena_cond: Any = None  # (condition keys, first window, windows) now in the arena
            self.workers = WorkerProcesses(self.cores - 1, self._serve)
            weakref.finalize(self, self.workers.close)  # so do its processes

    # ---- what a sequence asks -------------------------------------------------------------
    @property
    def splits_windows(self) -> bool:
        """A call's windows are shared between processes: a chunk's costliest window (the first
        of a sequence, all of whose frames are predicted) is best run in a call of its own."""
        return self.workers is not None

    @property
    def chains(self) -> int:
        """Independent sampler chains a caller runs side by side (`run_chains`), each with
        calls of one core; 1: the calls themselves use every core."""
        return self.crew.n if self.crew is not None else 1

    def run_chains(self, fn: Callable[[int], None], n: int) -> None:
        """fn(0) .. fn(n - 1) at once, one per member of the crew (n <= `chains`)."""
        with blas.single_threaded():
            self.crew.run(fn, list(range(n)))  # type: ignore[union-attr]

    # ---- one call ---------------------------------------------------------------------------
    def call(self, x: np.ndarray, t: np.ndarray, cond_keys: Sequence[np.ndarray], cond_values: Sequence[np.ndarray],
             conditioned: int, keep_from: int, cores: Optional[int] = None) -> np.ndarray:
        """The predictions [B, W, 63] of a call (frames before keep_from are 0); BLAS must be
        single-threaded around it. cores: at most this many (1: the calling thread alone)."""
        B = len(x)
        n = min(cores or self.cores, self.cores, max(B, self.shape.tokens // MIN_ROWS_PER_CORE))
        if cores is None and n > 1 and self.chooser is not None:
            kind = (B, conditioned, keep_from // KIND_ROWS)  # a window caught up costs what its hop's does
            n = min(n, self.chooser.pick(kind))
            t0 = time.perf_counter()
            out = self._call(x, t, cond_keys, cond_values, conditioned, keep_from, n)
            self.chooser.record(kind, n if n == 1 else self.cores, time.perf_counter() - t0)
            return out
        return self._call(x, t, cond_keys, cond_values, conditioned, keep_from, n)

    def _call(self, x: np.ndarray, t: np.ndarray, cond_keys: Sequence[np.ndarray], cond_values: Sequence[np.ndarray],
              conditioned: int, keep_from: int, n: int) -> np.ndarray:
        B = len(x)
        whole = self.workers is not None and self.workers.broken is None
        try:
            if n > 1 and self.workers is not None:
                if self.workers.acquire():  # else busy with another thread's call: this one runs alone
                    try:
                        return self._in_processes(x, t, cond_keys, cond_values, conditioned, keep_from, n)
                    finally:
                        self.workers.release()
            elif n > 1 and self.crew is not None:
                return self._in_threads(x, t, cond_keys, cond_values, conditioned, keep_from, n)
        except S2MError:
            if not (whole and self.workers.broken is not None):  # type: ignore[union-attr]
                raise
            # A worker process died during the call (the OOM killer, a stray signal): nothing of
            # the call is kept; it runs again in this process, as every later call will.
            warnings.warn(f"{self.workers.broken}; the model continues in this process only",  # type: ignore[union-attr]
                          RuntimeWarning, stacklevel=3)
        call = self._local(x, t, cond_keys, cond_values)
        self.work(call, Share(B, conditioned, keep_from), None)
        return call.out

    def _local(self, x: np.ndarray, t: np.ndarray, cond_keys: Sequence[np.ndarray],
               cond_values: Sequence[np.ndarray], by_rows: bool = False) -> Call:
        """A call's buffers in this process's memory."""
        s = self.shape.shapes(len(x))
        call = Call(x, t, np.empty(s["h"], F32), np.zeros(s["out"], F32), cond_keys, cond_values)
        if by_rows:  # per layer, so no thread overwrites keys in use
            call.kv, call.y = np.empty(s["kv"], F32), np.empty(s["y"], F32)
        return call

    def _in_threads(self, x: np.ndarray, t: np.ndarray, cond_keys: Sequence[np.ndarray],
                    cond_values: Sequence[np.ndarray], conditioned: int, keep_from: int, n: int) -> np.ndarray:
        shares = plan(len(x), self.shape.tokens, conditioned, keep_from, n)
        call = self._local(x, t, cond_keys, cond_values, shares[0].by_rows)
        meet = Rendezvous(len(shares)) if shares[0].by_rows else None

        def run(share: Share) -> None:
            try:
                self.work(call, share, None if meet is None else lambda: meet.wait(share.index))
            except BaseException:
                if meet is not None:
                    meet.abort()  # never leave the other threads waiting
                raise

        self.crew.run(run, shares)  # type: ignore[union-attr]
        return call.out

    def _in_processes(self, x: np.ndarray, t: np.ndarray, cond_keys: Sequence[np.ndarray],
                      cond_values: Sequence[np.ndarray], conditioned: int, keep_from: int, n: int) -> np.ndarray:
        """Groups of at most `call_windows` windows, each built in the arena and split between
        this process and the workers."""
        A, G = self._arena, self.call_windows
        B, W, _ = x.shape
        out = np.zeros_like(x)
        for g in range(0, B, G):
            b = min(G, B - g)
            c = max(0, min(conditioned - g, b))  # windows of this group that are conditioned
            A["x"][:b] = x[g: g + b]
            A["t"][:b] = t[g: g + b]
            held = self._arena_cond
            if c and not (held is not None and held[0] is cond_keys and held[1:] == (g, c)):
                self._arena_cond = (cond_keys, g, c)  # a sampler passes one condition to all its steps
                for l in range(len(cond_keys)):
                    A["cond_k"][l, :c] = cond_keys[l][g: g + c]
                    A["cond_v"][l, :c] = cond_values[l][g: g + c]
            shares = plan(b, self.shape.tokens, c, keep_from, n)
            call = Call.in_arena(A, shares[0])
            if len(shares) == 1:  # too few rows to share (a last group of one small window)
                self.work(call, shares[0], None)
            else:
                self.workers.run([s.pack() for s in shares[1:]], partial(self._share, call, shares[0]))  # type: ignore[union-attr]
            out[g: g + b, keep_from:] = A["out"][:b, keep_from:]
        return out

    def _serve(self, job: bytes, meeting: Meeting) -> None:
        """A worker process's side of a call: its share, on the arena."""
        share = Share.unpack(job)
        self._share(Call.in_arena(self._arena, share), share, meeting)

    def _share(self, call: Call, share: Share, meeting: Meeting) -> None:
        self.work(call, share, meeting.wait if share.by_rows else None)

