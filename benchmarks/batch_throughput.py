"""`s2m batch` throughput: 1 and 2 local workers and a 2-worker Dask LocalCluster, against single replays.

    python benchmarks/batch_throughput.py [--model BUNDLE] [--recordings 4] [--seconds 8] [--steps 20]
                                          [--short 200] [--rounds 2] [--no-dask]

1. Corpus throughput (motion-seconds per second of wall time) on --recordings synthetic session
   files of --seconds walking each (after 1.5 s standing), the demo model at --steps: the sum of
   single `s2m replay --threads 1` runs (subprocesses, as a shell loop would run them), `s2m batch`
   in this process (1 worker), with --jobs 2, and through a LocalCluster(n_workers=2,
   threads_per_worker=1, processes=True). The configurations alternate within each round; medians.
2. Overhead per task on --short recordings of 3.5 s (a random bundle of the smallest size, 1 step,
   so the work itself is small): a plain loop of batch.replay_recording (writing the same .npz) against
   `s2m batch` with 1 worker, 2 workers and the 2-worker cluster (per task: the wall time above the
   plain loop's, divided by the workers, per recording).

Targets: 2 workers >= 1.8x one; the cluster's overhead <= 5 % of the corpus time (against --jobs 2).
On a machine shared with other work, figures move with the load: alternating rounds keep the
comparison fair, not the absolute figures.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Tuple

from firmware_bridge.synthetic import make_clip
from s2m_embedded.batch import BatchConfig, replay_recording, run_batch
from s2m_embedded.cli_args import model_path
from s2m_embedded.model import load_model
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.session_file import SessionRecorder

TARGET_SPEEDUP = 1.8
TARGET_OVERHEAD = 0.05


def write_session(path: Path, seconds: float, seed: int) -> Path:
    clip = make_clip(segments=[("stand", 1.5), ("walk", seconds)], seed=seed)
    recorder = SessionRecorder(path, {"Port": "synthetic"})
    for sample in clip.samples():
        recorder.add(sample)
    recorder.close()
    return path


def options(steps: int) -> Dict[str, Any]:
    return {"steps": steps, "sampler": None, "w": None, "seed": None, "vertical_th": False, "contact": "on",
            "gain": None, "calibration": None, "skeleton": None}


def timed(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def batch_runner(corpus: Path, work: Path, model: Path, steps: int, **kw: Any) -> Callable[[], Any]:
    def go() -> None:
        out = Path(tempfile.mkdtemp(dir=work))
        rows = run_batch([str(corpus)], BatchConfig(outdir=out, model=model, options=options(steps), quiet=True,
                                                    force=True, **kw))
        bad = [r for r in rows if r["status"] != "ok"]
        if bad:
            raise SystemExit(f"batch failed: {bad[0]}")
        shutil.rmtree(out)
    return go


def singles_runner(corpus: Path, work: Path, model: Path, steps: int) -> Callable[[], Any]:
    def go() -> None:
        for rec in sorted(corpus.glob("*.txt")):
            done = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "replay", str(rec), "--model", str(model),
                                   "--steps", str(steps), "--threads", "1", "--quiet", "-o", str(work / "one.npz")],
                                  capture_output=True, text=True)
            if done.returncode != 0:
                raise SystemExit(f"s2m replay failed: {done.stderr.strip()}")
    return go


def rounds_of(configs: Dict[str, Callable[[], Any]], rounds: int) -> Tuple[Dict[str, float], Dict[str, List[float]]]:
    """Each config once a round, the order reversed every other round: medians and every round's time."""
    times: Dict[str, List[float]] = {k: [] for k in configs}
    names = list(configs)
    for r in range(rounds):
        order = names if r % 2 == 0 else names[::-1]
        for name in order:
            times[name].append(timed(configs[name]))
            print(f"  round {r + 1}: {name:<22} {times[name][-1]:7.2f} s", file=sys.stderr, flush=True)
    return {k: statistics.median(v) for k, v in times.items()}, times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="bundle for the corpus (default: the bundled demo model)")
    ap.add_argument("--recordings", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--short", type=int, default=200, help="short recordings for the per-task overhead")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true", help="leave out the LocalCluster")
    args = ap.parse_args()
    cluster = None
    if not args.no_dask:
        try:
            from dask.distributed import LocalCluster
        except ImportError:
            print("dask.distributed missing (pip install .[cluster]): the cluster rows are left out", file=sys.stderr)
        else:
            t0 = time.perf_counter()
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
            print(f"LocalCluster(2 workers) started in {time.perf_counter() - t0:.1f} s (not counted)")
    model = model_path(args.model)
    with tempfile.TemporaryDirectory(prefix="s2m-batch-bench-") as tmp:
        work = Path(tmp)
        corpus = work / "corpus"
        corpus.mkdir()
        for i in range(args.recordings):
            write_session(corpus / f"walk{i}.txt", args.seconds, 100 + i)
        motion_s = args.recordings * (args.seconds + 1.5)
        print(f"1. corpus: {args.recordings} recordings, {motion_s:.1f} motion-s, {model.name}, {args.steps} steps")
        configs: Dict[str, Callable[[], Any]] = {
            "single s2m replay x N": singles_runner(corpus, work, model, args.steps),
            "batch, 1 worker": batch_runner(corpus, work, model, args.steps),
            "batch --jobs 2": batch_runner(corpus, work, model, args.steps, jobs=2),
        }
        if cluster is not None:
            configs["batch, 2-worker cluster"] = batch_runner(corpus, work, model, args.steps,
                                                              scheduler=cluster.scheduler_address)
        med, every = rounds_of(configs, args.rounds)
        base = med["batch, 1 worker"]
        for name, t in med.items():
            print(f"  {name:<26} {t:7.2f} s  {motion_s / t:6.2f} motion-s/s  {base / t:5.2f}x one worker")
        speedup = base / med["batch --jobs 2"]
        # the same round's runs follow each other: their ratio is what the machine's drift leaves alone
        per_round = [a / b for a, b in zip(every["batch, 1 worker"], every["batch --jobs 2"])]
        print(f"  2 workers / 1 worker: {speedup:.2f}x of the medians, each round "
              f"{', '.join(f'{x:.2f}x' for x in per_round)} (target >= {TARGET_SPEEDUP}x) "
              f"{'MET' if min(speedup, *per_round) >= TARGET_SPEEDUP else 'NOT MET'}")
        if cluster is not None:
            over = med["batch, 2-worker cluster"] / med["batch --jobs 2"] - 1
            rounds_over = [a / b - 1 for a, b in zip(every["batch, 2-worker cluster"], every["batch --jobs 2"])]
            print(f"  cluster overhead vs --jobs 2: {100 * over:+.1f} % of the corpus time of the medians, each "
                  f"round {', '.join(f'{100 * x:+.1f} %' for x in rounds_over)} (target <= "
                  f"{100 * TARGET_OVERHEAD:.0f} %) {'MET' if over <= TARGET_OVERHEAD else 'NOT MET'}")

        if args.short > 0:
            overhead_per_task(args, work, cluster)
    if cluster is not None:
        cluster.close()
    print(f"(load average at the end {os.getloadavg()[0]:.2f}; absolute figures move with the machine's speed, "
          "the ratios much less)")
    return 0


def overhead_per_task(args: argparse.Namespace, work: Path, cluster: Any) -> None:
    """Part 2 of the module docstring (--short 0 leaves it out)."""
    short = work / "short"
    short.mkdir()
    first = write_session(short / "s0000.txt", 2.0, 7)
    for i in range(1, args.short):
        shutil.copyfile(first, short / f"s{i:04d}.txt")
    tiny = random_bundle(work / "tiny.s2m.npz", model_config(hidden_dim=16, num_layers=1, transformer_n_heads=1,
                                                              transformer_d_ff=16, diffusion_T=2))
    tiny_model = load_model(tiny, threads=1)
    recs = sorted(short.glob("*.txt"))

    plain_out = work / "plain"
    plain_out.mkdir()

    def plain() -> None:  # the same work as a batch task: the recording replayed, its .npz written
        for rec in recs:
            replay_recording(tiny_model, tiny, rec, [plain_out / f"{rec.stem}.npz"], options(1))

    print(f"2. overhead per task: {args.short} recordings of 3.5 s, tiny random bundle, 1 step")
    short_configs: Dict[str, Callable[[], Any]] = {
        "plain loop": plain,
        "batch, 1 worker": batch_runner(short, work, tiny, 1),
        "batch --jobs 2": batch_runner(short, work, tiny, 1, jobs=2),
    }
    if cluster is not None:
        short_configs["batch, 2-worker cluster"] = batch_runner(short, work, tiny, 1,
                                                                scheduler=cluster.scheduler_address)
    smed, _ = rounds_of(short_configs, args.rounds)
    work_s = smed["plain loop"]
    for name, t in smed.items():
        workers = 1 if name in ("plain loop", "batch, 1 worker") else 2
        per_task = (t - work_s / workers) / args.short * 1000
        extra = "" if name == "plain loop" else f"  overhead {per_task:6.1f} ms/task"
        print(f"  {name:<26} {t:7.2f} s  {t / args.short * 1000:6.1f} ms/recording{extra}")


if __name__ == "__main__":
    sys.exit(main())
