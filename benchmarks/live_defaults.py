"""Does `s2m run` keep up with real time from its first window, with its defaults, on this machine?

    python benchmarks/live_defaults.py [--seconds 60] [--recording WALK.txt] [--against '--threads 1']
                                       [--rounds 2] [--json out.json] [-- EXTRA s2m run OPTIONS]

End to end as a new user runs it (README): `s2m simulate --synthetic` (1x real time, its --send-log
noting when each sample left) -> pty -> `s2m run --port PTY --ring NAME --duration SECONDS` with
nothing else given (the bundled model, its recommended steps and sampler, the default hop, threads
and contact stage) -> this process reading the ring every 2 ms. `--recording` loops an OpenGo
export instead (the model's work does not depend on what the insoles say).

For each window (the poses that appear in the ring together) its lag: the time its newest pose
appeared less the time the simulator sent the sample that completed that pose's 30 Hz frame (on
each side the first sample at or after the frame's time, the later of the two sides). That is
what a window adds on top of waiting for its input; against the hop's budget (hop / 30 s, the
time until the next window's input is complete) it says whether the run keeps up: lag / budget
below 1 from the first window, and not growing. The backlog, sampled every 0.1 s: frames whose
input is complete but which have no pose yet, less those the hop makes wait in any case (the
frames since the last complete window); its maximum per 10 s of the run shows whether work piles
up. The run's own summary (frame-to-pose latency, frames left unreconstructed at the stop, BEHIND
lines) is printed too.

The figures are absolute (real time is the baseline); a machine shared with other work makes
them worse, not better, so say so beside them. `--against OPTIONS` runs a second setting in
alternating rounds with the defaults and tabulates the medians of both.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from s2m_embedded import cores
from s2m_embedded.ring import PoseReader

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
FPS = 30.0


def _read_ring(name: str, seen: List[Tuple[float, float]], done: threading.Event) -> None:
    reader = PoseReader(name, start="oldest", wait=300.0)
    try:
        while not reader.eof and not done.is_set():
            batch = reader.read_batch()
            now = time.monotonic()
            seen.extend((float(t), now) for t in batch.t)
            if not len(batch.seq):
                time.sleep(0.002)
    finally:
        reader.close()


def _send_times(log: Path) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    per: Dict[str, List[Tuple[int, float]]] = {}
    for line in log.read_text(encoding="ascii").splitlines():
        parts = line.split()
        if len(parts) == 3:
            per.setdefault(parts[0], []).append((int(parts[1]), float(parts[2])))
    return {side: (np.array([t for t, _ in v], np.float64), np.array([w for _, w in v])) for side, v in per.items()}


def _completed(sends: Dict[str, Tuple[np.ndarray, np.ndarray]], t_us: np.ndarray) -> np.ndarray:
    """When each frame's input was complete: the later side's first sample at or after its time."""
    out = []
    for t, wall in sends.values():
        k = np.searchsorted(t, t_us, side="left")
        w = wall[np.minimum(k, len(t) - 1)]
        out.append(np.where(k < len(t), w, np.inf))
    return np.max(out, axis=0)


def measure(seconds: float, recording: Optional[Path], extra: Sequence[str], work: Path) -> Dict[str, object]:
    name = f"s2m_live_defaults_{os.getpid()}"
    log = work / "sends.txt"
    source = [str(recording), "--loop"] if recording else ["--synthetic", str(seconds + 20)]
    sim = subprocess.Popen([*CLI, "simulate", *source, "--speed", "1", "--send-log", str(log)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    device = sim.stdout.readline().strip()
    seen: List[Tuple[float, float]] = []
    done = threading.Event()
    reader = threading.Thread(target=_read_ring, args=(name, seen, done), daemon=True)
    reader.start()
    t_launch = time.monotonic()
    run = subprocess.Popen([*CLI, "run", "--port", device, "--ring", name, "--ring-capacity", "65536",
                            "--duration", str(seconds), *extra],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _, err = run.communicate(timeout=seconds + 240)
    finally:
        done.set()
        if run.poll() is None:
            run.kill()
        sim.terminate()
        try:
            sim.wait(timeout=15)
        except subprocess.TimeoutExpired:
            sim.kill()
    reader.join(timeout=10)
    sim_err = sim.stderr.read() if sim.stderr else ""
    sends = _send_times(log)
    first_send = min(float(w[0]) for _, w in sends.values())
    if not seen:
        return {"error": err.strip().splitlines()[-5:], "simulate": sim_err.strip()}
    t_pose = np.array([t for t, _ in seen])
    in_ring = np.array([w for _, w in seen])
    complete = _completed(sends, t_pose * 1e6)
    # a window: the poses that appeared together (one read of the ring; a window's poses are written at once)
    starts = np.concatenate([[0], np.nonzero(np.diff(in_ring) > 0.01)[0] + 1])
    ends = np.concatenate([starts[1:], [len(seen)]])
    windows = []
    for a, b in zip(starts.tolist(), ends.tolist()):
        newest = b - 1
        windows.append({"poses": b - a, "t_last_s": float(t_pose[newest]),
                        "seen_s": float(in_ring[newest] - first_send),
                        "lag_s": float(in_ring[newest] - complete[newest])})
    first = int(windows[0]["poses"])
    hop = int(np.median([w["poses"] for w in windows[1:]])) if len(windows) > 1 else first
    budget = hop / FPS
    # backlog at a time: the poses that could exist had every window taken no time (the first window's
    # frames once all are in, then each hop once its frames are in) less those in the ring
    all_t = np.arange(t_pose[0], t_pose[-1] + 0.5 / FPS, 1 / FPS)
    all_complete = np.sort(_completed(sends, all_t * 1e6))
    ring_times = np.sort(in_ring)
    backlog = []
    for now in np.arange(first_send, float(in_ring.max()), 0.1):
        ready = int(np.searchsorted(all_complete, now, side="right"))
        possible = 0 if ready < first else first + (ready - first) // hop * hop
        posed = int(np.searchsorted(ring_times, now, side="right"))
        backlog.append((float(now - first_send), possible - posed))
    per10: Dict[int, int] = {}
    for at, b in backlog:
        per10[int(at // 10)] = max(per10.get(int(at // 10), 0), b)
    summary = [line for line in err.splitlines() if re.search(r"frame-to-pose latency|stopped|BEHIND|not "
                                                             r"reconstructed| -> .* steps|threads|warm", line)]
    status = [line for line in err.splitlines() if "windows/s" in line]
    lags = np.array([w["lag_s"] for w in windows])
    third = max(1, len(lags) // 3)
    return {"seconds": seconds, "hop": hop, "budget_s": budget, "windows": windows,
            "first_pose_after_launch_s": float(in_ring[0] - t_launch),
            "first_pose_after_first_sample_s": float(in_ring[0] - first_send),
            "lag_max_s": float(lags.max()), "lag_mean_s": float(lags.mean()),
            "lag_first_third_s": float(lags[:third].mean()), "lag_last_third_s": float(lags[-third:].mean()),
            "backlog_max_per_10s": {f"{10 * k}-{10 * k + 10}s": v for k, v in sorted(per10.items())},
            "run_summary": summary, "last_status": status[-1] if status else "", "simulate": sim_err.strip()}


def report(r: Dict[str, object]) -> List[str]:
    if "error" in r:
        return ["no poses reached the ring:", *map(str, r["error"]), str(r.get("simulate", ""))]
    lines = []
    budget = float(r["budget_s"])  # type: ignore[arg-type]
    windows = r["windows"]  # type: ignore[assignment]
    lines.append(f"hop {r['hop']} frames: a window's budget is {budget:.3f} s (the time until the next one's "
                 "input is complete)")
    lines.append(f"first poses {r['first_pose_after_first_sample_s']:.2f} s after the first sample left the "
                 f"simulator ({r['first_pose_after_launch_s']:.2f} s after `s2m run` was launched)")
    lines.append("| window | poses | newest frame t s | in ring at s | lag s | lag / budget |")
    lines.append("|---:|---:|---:|---:|---:|---:|")
    for k, w in enumerate(windows[:8]):  # type: ignore[index]
        lines.append(f"| {k + 1} | {w['poses']} | {w['t_last_s']:.2f} | {w['seen_s']:.2f} | {w['lag_s']:.3f} | "
                     f"{w['lag_s'] / budget:.2f} |")
    lines.append(f"all {len(windows)} windows: lag mean {r['lag_mean_s']:.3f} s, max {r['lag_max_s']:.3f} s "  # type: ignore[arg-type]
                 f"({float(r['lag_max_s']) / budget:.2f} x budget); first third {r['lag_first_third_s']:.3f} s, "  # type: ignore[arg-type]
                 f"last third {r['lag_last_third_s']:.3f} s")
    lines.append("backlog (poses due had windows taken no time, less those in the ring; frames), max per 10 s: "
                 + ", ".join(f"{k} {v}" for k, v in r["backlog_max_per_10s"].items()))  # type: ignore[union-attr]
    keeps = float(r["lag_max_s"]) < budget and float(r["lag_last_third_s"]) <= float(r["lag_first_third_s"]) + 0.25 * budget  # type: ignore[arg-type]  # noqa: E501
    lines.append(f"{'PASS' if keeps else 'MISS'}: every window's lag below its budget and not growing "
                 f"over {r['seconds']:g} s")
    lines += [f"s2m run: {s.split('s2m run: ', 1)[-1]}" for s in r["run_summary"]]  # type: ignore[union-attr]
    if r.get("last_status"):
        lines.append(f"last status line: {str(r['last_status']).split('s2m run: ', 1)[-1]}")
    lines.append(str(r.get("simulate", "")))
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="length of each live run (default 60)")
    p.add_argument("--recording", type=Path, help="an OpenGo export for the simulator to loop (default: its "
                   "synthetic walk)")
    p.add_argument("--against", metavar="OPTIONS",
                   help="also run with these `s2m run` options (e.g. '--threads 1'), alternating with the defaults")
    p.add_argument("--rounds", type=int, default=1, help="runs of each setting, alternating (default 1)")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("extra", nargs="*", help="more `s2m run` options for every run, after --")
    args = p.parse_args(argv)
    settings = {"defaults": list(args.extra)}
    if args.against:
        settings[args.against] = list(args.extra) + args.against.split()
    print(f"s2m simulate {args.recording or '--synthetic'} -> pty -> s2m run ({' | '.join(settings)}"
          f"{', with ' + ' '.join(args.extra) if args.extra else ''}), {args.seconds:g} s each, {args.rounds} "
          f"round(s); {os.cpu_count()} cores", flush=True)
    started = time.perf_counter()
    results: Dict[str, List[Dict[str, object]]] = {name: [] for name in settings}
    with tempfile.TemporaryDirectory(prefix="s2m_live_") as tmp:
        for r in range(args.rounds):
            for name, extra in settings.items():
                result = measure(args.seconds, args.recording, extra, Path(tmp))
                results[name].append(result)
                print(f"\n== {name}, round {r + 1} ==")
                print("\n".join(report(result)), flush=True)
    if len(settings) > 1 or args.rounds > 1:
        print("\n| setting | runs | first window lag s | lag mean s | lag max s (x budget) | last / first third |"
              " PASS |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for name, runs in results.items():
            ok = [x for x in runs if "error" not in x]
            if not ok:
                print(f"| {name} | {len(runs)} | failed | | | | |")
                continue
            med = {k: float(np.median([float(x[k]) for x in ok]))  # type: ignore[arg-type]
                   for k in ("lag_mean_s", "lag_max_s", "lag_first_third_s", "lag_last_third_s", "budget_s")}
            first = float(np.median([x["windows"][0]["lag_s"] for x in ok]))  # type: ignore[index]
            passes = sum(r.startswith("PASS") for x in ok for r in report(x))
            print(f"| {name} | {len(ok)} | {first:.3f} | {med['lag_mean_s']:.3f} | {med['lag_max_s']:.3f} "
                  f"({med['lag_max_s'] / med['budget_s']:.2f}) | {med['lag_last_third_s']:.2f} / "
                  f"{med['lag_first_third_s']:.2f} | {passes}/{len(runs)} |")
    for key, entry in cores.entries().items():  # what the default --threads picked (cached per machine and model)
        if key.startswith(platform.node()):
            print(f"cores cache: {key}: threads {entry.get('threads')} (one {entry.get('one_ms')} ms, "
                  f"all {entry.get('all_ms')} ms a step)")
    print(f"({time.perf_counter() - started:.0f} s; medians over rounds; figures from a machine shared with "
          "other work)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
