"""A live session's reconstruction: its sampler steps can be lowered while it runs.

Falling behind. A window of W frames is due every hop = W/2 frames: the budget per window is
hop / (30 Hz x the input's pace), 1.67 s for W = 100 live (the pace, source seconds per wall
second, is measured on the samples' clock: an accelerated simulation has less time). When the
last windows took more than 90% of that budget (their mean), or more than two hops of frames wait
and that backlog grows, twice in a row (or one window took over 1.5 budgets), `StepGovernor`
says to lower the sampler steps for the next windows to about 70% of the budget (never below its
minimum; never raised again in the session). `AdaptiveReconstructor` then starts a new
Reconstructor with the fewer steps: it is first run on the last W frames already published (its
output there is discarded, only its root is aligned to the published one), so the inpainting
chain restarts one window back. At the minimum steps the governor only reports that the latency
grows; no frame is ever skipped.
"""
from __future__ import annotations

import collections
from typing import Any, Deque, Dict, List, Optional, Tuple

import numpy as np

from .model import Model
from .sequence import Motion, Reconstructor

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
            m = m.frames(min(k, len(m)))
            start = self._skip_until
        m = m.shifted(self._offset, start=start)
        if len(m):
            self.emitted = start + len(m)
            self._last_root = m.root[-1].copy()
        keep_from = max(self._history_start, self.emitted - self.window)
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
