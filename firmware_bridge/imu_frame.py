"""The in-the-wild IMU frame: insole acceleration rotated into the world frame (Y up, gravity removed).

The model wants world-frame, gravity-free acceleration (docs/authors-model.md §1); insoles report it in their
own IMU frame. The authors' dataset used the motion-captured foot orientation; in the wild the
orientation comes from the insole itself, per side:

1. Axis convention. The LEFT insole's local Y is negated before rotating (docs/authors-model.md §1). That
   mirror turns the left sensor frame into a left-handed one; for the orientation to stay a
   proper rotation, the angular rate (a pseudo-vector) is mirrored with it: a mirror that negates
   Y maps a rate (x, y, z) to (-x, y, -z). Output angular rate stays untouched, in the IMU frame.
2. Calibration: the first `calibration_s` seconds of a side are taken as standing still. Their
   mean acceleration is the "up" direction (an accelerometer at rest reads +1 g upwards), and the
   initial attitude is the shortest rotation taking it to world +Y. So the calibration decides
   which IMU axis is up, and the heading is the initial one (no rotation about the vertical).
   With `remove_gyro_bias`, the mean angular rate of the window is the gyro bias.
3. Tracking: quaternion integration of the angular rate (trapezoid over each sample interval)
   plus a complementary (Mahony-style) correction that turns the estimated "up" toward the
   measured acceleration at `gain` rad/s per radian of tilt error, and slowly re-estimates the
   gyro bias (`bias_gain`, the integral term), only while the foot is near rest: |acc| within
   `acc_gate_g` of 1 g and |rate| under `rate_gate_dps` (a walking foot is flat and still for
   most of its stance). gain 0 = pure integration, as in the paper (no bias tracking either).
   Defaults measured on the tests' synthetic gait (1 min, drifting gyro bias): tilt <= 0.4 deg
   with correction, ~18 deg drift without.
4. Output: world acceleration = R · acc_local - (0, 1, 0) g.

Where it sits: on device-rate samples, BEFORE resampling (integrating 30 Hz frames loses
accuracy): samples -> `WorldFrameStream` -> `FrameAssembler` -> 30 Hz frames. `samples_to_world`
and `Recording.world_frames` are the batch forms and give the same numbers. `to_world_frame`
works on a feature table with evenly spaced rows. `source_frame="world"` passes data that is
already in the world frame through unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from .errors import BridgeError
from .features import ACC, FEATURES, FEATURES_PER_SIDE, GYRO, SIDES, side_offset
from .samples import Sample

Quat = Tuple[float, float, float, float]  # (w, x, y, z), rotates IMU (local) -> world
Vec = Tuple[float, float, float]

DEFAULT_GAIN = 1.0  # rad/s per rad: at rest, tilt errors decay with a 1 s time constant
DEFAULT_CALIBRATION_S = 1.0
DEFAULT_ACC_GATE_G = 0.2
DEFAULT_RATE_GATE_DPS = 60.0
DEFAULT_BIAS_GAIN = 0.05  # 1/s^2: the bias estimate follows drift over tens of seconds
# Across a longer interval (a clock jump, a silent insole) the rate is unknown: the orientation is
# kept rather than integrating a stale rate over it (the tilt correction takes over again).
MAX_INTEGRATION_US = 5_000_000
SOURCE_FRAMES = ("imu", "world")
WORLD_UP: Vec = (0.0, 1.0, 0.0)
NOMINAL_UP: Vec = (0.0, 0.0, 1.0)  # local frame: +Z reads +1 g on an insole lying flat (real exports)
_CALIBRATION_TOLERANCE_G = 0.3  # a resting accelerometer reads 1 g; further off = not at rest


@dataclass(frozen=True)
class AttitudeConfig:
    """Settings of the per-insole orientation filter (see the module docstring)."""

    gain: float = DEFAULT_GAIN
    calibration_s: float = DEFAULT_CALIBRATION_S
    remove_gyro_bias: bool = True
    acc_gate_g: float = DEFAULT_ACC_GATE_G
    rate_gate_dps: float = DEFAULT_RATE_GATE_DPS
    bias_gain: float = DEFAULT_BIAS_GAIN

    def checked(self) -> AttitudeConfig:
        for name in ("gain", "calibration_s", "acc_gate_g", "rate_gate_dps", "bias_gain"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise BridgeError(f"IMU frame setting {name}={value!r} must be a number >= 0")
        return self


TUNING = tuple(f.name for f in fields(AttitudeConfig) if f.name not in ("gain", "calibration_s"))


def make_config(gain: float, calibration_s: float, tuning: Dict[str, object]) -> AttitudeConfig:
    """An AttitudeConfig from the public keyword arguments; unknown names are refused."""
    unknown = sorted(set(tuning) - set(TUNING))
    if unknown:
        known = ", ".join(("gain", "calibration_s") + TUNING)
        raise BridgeError(f"unknown IMU frame setting(s) {', '.join(unknown)}: known are {known}")
    return AttitudeConfig(gain=gain, calibration_s=calibration_s, **tuning).checked()  # type: ignore[arg-type]


# --- quaternion helpers (plain floats: the filter runs per sample, where NumPy calls cost most) ---

def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_normalize(q: Quat) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_rotate(q: Quat, v: Vec) -> Vec:
    """v (local) expressed in the world frame."""
    w, x, y, z = q
    # v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0]
    return (v[0] + 2.0 * (w * cx + y * cz - z * cy),
            v[1] + 2.0 * (w * cy + z * cx - x * cz),
            v[2] + 2.0 * (w * cz + x * cy - y * cx))


def quat_rotate_inverse(q: Quat, v: Vec) -> Vec:
    """v (world) expressed in the local frame."""
    return quat_rotate((q[0], -q[1], -q[2], -q[3]), v)


def quat_from_rotation_vector(r: Vec) -> Quat:
    """exp map: a rotation of |r| radians about r."""
    angle = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if angle < 1e-12:
        return quat_normalize((1.0, 0.5 * r[0], 0.5 * r[1], 0.5 * r[2]))
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), r[0] * s, r[1] * s, r[2] * s)


def shortest_arc(u: Vec, v: Vec) -> Quat:
    """The smallest rotation taking direction u to direction v (neither needs unit length)."""
    nu = math.sqrt(u[0] ** 2 + u[1] ** 2 + u[2] ** 2)
    nv = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    ux, uy, uz = u[0] / nu, u[1] / nu, u[2] / nu
    vx, vy, vz = v[0] / nv, v[1] / nv, v[2] / nv
    dot = ux * vx + uy * vy + uz * vz
    if dot < -1.0 + 1e-9:  # opposite: any axis perpendicular to u
        axis = (0.0, -uz, uy) if abs(ux) < 0.9 else (-uy, ux, 0.0)
        return quat_normalize((0.0, axis[0], axis[1], axis[2]))
    return quat_normalize((1.0 + dot, uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx))


def tilt_deg(q_estimate: Quat, up_local_true: Vec) -> float:
    """Angle between the estimated and a true "up" direction, both in the local frame."""
    est = quat_rotate_inverse(q_estimate, WORLD_UP)
    n = math.sqrt(sum(c * c for c in up_local_true))
    dot = sum(e * t for e, t in zip(est, up_local_true)) / n
    return math.degrees(math.acos(max(-1.0, min(1.0, dot))))


# --- the left insole's axis convention ---

def to_local_acc(side: str, acc: Sequence[float]) -> Vec:
    """IMU acceleration in the filter's local frame: the left insole's Y is negated."""
    if side == "L":
        return (float(acc[0]), -float(acc[1]), float(acc[2]))
    return (float(acc[0]), float(acc[1]), float(acc[2]))


def to_local_rate(side: str, gyro_dps: Sequence[float]) -> Vec:
    """Angular rate (rad/s) in the local frame: the Y mirror acting on a pseudo-vector."""
    k = math.pi / 180.0
    if side == "L":
        return (-float(gyro_dps[0]) * k, float(gyro_dps[1]) * k, -float(gyro_dps[2]) * k)
    return (float(gyro_dps[0]) * k, float(gyro_dps[1]) * k, float(gyro_dps[2]) * k)


class InsoleAttitude:
    """Orientation of one insole, and its acceleration in the world frame."""

    def __init__(self, side: str, config: Optional[AttitudeConfig] = None) -> None:
        if side not in SIDES:
            raise BridgeError(f"insole side {side!r} is neither 'L' nor 'R'")
        self.side = side
        self.config = (config or AttitudeConfig()).checked()
        self.quaternion: Optional[Quat] = None  # local -> world, None until calibrated
        self.gyro_bias: Vec = (0.0, 0.0, 0.0)  # rad/s, local frame
        self._last_t_us: Optional[int] = None
        self._last_rate: Vec = (0.0, 0.0, 0.0)

    @property
    def calibrated(self) -> bool:
        return self.quaternion is not None

    def calibrate(self, acc: np.ndarray, gyro: np.ndarray) -> None:
        """Initial attitude (and gyro bias) from samples of a standing still window, IMU units.

        calibration_s 0 (a recording that starts in motion): no window to trust, so the insole is
        taken as lying flat (NOMINAL_UP, the axis a resting Moticon insole reads +1 g on) with no gyro
        bias; the tilt correction (gain > 0) then turns it toward gravity during the first stances."""
        if self.config.calibration_s == 0:
            self.quaternion = shortest_arc(NOMINAL_UP, WORLD_UP)
            return
        acc = np.asarray(acc, np.float64).reshape(-1, 3)  # [K, 3] g
        gyro = np.asarray(gyro, np.float64).reshape(-1, 3)  # [K, 3] deg/s
        if len(acc) == 0:
            raise BridgeError(f"insole {self.side}: no samples to calibrate the IMU frame on")
        local = np.array([to_local_acc(self.side, a) for a in acc])
        up = local.mean(axis=0)
        magnitude = float(np.linalg.norm(up))
        if abs(magnitude - 1.0) > _CALIBRATION_TOLERANCE_G:
            raise BridgeError(
                f"insole {self.side}: mean acceleration over the calibration window is {magnitude:.2f} g, "
                "not ~1 g: stand still for the first calibration_s seconds (s2m: --calibration SECONDS; "
                "--calibration 0 for a recording that starts in motion), or pass source_frame='world' if "
                "the data is already gravity-free world-frame")
        self.quaternion = shortest_arc((up[0], up[1], up[2]), WORLD_UP)
        if self.config.remove_gyro_bias:
            rates = np.array([to_local_rate(self.side, g) for g in gyro])
            bias = rates.mean(axis=0)
            self.gyro_bias = (float(bias[0]), float(bias[1]), float(bias[2]))

    def update(self, t_us: int, acc: Sequence[float], gyro_dps: Sequence[float]) -> np.ndarray:
        """Advance to time t_us with one sample; return its world acceleration [3] float32 (g)."""
        if self.quaternion is None:
            raise BridgeError(f"insole {self.side}: IMU frame used before calibration")
        a = to_local_acc(self.side, acc)
        raw_rate = to_local_rate(self.side, gyro_dps)
        if not all(math.isfinite(c) for c in a + raw_rate):
            return np.full(3, np.nan, np.float32)  # a broken sample must not poison the state
        t_us = int(t_us)
        if self._last_t_us is None or t_us > self._last_t_us:
            b = self.gyro_bias
            rate = (raw_rate[0] - b[0], raw_rate[1] - b[1], raw_rate[2] - b[2])
            if self._last_t_us is not None and t_us - self._last_t_us <= MAX_INTEGRATION_US:
                self._integrate((t_us - self._last_t_us) * 1e-6, rate, a)
            self._last_t_us = t_us
            self._last_rate = rate
        world = quat_rotate(self.quaternion, a)
        return np.array([world[0], world[1] - 1.0, world[2]], np.float32)

    def _integrate(self, dt: float, rate: Vec, a: Vec) -> None:
        """One interval: trapezoid angular rate plus the tilt correction from this sample."""
        p = self._last_rate
        k = self.config.gain
        e = self._tilt_error(a, rate) if k > 0.0 else (0.0, 0.0, 0.0)
        step = tuple(dt * (0.5 * (p[i] + rate[i]) + k * e[i]) for i in range(3))
        self.quaternion = quat_normalize(quat_mul(self.quaternion, quat_from_rotation_vector(step)))
        if self.config.bias_gain > 0.0:
            ki = self.config.bias_gain * dt
            b = self.gyro_bias
            self.gyro_bias = (b[0] - ki * e[0], b[1] - ki * e[1], b[2] - ki * e[2])

    def _tilt_error(self, a: Vec, rate: Vec) -> Vec:
        """measured "up" x estimated "up" (local frame), zero while the foot is accelerating."""
        norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        spin = math.degrees(math.sqrt(rate[0] ** 2 + rate[1] ** 2 + rate[2] ** 2))
        if (norm == 0.0 or abs(norm - 1.0) > self.config.acc_gate_g or spin > self.config.rate_gate_dps):
            return (0.0, 0.0, 0.0)
        mx, my, mz = a[0] / norm, a[1] / norm, a[2] / norm
        ex, ey, ez = quat_rotate_inverse(self.quaternion, WORLD_UP)
        # rotating the estimate by (measured x estimated) turns it toward the measurement
        return (my * ez - mz * ey, mz * ex - mx * ez, mx * ey - my * ex)


def _with_acc(sample: Sample, acc: np.ndarray) -> Sample:
    return replace(sample, acc=np.asarray(acc, np.float32))


class _SideQueue:
    """One side's filter plus the samples waiting for its calibration window to close."""

    def __init__(self, side: str, config: AttitudeConfig) -> None:
        self.attitude = InsoleAttitude(side, config)
        self.window_us = int(round(config.calibration_s * 1e6))
        self.t_first_us: Optional[int] = None
        self.waiting: List[list] = []  # entries [sample, output or None], in arrival order

    def window_closed_by(self, t_us: int) -> bool:
        return self.t_first_us is not None and t_us - self.t_first_us >= self.window_us

    def calibrate_and_drain(self) -> None:
        window = [e[0] for e in self.waiting if e[0].t_us - self.t_first_us < self.window_us]
        window = window or [self.waiting[0][0]]
        self.attitude.calibrate(np.array([s.acc for s in window]), np.array([s.gyro for s in window]))
        for entry in self.waiting:
            entry[1] = self.convert(entry[0])
        self.waiting = []

    def convert(self, sample: Sample) -> Sample:
        return _with_acc(sample, self.attitude.update(sample.t_us, sample.acc, sample.gyro))


class WorldFrameStream:
    """Streaming IMU-frame -> world-frame conversion of device samples, both sides.

    push() returns converted samples in the order they were pushed; a side's samples are held
    back until its calibration window has passed (on either side's clock), so the output starts
    about `calibration_s` late and then follows the input one for one. Samples with non-finite
    values come out with NaN acceleration and do not touch the filter. `tuning`: the other
    `AttitudeConfig` fields (remove_gyro_bias, acc_gate_g, rate_gate_dps, bias_gain).
    """

    def __init__(self, *, gain: float = DEFAULT_GAIN, calibration_s: float = DEFAULT_CALIBRATION_S,
                 source_frame: str = "imu", **tuning: object) -> None:
        check_source_frame(source_frame)
        config = make_config(gain, calibration_s, tuning)
        self.pass_through = source_frame == "world"
        self._sides: Dict[str, _SideQueue] = {s: _SideQueue(s, config) for s in SIDES}
        self._order: List[list] = []  # every entry not yet returned, in arrival order

    def attitude(self, side: str) -> InsoleAttitude:
        """The orientation filter of one side (for inspection)."""
        return self._sides[side].attitude

    def push(self, sample: Sample) -> List[Sample]:
        if self.pass_through:
            return [sample]
        if sample.side not in SIDES:
            raise BridgeError(f"sample side {sample.side!r} is neither 'L' nor 'R': fix the sample source")
        entry: list = [sample, None]
        self._order.append(entry)
        if not np.all(np.isfinite(sample.features())):
            entry[1] = _with_acc(sample, np.full(3, np.nan, np.float32))
            return self._release()
        queue = self._sides[sample.side]
        if queue.t_first_us is None:
            queue.t_first_us = int(sample.t_us)
        for other in self._sides.values():
            if not other.attitude.calibrated and other.waiting and other.window_closed_by(sample.t_us):
                other.calibrate_and_drain()
        if queue.attitude.calibrated:
            entry[1] = queue.convert(sample)
        else:
            queue.waiting.append(entry)
        return self._release()

    def flush(self) -> List[Sample]:
        """End of stream: calibrate on whatever a short recording gave, return the rest."""
        for queue in self._sides.values():
            if not queue.attitude.calibrated and queue.waiting:
                queue.calibrate_and_drain()
        return self._release()

    def _release(self) -> List[Sample]:
        done = 0
        while done < len(self._order) and self._order[done][1] is not None:
            done += 1
        released = [entry[1] for entry in self._order[:done]]
        del self._order[:done]
        return released


def check_source_frame(source_frame: str) -> None:
    if source_frame not in SOURCE_FRAMES:
        raise BridgeError(f"source_frame {source_frame!r} is not one of {', '.join(SOURCE_FRAMES)}: "
                          "'imu' for raw insole data, 'world' for data already in the world frame")


def samples_to_world(samples: Iterable[Sample], *, gain: float = DEFAULT_GAIN,
                     calibration_s: float = DEFAULT_CALIBRATION_S, source_frame: str = "imu",
                     **tuning: object) -> List[Sample]:
    """Batch form of `WorldFrameStream` (same settings, same numbers): every sample, world-frame acc."""
    stream = WorldFrameStream(gain=gain, calibration_s=calibration_s, source_frame=source_frame, **tuning)
    out: List[Sample] = []
    for sample in samples:
        out += stream.push(sample)
    return out + stream.flush()


def to_world_frame(raw: np.ndarray, rate_hz: float, *, gain: float = DEFAULT_GAIN,
                   calibration_s: float = DEFAULT_CALIBRATION_S, source_frame: str = "imu",
                   **tuning: object) -> np.ndarray:
    """A feature table with rows every 1/rate_hz s: [N, 50] IMU-frame acc -> [N, 50] world-frame acc.

    Rows where a side has non-finite features are skipped by that side's filter and stay NaN.
    Prefer device-rate rows (100 Hz) over 30 Hz frames: integration is more accurate there.
    """
    raw = np.asarray(raw, np.float32)
    if raw.ndim != 2 or raw.shape[1] != FEATURES:
        raise BridgeError(f"to_world_frame expects a [N, {FEATURES}] feature table, got shape {raw.shape}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise BridgeError(f"rate_hz {rate_hz!r} is not a positive number: pass the rows' rate, e.g. 100.0")
    check_source_frame(source_frame)
    config = make_config(gain, calibration_s, tuning)
    out = raw.copy()
    if source_frame == "world" or len(raw) == 0:
        return out
    t_us = np.round(np.arange(len(raw)) * (1e6 / rate_hz)).astype(np.int64)  # [N]
    window_us = int(round(calibration_s * 1e6))
    for side in SIDES:
        off = side_offset(side)
        block = raw[:, off:off + FEATURES_PER_SIDE]  # [N, 25]
        acc, gyro = block[:, ACC], block[:, GYRO]
        rows = np.nonzero(np.all(np.isfinite(block), axis=1))[0]
        if len(rows) == 0:
            continue
        in_window = rows[t_us[rows] - t_us[rows[0]] < window_us]
        in_window = in_window if len(in_window) else rows[:1]
        attitude = InsoleAttitude(side, config)
        attitude.calibrate(acc[in_window], gyro[in_window])
        acc_cols = slice(off + ACC.start, off + ACC.stop)
        for i in rows:
            out[i, acc_cols] = attitude.update(int(t_us[i]), acc[i], gyro[i])
    return out
