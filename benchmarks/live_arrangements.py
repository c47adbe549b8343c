"""Ways to run the live step on two cores, alternating in one process: which is steadiest.

At the authors' size (d 256, W 100, T 200), worker processes: blocks of steady-state live
windows run in turn (a) on both cores, the scheduler free to place the processes, (b) with the
model's worker process pinned to one core and the calling thread to the other
(os.sched_setaffinity), (c) with only the worker pinned, (d) on one core, (e) with the model's
CoreChooser picking all cores or one per call from the latest calls' times (the default when
nobody chose the cores). Prints each one's median and 90th percentile ms per step over every
window, and the processes' run-queue wait per step (/proc/PID/task/*/schedstat).
Run: python benchmarks/live_arrangements.py [--rounds 6] [--windows 4] [--steps 50]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from s2m_embedded.model import load_model
from s2m_embedded.noise import SeededNoise
from s2m_embedded.parallel.execution import CoreChooser
from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle
from s2m_embedded.sequence import WindowPlan, _Sampler


def wait_s(pid: int) -> float:
    return sum(int(open(f"/proc/{pid}/task/{t}/schedstat").read().split()[1])
               for t in os.listdir(f"/proc/{pid}/task")) / 1e9


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--windows", type=int, default=4)
    p.add_argument("--steps", type=int, default=50)
    a = p.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise SystemExit("needs two CPUs")
    os.environ.pop("S2M_PIN", None)
    with tempfile.TemporaryDirectory() as tmp:
        m = load_model(random_bundle(Path(tmp) / "b.s2m.npz", AUTHORS_CONFIG), threads=2, adaptive=False)
    worker = m.execution.workers.children[0].pid
    W = m.window
    c = np.random.default_rng(0).standard_normal((1, W, 50)).astype(np.float32)
    core = _Sampler(m, a.steps, "ddpm", 1.0, SeededNoise(0, (W, 63)))
    _, carry = core.run([WindowPlan(0, 0, 0)], c, None)
    chooser = CoreChooser(2)
    free = set(cpus)
    arrangements = {  # (the calling process's CPUs, the worker's, cores per call, chooser)
        "two cores": (free, free, None, None),
        "both pinned": ({cpus[0]}, {cpus[1]}, None, None),
        "worker pinned": (free, {cpus[1]}, None, None),
        "one core": (free, free, 1, None),
        "adaptive": (free, free, None, chooser),
    }
    times: Dict[str, List[float]] = {k: [] for k in arrangements}
    waits: Dict[str, List[float]] = {k: [] for k in arrangements}
    i = 1
    for r in range(a.rounds):
        order = list(arrangements) if r % 2 == 0 else list(arrangements)[::-1]
        for name in order:
            parent, child, threads, m.execution.chooser = arrangements[name]
            os.sched_setaffinity(0, parent)
            os.sched_setaffinity(worker, child)
            for _ in range(a.windows):
                w0 = wait_s(os.getpid()) + wait_s(worker)
                t0 = time.perf_counter()
                core.run([WindowPlan(i, W // 2, W // 2)], c, carry, threads=threads)
                times[name].append((time.perf_counter() - t0) / a.steps * 1e3)
                waits[name].append((wait_s(os.getpid()) + wait_s(worker) - w0) / a.steps * 1e3)
                i += 1
    os.sched_setaffinity(0, set(cpus))
    print(f"adaptive: calls on one core {chooser.one_core_calls} of {chooser.calls}")
    print(f"live step, 2 processes, {a.steps} steps a window, {a.rounds} alternating rounds of {a.windows} windows:")
    for name in arrangements:
        t, w = times[name], waits[name]
        print(f"  {name:<14} median {np.median(t):6.2f}  p90 {np.percentile(t, 90):6.2f}  best {min(t):6.2f} ms/step;"
              f"  run-queue wait median {np.median(w):5.2f} ms/step")


if __name__ == "__main__":
    main()
