"""The threads of a live session, between a sample source and the pose outputs.

    source thread(s)         (a firmware_bridge.sources.SampleSource: read, decode, check; never wait for us)
        -> InputThread       (record raw sample -> IMU to world frame -> 30 Hz frames -> gap filling)
        -> frame queue
        -> run_session       (main thread: one window per push -> Publisher -> pose sinks)
    StatusThread             (status.py: one status line on stderr every second)

Reading the input never waits for the network: the reader threads buffer samples while the main
thread denoises a window, and the input thread keeps the recording and the frame clock current.
"""
from __future__ import annotations

import collections
import queue
import threading
import time
from typing import Any, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np

from firmware_bridge.frames import FramePipeline, ModelFrame
from firmware_bridge.resample import FLAG_INPUT_GAP
from firmware_bridge.samples import Sample
from firmware_bridge.sources import SampleSource

from .contact import ContactStage
from .errors import S2MError
from .floor import FloorPlacement
from .live import AdaptiveReconstructor, StepGovernor
from .live_ins import LiveIns
from .outputs import FLAG_STEPS_CHANGED, contact_flags
from .sequence import FPS, Motion
from .session_file import SessionRecorder
from .sinks import PoseSink, RingSink
from .status import Counters, Printer

FLUSH_PERIOD_S = 1.0  # recording and output files are handed to the OS this often
END = object()  # end of the frame stream


class InputThread(threading.Thread):
    """Sample source -> (recording) -> FramePipeline -> frame queue, until `stop` is set."""

    def __init__(self, source: SampleSource, pipeline: FramePipeline, recorder: Optional[SessionRecorder],
                 frames: queue.Queue[Any], stop: threading.Event, counters: Counters,
                 idle_exit_s: Optional[float], ins: Optional[LiveIns] = None) -> None:
        super().__init__(name="s2m-input", daemon=True)
        self.source, self.pipeline, self.recorder = source, pipeline, recorder
        self.ins = ins  # the live INS guide keeps the recent samples
        self.frames, self.stop, self.counters = frames, stop, counters
        self.idle_exit_s = idle_exit_s
        self.error: Optional[BaseException] = None
        self.ended_idle = False
        self._last_t: Dict[str, int] = {}
        self._newest_t: Optional[int] = None
        self._max_gap_us = int(round(pipeline.assembler.max_clock_gap_s * 1e6))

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
            self.frames.put(END)

    def _loop(self) -> None:
        last_sample = last_flush = time.monotonic()
        got_any = False
        while not self.stop.is_set():
            sample = self.source.get(timeout=0.05)
            now = time.monotonic()
            if sample is not None:
                self._take(sample, now)
                last_sample, got_any = now, True
            elif self.idle_exit_s is not None and got_any and now - last_sample > self.idle_exit_s:
                self.ended_idle = True
                self.stop.set()
            if self.recorder is not None and now - last_flush > FLUSH_PERIOD_S:
                self.recorder.flush()
                last_flush = now

    def _take(self, sample: Sample, arrived: Optional[float] = None) -> None:
        """One sample; `arrived` is when the source handed it over (the frames it completes carry
        that time, from which their latency counts)."""
        c = self.counters
        arrived = time.monotonic() if arrived is None else arrived
        t = int(sample.t_us)
        last = self._last_t.get(sample.side)
        if (last is not None and t <= last) or (self.recorder is not None and not self.recorder.add(sample)):
            with c.lock:
                c.refused += 1
            return
        self._last_t[sample.side] = t
        if self._newest_t is not None and t - self._newest_t > self._max_gap_us:
            c.restart_clock()  # the frames skip the gap (a new segment); the pace must too
        self._newest_t = t if self._newest_t is None else max(self._newest_t, t)
        c.mark_clock(arrived, t)
        with c.lock:
            c.samples += 1
            c.samples_by_side[sample.side] = c.samples_by_side.get(sample.side, 0) + 1
        if self.ins is not None:
            self.ins.add(sample)
        self._emit(self.pipeline.push(sample), arrived)

    def _emit(self, made: List[ModelFrame], now: float) -> None:
        if not made:
            return
        with self.counters.lock:
            self.counters.frames += len(made)
        for frame in made:
            self.frames.put((frame, now))


class Publisher:
    """Poses -> (contact stage ->) every sink, with the frames' times, flags and insole features, in
    the outputs' world frame (floor.py: the first window fixes the floor, as `s2m replay` does)."""

    def __init__(self, sinks: Sequence[PoseSink], counters: Counters, contact: bool = False,
                 ins: Optional[LiveIns] = None) -> None:
        self.sinks, self.counters = list(sinks), counters
        # causal, fed each window's poses as they come: adds no latency; with `ins` (live_ins.py) the
        # insoles' INS guides its root
        self.ins = ins if contact else None
        self.stage: Optional[ContactStage] = self._new_stage() if contact else None
        self.pending: Deque[Tuple[ModelFrame, float]] = collections.deque()  # pushed, not yet published
        self.published = 0
        self.seams: set = set()
        self.floor = FloorPlacement()
        self._last_flush = time.monotonic()

    def publish(self, motion: Motion) -> None:
        n = len(motion)
        if n == 0:
            return
        if motion.start != self.published:
            raise S2MError(f"internal: poses start at frame {motion.start}, expected {self.published}")
        # A frame after a clock gap starts a new segment: the contact stage and the floor start
        # afresh there, as at the session start (sequence.py, "Segments").
        cuts = [k for k in range(1, n) if self.pending[k][0].flags & FLAG_INPUT_GAP]
        if cuts:
            for a, b in zip([0, *cuts], [*cuts, n]):
                self.publish(motion.frames(a, b))
            return
        if self.pending[0][0].flags & FLAG_INPUT_GAP:
            if self.stage is not None:
                if self.ins is not None:
                    self.ins.reset()
                self.stage = self._new_stage()
            self.floor.new_segment()
        taken = [self.pending.popleft() for _ in range(n)]
        flags = np.array([f.flags for f, _ in taken], np.uint32)
        for k in range(n):
            if motion.start + k in self.seams:
                flags[k] |= FLAG_STEPS_CHANGED
        t = np.array([f.t_s for f, _ in taken], np.float64)
        insole = np.stack([f.features for f, _ in taken])
        if self.stage is not None:
            if self.ins is not None:
                self.ins.extend(motion.start, t, insole, motion.root)
            motion = self.stage.process(motion, insole)
            flags |= contact_flags(motion)
        motion = self.floor.place(motion)  # after the contact stage, which puts planted feet near 0 itself
        in_ring: Optional[float] = None
        for sink in self.sinks:
            sink.write(motion, t, flags, insole)
            if in_ring is None and isinstance(sink, RingSink):
                in_ring = time.monotonic()
        now = time.monotonic()
        # frame-to-pose latency (status.py): the completing sample's arrival -> the pose in the ring
        # (without a ring: in every output)
        done = now if in_ring is None else in_ring
        latencies = [done - arrived for _, arrived in taken]
        with self.counters.lock:
            self.counters.add_latencies(latencies, first_frame=motion.start)
            self.counters.poses += n
        self.published += n
        if now - self._last_flush > FLUSH_PERIOD_S:
            for sink in self.sinks:
                sink.flush()
            self._last_flush = now


    def _new_stage(self) -> ContactStage:
        return ContactStage(ins=None if self.ins is None else self.ins.track)


def window_budget(hop: int, speed: float, latency: Optional[float] = None) -> float:
    """Seconds a window may take: its hop of input at `speed` x real time, and with a mean
    `latency` target also no more than the target less the mean wait (hop - 1) / 2 frames."""
    budget = hop / (FPS * speed)
    if latency is not None:
        left = latency - (hop - 1) / (2 * FPS * speed)
        if left > 0:
            budget = min(budget, left)
    return budget


def run_session(recon: AdaptiveReconstructor, governor: StepGovernor, frames: queue.Queue[Any],
                publisher: Publisher, counters: Counters, printer: Printer, stop: threading.Event,
                duration: Optional[float], t_start: float, latency: Optional[float] = None) -> None:
    """The main loop: frames in, one window per push, poses out, until the input thread ends.

    A window's time budget is its hop of input (h / (30 Hz x pace)); with a `latency` target
    (seconds, mean frame-to-pose) it is at most what the target leaves after a frame's mean wait
    for its window, (h - 1) / 2 frames, so the governor lowers the steps to keep the latency too."""
    backlog: Deque[Tuple[ModelFrame, float]] = collections.deque()
    hop = recon.hop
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
            if item is END:
                ended = True
            else:
                backlog.append(item)
            try:
                item = frames.get_nowait()
            except queue.Empty:
                break
        while backlog:
            if duration is not None and time.monotonic() - t_start >= duration:
                stop.set()
            if stop.is_set():
                # Bounded shutdown: at most one more regular window, then the clip-end one. Looked
                # at before every window: a backlog taken in before the stop is cut too.
                if stop_limit is None:
                    stop_limit = recon.emitted + recon.window
                while backlog and recon.received + len(backlog) > stop_limit:
                    backlog.pop()
                    counters.unreconstructed += 1
                if not backlog:
                    break
            if backlog[0][0].flags & FLAG_INPUT_GAP and recon.received > recon.segment_start:
                # a clock gap: the segment before it ends here (its last window), the next starts afresh
                publisher.publish(recon.new_segment())
            n = min(len(backlog), recon.frames_usable())  # with catch_up: a backlog in one window
            n = next((k for k in range(1, n) if backlog[k][0].flags & FLAG_INPUT_GAP), n)  # one segment a push
            chunk = [backlog.popleft() for _ in range(n)]
            publisher.pending.extend(chunk)
            first = recon.emitted <= recon.segment_start  # this push runs the segment's first window
            t0 = time.monotonic()
            motion = recon.push(np.stack([f.features for f, _ in chunk]))
            window_s = time.monotonic() - t0
            publisher.publish(motion)
            if not len(motion):
                continue
            budget = window_budget(hop, counters.speed(), latency)
            with counters.lock:
                counters.windows += 1
                counters.window_s.append(window_s)
                counters.budget_s = budget
            waiting = len(backlog) + frames.qsize()
            # stopping: no new steps (a seam after the last window would have no pose to mark)
            new_steps = None if stop.is_set() else governor.observe(window_s, budget, waiting, hop, first=first)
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
