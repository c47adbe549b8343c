"""Worker processes that take a share of every network call: the model's second core without the GIL.

Why processes and not threads: a denoising step is a few hundred NumPy calls of 10-100 us each.
Two threads running them contend for Python's GIL between calls; every time one has to wait, it
sleeps on a futex and its core idles, and on the 2-core board this costs 15-20 % of each
thread's work (measured: one layer on 150 token rows, 3.29 ms in two threads against 2.84 ms
in two processes, 2.64 ms alone). Forked processes share no GIL.

How: `WorkerProcesses(n, serve)` forks n copies of the calling process once the model's weights
are prepared (the children inherit them, copy-on-write) and its `Arena` of shared memory is
allocated. For each call the parent writes the inputs into the arena, sends each child its job
(opaque bytes: execution.py packs and unpacks them) through its pipe, runs its own share, and
waits for every child's final token. Shares that meet (token-row splits: once per layer, when
all rows' keys and values are in the arena) do so through `Meeting.wait`: the children write
b"m" and wait for b"g".

Pipes carry everything else too, so the kernel orders the shared-memory writes before the
token that announces them (no reliance on x86's store order: boards are ARM). A child that
dies closes its pipe: the parent reads EOF, warns, and the model redoes the call and goes on in
one process.
A parent that dies closes the children's pipes: they read EOF and exit.

Per-job protocol. Parent -> child: b"J" + length (4 bytes) + job, later b"g" (go on) or b"A" (abort) at
meetings; stray bytes before b"J" are skipped, so an abort that arrives after the child
finished is harmless. Child -> parent: any number of b"m", then exactly one terminal token:
b"d" (done), b"a" (aborted at a meeting), or b"E" + length + message (its error).
"""
from __future__ import annotations

import mmap
import os
import select
import signal
import struct
import threading
import time
import warnings
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..errors import S2MError

F32 = np.float32
_LENGTH = struct.Struct("<I")


class _Aborted(Exception):
    """The parent gave up on the job at a meeting (an error elsewhere)."""


# How long a waiting process polls its pipe before it sleeps in the kernel. A sleeping process's
# core idles, and on a virtual machine an idle core is halted and handed back to the host: waking
# it took 0.05-2 ms (measured), against a step's 5-10 ms. Steps come every few ms, so a worker
# polls through the gap between them; between live windows (up to the 1.67 s hop) it sleeps.
SPIN_S = 0.02


# How long the parent waits for a child's next token before it calls the child stuck (stopped by
# SIGSTOP, or hung), kills it and redoes the call itself: a child's share takes no longer than the
# parent's own, which it has finished by then.
STALL_S = 2.0


def _read(fd: int, n: int, spin_s: float = SPIN_S, timeout: Optional[float] = None) -> Optional[bytes]:
    """Up to n bytes from a non-blocking pipe: polled for spin_s, then a blocking wait. b"" at EOF;
    None if `timeout` seconds passed without a byte."""
    deadline = None
    give_up = None if timeout is None else time.perf_counter() + timeout
    while True:
        try:
            return os.read(fd, n)  # releases the GIL: the parent's other threads run meanwhile
        except BlockingIOError:
            pass
        now = time.perf_counter()
        if deadline is None:
            deadline = now + spin_s
        elif now > deadline:
            if give_up is None:
                select.select([fd], [], [])
            elif now >= give_up or not select.select([fd], [], [], give_up - now)[0]:
                if time.perf_counter() >= give_up:
                    return None


def _read_exact(fd: int, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = _read(fd, n - len(out))
        if not chunk:
            return out
        out += chunk
    return out


class Arena:
    """Shared float32 and int64 arrays, allocated before forking (anonymous MAP_SHARED memory)."""

    def __init__(self, shapes: Dict[str, Tuple[int, ...]], int_shapes: Dict[str, Tuple[int, ...]]) -> None:
        self.arrays: Dict[str, np.ndarray] = {}
        for name, shape in shapes.items():
            self.arrays[name] = self._alloc(shape, F32)
        for name, shape in int_shapes.items():
            self.arrays[name] = self._alloc(shape, np.int64)

    @staticmethod
    def _alloc(shape: Tuple[int, ...], dtype: Any) -> np.ndarray:
        n = int(np.prod(shape))
        buf = mmap.mmap(-1, max(1, n * np.dtype(dtype).itemsize))  # anonymous, MAP_SHARED
        return np.frombuffer(buf, dtype, n).reshape(shape)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


class Meeting:
    """Where the processes sharing a job meet: `wait()` returns once every one of them is there."""

    def wait(self) -> None:
        raise NotImplementedError


class _ParentMeet(Meeting):
    """The parent's side: collects every child's b"m", then sends each b"g"."""

    def __init__(self, pool: WorkerProcesses, n: int) -> None:
        self.pool, self.n = pool, n  # the children with a share of this job

    def wait(self) -> None:
        n = self.n
        for i in range(n):
            self.pool.expect_meeting(i)
        for i in range(n):
            self.pool.send(i, b"g")


class _ChildMeet(Meeting):
    def __init__(self, down: int, up: int) -> None:
        self.down, self.up = down, up

    def wait(self) -> None:
        os.write(self.up, b"m")
        token = _read(self.down, 1)
        if token == b"A":
            raise _Aborted()
        if token != b"g":
            os._exit(0)  # the parent is gone


class _Child:
    def __init__(self, pid: int, down: int, up: int) -> None:
        self.pid, self.down, self.up = pid, down, up
        self.terminal: Optional[bytes] = None  # this job's final token, once read
        self.error: Optional[str] = None


Serve = Callable[[bytes, Meeting], None]  # a child's side of one job: (job, its meeting)


class WorkerProcesses:
    """n forked children, each running `serve(job, meeting)` for every job it is sent (see the module doc)."""

    def __init__(self, n: int, serve: Serve) -> None:
        self.owner = os.getpid()  # a process forked from ours later must not drive our children
        self.children: List[_Child] = []
        self._lock = threading.Lock()
        self.broken: Optional[str] = None
        self.jobs = 0  # calls shared with the children so far
        for _ in range(n):
            self._spawn(serve)

    def _spawn(self, serve: Serve) -> None:
        down_r, down_w = os.pipe()
        up_r, up_w = os.pipe()
        with warnings.catch_warnings():
            # Python >= 3.12 warns on fork() in a process with threads: a child that takes a lock
            # held by another thread at fork time would hang. The child here runs NumPy and
            # single-threaded BLAS on its own data only and never returns into the parent's code.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # the child: serve until the parent closes the pipe, never return
            code = 1
            try:
                os.close(down_w)
                os.close(up_r)
                _child_setup(keep=(down_r, up_w))
                os.set_blocking(down_r, False)
                os.write(up_w, b"r")  # set up: holds none of the parent's files any more
                _serve(serve, down_r, up_w)
                code = 0
            finally:
                os._exit(code)
        os.close(down_r)
        os.close(up_w)
        self.children.append(_Child(pid, down_w, up_r))
        os.set_blocking(up_r, False)
        if _read(up_r, 1, spin_s=0.0) != b"r":
            self.close()
            raise S2MError(f"worker process {pid} failed to start; use parallel='threads' or threads=1")

    # ---- the parent's side ------------------------------------------------------------
    def acquire(self) -> bool:
        """Take the children for one call (False: busy with another thread, broken, or not ours)."""
        if self.broken is not None or os.getpid() != self.owner or not self.children:
            return False
        return self._lock.acquire(blocking=False)

    def release(self) -> None:
        self._lock.release()

    def run(self, jobs: Sequence[bytes], own: Callable[[Meeting], None]) -> None:
        """Send jobs[i] to child i, run `own(meeting)` here, wait for every child's final token."""
        self.jobs += 1
        for i, job in enumerate(jobs):
            self.children[i].terminal, self.children[i].error = None, None
            self.send(i, b"J" + _LENGTH.pack(len(job)) + job)
        try:
            own(_ParentMeet(self, len(jobs)))
            for i in range(len(jobs)):
                self._finish(i)
        except BaseException:
            self._abort(len(jobs))
            raise
        errors = [c.error for c in self.children[: len(jobs)] if c.error is not None]
        if errors:
            raise S2MError(f"a worker process of the model failed: {errors[0]}")

    def send(self, i: int, data: bytes) -> None:
        try:
            os.write(self.children[i].down, data)
        except OSError:  # EPIPE: it has exited
            self._break(f"worker process {self.children[i].pid} ended unexpectedly")

    def expect_meeting(self, i: int) -> None:
        token = self._token(i)
        if token != b"m":
            raise S2MError(f"a worker process of the model failed: {self.children[i].error}")

    def _finish(self, i: int) -> None:
        while self.children[i].terminal is None:
            self._token(i)

    def _token(self, i: int) -> bytes:
        child = self.children[i]
        token = _read(child.up, 1, timeout=STALL_S)
        if token is None:  # stopped (SIGSTOP) or hung: closing its pipe would not end it
            for c in self.children:
                try:
                    os.kill(c.pid, signal.SIGKILL)
                except OSError:
                    pass
            self._break(f"worker process {child.pid} did not answer for {STALL_S:g} s (stopped or stuck); "
                        "it was killed")
        if not token:
            self._break(f"worker process {child.pid} ended unexpectedly")
        if token == b"E":
            (length,) = _LENGTH.unpack(_read_exact(child.up, _LENGTH.size))
            child.error = _read_exact(child.up, length).decode("utf-8", "replace")
        if token in (b"d", b"a", b"E"):
            child.terminal = token
        return token

    def _abort(self, n_jobs: int) -> None:
        """Bring every child of the job back to waiting for the next one (or mark the pool broken)."""
        if self.broken is not None:
            return
        try:
            for i, child in enumerate(self.children[:n_jobs]):
                if child.terminal is None:
                    self.send(i, b"A")
            for i in range(n_jobs):
                self._finish(i)
        except BaseException:
            self.close()
            self.broken = "interrupted while stopping a job"

    def _break(self, why: str) -> None:
        self.broken = why
        self.close()
        raise S2MError(f"{why}; the model continues in this process only")

    def close(self) -> None:
        """End the children (they read EOF) and reap them."""
        if os.getpid() != self.owner:
            return
        children, self.children = self.children, []
        for child in children:
            for fd in (child.down, child.up):
                try:
                    os.close(fd)
                except OSError:
                    pass
        for child in children:
            _reap(child.pid)

    def child_rss_mb(self) -> List[float]:
        """Peak resident memory of each child (VmHWM), MB; shared pages count in both processes."""
        out = []
        for child in self.children:
            try:
                for line in open(f"/proc/{child.pid}/status"):
                    if line.startswith("VmHWM:"):
                        out.append(int(line.split()[1]) / 1024)
            except OSError:
                pass
        return out


def _reap(pid: int, grace_s: float = 2.0) -> None:
    deadline = time.monotonic() + grace_s
    while True:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return
        if done:
            return
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return
        time.sleep(0.005)


# ---- the child's side -----------------------------------------------------------------
def _child_setup(keep: Tuple[int, ...]) -> None:
    """Detach from the parent's terminal, files and signals: the child only computes."""
    # Ctrl-C and a service manager's SIGTERM reach the whole process group: they are the
    # parent's to handle (it flushes what was reconstructed); a worker leaves at EOF on its pipe.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    devnull = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(devnull, fd)  # a parent's stdout pipe must reach EOF when the parent exits
    hi = max(keep)
    lo = 3
    for fd in sorted(keep):
        os.closerange(lo, fd)  # serial ports, sockets, files: the child holds none open
        lo = fd + 1
    os.closerange(hi + 1, 1 << 16)
    from .. import blas

    blas.set_threads(1)


def _serve(serve: Serve, down: int, up: int) -> None:
    meet = _ChildMeet(down, up)
    while True:
        token = _read(down, 1)
        if not token:
            return
        if token != b"J":
            continue  # an abort for a job this child had already finished
        raw = _read_exact(down, _LENGTH.size)
        if len(raw) < _LENGTH.size:
            return
        (length,) = _LENGTH.unpack(raw)
        job = _read_exact(down, length)
        if len(job) < length:
            return
        try:
            serve(job, meet)
        except _Aborted:
            os.write(up, b"a")
        except Exception as e:  # reported to the parent, which raises it
            msg = f"{type(e).__name__}: {e}".encode("utf-8", "replace")[:4000]
            os.write(up, b"E" + _LENGTH.pack(len(msg)) + msg)
        else:
            os.write(up, b"d")
