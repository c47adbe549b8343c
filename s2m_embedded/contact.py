"""Feet that obey the pressure: a contact stage applied after the network to any `Motion`.

The insoles say when each foot is on the ground, and which part of it: the heel group (cells 1-8,
rear/mid-foot) and the toe group (cells 9-16, fore-foot) are judged separately, so heel strike (heel
only), flat foot (both) and push-off (toes only) are told apart. From that:

- contact: a group is loaded when its share of the foot's total force exceeds `on` x the foot's
  reference force (the 95th percentile of its total force), unloaded below `off` (hysteresis). The
  heel is the pivot while it is loaded and carries a large enough share of the load; after heel-off
  (push-off) the ball of the foot is.
- anchors: a foot touches the floor at its heel point (under and behind the ankle) and its ball point
  (under the toe joint), the template's foot scaled to the motion's legs. When one locks, its place
  on the floor y = 0 is fixed, where the model's root puts the foot (`root_trust`).
- the ankle stands still over the floor from heel strike until the heel lifts, where the flat foot
  puts it; only its height follows the heel's roll. In push-off the foot turns about the ball, its
  pitch only ever going further toe-down (the model's pitch jitters too much to roll a planted foot).
- root: while a foot is locked the body moves so that its ankle stays on target (two feet: the
  weighted mean of what each asks; a foot whose groups have unloaded no longer asks), kept within
  `max_correction` of the model's step and pulled a little towards the model's path (`root_hold`);
  with no foot locked it follows the model's displacement plus the last correction velocity,
  decaying, so there is never a jump. Root height comes from the planted leg, which puts the floor
  at y = 0 whatever height the Motion's root had.
- the insoles' own INS (`ins`, contact_ins.py): where it is trusted, the horizontal steps of the
  path the root follows, is held to (`ins_root_hold`) and places new anchors under are the INS's
  measured body steps instead of the Motion's, blended by the INS's eased weight; where its weight
  is 0 the stage is exactly the one without it.
- swinging feet from the insoles' INS (`InsTrack.foot_rel`, offline only): where each foot's own INS
  is trusted, an unlocked foot's ankle goes `ins_swing_share` of the way across the floor from the
  network's place to where the root, the network's mean ankle spacing and the INS's place of that
  foot against the body put it, and is at least as high as the INS lifts it, so it swings nearer
  as far and as fast as the measured foot; its new anchors are placed where that lands it. The
  offset between where a planted foot stood and where its INS puts it is carried into the swing and
  let go over it (`off_decay` a frame), so the foot leaves the floor without a jump.
- legs: the locked ankle is moved onto its target by analytic two-bone IK (hip-knee-ankle, the knee
  keeps its hinge, thigh and shin keep their lengths); a loaded ball turns the foot bone onto its
  anchor, keeping its length. Hips, spine, arms and head only move with the root.
- easing: lock weights ramp in over `ease_frames` frames (smoothstep), so locking never makes a
  pop; a foot whose groups unload is free at once (holding it while the body moves on would leave it
  behind), and a free foot's path is kept continuous instead: its ankle's step, and its toe's against
  the ankle, change by at most `swing_accel` / `toe_accel` a frame, and what the network asks beyond
  that (the planted foot's place against the network's at toe-off, a window seam that throws the
  network's foot) is carried as an offset and let go over `swing_blend_frames` (`_Continuity`). A toe
  that would go through the floor is still turned up after that (`_toes_above_floor`), and while a
  lock eases in, the toe's carried offset is let go by the lock's weight.

Everything is causal: a frame's output depends on the frames up to it only, so the live stage
(`ContactStage.process` per emitted chunk, its state carried across chunks) adds no latency and gives
the same poses as one call over the whole clip when both use the same reference forces, floor and
scale. Offline (`apply_contact`) the reference forces come from the whole clip; live, from what has
been seen so far; the floor and the body's scale come from the first chunk. Only the root and the leg
joints 1-8 change; `poses_normalized` stays the network's output.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from .contact_ins import InsTrack
from .errors import S2MError
from .sequence import Motion
from .skeleton import rest_positions, underpressure_skeleton

F32 = np.float32
PER_SIDE = 25
HEEL_CELLS = slice(0, 8)
TOE_CELLS = slice(8, 16)
FORCE = 22
# Per foot (L, R): hip, knee, ankle, toe joint indices of the 22-joint skeleton.
LEGS: Tuple[Tuple[int, int, int, int], ...] = ((1, 2, 3, 4), (5, 6, 7, 8))
# Columns of the per-frame contact state (`Motion.contact`, uint8 0/1).
CONTACT_COLUMNS = ("L_heel", "L_toe", "R_heel", "R_toe")
_UP = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class ContactParams:
    """Tuning of the stage (fractions of the foot's reference force; frames at 30 Hz)."""

    on: float = 0.10  # a group is loaded above this fraction of the reference force
    off: float = 0.06  # and unloaded again below this one
    heel_share_on: float = 0.5  # the ankle pivots while the heel carries more than this share ...
    heel_share_off: float = 0.4  # ... until its share falls below this (push-off: the toe pivots)
    ease_frames: int = 4  # lock weights ramp over this many frames
    bias_decay: float = 0.85  # per frame, the correction velocity kept once no foot is locked
    max_foot_step: float = 0.08  # m per frame: the most a locked ankle moves
    # m per frame per frame: the most a free ankle's step changes from one frame to the next (45 m/s^2;
    # the synthetic truth's ankles reach 3.6 cm per frame per frame, the network's 20-44 at a window
    # seam); what a released lock or a seam asks beyond it is carried as an offset and let go over
    # `swing_blend_frames` (smoothstep)
    swing_accel: float = 0.05
    toe_accel: float = 0.04  # the same for the toe joint against its ankle (the truth's: 3.8 cm)
    swing_blend_frames: int = 10
    max_correction: float = 0.015  # m per frame: the most the root's step may differ from the model's
    root_follow: float = 1.0  # per frame, the share of the way the root goes to where the feet want it
    root_hold: float = 0.2  # per frame, the share of the way the root goes back to the model's path
    # ... and to the INS-guided path (contact_ins.py): measured strides are held to more firmly, which
    # also keeps a planted leg that cannot reach its anchor from dragging the body back
    ins_root_hold: float = 0.4
    root_trust: float = 1.0  # each new anchor moves this share of the way to the model's root path
    # the share of the way a swinging foot goes across the floor from the network's place to its own
    # INS's (where that is trusted; its height above the stances is taken whole): on the demo model's
    # held-out clips the whole way put the leg joints 0.5 cm further from the truth than the network's
    # (the INS places the foot against the mean of both feet, not against the pelvis), half of it
    # 0.06 cm, while the real normal walk's swing speed went from 205 to 191 cm/s
    ins_swing_share: float = 0.5
    percentile: float = 95.0  # the reference force: this percentile of a foot's total force
    history_frames: int = 1800  # live: reference forces from at most this many recent frames


# ---- pressure -> contact ------------------------------------------------------------------------

def foot_loads(insole: np.ndarray) -> np.ndarray:
    """[F, 50] insole features -> [F, 2, 3] per foot (L, R): heel force, toe force, total force (N).

    The total force is split between the groups in proportion to their summed cell pressures
    (real insoles report the force, not the cell areas)."""
    a = np.asarray(insole, np.float64)
    if a.ndim != 2 or a.shape[1] != 2 * PER_SIDE:
        raise S2MError(f"insole has shape {list(a.shape)}, [frames, 50] expected (docs/authors-model.md §1)")
    out = np.empty((len(a), 2, 3))
    for s in range(2):
        o = s * PER_SIDE
        heel = np.maximum(a[:, o + HEEL_CELLS.start:o + HEEL_CELLS.stop].sum(1), 0.0)
        toe = np.maximum(a[:, o + TOE_CELLS.start:o + TOE_CELLS.stop].sum(1), 0.0)
        total = np.maximum(a[:, o + FORCE], 0.0)
        cells = heel + toe
        share = np.divide(heel, cells, out=np.zeros_like(heel), where=cells > 0)
        out[:, s] = np.stack([total * share, total * (1.0 - share), total], -1)
        out[cells <= 0, s, :2] = 0.0
    return out


def device_rate_loads(insole_device: np.ndarray, frame_to_sample: np.ndarray, ratio: float) -> np.ndarray:
    """Loads of device-rate samples [N, 50] averaged over each model frame's span -> [F, 2, 3].

    frame_to_sample [F]: the sample each frame was taken at; ratio: samples per frame (100/30). A
    short unloading between two device samples still shows in the mean, which the frame's single
    sample can miss."""
    loads = foot_loads(insole_device)
    centre = np.asarray(frame_to_sample, np.int64)
    half = ratio / 2.0
    lo = np.clip(np.floor(centre - half + 0.5).astype(np.int64), 0, len(loads) - 1)
    hi = np.clip(np.floor(centre + half + 0.5).astype(np.int64), lo + 1, len(loads))
    csum = np.concatenate([np.zeros((1, 2, 3)), np.cumsum(loads, axis=0)])
    return (csum[hi] - csum[lo]) / (hi - lo)[:, None, None]


def stance_mask(insole: np.ndarray, fraction: float = 0.15, percentile: float = 95.0) -> np.ndarray:
    """[F, 2] the metric's stance: a foot's total force above `fraction` of its `percentile`."""
    total = foot_loads(insole)[:, :, 2]
    return total > fraction * np.percentile(total, percentile, axis=0)


def leg_scale(relative_joints: np.ndarray) -> float:
    """Median (thigh + shin) length of a motion over the template's: sizes the feet's clearances."""
    rel = np.asarray(relative_joints, np.float64)
    lengths = []
    for hip, knee, ankle, _ in LEGS:
        lengths.append(np.linalg.norm(rel[:, knee - 1] - rel[:, hip - 1], axis=-1)
                       + np.linalg.norm(rel[:, ankle - 1] - rel[:, knee - 1], axis=-1))
    sk = underpressure_skeleton()
    template = float(np.linalg.norm(sk.offsets[2]) + np.linalg.norm(sk.offsets[3]))
    return float(np.median(np.concatenate(lengths))) / template


def clearances(scale: float) -> Tuple[float, float]:
    """Height of the ankle and the toe joint above the floor when the foot stands flat (m)."""
    rest = rest_positions(underpressure_skeleton())
    return float(rest[3, 1] * scale), float(rest[4, 1] * scale)


# ---- the foot ------------------------------------------------------------------------------------

HEEL_BACK_M = 0.05  # the heel's floor contact lies this far behind the ankle (template size)


@dataclass(frozen=True)
class FootGeometry:
    """Where a foot touches the floor, in the foot's own frame: u along the foot bone (ankle to toe
    joint), n perpendicular to it in the vertical plane through it (the foot's up). The heel point is
    `heel` = (along u, along n) from the ankle, the ball point `ball` from the toe joint."""

    heel: Tuple[float, float]
    ball: Tuple[float, float]


def foot_geometry(scale: float) -> FootGeometry:
    """The template's foot (rest pose: sole on y = 0) scaled by `scale`."""
    rest = rest_positions(underpressure_skeleton()) * scale
    ankle, toe = rest[3], rest[4]
    u, _ = _unit(toe - ankle)
    n, _ = _unit(_UP - (_UP @ u) * u)
    heel = np.array([0.0, -ankle[1], -HEEL_BACK_M * scale])  # from the ankle
    ball = np.array([0.0, -toe[1], 0.0])  # from the toe joint, straight down
    return FootGeometry((float(heel @ u), float(heel @ n)), (float(ball @ u), float(ball @ n)))


def foot_frames(ankle: np.ndarray, toe: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Unit u (ankle -> toe) and n (the foot's up) [..., 3] of foot bones."""
    u, _ = _unit(toe - ankle)
    up = np.broadcast_to(_UP, u.shape)
    n = up - np.sum(up * u, axis=-1, keepdims=True) * u
    n, length = _unit(n)
    # a vertical foot bone has no up of its own: take the horizontal direction it came from
    return u, np.where(length[..., None] > 1e-6, n, np.broadcast_to([0.0, 0.0, 1.0], u.shape))


def contact_points(rel: np.ndarray, geo: FootGeometry) -> Tuple[np.ndarray, np.ndarray]:
    """Heel and ball points [F, 2, 3] (root-relative) of both feet of relative joints [F, 21, 3]."""
    heel = np.empty((len(rel), 2, 3))
    ball = np.empty((len(rel), 2, 3))
    for k, (_, _, ankle, toe) in enumerate(LEGS):
        a, t = rel[:, ankle - 1], rel[:, toe - 1]
        u, n = foot_frames(a, t)
        heel[:, k] = a + geo.heel[0] * u + geo.heel[1] * n
        ball[:, k] = t + geo.ball[0] * u + geo.ball[1] * n
    return heel, ball


# ---- the stage ------------------------------------------------------------------------------------

@dataclass
class _Foot:
    heel: bool = False  # heel group loaded
    toe: bool = False  # toe group loaded
    heel_pivot: bool = False  # the heel is the pivot
    ramp_heel: int = 0  # lock ramps, 0..ease_frames
    ramp_toe: int = 0
    heel_anchor: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    ball_anchor: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    pitch_heel: float = 0.0  # the foot's pitch while it hangs from the heel anchor (rad, toe up > 0)
    pitch_ball: float = 0.0  # ... from the ball anchor
    was_flat: bool = False  # this stance has had its heel and ball down together
    flat_length: float = 0.0  # the foot's length when its ball came down (a flat foot is rigid)
    pin: List[float] = field(default_factory=lambda: [0.0, 0.0])  # where the ankle stands (x, z)
    locked: bool = False  # the foot has a lock weight (its stance has begun)
    shown: Optional[List[float]] = None  # where the ankle was put in the last frame (world)
    spacing: Optional[List[float]] = None  # the network's ankle against the root, running mean (x, z)
    ins_off: List[float] = field(default_factory=lambda: [0.0, 0.0])  # where it is less where its INS puts it
    path: Optional[_Continuity] = None  # the free ankle's continuity


def _ease(x: float) -> float:
    return x * x * (3.0 - 2.0 * x)


class ContactStage:
    """The causal contact stage: `process(motion_chunk, insole_chunk)` for consecutive chunks.

    reference: [2] reference forces (N) per foot, fixed; None: the `percentile` of the forces seen
    so far (at most `history_frames`). floor: height of the Motion's floor in its own frame (m),
    fixed; None: estimated from the first chunk (the loaded heels). scale: the body's size against
    the template (None: from the first chunk's legs).
    """

    def __init__(self, params: Optional[ContactParams] = None, *, reference: Optional[np.ndarray] = None,
                 floor: Optional[float] = None, scale: Optional[float] = None, ins: Optional[InsTrack] = None) -> None:
        self.params = params or ContactParams()
        self.ins = ins
        if self.params.ease_frames < 1:
            raise S2MError(f"ease_frames {self.params.ease_frames}: give at least 1")
        if self.params.swing_blend_frames < 1:
            raise S2MError(f"swing_blend_frames {self.params.swing_blend_frames}: give at least 1")
        if not 0.0 <= self.params.ins_swing_share <= 1.0:
            raise S2MError(f"ins_swing_share {self.params.ins_swing_share}: give a share of 0..1")
        if not (self.params.swing_accel >= 0.0 and self.params.toe_accel >= 0.0):
            raise S2MError(f"swing_accel {self.params.swing_accel}, toe_accel {self.params.toe_accel}: give 0 or more "
                           "(metres per frame per frame)")
        self.reference = None if reference is None else np.asarray(reference, np.float64).reshape(2)
        self.floor = floor
        self.scale = scale
        self.geometry: Optional[FootGeometry] = None
        self._feet = [_Foot(), _Foot()]
        p = self.params
        self._toes = [_Continuity(p.toe_accel, p.swing_blend_frames) for _ in range(2)]
        for ft in self._feet:
            ft.path = _Continuity(p.swing_accel, p.swing_blend_frames)
        self._root = [0.0, 0.0, 0.0]  # corrected root of the last frame
        self._bias = [0.0, 0.0, 0.0]  # correction velocity (m/frame)
        self._model_root = [0.0, 0.0, 0.0]  # the Motion's root of the last frame
        self._next: Optional[int] = None  # session frame index expected next
        self._history = np.empty((0, 2))
        self._guide: Optional[List[float]] = None  # the guide root of the last frame (x, z)
        self._guide_model = [0.0, 0.0]  # the Motion's root of the last frame (x, z), for its step

    def _guided(self, start: int, model_root: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """The Motion's root with its horizontal steps replaced by the INS's where it is trusted
        (contact_ins.py): the root the stage follows and places new anchors under; and the INS's
        weight per frame."""
        ins = self.ins
        assert ins is not None
        n = len(model_root)
        idx = np.arange(start, start + n)
        inside = (idx >= 0) & (idx < len(ins))
        w = np.zeros(n)
        step = np.zeros((n, 2))
        w[inside] = ins.weight[idx[inside]]
        step[inside] = ins.step[idx[inside]]
        m = model_root[:, [0, 2]]
        prev = np.concatenate([[self._guide_model], m[:-1]])
        mixed = w[:, None] * step + (1.0 - w[:, None]) * (m - prev)
        origin = np.asarray(self._guide_model if self._guide is None else self._guide)
        g = origin + np.cumsum(mixed, axis=0)
        self._guide = g[-1].tolist()
        self._guide_model = m[-1].tolist()
        out = model_root.copy()
        out[:, 0], out[:, 2] = g[:, 0], g[:, 1]
        return out, w

    def _swing(self, start: int, n: int) -> Optional[Tuple[list, list, list]]:
        """Per frame of the chunk, each foot's INS place against the body (x, z), height above its
        stances and weight (contact_ins.py), as plain lists; None without a per-foot INS."""
        ins = self.ins
        if ins is None or ins.foot_rel is None or ins.foot_height is None or ins.foot_weight is None:
            return None
        idx = np.arange(start, start + n)
        inside = (idx >= 0) & (idx < len(ins))
        step = np.zeros((n, 2, 2))
        height = np.zeros((n, 2))
        weight = np.zeros((n, 2))
        step[inside] = ins.foot_rel[idx[inside]]
        height[inside] = ins.foot_height[idx[inside]]
        weight[inside] = ins.foot_weight[idx[inside]]
        if not weight.any():
            return None
        return step.tolist(), height.tolist(), weight.tolist()

    def _reference(self, loads: np.ndarray) -> np.ndarray:
        if self.reference is not None:
            return self.reference
        p = self.params
        self._history = np.concatenate([self._history, loads[:, :, 2]])[-p.history_frames:]
        return np.maximum(np.percentile(self._history, p.percentile, axis=0), 1e-6)

    def process(self, motion: Motion, insole: np.ndarray, loads: Optional[np.ndarray] = None) -> Motion:
        """The contact-consistent version of the next chunk of poses.

        insole [n, 50]: the chunk's insole frames (model input); loads [n, 2, 3]: device-rate loads
        (`device_rate_loads`) to use instead of the frames' own."""
        n = len(motion)
        ins = np.asarray(insole, np.float64)
        if ins.shape != (n, 2 * PER_SIDE):
            raise S2MError(f"contact stage: {n} poses but insole frames of shape {list(ins.shape)}; "
                           f"give [{n}, 50], one insole frame per pose")
        if self._next is not None and motion.start != self._next:
            raise S2MError(f"contact stage: poses from frame {motion.start}, frame {self._next} expected; "
                           "feed consecutive chunks (a new session needs a new ContactStage)")
        if n == 0:
            return _with_contact(motion, motion.root, motion.relative_joints,
                                 np.zeros((0, 4), np.uint8), np.zeros((0, 2), F32))
        ld = foot_loads(ins) if loads is None else np.asarray(loads, np.float64)
        if ld.shape != (n, 2, 3):
            raise S2MError(f"contact stage: loads of shape {list(ld.shape)}, [{n}, 2, 3] expected")
        ref = self._reference(ld)
        rel = np.asarray(motion.relative_joints, np.float64)
        model_root = np.asarray(motion.root, np.float64)
        guided = np.zeros(n)
        if self.ins is not None:
            model_root, guided = self._guided(motion.start, model_root)
        if self._next is None:  # first chunk: body size, feet, floor; the root starts where the Motion's does
            if self.scale is None:
                self.scale = leg_scale(rel)
            self.geometry = foot_geometry(self.scale)
            if self.floor is None:
                self.floor = estimate_floor(model_root, rel, ld, ref, self.params, self.geometry)
            self._root = [0.0, -float(self.floor), 0.0]
        assert self.geometry is not None
        self._next = motion.start + n
        heel, ball = contact_points(rel, self.geometry)
        swing = self._swing(motion.start, n)
        contact, lock, root, want, active, toe_w, ball_anchor = self._run(rel, heel, ball, model_root, ld, ref,
                                                                          guided, swing)
        new_rel = _pin_legs(rel, root, active, want, toe_w, ball_anchor, self.geometry)
        self._smooth_free_toes(new_rel, root, lock)
        _toes_above_floor(new_rel, root, float(np.hypot(self.geometry.ball[0], self.geometry.ball[1])))
        guiding = float(np.max(guided, initial=0.0)) > 0.0  # this chunk's root was guided (live: by the strides so far)
        return _with_contact(motion, root, new_rel, contact, lock, "ins" if guiding else "on")

    def _run(self, rel: np.ndarray, heel: np.ndarray, ball: np.ndarray, model_root: np.ndarray,
             loads: np.ndarray, ref: np.ndarray, guided: np.ndarray,
             swing: Optional[Tuple[list, list, list]] = None) -> tuple:
        """The sequential part, in plain floats: contact, ramps, anchors and the root, per frame.

        swing: each foot's INS (`_swing`); where its weight is up, an unlocked foot's ankle is at the
        body's root plus its INS place against the body plus where the network's ankle stands on
        average (a running mean over about a second: the feet's spacing), at least as high as its INS
        height above the floor, and lands (its new anchors) where that puts it."""
        p = self.params
        n = len(rel)
        ease_n = p.ease_frames
        ease = [_ease(i / ease_n) for i in range(ease_n + 1)]
        on = (p.on * ref).tolist()
        off = (p.off * ref).tolist()
        heel_l = loads[:, :, 0].tolist()
        toe_l = loads[:, :, 1].tolist()
        heels = [heel[:, k].tolist() for k in range(2)]
        balls = [ball[:, k].tolist() for k in range(2)]
        frame = _foot_frame_table(rel, self.geometry)
        geo = self.geometry
        ankles = [rel[:, leg[2] - 1].tolist() for leg in LEGS]
        mroot = model_root.tolist()
        contact = np.zeros((n, 4), np.uint8)
        lock = np.zeros((n, 2))
        root = np.empty((n, 3))
        want_world = np.zeros((n, 2, 3))
        active = np.zeros((n, 2), bool)
        toe_w = np.zeros((n, 2))
        ball_anchor = np.zeros((n, 2, 3))
        r, bias, prev_model = self._root, self._bias, self._model_root
        decay, trust, limit, follow = p.bias_decay, p.root_trust, p.max_correction, p.root_follow
        # the hold on the root's path: root_hold, ins_root_hold where the INS guides it, blended by its weight
        holds = (p.root_hold + np.asarray(guided, np.float64) * (p.ins_root_hold - p.root_hold)).tolist()
        step_limit = p.max_foot_step
        feet = self._feet
        ankle_clear = clearances(float(self.scale))[0] if swing is not None else 0.0
        sw_step, sw_height, sw_weight = swing if swing is not None else (None, None, None)
        ins_share = p.ins_swing_share
        spacing_rate = 1.0 / 30.0
        off_decay = 0.8
        for f in range(n):
            m = mroot[f]
            v = [m[0] - prev_model[0], m[1] - prev_model[1], m[2] - prev_model[2]]
            prev_model = m
            free = [r[0] + v[0] + bias[0], r[1] + v[1] + bias[1], r[2] + v[2] + bias[2]]
            started = []
            for k in range(2):
                ft = feet[k]
                h, t = heel_l[f][k], toe_l[f][k]
                ft.heel = h > (off[k] if ft.heel else on[k])
                ft.toe = t > (off[k] if ft.toe else on[k])
                share = h / (h + t) if h + t > 0 else 0.0
                if ft.heel_pivot:
                    ft.heel_pivot = ft.heel and share >= p.heel_share_off
                else:
                    ft.heel_pivot = ft.heel and share > p.heel_share_on
                contact[f, 2 * k] = ft.heel
                contact[f, 2 * k + 1] = ft.toe
                was_h, was_t = ft.ramp_heel, ft.ramp_toe
                ft.ramp_heel = min(ease_n, was_h + 1) if ft.heel_pivot else max(0, was_h - 1)
                ft.ramp_toe = min(ease_n, was_t + 1) if ft.toe else max(0, was_t - 1)
                started.append((was_h == 0 and ft.ramp_heel > 0, was_t == 0 and ft.ramp_toe > 0))
            # the root the feet already anchored ask for: new anchors are placed under it
            prov = self._root_from_feet(free, ankles, frame, f, ease, [], skip=started)[0]
            # ... part of the way towards where the model's own root path puts the foot, which keeps
            # the path from drifting away from the displacement predictor's
            pull_x, pull_z = trust * (m[0] - prov[0]), trust * (m[2] - prov[2])
            pull = (pull_x, 0.0, pull_z)
            a_now = [[prov[i] + ankles[k][f][i] + pull[i] for i in range(3)] for k in range(2)]
            # where each foot's own INS puts its ankle (x, z), and how much that counts
            gw = [0.0, 0.0] if sw_weight is None else [ins_share * sw_weight[f][0], ins_share * sw_weight[f][1]]
            sw = [[0.0, 0.0], [0.0, 0.0]]
            ins_at: List[Optional[List[float]]] = [None, None]
            for k in range(2):
                ft = feet[k]
                ak = ankles[k][f]
                if ft.spacing is None:
                    ft.spacing = [ak[0], ak[2]]
                ft.spacing = [ft.spacing[0] + spacing_rate * (ak[0] - ft.spacing[0]),
                              ft.spacing[1] + spacing_rate * (ak[2] - ft.spacing[1])]
                if gw[k] > 0.0:
                    ins_x = m[0] + ft.spacing[0] + sw_step[f][k][0]
                    ins_z = m[2] + ft.spacing[1] + sw_step[f][k][1]
                    sw[k] = [ins_x + ft.ins_off[0], ins_z + ft.ins_off[1]]
                    ins_at[k] = [ins_x, ins_z]
                    a_now[k][0] += gw[k] * (sw[k][0] - a_now[k][0])
                    a_now[k][2] += gw[k] * (sw[k][1] - a_now[k][2])
            for k in range(2):
                ft = feet[k]
                new_h, new_t = started[k]
                hp, bp = heels[k][f], balls[k][f]
                ak = ankles[k][f]
                if new_h:
                    cur = [prov[0] + hp[0], prov[2] + hp[2]]
                    e_t = ease[ft.ramp_toe] if not new_t else 0.0
                    if e_t > 0.0:  # landing on the toes first: the heel comes down behind the anchored ball
                        hang = [ft.ball_anchor[0] - bp[0] + hp[0], ft.ball_anchor[2] - bp[2] + hp[2]]
                        cur = [cur[0] + e_t * (hang[0] - cur[0]), cur[1] + e_t * (hang[1] - cur[1])]
                    else:
                        cur = [cur[0] + pull_x, cur[1] + pull_z]
                        if gw[k] > 0.0:  # the heel lands where the foot's own INS brought it
                            cur = [cur[0] + gw[k] * (sw[k][0] + hp[0] - ak[0] - cur[0]),
                                   cur[1] + gw[k] * (sw[k][1] + hp[2] - ak[2] - cur[1])]
                    ft.heel_anchor = [cur[0], 0.0, cur[1]]
                    if not ft.locked:
                        # a new stance on the heel: the ankle will stand where the flat foot puts it,
                        # a little ahead of where it lands (the heel rolls it forward)
                        length, ex, ez, _, pitch_flat = frame[k][f]
                        flat = _hang(ft.heel_anchor, pitch_flat, ex, ez, geo.heel[0], geo.heel[1])
                        ft.pin = [flat[0], flat[2]]
                        ft.locked = True
                length, ex, ez, pitch, pitch_flat = frame[k][f]
                if new_t:
                    ft.flat_length = length
                    if ft.ramp_heel > 0:  # the ball comes down in front of the standing ankle, foot flat
                        pitch_flat = math.atan2(geo.heel[1] - geo.ball[1], length + geo.ball[0] - geo.heel[0])
                        reach = (length + geo.ball[0]) * math.cos(pitch_flat) - geo.ball[1] * math.sin(pitch_flat)
                        pin = ft.pin if ft.locked else [prov[0] + ak[0], prov[2] + ak[2]]
                        ft.ball_anchor = [pin[0] + reach * ex, 0.0, pin[1] + reach * ez]
                    else:
                        ba = [prov[0] + bp[0] + pull_x, prov[2] + bp[2] + pull_z]
                        if gw[k] > 0.0:  # the ball lands where the foot's own INS brought it
                            ba = [ba[0] + gw[k] * (sw[k][0] + bp[0] - ak[0] - ba[0]),
                                  ba[1] + gw[k] * (sw[k][1] + bp[2] - ak[2] - ba[1])]
                        ft.ball_anchor = [ba[0], 0.0, ba[1]]
                # The pitch a hanging foot keeps: from heel strike it only turns down to flat, in push-off
                # only further toe-down (after landing on the toes: the model's, at most flat), so the
                # model's jitter cannot rock a planted foot.
                if new_h:
                    ft.pitch_heel = pitch
                ft.pitch_heel = max(min(ft.pitch_heel, pitch), pitch_flat)
                if ft.ramp_heel > 0 and ft.ramp_toe > 0 and ft.heel_pivot:
                    ft.was_flat = True
                elif ft.ramp_heel == 0 and ft.ramp_toe == 0:
                    ft.was_flat = False
                if ft.heel_pivot and ft.toe:
                    ft.pitch_ball = pitch_flat
                elif ft.was_flat and not new_t:
                    ft.pitch_ball = min(ft.pitch_ball, pitch, pitch_flat)
                else:
                    ft.pitch_ball = min(pitch, pitch_flat)
            new_root, weights, targets = self._root_from_feet(free, ankles, frame, f, ease, a_now, final=True)
            # follow the feet smoothly: the model's relative feet jitter, and the legs take up the rest
            new_root = [free[i] + follow * (new_root[i] - free[i]) for i in range(3)]
            # and stay near the model's own horizontal path within a step too (the legs take up the rest)
            hold = holds[f]
            new_root[0] += hold * (m[0] - new_root[0])
            new_root[2] += hold * (m[2] - new_root[2])
            # The body follows a planted foot only as fast as a body moves: a foot that the model
            # throws across a window seam is held by the legs (IK), not by throwing the body.
            dx, dy, dz = new_root[0] - r[0] - v[0], new_root[1] - r[1] - v[1], new_root[2] - r[2] - v[2]
            dev = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dev > limit:
                c = limit / dev
                new_root = [r[0] + v[0] + c * dx, r[1] + v[1] + c * dy, r[2] + v[2] + c * dz]
            for k in range(2):
                ft = feet[k]
                a = ankles[k][f]
                here = [new_root[0] + a[0], new_root[1] + a[1], new_root[2] + a[2]]
                g = gw[k]
                if g > 0.0:
                    # the INS's height above the stances is the foot's own: taken by its full weight
                    gh = sw_weight[f][k]  # type: ignore[index]
                    up = max(here[1], ankle_clear + sw_height[f][k])
                    here = [here[0] + g * (sw[k][0] - here[0]), here[1] + gh * (up - here[1]),
                            here[2] + g * (sw[k][1] - here[2])]
                w = weights[k]
                if not (ft.heel_pivot or ft.toe):
                    # a released foot leaves with the network's (or its INS's) speed at once: easing
                    # the lock out would hold it back while the body moves on, and it would catch up
                    # with a jump; the continuity below takes it from where it stood
                    w = 0.0
                lock[f, k] = w
                path = ft.path
                assert path is not None
                here = path.carry(here)
                if w > 0.0:
                    tgt = targets[k]
                    want = [here[i] + w * (tgt[i] - here[i]) for i in range(3)]
                    # A locked foot never jumps: a window seam that throws the model's foot across the
                    # floor as it lands is followed at most max_foot_step a frame. A foot its INS carries
                    # moves as fast as the INS says while its lock eases in or out.
                    if ft.shown is not None and (g <= 0.0 or w >= 1.0):
                        d = [want[i] - ft.shown[i] for i in range(3)]
                        dist = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                        if dist > step_limit:
                            want = [ft.shown[i] + d[i] * (step_limit / dist) for i in range(3)]
                    toe_w[f, k] = ease[ft.ramp_toe]
                    ball_anchor[f, k] = ft.ball_anchor
                else:
                    # a free foot: a release or a window seam is no pop
                    want = path.limit(here)
                path.show(want)
                ft.shown = want
                # a planted foot stands where it stands, not quite where its INS is: that offset is
                # carried into the swing and let go over it, so the foot leaves without a jump
                at = ins_at[k]
                if at is not None and w >= 1.0:
                    ft.ins_off = [want[0] - at[0], want[2] - at[1]]
                else:
                    ft.ins_off = [ft.ins_off[0] * off_decay, ft.ins_off[1] * off_decay]
                if w > 0.0 or g > 0.0 or path.carried:
                    want_world[f, k] = want
                    active[f, k] = True
            if weights[0] > 0.0 or weights[1] > 0.0:
                bias = [new_root[i] - r[i] - v[i] for i in range(3)]
            else:
                bias = [b * decay for b in bias]
            r = new_root
            root[f] = r
        self._root, self._bias, self._model_root = r, bias, prev_model
        return contact, lock.astype(F32), root, want_world, active, toe_w, ball_anchor

    def _smooth_free_toes(self, rel: np.ndarray, root: np.ndarray, lock: np.ndarray) -> None:
        """In place: each toe joint keeps the continuity its ankle has (`_Continuity`), turning the foot
        bone about the ankle, its length kept; while its foot is locked what it carries is let go by the
        lock's weight."""
        for k, (_, _, ankle, toe) in enumerate(LEGS):
            path = self._toes[k]
            a_w = (root + rel[:, ankle - 1]).tolist()
            t_w = (root + rel[:, toe - 1]).tolist()
            weight = lock[:, k].tolist()
            changed = []
            for f in range(len(rel)):
                a, t = a_w[f], t_w[f]
                q = [t[0] - a[0], t[1] - a[1], t[2] - a[2]]  # the foot bone
                want = path.carry(q, 1.0 - weight[f])
                if weight[f] <= 0.0:
                    want = path.limit(want)
                if want != q:
                    length = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
                    norm = math.sqrt(want[0] * want[0] + want[1] * want[1] + want[2] * want[2])
                    if norm > 1e-9:
                        want = [length * want[i] / norm for i in range(3)]
                        changed.append((f, [a[i] + want[i] for i in range(3)]))
                    else:
                        want = q
                path.show(want)
            for f, w in changed:
                rel[f, toe - 1] = [w[i] - root[f, i] for i in range(3)]

    def _root_from_feet(self, free: List[float], ankles: list, frame: list, f: int, ease: List[float],
                        a_now: List[List[float]], skip: Optional[list] = None, final: bool = False
                        ) -> Tuple[List[float], List[float], List[List[float]]]:
        """Root = free root blended with the mean of what each locked foot asks; per foot its lock
        weight and ankle target (world).

        The ankle hangs from the heel anchor (heel strike), from the ball anchor (push-off), or is held
        by both (flat foot, a rigid foot whose heel and ball points stand level). A foot asks for the
        root that puts its ankle there while the points are loaded; a point being released (its group
        unloaded, its weight easing out) no longer asks: the foot is lifting, and following it would
        drag the body back; a foot with no loaded point asks for the free root."""
        geo = self.geometry
        assert geo is not None
        weights = [0.0, 0.0]
        targets: List[List[float]] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        acc = [0.0, 0.0, 0.0]
        total = 0.0
        for k in range(2):
            ft = self._feet[k]
            e_h = 0.0 if (skip and skip[k][0]) else ease[ft.ramp_heel]
            e_t = 0.0 if (skip and skip[k][1]) else ease[ft.ramp_toe]
            w = 1.0 - (1.0 - e_h) * (1.0 - e_t)
            if w <= 0.0:
                if final:
                    ft.locked = False
                continue
            a = ankles[k][f]
            length, ex, ez, _, _ = frame[k][f]
            ha, ba = ft.heel_anchor, ft.ball_anchor
            from_heel = _hang(ha, ft.pitch_heel, ex, ez, geo.heel[0], geo.heel[1]) if e_h > 0.0 else a
            from_ball = _hang(ba, ft.pitch_ball, ex, ez, length + geo.ball[0], geo.ball[1]) if e_t > 0.0 else a
            # The ankle stands still over the floor from heel strike until the heel lifts: where it
            # landed (only its height follows the heel's roll onto the flat foot; the model's pitch is
            # too unsteady to roll it forward); in push-off it turns about the ball.
            pin = ft.pin if ft.locked else [a_now[k][0], a_now[k][2]]
            if e_h > 0.0 and e_t > 0.0:
                # the model's foot length changes a little from frame to frame: the flat foot keeps
                # the length it landed with, so its ankle does not creep
                pitch_flat = math.atan2(geo.heel[1] - geo.ball[1], ft.flat_length + geo.ball[0] - geo.heel[0])
                flat_y = _hang(ha, pitch_flat, ex, ez, geo.heel[0], geo.heel[1])[1]
            else:
                flat_y = from_heel[1]
            wf, wh, wb = e_h * e_t, e_h * (1.0 - e_t), (1.0 - e_h) * e_t
            flat = [pin[0], flat_y, pin[1]]
            from_heel = [pin[0], from_heel[1], pin[1]]
            targets[k] = [(wf * flat[i] + wh * from_heel[i] + wb * from_ball[i]) / w for i in range(3)]
            if final:
                ft.pin = [targets[k][0], targets[k][2]]
            vh = e_h if ft.heel_pivot else 0.0
            vt = e_t if ft.toe else 0.0
            vf, vh, vt = vh * vt, vh * (1.0 - vt), (1.0 - vh) * vt
            if vf + vh + vt > 0.0:
                ask = [(vf * flat[i] + vh * from_heel[i] + vt * from_ball[i]) / (vf + vh + vt) - a[i]
                       for i in range(3)]
            else:
                ask = free
            weights[k] = w
            total += w
            for i in range(3):
                acc[i] += w * ask[i]
            if final:
                ft.locked = True
        if total <= 0.0:
            return list(free), weights, targets
        big = max(weights)
        return [(1.0 - big) * free[i] + big * acc[i] / total for i in range(3)], weights, targets


class _Continuity:
    """The path of one free point (a foot's ankle, or its toe against the ankle), kept smooth: its
    per-frame step changes by at most `accel` (m per frame per frame); the rest of what its target
    asks is carried as an offset and let go over `frames` frames (smoothstep, so the catching up is
    fastest in the middle of a swing, not where the foot leaves or meets the floor)."""

    def __init__(self, accel: float, frames: int) -> None:
        self.accel = accel
        self.blend = [1.0 - _ease(i / frames) for i in range(frames)]
        self.shown: Optional[List[float]] = None  # where the joint was put in the last frame (world)
        self.step = [0.0, 0.0, 0.0]  # its last step
        self.carried: List[Tuple[List[float], int]] = []  # (offset, frames carried) per offset

    def carry(self, target: List[float], share: float = 1.0) -> List[float]:
        """`target` plus `share` of the carried offsets, each aged by this frame's travel."""
        out = list(target)
        kept = []
        for v, age in self.carried:
            b = share * self.blend[age]
            out = [out[0] + b * v[0], out[1] + b * v[1], out[2] + b * v[2]]
            if age + 1 < len(self.blend):
                kept.append((v, age + 1))
        self.carried = kept
        return out

    def limit(self, want: List[float]) -> List[float]:
        """A free joint's place: `want`, unless its step would change by more than `accel`; the excess
        is carried from the next frame on."""
        if self.shown is None:
            return want
        dv = [want[i] - self.shown[i] - self.step[i] for i in range(3)]
        size = math.sqrt(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2])
        if size <= self.accel:
            return want
        c = 1.0 - self.accel / size
        excess = [c * dv[i] for i in range(3)]
        self.carried.append(([-e for e in excess], 0))
        return [want[i] - excess[i] for i in range(3)]

    def show(self, point: List[float]) -> None:
        if self.shown is not None:
            self.step = [point[i] - self.shown[i] for i in range(3)]
        self.shown = point


def _hang(anchor: List[float], pitch: float, ex: float, ez: float, along: float, up: float) -> List[float]:
    """The ankle of a foot pitched by `pitch`, heading (ex, ez), whose point `along` the foot bone and
    `up` the foot's up from the ankle stands on `anchor`."""
    c, s = math.cos(pitch), math.sin(pitch)
    forward = along * c - up * s
    rise = along * s + up * c
    return [anchor[0] - forward * ex, anchor[1] - rise, anchor[2] - forward * ez]


def _foot_frame_table(rel: np.ndarray, geo: FootGeometry) -> list:
    """Per foot, per frame: (foot length, heading x, heading z, pitch, flat pitch) as plain floats."""
    out = []
    for _, _, ankle, toe in LEGS:
        v = rel[:, toe - 1] - rel[:, ankle - 1]
        length = np.linalg.norm(v, axis=-1)
        horizontal = np.hypot(v[:, 0], v[:, 2])
        ok = horizontal > 1e-9
        ex = np.where(ok, v[:, 0] / np.where(ok, horizontal, 1.0), 0.0)
        ez = np.where(ok, v[:, 2] / np.where(ok, horizontal, 1.0), 1.0)
        pitch = np.arctan2(v[:, 1], horizontal)
        flat = np.arctan2(geo.heel[1] - geo.ball[1], length + geo.ball[0] - geo.heel[0])
        out.append(np.stack([length, ex, ez, pitch, flat], -1).tolist())
    return out


def estimate_floor(model_root: np.ndarray, rel: np.ndarray, loads: np.ndarray, ref: np.ndarray,
                   params: ContactParams, geo: FootGeometry) -> float:
    """Height of the floor in a Motion's frame: the median height of the heel points over the frames
    their heel is loaded (the lowest heel or ball point's 5th percentile when no heel is)."""
    heel, ball = contact_points(rel, geo)
    heel_y = model_root[:, None, 1] + heel[:, :, 1]  # [F, 2]
    loaded = loads[:, :, 0] > params.on * ref[None]
    if loaded.any():
        return float(np.median(heel_y[loaded]))
    ball_y = model_root[:, None, 1] + ball[:, :, 1]
    return float(np.percentile(np.minimum(heel_y, ball_y).min(axis=1), 5))


def _unit(v: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12), n[..., 0]


def two_bone_ik(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray, target: np.ndarray,
                forward: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Knee and ankle [N, 3] reaching for target [N, 3], thigh and shin keeping their lengths.

    The knee keeps its hinge: it bends about the axis normal to the plane of the leg it had (hip,
    knee, ankle), the same way round; a straight leg bends towards `forward` [N, 3]. A target out of
    reach is approached along its direction."""
    l1 = np.linalg.norm(knee - hip, axis=-1)
    l2 = np.linalg.norm(ankle - knee, axis=-1)
    axis0, _ = _unit(ankle - hip)
    bend = (knee - hip) - np.einsum("ni,ni->n", knee - hip, axis0)[:, None] * axis0
    straight = np.linalg.norm(bend, axis=-1) < 1e-6
    bend = np.where(straight[:, None], 1e-4 * forward, bend)  # a straight leg has no bend of its own
    hinge = np.cross(axis0, bend)
    u, d = _unit(target - hip)
    eps = 1e-6
    d = np.clip(d, np.abs(l1 - l2) + eps, l1 + l2 - eps)
    p = np.cross(hinge, u)
    p, plen = _unit(p)
    # a target along the hinge itself: keep the old bend direction, made perpendicular to the new axis
    fallback, _ = _unit(bend - np.einsum("ni,ni->n", bend, u)[:, None] * u)
    p = np.where(plen[:, None] > 1e-9 * np.maximum(np.linalg.norm(hinge, axis=-1), 1e-30)[:, None], p, fallback)
    cos = np.clip((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d), -1.0, 1.0)
    sin = np.sqrt(1.0 - cos * cos)
    new_knee = hip + l1[:, None] * (cos[:, None] * u + sin[:, None] * p)
    reach = hip + d[:, None] * u
    shin, _ = _unit(reach - new_knee)
    return new_knee, new_knee + l2[:, None] * shin


def _pin_legs(rel: np.ndarray, root: np.ndarray, active: np.ndarray, want: np.ndarray,
              toe_w: np.ndarray, ball_anchor: np.ndarray, geo: FootGeometry) -> np.ndarray:
    """Relative joints with each active leg reaching its ankle's place `want` (world) and a loaded ball
    turned onto its anchor (vectorised over frames)."""
    out = rel.copy()
    side = rel[:, 0] - rel[:, 4]  # LeftUpLeg - RightUpLeg
    forward, _ = _unit(np.cross(side, _UP))
    for k, (hip, knee, ankle, toe) in enumerate(LEGS):
        f = np.nonzero(active[:, k])[0]
        if not len(f):
            continue
        h, kn, a, t = rel[f, hip - 1], rel[f, knee - 1], rel[f, ankle - 1], rel[f, toe - 1]
        new_knee, new_ankle = two_bone_ik(h, kn, a, want[f, k] - root[f], forward[f])
        length = np.linalg.norm(t - a, axis=-1)
        u, nrm = foot_frames(a, t)
        # turn the foot about its lateral axis so that the ball point lands on its anchor
        q = ball_anchor[f, k] - root[f] - new_ankle
        along = length + geo.ball[0]
        phi = np.arctan2(np.sum(q * nrm, -1), np.sum(q * u, -1)) - np.arctan2(geo.ball[1], along)
        phi = toe_w[f, k] * np.arctan2(np.sin(phi), np.cos(phi))
        u2 = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * nrm
        out[f, knee - 1] = new_knee
        out[f, ankle - 1] = new_ankle
        out[f, toe - 1] = new_ankle + length[:, None] * u2
    return out


def _toes_above_floor(rel: np.ndarray, root: np.ndarray, toe_clear: float) -> None:
    """Turn any foot bone whose toe joint would sink below its standing height up about the ankle,
    in place (its length kept): a toe never goes through the floor."""
    for _, _, ankle, toe in LEGS:
        a, t = rel[:, ankle - 1], rel[:, toe - 1]
        low = root[:, 1] + t[:, 1] < toe_clear
        if not low.any():
            continue
        a, t = a[low], t[low]
        v = t - a
        length = np.linalg.norm(v, axis=-1)
        want_y = np.clip(toe_clear - root[low, 1] - a[:, 1], -length, length)  # toe height above the ankle
        horizontal = np.hypot(v[:, 0], v[:, 2])
        scale = np.sqrt(np.maximum(length * length - want_y * want_y, 0.0)) / np.maximum(horizontal, 1e-12)
        rel[np.nonzero(low)[0], toe - 1] = a + np.stack([v[:, 0] * scale, want_y, v[:, 2] * scale], -1)


def _with_contact(motion: Motion, root: np.ndarray, rel: np.ndarray, contact: np.ndarray,
                  lock: np.ndarray, mode: str = "on") -> Motion:
    root32 = np.asarray(root, F32)
    rel32 = np.asarray(rel, F32)
    joints = np.concatenate([root32[:, None], root32[:, None] + rel32], axis=1)
    info = dict(motion.info)
    info["contact"] = mode
    return Motion(joints, root32, rel32, np.asarray(motion.poses_normalized, F32), fps=motion.fps,
                  start=motion.start, info=info, contact=contact, lock=np.asarray(lock, F32))


def apply_contact(motion: Motion, insole: np.ndarray, *, params: Optional[ContactParams] = None,
                  loads: Optional[np.ndarray] = None, ins: Optional[InsTrack] = None) -> Motion:
    """The offline stage: reference forces and floor from the whole clip, then one causal pass
    (`ins`: the insoles' INS steps guide the root, contact_ins.py)."""
    p = params or ContactParams()
    ld = foot_loads(insole) if loads is None else np.asarray(loads, np.float64)
    if ld.shape != (len(motion), 2, 3):
        raise S2MError(f"contact stage: {len(motion)} poses but loads for {ld.shape[0]} frames")
    ref = np.maximum(np.percentile(ld[:, :, 2], p.percentile, axis=0), 1e-6)
    stage = ContactStage(p, reference=ref, ins=ins)
    return stage.process(motion, insole, ld)


# ---- consistency metrics (no ground truth needed) ---------------------------------------------------

LOW_M = 0.03  # a foot is low within this height above the floor (its lower joint, less clearance)
SLOW_M_S = 0.15  # and slow below this horizontal speed (its slower joint)


def _horizontal_speed(joints: np.ndarray, joint: int, fps: float) -> np.ndarray:
    """[F] horizontal speed of one joint (m/s); frame 0 repeats frame 1."""
    v = np.linalg.norm(np.diff(joints[:, joint, [0, 2]], axis=0), axis=-1) * fps
    return np.concatenate([v[:1], v]) if len(v) else np.zeros(len(joints))


def skate(joints: np.ndarray, insole: np.ndarray, fps: float = 30.0) -> float:
    """Median horizontal ankle speed (cm/s) over both feet's stance frames (total force above 15 %
    of its 95th percentile)."""
    j = np.asarray(joints, np.float64)
    stance = stance_mask(insole)
    speeds = [_horizontal_speed(j, leg[2], fps)[stance[:, k]] for k, leg in enumerate(LEGS)]
    s = np.concatenate(speeds)
    return float(np.median(s) * 100.0) if len(s) else float("nan")


def motion_floor(joints: np.ndarray, insole: np.ndarray) -> float:
    """The floor a motion stands on: the median over stance frames of the loaded foot's lower joint
    less its clearance (so a raw Motion, hips at y = 0, is judged against its own floor)."""
    j = np.asarray(joints, np.float64)
    rel = j[:, 1:] - j[:, :1]
    ankle_clear, toe_clear = clearances(leg_scale(rel))
    stance = stance_mask(insole)
    sole = [np.minimum(j[:, a, 1] - ankle_clear, j[:, t, 1] - toe_clear)[stance[:, k]]
            for k, (_, _, a, t) in enumerate(LEGS)]
    s = np.concatenate(sole)
    return float(np.median(s)) if len(s) else 0.0


def contact_agreement(joints: np.ndarray, insole: np.ndarray, fps: float = 30.0) -> float:
    """Share of stance frames (both feet) whose foot is low (within LOW_M of the motion's floor) and
    slow (its slower joint under SLOW_M_S), in %."""
    j = np.asarray(joints, np.float64)
    rel = j[:, 1:] - j[:, :1]
    ankle_clear, toe_clear = clearances(leg_scale(rel))
    floor = motion_floor(j, insole)
    stance = stance_mask(insole)
    good, count = 0, 0
    for k, (_, _, a, t) in enumerate(LEGS):
        low = np.minimum(j[:, a, 1] - ankle_clear, j[:, t, 1] - toe_clear) - floor < LOW_M
        slow = np.minimum(_horizontal_speed(j, a, fps), _horizontal_speed(j, t, fps)) < SLOW_M_S
        good += int((low & slow & stance[:, k]).sum())
        count += int(stance[:, k].sum())
    return 100.0 * good / max(count, 1)


def transition_frames(insole: np.ndarray) -> List[Tuple[int, int]]:
    """(frame, foot) where a foot's stance (metric definition) starts or ends."""
    stance = stance_mask(insole)
    out = []
    for k in range(2):
        for f in np.nonzero(stance[1:, k] != stance[:-1, k])[0] + 1:
            out.append((int(f), k))
    return out


def transition_jump(joints: np.ndarray, insole: np.ndarray, span: int = 3) -> float:
    """Largest per-frame displacement (cm) of a foot's ankle or toe joint within `span` frames of
    one of its stance transitions."""
    j = np.asarray(joints, np.float64)
    worst = 0.0
    step = np.zeros((len(j), 22))
    step[1:] = np.linalg.norm(np.diff(j, axis=0), axis=-1)
    for f, k in transition_frames(insole):
        _, _, a, t = LEGS[k]
        lo, hi = max(1, f - span), min(len(j), f + span + 1)
        if hi > lo:
            worst = max(worst, float(step[lo:hi, [a, t]].max()))
    return worst * 100.0


def bone_length_error(before: np.ndarray, after: np.ndarray) -> float:
    """Largest change (m) of any bone's length between two poses of the same frames [F, 22, 3]."""
    from .skeleton import PARENTS
    b = np.asarray(before, np.float64)
    a = np.asarray(after, np.float64)
    rb, ra = b - b[:, :1], a - a[:, :1]  # root-relative: exact bone vectors whatever the root's size
    idx = np.arange(1, 22)
    par = np.asarray(PARENTS[1:])
    lb = np.linalg.norm(rb[:, idx] - rb[:, par], axis=-1)
    la = np.linalg.norm(ra[:, idx] - ra[:, par], axis=-1)
    return float(np.abs(la - lb).max()) if len(lb) else 0.0


def consistency(joints: np.ndarray, insole: np.ndarray, fps: float = 30.0) -> dict:
    """{"skate": cm/s, "agreement": %} of poses [F, 22, 3] against their insole frames [F, 50]."""
    return {"skate": skate(joints, insole, fps), "agreement": contact_agreement(joints, insole, fps)}


def format_consistency(stage: dict, raw: Optional[dict] = None) -> str:
    """'skate in stance 0.01 cm/s (raw 43.36) · contact agreement 77.0 % (raw 23.1)'."""
    sk = f"skate in stance {stage['skate']:.2f} cm/s" + (f" (raw {raw['skate']:.2f})" if raw else "")
    ag = f"contact agreement {stage['agreement']:.1f} %" + (f" (raw {raw['agreement']:.1f})" if raw else "")
    return f"{sk} · {ag}"


CONTACT_MODES = ("ins", "on", "off")


def add_contact_argument(parser: argparse.ArgumentParser) -> None:
    """`--contact ins|on|off`, shared by replay, run, demo and batch."""
    parser.add_argument("--contact", choices=CONTACT_MODES, default="ins",
                        help="contact stage: plant the feet the insoles say are down. ins (default): and move the "
                             "root by the insoles' own foot-mounted INS where the device-rate samples are there and "
                             "its strides pass its checks (OpenGo exports and session files in replay and batch, "
                             "demo's synthetic stream; live, from the strides seen so far), elsewhere (an .npz) "
                             "as on; on: the root follows the "
                             "planted feet and the network's steps; off: the network's raw output")
