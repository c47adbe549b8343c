"""Gait events from insole pressure at the device rate: initial contact (IC), toe-off (TO), timing.

Input: per foot, the total force column (N) at the device's own sample times (100 Hz for OpenGo;
never the 30 Hz frames, which would quantise every event to 33 ms).

Standing load. W = the time-mean of the two insoles' summed total force over the span where both
report. Over whole steps the mean vertical ground force equals body weight (the body neither
rises nor sinks on average), walking or standing, so W is the subject's own standing load read
from the recording itself, with the insoles' own calibration; every threshold below is a
fraction of it. The shared OpenGo walks of one subject give W = 829 N and 815 N.

Per foot:
1. Gaps. Lost samples are bridged by linear interpolation when shorter than `max_gap_s`; a longer
   gap (lost samples, a clock gap) splits the series into runs: no event is placed across it, and
   nothing that spans it (a swing, a stride, a step of either foot) is measured (`FootEvents.gaps`).
2. Contact state, a Schmitt trigger: stance begins where f > on_frac * W and lasts until
   f < off_frac * W (on 15 %, off 3 % of W). A light touch in swing (a toe scuffing the floor, a
   heel brushing it: the recordings have 30-70 N blips) never reaches the on level; swing noise
   (0-12 N in the recordings) never reaches the off level while the foot is loaded.
3. Short phases. A swing shorter than `min_swing_s` joins its two stances (an unloading
   wobble while standing); then a stance shorter than `min_stance_s` is dropped (a brief
   partial contact above the on level).
4. Event times, sub-sample: IC = the last upward crossing of event_frac * W before the stance
   was triggered, TO = the last downward crossing of to_frac * W before the swing was
   triggered, each linearly interpolated between the two samples around the crossing:
   t = t_k + (L - f_k) / (f_{k+1} - f_k) * (t_{k+1} - t_k). event_frac = 5 % of W (~40 N here):
   above the swing noise, and low enough to sit near the true instant on the steep rising edge
   (2 kN/s and more at heel strike). to_frac = 7 % of W: after the steep unloading of push-off
   the insole's force tails off for 40-60 ms (about 100 N down to 0 on the shared walks, the toe
   cells still pressed); the vendor's own step events (the exports' `steps` columns) put toe-off
   at the start of that tail, a geometric toe-off (the synthetic clips) lies near its end. 7 % of
   W sits between: measured +24 ms against the vendor on the shared walks, -17 ms against the
   synthetic truth; initial contact agrees with the vendor within 3 ms (median) and lies +14 ms after
   the synthetic truth (the synthetic load ramps in softly).

Timing (`gait_timing`), per foot k: stride = IC_k -> IC_{k+1} (only strides up to
`max_stride_s`: longer ones contain a pause), stance = IC_k -> TO inside the stride, swing =
TO -> IC_{k+1}; double support = the part of a stride where both feet are in stance; step = an IC
to the next IC of the other foot. Cadence = 60 / mean stride time (strides per minute; steps
per minute is twice that).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from .errors import BridgeError
from .features import SIDES

ON_FRAC = 0.15
OFF_FRAC = 0.03
EVENT_FRAC = 0.05
TO_FRAC = 0.07
MIN_STANCE_S = 0.10
MIN_SWING_S = 0.10
MAX_GAP_S = 0.2
MAX_STRIDE_S = 2.5


@dataclass(frozen=True)
class EventConfig:
    """Thresholds of the event detector (fractions of the standing load W; see the module docstring)."""

    on_frac: float = ON_FRAC
    off_frac: float = OFF_FRAC
    event_frac: float = EVENT_FRAC
    to_frac: float = TO_FRAC
    min_stance_s: float = MIN_STANCE_S
    min_swing_s: float = MIN_SWING_S
    max_gap_s: float = MAX_GAP_S

    def checked(self) -> EventConfig:
        for name in ("on_frac", "off_frac", "event_frac", "to_frac", "min_stance_s", "min_swing_s", "max_gap_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise BridgeError(f"gait event setting {name}={value!r} must be a number >= 0")
        if not (self.off_frac < self.event_frac < self.on_frac and self.off_frac < self.to_frac < self.on_frac):
            raise BridgeError(f"gait event levels must satisfy off_frac < event_frac, to_frac < on_frac, got "
                              f"{self.off_frac}, {self.event_frac}, {self.to_frac}, {self.on_frac}")
        return self


@dataclass
class FootEvents:
    """One foot's stances. Stance i runs start_s[i] .. end_s[i]; a flag says whether that end is a
    real event (IC / TO) or the edge of the data (recording start/end, a long gap)."""

    side: str
    t_s: np.ndarray  # [n] float64 the foot's sample times
    force: np.ndarray  # [n] float64 N, gaps bridged (NaN inside long gaps)
    start_s: np.ndarray  # [S] stance starts
    end_s: np.ndarray  # [S] stance ends
    start_is_ic: np.ndarray  # [S] bool
    end_is_to: np.ndarray  # [S] bool
    # [G, 2] (last sample before, first after) of each gap longer than max_gap_s between real samples
    gaps: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def gap_between(self, a: float, b: float) -> bool:
        """Whether a gap of this foot's samples lies (partly) between times a and b."""
        g = self.gaps
        return bool(np.any((g[:, 0] < b) & (g[:, 1] > a)))

    @property
    def initial_contact_s(self) -> np.ndarray:
        return self.start_s[self.start_is_ic]

    @property
    def toe_off_s(self) -> np.ndarray:
        return self.end_s[self.end_is_to]

    def in_stance(self, t: np.ndarray) -> np.ndarray:
        """[len(t)] bool: t inside one of the stances."""
        t = np.asarray(t, np.float64)
        i = np.searchsorted(self.start_s, t, side="right") - 1
        ok = i >= 0
        out = np.zeros(t.shape, bool)
        out[ok] = t[ok] <= self.end_s[i[ok]]
        return out


@dataclass
class GaitEvents:
    """Both feet's events and the standing load they were measured against."""

    standing_load_n: float
    feet: Dict[str, FootEvents] = field(default_factory=dict)
    config: EventConfig = field(default_factory=EventConfig)


def standing_load(t_left: np.ndarray, f_left: np.ndarray, t_right: np.ndarray, f_right: np.ndarray) -> float:
    """W (N): time-mean of left + right total force over the span both sides cover."""
    lo = max(_first_finite_time(t_left, f_left), _first_finite_time(t_right, f_right))
    hi = min(_last_finite_time(t_left, f_left), _last_finite_time(t_right, f_right))
    if not hi > lo:
        raise BridgeError("the two insoles' force columns do not overlap in time: a gait report needs both "
                          "insoles recorded together")
    total = 0.0
    for t, f in ((t_left, f_left), (t_right, f_right)):
        ok = np.isfinite(f)
        grid_t, grid_f = t[ok], f[ok]
        inside = (grid_t >= lo) & (grid_t <= hi)
        total += float(_trapezoid(grid_f[inside], grid_t[inside]) / (hi - lo)) if inside.sum() > 1 else 0.0
    if not total > 0:
        raise BridgeError("the insoles' total force is zero throughout: nobody stood on them")
    return total


def _trapezoid(y: np.ndarray, x: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


def _first_finite_time(t: np.ndarray, f: np.ndarray) -> float:
    ok = np.nonzero(np.isfinite(f))[0]
    return float(t[ok[0]]) if len(ok) else np.inf


def _last_finite_time(t: np.ndarray, f: np.ndarray) -> float:
    ok = np.nonzero(np.isfinite(f))[0]
    return float(t[ok[-1]]) if len(ok) else -np.inf


def _bridge_gaps(t: np.ndarray, f: np.ndarray, max_gap_s: float) -> Tuple[np.ndarray, np.ndarray]:
    """Interpolated force and a run id per sample (-1 = inside a long gap)."""
    ok = np.isfinite(f)
    if ok.sum() < 2:
        raise BridgeError("an insole has fewer than two samples with a total force: nothing to detect")
    tk, fk = t[ok], f[ok]
    out = np.interp(t, tk, fk)
    # a run breaks where consecutive real samples are more than max_gap_s apart
    breaks = np.diff(tk) > max_gap_s
    run_of_real = np.concatenate([[0], np.cumsum(breaks)])
    idx = np.searchsorted(tk, t, side="right") - 1  # last real sample at or before t
    idx_c = np.clip(idx, 0, len(tk) - 1)
    nxt = np.clip(idx + 1, 0, len(tk) - 1)
    run = run_of_real[idx_c].copy()
    in_long_gap = (~ok) & ((idx < 0) | (idx + 1 >= len(tk)) | (run_of_real[nxt] != run_of_real[idx_c]))
    run[in_long_gap] = -1
    out[in_long_gap] = np.nan
    return out, run


def _crossing_time(t: np.ndarray, f: np.ndarray, k: np.ndarray, level: float) -> np.ndarray:
    """Times where f crosses `level` between samples k and k + 1 (linear interpolation)."""
    df = f[k + 1] - f[k]
    frac = np.where(df != 0, (level - f[k]) / np.where(df != 0, df, 1.0), 0.5)
    return t[k] + np.clip(frac, 0.0, 1.0) * (t[k + 1] - t[k])


def _event_times(t: np.ndarray, f: np.ndarray, crossings: np.ndarray, triggers: np.ndarray,
                 level: float) -> np.ndarray:
    """For each trigger sample, the time of the last level crossing before it (the trigger's own
    time where the run begins past the level)."""
    j = np.searchsorted(crossings, triggers, side="left") - 1
    out = t[triggers].astype(np.float64)
    ok = j >= 0
    if ok.any():
        out[ok] = _crossing_time(t, f, crossings[j[ok]], level)
    return out


def _run_stances(t: np.ndarray, f: np.ndarray, load: float,
                 cfg: EventConfig) -> List[Tuple[float, float, bool, bool]]:
    """Stances of one gap-free run: (start, end, start is an IC, end is a TO)."""
    n = len(t)
    on, off, level = cfg.on_frac * load, cfg.off_frac * load, cfg.event_frac * load
    level_to = cfg.to_frac * load
    decisive = (f > on) | (f < off)
    if not decisive.any():
        return []
    last = np.maximum.accumulate(np.where(decisive, np.arange(n), -1))
    last[last < 0] = int(np.argmax(decisive))  # before the first decision: that decision
    state = f[last] > on  # [n] Schmitt trigger output
    change = np.nonzero(state[1:] != state[:-1])[0] + 1  # first sample of each new state
    # Phase boundaries: indices where stance starts (rising) / ends (falling).
    rises = change[state[change]]
    falls = change[~state[change]]
    # Event times on the event level, searched back from each trigger.
    below = f < level
    up = np.nonzero(below[:-1] & ~below[1:])[0]  # level crossed upwards between k and k+1
    below_to = f < level_to
    down = np.nonzero(~below_to[:-1] & below_to[1:])[0]
    ic = _event_times(t, f, up, rises, level)
    to = _event_times(t, f, down, falls, level_to)
    # Assemble stances in time order.
    stances: List[List] = []
    starts = sorted([(float(x), True) for x in ic])
    ends = sorted([(float(x), True) for x in to])
    if state[0]:
        starts.insert(0, (float(t[0]), False))
    if state[-1]:
        ends.append((float(t[-1]), False))
    for (s, s_ic), (e, e_to) in zip(starts, ends):
        stances.append([s, max(e, s), s_ic, e_to])
    # A swing too short joins its neighbours; then a stance too short goes.
    merged: List[List] = []
    for st in stances:
        if merged and st[0] - merged[-1][1] < cfg.min_swing_s:
            merged[-1][1], merged[-1][3] = st[1], st[3]
        else:
            merged.append(st)
    kept = [st for st in merged if st[1] - st[0] >= cfg.min_stance_s or not (st[2] and st[3])]
    return [(s, e, bool(a), bool(b)) for s, e, a, b in kept]


def detect_foot(side: str, t_s: np.ndarray, force: np.ndarray, load: float,
                config: Optional[EventConfig] = None) -> FootEvents:
    """One foot's stances and events from its total force (N) at its sample times (s)."""
    cfg = (config or EventConfig()).checked()
    t = np.asarray(t_s, np.float64)
    f = np.asarray(force, np.float64)
    if t.ndim != 1 or f.shape != t.shape:
        raise BridgeError(f"insole {side}: time and force must be equal-length 1-D arrays, got {t.shape}, {f.shape}")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise BridgeError(f"insole {side}: sample times must increase")
    if not (np.isfinite(load) and load > 0):
        raise BridgeError(f"standing load {load!r} N must be a positive number")
    bridged, run = _bridge_gaps(t, f, cfg.max_gap_s)
    stances: List[Tuple[float, float, bool, bool]] = []
    for r in np.unique(run[run >= 0]):
        rows = np.nonzero(run == r)[0]
        if len(rows) >= 2:
            stances += _run_stances(t[rows], bridged[rows], load, cfg)
    arr = np.array(stances, np.float64).reshape(-1, 4)
    return FootEvents(side=side, t_s=t, force=bridged, start_s=arr[:, 0], end_s=arr[:, 1],
                      start_is_ic=arr[:, 2].astype(bool), end_is_to=arr[:, 3].astype(bool),
                      gaps=sample_gaps(t[np.isfinite(f)], cfg.max_gap_s))


def sample_gaps(t: np.ndarray, max_gap_s: float) -> np.ndarray:
    """[G, 2] (before, after) of the steps between consecutive sample times `t` longer than max_gap_s."""
    t = np.asarray(t, np.float64)
    k = np.nonzero(np.diff(t) > max_gap_s)[0]
    return np.stack([t[k], t[k + 1]], axis=1) if len(k) else np.zeros((0, 2))


def gap_between(events: GaitEvents, a: float, b: float) -> bool:
    """Whether either foot's samples have a gap between times a and b (nothing spanning it is measured)."""
    return any(foot.gap_between(a, b) for foot in events.feet.values())


def detect_events(series: Dict[str, Tuple[np.ndarray, np.ndarray]], config: Optional[EventConfig] = None,
                  load: Optional[float] = None) -> GaitEvents:
    """Both feet: series[side] = (t_s [n], total force [n] N). W from the data unless `load` is given."""
    cfg = (config or EventConfig()).checked()
    missing = [s for s in SIDES if s not in series]
    if missing:
        raise BridgeError(f"gait events need both insoles; missing {', '.join(missing)}")
    if load is None:
        (tl, fl), (tr, fr) = (series[s] for s in SIDES)
        load = standing_load(np.asarray(tl, np.float64), np.asarray(fl, np.float64),
                             np.asarray(tr, np.float64), np.asarray(fr, np.float64))
    feet = {s: detect_foot(s, series[s][0], series[s][1], load, cfg) for s in SIDES}
    return GaitEvents(standing_load_n=float(load), feet=feet, config=cfg)


# ---- timing ----------------------------------------------------------------------------------------

@dataclass
class Stride:
    """One stride of one foot: IC -> TO -> next IC (seconds)."""

    side: str
    ic_s: float
    to_s: float
    next_ic_s: float
    double_support_s: float

    @property
    def duration_s(self) -> float:
        return self.next_ic_s - self.ic_s

    @property
    def stance_s(self) -> float:
        return self.to_s - self.ic_s

    @property
    def swing_s(self) -> float:
        return self.next_ic_s - self.to_s


def _overlap(a0: np.ndarray, a1: np.ndarray, lo: float, hi: float) -> float:
    """Total length of the intervals [a0, a1] inside [lo, hi]."""
    return float(np.clip(np.minimum(a1, hi) - np.maximum(a0, lo), 0.0, None).sum())


def strides(events: GaitEvents, max_stride_s: float = MAX_STRIDE_S) -> List[Stride]:
    """Complete strides of both feet (IC, its TO, the next IC within max_stride_s), in time order."""
    out: List[Stride] = []
    for side in SIDES:
        foot, other = events.feet[side], events.feet[SIDES[1 - SIDES.index(side)]]
        for i in range(len(foot.start_s) - 1):
            if not (foot.start_is_ic[i] and foot.end_is_to[i] and foot.start_is_ic[i + 1]):
                continue
            ic, to, nxt = foot.start_s[i], foot.end_s[i], foot.start_s[i + 1]
            if nxt - ic > max_stride_s or gap_between(events, ic, nxt):
                continue
            # both in stance = this foot's stance part of the stride intersected with the other's stances
            ds = _overlap(other.start_s, other.end_s, ic, to)
            out.append(Stride(side, float(ic), float(to), float(nxt), ds))
    out.sort(key=lambda s: s.ic_s)
    return out


def step_times(events: GaitEvents, max_stride_s: float = MAX_STRIDE_S) -> np.ndarray:
    """[K] seconds from each IC to the next IC when that one is the other foot's (within half a stride)."""
    ics = [(t, s) for s in SIDES for t in events.feet[s].initial_contact_s]
    ics.sort()
    out = [b[0] - a[0] for a, b in zip(ics[:-1], ics[1:])
           if a[1] != b[1] and b[0] - a[0] <= max_stride_s / 2 and not gap_between(events, a[0], b[0])]
    return np.asarray(out, np.float64)


def gait_timing(events: GaitEvents, max_stride_s: float = MAX_STRIDE_S) -> Dict[str, Optional[float]]:
    """Means over complete strides (seconds, fractions of the stride); None where there is none."""
    st = strides(events, max_stride_s)
    steps = step_times(events, max_stride_s)

    def mean(values: List[float]) -> Optional[float]:
        return float(np.mean(values)) if len(values) else None

    stride_s = mean([s.duration_s for s in st])
    return {
        "strides": float(len(st)),
        "stride_s": stride_s,
        "stance_s": mean([s.stance_s for s in st]),
        "swing_s": mean([s.swing_s for s in st]),
        "stance_fraction": mean([s.stance_s / s.duration_s for s in st]),
        "swing_fraction": mean([s.swing_s / s.duration_s for s in st]),
        "double_support_fraction": mean([s.double_support_s / s.duration_s for s in st]),
        "step_s": float(np.mean(steps)) if len(steps) else None,
        "cadence_strides_per_min": 60.0 / stride_s if stride_s else None,
        "cadence_steps_per_min": 120.0 / stride_s if stride_s else None,
    }
