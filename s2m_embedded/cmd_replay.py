"""`s2m replay RECORDING`: reconstruct a recorded session offline into BVH / NPZ / JSONL files.

    s2m replay walk.txt -o walk.bvh -o walk.npz [--steps 10] [--sampler ddim] [--ring poses]

RECORDING is an OpenGo text export, an `s2m run --record` file or an `.npz` with `insole`
[F, 50] (inputs.py); with ground truth `joints` the paper's metrics are printed in cm
(metrics.py). The output format follows each `-o` file's extension (outputs.py). Windows are
reconstructed one at a time by the streaming `Reconstructor` (replay.py: the same numbers as
`s2m run` on the same frames), which lets a progress bar run on stderr; the contact stage
(contact.py) plants the feet on each window's poses unless `--contact off` (by default, `ins`, its
root moved by the insoles' own INS where the recording has device-rate samples, contact_ins.py). The
summary (frames, duration, steps, speed, skate in stance and contact agreement with and without the
stage, how much of the INS was used) ends on stderr.

Stopping. SIGINT or SIGTERM while reconstructing ends the replay at once: nothing is written (the
output files are written whole at the end, so none is left that looks complete; a --ring is
aborted), the model's worker processes are ended (a stopped or stuck one is killed after at most
2 s, parallel/processes.py), and the exit status is 128 + the signal's number (130, 143). A signal
while the files are being written lets them finish (each is written whole, atomic.py) and then
exits the same way.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import List, Optional, TextIO

from . import network
from .cli_args import (
    add_gain_argument,
    add_model_arguments,
    add_output_arguments,
    check_gain,
    check_output_args,
    check_threads_arg,
    model_path,
)
from .contact import format_consistency
from .errors import S2MError
from .inputs import load_input
from .insole_gait import distance_line
from .metrics import format_metrics
from .model import load_model
from .replay import check_input, replay_input
from .ring import PoseWriter
from .sequence import FPS, segment_starts, segment_windows
from .sinks import PoseSink, RingSink


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING",
                        help="OpenGo text export, `s2m run --record` file, or .npz with insole [F, 50]")
    add_model_arguments(parser)
    add_output_arguments(parser)
    add_gain_argument(parser)
    parser.add_argument("--pace", type=float, default=0.0, metavar="X",
                        help="publish poses at X times real time (for ring consumers; default 0 = at once)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    network.add_arguments(parser)


# ---- progress ----------------------------------------------------------------------------------

class Progress:
    """A progress bar on a terminal (redrawn at most 10 times a second), else a line every 5 s."""

    def __init__(self, total: int, stream: TextIO, label: str, enabled: bool = True) -> None:
        self.total = max(1, total)
        self.stream = stream
        self.label = label
        self.enabled = enabled
        self.tty = enabled and hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.monotonic()
        self._last = 0.0 if self.tty else self.t0  # a log gets its first line after 5 s, not at once
        self._drawn = False

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        interval = 0.1 if self.tty else 5.0
        if now - self._last < interval and done < self.total:
            return
        self._last = now
        elapsed = now - self.t0
        eta = elapsed / done * (self.total - done) if done else float("nan")
        eta_text = f"ETA {eta:.0f} s" if math.isfinite(eta) else "ETA ?"
        if self.tty:
            width = 30
            filled = int(width * done / self.total)
            self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                              f"{done}/{self.total} windows {eta_text} ")
            self._drawn = True
        elif done < self.total:
            self.stream.write(f"{self.label}: {done}/{self.total} windows ({100 * done / self.total:.0f}%), "
                              f"{eta_text}\n")
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()


class Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM: unwinds the replay like Ctrl-C (every `except BaseException` cleans up)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT / SIGTERM raise `Stopped` in the main thread, or, while `deferred`, are kept for later."""

    def __init__(self) -> None:
        self.deferred = False
        self.pending: List[int] = []
        self._previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, frame: object) -> None:
        if self.deferred:
            self.pending.append(signum)
            return
        raise Stopped(signum)

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def run(args: argparse.Namespace) -> int:
    signals = _Signals()
    try:
        rc = _run(args, signals)
        if signals.pending:
            name = signal.Signals(signals.pending[0]).name
            print(f"s2m replay: stopped by {name} after the outputs were complete", file=sys.stderr)
            return 128 + signals.pending[0]
        return rc
    except Stopped as e:
        print(f"s2m replay: stopped by {signal.Signals(e.signum).name}: no output written", file=sys.stderr)
        return 128 + e.signum
    finally:
        signals.restore()


def _run(args: argparse.Namespace, signals: _Signals) -> int:
    err = sys.stderr
    outputs = check_output_args(args)
    check_threads_arg(args)
    check_gain(args)
    path = Path(args.recording)
    if not (math.isfinite(args.pace) and args.pace >= 0):
        raise S2MError(f"--pace {args.pace}: give a number >= 0 (times real time; 0 = as fast as possible)")
    network.check_args(args)
    data = load_input(path, args.gain, args.calibration, args.max_gap)
    model_file = model_path(args.model, data.header.get("Model"))
    model = load_model(model_file, threads=args.threads)
    for note in data.notes:
        print(f"s2m replay: {path}: {note}", file=err)
    check_input(model, data, args, path)  # before any ring or network sink is opened
    if not outputs and args.ring is None and not network.wanted(args):
        print("s2m replay: no -o or --ring given: reconstructing for the summary only", file=err)
    if args.view is not None and args.pace == 0:
        args.pace = 1.0  # at once, a browser would see only the last pose
        print("s2m replay: --view: poses published at real time (--pace 1)", file=err)
    ring_name = network.ring_name(args)
    net = network.NetworkOutputs(args, pace=args.pace, report=lambda line: print(f"s2m replay: {line}", file=err)) \
        if network.wanted(args) else None
    ring = None
    try:
        ring = RingSink(PoseWriter(ring_name, args.ring_capacity, fps=FPS), pace=args.pace) if ring_name else None
        if net is not None and ring is not None:
            net.start_view(ring.name, f"s2m replay {path.name}")
    except BaseException:
        if net is not None:
            net.abort()
        raise
    # the network sinks only queue what they get: before a paced ring, which sleeps until each pose is due
    sinks: List[PoseSink] = (net.before_ring + net.after_ring if net is not None else []) \
        + ([ring] if ring is not None else [])
    progress: Optional[Progress] = None

    def on_window(done: int) -> None:
        nonlocal progress
        if progress is None:
            windows = segment_windows(len(data.frames), model.window, args.hop, segment_starts(data.frames.flags))
            progress = Progress(windows, err, "s2m replay",
                                enabled=not args.quiet and args.view is None)
        progress.update(done)

    t0 = time.monotonic()
    try:
        # each file is written whole or not at all: a signal from then on waits until they are
        result = replay_input(model, model_file, data, args, outputs, command="s2m replay", source=path,
                              skeleton=args.skeleton, sinks=sinks, on_window=on_window,
                              before_files=lambda: setattr(signals, "deferred", True))
    except BaseException:
        if progress is not None:
            progress.close()
        if net is not None:
            net.abort()
        raise
    if progress is not None:
        progress.close()
    if net is not None:
        net.close()
    wall = time.monotonic() - t0
    if signals.pending:
        name = signal.Signals(signals.pending[0]).name
        done = ", ".join(str(p) for p in result.written) or "none"
        print(f"s2m replay: stopped by {name} while writing the outputs (written: {done})", file=err)
        return 128 + signals.pending[0]
    signals.deferred = False
    motion, frames = result.motion, data.frames
    F, steps = len(frames), int(result.info["steps"])
    duration = F / FPS
    print(f"s2m replay: {path.name}: {F} frames ({duration:.2f} s at 30 Hz), {result.info['windows']} windows "
          f"x {steps} steps ({args.sampler}, w {args.w:g}), hop {args.hop}, in {wall:.2f} s = "
          f"{duration / max(wall, 1e-9):.1f}x real time", file=err)
    distance = distance_line(result.root_path_m, result.insoles_distance_m, result.insoles_steps, result.insoles_note)
    print(f"s2m replay: {distance}", file=err)
    if frames.dropped or frames.held:
        print(f"s2m replay: input: {frames.dropped} frames dropped (an insole that never sent), "
              f"{frames.held} frames with a silent insole held", file=err)
    if result.written:
        print(f"s2m replay: wrote {', '.join(str(p) for p in result.written)}", file=err)
    if ring is not None:
        print(f"s2m replay: published {len(motion)} poses to ring {ring.name!r} (now closed)", file=err)
    if result.raw_checks is not None:
        print(f"s2m replay: contact stage: {format_consistency(result.checks, result.raw_checks)}", file=err)
        if result.ins_note:
            print(f"s2m replay: contact stage: {result.ins_note}", file=err)
    else:
        print(f"s2m replay: no contact stage: {format_consistency(result.checks)}", file=err)
    if result.metrics is not None:
        print(f"s2m replay: vs ground truth: {format_metrics(result.metrics)}", file=err)
        if result.raw_metrics is not None:
            print(f"s2m replay:   without the contact stage: {format_metrics(result.raw_metrics)}", file=err)
        print(json.dumps({"metrics": result.metrics}), file=sys.stdout)
    for p, reason in result.failed.items():
        print(f"s2m replay: error: output {p} failed ({reason}); the other outputs were written", file=err)
    # the model's worker processes are stopped and reaped as this frame goes: a signal then is kept
    # for run(), not raised inside that clean-up
    signals.deferred = True
    return 1 if result.failed else 0
