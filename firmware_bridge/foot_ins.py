"""Foot-mounted inertial navigation (INS) with pressure-timed zero-velocity updates (ZUPT), per foot.

Input per foot, at the device rate: times t_n (s), raw IMU acceleration a_n (g) and angular rate
w_n (deg/s) in the insole's IMU frame, and the foot's stances from `gait_events` (pressure).

Axes (checked on the shared OpenGo walks): at rest both insoles read about (-0.19, 0.05, 0.97) g,
so IMU z is up out of the sole and x runs along the insole, pitched toe-down by the shoe's
heel drop; at push-off both feet read w_y ~ +350 deg/s (toe-down pitch), through swing w_y
averages -110 to -140 deg/s on both feet (toes coming up), and a heel strike jolts a_z to ~2 g
with a_x < 0 (the foot braking). Pitch rates of the same sign on both feet are what a mirror
image gives. The left insole is a mirror image (docs/authors-model.md §1): its local y is negated, and with it
the angular rate's x and z (an axial vector under a mirror), which makes both local frames
right-handed (the same convention as `imu_frame`):
    left:  a = (a_x, -a_y, a_z),  w = (-w_x, w_y, -w_z);   right: unchanged;  w in rad/s.

1. Still samples: in stance, | |a| - 1 | < still_acc_g and |w| < still_rate_dps. The gyro bias b
   is their median angular rate (zero with fewer than 20 of them); w <- w - b. The ZUPT interval
   of stance i is [first, last] still sample in it (the lowest-|w| sample +-1 when none is).
2. Orientation q_n (unit quaternion, IMU -> world, world Y up). Gyro only: increments
   dq_n = exp(½ (w_{n-1} + w_n) (t_n - t_{n-1})) (rotation vector -> quaternion, body frame), and
   G_n = dq_1 ⊗ ... ⊗ dq_n, a prefix product computed as a log2(N)-step parallel scan.
   Gravity alignment, once per stance at the ZUPT interval's middle sample m_i, with u_i the
   interval's mean acceleration direction (gravity, seen from the foot):
       q(m_0) = arc(u_0 -> Y);
       p_i = q(m_{i-1}) ⊗ G_{m_{i-1}}^-1 ⊗ G_{m_i}   (the gyro's prediction)
       c_i = arc(R(p_i) u_i -> Y),  q(m_i) = c_i ⊗ p_i
   arc(u -> v) is the smallest rotation taking u to v; its axis is horizontal, so the tilt is
   corrected and the heading is the gyro's. Between anchors the tilt correction is spread
   linearly: q_n = exp(α_n log c_{i}) ⊗ q(m_{i-1}) ⊗ G_{m_{i-1}}^-1 ⊗ G_n,
   α_n = (t_n - t_{m_{i-1}}) / (t_{m_i} - t_{m_{i-1}}).
3. Acceleration in the world frame, gravity removed: a_w,n = g0 (R(q_n) a_n - Y), g0 = 9.80665 m/s².
4. Velocity. V_n = trapezoid integral of a_w from the first sample. Through the swing between ZUPT
   intervals [s_i, e_i] and [s_{i+1}, e_{i+1}], with the velocity error at the next ZUPT removed
   linearly in time (the standard drift correction):
       v_n = V_n - V_{e_i} - (t_n - t_{e_i}) / (t_{s_{i+1}} - t_{e_i}) * (V_{s_{i+1}} - V_{e_i});
   v_n = 0 inside ZUPT intervals, before the first and after the last.
5. Position p_n = trapezoid integral of v from the origin.
6. Per swing (stance i -> i+1): displacement d_i = p(s_{i+1}) - p(e_i); stride length = |d_i| on
   the floor (x, z); heading change = yaw(m_{i+1}) - yaw(m_i), yaw of the IMU x axis on the
   floor, atan2(x, z) (0 = facing +Z, > 0 turning left towards +X).
7. One world frame for both feet: each foot's track is turned about Y so that its first stride
   longer than `align_min_m` points along +Z (the walking direction at the start), and starts
   at the origin. The feet's sideways offset is not observable from two separate INS; it is 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from .errors import BridgeError
from .imu_frame import WORLD_UP, Quat, quat_mul, quat_normalize, quat_rotate, shortest_arc

G0 = 9.80665  # m/s² per g
STILL_ACC_G = 0.1
STILL_RATE_DPS = 40.0
ALIGN_MIN_M = 0.2
_UP = np.array([0.0, 1.0, 0.0])


@dataclass
class FootTrack:
    """One foot's INS result."""

    side: str
    t_s: np.ndarray  # [n] s
    quat: np.ndarray  # [n, 4] (w, x, y, z) IMU -> world
    acc_world: np.ndarray  # [n, 3] m/s², gravity removed
    velocity: np.ndarray  # [n, 3] m/s
    position: np.ndarray  # [n, 3] m, world frame of both feet
    zupt: np.ndarray  # [S, 2] int first / last sample of each ZUPT interval
    zupt_stance: np.ndarray  # [S] int the stance (index into the given stances) of each ZUPT interval
    stride_displacement: np.ndarray  # [S-1, 3] m, ZUPT i -> ZUPT i+1
    heading_change_deg: np.ndarray  # [S-1]
    gyro_bias_dps: np.ndarray  # [3] removed bias, local frame

    @property
    def stride_length_m(self) -> np.ndarray:
        """[S-1] floor distance between consecutive stances."""
        d = self.stride_displacement
        return np.hypot(d[:, 0], d[:, 2])


# ---- quaternions, vectorised over leading axes -------------------------------------------------

def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b over broadcast leading axes, [..., 4] (w, x, y, z)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = ay * bz - az * by
    out[..., 1] = az * bx - ax * bz
    out[..., 2] = ax * by - ay * bx
    return out


def qrotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v (local) in the world frame, q local -> world; [..., 4] x [..., 3]."""
    w = q[..., :1]
    u = q[..., 1:]
    c = _cross(u, v)
    return v + 2.0 * (w * c + _cross(u, c))


def qexp(r: np.ndarray) -> np.ndarray:
    """Rotation vectors [..., 3] (rad) -> unit quaternions [..., 4]."""
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as angle -> 0
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), r * k], -1)


def qlog(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] -> rotation vectors [..., 3] (shortest, angle <= pi)."""
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return q[..., 1:] * k


def arc(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction u to direction v ([..., 3] each, any length)."""
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    dot = np.sum(u * v, -1, keepdims=True)
    q = np.concatenate([1.0 + dot, np.cross(u, v)], -1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    # opposite directions: a half turn about any axis perpendicular to u
    fallback = np.concatenate([np.zeros_like(dot), np.cross(u, np.array([1.0, 0.0, 0.0]))], -1)
    q = np.where(n < 1e-9, fallback, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def prefix_product(dq: np.ndarray) -> np.ndarray:
    """[n, 4] increments -> [n, 4] running products dq_0 ⊗ ... ⊗ dq_k (Hillis-Steele scan)."""
    out = dq.copy()
    step = 1
    while step < len(out):
        out[step:] = qmul(out[:-step], out[step:])
        step *= 2
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def yaw_of(q: np.ndarray) -> np.ndarray:
    """Heading (rad) of the IMU x axis on the floor, atan2(x, z)."""
    fwd = qrotate(q, np.broadcast_to(np.array([1.0, 0.0, 0.0]), q.shape[:-1] + (3,)))
    return np.arctan2(fwd[..., 0], fwd[..., 2])


# ---- the INS ------------------------------------------------------------------------------------

def to_local(side: str, acc_g: np.ndarray, gyro_dps: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Raw IMU readings -> right-handed local frame: acceleration (g) and angular rate (rad/s)."""
    a = np.asarray(acc_g, np.float64).copy()
    w = np.radians(np.asarray(gyro_dps, np.float64))
    if side == "L":
        a[:, 1] *= -1.0
        w[:, 0] *= -1.0
        w[:, 2] *= -1.0
    return a, w


def _cumtrapz(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Running trapezoid integral along axis 0, starting at 0."""
    dt = np.diff(t)[:, None]
    return np.concatenate([np.zeros((1,) + y.shape[1:]), np.cumsum(0.5 * (y[1:] + y[:-1]) * dt, axis=0)])


def _zupt_intervals(t: np.ndarray, still: np.ndarray, rate_norm: np.ndarray, start_s: np.ndarray,
                    end_s: np.ndarray) -> np.ndarray:
    """[S, 2] first / last sample index of each stance's zero-velocity interval (-1 if it has no sample)."""
    lo = np.searchsorted(t, start_s, side="left")
    hi = np.searchsorted(t, end_s, side="right") - 1  # inclusive
    out = np.full((len(start_s), 2), -1, np.int64)
    still_idx = np.nonzero(still)[0]
    a = np.searchsorted(still_idx, lo, side="left")
    b = np.searchsorted(still_idx, hi, side="right") - 1
    has = (b >= a) & (hi >= lo)
    out[has, 0] = still_idx[a[has]]
    out[has, 1] = still_idx[b[has]]
    for i in np.nonzero(~has & (hi >= lo))[0]:  # stances without a still sample: their calmest one
        k = lo[i] + int(np.argmin(rate_norm[lo[i]:hi[i] + 1]))
        out[i] = (max(lo[i], k - 1), min(hi[i], k + 1))
    return out


def foot_ins(side: str, t_s: np.ndarray, acc_g: np.ndarray, gyro_dps: np.ndarray, stance_start_s: np.ndarray,
             stance_end_s: np.ndarray, *, still_acc_g: float = STILL_ACC_G, still_rate_dps: float = STILL_RATE_DPS,
             align_min_m: float = ALIGN_MIN_M, heading: Optional[float] = None) -> FootTrack:
    """One foot's track (module docstring). `heading`: turn by this yaw (rad) instead of aligning
    the first stride with +Z."""
    t = np.asarray(t_s, np.float64)
    n = len(t)
    if n < 2 or np.asarray(acc_g).shape != (n, 3) or np.asarray(gyro_dps).shape != (n, 3):
        raise BridgeError(f"insole {side}: the INS needs [n, 3] acceleration and angular rate at n >= 2 sample "
                          f"times, got {np.asarray(acc_g).shape} and {np.asarray(gyro_dps).shape} for {n} times")
    if not (np.all(np.isfinite(acc_g)) and np.all(np.isfinite(gyro_dps)) and np.all(np.diff(t) > 0)):
        raise BridgeError(f"insole {side}: the INS needs finite IMU samples at increasing times")
    a, w = to_local(side, acc_g, gyro_dps)
    start_s = np.asarray(stance_start_s, np.float64)
    end_s = np.asarray(stance_end_s, np.float64)
    lo = np.searchsorted(t, start_s, side="left")
    hi = np.searchsorted(t, end_s, side="right")
    marks = np.zeros(n + 1, np.int64)
    np.add.at(marks, lo, 1)
    np.add.at(marks, hi, -1)
    in_stance = np.cumsum(marks[:-1]) > 0
    acc_norm = np.linalg.norm(a, axis=1)
    still = (in_stance & (np.abs(acc_norm - 1.0) < still_acc_g)
             & (np.linalg.norm(w, axis=1) < math.radians(still_rate_dps)))
    bias = np.median(w[still], axis=0) if still.sum() >= 20 else np.zeros(3)
    w = w - bias
    rate_norm = np.linalg.norm(w, axis=1)
    zupt = _zupt_intervals(t, still, rate_norm, start_s, end_s)
    zupt_stance = np.nonzero(zupt[:, 0] >= 0)[0]
    zupt = zupt[zupt_stance]

    # 2. gyro-only orientation, then one tilt correction per stance
    rot = np.zeros((n, 3))
    rot[1:] = 0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None]
    G = prefix_product(qexp(rot))
    if len(zupt):
        mid = (zupt[:, 0] + zupt[:, 1]) // 2
        u = np.stack([a[s:e + 1].mean(axis=0) for s, e in zupt])  # [S, 3] gravity direction, local
        # relative gyro rotation between consecutive anchors, then the sequential corrections
        # (plain floats: one small step per stance, where NumPy's per-call cost would dominate)
        rel = qmul(qconj(G[mid[:-1]]), G[mid[1:]]).tolist()
        u_list = u.tolist()
        anchors: List[Quat] = [shortest_arc(tuple(u_list[0]), WORLD_UP)]
        corrections: List[Quat] = [(1.0, 0.0, 0.0, 0.0)]
        for i in range(1, len(zupt)):
            p = quat_mul(anchors[-1], tuple(rel[i - 1]))
            c = shortest_arc(quat_rotate(p, tuple(u_list[i])), WORLD_UP)
            anchors.append(quat_normalize(quat_mul(c, p)))
            corrections.append(c)
        q_anchor = np.array(anchors)
        corr = qlog(np.array(corrections))  # log c_i, world frame
        k = np.clip(np.searchsorted(mid, np.arange(n), side="right") - 1, 0, None)  # anchor at or before n
        base = qmul(qmul(q_anchor[k], qconj(G[mid[k]])), G)
        nxt = np.minimum(k + 1, len(mid) - 1)
        span = t[mid[nxt]] - t[mid[k]]
        alpha = np.where((nxt > k) & (np.arange(n) >= mid[0]),
                         (t - t[mid[k]]) / np.where(span > 0, span, 1.0), 0.0)
        quat = qmul(qexp(alpha[:, None] * corr[nxt]), base)
    else:  # never still: the initial tilt from the mean acceleration, then gyro only
        quat = qmul(np.broadcast_to(arc(a.mean(axis=0), _UP), (n, 4)), G)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)

    # 3.-5. world acceleration, ZUPT-corrected velocity, position
    acc_world = G0 * (qrotate(quat, a) - _UP)
    V = _cumtrapz(acc_world, t)
    v = np.zeros((n, 3))
    if len(zupt) >= 2:
        e_prev, s_next = zupt[:-1, 1], zupt[1:, 0]
        marks = np.zeros(n + 1, np.int64)
        ids = np.arange(len(e_prev))
        ok = s_next > e_prev + 1
        np.add.at(marks, e_prev[ok] + 1, ids[ok] + 1)
        np.add.at(marks, s_next[ok], -(ids[ok] + 1))
        seg = np.cumsum(marks[:-1]) - 1  # swing id of each sample, -1 outside swings
        m = seg >= 0
        j = seg[m]
        e, s = e_prev[j], s_next[j]
        frac = ((t[m] - t[e]) / (t[s] - t[e]))[:, None]
        v[m] = V[m] - V[e] - frac * (V[s] - V[e])
    pos = _cumtrapz(v, t)

    # 6.-7. strides, one world frame
    if len(zupt) >= 2:
        disp = pos[zupt[1:, 0]] - pos[zupt[:-1, 1]]
        yaw = yaw_of(quat[(zupt[:, 0] + zupt[:, 1]) // 2])
        dyaw = np.degrees(np.angle(np.exp(1j * np.diff(yaw))))
    else:
        disp, dyaw = np.zeros((0, 3)), np.zeros(0)
    if heading is None:
        long = np.nonzero(np.hypot(disp[:, 0], disp[:, 2]) > align_min_m)[0]
        heading = float(np.arctan2(disp[long[0], 0], disp[long[0], 2])) if len(long) else 0.0
    turn = qexp(np.array([0.0, -heading, 0.0]))
    turned = lambda x: qrotate(np.broadcast_to(turn, x.shape[:-1] + (4,)), x)  # noqa: E731
    return FootTrack(side=side, t_s=t, quat=qmul(np.broadcast_to(turn, quat.shape), quat),
                     acc_world=turned(acc_world), velocity=turned(v), position=turned(pos), zupt=zupt,
                     zupt_stance=zupt_stance,
                     stride_displacement=turned(disp), heading_change_deg=dyaw,
                     gyro_bias_dps=np.degrees(bias))
