"""`s2m run`: live reconstruction from serial insoles into a shared-memory ring and files.

    s2m run --model BUNDLE --port /dev/ttyACM0 [--port-right URL] [--steps N] [--ring poses]
            [--record session.txt] [-o session.npz -o session.bvh]

Pipeline and threads:

    serial reader thread(s)  (SerialSource: read, decode, sequence/clock checks; never wait for us)
        -> input thread      (record raw sample -> IMU to world frame -> 30 Hz frames -> gap filling)
        -> frame queue
        -> main thread       (Reconstructor, one window per push -> ring + streaming files)
    status thread            (one status line on stderr every second)

Reading the port never waits for the network: the serial threads buffer samples while the main
thread denoises a window, and the input thread keeps the recording and the frame clock current.

Falling behind. A window of W frames is due every hop = W/2 frames: the budget per window is
hop / (30 Hz x the input's pace), 1.67 s for W = 100 live (the pace, source seconds per wall
second, is measured on the samples' clock: an accelerated simulation has less time). When the
last windows took more than 90% of that budget (their mean), or more than two hops of frames wait
and that backlog grows, twice in a row (or one window took over 1.5 budgets), `s2m run` says so
on stderr and lowers the sampler steps for the next windows to about 70% of the budget (never
below --min-steps; never raised again in the session). A new Reconstructor with the fewer steps
takes over: it is first run on the last W frames already published (its output there is
discarded, only its root is aligned to the published one), so the inpainting chain restarts one
window back; the first new pose is flagged (outputs.FLAG_STEPS_CHANGED). At --min-steps it only
reports that the latency grows; while it runs, no frame is ever skipped.

Stopping. SIGINT or SIGTERM (or --duration, or --idle-exit after the input went quiet): the input
is closed, the samples already received become frames, the window being computed finishes, at
most one more window's worth of the frames received is reconstructed (all of them unless the
session was behind; the rest stay in the --record file) and the session end is flushed (the
clip-end window), then the ring is closed (readers see the end of the stream) and the files are
finalised (npz, bvh, jsonl; the --record file). Exit status 0. A second signal aborts at once
(status 130) and leaves only `*.partial` files. `s2m replay RECORD_FILE` later gives the same
frames and, unless the steps were lowered or frames were left out at the stop, the same poses
(it takes the model, steps, sampler, seed and gain from the recording's header).

Status line fields: input sample rate (both insoles, and per side), frames per second, samples
lost (sequence gaps, plus consumer overflows), windows per second, latency from a frame's last
sample to its pose (mean and max over the last second), real-time margin (1 - window time /
budget), current steps, poses published.
"""
from __future__ import annotations

import argparse
import collections
import math
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Deque, Dict, List, Optional, TextIO, Tuple

import numpy as np

from firmware_bridge.imu_frame import DEFAULT_GAIN
from firmware_bridge.samples import SIDES, Sample

from . import __version__
from .cmd_replay import add_model_arguments, model_path, resolve_sampling
from .errors import S2MError
from .kernels import check_threads
from .model import Model, load_model
from .outputs import FLAG_STEPS_CHANGED, StreamingOutputs, check_outputs
from .ring import PoseWriter
from .sequence import FPS, Motion, Reconstructor
from .session_file import FramePipeline, ModelFrame, SessionRecorder

F32 = np.float32
STATUS_PERIOD_S = 1.0
FLUSH_PERIOD_S = 1.0  # recording and output files are handed to the OS this often
CLOCK_SPAN_S = 3.0  # the input's pace (source seconds per wall second) is measured over this
BEHIND_FRACTION = 0.9  # a window taking more of its budget than this is "behind"
TARGET_FRACTION = 0.7  # steps are lowered to use about this much of the budget
STRIKES = 2  # consecutive behind windows before acting
WAY_OVER_BUDGETS = 1.5  # a single window this many budgets long is acted on at once
COOLDOWN_WINDOWS = 2  # windows ignored after a change (the new reconstructor's first ones)
SMOOTHING_WINDOWS = 4  # decisions look at the mean of this many recent windows
_END = object()  # end of the frame stream


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True, metavar="URL",
                        help="serial device of the insoles (/dev/ttyACM0) or a pyserial URL (socket://host:port)")
    parser.add_argument("--port-right", metavar="URL",
                        help="a second port for the right insole (then --port is the left one)")
    parser.add_argument("--clock", choices=("device", "host"),
                        help="sample timestamps: device clock (default with one port) or host clock "
                        "(default with two ports: independent devices)")
    parser.add_argument("--baud", type=int, default=460_800, help="baud rate (default 460800)")
    parser.add_argument("--record", metavar="FILE",
                        help="record the raw input to FILE (replayable by s2m replay and s2m simulate)")
    parser.add_argument("--min-steps", type=int, default=1, metavar="N",
                        help="never lower the sampler steps below N when falling behind (default 1; "
                        "= --steps keeps them fixed)")
    parser.add_argument("--duration", type=float, metavar="SECONDS", help="stop after SECONDS")
    parser.add_argument("--idle-exit", type=float, metavar="SECONDS",
                        help="stop when no sample arrived for SECONDS (e.g. a finished simulation)")
    parser.add_argument("--wait-for-port", action="store_true",
                        help="start even if the device is not there yet (wait for it)")
    add_model_arguments(parser)


# ---- reconstruction whose step count can change mid-session --------------------------------------

class AdaptiveReconstructor:
    """A Reconstructor whose sampler steps can be lowered between windows (module docstring).

    Frame indices are the session's: push() returns poses with `start` = their first session frame.
    """

    def __init__(self, model: Model, *, steps: Optional[int], sampler: str, w: float, seed: int,
                 vertical_th: bool) -> None:
        self.model = model
        self._options: Dict[str, Any] = {"sampler": sampler, "w": w, "seed": seed, "vertical_th": vertical_th}
        self._rec = Reconstructor(model, steps=steps, **self._options)
        self._base = 0  # session frame of the current reconstructor's frame 0
        self._skip_until = 0  # session frames below this were published by an earlier reconstructor
        self._offset = np.zeros(3, F32)  # root alignment of the current reconstructor
        self._last_root = np.zeros(3, F32)
        self._history = np.empty((0, 50), F32)  # frames the next reconstructor may need, from _history_start
        self._history_start = 0
        self.received = 0
        self.emitted = 0
        self.changes: List[Tuple[int, int, int]] = []  # (session frame, old steps, new steps)

    @property
    def steps(self) -> int:
        return self._rec.steps

    @property
    def window(self) -> int:
        return self.model.window

    def frames_needed(self) -> int:
        """Frames still to push before the next window runs."""
        next_end = self.window if self.emitted == 0 else self.emitted + self.window // 2
        return max(1, next_end - self.received)

    def push(self, frames: np.ndarray) -> Motion:
        frames = np.asarray(frames, F32).reshape(-1, 50)
        self._history = np.concatenate([self._history, frames])
        self.received += len(frames)
        return self._adopt(self._rec.push(frames))

    def flush(self) -> Motion:
        """End of the session; needs at least one window of frames."""
        return self._adopt(self._rec.flush())

    def set_steps(self, steps: int) -> Motion:
        """Continue with `steps`; returns poses the new reconstructor finished while catching up."""
        old = self.steps
        self._rec = Reconstructor(self.model, steps=steps, **self._options)
        W = self.window
        E = self.emitted
        self._base = max(0, E - W)
        self._skip_until = E
        self.changes.append((E, old, self.steps))
        frames = self._history[self._base - self._history_start:]
        self._history = self._history[: self._base - self._history_start]  # push() appends them again
        self.received = self._base
        parts = []
        first = min(len(frames), W if E else len(frames))
        parts.append(self.push(frames[:first]))  # the priming window (all published already)
        for lo in range(first, len(frames), W // 2):
            parts.append(self.push(frames[lo: lo + W // 2]))
        return _join(parts, self.emitted)

    def _adopt(self, m: Motion) -> Motion:
        start = self._base + m.start
        if start < self._skip_until:
            k = self._skip_until - start
            if k <= len(m):
                # root of frame skip_until - 1: the published one against this reconstructor's own
                self._offset = (self._last_root - m.root[k - 1]).astype(F32)
            m = _slice(m, min(k, len(m)))
            start = self._skip_until
        m = Motion(m.global_joints + self._offset, m.root + self._offset, m.relative_joints, m.poses_normalized,
                   fps=m.fps, start=start)
        if len(m):
            self.emitted = start + len(m)
            self._last_root = m.root[-1].copy()
        keep_from = max(self._history_start, self.emitted - self.window)
        self._history = self._history[keep_from - self._history_start:]
        self._history_start = keep_from
        return m


def _slice(m: Motion, k: int) -> Motion:
    return Motion(m.global_joints[k:], m.root[k:], m.relative_joints[k:], m.poses_normalized[k:], fps=m.fps,
                  start=m.start + k)


def _join(parts: List[Motion], emitted: int) -> Motion:
    parts = [p for p in parts if len(p)]
    if parts:
        joined = Motion.concat(parts)
        joined.start = parts[0].start
        return joined
    e = np.empty
    return Motion(e((0, 22, 3), F32), e((0, 3), F32), e((0, 21, 3), F32), e((0, 66), F32), start=emitted)


class StepGovernor:
    """Decides when the session is behind and how many steps to use next (module docstring).

    Window times jitter (other processes, the GIL): decisions use the mean of the last few windows
    and need two in a row, except for a window over 1.5 budgets, which is acted on at once. A
    backlog counts only when it grew by more than half a hop over those windows, and not during the
    first windows (the orientation calibration releases its first second of frames at once).
    """

    def __init__(self, steps: int, min_steps: int) -> None:
        self.steps = steps
        self.min_steps = min(min_steps, steps)
        self.strikes = 0
        self.cooldown = COOLDOWN_WINDOWS
        self.at_floor = False
        self.mean_s = 0.0  # mean time of the recent windows
        self._recent: Deque[Tuple[float, int]] = collections.deque(maxlen=SMOOTHING_WINDOWS)

    def observe(self, window_s: float, budget_s: float, backlog_frames: int, hop: int) -> Optional[int]:
        """After a window: the new step count, or None to keep the current one."""
        self._recent.append((window_s, backlog_frames))
        self.mean_s = float(np.mean([w for w, _ in self._recent]))
        way_over = window_s > WAY_OVER_BUDGETS * budget_s
        growing = backlog_frames > 2 * hop and backlog_frames > self._recent[0][1] + hop // 2
        if self.cooldown > 0:  # just started or just changed: only the window time counts
            self.cooldown -= 1
            growing = False
        behind = self.mean_s > BEHIND_FRACTION * budget_s or growing or way_over
        self.strikes = self.strikes + 1 if behind else 0
        self.at_floor = behind and self.steps <= self.min_steps
        if self.steps <= self.min_steps or not (way_over or self.strikes >= STRIKES):
            return None
        per_step = (window_s if way_over else self.mean_s) / self.steps
        target = int(TARGET_FRACTION * budget_s / per_step) if per_step > 0 else self.min_steps
        self.steps = max(self.min_steps, min(self.steps - 1, target))
        self.strikes = 0
        self.cooldown = COOLDOWN_WINDOWS
        self._recent.clear()  # times at the old step count say nothing about the new one
        return self.steps


# ---- shared counters and the status line ----------------------------------------------------------

@dataclass
class Counters:
    """Counts shared by the threads (under `lock`); the status thread prints their changes."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    samples: int = 0
    samples_by_side: Dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})
    frames: int = 0
    refused: int = 0  # samples out of time order (per side, or too late for the recording)
    windows: int = 0
    poses: int = 0
    window_s: List[float] = field(default_factory=list)  # since the last status line
    budget_s: float = float("nan")
    latencies: List[float] = field(default_factory=list)  # since the last status line
    clock_marks: Deque[Tuple[float, int]] = field(default_factory=collections.deque)  # (wall s, sample µs)
    steps: int = 0
    unreconstructed: int = 0  # frames received after a stop beyond the last window (in --record only)

    def mark_clock(self, wall_s: float, t_us: int) -> None:
        """Note the source clock against the wall clock (at most every 50 ms, the last CLOCK_SPAN_S)."""
        with self.lock:
            marks = self.clock_marks
            if marks and wall_s - marks[-1][0] < 0.05:
                return
            marks.append((wall_s, t_us))
            while len(marks) > 2 and wall_s - marks[0][0] > CLOCK_SPAN_S:
                marks.popleft()

    def speed(self) -> float:
        """Source seconds per wall second (1 live; more for an accelerated simulation)."""
        with self.lock:
            marks = list(self.clock_marks)
        if len(marks) < 2 or marks[-1][0] - marks[0][0] < 0.25:
            return 1.0
        (w0, t0), (w1, t1) = marks[0], marks[-1]
        return max(1e-3, (t1 - t0) / 1e6 / (w1 - w0))


class Printer:
    """Lines on stderr from several threads, never interleaved."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.lock = threading.Lock()

    def __call__(self, text: str) -> None:
        with self.lock:
            self.stream.write(f"s2m run: {text}\n")
            self.stream.flush()


class StatusThread(threading.Thread):
    def __init__(self, counters: Counters, source: Any, printer: Printer, done: threading.Event) -> None:
        super().__init__(name="s2m-status", daemon=True)
        self.counters, self.source, self.printer, self.done = counters, source, printer, done
        self.margin = float("nan")

    def run(self) -> None:
        c = self.counters
        last_t = time.monotonic()
        with c.lock:
            last = (c.samples, dict(c.samples_by_side), c.frames, c.windows)
        while not self.done.wait(STATUS_PERIOD_S):
            now = time.monotonic()
            dt = max(1e-6, now - last_t)
            with c.lock:
                current = (c.samples, dict(c.samples_by_side), c.frames, c.windows)
                window_s, c.window_s = c.window_s, []
                latencies, c.latencies = c.latencies, []
                budget, steps, poses = c.budget_s, c.steps, c.poses
            self.printer(self.line(current, last, dt, window_s, latencies, budget, steps, poses))
            last, last_t = current, now

    def line(self, current: tuple, last: tuple, dt: float, window_s: List[float], latencies: List[float],
             budget: float, steps: int, poses: int) -> str:
        samples, by_side, frames, windows = current
        rate = (samples - last[0]) / dt
        sides = " / ".join(f"{s} {(by_side[s] - last[1][s]) / dt:.0f}" for s in SIDES)
        stats = self.source.stats()
        if window_s and math.isfinite(budget) and budget > 0:
            self.margin = 1.0 - float(np.mean(window_s)) / budget
        margin = f"{100 * self.margin:+.0f}%" if math.isfinite(self.margin) else "n/a"
        latency = (f"{np.mean(latencies):.2f} s (max {max(latencies):.2f})" if latencies else "n/a")
        stalled = " · NO INPUT" if samples == last[0] else ""
        return (f"in {rate:.0f} Hz ({sides}) · {(frames - last[2]) / dt:.1f} frames/s · "
                f"drops {stats.drops + stats.overflows} total · {(windows - last[3]) / dt:.1f} windows/s · "
                f"latency {latency} · margin {margin} · steps {steps} · poses {poses}{stalled}")


# ---- the input thread -----------------------------------------------------------------------------

class InputThread(threading.Thread):
    """SerialSource -> (recording) -> FramePipeline -> frame queue, until `stop` is set."""

    def __init__(self, source: Any, pipeline: FramePipeline, recorder: Optional[SessionRecorder],
                 frames: queue.Queue[Any], stop: threading.Event, counters: Counters,
                 idle_exit_s: Optional[float]) -> None:
        super().__init__(name="s2m-input", daemon=True)
        self.source, self.pipeline, self.recorder = source, pipeline, recorder
        self.frames, self.stop, self.counters = frames, stop, counters
        self.idle_exit_s = idle_exit_s
        self.error: Optional[BaseException] = None
        self.ended_idle = False
        self._last_t: Dict[str, int] = {}

    def run(self) -> None:
        try:
            self._loop()
            self.source.close()
            while True:  # what the serial threads had already received
                sample = self.source.get(timeout=0)
                if sample is None:
                    break
                self._take(sample)
            self._emit(self.pipeline.flush(), time.monotonic())
        except BaseException as e:  # noqa: BLE001 - handed to the main thread, which reports it
            self.error = e
            self.source.close()
        finally:
            try:
                if self.recorder is not None:
                    if self.error is None:
                        self.recorder.close()
                    else:
                        self.recorder.abort()
            except OSError as e:
                self.error = self.error or e
            self.frames.put(_END)

    def _loop(self) -> None:
        last_sample = last_flush = time.monotonic()
        got_any = False
        while not self.stop.is_set():
            sample = self.source.get(timeout=0.05)
            now = time.monotonic()
            if sample is not None:
                self._take(sample)
                last_sample, got_any = now, True
            elif self.idle_exit_s is not None and got_any and now - last_sample > self.idle_exit_s:
                self.ended_idle = True
                self.stop.set()
            if self.recorder is not None and now - last_flush > FLUSH_PERIOD_S:
                self.recorder.flush()
                last_flush = now

    def _take(self, sample: Sample) -> None:
        c = self.counters
        t = int(sample.t_us)
        last = self._last_t.get(sample.side)
        if (last is not None and t <= last) or (self.recorder is not None and not self.recorder.add(sample)):
            with c.lock:
                c.refused += 1
            return
        self._last_t[sample.side] = t
        c.mark_clock(time.monotonic(), t)
        with c.lock:
            c.samples += 1
            c.samples_by_side[sample.side] = c.samples_by_side.get(sample.side, 0) + 1
        self._emit(self.pipeline.push(sample), time.monotonic())

    def _emit(self, made: List[ModelFrame], now: float) -> None:
        if not made:
            return
        with self.counters.lock:
            self.counters.frames += len(made)
        for frame in made:
            self.frames.put((frame, now))


# ---- the session ----------------------------------------------------------------------------------

class Publisher:
    """Poses -> ring and files, with the frames' times, flags and insole features."""

    def __init__(self, ring: Optional[PoseWriter], outputs: Optional[StreamingOutputs], counters: Counters) -> None:
        self.ring, self.outputs, self.counters = ring, outputs, counters
        self.pending: Deque[Tuple[ModelFrame, float]] = collections.deque()  # pushed, not yet published
        self.published = 0
        self.seams: set = set()
        self._last_flush = time.monotonic()

    def publish(self, motion: Motion) -> None:
        n = len(motion)
        if n == 0:
            return
        if motion.start != self.published:
            raise S2MError(f"internal: poses start at frame {motion.start}, expected {self.published}")
        taken = [self.pending.popleft() for _ in range(n)]
        flags = np.array([f.flags for f, _ in taken], np.uint32)
        for k in range(n):
            if motion.start + k in self.seams:
                flags[k] |= FLAG_STEPS_CHANGED
        t = np.array([f.t_s for f, _ in taken], np.float64)
        if self.ring is not None:
            self.ring.write_many(motion.global_joints, motion.root, t, flags)
        if self.outputs is not None:
            self.outputs.append(motion, flags=flags, t=t, insole=np.stack([f.features for f, _ in taken]))
        now = time.monotonic()
        with self.counters.lock:
            self.counters.latencies.extend(now - ready for _, ready in taken)
            self.counters.poses += n
        self.published += n
        if self.outputs is not None and now - self._last_flush > FLUSH_PERIOD_S:
            self.outputs.flush()
            self._last_flush = now


def _check_port(url: str, wait: bool) -> None:
    if "://" in url or wait:
        return
    if not os.path.exists(url):
        raise S2MError(f"--port {url}: no such device; check the path (ls /dev/tty*) or pass --wait-for-port")


def _check_args(args: argparse.Namespace) -> None:
    for name in ("duration", "idle_exit"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise S2MError(f"--{name.replace('_', '-')} {value}: give a positive number of seconds")
    if args.threads is not None:
        check_threads(args.threads)
    if args.min_steps < 1:
        raise S2MError(f"--min-steps {args.min_steps}: give at least 1")
    if args.ring is not None and args.ring_capacity < 2:
        raise S2MError(f"--ring-capacity {args.ring_capacity}: give at least 2")
    if args.gain is not None and not (math.isfinite(args.gain) and args.gain >= 0):
        raise S2MError(f"--gain {args.gain}: give a number >= 0")
    if args.skeleton is not None and not Path(args.skeleton).is_file():
        raise S2MError(f"--skeleton {args.skeleton}: no such BVH file")
    if args.record is not None:
        record = Path(args.record)
        if not (record.parent if str(record.parent) else Path(".")).is_dir():
            raise S2MError(f"--record {record}: folder {record.parent} does not exist; create it first")
        if any(record.resolve() == Path(o).resolve() for o in args.output):
            raise S2MError(f"--record {record}: also given as -o; choose another name")


def _meta(args: argparse.Namespace, model_file: Path, steps: int, clock: str, gain: float) -> Dict[str, str]:
    meta = {"Recorded by": f"s2m run {__version__}", "Start time": datetime.now().astimezone().isoformat(),
            "Port": args.port, "Clock": clock, "Gain": repr(gain), "Model": str(model_file), "Steps": str(steps),
            "Sampler": args.sampler, "Seed": str(args.seed), "Guidance": repr(args.w)}
    if args.port_right:
        meta["Port right"] = args.port_right
    return meta


def run(args: argparse.Namespace) -> int:
    from firmware_bridge.serial_source import SerialSource  # pyserial: only `s2m run` needs it

    _check_args(args)
    outputs_paths = check_outputs(args.output)
    _check_port(args.port, args.wait_for_port)
    if args.port_right:
        _check_port(args.port_right, args.wait_for_port)
    model_file = model_path(args.model)
    model = load_model(model_file, threads=args.threads)
    resolve_sampling(args, model)
    gain = DEFAULT_GAIN if args.gain is None else args.gain
    clock = args.clock or ("host" if args.port_right else "device")
    printer = Printer(sys.stderr)
    recon = AdaptiveReconstructor(model, steps=args.steps, sampler=args.sampler, w=args.w, seed=args.seed,
                                  vertical_th=args.vertical_th)
    governor = StepGovernor(recon.steps, args.min_steps)
    config: Dict[str, Any] = {
        "command": "s2m run", "version": __version__, "port": args.port, "port_right": args.port_right,
        "clock": clock, "record": args.record, "model": str(model_file), "model_name": model.config.get("name"),
        "normalizer_id": model.normalizer.id, "window": model.window, "diffusion_T": model.diffusion_steps,
        "steps": recon.steps, "sampler": args.sampler, "w": args.w, "seed": args.seed,
        "vertical_th": bool(args.vertical_th), "gain": gain, "fps": FPS, "source_kind": "live",
    }
    counters = Counters(steps=recon.steps)
    stop = threading.Event()
    signalled: List[str] = []

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set() and signalled:
            raise KeyboardInterrupt  # second signal: abort now
        signalled.append(signal.Signals(signum).name)
        stop.set()

    ring: Optional[PoseWriter] = None
    outputs: Optional[StreamingOutputs] = None
    recorder: Optional[SessionRecorder] = None
    source = None
    reader: Optional[InputThread] = None
    finished = False
    status_done = threading.Event()
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ring = PoseWriter(args.ring, args.ring_capacity, fps=FPS) if args.ring else None
        outputs = StreamingOutputs(outputs_paths, fps=FPS, config=config, skeleton=args.skeleton) \
            if outputs_paths else None
        recorder = SessionRecorder(args.record, _meta(args, model_file, recon.steps, clock, gain)) \
            if args.record else None
        source = SerialSource(args.port, url_right=args.port_right, baudrate=args.baud, clock=clock,
                              reconnect=True)
        frames: queue.Queue[Any] = queue.Queue()
        reader = InputThread(source, FramePipeline(gain), recorder, frames, stop, counters, args.idle_exit)
        status = StatusThread(counters, source, printer, status_done)
        publisher = Publisher(ring, outputs, counters)
        ports = args.port + (f" + {args.port_right}" if args.port_right else "")
        printer(f"{ports} -> {model_file.name} (W {model.window}, {recon.steps} steps {args.sampler})"
                + (f" -> ring {ring.name!r}" if ring else "") + "; Ctrl-C to stop")
        reader.start()
        status.start()
        t_start = time.monotonic()
        _session(recon, governor, frames, publisher, counters, printer, stop, args.duration, t_start)
        reader.join()
        if recon.received >= model.window:
            last = recon.flush()
            publisher.publish(last)
            counters.windows += bool(len(last))
        else:
            printer(f"session ended after {recon.received} frames, fewer than one window ({model.window}): "
                    "no poses")
        status_done.set()
        status.join()
        if ring is not None:
            ring.close()
        config["step_changes"] = [list(c) for c in recon.changes]
        config["frames"] = publisher.published
        written = outputs.close() if outputs is not None else []
        finished = True
        _summary(printer, signalled, reader, source, counters, recon, publisher, written, recorder, ring,
                 time.monotonic() - t_start)
        if reader.error is not None:
            e = reader.error
            raise S2MError(f"input stopped: {e}") if not isinstance(e, S2MError) else e
        return 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        status_done.set()
        if not finished:
            stop.set()
            if source is not None:
                source.close()
            if reader is not None and reader.is_alive():
                reader.join(timeout=5.0)  # it owns the recorder until it ends
            if outputs is not None:
                outputs.abort()
            if recorder is not None:
                recorder.abort()
        if ring is not None:
            ring.close()


def _session(recon: AdaptiveReconstructor, governor: StepGovernor, frames: queue.Queue[Any],
             publisher: Publisher, counters: Counters, printer: Printer, stop: threading.Event,
             duration: Optional[float], t_start: float) -> None:
    """The main loop: frames in, one window per push, poses out, until the input thread ends."""
    backlog: Deque[Tuple[ModelFrame, float]] = collections.deque()
    hop = recon.window // 2
    last_floor_note = 0.0
    stop_limit: Optional[int] = None  # once stopping: frames past this one are not reconstructed
    while True:
        if duration is not None and time.monotonic() - t_start >= duration:
            stop.set()
        try:
            item = frames.get(timeout=0.1)
        except queue.Empty:
            continue
        ended = False
        while True:
            if item is _END:
                ended = True
            else:
                backlog.append(item)
            try:
                item = frames.get_nowait()
            except queue.Empty:
                break
        if stop.is_set():
            # Bounded shutdown: at most one more regular window, then the clip-end one.
            if stop_limit is None:
                stop_limit = recon.emitted + recon.window
            while backlog and recon.received + len(backlog) > stop_limit:
                backlog.pop()
                counters.unreconstructed += 1
        while backlog:
            n = min(len(backlog), recon.frames_needed())
            chunk = [backlog.popleft() for _ in range(n)]
            publisher.pending.extend(chunk)
            t0 = time.monotonic()
            motion = recon.push(np.stack([f.features for f, _ in chunk]))
            window_s = time.monotonic() - t0
            publisher.publish(motion)
            if not len(motion):
                continue
            budget = hop / (FPS * counters.speed())
            with counters.lock:
                counters.windows += 1
                counters.window_s.append(window_s)
                counters.budget_s = budget
            waiting = len(backlog) + frames.qsize()
            new_steps = governor.observe(window_s, budget, waiting, hop)
            if new_steps is not None:
                old = recon.steps
                printer(f"BEHIND: windows take {governor.mean_s:.3f} s of a {budget:.3f} s budget, {waiting} "
                        f"frames waiting; lowering steps {old} -> {new_steps} from frame {recon.emitted}")
                publisher.seams.add(recon.emitted)
                publisher.publish(recon.set_steps(new_steps))
                with counters.lock:
                    counters.steps = recon.steps
            elif governor.at_floor and time.monotonic() - last_floor_note > 5.0:
                last_floor_note = time.monotonic()
                printer(f"BEHIND at the minimum of {governor.min_steps} steps: latency grows "
                        f"({waiting} frames waiting); use a smaller model or a faster board")
        if ended:
            return


def _summary(printer: Printer, signalled: List[str], reader: InputThread, source: Any, counters: Counters,
             recon: AdaptiveReconstructor, publisher: Publisher, written: List[Path],
             recorder: Optional[SessionRecorder], ring: Optional[PoseWriter], wall_s: float) -> None:
    why = signalled[0] if signalled else ("input idle" if reader.ended_idle else "duration reached")
    stats = source.stats()
    steps = " -> ".join([str(c[1]) for c in recon.changes] + [str(recon.steps)])
    printer(f"stopped ({why}) after {wall_s:.1f} s: {counters.samples} samples, {counters.frames} frames, "
            f"{publisher.published} poses ({publisher.published / FPS:.1f} s), {counters.windows} windows, "
            f"steps {steps}, drops {stats.drops + stats.overflows}, refused {counters.refused}")
    if counters.unreconstructed:
        printer(f"stopping while behind: the last {counters.unreconstructed} frames were not reconstructed "
                "(they are in the --record file, if any)")
    if written:
        printer(f"wrote {', '.join(str(p) for p in written)}")
    if recorder is not None:
        printer(f"recorded {recorder.samples} samples to {recorder.path}")
    if ring is not None:
        printer(f"ring {ring.name!r} closed after {publisher.published} poses")
