"""Procedural locomotion on the 22-joint Step2Motion skeleton (docs/authors-model.md §1), numpy only.

A clip is built in three passes on one fine time grid (300 Hz, so that the 100 Hz device rate
and the 30 Hz model rate are both exact decimations):

1. controls: a schedule of segments (stand, walk, turn, jog, side step, stop) becomes smooth
   per-frame targets (forward and sideways speed, turn rate, "jogness"), integrated into a root
   path on the floor;
2. footsteps: a small planner follows that path and decides when each foot lifts and where it
   lands (under its hip at mid-stance), so a stance foot never slides;
3. kinematics: stance feet roll heel -> flat -> ball, swing feet follow Hermite arcs, the pelvis
   height is capped by leg reach (which makes the walking pelvis dip in double support), legs are
   solved by two-bone IK and the upper body (lean, counter-rotation, arm swing) sits on top.

World frame: metres, Y up; at heading 0 the body faces +Z and its left is +X.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import BridgeError

GRAVITY = 9.81  # m/s²
GRID_HZ = 300  # internal rate: 100 Hz and 30 Hz are exact decimations of it
LEAD_S = 4  # simulated before t = 0 (1 s standing, then the first segment) so clips start mid-gait
TAIL_S = 2  # simulated after the end, so finite differences and last steps are defined

JOINT_NAMES = (
    "Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "Spine", "Spine1", "Spine3", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
)
PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)
ANKLES = (3, 7)  # LeftFoot, RightFoot: L then R, like the insoles
TOES = (4, 8)

# Rest offsets (parent-relative, T-pose) as fractions of body height: the mean of the four
# UnderPressure subject skeletons, each divided by its own height (hips to head top).
_TEMPLATE = np.array([
    [0.0, 0.5588, 0.0],
    [0.0486, -0.0001, 0.0], [0.0, -0.2544, 0.0], [0.0, -0.2482, 0.0], [0.0, -0.0455, 0.1032],
    [-0.0486, -0.0001, 0.0], [0.0, -0.2544, 0.0], [0.0, -0.2482, 0.0], [0.0, -0.0455, 0.1032],
    [0.0, 0.0593, -0.0066], [0.0, 0.0660, 0.0], [0.0, 0.1202, 0.0032], [0.0, 0.0838, 0.0],
    [0.0, 0.0560, -0.0001],
    [0.0178, 0.0470, 0.0], [0.0826, 0.0, 0.0], [0.1749, 0.0, 0.0], [0.1436, 0.0, 0.0],
    [-0.0178, 0.0470, 0.0], [-0.0826, 0.0, 0.0], [-0.1749, 0.0, 0.0], [-0.1436, 0.0, 0.0],
])
_HEAD_TOP = 0.0560  # head end site above the Head joint
_LEG_JOINTS = (1, 2, 3, 4, 5, 6, 7, 8)

SEGMENT_KINDS = ("stand", "walk", "turn", "jog", "side_step", "stop")


# ----------------------------------------------------------------------------- rotations


def rot_x(a: np.ndarray) -> np.ndarray:
    """[N] angles (rad) -> [N, 3, 3] rotations about +X (positive pitches +Z towards -Y)."""
    a = np.asarray(a, np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(a.shape + (3, 3))


def rot_y(a: np.ndarray) -> np.ndarray:
    """[N] angles (rad) -> [N, 3, 3] rotations about +Y (positive turns +Z towards +X, the left)."""
    a = np.asarray(a, np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(a.shape + (3, 3))


def rot_z(a: np.ndarray) -> np.ndarray:
    """[N] angles (rad) -> [N, 3, 3] rotations about +Z."""
    a = np.asarray(a, np.float64)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))


def _apply(rot: np.ndarray, vec: np.ndarray) -> np.ndarray:
    # [..., 3, 3] x [..., 3] -> [..., 3]
    return np.einsum("...ij,...j->...i", rot, vec)


def _forward(yaw: np.ndarray) -> np.ndarray:
    # [N] heading -> [N, 3] unit forward vector on the floor
    return np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], -1)


def _left(yaw: np.ndarray) -> np.ndarray:
    # [N] heading -> [N, 3] unit vector to the body's left
    return np.stack([np.cos(yaw), np.zeros_like(yaw), -np.sin(yaw)], -1)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _hermite(p0: np.ndarray, m0: np.ndarray, p1: np.ndarray, m1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Cubic Hermite on s in [0, 1]; m0/m1 are end slopes already scaled by the interval length."""
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1


def _hann_smooth(x: np.ndarray, width_s: float) -> np.ndarray:
    """Zero-phase smoothing with a Hann window, edges held (a step becomes an S-curve of width_s)."""
    n = max(3, int(round(width_s * GRID_HZ)) | 1)
    w = np.hanning(n + 2)[1:-1]
    w /= w.sum()
    pad = n // 2
    xp = np.concatenate([np.full(pad, x[0]), x, np.full(pad, x[-1])])
    return np.convolve(xp, w, mode="valid")


# ----------------------------------------------------------------------------- body


@dataclass(frozen=True)
class Body:
    """One synthetic person: skeleton offsets in metres and the derived foot geometry."""

    height: float  # m, floor to head top
    mass: float  # kg
    offsets: np.ndarray  # [22, 3] parent-relative rest offsets, metres

    @property
    def thigh(self) -> float:
        return float(np.linalg.norm(self.offsets[2]))

    @property
    def shin(self) -> float:
        return float(np.linalg.norm(self.offsets[3]))

    @property
    def hips_height(self) -> float:
        """Standing Hips height with straight legs (the template's hips offset, scaled)."""
        return float(self.offsets[0, 1])

    @property
    def ankle_height(self) -> float:
        return float(self.offsets[0, 1] + self.offsets[1, 1] + self.offsets[2, 1] + self.offsets[3, 1])

    def foot_points(self) -> dict:
        """Foot-frame points relative to the ankle joint (x left, y up, z forward), metres."""
        h, ha = self.height, self.ankle_height
        toe = self.offsets[4]
        return {
            "toe": toe.copy(),
            "heel": np.array([0.0, -ha, -0.030 * h]),  # heel contact under and behind the ankle
            "ball": np.array([0.0, -ha, toe[2]]),  # floor contact under the ToeBase joint
            "imu": np.array([0.0, -ha + 0.012 * h, 0.025 * h]),  # insole IMU, mid-foot, in the shoe
        }


def make_body(rng: np.random.Generator, height: Optional[float] = None) -> Body:
    """A random person (height 1.55-1.95 m unless given, BMI 19.5-27, legs +-3 % of the mean)."""
    if height is None:
        height = float(rng.uniform(1.55, 1.95))
    if not 1.0 <= height <= 2.5:
        raise BridgeError(f"height {height} m is outside 1.0..2.5 m: pass a body height in metres")
    leg_factor = float(rng.uniform(0.97, 1.03))
    bmi = float(rng.uniform(19.5, 27.0))
    frac = _TEMPLATE.copy()
    leg_part = frac[0, 1]  # hips height as a fraction of height
    torso_part = 1.0 - leg_part
    # Longer legs, shorter torso: the person keeps the requested height.
    torso_factor = (1.0 - leg_part * leg_factor) / torso_part
    frac[0] *= leg_factor
    frac[list(_LEG_JOINTS)] *= leg_factor
    frac[9:] *= torso_factor
    return Body(height=height, mass=bmi * height * height, offsets=frac * height)


# ----------------------------------------------------------------------------- segments


@dataclass(frozen=True)
class Segment:
    """One stretch of a clip. Speeds in m/s (side_speed > 0 steps to the left), turn_rate rad/s
    (> 0 turns left)."""

    kind: str
    duration_s: float
    speed: float = 0.0
    side_speed: float = 0.0
    turn_rate: float = 0.0


SegmentSpec = Union[Segment, Tuple[str, float]]
_KIND_LIST = ", ".join(SEGMENT_KINDS)


def random_segment(kind: str, duration_s: float, rng: np.random.Generator) -> Segment:
    """A segment of `kind` with its speed / turn drawn from the ranges of the synthetic data."""
    if kind == "walk":
        return Segment(kind, duration_s, speed=rng.uniform(0.8, 1.6), turn_rate=rng.uniform(-0.08, 0.08))
    if kind == "turn":
        total = np.radians(rng.uniform(45.0, 180.0)) * rng.choice([-1.0, 1.0])
        rate = float(np.clip(total / duration_s, -0.9, 0.9))
        return Segment(kind, duration_s, speed=rng.uniform(0.8, 1.4), turn_rate=rate)
    if kind == "jog":
        return Segment(kind, duration_s, speed=rng.uniform(2.2, 2.9), turn_rate=rng.uniform(-0.05, 0.05))
    if kind == "side_step":
        return Segment(kind, duration_s, side_speed=rng.uniform(0.3, 0.6) * rng.choice([-1.0, 1.0]))
    return Segment(kind, duration_s)  # stand, stop


_DURATIONS = {
    "stand": (1.5, 4.0), "walk": (4.0, 9.0), "turn": (2.5, 6.0),
    "jog": (4.0, 8.0), "side_step": (2.0, 4.0), "stop": (1.8, 2.8),
}
_WEIGHTS = {"stand": 0.08, "walk": 0.30, "turn": 0.22, "jog": 0.13, "side_step": 0.10, "stop": 0.17}


def random_segments(duration_s: float, rng: np.random.Generator) -> list:
    """A random sequence of segments covering at least duration_s (no kind twice in a row)."""
    out: list = []
    total, prev = 0.0, ""
    while total < duration_s:
        still = ("stand", "stop")
        kinds = [k for k in SEGMENT_KINDS if k != prev and not (prev in still and k in still)]
        if not out:
            kinds = [k for k in kinds if k not in ("stand", "stop")]
        p = np.array([_WEIGHTS[k] for k in kinds])
        kind = str(rng.choice(kinds, p=p / p.sum()))
        seg = random_segment(kind, float(rng.uniform(*_DURATIONS[kind])), rng)
        out.append(seg)
        total += seg.duration_s
        prev = kind
    return out


@dataclass(frozen=True)
class Style:
    """How one person walks, beside the schedule: factors on the generator's nominal gait.

    The nominal gait (1.0 everywhere) is one typical adult; `random_style` draws the spread seen
    between people and between sessions (cadence at a given speed, foot lift, step width, how long
    a foot stays loaded)."""

    cadence: float = 1.0  # x strides per second at a given speed
    lift: float = 1.0  # x swing clearance
    width: float = 1.0  # x step width
    duty: float = 0.0  # + stance fraction of a stride
    heel: float = 1.0  # x heel-strike pitch and heel-rocker time
    early: float = 0.0  # extra ankle rise early in swing (the foot pulled up after toe-off), x clearance


def random_style(rng: np.random.Generator) -> Style:
    return Style(cadence=float(rng.uniform(0.8, 1.12)), lift=float(rng.uniform(0.7, 1.5)),
                 width=float(rng.uniform(0.7, 1.3)), duty=float(rng.uniform(-0.01, 0.03)),
                 heel=float(rng.uniform(0.7, 1.3)), early=float(rng.uniform(0.0, 1.5)))


def walkway_segments(duration_s: float, rng: np.random.Generator) -> list:
    """A walkway session: straight walks at one chosen pace, 180-degree turns at the ends, and now
    and then a long stand (as in gait labs and corridor recordings)."""
    pace = float(rng.uniform(0.5, 2.0))
    out: list = []
    total, sign = 0.0, float(rng.choice([-1.0, 1.0]))
    while total < duration_s:
        length = float(rng.uniform(4.0, 14.0))
        speed = float(np.clip(pace * rng.uniform(0.92, 1.08), 0.45, 2.1))
        out.append(Segment("walk", length, speed=speed, turn_rate=float(rng.uniform(-0.02, 0.02))))
        turn_s = float(rng.uniform(1.6, 3.2))
        out.append(Segment("turn", turn_s, speed=float(rng.uniform(0.3, 0.6)), turn_rate=sign * np.pi / turn_s))
        if rng.random() < 0.5:
            sign = -sign
        total += length + turn_s
        if rng.random() < 0.2:
            stand = float(rng.uniform(2.0, 10.0))
            out.append(Segment("stand", stand))
            total += stand
    return out


def field_segments(duration_s: float, rng: np.random.Generator) -> list:
    """random_segments with walks at 0.5-2 m/s and turns at 0.4-1.5 m/s; a walkway session
    (`walkway_segments`) in a third of the clips."""
    if rng.random() < 1 / 3:
        return walkway_segments(duration_s, rng)
    return [field_pace(seg, rng) for seg in random_segments(duration_s, rng)]


def field_pace(seg: Segment, rng: np.random.Generator) -> Segment:
    """A walk at 0.5-2 m/s or a turn at 0.4-1.5 m/s in place of the nominal ranges; others as they are."""
    if seg.kind == "walk":
        return Segment("walk", seg.duration_s, speed=float(rng.uniform(0.5, 2.0)), turn_rate=seg.turn_rate)
    if seg.kind == "turn":
        return Segment("turn", seg.duration_s, speed=float(rng.uniform(0.4, 1.5)), turn_rate=seg.turn_rate)
    return seg


def resolve_segments(segments: Sequence[SegmentSpec], rng: np.random.Generator) -> list:
    """User segments (Segment or (kind, duration_s)) -> Segments, random speeds for the tuples."""
    out = []
    for i, spec in enumerate(segments):
        seg = spec if isinstance(spec, Segment) else None
        if seg is None:
            try:
                kind, duration = spec  # type: ignore[misc]
                seg = random_segment(str(kind), float(duration), rng) if kind in SEGMENT_KINDS else None
            except (TypeError, ValueError):
                raise BridgeError(
                    f"segment {i}: {spec!r} is not a Segment or a (kind, duration_s) pair"
                ) from None
            if seg is None:
                raise BridgeError(f"segment {i}: unknown kind {kind!r}: use one of {_KIND_LIST}")
        if seg.kind not in SEGMENT_KINDS:
            raise BridgeError(f"segment {i}: unknown kind {seg.kind!r}: use one of {_KIND_LIST}")
        if not seg.duration_s > 0:
            raise BridgeError(f"segment {i} ({seg.kind}): duration {seg.duration_s} s must be > 0")
        out.append(seg)
    if not out:
        raise BridgeError("segments is empty: give at least one (kind, duration_s)")
    return out


# ----------------------------------------------------------------------------- controls


@dataclass
class Controls:
    """Smooth per-frame targets on the internal grid, and the root path they integrate to."""

    t: np.ndarray  # [T] s, clip time (negative during the lead-in)
    label: np.ndarray  # [T] int index into SEGMENT_KINDS
    v_fwd: np.ndarray  # [T] m/s along the heading
    v_side: np.ndarray  # [T] m/s to the left
    turn: np.ndarray  # [T] rad/s
    jog: np.ndarray  # [T] 0..1
    side: np.ndarray  # [T] 0..1, how much of the motion is side-stepping
    heading: np.ndarray  # [T] rad
    root: np.ndarray  # [T, 3] planned root on the floor (y = 0)

    @property
    def speed(self) -> np.ndarray:
        return np.hypot(self.v_fwd, self.v_side)


def make_controls(segments: Sequence[Segment], duration_s: float, heading0: float) -> Controls:
    """Piecewise-constant segment targets -> smooth controls (1 s transitions) and root path."""
    dt = 1.0 / GRID_HZ
    n = int(round((LEAD_S + duration_s + TAIL_S) * GRID_HZ))
    t = np.arange(n) * dt - LEAD_S
    # Schedule: 1 s of standing, the first segment started 3 s early, the last one held to the end.
    starts = np.cumsum([0.0] + [s.duration_s for s in segments[:-1]])
    idx = np.searchsorted(starts, t, side="right") - 1
    idx = np.clip(idx, 0, len(segments) - 1)
    standing_lead = t < 1.0 - LEAD_S

    def per_frame(values: list) -> np.ndarray:
        out = np.asarray(values, np.float64)[idx]
        out[standing_lead] = 0.0
        return out

    kinds = [SEGMENT_KINDS.index(s.kind) for s in segments]
    label = np.asarray(kinds)[idx]
    label[standing_lead] = SEGMENT_KINDS.index("stand")
    v_fwd = per_frame([s.speed if s.kind in ("walk", "turn", "jog") else 0.0 for s in segments])
    v_side = per_frame([s.side_speed if s.kind == "side_step" else 0.0 for s in segments])
    turn = per_frame([s.turn_rate if s.kind in ("walk", "turn", "jog") else 0.0 for s in segments])
    jog = per_frame([1.0 if s.kind == "jog" else 0.0 for s in segments])
    side = per_frame([1.0 if s.kind == "side_step" else 0.0 for s in segments])
    v_fwd, v_side, turn, jog, side = (_hann_smooth(x, 1.0) for x in (v_fwd, v_side, turn, jog, side))
    heading = heading0 + np.cumsum(turn) * dt
    vel = v_fwd[:, None] * _forward(heading) + v_side[:, None] * _left(heading)  # [T, 3]
    root = np.cumsum(vel, axis=0) * dt
    return Controls(t, label, v_fwd, v_side, turn, jog, side, heading, root)


@dataclass
class GaitParams:
    """Per-frame gait parameters derived from the controls and the body (all [T])."""

    period: np.ndarray  # s between consecutive heel strikes (half a stride)
    duty: np.ndarray  # stance fraction of a stride (> 0.5 walking, < 0.5 jogging: flight)
    width: np.ndarray  # m, foot centre to the path, sideways
    toe_out: np.ndarray  # rad
    theta_strike: np.ndarray  # rad, toe-up pitch at heel strike
    theta_off: np.ndarray  # rad (< 0), toe-down pitch at toe-off
    heel_roll: np.ndarray  # s, heel strike -> foot flat
    heel_rise: np.ndarray  # s, heel off -> toe-off
    clearance: np.ndarray  # m, extra ankle lift at mid-swing
    load_ramp: np.ndarray  # s, how long a foot takes to take / give its weight share


def gait_params(c: Controls, body: Body, style: Optional[Style] = None) -> GaitParams:
    st = style or Style()
    v = np.clip(c.speed, 0.0, 3.2)
    j, sd = c.jog, c.side
    walk_v = np.clip(v, 0.0, 1.8)
    size = body.height / 1.75

    def mix(walk: np.ndarray, jog: np.ndarray, side: np.ndarray) -> np.ndarray:
        return ((1 - j) * walk + j * jog) * (1 - sd) + side * sd

    # Cadence grows with speed; taller people take slower strides.
    stride_hz = mix(np.maximum(0.8, 0.55 + 0.31 * walk_v), 0.95 + 0.17 * v, np.full_like(v, 1.1))
    stride_hz = stride_hz / np.sqrt(size) * st.cadence
    if style is not None:  # a slow cadence at a fast pace would ask for strides no leg makes
        stride_hz = np.maximum(stride_hz, v / (1.1 * body.height))
    walk_duty = 0.62 - 0.03 * np.clip(walk_v - 0.8, 0.0, 0.8) / 0.8
    duty = mix(walk_duty + st.duty, np.full_like(v, 0.37), np.full_like(v, 0.6))
    stride = 1.0 / stride_hz
    # Side steps open the stance by half a step on each side, so the trailing foot closes up to
    # the leading one instead of crossing it.
    width = body.height * mix(np.full_like(v, 0.045), np.full_like(v, 0.03), np.full_like(v, 0.06))
    width = width * st.width + np.abs(c.v_side) * stride / 4
    return GaitParams(
        period=stride / 2,
        duty=duty,
        width=width,
        toe_out=np.radians(mix(np.full_like(v, 7.0), np.full_like(v, 4.0), np.full_like(v, 3.0))),
        theta_strike=np.radians(mix(12.0 + 5.0 * walk_v, np.full_like(v, 8.0), np.full_like(v, 2.0))) * st.heel,
        theta_off=-np.radians(mix(30.0 + 10.0 * walk_v, np.full_like(v, 45.0), np.full_like(v, 10.0))),
        heel_roll=stride * mix(np.full_like(v, 0.09), np.full_like(v, 0.04), np.full_like(v, 0.03)) * st.heel,
        heel_rise=stride * mix(np.full_like(v, 0.26), np.full_like(v, 0.2), np.full_like(v, 0.15)),
        clearance=size * mix(0.02 + 0.015 * walk_v, np.full_like(v, 0.08), np.full_like(v, 0.03)) * st.lift,
        load_ramp=stride * mix(np.full_like(v, 0.11), np.full_like(v, 0.02), np.full_like(v, 0.1)),
    )


# ----------------------------------------------------------------------------- footsteps


@dataclass
class Steps:
    """Footsteps of one foot; index 0 is the initial standing placement, the last a sentinel."""

    strike: np.ndarray  # [K] s
    toe_off: np.ndarray  # [K] s (lift-off that starts the swing ending at strike)
    centre: np.ndarray  # [K, 3] landing placement of the foot centre (y = 0)
    yaw: np.ndarray  # [K] rad
    theta_strike: np.ndarray  # [K]
    theta_off: np.ndarray  # [K] pitch at the toe-off that starts this step
    heel_roll: np.ndarray  # [K]
    heel_rise: np.ndarray  # [K] heel rise that ends the previous stance
    clearance: np.ndarray  # [K]
    load_ramp: np.ndarray  # [K]


_FAR = 1e9


def plan_steps(c: Controls, g: GaitParams, rng: np.random.Generator) -> Tuple[Steps, Steps]:
    """Decide every lift-off and landing: feet land under their hip at mid-stance."""
    dt = 1.0 / GRID_HZ
    n = len(c.t)
    sides = (1.0, -1.0)  # L is on the +left side
    moving = (c.speed > 0.05) | (np.abs(c.turn) > 0.12)

    def at(time: float) -> int:
        return int(np.clip(round((time - c.t[0]) / dt), 0, n - 1))

    def target(foot: int, i: Union[int, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
        centre = c.root[i] + (sides[foot] * g.width[i])[..., None] * _left(c.heading[i])
        return centre, c.heading[i] + sides[foot] * g.toe_out[i]

    def deviates(foot: int, placed: Tuple[np.ndarray, float], i: Union[int, np.ndarray]) -> np.ndarray:
        centre, yaw = target(foot, i)
        dist = np.linalg.norm(centre - placed[0], axis=-1)
        dyaw = np.abs(np.angle(np.exp(1j * (yaw - placed[1]))))
        return (dist > 0.03) | (dyaw > np.radians(10.0))

    rec: Tuple[list, list] = ([], [])
    planted = [target(f, 0) for f in (0, 1)]
    for f in (0, 1):
        rec[f].append((-_FAR, -_FAR, planted[f][0], planted[f][1], 0.0, 0.0, 1e-3, 1e-3, 0.0, 0.1))
    last_strike = [-_FAR, -_FAR]
    t_end = c.t[-1] - 0.5
    i_search, in_bout, prev_foot, prev_strike = 0, False, 0, -_FAR
    while True:
        if not in_bout:
            need = moving[i_search:] | deviates(0, planted[0], np.arange(i_search, n))
            need |= deviates(1, planted[1], np.arange(i_search, n))
            if not need.any():
                break
            i = i_search + int(np.argmax(need))
            ahead = at(c.t[i] + 0.6)
            lead = np.array([np.linalg.norm(target(f, ahead)[0] - planted[f][0]) for f in (0, 1)])
            lead += 0.05 * np.sign(c.v_side[ahead]) * np.array(sides) + 1e-3 * rng.standard_normal(2)
            foot = int(np.argmax(lead))
            t_off = max(c.t[i], last_strike[foot] + 0.2)
            t_strike = t_off + (1 - g.duty[i]) * 2 * g.period[i]
        else:
            foot = 1 - prev_foot
            i = at(prev_strike)
            t_strike = prev_strike + g.period[i]
            t_off = max(t_strike - (1 - g.duty[i]) * 2 * g.period[i], last_strike[foot] + 0.15)
            t_strike = max(t_strike, t_off + 0.12)
        i_off, i_strike = at(t_off), at(t_strike)
        i_mid = at(t_strike + g.duty[i_strike] * g.period[i_strike])
        centre, yaw = target(foot, i_mid)
        rec[foot].append((
            t_strike, t_off, centre, float(yaw), g.theta_strike[i_strike], g.theta_off[i_off],
            g.heel_roll[i_strike], g.heel_rise[i_off], g.clearance[i_strike], g.load_ramp[i_strike],
        ))
        planted[foot] = (centre, float(yaw))
        last_strike[foot] = t_strike
        prev_foot, prev_strike = foot, t_strike
        if t_strike > t_end:
            break
        # Keep stepping while the other foot would not be under its hip at its next mid-stance.
        nxt = t_strike + g.period[i_strike] * (1 + g.duty[i_strike])
        in_bout = bool(deviates(1 - foot, planted[1 - foot], at(nxt)))
        i_search = at(t_strike + 0.3)

    out = []
    for f in (0, 1):
        rec[f].append((_FAR, _FAR, planted[f][0], planted[f][1], 0.0, 0.0, 1e-3, 1e-3, 0.0, 0.1))
        cols = list(zip(*rec[f]))
        out.append(Steps(
            strike=np.array(cols[0]), toe_off=np.array(cols[1]), centre=np.array(cols[2]),
            yaw=np.array(cols[3]), theta_strike=np.array(cols[4]), theta_off=np.array(cols[5]),
            heel_roll=np.array(cols[6]), heel_rise=np.array(cols[7]), clearance=np.array(cols[8]),
            load_ramp=np.array(cols[9]),
        ))
    return out[0], out[1]


# ----------------------------------------------------------------------------- feet


@dataclass
class FootTrack:
    """One foot over the internal grid."""

    ankle: np.ndarray  # [T, 3]
    rot: np.ndarray  # [T, 3, 3] foot frame (x left, y up, z forward) -> world
    yaw: np.ndarray  # [T]
    contact: np.ndarray  # [T] bool
    load: np.ndarray  # [T] 0..1 envelope of how much weight this foot can take
    roll: np.ndarray  # [T] 0 heel strike .. 0.2 flat .. 0.5 heel off .. 1 toe-off; 0 in swing


def foot_rotation(yaw: np.ndarray, theta: np.ndarray, sign: float) -> np.ndarray:
    """[N] yaw, pitch (toe up > 0) -> [N, 3, 3] foot frame -> world.

    The foot also rolls with its pitch: toes up, outer edge down (landing on the outer heel);
    toes down, rolling over the big toe. The recordings' swing-phase roll rates agree in sign.
    sign is +1 for the left foot (whose outer edge is +X), -1 for the right.
    """
    inversion = 0.12 * theta
    return rot_y(yaw) @ rot_x(-theta) @ rot_z(-sign * inversion)


def _pivot_ankle(flat_ankle: np.ndarray, yaw: np.ndarray, theta: np.ndarray, pivot: np.ndarray,
                 sign: float) -> np.ndarray:
    """Ankle of a foot pitched by theta (toe up > 0) about a floor point fixed at its flat place."""
    # pivot: [N, 3] foot-frame point relative to the ankle; [N] angles -> [N, 3]
    pivot_world = flat_ankle + _apply(rot_y(yaw), pivot)
    return pivot_world - _apply(foot_rotation(yaw, theta, sign), pivot)


def foot_track(steps: Steps, t: np.ndarray, body: Body, sign: float, early: float = 0.0) -> FootTrack:
    """Evaluate stance rolls and swing arcs of one foot (sign +1 left, -1 right) at the grid times.

    early: an extra rise of the ankle peaking a third into the swing, x the step's clearance."""
    pts = body.foot_points()
    heel, ball = pts["heel"], pts["ball"]
    centre_z = 0.5 * (heel[2] + ball[2])
    # Flat ankle of every placement: the foot centre sits on the planned point.
    flat = steps.centre - _apply(rot_y(steps.yaw), np.array([0.0, 0.0, centre_z]))
    flat[:, 1] += body.ankle_height
    k_all = len(steps.strike)
    # Stance k runs strike[k] .. toe_off[k+1]; roll phases are shrunk to fit short stances.
    dur = np.append(steps.toe_off[1:] - steps.strike[:-1], _FAR)
    roll_in = steps.heel_roll.copy()
    rise_out = np.append(steps.heel_rise[1:], 1e-3)
    fit = np.minimum(1.0, 0.9 * dur / (roll_in + rise_out))
    roll_in, rise_out = roll_in * fit, rise_out * fit
    theta_end = np.append(steps.theta_off[1:], 0.0)  # pitch at the end of stance k

    # Swing ends (vectorised over steps j = 1..K-1): state at the previous toe-off and at strike.
    j = np.arange(1, k_all)
    eps = 1e-4
    balls = np.broadcast_to(ball, (len(j), 3))
    heels = np.broadcast_to(heel, (len(j), 3))
    th0, th1 = theta_end[j - 1], steps.theta_strike[j]
    rate0 = 2 * th0 / rise_out[j - 1]  # pitch rate leaving the ground
    rate1 = -2 * th1 / roll_in[j]  # pitch rate just after heel strike
    p0 = _pivot_ankle(flat[j - 1], steps.yaw[j - 1], th0, balls, sign)
    v0 = (p0 - _pivot_ankle(flat[j - 1], steps.yaw[j - 1], th0 - eps, balls, sign)) / eps * rate0[:, None]
    p1 = _pivot_ankle(flat[j], steps.yaw[j], th1, heels, sign)
    v1 = (_pivot_ankle(flat[j], steps.yaw[j], th1 + eps, heels, sign) - p1) / eps * rate1[:, None]

    k = np.searchsorted(steps.strike, t, side="right") - 1  # last strike at or before t
    k = np.clip(k, 0, k_all - 2)
    in_stance = t < steps.toe_off[k + 1]
    # --- stance
    t_in = t - steps.strike[k]
    t_left = steps.toe_off[k + 1] - t
    r_in, r_out = roll_in[k], rise_out[k]
    heel_phase = t_in < r_in
    rise_phase = (t_left < r_out) & ~heel_phase
    theta_st = np.where(heel_phase, steps.theta_strike[k] * (1 - t_in / r_in) ** 2, 0.0)
    theta_st = np.where(rise_phase, theta_end[k] * (1 - t_left / r_out) ** 2, theta_st)
    pivot = np.where(heel_phase[:, None], heel, ball)
    ankle_st = _pivot_ankle(flat[k], steps.yaw[k], theta_st, pivot, sign)
    flat0, flat1 = steps.strike[k] + r_in, steps.toe_off[k + 1] - r_out
    flat_len = np.maximum(flat1 - flat0, 1e-6)
    settle = np.minimum(0.1, flat_len)
    late = np.minimum(flat_len, 0.5)
    roll_flat = 0.2 + 0.3 * (
        np.clip((t - flat0) / settle, 0, 1) / 6 + 5 * np.clip((t - (flat1 - late)) / late, 0, 1) / 6
    )
    roll = np.where(heel_phase, 0.2 * t_in / r_in, roll_flat)
    roll = np.where(rise_phase, 1.0 - 0.5 * t_left / r_out, roll)
    ramp = steps.load_ramp[k]
    load = _smoothstep(t_in / ramp) * _smoothstep(t_left / ramp)
    # --- swing (step jn = k + 1, arrays above are indexed by jn - 1)
    jn = np.clip(k, 0, len(j) - 1)
    sw_len = steps.strike[k + 1] - steps.toe_off[k + 1]
    s = np.clip((t - steps.toe_off[k + 1]) / np.maximum(sw_len, 1e-6), 0.0, 1.0)
    bump = 16 * s * s * (1 - s) ** 2
    ankle_sw = _hermite(p0[jn], v0[jn] * sw_len[:, None], p1[jn], v1[jn] * sw_len[:, None], s[:, None])
    ankle_sw[:, 1] += steps.clearance[k + 1] * bump
    if early:
        ankle_sw[:, 1] += steps.clearance[k + 1] * early * s * s * (1 - s) ** 4 / ((1 / 3) ** 2 * (2 / 3) ** 4)
    # Landing with a reduced pitch rate: the foot slaps down after contact, not before.
    theta_sw = _hermite(th0[jn], rate0[jn] * sw_len, th1[jn], 0.3 * rate1[jn] * sw_len, s)
    yaw0, yaw1 = steps.yaw[k], steps.yaw[k + 1]
    # The swinging foot turns its toes out a little on the way (zero rate at both ends).
    yaw_sw = yaw0 + np.angle(np.exp(1j * (yaw1 - yaw0))) * _smoothstep(s)
    yaw_sw += sign * 0.09 * np.sin(np.pi * s) ** 2

    ankle = np.where(in_stance[:, None], ankle_st, ankle_sw)
    theta = np.where(in_stance, theta_st, theta_sw)
    yaw = np.where(in_stance, steps.yaw[k], yaw_sw)
    rot = foot_rotation(yaw, theta, sign)
    return FootTrack(
        ankle=ankle, rot=rot, yaw=yaw, contact=in_stance,
        load=np.where(in_stance, load, 0.0), roll=np.where(in_stance, roll, 0.0),
    )


# ----------------------------------------------------------------------------- body motion


def _step_phase(
    steps: Tuple[Steps, Steps], t: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phase between consecutive strikes of either foot.

    Returns u [T] in 0..1, the step period [T], the left-foot stride phase [T] in 0..1
    (0 = left heel strike) and the in-gait weight [T] (0 standing, 1 walking, smooth).
    """
    strikes = np.concatenate([steps[0].strike[1:-1], steps[1].strike[1:-1]])
    feet = np.concatenate([np.zeros(len(steps[0].strike) - 2), np.ones(len(steps[1].strike) - 2)])
    order = np.argsort(strikes)
    strikes, feet = strikes[order], feet[order]
    strikes = np.concatenate([[-_FAR], strikes, [_FAR]])
    feet = np.concatenate([[0.0], feet, [0.0]])
    k = np.searchsorted(strikes, t, side="right") - 1
    period = strikes[k + 1] - strikes[k]
    gait = (period < 1.0).astype(np.float64)
    period = np.where(gait > 0, period, 1.0)
    u = np.clip((t - strikes[k]) / period, 0.0, 1.0) * gait
    stride = (u + feet[k]) / 2  # right strike -> 0.5
    # Erode the in-gait mask by 0.25 s each side, then smooth over 0.5 s: the weight is C1 and
    # zero wherever u is undefined.
    half = int(0.25 * GRID_HZ)
    csum = np.concatenate([[0.0], np.cumsum(gait)])
    lo = np.clip(np.arange(len(t)) - half, 0, len(t))
    hi = np.clip(np.arange(len(t)) + half + 1, 0, len(t))
    eroded = ((csum[hi] - csum[lo]) >= (hi - lo) - 0.5).astype(np.float64)
    weight = np.clip(_hann_smooth(eroded, 0.5), 0.0, 1.0) * gait
    return u, period, stride, weight


def _jog_bounce(u: np.ndarray, period: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """Vertical offset of a bouncing body (half-sine ground force, ballistic flight), 0 at strike."""
    tc = contact * period
    tf = period - tc
    k = np.pi * period / (2 * tc)  # peak force / weight; the mean force over a step is the weight
    v0 = -0.5 * GRAVITY * tf
    s = u * period
    y_contact = v0 * s + GRAVITY * (k * tc / np.pi * (s - tc / np.pi * np.sin(np.pi * s / tc)) - s * s / 2)
    yc = v0 * tc + GRAVITY * (k * tc * tc / np.pi - tc * tc / 2)
    vc = v0 + GRAVITY * tf
    sf = s - tc
    y_flight = yc + vc * sf - GRAVITY * sf * sf / 2
    return np.where(s < tc, y_contact, y_flight)


def _smooth_below(x: np.ndarray, half_width_s: float) -> np.ndarray:
    """A smooth curve that never exceeds x: running minimum over +-w, then a 2w Hann average."""
    w = max(1, int(round(half_width_s * GRID_HZ)))
    padded = np.concatenate([np.full(w, x[0]), x, np.full(w, x[-1])])
    eroded = np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1).min(axis=1)
    return _hann_smooth(eroded, 2 * half_width_s)


def _two_bone_ik(
    hip: np.ndarray, target: np.ndarray, pole: np.ndarray, l1: float, l2: float
) -> Tuple[np.ndarray, np.ndarray]:
    """[T, 3] hip, ankle target, pole direction -> knee [T, 3] and the reachable ankle [T, 3]."""
    d_vec = target - hip
    d = np.linalg.norm(d_vec, axis=-1, keepdims=True)
    axis = d_vec / np.maximum(d, 1e-9)
    d = np.clip(d, abs(l1 - l2) + 1e-4, (l1 + l2) * (1 - 1e-6))
    a = (l1 * l1 - l2 * l2 + d * d) / (2 * d)
    h = np.sqrt(np.maximum(l1 * l1 - a * a, 0.0))
    bend = pole - np.sum(pole * axis, -1, keepdims=True) * axis
    bend /= np.maximum(np.linalg.norm(bend, axis=-1, keepdims=True), 1e-9)
    return hip + a * axis + h * bend, hip + d * axis


@dataclass
class GaitMotion:
    """Everything the sensor model needs, on the internal grid."""

    t: np.ndarray  # [T] s
    label: np.ndarray  # [T] index into SEGMENT_KINDS
    joints: np.ndarray  # [T, 22, 3]
    foot_rot: np.ndarray  # [T, 2, 3, 3] foot frame -> world, L then R
    contact: np.ndarray  # [T, 2] bool
    load: np.ndarray  # [T, 2] per-foot loading envelope
    roll: np.ndarray  # [T, 2] stance roll progress
    force: np.ndarray  # [T] N, total vertical ground force m (g + root acceleration)
    side: np.ndarray  # [T] 0..1 side-stepping
    gait: np.ndarray  # [T] 0 standing .. 1 in gait
    body: Body


def _pelvis_height(c: Controls, g: GaitParams, body: Body, feet: Sequence[FootTrack], root: np.ndarray,
                   yaw_pelvis: np.ndarray, u: np.ndarray, period: np.ndarray, in_gait: np.ndarray) -> np.ndarray:
    """[T] Hips height: a nominal bob (walking arcs, jogging bounce), capped by leg reach."""
    v = np.clip(c.speed, 0.0, 1.8)
    size = body.height / 1.75
    h_stand = body.hips_height - 0.004 * size  # knees just off straight
    u_low = np.clip(g.duty - 0.5, 0.0, 0.2)  # middle of double support
    bob_amp = (0.008 + 0.006 * v) * size
    walk_bob = bob_amp * (np.cos(2 * np.pi * u_low) - np.cos(2 * np.pi * (u - u_low)))  # 0 at strikes
    jog_bob = _jog_bounce(u, period, np.clip(2 * g.duty, 0.3, 0.95))
    nominal = h_stand - size * (0.006 * v * (1 - c.jog) + 0.045 * c.jog)
    # The step period changes at strikes; 50 ms of smoothing turns the resulting velocity kinks
    # into brief accelerations instead of one-sample spikes.
    nominal = _hann_smooth(nominal + in_gait * ((1 - c.jog) * walk_bob + c.jog * jog_bob), 0.05)
    reach = (body.thigh + body.shin) * 0.998
    ry_pelvis = rot_y(yaw_pelvis)
    caps = []
    for foot, hip_offset in zip(feet, (body.offsets[1], body.offsets[5])):
        hip_xz = root + _apply(ry_pelvis, hip_offset)
        d2 = np.sum((hip_xz[:, [0, 2]] - foot.ankle[:, [0, 2]]) ** 2, -1)
        rise = np.sqrt(np.maximum(reach**2 - d2, (0.3 * reach) ** 2))
        caps.append(foot.ankle[:, 1] - hip_offset[1] + rise)
    # Eroding the cap (running minimum) before smoothing keeps the smooth cap below the true one:
    # the pelvis starts lowering before a long step lands instead of dropping when it does.
    cap = _smooth_below(np.minimum(caps[0], caps[1]), 0.12)
    # Where the cap bites, lower the pelvis by a smoothed (never smaller) deficit: no kink where
    # the nominal curve and the cap cross, and the nominal bob is kept wherever the legs reach.
    deficit = np.maximum(nominal - cap, 0.0)
    return nominal + _smooth_below(-deficit, 0.08)


def _upper_body(joints: np.ndarray, c: Controls, body: Body, yaw_pelvis: np.ndarray, swing: np.ndarray,
                in_gait: np.ndarray) -> None:
    """Fill joints 9..21 from the root (joints[:, 0]): lean, counter-rotation, arm swing."""
    root, off = joints[:, 0], body.offsets
    v = np.clip(c.speed, 0.0, 1.8)
    lean = np.radians(3.0 + 2.0 * v * (1 - c.jog) + 8.0 * c.jog) * (1 - 0.7 * c.side)
    # The thorax turns against the pelvis, half as much.
    ry_thorax = rot_y(c.heading + 0.5 * in_gait * (0.035 + 0.02 * v) * swing * (1 - c.side))
    r_lower = rot_y(yaw_pelvis) @ rot_x(lean * 0.5)
    r_upper = ry_thorax @ rot_x(lean)
    r_head = ry_thorax @ rot_x(lean * 0.3)  # the head stays nearer upright than the trunk
    joints[:, 9] = root + _apply(r_lower, off[9])
    joints[:, 10] = joints[:, 9] + _apply(r_lower, off[10])
    joints[:, 11] = joints[:, 10] + _apply(r_upper, off[11])
    joints[:, 12] = joints[:, 11] + _apply(r_upper, off[12])
    joints[:, 13] = joints[:, 12] + _apply(r_head, off[13])
    # Arms hang down and swing against the legs; jogging bends the elbows.
    arm_amp = in_gait * (1 - c.side) * ((1 - c.jog) * (0.15 + 0.15 * v) + c.jog * 0.5)
    elbow = 0.25 + 0.1 * in_gait * (1 - c.jog) * v + c.jog * 1.15
    for shoulder, sign, phase in ((14, 1.0, -swing), (18, -1.0, swing)):
        joints[:, shoulder] = joints[:, 11] + _apply(r_upper, off[shoulder])
        joints[:, shoulder + 1] = joints[:, shoulder] + _apply(r_upper, off[shoulder + 1])
        flex = 0.05 + arm_amp * phase
        r_arm = r_upper @ rot_x(-flex) @ rot_z(sign * (0.1 + 0.1 * c.jog))
        upper = np.array([0.0, -np.linalg.norm(off[shoulder + 2]), 0.0])
        fore = np.array([0.0, -np.linalg.norm(off[shoulder + 3]), 0.0])
        joints[:, shoulder + 2] = joints[:, shoulder + 1] + _apply(r_arm, upper)
        joints[:, shoulder + 3] = joints[:, shoulder + 2] + _apply(r_arm @ rot_x(-(elbow + 0.5 * flex)), fore)


def _legs(joints: np.ndarray, body: Body, feet: Sequence[FootTrack], yaw_pelvis: np.ndarray) -> None:
    """Fill joints 1..8: hips on the pelvis, knees by two-bone IK towards the feet's forward."""
    root = joints[:, 0]
    toe_rel = body.foot_points()["toe"]
    for foot, hip_j in zip(feet, (1, 5)):
        hip = root + _apply(rot_y(yaw_pelvis), body.offsets[hip_j])
        pole = _forward(foot.yaw) + _forward(yaw_pelvis)
        knee, ankle = _two_bone_ik(hip, foot.ankle, pole, body.thigh, body.shin)
        joints[:, hip_j] = hip
        joints[:, hip_j + 1] = knee
        joints[:, hip_j + 2] = ankle
        joints[:, hip_j + 3] = ankle + _apply(foot.rot, toe_rel)


def make_motion(
    segments: Sequence[Segment], duration_s: float, body: Body, rng: np.random.Generator,
    style: Optional[Style] = None,
) -> GaitMotion:
    """Full-body motion for a segment schedule (internal grid, clip time 0 at index LEAD_S*GRID_HZ)."""
    c = make_controls(segments, duration_s, heading0=float(rng.uniform(-np.pi, np.pi)))
    g = gait_params(c, body, style)
    steps = plan_steps(c, g, rng)
    early = style.early if style else 0.0
    feet = [foot_track(s, c.t, body, sign, early) for s, sign in zip(steps, (1.0, -1.0))]
    n = len(c.t)
    u, period, stride, in_gait = _step_phase(steps, c.t)
    v = np.clip(c.speed, 0.0, 3.2)
    size = body.height / 1.75
    swing = _hann_smooth(np.cos(2 * np.pi * stride), 0.05)  # +1 at left heel strike, -1 at right

    # Pelvis on the floor: the planned path, a sway over the stance foot, an idle drift when still.
    drift = np.stack([_hann_smooth(rng.standard_normal(n), 2.0) for _ in range(2)], -1)
    drift *= 0.01 * size / max(drift.std(), 1e-9)
    sway = in_gait * size * ((1 - c.jog) * 0.02 + c.jog * 0.008) * np.sin(2 * np.pi * (stride - 0.05))
    root = c.root + _hann_smooth(sway, 0.05)[:, None] * _left(c.heading)
    root[:, [0, 2]] += (1.0 - in_gait)[:, None] * drift
    yaw_pelvis = c.heading - in_gait * (0.035 + 0.02 * v) * swing * (1 - c.side)
    root[:, 1] = _pelvis_height(c, g, body, feet, root, yaw_pelvis, u, period, in_gait)

    # Ground force from the root's vertical acceleration (the root stands in for the centre of mass).
    acc_y = np.gradient(np.gradient(root[:, 1], 1.0 / GRID_HZ), 1.0 / GRID_HZ)
    force = np.maximum(0.0, body.mass * (GRAVITY + _hann_smooth(acc_y, 0.03)))

    joints = np.empty((n, 22, 3))
    joints[:, 0] = root
    _upper_body(joints, c, body, yaw_pelvis, swing, in_gait)
    _legs(joints, body, feet, yaw_pelvis)
    return GaitMotion(
        t=c.t, label=c.label, joints=joints,
        foot_rot=np.stack([feet[0].rot, feet[1].rot], 1),
        contact=np.stack([feet[0].contact, feet[1].contact], 1),
        load=np.stack([feet[0].load, feet[1].load], 1),
        roll=np.stack([feet[0].roll, feet[1].roll], 1),
        force=force, side=c.side, gait=in_gait, body=body,
    )
