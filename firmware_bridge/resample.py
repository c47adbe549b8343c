"""Device-rate insole samples -> model-rate (30 Hz) feature frames, on one clock for both sides.

Clock. Both insoles' `Sample.t_us` are read as ONE time base (the OpenGo export's time column; a
serial source must deliver host- or device-synchronised timestamps). Frame k sits at
`t0 + k / rate`, where t0 is the earliest sample time of either side; frames run while
`t <= t_end`, the latest sample time of either side. Times are integer microseconds, frame times
float64 microseconds, so the batch and streaming paths compute the same numbers bit for bit.

Method, per side and per frame time T (a = the side's last sample at or before T, b = its first
sample at or after T, gap = t_b - t_a):
- T is a sample time                   -> that sample, VALID;
- a and b, gap <= max_gap_s            -> linear interpolation a + w (b - a), w = (T - t_a) / gap;
                                          VALID when b follows a (sequence step 1), else FILLED;
- before the side's first sample       -> b held backwards, FILLED, if t_b - t0 <= max_gap_s;
- after the side's last sample         -> a held forwards, FILLED, if t_end - t_a <= max_gap_s;
- anything longer                      -> MISSING: NaN features, and a `Gap` is reported.
Interpolation runs in float64 and is rounded once to float32.

Segments. The clock is trusted only within limits: when no sample of either side comes for longer
than max_clock_gap_s (a clock jump, or the device silent), the frames end at the last sample before
the gap and a new segment starts at the first sample after it, with its own t0 (frame times go on
on the source clock, skipping the gap). Nothing is made for the time in between, so a jump of any
size costs no memory; the first frame of each later segment carries `gap` (pose flag
FLAG_INPUT_GAP). Within a segment the rules above apply, edges included.

Streaming (`FrameAssembler`) emits a frame as soon as both sides are decided at its time. A side
that is silent is decided MISSING once the other side's newest sample is more than max_gap_s
past the silent side's last one, so the assembler assumes samples of the two sides arrive in
roughly time order (skew well under max_gap_s). Samples not newer than their side's previous one
(duplicates, reordering) and samples with non-finite values are dropped and counted.
"""
from __future__ import annotations

import bisect
import enum
from dataclasses import dataclass
from typing import Dict, Iterable, List, NamedTuple, Optional, Tuple, Union

import numpy as np

from .errors import BridgeError
from .features import FEATURES, FEATURES_PER_SIDE, SIDES, side_offset
from .samples import Sample

SEQ_MODULO = 1 << 16  # the device's sequence counter is 16-bit


class Flag(enum.IntEnum):
    """How one side's features in a frame were obtained."""

    VALID = 0  # interpolated between two consecutive device samples (or exactly one)
    FILLED = 1  # across a short gap (lost samples), or held at a recording's edge
    MISSING = 2  # no data within max_gap_s: features are NaN


# Pose flags from the input (bits of the ring records' and the pose files' `flags`): the frame
# had a side interpolated across lost samples, or a silent side's last features held.
FLAG_INPUT_FILLED = 1
FLAG_INPUT_HELD = 2
# The first frame after a clock gap: the frames before it belong to an earlier segment (bits 3-8 are
# the contact stage's, bit 2 the sampler's step change).
FLAG_INPUT_GAP = 1 << 9

MAX_CLOCK_GAP_S = 5.0  # no sample of either side for longer: the frames skip the gap (module docstring)


class Gap(NamedTuple):
    """One side without samples for longer than max_gap_s, between two times in seconds."""

    side: str
    start_s: float
    end_s: float


@dataclass
class Frame:
    """One model-rate frame: 50 raw features (left then right) and one flag per side."""

    t_s: float
    features: np.ndarray  # [50] float32
    flags: Tuple[Flag, Flag]  # (left, right)
    gap: bool = False  # the first frame of a segment after a clock gap


class Resampled(NamedTuple):
    """A whole resampled sequence: what the batch function returns."""

    t_s: np.ndarray  # [F] float64, seconds
    features: np.ndarray  # [F, 50] float32
    flags: np.ndarray  # [F, 2] uint8 Flag values, (left, right)
    gaps: List[Gap]
    breaks: Tuple[int, ...] = ()  # frames that start a segment after a clock gap


@dataclass(frozen=True)
class SideSeries:
    """One side's samples as arrays, strictly increasing in time."""

    t_us: np.ndarray  # [N] int64
    seq: np.ndarray  # [N] int64, the device sequence number
    values: np.ndarray  # [N, 25] float32, one side's features

    @staticmethod
    def empty() -> SideSeries:
        return SideSeries(np.zeros(0, np.int64), np.zeros(0, np.int64),
                          np.zeros((0, FEATURES_PER_SIDE), np.float32))


def check_rate(rate: float, max_gap_s: float, max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> None:
    """Refuse a non-positive output rate, a negative gap tolerance or a non-positive clock gap limit."""
    if not (np.isfinite(rate) and rate > 0):
        raise BridgeError(f"resampling rate {rate!r} Hz is not a positive number: pass e.g. rate=30.0")
    if not (np.isfinite(max_gap_s) and max_gap_s >= 0):
        raise BridgeError(f"max_gap_s {max_gap_s!r} is not a non-negative number: pass e.g. max_gap_s=0.2")
    if not (np.isfinite(max_clock_gap_s) and max_clock_gap_s > 0):
        raise BridgeError(f"max_clock_gap_s {max_clock_gap_s!r} is not a positive number of seconds: "
                          f"pass e.g. max_clock_gap_s={MAX_CLOCK_GAP_S:g}")


def frame_time_us(t0_us: int, k: Union[float, np.ndarray], rate: float) -> Union[float, np.ndarray]:
    """Time of frame k (float64 µs; k may be an int array). (k * 1e6) / rate is exact whenever the
    true time is a whole number of µs, so a frame that should land on a sample does."""
    return t0_us + (k * 1e6) / rate


def frame_times_us(t0_us: int, t_end_us: int, rate: float) -> np.ndarray:
    """Frame times t0 + k/rate (float64 µs) for every k with t <= t_end."""
    count = int(np.floor((t_end_us - t0_us) * rate / 1e6)) + 2  # one spare, cut below
    times = frame_time_us(t0_us, np.arange(count, dtype=np.float64), rate)
    return times[times <= t_end_us]


def is_next_seq(seq_a: int, seq_b: int) -> bool:
    """True when b is the sample right after a on the device (16-bit wrap)."""
    return (int(seq_b) - int(seq_a)) % SEQ_MODULO == 1


def _resample_side(series: SideSeries, times: np.ndarray, t0_us: int, t_end_us: int,
                   max_gap_us: int) -> Tuple[np.ndarray, np.ndarray]:
    """One side at the frame times: ([F, 25] float32, [F] uint8 flags). Vectorised `_decide`."""
    n_frames = len(times)
    out = np.full((n_frames, FEATURES_PER_SIDE), np.nan, np.float32)
    flags = np.full(n_frames, Flag.MISSING, np.uint8)
    t = series.t_us
    if len(t) == 0 or n_frames == 0:
        return out, flags
    t_f = t.astype(np.float64)
    after = np.searchsorted(t_f, times, side="left")  # index of b, first sample >= T
    upto = np.searchsorted(t_f, times, side="right") - 1  # index of a, last sample <= T
    has_a = upto >= 0
    has_b = after < len(t)
    exact = has_a & has_b & (upto == after)
    between = has_a & has_b & ~exact
    before_first = ~has_a & has_b
    after_last = has_a & ~has_b

    a_idx = np.clip(upto, 0, len(t) - 1)
    b_idx = np.clip(after, 0, len(t) - 1)
    gap = t[b_idx] - t[a_idx]

    out[exact] = series.values[a_idx[exact]]
    flags[exact] = Flag.VALID

    inside = between & (gap <= max_gap_us)
    if np.any(inside):
        ia, ib = a_idx[inside], b_idx[inside]
        va = series.values[ia].astype(np.float64)  # [K, 25]
        vb = series.values[ib].astype(np.float64)
        w = (times[inside] - t_f[ia]) / (t_f[ib] - t_f[ia])  # [K]
        out[inside] = (va + w[:, None] * (vb - va)).astype(np.float32)
        consecutive = (series.seq[ib] - series.seq[ia]) % SEQ_MODULO == 1
        flags[inside] = np.where(consecutive, Flag.VALID, Flag.FILLED)

    lead = before_first & (t[b_idx] - t0_us <= max_gap_us)
    out[lead] = series.values[b_idx[lead]]
    flags[lead] = Flag.FILLED

    tail = after_last & (t_end_us - t[a_idx] <= max_gap_us)
    out[tail] = series.values[a_idx[tail]]
    flags[tail] = Flag.FILLED
    return out, flags


def _side_gaps(side: str, t: np.ndarray, t0_us: int, t_end_us: int, max_gap_us: int) -> List[Gap]:
    """Every stretch longer than max_gap_us without a sample of this side, edges included."""
    if len(t) == 0:
        return [Gap(side, t0_us / 1e6, t_end_us / 1e6)]
    edges = np.concatenate([[t0_us], t, [t_end_us]]).astype(np.int64)
    long = np.nonzero(np.diff(edges) > max_gap_us)[0]
    return [Gap(side, int(edges[i]) / 1e6, int(edges[i + 1]) / 1e6) for i in long]


def sort_gaps(gaps: Iterable[Gap]) -> List[Gap]:
    """Gaps in the order the streaming assembler closes them: by end, then start, then side."""
    return sorted(gaps, key=lambda g: (g.end_s, g.start_s, SIDES.index(g.side)))


def _segment_bounds(left: SideSeries, right: SideSeries, max_clock_gap_us: int) -> List[Tuple[int, int]]:
    """(first, last) sample time of each segment: runs of samples of either side without a longer gap."""
    t = np.unique(np.concatenate([left.t_us, right.t_us]).astype(np.int64))
    if len(t) == 0:
        return []
    cut = np.nonzero(np.diff(t) > max_clock_gap_us)[0]
    firsts = np.concatenate([[0], cut + 1])
    lasts = np.concatenate([cut, [len(t) - 1]])
    return [(int(t[a]), int(t[b])) for a, b in zip(firsts, lasts)]


def _segment_of(series: SideSeries, t0_us: int, t_end_us: int) -> SideSeries:
    lo = int(np.searchsorted(series.t_us, t0_us, side="left"))
    hi = int(np.searchsorted(series.t_us, t_end_us, side="right"))
    return SideSeries(series.t_us[lo:hi], series.seq[lo:hi], series.values[lo:hi])


def resample_series(left: SideSeries, right: SideSeries, rate: float = 30.0,
                    max_gap_s: float = 0.2, max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> Resampled:
    """Batch resampling of both sides onto one `rate` Hz clock per segment (see the module docstring)."""
    check_rate(rate, max_gap_s, max_clock_gap_s)
    bounds = _segment_bounds(left, right, int(round(max_clock_gap_s * 1e6)))
    if not bounds:
        return Resampled(np.zeros(0), np.zeros((0, FEATURES), np.float32), np.zeros((0, 2), np.uint8), [])
    parts = [_resample_segment(_segment_of(left, t0, t1), _segment_of(right, t0, t1), t0, t1, rate, max_gap_s)
             for t0, t1 in bounds]
    if len(parts) == 1:
        return parts[0]
    starts = np.cumsum([0] + [len(p.t_s) for p in parts[:-1]])
    return Resampled(np.concatenate([p.t_s for p in parts]), np.concatenate([p.features for p in parts]),
                     np.concatenate([p.flags for p in parts]), sort_gaps(g for p in parts for g in p.gaps),
                     tuple(int(k) for k in starts[1:]))


def _resample_segment(left: SideSeries, right: SideSeries, t0_us: int, t_end_us: int, rate: float,
                      max_gap_s: float) -> Resampled:
    max_gap_us = int(round(max_gap_s * 1e6))
    times = frame_times_us(t0_us, t_end_us, rate)
    features = np.empty((len(times), FEATURES), np.float32)
    flags = np.empty((len(times), 2), np.uint8)
    gaps: List[Gap] = []
    for col, (side, series) in enumerate(zip(SIDES, (left, right))):
        off = side_offset(side)
        features[:, off:off + FEATURES_PER_SIDE], flags[:, col] = _resample_side(
            series, times, t0_us, t_end_us, max_gap_us)
        gaps += _side_gaps(side, series.t_us, t0_us, t_end_us, max_gap_us)
    return Resampled(times / 1e6, features, flags, sort_gaps(gaps))


def accept_sample(t_us: int, features: np.ndarray, last_t_us: Optional[int]) -> bool:
    """The assembler's admission rule: newer than the side's previous sample, finite values."""
    if last_t_us is not None and t_us <= last_t_us:
        return False
    return bool(np.all(np.isfinite(features)))


def series_from_samples(samples: Iterable[Sample]) -> Dict[str, SideSeries]:
    """Split samples per side with the assembler's admission rule."""
    t: Dict[str, List[int]] = {s: [] for s in SIDES}
    seq: Dict[str, List[int]] = {s: [] for s in SIDES}
    values: Dict[str, List[np.ndarray]] = {s: [] for s in SIDES}
    for sample in samples:
        if sample.side not in SIDES:
            raise BridgeError(f"sample side {sample.side!r} is neither 'L' nor 'R': fix the sample source")
        last = t[sample.side][-1] if t[sample.side] else None
        features = sample.features()
        if accept_sample(int(sample.t_us), features, last):
            t[sample.side].append(int(sample.t_us))
            seq[sample.side].append(int(sample.seq))
            values[sample.side].append(features)
    out = {}
    for side in SIDES:
        if not t[side]:
            out[side] = SideSeries.empty()
            continue
        out[side] = SideSeries(np.asarray(t[side], np.int64), np.asarray(seq[side], np.int64),
                               np.stack(values[side]).astype(np.float32))
    return out


def resample_samples(samples: Iterable[Sample], rate: float = 30.0, max_gap_s: float = 0.2,
                     max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> Resampled:
    """Batch version of `FrameAssembler` over an iterable of samples (same frames, same gaps)."""
    per_side = series_from_samples(samples)
    return resample_series(per_side["L"], per_side["R"], rate, max_gap_s, max_clock_gap_s)


class _SideHistory:
    """The recent samples of one side that pending frames may still interpolate between."""

    def __init__(self) -> None:
        self.t_us: List[int] = []
        self.seq: List[int] = []
        self.values: List[np.ndarray] = []  # each [25] float32
        self.last_t_us: Optional[int] = None

    def append(self, t_us: int, seq: int, features: np.ndarray) -> None:
        self.t_us.append(t_us)
        self.seq.append(seq)
        self.values.append(features)
        self.last_t_us = t_us

    def restart(self) -> None:
        """A new segment: no frame of it may use these samples (last_t_us still refuses older ones)."""
        self.t_us, self.seq, self.values = [], [], []

    def prune_before(self, time_us: float) -> None:
        """Forget samples that no frame at or after `time_us` can need (keep the last one before)."""
        keep_from = max(0, bisect.bisect_right(self.t_us, time_us) - 1)
        if keep_from:
            del self.t_us[:keep_from], self.seq[:keep_from], self.values[:keep_from]


class FrameAssembler:
    """Streaming resampler: push device samples of both sides, get `rate` Hz frames.

    Gives exactly the frames of `resample_samples` over the same samples (module docstring).
    """

    def __init__(self, rate: float = 30.0, max_gap_s: float = 0.2, max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> None:
        check_rate(rate, max_gap_s, max_clock_gap_s)
        self.rate = float(rate)
        self.max_gap_s = float(max_gap_s)
        self.max_clock_gap_s = float(max_clock_gap_s)
        self._max_gap_us = int(round(max_gap_s * 1e6))
        self._max_clock_gap_us = int(round(max_clock_gap_s * 1e6))
        self._sides = {side: _SideHistory() for side in SIDES}
        self._t0_us: Optional[int] = None
        self._clock_us: Optional[int] = None  # newest sample time of either side
        self._next_frame = 0
        self._gaps: List[Gap] = []
        self._finished = False
        self._gap_next = False  # the next frame starts a segment after a clock gap
        self.dropped = 0  # samples refused: duplicates, reordered, non-finite
        self.clock_gaps: List[Tuple[float, float]] = []  # (last sample before, first after) in s

    @property
    def gaps(self) -> List[Gap]:
        """Long gaps closed so far (all of them after `flush`)."""
        return sort_gaps(self._gaps)

    def push(self, sample: Sample) -> List[Frame]:
        """Add one sample; return the frames it completes (possibly none)."""
        if self._finished:
            raise BridgeError("FrameAssembler.push after flush: create a new assembler for a new stream")
        if sample.side not in SIDES:
            raise BridgeError(f"sample side {sample.side!r} is neither 'L' nor 'R': fix the sample source")
        history = self._sides[sample.side]
        t = int(sample.t_us)
        features = sample.features()
        if not accept_sample(t, features, history.last_t_us):
            self.dropped += 1
            return []
        frames: List[Frame] = []
        if self._clock_us is not None and t - self._clock_us > self._max_clock_gap_us:
            frames = self._end_segment()
            self.clock_gaps.append((self._clock_us / 1e6, t / 1e6))
            for h in self._sides.values():
                h.restart()
            self._t0_us, self._clock_us, self._next_frame, self._gap_next = None, None, 0, True
        if self._t0_us is None:
            self._t0_us = t
        previous = history.t_us[-1] if history.t_us else self._t0_us
        if t - previous > self._max_gap_us:
            self._gaps.append(Gap(sample.side, previous / 1e6, t / 1e6))
        history.append(t, int(sample.seq), features)
        self._clock_us = t if self._clock_us is None else max(self._clock_us, t)
        return frames + self._emit(final=False)

    def flush(self) -> List[Frame]:
        """End of stream: decide the remaining frames up to the newest sample."""
        if self._finished:
            return []
        frames = self._end_segment() if self._t0_us is not None else []
        self._finished = True
        return frames

    def _end_segment(self) -> List[Frame]:
        """The current segment's remaining frames, and its gaps at the end."""
        frames = self._emit(final=True)
        for side, history in self._sides.items():
            last = history.t_us[-1] if history.t_us else None
            if last is None:
                self._gaps.append(Gap(side, self._t0_us / 1e6, self._clock_us / 1e6))
            elif self._clock_us - last > self._max_gap_us:
                self._gaps.append(Gap(side, last / 1e6, self._clock_us / 1e6))
        return frames

    def _emit(self, final: bool) -> List[Frame]:
        frames: List[Frame] = []
        while True:
            time_us = frame_time_us(self._t0_us, float(self._next_frame), self.rate)
            if time_us > self._clock_us:
                break
            decided = [self._decide(self._sides[side], time_us, final) for side in SIDES]
            if any(d is None for d in decided):
                break
            features = np.concatenate([values for values, _ in decided])
            frames.append(Frame(time_us / 1e6, features, (decided[0][1], decided[1][1]), self._gap_next))
            self._gap_next = False
            self._next_frame += 1
            for history in self._sides.values():
                history.prune_before(time_us)
        return frames

    def _decide(self, h: _SideHistory, time_us: float, final: bool) -> Optional[Tuple[np.ndarray, Flag]]:
        """One side at one frame time, or None when later samples could still change it."""
        missing = (np.full(FEATURES_PER_SIDE, np.nan, np.float32), Flag.MISSING)
        # A sample of this side may still come at the newest time (the other side went first),
        # so silence decides MISSING only for frames strictly before the newest sample.
        settled = final or time_us < self._clock_us
        if not h.t_us:
            if final or (settled and self._clock_us - self._t0_us > self._max_gap_us):
                return missing
            return None
        after = bisect.bisect_left(h.t_us, time_us)  # b, first sample >= T
        upto = bisect.bisect_right(h.t_us, time_us) - 1  # a, last sample <= T
        if after < len(h.t_us):
            if upto == after:
                return h.values[after], Flag.VALID
            if upto < 0:
                if h.t_us[after] - self._t0_us > self._max_gap_us:
                    return missing
                return h.values[after], Flag.FILLED
            t_a, t_b = h.t_us[upto], h.t_us[after]
            if t_b - t_a > self._max_gap_us:
                return missing
            va = h.values[upto].astype(np.float64)
            vb = h.values[after].astype(np.float64)
            w = (time_us - float(t_a)) / (float(t_b) - float(t_a))
            value = (va + w * (vb - va)).astype(np.float32)
            flag = Flag.VALID if is_next_seq(h.seq[upto], h.seq[after]) else Flag.FILLED
            return value, flag
        # T is past this side's newest sample: wait, unless the silence is already too long
        waited = self._clock_us - h.t_us[upto]
        if settled and waited > self._max_gap_us:
            return missing
        if final:
            return h.values[upto], Flag.FILLED
        return None
