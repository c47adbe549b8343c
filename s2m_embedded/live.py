"""A live session's reconstruction: its sampler steps can be lowered while it runs.

Falling behind. A window of W frames is due every hop h frames (W/2 unless `s2m run --hop`): the
budget per window is h / (30 Hz x the input's pace), 1.67 s for W = 100, h = 50 live (the pace,
source seconds per wall second, is measured on the samples' clock: an accelerated simulation has
less time). When the last windows took more than 90% of that budget (their mean), or more than
two hops of frames wait and that backlog grows, twice in a row (or one window took over 1.5
budgets), `StepGovernor` says to lower the sampler steps for the next windows to about 70% of
the budget (never below its minimum; never raised again in the session). `AdaptiveReconstructor`
then starts a new Reconstructor with the fewer steps: it is first run on the last W frames
already published (its output there is discarded, only its root is aligned to the published
one), so the inpainting chain restarts one window back (never before the current segment's first
frame: after a clock gap, `new_segment`, nothing reaches back across it). With a hop below W/2
a window due while more frames wait emits them all (up to W/2, `catch_up`, sequence.py "Catching
up"), so a slow window is paid for once rather than by a backlog. The governor still judges each
window against its hop's budget (the latency the hop promises), so it lowers the steps, and at the
minimum steps reports that the latency grows, whenever windows take more than that budget, even
while catching up keeps the backlog from growing. No frame is ever skipped.

A latency target (`s2m run --latency SECONDS`, the mean frame-to-pose latency of status.py): a
frame waits on average (h - 1) / 2 frames for its window, then the window's computation, so
`choose_setting` picks the hop and steps from the seconds a window takes on this machine
(`measure_window_s`, a few windows at two step counts at start-up); while running, the window
budget is also capped at what the target leaves after that wait (live_session.window_budget),
so the governor lowers the steps when the machine gets slower.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .model import Model
from .sequence import FPS, Motion, Reconstructor

F32 = np.float32
BEHIND_FRACTION = 0.9  # a window taking more of its budget than this is "behind"
TARGET_FRACTION = 0.7  # steps are lowered to use about this much of the budget
STRIKES = 2  # consecutive behind windows before acting
WAY_OVER_BUDGETS = 1.5  # a single window this many budgets long is acted on at once
COOLDOWN_WINDOWS = 2  # windows ignored after a change (the new reconstructor's first ones)
SMOOTHING_WINDOWS = 4  # decisions look at the mean of this many recent windows


class AdaptiveReconstructor:
    """A Reconstructor whose sampler steps can be lowered between windows (module docstring).

    Frame indices are the session's: push() returns poses with `start` = their first session frame.
    """

    def __init__(self, model: Model, *, steps: Optional[int], sampler: str, w: float, seed: int,
                 vertical_th: bool, hop: Optional[int] = None, catch_up: bool = False, seam: int = 0) -> None:
        self.model = model
        self._options: Dict[str, Any] = {"sampler": sampler, "w": w, "seed": seed, "vertical_th": vertical_th,
                                         "hop": hop, "catch_up": catch_up, "seam": seam}
        self._rec = Reconstructor(model, steps=steps, **self._options)
        self._base = 0  # session frame of the current reconstructor's frame 0
        self._skip_until = 0  # session frames below this were published by an earlier reconstructor
        self._offset = np.zeros(3, F32)  # root alignment of the current reconstructor
        self._last_root = np.zeros(3, F32)
        self._history = np.empty((0, 50), F32)  # frames the next reconstructor may need, from _history_start
        self._history_start = 0
        self._segment = 0  # session frame where the current segment began
        self.received = 0
        self.emitted = 0
        self.changes: List[Tuple[int, int, int]] = []  # (session frame, old steps, new steps)
        self._caught_up = 0  # caught-up windows of the reconstructors before the current one

    @property
    def steps(self) -> int:
        return self._rec.steps

    @property
    def window(self) -> int:
        return self.model.window

    @property
    def hop(self) -> int:
        return self._rec.hop

    @property
    def seam(self) -> int:
        return self._rec.seam

    @property
    def catch_up(self) -> bool:
        return self._rec.catch_up

    @property
    def caught_up(self) -> int:
        """Windows of the session that emitted more than a hop of frames to catch up."""
        return self._caught_up + self._rec.caught_up

    @property
    def segment_start(self) -> int:
        """Session frame where the current segment began (0, or the first frame after a clock gap)."""
        return self._segment

    def frames_needed(self) -> int:
        """Frames still to push before the next window runs."""
        return self._rec.frames_needed()

    def frames_usable(self) -> int:
        """The most frames the next window takes (more than frames_needed() only with catch_up)."""
        return self._rec.frames_usable()

    def new_segment(self) -> Motion:
        """A clock gap before the next frame: the segment so far is finished (its poses returned)
        and the next starts afresh (sequence.py, "Segments")."""
        m = self._adopt(self._rec.new_segment())
        self._segment = self.received
        self._offset = np.zeros(3, F32)  # the new segment's root starts at the origin, as a clip's does
        self._last_root = np.zeros(3, F32)
        self._history = self._history[self._segment - self._history_start:]
        self._history_start = self._segment
        return m

    def push(self, frames: np.ndarray) -> Motion:
        frames = np.asarray(frames, F32).reshape(-1, 50)
        self._history = np.concatenate([self._history, frames])
        self.received += len(frames)
        return self._adopt(self._rec.push(frames))

    def flush(self) -> Motion:
        """End of the session; needs at least one window of frames."""
        return self._adopt(self._rec.flush())

    def set_steps(self, steps: int) -> Motion:
        """Continue with `steps`; returns poses the new reconstructor finished beyond the published ones
        while it re-ran the frames since one window back."""
        old = self.steps
        self._caught_up += self._rec.caught_up
        old_rec = self._rec
        self._rec = Reconstructor(self.model, steps=steps, **self._options)
        W = self.window
        E = self.emitted
        self._base = max(self._segment, E - W)
        self._skip_until = E
        self.changes.append((E, old, self.steps))
        frames = self._history[self._base - self._history_start:]
        self._history = self._history[: self._base - self._history_start]  # push() appends them again
        self.received = self._base
        parts = []
        first = min(len(frames), W if E > self._segment else len(frames))
        parts.append(self.push(frames[:first]))  # the priming window (all published already)
        if self.emitted == E:  # it repeated published frames only: its next seam continues from them
            self._rec.continue_seam_from(old_rec)
        for lo in range(first, len(frames), self.hop):
            parts.append(self.push(frames[lo: lo + self.hop]))
        return _join(parts, self.emitted)

    def _adopt(self, m: Motion) -> Motion:
        start = self._base + m.start
        if start < self._skip_until:
            k = self._skip_until - start
            if k <= len(m):
                # root of frame skip_until - 1: the published one against this reconstructor's own
                self._offset = (self._last_root - m.root[k - 1]).astype(F32)
            m = m.frames(min(k, len(m)))
            start = self._skip_until
        m = m.shifted(self._offset, start=start)
        if len(m):
            self.emitted = start + len(m)
            self._last_root = m.root[-1].copy()
        keep_from = max(self._history_start, self._segment, self.emitted - self.window)
        self._history = self._history[keep_from - self._history_start:]
        self._history_start = keep_from
        return m


def _join(parts: List[Motion], emitted: int) -> Motion:
    parts = [p for p in parts if len(p)]
    if parts:
        joined = Motion.concat(parts)
        joined.start = parts[0].start
        return joined
    return Motion.empty(emitted)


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

    def observe(self, window_s: float, budget_s: float, backlog_frames: int, hop: int,
                first: bool = False) -> Optional[int]:
        """After a window: the new step count, or None to keep the current one. A segment's `first`
        window is not judged: it predicts all its W frames (a later one only those it emits) and
        passes all of them through the contact stage, so it takes longer than any window after it
        (at the authors' size 0.54 s against 0.16 s), and acting on it lowered the steps of a whole
        session for a cost paid once."""
        if first:
            return None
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


# ---- a latency target: hop and steps from a measurement at start-up ------------------------------

@dataclass(frozen=True)
class Setting:
    """The hop and steps chosen for a latency target, with what they are expected to give."""

    hop: int
    steps: int
    window_s: float  # expected time of one window at these steps
    mean_latency_s: float  # expected frame-to-pose latency: (hop - 1) / 2 frames of wait + window_s
    max_latency_s: float  # (hop - 1) frames + window_s
    met: bool  # both the target and keeping up (window_s <= TARGET_FRACTION of the hop's time)


def measure_window_s(model: Model, steps: Sequence[int], repeats: int = 2) -> Dict[int, float]:
    """Seconds one live (inpainted) window takes at each step count on this machine: the best of
    `repeats` windows, after one untimed window (which also pays the first-use costs)."""
    W = model.window
    n = model.normalizer
    rng = np.random.default_rng(0)
    frames = (n.insoles_mean + n.insoles_std * rng.standard_normal((W + repeats, 50))).astype(F32)
    out = {}
    for s in steps:
        rec = Reconstructor(model, steps=s, hop=1)
        rec.push(frames[:W])
        best = float("inf")
        for k in range(repeats):
            t0 = time.perf_counter()
            rec.push(frames[W + k: W + k + 1])
            best = min(best, time.perf_counter() - t0)
        out[int(s)] = best
    return out


def window_time_model(measured: Dict[int, float]) -> Callable[[int], float]:
    """steps -> seconds per window, a + b x steps through the measured points (their least squares)."""
    s = np.array(sorted(measured), float)
    t = np.array([measured[int(k)] for k in s])
    if len(s) == 1:
        per_step, fixed = t[0] / s[0], 0.0
    else:
        per_step, fixed = np.polyfit(s, t, 1)
        per_step = max(float(per_step), 1e-6)
        fixed = max(float(fixed), 0.0)
    return lambda steps: fixed + per_step * steps


def choose_setting(window_s: Callable[[int], float], latency_s: float, W: int, max_steps: int, min_steps: int,
                   hop: Optional[int] = None, steps: Optional[int] = None) -> Setting:
    """The hop and steps for a mean frame-to-pose `latency_s`, given the seconds a window takes at
    each step count: the most steps (up to max_steps, at least min_steps) for which a hop of
    1..W/2 both meets the target and keeps up with the input (a window in at most TARGET_FRACTION
    of its hop's time, the governor's own margin), and of the hops that do, the middle one (as far
    from falling behind as from missing the target). A given `hop` or `steps` is kept as it is.
    When nothing meets the target: the fewest steps and the hop of the lowest latency that keeps up
    (W/2 if none does), `met` False."""
    half = W // 2
    hops = [hop] if hop is not None else list(range(1, half + 1))
    step_range = [steps] if steps is not None else list(range(max(1, max_steps), max(1, min(min_steps, max_steps)) - 1,
                                                               -1))

    def setting(h: int, s: int, met: bool) -> Setting:
        ws = window_s(s)
        return Setting(h, s, ws, (h - 1) / (2 * FPS) + ws, (h - 1) / FPS + ws, met)

    for s in step_range:
        ws = window_s(s)
        ok = [h for h in hops if ws <= TARGET_FRACTION * h / FPS and (h - 1) / (2 * FPS) + ws <= latency_s]
        if ok:
            return setting(ok[len(ok) // 2], s, True)
    s = step_range[-1]
    ws = window_s(s)
    keeping_up = [h for h in hops if ws <= TARGET_FRACTION * h / FPS]
    return setting(keeping_up[0] if keeping_up else hops[-1], s, False)
