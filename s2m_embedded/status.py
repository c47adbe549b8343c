"""A live session's shared counters and its status line on stderr (one a second).

Status line fields: input sample rate (both insoles, and per side), frames per second, samples
lost (sequence gaps, plus consumer overflows), windows per second, frame-to-pose latency (mean
and max over the poses published in the last second), real-time margin (1 - window time /
budget), current steps, poses published.

Frame-to-pose latency of a pose: from the arrival of the insole sample that completed its 30 Hz
frame (the moment the session's input thread took it from the source, whose reader threads hand
samples over as soon as they are decoded) to the moment the pose is in the ring (written and
visible to readers; without --ring, in every output). It holds the frame's wait for its window
(up to hop - 1 frames), the window's computation, the contact stage and the ring write; not the
device's or the wire's delay before the sample reached this process. The first window's frames
wait for a whole window (W frames): the session summary's figures leave them out.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Deque, Dict, List, Optional, TextIO, Tuple

import numpy as np

from firmware_bridge.features import SIDES
from firmware_bridge.sources import SampleSource

STATUS_PERIOD_S = 1.0
CLOCK_SPAN_S = 3.0  # the input's pace (source seconds per wall second) is measured over this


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
    window: int = 0  # frames of the first window (left out of the session's latency figures)
    latency_sum: float = 0.0  # the session's, past the first window
    latency_n: int = 0
    latency_max: float = 0.0
    clock_marks: Deque[Tuple[float, int]] = field(default_factory=collections.deque)  # (wall s, sample µs)
    steps: int = 0
    unreconstructed: int = 0  # frames received after a stop beyond the last window (in --record only)

    def add_latencies(self, latencies: List[float], first_frame: int) -> None:
        """Latencies of the poses of frames first_frame.. (holding `lock`)."""
        self.latencies.extend(latencies)
        later = latencies[max(0, self.window - first_frame):]
        if later:
            self.latency_sum += float(sum(later))
            self.latency_n += len(later)
            self.latency_max = max(self.latency_max, float(max(later)))

    def mark_clock(self, wall_s: float, t_us: int) -> None:
        """Note the source clock against the wall clock (at most every 50 ms, the last CLOCK_SPAN_S)."""
        with self.lock:
            marks = self.clock_marks
            if marks and wall_s - marks[-1][0] < 0.05:
                return
            marks.append((wall_s, t_us))
            while len(marks) > 2 and wall_s - marks[0][0] > CLOCK_SPAN_S:
                marks.popleft()

    def restart_clock(self) -> None:
        """The source clock jumped (a clock gap): measure the pace afresh from the next mark."""
        with self.lock:
            self.clock_marks.clear()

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
    def __init__(self, counters: Counters, source: SampleSource, printer: Printer, done: threading.Event) -> None:
        super().__init__(name="s2m-status", daemon=True)
        self.counters, self.source, self.printer, self.done = counters, source, printer, done
        self.margin = float("nan")
        self.extra: Optional[Callable[[], str]] = None  # more fields (network outputs), appended when not empty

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
            line = self.line(current, last, dt, window_s, latencies, budget, steps, poses)
            more = self.extra() if self.extra is not None else ""
            self.printer(f"{line} · {more}" if more else line)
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
        problems = self.source.port_problems() if hasattr(self.source, "port_problems") else []
        if problems:  # a port that does not open (or was lost): say why, it is being retried
            stalled = " · NO INPUT: " + "; ".join(f"{url}: {why}, retrying" for url, why in problems)
        note = stats.note() if hasattr(stats, "note") else ""  # a network source's bad-input and pace counts
        stalled += f" · {note}" if note else ""
        return (f"in {rate:.0f} Hz ({sides}) · {(frames - last[2]) / dt:.1f} frames/s · "
                f"drops {stats.drops + stats.overflows} total · {(windows - last[3]) / dt:.1f} windows/s · "
                f"latency {latency} · margin {margin} · steps {steps} · poses {poses}{stalled}")
