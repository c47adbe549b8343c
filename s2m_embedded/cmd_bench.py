"""`s2m bench`: sampler speed at the authors' config, against ONNX Runtime and the PyTorch reference when installed.

Figures: ms per denoising step and seconds per live window (a steady-state window: B = 1,
its first half inpainted from the previous one, conditioning included), the live
real-time factor (window time against the 1.67 s a 50-frame hop lasts at 30 Hz; below 1 keeps
up), offline throughput on a 60 s sequence (seconds of motion per second), and this process's
peak RSS (with worker processes: theirs, and the proportional set size of all of them). The
torch side runs in a subprocess (`weights_tools.torch_baseline`) on the same cores, so this
process never imports torch. ONNX Runtime (onnx_baseline.py) runs in this process, on the
authors' step exported from the bench's own weights: live windows with as many threads as numpy,
the one-core window against one intra-op thread, and the authors' sequential loop offline. With
several rounds the sides alternate, and the summary gives each side's median and 90th percentile
over every window of every round, and numpy's ratio to ONNX Runtime at each.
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

from . import blas, bundle, onnx_baseline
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
                   help="length of the offline sequence (default 60; 0: no offline runs)")
    p.add_argument("--offline-steps", default=None, metavar="N[,N...]",
                   help="step counts for offline runs (default: --steps)")
    p.add_argument("--torch-offline-steps", default="200", metavar="N[,N...]",
                   help="step counts of the torch offline loop (default 200)")
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch baseline (default: run it when "
                   "torch is installed)")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX Runtime baseline (default: run it when "
                   "onnxruntime is installed, on the step exported from this bench's weights)")
    p.add_argument("--onnx", metavar="FILE", help="the exported step to run (default: exported now by "
                   "weights_tools.export_onnx from the bench's bundle, which needs torch and onnx)")
    p.add_argument("--one-core-steps", type=int, default=None, metavar="N",
                   help="steps of the one-core live window timed against ONNX Runtime's one thread "
                   "(default: the first of --steps; 0: none)")
    p.add_argument("--threads", type=int, default=None, help="threads (default: all cores)")
    p.add_argument("--fixed-cores", action="store_true", help="every live call on all the threads (default: all or "
                   "one per call, whichever the latest calls ran faster with, as a model whose cores nobody chose)")
    p.add_argument("--rounds", type=int, default=1,
                   help="repeat numpy, ONNX Runtime and torch in turn this many times (10 or more for the "
                   "median and 90th percentile to mean something); the per-side figures are each side's best "
                   "round, the summary its median and 90th percentile over every window of every round (default 1)")
    p.add_argument("--live-windows", type=int, default=None, metavar="N",
                   help="live windows timed per side and round (default: 600 steps' worth, at least 3)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to this JSON file (default: none)")


def _step_list(text: str, option: str) -> List[int]:
    try:
        steps = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise S2MError(f"{option} {text!r}: give step counts as integers, comma separated (e.g. 200,20)") from None
    if not steps or min(steps) < 1:
        raise S2MError(f"{option} {text!r}: give step counts of at least 1, comma separated")
    return steps


def _time_window(model, steps: int, c: np.ndarray, repeats: int, threads: Optional[int] = None) -> List[float]:
    """Seconds of each of `repeats` live windows in steady state: windows after the first, whose
    first half is inpainted from its predecessor (conditioning included), at B = 1. threads=1:
    the calling process's core alone."""
    core = _Sampler(model, steps, "ddpm", 1.0, _noise(model))
    half = model.window // 2
    _, carry = core.run([WindowPlan(0, 0, 0)], c, None, threads=threads)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        core.run([WindowPlan(1 + i, half, half)], c, carry, threads=threads)
        times.append(time.perf_counter() - t0)
    return times


def _spread(values: List[float]) -> Dict[str, float]:
    """Median, 90th percentile and best of a side's figures."""
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)), "best": float(min(values)),
            "n": len(values)}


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
    onnx_ok = not args.no_onnx and _onnx_wanted(args)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.model) if args.model else random_bundle(Path(tmp) / "bench.s2m.npz", AUTHORS_CONFIG)
        model = load_model(path, threads=threads, adaptive=not args.fixed_cores)
        onnx_path: Optional[Path] = None
        if onnx_ok:
            if args.onnx:
                onnx_path = Path(args.onnx)
            else:
                print("  exporting the authors' step to ONNX (weights_tools.export_onnx) ...", flush=True)
                onnx_path = onnx_baseline.export(path, Path(tmp) / "step.onnx")
        ort = _ort_sessions(onnx_path, model, threads) if onnx_path is not None else None
    if args.steps is None:
        args.steps = str(model.default_steps) if args.model else AUTHORS_STEPS
    steps_list = _step_list(args.steps, "--steps")
    offline_steps = _step_list(args.offline_steps, "--offline-steps") if args.offline_steps else steps_list
    T = model.diffusion_steps
    one_core_steps = steps_list[0] if args.one_core_steps is None else args.one_core_steps
    if max(steps_list + offline_steps + [one_core_steps]) > T or one_core_steps < 0:
        raise S2MError(f"--steps {args.steps}: this model's chain has {T} steps; give 1..{T}")
    cfg = model.config
    W, hop_s = model.window, model.window / 2 / 30.0
    rng = np.random.default_rng(0)
    c = rng.standard_normal((1, W, 50)).astype(np.float32)
    _time_window(model, 3, c, 2)  # warm-up: thread pool, BLAS buffers
    res: Dict[str, Any] = {"config": {k: cfg[k] for k in bundle.REQUIRED_CONFIG}, "threads": threads}
    print(f"s2m bench: d={cfg['hidden_dim']} layers={cfg['num_layers']} W={W} T={cfg['diffusion_T']}, "
          f"{threads} threads ({'fixed' if args.fixed_cores else 'all or one per call'}), numpy {np.__version__}, "
          f"BLAS {blas.LOADED.vendor} ({blas.LOADED.threading})", flush=True)
    if blas.warning():
        print(blas.warning(), flush=True)
    if args.offline_seconds < 0 or (0 < args.offline_seconds * 30 < W):
        raise S2MError(f"--offline-seconds {args.offline_seconds:g}: give 0 (none) or at least one window, "
                       f"{W / 30:.2f} s")
    n = int(round(max(args.offline_seconds * 30, W)))
    n = W + ((n - W) // (W // 2)) * (W // 2)  # same frames as the torch loop (which needs the hop grid)
    raw = (model.normalizer.insoles_mean + model.normalizer.insoles_std
           * rng.standard_normal((n, 50))).astype(np.float32)
    torch_ok = not args.no_torch and _torch_available()
    torch_steps = [s for s in args.torch_offline_steps.split(",") if s]
    onnx_offline = [int(s) for s in torch_steps if int(s) <= T] if args.offline_seconds > 0 else []
    # numpy's runs that torch is compared with go next to torch's: last in numpy's part of a round
    offline_order = sorted(offline_steps, key=lambda s: str(s) in torch_steps) if args.offline_seconds > 0 else []
    if args.live_windows is not None and args.live_windows < 1:
        raise S2MError(f"--live-windows {args.live_windows}: give at least 1")

    def windows_of(steps: int) -> int:
        return args.live_windows or max(3, 600 // steps)

    rounds: List[Dict[str, Any]] = []
    for r in range(args.rounds):
        if args.rounds > 1:
            print(f"  round {r + 1} of {args.rounds} (load average {os.getloadavg()[0]:.2f}):", flush=True)
        rd: Dict[str, Any] = {"live": {}, "offline": {}, "load_average": os.getloadavg()[0]}
        windows: Dict[str, List[float]] = {}  # "numpy live 200", ...: every window's seconds
        rd["windows"] = windows

        def numpy_live(rd: Dict[str, Any] = rd) -> None:
            for steps in steps_list:
                times = _time_window(model, steps, c, windows_of(steps))
                s, med = min(times), float(np.median(times))
                rd["windows"][f"numpy live {steps}"] = times
                rd["live"][str(steps)] = {"s_per_window": s, "ms_per_step": s / steps * 1e3, "rtf": s / hop_s,
                                          "median_ms_per_step": med / steps * 1e3}
                print(f"  live    {steps:>4} steps: {s / steps * 1e3:7.2f} ms/step (median {med / steps * 1e3:5.2f})  "
                      f"{s:6.3f} s/window  real-time factor {s / hop_s:5.2f} (hop {hop_s:.2f} s)", flush=True)

        def onnx_live(rd: Dict[str, Any] = rd) -> None:
            for steps in steps_list:
                times = onnx_baseline.time_windows(ort[0], steps, c, windows_of(steps))  # type: ignore[index]
                rd["windows"][f"onnx live {steps}"] = times
                print(f"  ONNX Runtime live {steps:>4} steps, {ort[0].threads} threads: "  # type: ignore[index]
                      f"{min(times) / steps * 1e3:7.2f} ms/step (median {np.median(times) / steps * 1e3:5.2f})",
                      flush=True)

        def one_core(numpy_first: bool, rd: Dict[str, Any] = rd) -> None:
            steps, reps = one_core_steps, windows_of(one_core_steps)
            sides = [("numpy", lambda: _time_window(model, steps, c, reps, threads=1)),
                     ("onnx", lambda: onnx_baseline.time_windows(ort[1], steps, c, reps))]  # type: ignore[index]
            for side, timed in sides if numpy_first else sides[::-1]:
                times = timed()
                rd["windows"][f"{side} one-core {steps}"] = times
                label = "numpy, one core" if side == "numpy" else "ONNX Runtime, one thread"
                print(f"  {label} {steps:>4} steps: {min(times) / steps * 1e3:7.2f} ms/step "
                      f"(median {np.median(times) / steps * 1e3:5.2f})", flush=True)

        def numpy_offline(order: List[int], rd: Dict[str, Any] = rd) -> None:
            for steps in order:
                t0 = time.perf_counter()
                reconstruct(model, raw, steps=steps)
                dt = time.perf_counter() - t0
                rd["offline"][str(steps)] = {"frames": n, "seconds": dt, "motion_s_per_s": n / 30 / dt}
                print(f"  offline {steps:>4} steps: {n / 30:.1f} s of motion in {dt:6.2f} s = "
                      f"{n / 30 / dt:6.2f} s of motion per s", flush=True)

        def onnx_offline_side(rd: Dict[str, Any] = rd) -> None:
            c_norm = model.normalizer.normalize_insole(raw).astype(np.float32)
            rd["onnx_offline"] = {}
            for steps in onnx_offline:
                dt = onnx_baseline.sequential(ort[0], c_norm, steps)  # type: ignore[index]
                rd["onnx_offline"][str(steps)] = dt
                print(f"  ONNX Runtime, authors' sequential loop, offline {steps:>4} steps: {dt:6.2f} s", flush=True)

        def torch_side(offline_last: bool, rd: Dict[str, Any] = rd) -> None:
            tb = _torch_run(cfg, steps_list, args, threads, offline_last) if torch_ok else None
            if tb is not None:
                rd["torch"] = tb
                for steps, v in tb["authors"]["offline"].items():
                    print(f"  torch, authors' loop, offline {steps:>4} steps: {v['seconds']:6.2f} s", flush=True)

        # This VM's speed drifts by 20-30 % over minutes. The runs compared run back to back, and
        # the order alternates (numpy first, then the others first), so neither side is always the
        # one measured later.
        if r % 2 == 0:
            numpy_live()
            if ort is not None:
                onnx_live()
                if one_core_steps:
                    one_core(numpy_first=True)
                onnx_offline_side()
            numpy_offline(offline_order)
            torch_side(offline_last=False)
        else:
            torch_side(offline_last=True)
            numpy_offline(offline_order[::-1])
            if ort is not None:
                onnx_offline_side()
                if one_core_steps:
                    one_core(numpy_first=False)
                onnx_live()
            numpy_live()
        if "torch" in rd:
            rd["offline_ratio"] = {}
            for steps, v in rd["torch"]["authors"]["offline"].items():
                if steps in rd["offline"]:
                    ratio = v["seconds"] / rd["offline"][steps]["seconds"]
                    rd["offline_ratio"][steps] = ratio
                    print(f"  this round, offline {steps} steps side by side: numpy {ratio:.2f}x faster "
                          f"than the authors' loop", flush=True)
        for steps, dt in rd.get("onnx_offline", {}).items():
            if steps in rd["offline"]:
                print(f"  this round, offline {steps} steps: numpy {dt / rd['offline'][steps]['seconds']:.2f}x "
                      "faster than ONNX Runtime's sequential loop", flush=True)
        rounds.append(rd)
        if args.json and r + 1 < args.rounds:  # what a run cut short has measured so far
            Path(args.json).write_text(json.dumps({"partial": True, "rounds": rounds, **res}, indent=1))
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
    res["summary"] = _summary(rounds, steps_list, torch_rounds)
    if ort is not None:
        res["onnx"] = _onnx_report(rounds, res, ort, steps_list, one_core_steps, onnx_offline)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def _onnx_wanted(args: argparse.Namespace) -> bool:
    missing = onnx_baseline.available()
    if missing is None and not args.onnx and (args.no_torch or importlib.util.find_spec("torch") is None
                                              or importlib.util.find_spec("onnx") is None):
        missing = ("no ONNX Runtime baseline: exporting the step needs torch and onnx "
                   "(pip install 's2m-embedded[onnx]'), or give an exported one with --onnx FILE")
    if missing is not None:
        print(f"  ({missing})")
        return False
    return True


def _ort_sessions(path: Path, model, threads: int) -> Tuple[Any, Any]:
    """(the step with `threads` intra-op threads, the step with one)."""
    if not path.is_file():
        raise S2MError(f"--onnx {path}: no such file; export one with python -m weights_tools.export_onnx")
    try:
        steps = [onnx_baseline.OrtStep(path, n, model.window, model.diffusion_steps) for n in (threads, 1)]
    except S2MError:
        raise
    except Exception as e:  # onnxruntime raises its own types for a file it cannot load
        raise S2MError(f"--onnx {path}: ONNX Runtime cannot load it ({type(e).__name__}); "
                       "export it with python -m weights_tools.export_onnx") from None
    c = np.zeros((1, model.window, 50), np.float32)
    for s in steps:  # warm-up: thread pool, allocations
        onnx_baseline.time_windows(s, 2, c, 1)
    return steps[0], steps[1]


def _pooled(rounds: List[Dict[str, Any]], key: str, steps: int) -> Optional[Dict[str, float]]:
    """Median, p90, best ms per step over every window of every round timed under `key`."""
    per_step = [t / steps * 1e3 for rd in rounds for t in rd["windows"].get(key, [])]
    return _spread(per_step) if per_step else None


def _summary(rounds: List[Dict[str, Any]], steps_list: List[int],
             torch_rounds: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Each side's median and 90th percentile: live ms per step over every window of every round,
    offline seconds over the rounds."""
    out: Dict[str, Any] = {"numpy": {"live": {}, "offline": {}}}
    for steps in steps_list:
        out["numpy"]["live"][str(steps)] = _pooled(rounds, f"numpy live {steps}", steps)
    for steps in rounds[0]["offline"]:
        out["numpy"]["offline"][steps] = _spread([rd["offline"][steps]["seconds"] for rd in rounds])
    if torch_rounds:
        out["torch"] = {"live": {k: _spread([t["authors"]["live"][k]["ms_per_step"] for t in torch_rounds])
                                 for k in torch_rounds[0]["authors"]["live"]},
                        "offline": {k: _spread([t["authors"]["offline"][k]["seconds"] for t in torch_rounds])
                                    for k in torch_rounds[0]["authors"]["offline"]}}
    return out


def _onnx_report(rounds: List[Dict[str, Any]], res: Dict[str, Any], ort: Tuple[Any, Any], steps_list: List[int],
                 one_core_steps: int, onnx_offline: List[int]) -> Dict[str, Any]:
    """ONNX Runtime's figures beside numpy's: median and 90th percentile per side, and the ratios
    (numpy's time over ONNX Runtime's: below 1 is numpy faster)."""
    summary = res["summary"]
    rep: Dict[str, Any] = {"runtime": ort[0].version, "threads": ort[0].threads, "live": {}, "one_core": {},
                           "offline": {}, "ratios": {"live": {}, "one_core": {}, "offline_per_round": {}}}
    n = len(rounds)
    print(f"  ONNX Runtime {ort[0].version}, the authors' step exported (insole embedding in every step), "
          f"median and 90th percentile over every window of {n} round{'s' if n > 1 else ''}; "
          "ratio = numpy's time / ONNX Runtime's:")
    for steps in steps_list:
        ours, theirs = summary["numpy"]["live"][str(steps)], _pooled(rounds, f"onnx live {steps}", steps)
        rep["live"][str(steps)] = theirs
        r = {"median": ours["median"] / theirs["median"], "p90": ours["p90"] / theirs["p90"]}
        rep["ratios"]["live"][str(steps)] = r
        print(f"    live     {steps:>4} steps, {ort[0].threads} threads each: numpy {ours['median']:6.2f} "
              f"(p90 {ours['p90']:6.2f}) ms/step, ONNX Runtime {theirs['median']:6.2f} (p90 {theirs['p90']:6.2f})"
              f"  -> {r['median']:.2f}x median, {r['p90']:.2f}x p90 (targets 0.65x, 0.75x)")
    if one_core_steps:
        s = one_core_steps
        ours, theirs = _pooled(rounds, f"numpy one-core {s}", s), _pooled(rounds, f"onnx one-core {s}", s)
        summary["numpy"]["one_core"] = {str(s): ours}
        rep["one_core"][str(s)] = theirs
        r = {"median": ours["median"] / theirs["median"], "p90": ours["p90"] / theirs["p90"]}  # type: ignore[index]
        rep["ratios"]["one_core"][str(s)] = r
        print(f"    one core {s:>4} steps, numpy one process / ONNX Runtime one thread: numpy {ours['median']:6.2f} "
              f"(p90 {ours['p90']:6.2f}) ms/step, ONNX Runtime {theirs['median']:6.2f} (p90 {theirs['p90']:6.2f})"
              f"  -> {r['median']:.2f}x median, {r['p90']:.2f}x p90 (target 0.8x)")
    for steps in map(str, onnx_offline):
        theirs_s = [rd["onnx_offline"][steps] for rd in rounds]
        rep["offline"][steps] = _spread(theirs_s)
        if steps not in rounds[0]["offline"]:
            continue
        per_round = [rd["onnx_offline"][steps] / rd["offline"][steps]["seconds"] for rd in rounds]
        rep["ratios"]["offline_per_round"][steps] = per_round
        print(f"    offline  {steps:>4} steps, {rounds[0]['offline'][steps]['frames'] / 30:.0f} s: numpy median "
              f"{summary['numpy']['offline'][steps]['median']:6.2f} s, ONNX Runtime's sequential loop median "
              f"{rep['offline'][steps]['median']:6.2f} s; numpy speed-up each round (its time / numpy's): "
              f"{', '.join(f'{x:.2f}x' for x in per_round)} (least {min(per_round):.2f}x; target 2x every round)")
    return rep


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
