"""A gait report from the two insoles alone: events (`gait_events`) + foot-mounted INS (`foot_ins`).

Input: each side's real samples at the device rate (`series_from_recording` for an OpenGo export
or a session file read as a `Recording`, `series_from_samples` for a sample stream).

A step is one swing of one foot: toe-off -> initial contact. Its stride is that foot's
displacement from the stance before the swing to the stance after it (INS), and its stride
velocity = stride length / stride time, stride time = this IC - the same foot's previous IC (none
when that IC is not in the data or more than `max_stride_s` before: a start from standing).
Walking distance = the mean over both feet of the sum of their stride lengths (each foot
covers the whole path, from standing to standing). Walking time = the union of all swings of
both feet, pauses shorter than `max_pause_s` (double support) included; mean speed = walking
distance / walking time. Cadence: `gait_events.gait_timing`.

Gaps. Where a foot's samples stop for longer than the events' `max_gap_s` (lost samples; a clock
gap, when the device clock jumped or the insoles were silent), nothing is integrated across: a
swing, stride time, stride length or step of either foot that spans it is not measured (neither
in the distance nor in the walking time or cadence), and `duration_s` leaves such gaps out. The
INS's velocity is reset at every stance, so the strides after a gap are measured as usual.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional

import numpy as np

from .errors import BridgeError
from .features import ACC, FEATURES_PER_SIDE, FORCE, GYRO, SIDES, side_offset
from .foot_ins import FootTrack, foot_ins
from .gait_events import (
    MAX_STRIDE_S,
    EventConfig,
    GaitEvents,
    detect_events,
    gait_timing,
    gap_between,
    sample_gaps,
)
from .opengo import Recording
from .samples import Sample

MAX_PAUSE_S = 1.0


@dataclass
class InsoleSeries:
    """One side's real samples: times (s, the recording's own clock) and the 25 features."""

    side: str
    t_s: np.ndarray  # [n] float64
    features: np.ndarray  # [n, 25] float64 (acceleration in the IMU frame, g)


@dataclass
class Step:
    side: str
    initial_contact_s: float
    toe_off_s: float
    stride_length_m: Optional[float]
    stride_velocity_m_s: Optional[float]
    stride_time_s: Optional[float]
    heading_change_deg: Optional[float]

    @property
    def swing_s(self) -> float:
        return self.initial_contact_s - self.toe_off_s


@dataclass
class GaitReport:
    events: GaitEvents
    tracks: Dict[str, FootTrack]
    steps: List[Step]
    timing: Dict[str, Optional[float]]
    walking_distance_m: float
    walking_time_s: float
    mean_speed_m_s: Optional[float]
    duration_s: float
    foot_distance_m: Dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict:
        """The report as JSON-ready values (no NaN: unknown values are None)."""
        return {
            "steps": [{"side": s.side, "initial_contact_s": _num(s.initial_contact_s, 4),
                       "toe_off_s": _num(s.toe_off_s, 4), "stride_length_m": _num(s.stride_length_m, 4),
                       "stride_velocity_m_s": _num(s.stride_velocity_m_s, 4)} for s in self.steps],
            "walking_distance_m": _num(self.walking_distance_m, 3),
            "mean_speed_m_s": _num(self.mean_speed_m_s, 3),
            "cadence_strides_per_min": _num(self.timing.get("cadence_strides_per_min"), 2),
        }


def _num(x: Optional[float], digits: int) -> Optional[float]:
    if x is None or not math.isfinite(float(x)):
        return None
    return round(float(x), digits)


# ---- input --------------------------------------------------------------------------------------

def series_from_recording(recording: Recording) -> Dict[str, InsoleSeries]:
    """Each side's real rows (`valid`) of a Recording."""
    out = {}
    for col, side in enumerate(SIDES):
        rows = recording.valid[:, col]
        off = side_offset(side)
        out[side] = InsoleSeries(side, np.asarray(recording.t_s[rows], np.float64),
                                 np.asarray(recording.raw[rows, off:off + FEATURES_PER_SIDE], np.float64))
    return out


def series_from_samples(samples: Iterable[Sample]) -> Dict[str, InsoleSeries]:
    """Each side's samples in time order (a repeated time keeps its first sample)."""
    by_side: Dict[str, list] = {s: [] for s in SIDES}
    for sample in samples:
        if sample.side in by_side:
            by_side[sample.side].append((sample.t_us, sample.features()))
    out = {}
    for side, rows in by_side.items():
        t = np.array([r[0] for r in rows], np.int64)
        x = np.array([r[1] for r in rows], np.float64).reshape(-1, FEATURES_PER_SIDE)
        order = np.argsort(t, kind="stable")
        t, x = t[order], x[order]
        keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
        out[side] = InsoleSeries(side, t[keep] * 1e-6, x[keep])
    return out


def _checked(series: Dict[str, InsoleSeries]) -> Dict[str, InsoleSeries]:
    out = {}
    for side in SIDES:
        s = series.get(side)
        if s is None or len(s.t_s) < 2:
            raise BridgeError(f"the {'left' if side == 'L' else 'right'} insole has fewer than two samples: a gait "
                              "report needs both insoles recorded")
        finite = np.all(np.isfinite(s.features), axis=1) & np.isfinite(s.t_s)
        s = InsoleSeries(side, s.t_s[finite], s.features[finite])
        if len(s.t_s) < 2 or np.any(np.diff(s.t_s) <= 0):
            raise BridgeError(f"insole {side}: sample times must increase (and two or more samples be finite)")
        out[side] = s
    return out


# ---- the report ---------------------------------------------------------------------------------

def _walking_time(events: GaitEvents, max_pause_s: float) -> float:
    swings = []
    for foot in events.feet.values():
        for i in range(1, len(foot.start_s)):
            if foot.end_is_to[i - 1] and foot.start_is_ic[i] and not gap_between(events, foot.end_s[i - 1],
                                                                                   foot.start_s[i]):
                swings.append((foot.end_s[i - 1], foot.start_s[i]))
    if not swings:
        return 0.0
    swings.sort()
    total, (lo, hi) = 0.0, swings[0]
    for a, b in swings[1:]:
        if a - hi <= max_pause_s:
            hi = max(hi, b)
        else:
            total += hi - lo
            lo, hi = a, b
    return total + hi - lo


def analyse(series: Dict[str, InsoleSeries], config: Optional[EventConfig] = None,
            max_stride_s: float = MAX_STRIDE_S, max_pause_s: float = MAX_PAUSE_S) -> GaitReport:
    """Events, both feet's tracks, the steps and the summary."""
    series = _checked(series)
    events = detect_events({s: (series[s].t_s, series[s].features[:, FORCE]) for s in SIDES}, config)
    tracks: Dict[str, FootTrack] = {}
    steps: List[Step] = []
    distance: Dict[str, float] = {}
    for side in SIDES:
        x, foot = series[side].features, events.feet[side]
        track = foot_ins(side, series[side].t_s, x[:, ACC], x[:, GYRO], foot.start_s, foot.end_s)
        tracks[side] = track
        zupt_of = {int(st): j for j, st in enumerate(track.zupt_stance)}
        lengths = track.stride_length_m
        # a stride whose swing spans a gap of either foot's samples was not measured: the INS
        # integrated the gap's time
        t_zupt = track.t_s[track.zupt] if len(track.zupt) else np.zeros((0, 2))
        measured = np.array([not gap_between(events, t_zupt[j, 1], t_zupt[j + 1, 0]) for j in range(len(lengths))],
                            bool)
        distance[side] = float(lengths[measured].sum())
        for i in range(1, len(foot.start_s)):
            if not (foot.end_is_to[i - 1] and foot.start_is_ic[i]):
                continue
            ic, to = float(foot.start_s[i]), float(foot.end_s[i - 1])
            if gap_between(events, to, ic):
                continue  # a swing not seen whole: no step
            j0, j1 = zupt_of.get(i - 1), zupt_of.get(i)
            length = heading = None
            if j0 is not None and j1 == j0 + 1 and measured[j0]:
                length, heading = float(lengths[j0]), float(track.heading_change_deg[j0])
            stride_time = None
            if (foot.start_is_ic[i - 1] and ic - foot.start_s[i - 1] <= max_stride_s
                    and not gap_between(events, float(foot.start_s[i - 1]), ic)):
                stride_time = ic - float(foot.start_s[i - 1])
            velocity = length / stride_time if length is not None and stride_time else None
            steps.append(Step(side, ic, to, length, velocity, stride_time, heading))
    steps.sort(key=lambda s: s.initial_contact_s)
    walking_time = _walking_time(events, max_pause_s)
    walking_distance = float(np.mean([distance[s] for s in SIDES]))
    t_all = np.unique(np.concatenate([series[s].t_s for s in SIDES]))
    covered = float(np.diff(t_all).sum() - np.diff(sample_gaps(t_all, events.config.max_gap_s), axis=1).sum())
    return GaitReport(
        events=events, tracks=tracks, steps=steps, timing=gait_timing(events, max_stride_s),
        walking_distance_m=walking_distance, walking_time_s=walking_time,
        mean_speed_m_s=walking_distance / walking_time if walking_time > 0 else None,
        duration_s=covered, foot_distance_m=distance,
    )


def analyse_recording(recording: Recording, config: Optional[EventConfig] = None) -> GaitReport:
    """`analyse` on an OpenGo export / session file read by `read_opengo`."""
    return analyse(series_from_recording(recording), config)
