"""The insoles' INS as the live contact stage's root guide (`s2m run`).

Offline the INS guide (contact_ins.py) is made from the whole recording. Live, the stage gets each
window's poses as they are emitted and may wait for nothing, so `LiveIns` keeps each side's device
samples of the last 2 x `window_s` seconds (at most `MAX_SAMPLES` of them) as they arrive, and
before the stage takes a chunk of frames it makes the guide's rows for those frames from what it
holds up to the chunk's last frame:

- every `every_s` seconds of input the gait report and INS guide of the last `window_s` seconds of
  frames and their samples are made again (`track_from_series`, the offline code on the recent
  window); in between, the last one is used;
- a frame that guide covers (both feet within their ZUPT-bounded tracks, strides trusted) takes its
  step, at most at the guide's own weight there (eased at the edges of its covered runs); its last
  `EDGE_FRAMES` covered frames (the edge of its foot tracks) are left out;
- the frames after that (the stride still in the air, whose drift correction needs the next
  stance) take the network's own step scaled by the guide's speed against the network's over its
  last covered second, for at most `horizon_s`: the network sees a walker slow down before a turn
  or a stop at once, where carrying the guide's last steps on overshot the shared walks by 10-13 %
  and the network's unscaled steps fell short by 11-18 %; frames inside a hole of the guide's
  coverage keep the network's step;
- the weight ramps in over the guide's `ease_frames` at the start of each guided run and out over as
  many frames at the horizon, so the guided root never changes its position at once; the frames
  already emitted are never revised.

Each foot's own swing from its INS (`InsTrack.foot_rel`) needs the whole stride and is left out live:
the live guide moves the root only. A clock gap starts the guide afresh (`reset`): the samples before
it lie more than the gap before the next frames and are never taken with them.
"""
from __future__ import annotations

import collections
import threading
from typing import Deque, Dict, Optional, Tuple

import numpy as np

from firmware_bridge.features import FEATURES_PER_SIDE, SIDES
from firmware_bridge.gait_report import InsoleSeries
from firmware_bridge.samples import Sample

from .contact_ins import InsParams, InsTrack, track_from_series
from .errors import S2MError

EDGE_FRAMES = 3  # a guide's last covered frames, not used
GAIN_RANGE = (0.5, 3.0)  # the measured speed against the network's, as far as it is believed
MAX_SAMPLES = 16_000  # per side: 2 x 20 s at 100 Hz, twice over (timestamps spaced closer are not trusted)
# what the guide's code may raise on input it cannot make sense of: the frames then keep the
# network's steps (counted in `failures`), the session goes on
_GUIDE_ERRORS = (S2MError, ValueError, IndexError, FloatingPointError, ZeroDivisionError, np.linalg.LinAlgError)


def _smooth(x: float) -> float:
    return x * x * (3.0 - 2.0 * x)


class LiveIns:
    """Samples in (`add`, any thread), the guide's rows for each chunk of frames out (`extend`);
    `track` is the InsTrack a ContactStage reads, growing by each chunk's rows."""

    def __init__(self, window_s: float = 20.0, every_s: float = 1.0, horizon_s: float = 1.5,
                 params: Optional[InsParams] = None) -> None:
        if not (window_s > 4.0 and every_s > 0.0 and horizon_s >= 0.0):
            raise S2MError(f"live INS: window {window_s} s, every {every_s} s, horizon {horizon_s} s: give a "
                           "window over 4 s and a positive period")
        self.window_s, self.every_s, self.horizon_s = window_s, every_s, horizon_s
        self.params = params or InsParams()
        self._lock = threading.Lock()
        self._samples: Dict[str, Deque[Tuple[int, np.ndarray]]] = {
            s: collections.deque(maxlen=MAX_SAMPLES) for s in SIDES}
        # (session frame, t_s, features, the network's step (x, z))
        self._frames: Deque[Tuple[int, float, np.ndarray, np.ndarray]] = collections.deque()
        self._guide: Optional[Tuple[int, InsTrack]] = None  # (first session frame, guide) made last
        self._made_at: Optional[float] = None  # frame time it was made at
        self._last_covered: Optional[int] = None  # session frame
        self._run = 0  # frames of the current guided run
        self._gain = 1.0  # the guide's speed against the network's, over its last covered second
        self._root: Optional[np.ndarray] = None  # the network's root (x, z) of the last frame
        # the rows so far: views of buffers that double when full (appending stays O(1) per frame)
        self._step_buf = np.zeros((1024, 2))
        self._weight_buf = np.zeros(1024)
        self.track = InsTrack(step=self._step_buf[:0], weight=self._weight_buf[:0], distance_m=0.0, strides=0,
                              rejected=0, yaw_deg={}, agreement={})
        self.computations = 0
        self.failures = 0

    # ---- input side ---------------------------------------------------------------------------

    def add(self, sample: Sample) -> None:
        """One device sample, as the input thread takes it (in each side's time order)."""
        if sample.side not in self._samples:
            return
        with self._lock:
            q = self._samples[sample.side]
            q.append((int(sample.t_us), np.asarray(sample.features(), np.float64)))
            horizon = q[-1][0] - int(round(2.0 * self.window_s * 1e6))  # `_make` takes up to 1 s more than the frames
            while q and q[0][0] < horizon:
                q.popleft()

    def reset(self) -> None:
        """A clock gap: nothing before it is integrated with what comes after. The samples are kept:
        those after the gap have already arrived, and those before it lie more than the gap (at
        least 5 s) before the next frames, out of the span `_make` takes."""
        self._frames.clear()
        self._guide = self._made_at = self._last_covered = self._root = None
        self._run = 0
        self._gain = 1.0

    # ---- stage side ---------------------------------------------------------------------------

    def extend(self, start: int, t_s: np.ndarray, features: np.ndarray, root: Optional[np.ndarray] = None) -> None:
        """The guide's rows for session frames start .. start + n - 1 (times t_s [n], features [n, 50],
        the network's root [n, 3] where known), appended to `track`; frames must come in order, each
        chunk after the one before."""
        n = len(t_s)
        if start != len(self.track.weight):
            raise S2MError(f"live INS: frames from {start}, {len(self.track.weight)} expected")
        net = np.zeros((n, 2))
        if root is not None:
            xz = np.asarray(root, np.float64)[:, [0, 2]]
            before = self._root if self._root is not None else xz[:1]
            net = np.diff(np.concatenate([before, xz]), axis=0)
            self._root = xz[-1:]
        for k in range(n):
            self._frames.append((start + k, float(t_s[k]), np.asarray(features[k], np.float64), net[k]))
        while self._frames and self._frames[0][1] < self._frames[-1][1] - self.window_s:
            self._frames.popleft()
        if n and (self._made_at is None or float(t_s[-1]) - self._made_at >= self.every_s):
            self._make(float(t_s[-1]))
        step = np.zeros((n, 2))
        weight = np.zeros(n)
        ease = max(1, int(self.params.ease_frames))
        horizon = int(round(self.horizon_s * 30.0))
        for k in range(n):
            f = start + k
            covered = self._covered(f)
            after = f - self._last_covered if self._last_covered is not None else -1
            if covered is not None:
                s, cap = covered
            elif 0 < after <= horizon:
                # past the guide's end: the network's own step, at the speed the guide measured
                # against the network's over its last second; eased out at the horizon
                s, cap = self._gain * net[k], (horizon + 1 - after) / (ease + 1)
            else:
                self._run = 0
                continue
            self._run += 1
            step[k] = s
            weight[k] = _smooth(min(1.0, self._run / (ease + 1), cap))
        self._append(step, weight)
        tr = self.track
        if self._guide is not None:
            g = self._guide[1]
            tr.distance_m, tr.strides, tr.rejected = g.distance_m, g.strides, g.rejected
            tr.yaw_deg, tr.agreement = g.yaw_deg, g.agreement

    def _append(self, step: np.ndarray, weight: np.ndarray) -> None:
        n, k = len(self.track.weight), len(weight)
        if n + k > len(self._weight_buf):
            size = max(2 * len(self._weight_buf), n + k)
            self._step_buf = np.concatenate([self._step_buf[:n], np.zeros((size - n, 2))])
            self._weight_buf = np.concatenate([self._weight_buf[:n], np.zeros(size - n)])
        self._step_buf[n:n + k] = step
        self._weight_buf[n:n + k] = weight
        self.track.step = self._step_buf[:n + k]
        self.track.weight = self._weight_buf[:n + k]

    def _covered(self, frame: int) -> Optional[Tuple[np.ndarray, float]]:
        """The step the last guide gives `frame` and the guide's own weight there, if it covers it."""
        if self._guide is None or self._last_covered is None or frame > self._last_covered:
            return None
        first, g = self._guide
        i = frame - first
        if 0 <= i < len(g.weight) and g.weight[i] > 0.0:
            return g.step[i], float(g.weight[i])
        return None

    def _make(self, t_end: float) -> None:
        """The guide of the held samples (up to t_end) and frames."""
        self._made_at = t_end
        frames = list(self._frames)
        first = frames[0][0]
        ft = np.array([f[1] for f in frames])
        fx = np.stack([f[2] for f in frames])
        net = np.stack([f[3] for f in frames])
        # the samples of the frames' span (and a second before it), whenever they arrived
        lo, cut = int(round((ft[0] - 1.0) * 1e6)), int(round(t_end * 1e6))
        with self._lock:
            held = {s: [(t, x) for t, x in q if lo <= t <= cut] for s, q in self._samples.items()}
        series = {}
        for side, rows in held.items():
            if len(rows) < 2:
                return
            series[side] = InsoleSeries(side, np.array([r[0] for r in rows], np.float64) * 1e-6,
                                        np.stack([r[1] for r in rows]).reshape(-1, FEATURES_PER_SIDE))
        try:
            g = track_from_series(series, ft, fx, params=self.params)
        except S2MError:
            return  # no gait yet (standing, too short): the frames keep the network's steps
        except _GUIDE_ERRORS:
            self.failures += 1
            return
        self.computations += 1
        covered = np.nonzero(g.weight > 0.0)[0]
        # the guide's last frames stand at the edge of its foot tracks (the last ZUPT, a one-sided
        # smoothing window): their steps are left out
        covered = covered[covered <= covered[-1] - EDGE_FRAMES] if len(covered) else covered
        if not len(covered):
            return
        self._guide = (first, g)
        self._last_covered = first + int(covered[-1])
        recent = covered[covered > covered[-1] - 30]  # about a stride: its speed's swing averaged out
        measured = float(np.linalg.norm(g.step[recent], axis=1).sum())
        network = float(np.linalg.norm(net[recent], axis=1).sum())
        self._gain = min(max(measured / network, GAIN_RANGE[0]), GAIN_RANGE[1]) if network > 1e-6 else 1.0
