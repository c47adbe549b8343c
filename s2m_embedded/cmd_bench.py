"""`s2m bench`: sampler speed at the authors' config, against the PyTorch reference when installed.

Figures: ms per denoising step and seconds per live window (a steady-state window: B = 1,
its first half inpainted from the previous one, conditioning included), the live
real-time factor (window time against the 1.67 s a 50-frame hop lasts at 30 Hz; below 1 keeps
up), offline throughput on a 60 s sequence (seconds of motion per second), and this process's
peak RSS (with worker processes: theirs, and the proportional set size of all of them). The
torch side runs in a subprocess (`weights_tools.torch_baseline`) on the same cores, so this
process never imports torch.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from . import blas, bundle
from .errors import S2MError
from .kernels import available_cores, check_threads
from .model import load_model
from .random_bundle import AUTHORS_CONFIG, random_bundle
from .sequence import WindowPlan, _Sampler, reconstruct

AUTHORS_STEPS = "200,50,20,10"  # the README's speed table: the authors' T and the respaced counts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", metavar="BUNDLE",
                   help="bundle to time (default: random weights at the authors' config, d 256, W 100, T 200)")
    p.add_argument("--steps", default=None, metavar="N[,N...]",
                   help=f"step counts, comma separated (default: {AUTHORS_STEPS} at the authors' config; "
                   "with --model, the steps that bundle recommends)")
    p.add_argument("--offline-seconds", type=float, default=60.0, metavar="S",
                   help="length of the offline sequence (default 60)")
    p.add_argument("--offline-steps", default=None, metavar="N[,N...]",
                   help="step counts for offline runs (default: --steps)")
    p.add_argument("--torch-offline-steps", default="200", metavar="N[,N...]",
                   help="step counts of the torch offline loop (default 200)")
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch baseline (default: run it when "
                   "torch is installed)")
    p.add_argument("--threads", type=int, default=None, help="threads (default: all cores)")
    p.add_argument("--rounds", type=int, default=1,
                   help="repeat numpy and torch in turn this many times; each figure is its best round (default 1)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to this JSON file (default: none)")


def _step_list(text: str, option: str) -> List[int]:
    try:
        steps = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise S2MError(f"{option} {text!r}: give step counts as integers, comma separated (e.g. 200,20)") from None
    if not steps or min(steps) < 1:
        raise S2MError(f"{option} {text!r}: give step counts of at least 1, comma separated")
    return steps


def _time_window(model, steps: int, c: np.ndarray, repeats: int) -> Tuple[float, float]:
    """Seconds for one live window in steady state: a window after the first, whose first half
    is inpainted from its predecessor (conditioning included), at B = 1. (best, median) of
    `repeats` windows: the best is the machine's speed, the median what a busy board sees."""
    core = _Sampler(model, steps, "ddpm", 1.0, _noise(model))
    half = model.window // 2
    _, carry = core.run([WindowPlan(0, 0, 0)], c, None)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        core.run([WindowPlan(1 + i, half, half)], c, carry)
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def _pss_mb(pid: int) -> float:
    """Proportional set size: each shared page divided among the processes that map it."""
    try:
        for line in open(f"/proc/{pid}/smaps_rollup"):
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _noise(model):
    from .noise import SeededNoise
    return SeededNoise(0, (model.window, 63))


def run(args: argparse.Namespace) -> int:
    if args.rounds < 1:
        raise S2MError(f"--rounds {args.rounds}: give at least 1")
    threads = check_threads(args.threads) if args.threads is not None else available_cores()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.model) if args.model else random_bundle(Path(tmp) / "bench.s2m.npz", AUTHORS_CONFIG)
        model = load_model(path, threads=threads)
    if args.steps is None:
        args.steps = str(model.default_steps) if args.model else AUTHORS_STEPS
    steps_list = _step_list(args.steps, "--steps")
    offline_steps = _step_list(args.offline_steps, "--offline-steps") if args.offline_steps else steps_list
    T = model.diffusion_steps
    if max(steps_list + offline_steps) > T:
        raise S2MError(f"--steps {args.steps}: this model's chain has {T} steps; give 1..{T}")
    cfg = model.config
    W, hop_s = model.window, model.window / 2 / 30.0
    rng = np.random.default_rng(0)
    c = rng.standard_normal((1, W, 50)).astype(np.float32)
    _time_window(model, 3, c, 2)  # warm-up: thread pool, BLAS buffers
    res: Dict[str, Any] = {"config": {k: cfg[k] for k in bundle.REQUIRED_CONFIG}, "threads": threads}
    print(f"s2m bench: d={cfg['hidden_dim']} layers={cfg['num_layers']} W={W} T={cfg['diffusion_T']}, "
          f"{threads} threads, numpy {np.__version__}, BLAS {blas.LOADED.vendor} ({blas.LOADED.threading})", flush=True)
    if blas.warning():
        print(blas.warning(), flush=True)
    n = int(round(args.offline_seconds * 30))
    n = W + ((n - W) // (W // 2)) * (W // 2)  # same frames as the torch loop (which needs the hop grid)
    raw = (model.normalizer.insoles_mean + model.normalizer.insoles_std
           * rng.standard_normal((n, 50))).astype(np.float32)
    torch_ok = not args.no_torch and _torch_available()
    torch_steps = [s for s in args.torch_offline_steps.split(",") if s]
    # numpy's runs that torch is compared with go next to torch's: last in numpy's part of a round
    offline_order = sorted(offline_steps, key=lambda s: str(s) in torch_steps)
    rounds: List[Dict[str, Any]] = []
    for r in range(args.rounds):
        if args.rounds > 1:
            print(f"  round {r + 1} of {args.rounds}:", flush=True)
        rd: Dict[str, Any] = {"live": {}, "offline": {}}

        def numpy_live(rd: Dict[str, Any] = rd) -> None:
            for steps in steps_list:
                s, med = _time_window(model, steps, c, max(3, 600 // steps))
                rd["live"][str(steps)] = {"s_per_window": s, "ms_per_step": s / steps * 1e3, "rtf": s / hop_s,
                                          "median_ms_per_step": med / steps * 1e3}
                print(f"  live    {steps:>4} steps: {s / steps * 1e3:7.2f} ms/step (median {med / steps * 1e3:5.2f})  "
                      f"{s:6.3f} s/window  real-time factor {s / hop_s:5.2f} (hop {hop_s:.2f} s)", flush=True)

        def numpy_offline(order: List[int], rd: Dict[str, Any] = rd) -> None:
            for steps in order:
                t0 = time.perf_counter()
                reconstruct(model, raw, steps=steps)
                dt = time.perf_counter() - t0
                rd["offline"][str(steps)] = {"frames": n, "seconds": dt, "motion_s_per_s": n / 30 / dt}
                print(f"  offline {steps:>4} steps: {n / 30:.1f} s of motion in {dt:6.2f} s = "
                      f"{n / 30 / dt:6.2f} s of motion per s", flush=True)

        def torch_side(offline_last: bool, rd: Dict[str, Any] = rd) -> None:
            tb = _torch_run(cfg, steps_list, args, threads, offline_last) if torch_ok else None
            if tb is not None:
                rd["torch"] = tb
                for steps, v in tb["authors"]["offline"].items():
                    print(f"  torch, authors' loop, offline {steps:>4} steps: {v['seconds']:6.2f} s", flush=True)

        # This VM's speed drifts by 20-30 % over minutes. The offline runs compared run back to
        # back, and the order alternates (numpy then torch, torch then numpy), so neither side is
        # always the one measured later.
        if r % 2 == 0:
            numpy_live()
            numpy_offline(offline_order)
            torch_side(offline_last=False)
        else:
            torch_side(offline_last=True)
            numpy_offline(offline_order[::-1])
            numpy_live()
        if "torch" in rd:
            rd["offline_ratio"] = {}
            for steps, v in rd["torch"]["authors"]["offline"].items():
                if steps in rd["offline"]:
                    ratio = v["seconds"] / rd["offline"][steps]["seconds"]
                    rd["offline_ratio"][steps] = ratio
                    print(f"  this round, offline {steps} steps side by side: numpy {ratio:.2f}x faster "
                          f"than the authors' loop", flush=True)
        rounds.append(rd)
    # each figure: the best round (this VM's speed drifts by 20-30 % over minutes, both sides alike)
    res["live"] = {k: min((rd["live"][k] for rd in rounds), key=lambda v: v["ms_per_step"]) for k in rounds[0]["live"]}
    res["offline"] = {k: min((rd["offline"][k] for rd in rounds), key=lambda v: v["seconds"])
                      for k in rounds[0]["offline"]}
    if args.rounds > 1:
        res["rounds"] = rounds
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["peak_rss_mb"] = rss_mb
    line = f"  peak RSS {rss_mb:.0f} MB"
    workers_pool = model.execution.workers
    if workers_pool is not None:  # their own peaks; pages shared with this process count in both
        workers = workers_pool.child_rss_mb()
        pss = sum(_pss_mb(pid) for pid in [os.getpid(), *(c.pid for c in workers_pool.children)])
        res["worker_peak_rss_mb"], res["pss_all_processes_mb"] = workers, pss
        line += (f" (worker processes: {', '.join(f'{w:.0f}' for w in workers)} MB peak RSS each, counting the pages "
                 f"they share with this one; all processes together now {pss:.0f} MB proportional set size)")
    print(line, flush=True)
    torch_rounds = [rd["torch"] for rd in rounds if "torch" in rd]
    if torch_rounds:
        _torch_report(res, torch_rounds, len(rounds))
        per_round = [rd.get("offline_ratio", {}) for rd in rounds]
        res["offline_ratio_per_round"] = per_round
        for steps in per_round[0]:
            figures = ", ".join(f"{p[steps]:.2f}x" for p in per_round if steps in p)
            print(f"    offline {steps:>4} steps, each round's runs side by side: numpy {figures} faster")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def _torch_available() -> bool:
    if importlib.util.find_spec("torch") is None:
        print("  (torch not installed: no PyTorch baseline; pip install 's2m-embedded[parity]')")
        return False
    return True


def _torch_run(cfg: Dict[str, Any], steps_list: List[int], args: argparse.Namespace,
               threads: int, offline_last: bool = False) -> Optional[Dict[str, Any]]:
    print("  PyTorch reference, authors' sequential loop, same cores ...", flush=True)
    cmd = [sys.executable, "-m", "weights_tools.torch_baseline", "--config", json.dumps(cfg),
           "--steps", ",".join(map(str, steps_list)), "--offline-steps", args.torch_offline_steps,
           "--offline-seconds", str(args.offline_seconds), "--threads", str(threads)]
    if offline_last:
        cmd.append("--offline-last")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"  torch baseline failed: {proc.stderr.strip().splitlines()[-1:]}")
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _torch_report(res: Dict[str, Any], torch_rounds: List[Dict[str, Any]], n_rounds: int) -> None:
    """The torch figures (best round) and numpy's ratio against each."""
    first = torch_rounds[0]
    tb: Dict[str, Any] = {"torch": first["torch"], "threads": first["threads"]}
    for mode in ("authors", "hoisted"):
        tb[mode] = {
            "live": {k: min((t[mode]["live"][k] for t in torch_rounds), key=lambda v: v["ms_per_step"])
                     for k in first[mode]["live"]},
            "offline": {k: min((t[mode]["offline"][k] for t in torch_rounds), key=lambda v: v["seconds"])
                        for k in first[mode]["offline"]},
        }
    res["torch"] = tb
    res["ratios"] = {}
    best = " (each side's best of its rounds)" if n_rounds > 1 else ""
    for mode, label in (("authors", "insole embedding in every step, as the authors' forward"),
                        ("hoisted", "insole embedding once per window")):
        print(f"  torch {tb['torch']}, {tb['threads']} threads, {label}{best}:")
        ratios: Dict[str, Any] = {"live": {}, "offline": {}}
        for steps, v in tb[mode]["live"].items():
            ours = res["live"].get(steps)
            ratio = v["ms_per_step"] / ours["ms_per_step"] if ours else float("nan")
            ratios["live"][steps] = ratio
            print(f"    live    {steps:>4} steps: {v['ms_per_step']:7.2f} ms/step  {v['s_per_window']:6.3f} s/window"
                  f"  -> numpy {ratio:.2f}x faster")
        for steps, v in tb[mode]["offline"].items():
            ours = res["offline"].get(steps)
            ratio = ours["motion_s_per_s"] / v["motion_s_per_s"] if ours else float("nan")
            ratios["offline"][steps] = ratio
            print(f"    offline {steps:>4} steps: {v['seconds']:6.2f} s = {v['motion_s_per_s']:6.2f} s of motion "
                  f"per s  -> numpy {ratio:.2f}x faster")
        res["ratios"][mode] = ratios
