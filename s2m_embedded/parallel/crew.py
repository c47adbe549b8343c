"""A fixed crew of worker threads for one model, and the rendezvous its members meet at.

A denoising step lasts a few milliseconds and its threads meet once per layer, so the cost of
handing out work and of meeting matters: `concurrent.futures` and `threading.Barrier` are
built on Python-level condition variables and cost ~100 us per hand-off or meeting on this
2-core board (measured); a `queue.SimpleQueue` is a C-level semaphore and costs ~30 us.
Everything here is built from SimpleQueues.
"""
from __future__ import annotations

import queue
import threading
from typing import Any, Callable, List, Optional, Sequence


class Broken(Exception):
    """A member of the crew failed while others waited for it at a rendezvous."""


class Rendezvous:
    """A barrier for parties 0..n-1 (each passes its own index). Party 0 collects the others'
    arrivals and then lets them go. `abort()` wakes every waiter with `Broken`."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._arrived: queue.SimpleQueue = queue.SimpleQueue()
        self._go: List[queue.SimpleQueue] = [queue.SimpleQueue() for _ in range(n)]

    def wait(self, party: int) -> None:
        if party == 0:
            for _ in range(self.n - 1):
                if not self._arrived.get():
                    raise Broken("a worker thread failed")
            for q in self._go[1:]:
                q.put(True)
        else:
            self._arrived.put(True)
            if not self._go[party].get():
                raise Broken("a worker thread failed")

    def abort(self) -> None:
        for _ in range(self.n):
            self._arrived.put(False)
        for q in self._go:
            q.put(False)


class Crew:
    """n - 1 daemon threads plus the caller: `run(fn, args)` calls fn(args[i]) on member i
    (member 0 is the calling thread) and returns when all are done, re-raising the first error."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._tasks: List[queue.SimpleQueue] = [queue.SimpleQueue() for _ in range(n - 1)]
        self._done: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()  # one run at a time: the members are shared
        for q in self._tasks:
            threading.Thread(target=self._serve, args=(q,), daemon=True, name="s2m-crew").start()

    def _serve(self, tasks: queue.SimpleQueue) -> None:
        while True:
            job = tasks.get()
            if job is None:
                return
            fn, arg = job
            try:
                fn(arg)
            except BaseException as e:  # reported to the caller, who re-raises it
                self._done.put(e)
            else:
                self._done.put(None)

    def run(self, fn: Callable[[Any], None], args: Sequence[Any]) -> None:
        if len(args) > self.n:
            raise ValueError(f"{len(args)} parts for a crew of {self.n}")
        with self._lock:
            for q, arg in zip(self._tasks, args[1:]):
                q.put((fn, arg))
            first: Optional[BaseException] = None
            try:
                fn(args[0])
            except BaseException as e:
                first = e
            errors = [self._done.get() for _ in args[1:]]
        for e in [first, *errors]:
            if e is not None and not isinstance(e, Broken):
                raise e
        if first is not None or any(errors):
            raise Broken("a worker thread failed")

    def close(self) -> None:
        for q in self._tasks:
            q.put(None)
