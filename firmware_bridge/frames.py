"""Insole samples -> the model's 30 Hz frames: world frame, resampling, gap filling.

`FramePipeline` is the streaming form: IMU frame -> world frame (imu_frame.WorldFrameStream) ->
30 Hz resampling (resample.FrameAssembler) -> `GapFiller`, which makes the frames the model
accepts (it refuses NaN) and flags the ones that were filled. `s2m run` pushes samples through it
as they arrive; a recorded session replays through the same pipeline in its arrival order, so
a replay sees the live frames (`stream_frames`). That matters: when the two insoles' samples
arrive skewed (two ports), the streaming orientation calibration and the resampler's decisions
after a long silence depend on the arrival order, so only the arrival order reproduces the live
frames exactly. `fill_gaps` is the batch form over a whole resampled sequence.

A clock gap (no sample of either side for longer than max_clock_gap_s, MAX_CLOCK_GAP_S by default)
is not filled: the resampler starts a new segment after it (resample.py) and its first frame's pose
carries FLAG_INPUT_GAP, so no pose is made for the time in between, whatever the timestamps say.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .features import FEATURES, FEATURES_PER_SIDE, SIDES, side_offset
from .imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN, WorldFrameStream
from .resample import (
    FLAG_INPUT_FILLED,
    FLAG_INPUT_GAP,
    FLAG_INPUT_HELD,
    MAX_CLOCK_GAP_S,
    Flag,
    FrameAssembler,
    Resampled,
)
from .samples import Sample

FRAME_RATE = 30.0
MAX_GAP_S = 0.2  # resampling: a side silent for longer is MISSING (see resample.py)


class ModelFrame(NamedTuple):
    """One frame for the model: time (source clock, s), 50 features (world frame), pose flags."""

    t_s: float
    features: np.ndarray  # [50] float32
    flags: int  # FLAG_INPUT_FILLED | FLAG_INPUT_HELD | FLAG_INPUT_GAP


class GapFiller:
    """Resampled frames -> frames the model accepts (it refuses NaN), one out for every one in.

    A side that is MISSING (silent for longer than max_gap_s) gets its last real features held,
    and the pose is flagged FLAG_INPUT_HELD. Before a side's first real frame there is nothing to
    hold yet (an insole switched on late): those leading frames wait, and when its first real
    frame comes they are released with it held backwards, flagged FLAG_INPUT_HELD too. So every
    frame gets a pose; live, only the start waits for the late insole. Frames still waiting at
    `flush()` (a side that never sent anything) or beyond MAX_WAITING are dropped and counted.
    A FILLED side (interpolated across lost samples) only sets FLAG_INPUT_FILLED.
    """

    MAX_WAITING = 30 * 60  # frames kept for a side that has not started: a minute at 30 Hz

    def __init__(self) -> None:
        self._last: List[Optional[np.ndarray]] = [None, None]
        self._first: List[Optional[np.ndarray]] = [None, None]  # each side's first real features
        self._waiting: List[Tuple[float, np.ndarray, int, List[int]]] = []  # (t, features, flags, sides to fill)
        self.dropped = 0  # frames without a side that never had a real frame
        self.held = 0  # frames with a side held (forwards or, at the start, backwards)

    def push(self, t_s: float, features: np.ndarray, flags: Sequence[int], gap: bool = False) -> List[ModelFrame]:
        """One resampled frame (`gap`: the first after a clock gap) -> the model frames it releases."""
        out = np.array(features, np.float32)  # [50]
        pose_flags = FLAG_INPUT_GAP if gap else 0
        unknown: List[int] = []
        for column, side in enumerate(SIDES):
            block = _block(side)
            if int(flags[column]) == Flag.MISSING or not np.isfinite(out[block]).all():
                if self._last[column] is None:
                    unknown.append(column)
                    continue
                out[block] = self._last[column]
                pose_flags |= FLAG_INPUT_HELD
            else:
                self._last[column] = out[block].copy()
                if self._first[column] is None:
                    self._first[column] = self._last[column]
                if int(flags[column]) == Flag.FILLED:
                    pose_flags |= FLAG_INPUT_FILLED
        if unknown:
            self._waiting.append((float(t_s), out, pose_flags, unknown))
            if len(self._waiting) > self.MAX_WAITING:
                self._waiting.pop(0)
                self.dropped += 1
            return []
        released = self._release()
        self.held += bool(pose_flags & FLAG_INPUT_HELD)
        return released + [ModelFrame(float(t_s), out, pose_flags)]

    def flush(self) -> List[ModelFrame]:
        """End of the stream: frames still waiting for a side that never sent are dropped."""
        self.dropped += len(self._waiting)
        self._waiting = []
        return []

    def _release(self) -> List[ModelFrame]:
        out: List[ModelFrame] = []
        for t, features, pose_flags, unknown in self._waiting:
            for column in unknown:
                features[_block(SIDES[column])] = self._first[column]
            self.held += 1
            out.append(ModelFrame(t, features, pose_flags | FLAG_INPUT_HELD))
        self._waiting = []
        return out


def _block(side: str) -> slice:
    return slice(side_offset(side), side_offset(side) + FEATURES_PER_SIDE)


@dataclass
class FrameTable:
    """A whole sequence of model frames (the batch form of a list of ModelFrame)."""

    t_s: np.ndarray  # [F] float64
    features: np.ndarray  # [F, 50] float32
    flags: np.ndarray  # [F] uint32
    dropped: int = 0
    held: int = 0

    def __len__(self) -> int:
        return len(self.t_s)


def fill_gaps(resampled: Resampled) -> FrameTable:
    """GapFiller over a whole resampled sequence (batch-resampled exports)."""
    filler = GapFiller()
    breaks = set(resampled.breaks)
    frames = [f for k, (t, x, fl) in enumerate(zip(resampled.t_s, resampled.features, resampled.flags))
              for f in filler.push(t, x, fl, k in breaks)]
    return frame_table(frames + filler.flush(), filler)


def stream_frames(samples: Iterable[Sample], gain: float = DEFAULT_GAIN,
                  calibration_s: float = DEFAULT_CALIBRATION_S, max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> FrameTable:
    """Model frames of samples in arrival order (a recording's): what FramePipeline gave live.

    The samples are consumed as they come (an iterator streams a file through), and the frames
    are kept as arrays only, about 210 bytes per 30 Hz frame."""
    pipeline = FramePipeline(gain, calibration_s, max_clock_gap_s)
    table = _TableBuilder()
    for s in samples:
        table.extend(pipeline.push(s))
    table.extend(pipeline.flush())
    return table.done(pipeline.filler)


class _TableBuilder:
    """Frames appended into growing arrays (no per-frame Python objects kept)."""

    def __init__(self) -> None:
        self.n = 0
        self.t = np.zeros(1024)
        self.features = np.zeros((1024, FEATURES), np.float32)
        self.flags = np.zeros(1024, np.uint32)

    def extend(self, frames: Sequence[ModelFrame]) -> None:
        for f in frames:
            if self.n == len(self.t):
                grow = len(self.t)
                self.t = np.concatenate([self.t, np.zeros(grow)])
                self.features = np.concatenate([self.features, np.zeros((grow, FEATURES), np.float32)])
                self.flags = np.concatenate([self.flags, np.zeros(grow, np.uint32)])
            self.t[self.n], self.features[self.n], self.flags[self.n] = f.t_s, f.features, f.flags
            self.n += 1

    def done(self, filler: GapFiller) -> FrameTable:
        n = self.n
        return FrameTable(self.t[:n].copy(), self.features[:n].copy(), self.flags[:n].copy(), filler.dropped,
                          filler.held)


def frame_table(frames: Sequence[ModelFrame], filler: GapFiller) -> FrameTable:
    if not frames:
        return FrameTable(np.zeros(0), np.zeros((0, FEATURES), np.float32), np.zeros(0, np.uint32),
                          filler.dropped, filler.held)
    return FrameTable(np.array([f.t_s for f in frames]), np.stack([f.features for f in frames]),
                      np.array([f.flags for f in frames], np.uint32), filler.dropped, filler.held)


class FramePipeline:
    """Live samples (IMU frame) -> model frames: world frame, 30 Hz resampling, gap filling."""

    def __init__(self, gain: float = DEFAULT_GAIN, calibration_s: float = DEFAULT_CALIBRATION_S,
                 max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> None:
        self.world = WorldFrameStream(gain=gain, calibration_s=calibration_s)
        self.assembler = FrameAssembler(rate=FRAME_RATE, max_gap_s=MAX_GAP_S, max_clock_gap_s=max_clock_gap_s)
        self.filler = GapFiller()

    def push(self, sample: Sample) -> List[ModelFrame]:
        out: List[ModelFrame] = []
        for converted in self.world.push(sample):
            out += self._frames(self.assembler.push(converted))
        return out

    def flush(self) -> List[ModelFrame]:
        """End of the stream: the samples still held for calibration, then the last frames."""
        out: List[ModelFrame] = []
        for converted in self.world.flush():
            out += self._frames(self.assembler.push(converted))
        return out + self._frames(self.assembler.flush()) + self.filler.flush()

    def _frames(self, frames: list) -> List[ModelFrame]:
        return [m for f in frames for m in self.filler.push(f.t_s, f.features, f.flags, f.gap)]
