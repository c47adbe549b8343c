"""The insoles' own foot-mounted inertial navigation, as a guide for the contact stage's root.

The network's legs stride too little: on real walks its root covers well under the distance the
insoles' own gait report measures (firmware_bridge.gait_report: per-foot INS with zero-velocity
updates at each stance). Where the device-rate samples are at hand (an OpenGo export, a session
file, a synthetic clip's sample stream), `ins_track` turns both feet's INS tracks into a per-frame
horizontal step of the body in the motion's own frame, and the contact stage (`ContactStage(ins=)`)
moves its guide root by that step instead of the network's: new foot anchors are placed where the
guide root puts the foot, so each stance's planted foot lands where the measured stride put it, the
root follows the planted feet, and the path's turns are the INS's heading changes.

- the body's step: the mean of both feet's INS displacement over the frame (each foot covers the
  whole path, from standing to standing), positions interpolated at the frame times.
- the frame: each foot's track is turned about the vertical onto the motion's frame by the
  least-squares turn from the INS's world acceleration to the frame's world-frame acceleration of
  the same foot (the model's input; both gravity-free), over a `yaw_window_s` window (the
  orientation filter's and the INS's headings both drift slowly), so it holds in any frame the
  frames are in: an OpenGo export's calibrated heading or a synthetic clip's own.
- reliability, per stride (ZUPT to ZUPT of one foot): rejected when its floor length exceeds
  `max_stride_m`, its speed (length over the time between the two ZUPT intervals) `max_speed_m_s`,
  its velocity error at the next ZUPT (the residual the drift correction removes) `max_residual_m_s`,
  or when a gap of either foot's samples lies within it. A foot whose INS acceleration agrees with
  the frames' less than `min_agreement` (normalised correlation) is not used at all. Frames before
  a foot's first and after its last ZUPT are not covered.
- blending: a frame where both feet are covered has weight 1, else 0, and the weight ramps over
  `ease_frames` frames; the guide root moves by weight x INS step + (1 - weight) x the network's step,
  so switching between them changes the velocity, never the position.

- each foot against the body (`foot_rel`, `foot_oscillation`): each foot's INS path less the mean of
  both, with its drift (a random walk of stride errors) taken out by a centred moving average over
  `oscillation_s`; and its height above its stances (`foot_height`). The stage swings an unlocked
  foot by these where both feet are trusted (`foot_weight`).

`ContactStage` stays causal given the per-frame steps: offline they come from the whole recording
(`ins_track`); live, from the strides seen so far (live_ins.py), and where there are none the stage
falls back to the network's step.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import numpy as np

from firmware_bridge.errors import BridgeError
from firmware_bridge.features import ACC, FEATURES_PER_SIDE, SIDES
from firmware_bridge.gait_events import gap_between
from firmware_bridge.gait_report import GaitReport, InsoleSeries, analyse

from .errors import S2MError


@dataclass(frozen=True)
class InsParams:
    """When a stride of the INS is trusted, and how its frame is found."""

    max_stride_m: float = 2.6  # floor length of one foot's stride (the fast shared walk: up to 2.04)
    max_speed_m_s: float = 3.5  # stride length over the time between its ZUPT intervals
    max_residual_m_s: float = 1.5  # velocity error at the next ZUPT (shared walks: up to 1.09)
    min_agreement: float = 0.8  # INS vs frame world acceleration, normalised correlation (shared walks: 0.9996)
    yaw_window_s: float = 10.0
    ease_frames: int = 4
    smooth_s: float = 0.7  # the body's step: the feet's mean step averaged over about one step (Hann window)
    oscillation_s: float = 2.0  # each foot against the body: its drift taken out over about two strides


@dataclass
class InsTrack:
    """The INS's horizontal step of the body per model frame, in the motion's frame."""

    step: np.ndarray  # [F, 2] (x, z) m per frame: the step into frame f from frame f - 1
    weight: np.ndarray  # [F] 0..1, eased: how much of the step the guide root takes from the INS
    distance_m: float  # the insoles' walking distance (gait report)
    strides: int  # strides of both feet
    rejected: int  # of those, not trusted
    yaw_deg: Dict[str, float]  # each foot's median turn onto the motion's frame
    agreement: Dict[str, float]  # each foot's acceleration agreement with the frames
    # each foot's own INS path, for its swing (contact.py): where it is against the body (x, z), m,
    # without the drift of either foot's path (`foot_oscillation`)
    foot_rel: Optional[np.ndarray] = None  # [F, 2, 2] L then R
    foot_height: Optional[np.ndarray] = None  # [F, 2] m above the floor level of its stances, >= 0
    foot_weight: Optional[np.ndarray] = None  # [F, 2] 0..1, eased coverage of each foot alone

    def __len__(self) -> int:
        return len(self.step)

    @property
    def coverage(self) -> float:
        """Share of the frames taking the INS's step whole."""
        return float(np.mean(self.weight >= 1.0)) if len(self.weight) else 0.0

    def summary(self) -> str:
        if self.strides == 0 and not self.yaw_deg:
            return f"INS fused (the recording's own INS guide), {100 * self.coverage:.0f} % of frames"
        return (f"INS fused: {self.strides - self.rejected} of {self.strides} strides trusted, "
                f"{100 * self.coverage:.0f} % of frames")

    def guide_arrays(self) -> Dict[str, np.ndarray]:
        """What an output `.npz` carries of it (outputs.py), so a replay of the `.npz` is guided alike."""
        out = {"ins_step": self.step, "ins_weight": self.weight}
        if self.foot_rel is not None and self.foot_height is not None and self.foot_weight is not None:
            out.update(ins_foot_rel=self.foot_rel, ins_foot_height=self.foot_height, ins_foot_weight=self.foot_weight)
        return out

    @classmethod
    def recorded(cls, step: np.ndarray, weight: np.ndarray, foot_rel: Optional[np.ndarray] = None,
                 foot_height: Optional[np.ndarray] = None, foot_weight: Optional[np.ndarray] = None) -> InsTrack:
        """The guide an output `.npz` carries (outputs.py: ins_step, ins_weight, ins_foot_*)."""
        def f64(a: Optional[np.ndarray]) -> Optional[np.ndarray]:
            return None if a is None else np.asarray(a, np.float64)
        return cls(step=np.asarray(step, np.float64), weight=np.asarray(weight, np.float64),
                   distance_m=float("nan"), strides=0, rejected=0, yaw_deg={}, agreement={},
                   foot_rel=f64(foot_rel), foot_height=f64(foot_height), foot_weight=f64(foot_weight))


def _stride_ok(track, events, params: InsParams) -> np.ndarray:
    """[S-1] whether each stride (ZUPT i -> i+1) of a foot's track is trusted."""
    z = track.zupt
    if len(z) < 2:
        return np.zeros(0, bool)
    t = track.t_s
    dt = np.diff(t)[:, None]
    vel = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (track.acc_world[1:] + track.acc_world[:-1]) * dt, 0)])
    residual = np.linalg.norm(vel[z[1:, 0]] - vel[z[:-1, 1]], axis=1)
    span = np.maximum(t[z[1:, 0]] - t[z[:-1, 1]], 1e-6)
    length = track.stride_length_m
    ok = (length <= params.max_stride_m) & (length / span <= params.max_speed_m_s) \
        & (residual <= params.max_residual_m_s) & np.isfinite(length) & np.isfinite(residual)
    gaps = np.array([not gap_between(events, t[z[j, 1]], t[z[j + 1, 0]]) for j in range(len(length))], bool)
    return ok & gaps


def _sample_trust(track, ok: np.ndarray) -> np.ndarray:
    """[n] whether each sample of a foot lies in a ZUPT interval or a trusted stride."""
    n = len(track.t_s)
    z = track.zupt
    trust = np.zeros(n, bool)
    for s, e in z:
        trust[s:e + 1] = True
    for j in np.nonzero(ok)[0]:
        trust[z[j, 1]:z[j + 1, 0] + 1] = True
    return trust


def _turn(a: np.ndarray, b: np.ndarray, window: int) -> tuple:
    """Per frame, the turn about the vertical (rad) taking a [F, 3] onto b [F, 3] in least squares over a
    Hann window of `window` frames (the whole sequence's fit where they hardly move), and the whole
    sequence's normalised agreement."""
    cross = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    dot = a[:, 0] * b[:, 0] + a[:, 2] * b[:, 2]
    n = len(a)
    w = np.hanning(max(3, min(window, n - 1 - (n - 1) % 2)) + 1) if n > 3 else np.ones(1)
    lc, ld = np.convolve(cross, w, "same")[:n], np.convolve(dot, w, "same")[:n]
    yaw = np.arctan2(lc + 1e-3 * cross.sum(), ld + 1e-3 * dot.sum())
    na = float(np.sum(a[:, [0, 2]] ** 2))
    nb = float(np.sum(b[:, [0, 2]] ** 2))
    agreement = float(np.hypot(cross.sum(), dot.sum()) / np.sqrt(max(na * nb, 1e-30)))
    return yaw, agreement


def ins_track(report: GaitReport, frame_t: np.ndarray, frame_features: np.ndarray,
              segments: Sequence[int] = (), params: Optional[InsParams] = None) -> InsTrack:
    """The per-frame INS step (module docstring) of a gait report's tracks, for model frames at times
    frame_t [F] (the report's clock) with features [F, 50]; `segments`: frames after a clock gap."""
    p = params or InsParams()
    t = np.asarray(frame_t, np.float64)
    x = np.asarray(frame_features, np.float64)
    F = len(t)
    if x.shape != (F, 2 * FEATURES_PER_SIDE):
        raise S2MError(f"INS guide: {F} frame times but features of shape {list(x.shape)}")
    steps = np.zeros((2, F, 2))
    heights = np.zeros((2, F))
    covered = np.zeros((2, F), bool)
    strides = rejected = 0
    yaw_deg: Dict[str, float] = {}
    agreement: Dict[str, float] = {}
    for k, side in enumerate(SIDES):
        track = report.tracks[side]
        ok = _stride_ok(track, report.events, p)
        strides += len(ok)
        rejected += int((~ok).sum())
        ts = track.t_s
        pos = np.stack([np.interp(t, ts, track.position[:, i]) for i in (0, 2)], -1)
        acc = np.stack([np.interp(t, ts, track.acc_world[:, i]) for i in range(3)], -1)
        lo = k * FEATURES_PER_SIDE + ACC.start
        yaw, agree = _turn(acc, x[:, lo:lo + 3], int(round(p.yaw_window_s * 30.0)))
        yaw_deg[side] = float(np.degrees(np.median(yaw)))
        agreement[side] = agree
        if agree < p.min_agreement or not len(track.zupt):
            continue
        d = np.zeros((F, 2))
        d[1:] = np.diff(pos, axis=0)
        c, s = np.cos(yaw), np.sin(yaw)
        steps[k, :, 0] = c * d[:, 0] + s * d[:, 1]
        steps[k, :, 1] = -s * d[:, 0] + c * d[:, 1]
        # a frame is covered when every sample between it and the frame before is trusted, and it
        # lies within the foot's ZUPT-bounded track
        bad = np.concatenate([[0], np.cumsum(~_sample_trust(track, ok))])
        first, last = ts[track.zupt[0, 0]], ts[track.zupt[-1, 1]]
        lo_i = np.searchsorted(ts, np.concatenate([[t[0]], t[:-1]]), side="left")
        hi_i = np.searchsorted(ts, t, side="right")
        cov = (bad[hi_i] - bad[lo_i] == 0) & (t >= first) & (t <= last)
        cov[0] = False
        covered[k] = cov
        heights[k] = _height_above_stances(track, t)
    for s in segments:  # nothing is integrated across a clock gap
        if 0 <= s < F:
            covered[:, s] = False
    both = covered[0] & covered[1]
    weight = _eased(both, p.ease_frames)
    step = _smoothed(np.where(both[:, None], 0.5 * (steps[0] + steps[1]), 0.0), both, p.smooth_s)
    step = np.where(weight[:, None] > 0, step, 0.0)  # an untaken step says nothing
    foot_rel, on = foot_oscillation(steps, both, int(round(p.oscillation_s * 30.0)))
    foot_weight = np.repeat(_eased(on, p.ease_frames)[:, None], 2, axis=1)
    return InsTrack(step=step, weight=weight,
                    distance_m=float(report.walking_distance_m), strides=strides, rejected=rejected,
                    yaw_deg=yaw_deg, agreement=agreement, foot_rel=foot_rel,
                    foot_height=np.where(foot_weight > 0, heights.T, 0.0), foot_weight=foot_weight)


def foot_oscillation(steps: np.ndarray, on: np.ndarray, window: int) -> tuple:
    """Each foot's place against the body from the feet's INS steps [2, F, 2]: per run of frames where
    both are trusted (`on` [F]), each foot's path less the mean of both, less its own centred moving
    average over a Hann window of `window` frames (about two strides). Each foot's path drifts by
    its stride errors; what is left is the foot swinging ahead of and behind the body, which the
    contact stage puts on its own root. -> [F, 2, 2] (x, z) m, and [F] where it is defined (runs of
    at least `window` frames)."""
    F = steps.shape[1]
    out = np.zeros((F, 2, 2))
    defined = np.zeros(F, bool)
    w = np.hanning(window + 2)[1:-1] if window >= 3 else np.ones(1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a < window:
            continue
        path = np.cumsum(steps[:, a:b], axis=1)  # [2, n, 2]
        rel = path - path.mean(axis=0, keepdims=True)
        norm = np.convolve(np.ones(b - a), w, "same")
        for k in range(2):
            for i in range(2):
                out[a:b, k, i] = rel[k, :, i] - np.convolve(rel[k, :, i], w, "same") / norm
        defined[a:b] = True
    return out, defined


def _height_above_stances(track, t: np.ndarray) -> np.ndarray:
    """[F] a foot's INS height at times t above the level of its stances: its height less the line
    through the mean heights of its ZUPT intervals (what vertical drift survives the velocity
    correction is taken out stance to stance), at least 0, at most 0.5 m."""
    z = track.zupt
    y = track.position[:, 1]
    if not len(z):
        return np.zeros(len(t))
    mid = np.array([0.5 * (track.t_s[a] + track.t_s[b]) for a, b in z])
    level = np.array([float(np.mean(y[a:b + 1])) for a, b in z])
    above = np.interp(t, track.t_s, y) - np.interp(t, mid, level)
    return np.clip(above, 0.0, 0.5)


def _smoothed(step: np.ndarray, on: np.ndarray, seconds: float) -> np.ndarray:
    """[F, 2] steps averaged over a Hann window of `seconds` within each run of covered frames (a
    run's own steps only, its total kept): the feet move in turns, the body between them steadily."""
    n = int(round(seconds * 30.0))
    if n < 3:
        return step
    w = np.hanning(n + 2)[1:-1]
    w /= w.sum()
    out = step.copy()
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        seg = step[a:b]
        if b - a < 3:
            continue
        # spread each step over its neighbourhood, folding what falls outside the run back into it
        full = np.stack([np.convolve(seg[:, i], w, "full") for i in range(2)], -1)
        h = (len(w) - 1) // 2
        body = full[h:h + (b - a)].copy()
        body[0] += full[:h].sum(0)
        body[-1] += full[h + (b - a):].sum(0)
        out[a:b] = body
    return out


def _eased(on: np.ndarray, ease_frames: int) -> np.ndarray:
    """Weights 0 where `on` is off, ramping up (smoothstep) over the first `ease_frames` frames of each
    run where it is on and down over its last ones, so an uncovered frame never takes an INS step."""
    n = max(1, int(ease_frames))
    fwd = np.zeros(len(on))
    bwd = np.zeros(len(on))
    r = 0
    for f, v in enumerate(on.tolist()):
        r = r + 1 if v else 0
        fwd[f] = r
    r = 0
    for f in range(len(on) - 1, -1, -1):
        r = r + 1 if on[f] else 0
        bwd[f] = r
    ramp = np.minimum(np.minimum(fwd, bwd) / (n + 1), 1.0)
    return ramp * ramp * (3.0 - 2.0 * ramp)


def track_from_series(series: Dict[str, InsoleSeries], frame_t: np.ndarray, frame_features: np.ndarray,
                      segments: Sequence[int] = (), params: Optional[InsParams] = None) -> InsTrack:
    """`ins_track` of both sides' device-rate samples (their gait report is made here)."""
    try:
        report = analyse(series)
    except BridgeError as e:
        raise S2MError(f"the insoles' INS is not available ({e})") from None
    return ins_track(report, frame_t, frame_features, segments, params)
