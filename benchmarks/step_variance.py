"""What differs between a fast and a slow live window of the same call, at the authors' size.

Times steady-state live windows (B = 1, first half inpainted, d 256, W 100, T 200) and reads,
around each window, the counters this VM offers (its PMU is not exposed: `perf stat` reports
hardware events as <not supported>, so cache misses cannot be counted here):
- the machine's steal time (/proc/stat: time the hypervisor ran something else on our vCPUs),
  and its user, system and idle time;
- per process (this one and the model's worker processes): time on a CPU and time waiting in the
  run queue (/proc/PID/schedstat), minor page faults (/proc/PID/stat), voluntary and
  involuntary context switches (/proc/PID/status), and on which CPU it ran last (migrations).
Then compares the fastest quarter of the windows with the slowest quarter, side by side with
ONNX Runtime's step when it is installed (same weights, exported in a subprocess).

Run: python benchmarks/step_variance.py [--windows 24] [--steps 200] [--threads 2] [--no-onnx]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np

from s2m_embedded import onnx_baseline
from s2m_embedded.model import load_model
from s2m_embedded.noise import SeededNoise
from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle
from s2m_embedded.sequence import WindowPlan, _Sampler

TICK = os.sysconf("SC_CLK_TCK")


def machine() -> Dict[str, float]:
    f = open("/proc/stat").readline().split()[1:]
    user, nice, system, idle, iowait, irq, softirq, steal = (int(v) / TICK for v in f[:8])
    return {"user_s": user + nice, "system_s": system + irq + softirq, "idle_s": idle + iowait, "steal_s": steal}


def process(pid: int) -> Dict[str, float]:
    """Counters of every thread of process `pid`, summed (ONNX Runtime's pool threads included)."""
    stat = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    out = {"run_s": 0.0, "runqueue_wait_s": 0.0, "slices": 0, "minor_faults": int(stat[7]), "cpu": int(stat[36]),
           "voluntary_switches": 0, "involuntary_switches": 0}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            run_ns, wait_ns, slices = (int(v) for v in open(f"/proc/{pid}/task/{tid}/schedstat").read().split())
            status = open(f"/proc/{pid}/task/{tid}/status").read().splitlines()
        except OSError:  # a thread that ended meanwhile
            continue
        out["run_s"] += run_ns / 1e9
        out["runqueue_wait_s"] += wait_ns / 1e9
        out["slices"] += slices
        for line in status:
            if line.startswith("voluntary_ctxt_switches"):
                out["voluntary_switches"] += int(line.split()[1])
            elif line.startswith("nonvoluntary_ctxt_switches"):
                out["involuntary_switches"] += int(line.split()[1])
    return out


def measure(run: Callable[[], None], pids: List[int], windows: int) -> List[Dict[str, float]]:
    rows = []
    for _ in range(windows):
        m0, p0 = machine(), [process(p) for p in pids]
        t0 = time.perf_counter()
        run()
        dt = time.perf_counter() - t0
        m1, p1 = machine(), [process(p) for p in pids]
        row = {"seconds": dt, **{k: m1[k] - m0[k] for k in m0}}
        for i, (a, b) in enumerate(zip(p0, p1)):
            for k in a:
                if k == "cpu":
                    row[f"p{i} migrated"] = float(a[k] != b[k])
                else:
                    row[f"p{i} {k}"] = b[k] - a[k]
        rows.append(row)
    return rows


def report(label: str, rows: List[Dict[str, float]], steps: int) -> None:
    rows = sorted(rows, key=lambda r: r["seconds"])
    q = max(1, len(rows) // 4)
    fast, slow = rows[:q], rows[-q:]
    ms = [r["seconds"] / steps * 1e3 for r in rows]
    print(f"{label}: {len(rows)} windows of {steps} steps, ms/step best {ms[0]:.2f} median {np.median(ms):.2f} "
          f"p90 {np.percentile(ms, 90):.2f} worst {ms[-1]:.2f}")
    print(f"  {'per window (mean)':<34} {'fastest quarter':>16} {'slowest quarter':>16}")
    for k in rows[0]:
        a, b = np.mean([r[k] for r in fast]), np.mean([r[k] for r in slow])
        unit = "ms" if k.endswith("_s") or k == "seconds" else ""
        scale = 1e3 if unit else 1.0
        print(f"  {k + (' (' + unit + ')' if unit else ''):<34} {a * scale:16.1f} {b * scale:16.1f}")
    corr = {k: float(np.corrcoef([r["seconds"] for r in rows], [r[k] for r in rows])[0, 1])
            for k in rows[0] if k != "seconds" and np.std([r[k] for r in rows]) > 0}
    top = sorted(corr.items(), key=lambda kv: -abs(kv[1]))[:4]
    print("  correlation with the window's time: " + ", ".join(f"{k} {v:+.2f}" for k, v in top))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--windows", type=int, default=24)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-onnx", action="store_true")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = random_bundle(Path(tmp) / "b.s2m.npz", AUTHORS_CONFIG)
        m = load_model(path, threads=a.threads)
        ort = None
        if not a.no_onnx and onnx_baseline.available() is None:
            g = onnx_baseline.export(path, Path(tmp) / "step.onnx")
            ort = [onnx_baseline.OrtStep(g, n, m.window, m.diffusion_steps) for n in (a.threads, 1)]
    W = m.window
    c = np.random.default_rng(0).standard_normal((1, W, 50)).astype(np.float32)
    core = _Sampler(m, a.steps, "ddpm", 1.0, SeededNoise(0, (W, 63)))
    workers = [ch.pid for ch in m.execution.workers.children] if m.execution.workers else []
    print(f"pid {os.getpid()} (p0), workers {workers} (p1..); model parallel={m.parallel}, threads={m.threads}")

    def numpy_window(threads=None):
        _, carry = core.run([WindowPlan(0, 0, 0)], c, None, threads=threads)
        state = {"carry": carry, "i": 1}

        def run() -> None:
            core.run([WindowPlan(state["i"], W // 2, W // 2)], c, state["carry"], threads=threads)
            state["i"] += 1
        return run

    def ort_window(step):
        rng = np.random.default_rng(0)
        state = {"prev": step.window_chain(a.steps, c, None, rng)[1]}

        def run() -> None:
            state["prev"] = step.window_chain(a.steps, c, state["prev"], rng)[1]
        return run

    half = a.windows // 2  # interleaved halves, so drift over minutes falls on both sides
    rows: Dict[str, List[Dict[str, float]]] = {}
    sides = [(f"numpy live, {m.threads} cores", lambda: numpy_window(), [os.getpid(), *workers]),
             ("numpy live, one core", lambda: numpy_window(1), [os.getpid()])]
    if ort:
        sides += [(f"ONNX Runtime, {a.threads} threads", lambda: ort_window(ort[0]), [os.getpid()]),
                  ("ONNX Runtime, one thread", lambda: ort_window(ort[1]), [os.getpid()])]
    for _ in range(2):
        for label, make, pids in sides:
            rows.setdefault(label, []).extend(measure(make(), pids, half))
    for label, r in rows.items():
        report(label, r, a.steps)


if __name__ == "__main__":
    main()
