"""Hop between windows against compute, live latency and quality.

    python benchmarks/hop_latency.py [--parts compute latency quality] [--hops 50 25 10 5]
                                     [--steps 50 20 10] [--rounds 2] [--live 50:20 10:20 5:20]
                                     [--live-seconds 40] [--clips 2] [--clip-seconds 20] [--json out.json]

1. compute: at the authors' size (a random bundle: d 256, 2 layers, W 100, T 200), the seconds one
   live window takes at each hop and step count (the streaming Reconstructor, one inpainted window
   per push, median of `--rounds` rounds that visit every setting in turn) and so the compute per
   second of input, window_s x 30 / hop, against hop 50 at the same steps.
2. latency: end to end, `s2m simulate --synthetic` (at 1x real time, its --send-log noting when
   each sample left) -> pty -> `s2m run --hop H --steps S --min-steps S --ring` -> this process
   reading the ring (every 2 ms). A pose's latency is the time it was first seen in the ring less
   the time the simulator sent the sample that completed its 30 Hz frame (on each side the first
   sample at or after the frame's time, the later of the two sides). The first window's W frames
   (which wait for a whole window) are left out, and so are the last hop frames, which the session
   emits once its input has stopped (--idle-exit 2), not live. Keeping up: the latency of the last third of
   the run against the first third (a growing backlog shows as a growing latency).
3. quality: the bundled demo model on held-out synthetic clips (s2m_embedded.demo seeds), each
   hop and step count: MPJPE_legs, MPJVE_legs (metrics.py), jitter (mean per-frame acceleration
   of the leg joints 1-8, |p[f+1] - 2 p[f] + p[f-1]| x 30^2 in cm/s^2, and its ratio to the ground
   truth's), skate in stance (contact.skate, cm/s) of the network's output and after the causal
   contact stage fed hop by hop as `s2m run` does.

Figures from a machine shared with other work vary from run to run: the script prints each
setting next to its hop-50 baseline of the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from s2m_embedded.contact import ContactStage, skate
from s2m_embedded.demo import default_model_path, held_out_clip
from s2m_embedded.metrics import compute_metrics
from s2m_embedded.model import Model, load_model
from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle
from s2m_embedded.ring import PoseReader
from s2m_embedded.seams import DEFAULT_SEAM_BLEND
from s2m_embedded.sequence import Motion, Reconstructor, reconstruct

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
FPS = 30.0
LEGS = slice(1, 9)  # joints 1-8 of the 22: hips to toes of both legs
TARGET_MEAN_S, TARGET_MAX_S, LEGS_GAP_CM, JITTER_RATIO = 0.3, 0.5, 0.5, 1.2


# ---- 1. compute -------------------------------------------------------------------------------

def _frames(model: Model, n: int, seed: int = 0) -> np.ndarray:
    norm = model.normalizer
    rng = np.random.default_rng(seed)
    return (norm.insoles_mean + norm.insoles_std * rng.standard_normal((n, 50))).astype(np.float32)


def compute(model: Model, hops: Sequence[int], steps: Sequence[int], rounds: int) -> Dict[str, Dict[str, float]]:
    W = model.window
    frames = _frames(model, W + max(hops) * (rounds + 1))
    recs, fed, times = {}, {}, {}
    for s in steps:
        for h in hops:
            rec = Reconstructor(model, steps=s, hop=h)
            rec.push(frames[:W])  # the first window, untimed (it predicts every frame)
            recs[h, s], fed[h, s], times[h, s] = rec, W, []
    for r in range(rounds):
        for s in steps:
            for h in hops:
                lo = fed[h, s]
                t0 = time.perf_counter()
                out = recs[h, s].push(frames[lo: lo + h])
                times[h, s].append(time.perf_counter() - t0)
                assert len(out) == h
                fed[h, s] = lo + h
        print(f"  compute round {r + 1}/{rounds} done", flush=True)
    rows = {}
    for s in steps:
        for h in hops:
            ws = float(np.median(times[h, s]))
            rows[f"{h}:{s}"] = {"hop": h, "steps": s, "window_s": ws, "per_input_s": ws * FPS / h,
                                "budget_s": h / FPS}
    return rows


# ---- 2. latency end to end -----------------------------------------------------------------------

def _read_ring(name: str, seen: List[Tuple[float, float]], done: threading.Event) -> None:
    reader = PoseReader(name, start="oldest", wait=120.0)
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
        side, t_us, wall = line.split()
        per.setdefault(side, []).append((int(t_us), float(wall)))
    return {side: (np.array([t for t, _ in v], np.float64), np.array([w for _, w in v])) for side, v in per.items()}


def live_latency(bundle: Path, hop: int, steps: int, seconds: float, work: Path) -> Dict[str, object]:
    name = f"s2m_hop_bench_{os.getpid()}_{hop}_{steps}"
    log = work / f"sends_{hop}_{steps}.txt"
    sim = subprocess.Popen([*CLI, "simulate", "--synthetic", str(seconds), "--speed", "1", "--send-log", str(log)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    device = sim.stdout.readline().strip()
    seen: List[Tuple[float, float]] = []
    done = threading.Event()
    run = subprocess.Popen([*CLI, "run", "--model", str(bundle), "--port", device, "--hop", str(hop),
                            "--steps", str(steps), "--min-steps", str(steps), "--ring", name, "--ring-capacity",
                            "65536", "--idle-exit", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    reader = threading.Thread(target=_read_ring, args=(name, seen, done), daemon=True)
    reader.start()
    try:
        _, err = run.communicate(timeout=seconds * 20 + 120)
        sim.wait(timeout=30)
    finally:
        done.set()
        for p in (run, sim):
            if p.poll() is None:
                p.kill()
    reader.join(timeout=10)
    sends = _send_times(log)
    t_pose = np.array([t for t, _ in seen]) * 1e6  # frame times, device µs
    in_ring = np.array([w for _, w in seen])
    completed = np.max([wall[np.minimum(np.searchsorted(t, t_pose, side="left"), len(t) - 1)]
                        for t, wall in sends.values()], axis=0)
    # the first window's W = 100 frames left out, and the last `hop` ones: the session emits them when
    # its input has gone idle (--idle-exit), not when a window falls due
    latency = (in_ring - completed)[100:max(100, len(in_ring) - hop)]
    summary = [line for line in err.splitlines() if any(k in line for k in ("frame-to-pose latency", "stopped",
                                                                             "caught up"))]
    if len(latency) < 6:
        return {"hop": hop, "steps": steps, "poses": len(seen), "error": err.strip().splitlines()[-3:]}
    third = len(latency) // 3
    return {"hop": hop, "steps": steps, "poses": len(seen), "seconds": seconds,
            "mean_s": float(latency.mean()), "max_s": float(latency.max()), "p95_s": float(np.quantile(latency, 0.95)),
            "p99_s": float(np.quantile(latency, 0.99)), "over_0.5_s": int((latency > 0.5).sum()),
            "first_third_mean_s": float(latency[:third].mean()), "last_third_mean_s": float(latency[-third:].mean()),
            "run_summary": summary}


# ---- 3. quality -------------------------------------------------------------------------------

def jitter(joints: np.ndarray) -> float:
    """Mean per-frame acceleration magnitude of the leg joints, cm/s^2.  joints [F, 22, 3]."""
    p = joints[:, LEGS].astype(np.float64)
    return float(np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=-1).mean() * FPS ** 2 * 100)


def staged(motion: Motion, insole: np.ndarray, W: int, hop: int) -> Motion:
    """The causal contact stage fed as live: the first W poses, then hop by hop."""
    stage = ContactStage()
    edges = [0, *range(W, len(motion), hop), len(motion)]
    return Motion.concat([stage.process(motion.frames(a, b), insole[a:b]) for a, b in zip(edges, edges[1:]) if b > a])


def quality(model: Model, hops: Sequence[int], steps: Sequence[int], clips: int, seconds: float,
            first_seed: int, seam: int = DEFAULT_SEAM_BLEND) -> Dict[str, Dict[str, float]]:
    rows: Dict[str, Dict[str, float]] = {}
    for seed in range(first_seed, first_seed + clips):
        clip = held_out_clip(seconds, seed, window=model.window)
        truth = clip.joints
        for s in steps:
            for h in hops:
                t0 = time.perf_counter()
                motion = reconstruct(model, clip.insole, steps=s, seed=seed, hop=h, seam=seam)
                took = time.perf_counter() - t0
                m = compute_metrics(motion.global_joints, truth, clip.fps)
                stage = staged(motion, clip.insole, model.window, h)
                row = {"MPJPE_legs": m["MPJPE_legs"], "MPJVE_legs": m["MPJVE_legs"],
                       "jitter": jitter(motion.global_joints), "jitter_truth": jitter(truth),
                       "jitter_stage": jitter(stage.global_joints),
                       "skate_raw": skate(motion.global_joints, clip.insole, clip.fps),
                       "skate_stage": skate(stage.global_joints, clip.insole, clip.fps),
                       "skate_truth": skate(truth, clip.insole, clip.fps), "seconds": took}
                acc = rows.setdefault(f"{h}:{s}", {"hop": h, "steps": s, "n": 0})
                for k, v in row.items():
                    acc[k] = acc.get(k, 0.0) + v
                acc["n"] += 1
                print(f"  quality seed {seed} hop {h:2d} steps {s:2d}: MPJPE_legs {row['MPJPE_legs']:.2f} cm, "
                      f"jitter {row['jitter']:.0f} (truth {row['jitter_truth']:.0f}) cm/s^2 ({took:.1f} s)", flush=True)
    for acc in rows.values():
        n = acc.pop("n")
        for k in list(acc):
            if k not in ("hop", "steps"):
                acc[k] /= n
        acc["jitter_ratio"] = acc["jitter"] / acc["jitter_truth"]
        acc["jitter_stage_ratio"] = acc["jitter_stage"] / acc["jitter_truth"]
    return rows


# ---- report -----------------------------------------------------------------------------------

def report(results: Dict[str, Dict[str, Dict[str, float]]], half: int) -> List[str]:
    lines = []
    comp, lat, qual = results.get("compute", {}), results.get("latency", {}), results.get("quality", {})
    keys = sorted(set(comp) | set(lat) | set(qual), key=lambda k: (-int(k.split(":")[1]), -int(k.split(":")[0])))
    lines.append("| hop | steps | window s | compute s per s of input (x hop 50) | latency mean / max s "
                 "| latency first / last third s | MPJPE_legs cm (vs hop 50) | MPJVE_legs cm/s "
                 "| jitter x truth, raw / staged "
                 "| skate raw / staged cm/s |")
    lines.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for k in keys:
        h, s = (int(v) for v in k.split(":"))
        c, L, q = comp.get(k), lat.get(k), qual.get(k)
        base_c, base_q = comp.get(f"{half}:{s}"), qual.get(f"{half}:{s}")
        cells = [str(h), str(s)]
        cells.append(f"{c['window_s']:.2f}" if c else "")
        cells.append(f"{c['per_input_s']:.2f} ({c['per_input_s'] / base_c['per_input_s']:.1f}x)" if c and base_c
                     else "")
        ok = L is not None and "mean_s" in L
        cells.append(f"{L['mean_s']:.2f} / {L['max_s']:.2f}" if ok else ("failed" if L else ""))
        cells.append(f"{L['first_third_mean_s']:.2f} / {L['last_third_mean_s']:.2f}" if ok else "")
        cells.append(f"{q['MPJPE_legs']:.2f} ({q['MPJPE_legs'] - base_q['MPJPE_legs']:+.2f})" if q and base_q else "")
        cells.append(f"{q['MPJVE_legs']:.1f}" if q else "")
        cells.append(f"{q['jitter_ratio']:.2f} / {q['jitter_stage_ratio']:.2f}" if q else "")
        cells.append(f"{q['skate_raw']:.1f} / {q['skate_stage']:.1f}" if q else "")
        lines.append("| " + " | ".join(cells) + " |")
    for L in lat.values():
        if "mean_s" in L:
            h, s = L["hop"], L["steps"]
            keeps = L["last_third_mean_s"] <= L["first_third_mean_s"] + 0.5 * h / FPS
            verdict = "PASS" if (L["mean_s"] <= TARGET_MEAN_S and L["max_s"] <= TARGET_MAX_S and keeps) else "MISS"
            lines.append(f"{verdict} latency hop {h} steps {s}: mean {L['mean_s']:.3f} s (target <= {TARGET_MEAN_S}), "
                         f"max {L['max_s']:.3f} s (<= {TARGET_MAX_S}), "
                         f"{'keeps up' if keeps else 'falls behind (latency grows)'} over {L['seconds']:g} s")
    for q in qual.values():
        base = qual.get(f"{half}:{q['steps']}")
        if base is not None and q["hop"] != half:
            gap = q["MPJPE_legs"] - base["MPJPE_legs"]
            ok = abs(gap) <= LEGS_GAP_CM and q["jitter_ratio"] <= JITTER_RATIO
            lines.append(f"{'PASS' if ok else 'MISS'} quality hop {q['hop']} steps {q['steps']}: MPJPE_legs "
                         f"{gap:+.2f} cm vs hop {half} (within {LEGS_GAP_CM}), jitter {q['jitter_ratio']:.2f}x "
                         f"truth's (<= {JITTER_RATIO})")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", nargs="+", default=["compute", "latency", "quality"],
                   choices=["compute", "latency", "quality"])
    p.add_argument("--hops", type=int, nargs="+", default=[50, 25, 10, 5])
    p.add_argument("--steps", type=int, nargs="+", default=[50, 20, 10])
    p.add_argument("--rounds", type=int, default=2, help="compute: windows timed per setting")
    p.add_argument("--live", nargs="+", default=["50:20", "25:20", "10:20", "5:20"], metavar="HOP:STEPS",
                   help="latency: the live runs")
    p.add_argument("--live-seconds", type=float, default=40.0, help="latency: seconds of input per live run")
    p.add_argument("--clips", type=int, default=2)
    p.add_argument("--clip-seconds", type=float, default=20.0)
    p.add_argument("--first-seed", type=int, default=3000)
    p.add_argument("--quality-steps", type=int, nargs="+", default=None,
                   help="quality: step counts (default --steps)")
    p.add_argument("--model", default=str(default_model_path()), help="quality: bundle (default the demo model)")
    p.add_argument("--seam-blend", type=int, default=DEFAULT_SEAM_BLEND, metavar="FRAMES",
                   help=f"quality: window seams blended as the command line does (default {DEFAULT_SEAM_BLEND}; "
                   "0: off)")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args(argv)
    started = time.perf_counter()
    results: Dict[str, Dict[str, Dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="s2m_hop_") as tmp:
        work = Path(tmp)
        authors = random_bundle(work / "authors.s2m.npz", AUTHORS_CONFIG)
        if "compute" in args.parts:
            print(f"compute at the authors' size ({AUTHORS_CONFIG['hidden_dim']} d, W {AUTHORS_CONFIG['input_T']})",
                  flush=True)
            results["compute"] = compute(load_model(authors), args.hops, args.steps, args.rounds)
        if "latency" in args.parts:
            results["latency"] = {}
            for spec in args.live:
                h, s = (int(v) for v in spec.split(":"))
                print(f"latency: live run hop {h} steps {s}, {args.live_seconds:g} s of input", flush=True)
                results["latency"][spec] = live_latency(authors, h, s, args.live_seconds, work)
                print(f"  {results['latency'][spec]}", flush=True)
        if "quality" in args.parts:
            model = load_model(args.model)
            results["quality"] = quality(model, args.hops, args.quality_steps or args.steps, args.clips,
                                         args.clip_seconds, args.first_seed, args.seam_blend)
    lines = report(results, AUTHORS_CONFIG["input_T"] // 2)
    print("\n".join(lines))
    print(f"({time.perf_counter() - started:.0f} s; load average at the end "
          f"{' / '.join(f'{v:.2f}' for v in os.getloadavg())} over 1 / 5 / 15 min)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "summary": lines}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
