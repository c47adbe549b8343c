"""Synthetic insole recordings with ground truth: procedural motion (synthetic.gait) + a sensor model.

`make_clip` returns one person's motion at 100 Hz (device rate) and 30 Hz (model rate) with the
insole readings it would produce; `make_dataset` cuts many clips into training windows;
`SyntheticClip.samples()` feeds the simulated serial device.

Sensor model, per foot (facts read off the shared Moticon recordings):
- 16 pressure cells on a fixed map of the insole outline (positions and areas below were fitted
  to the recordings' CoP and force columns: force = sum(area * pressure) over the quantised
  cells, CoP = the area-weighted mean cell position). CoP x runs along the insole, heel -0.5 to
  toes +0.5, and y across it, medial > 0 on both feet; cells 1-8 are heel/mid-foot, 9-16 fore-foot.
- The load path rolls heel -> mid-foot -> ball/toes with the stance phase of the motion.
- Total force = m (g + vertical root acceleration), shared between the feet in contact.
- IMU frame: x forward along the insole, z up out of the sole, y to the left on the right
  insole. The left insole reports a mirror image (y to the right: its acceleration y and its
  angular rate x and z change sign), which is why docs/authors-model.md §1 negates the left local Y before
  rotating. The insole is pitched toe-down by the shoe's heel drop, so x reads about -0.2 g at rest.
- Sampling: acceleration and angular rate are instantaneous samples at the device rate (central
  differences of the IMU's motion), as a real IMU's are.
- Noise: accelerometer 0.01 g white + a per-clip bias, quantised to 1/2048 g; gyro 0.5 deg/s
  white + a bias up to 1 deg/s, quantised to 0.07 deg/s; pressures quantised to 0.25 N/cm²
  (the shared walks are quieter: 0.003 g and 0.1-0.2 deg/s at rest). Optionally the in-shoe
  residual pressure of an unloaded insole (`residual_pressure`).
- Field variations (`make_clip(field=True)`, `FieldSensors`): what one pair of real insoles in a
  shoe adds to the nominal model (heel-strike ring-down, the insole's wobble in the shoe, per-insole
  and per-cell sensitivity, a forward CoP progression, noise levels, each insole sampling on its own
  clock and losing a few samples: `SideTiming`), with the person's gait style
  and paces varied too (synthetic.gait); weights_tools/TRAINING.md measures them against the shared
  recordings.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Iterator, Optional, Sequence, Tuple, Union

import numpy as np

from ..errors import BridgeError
from ..features import ACC, COP, FEATURES, FEATURES_PER_SIDE, FORCE, GYRO, PRESSURE, SIDES
from ..samples import Sample
from . import gait

DEVICE_HZ = 100
MODEL_HZ = 30
_DECIM_100 = gait.GRID_HZ // DEVICE_HZ  # 3
_DECIM_30 = gait.GRID_HZ // MODEL_HZ  # 10

# Cell map in insole coordinates (x along, y across, fractions of insole size) and cell areas
# (cm², size-7 insole, scaled with the wearer's height).
CELL_X = np.array([-0.40, -0.42, -0.27, -0.29, -0.13, -0.15, 0.08, -0.01,
                   0.26, 0.24, 0.23, 0.21, 0.17, 0.41, 0.41, 0.36])
CELL_Y = np.array([0.11, -0.17, 0.09, -0.23, 0.06, -0.27, 0.24, -0.39,
                   0.27, 0.06, -0.12, -0.29, -0.46, 0.18, -0.08, -0.31])
CELL_AREA = np.array([12.4, 11.1, 13.4, 13.1, 13.1, 13.0, 18.0, 18.2,
                      15.7, 12.4, 12.5, 12.7, 10.2, 10.1, 12.5, 6.5])
# How readily each cell takes load (the medial arch, cell 7, hardly touches the ground; the
# hallux, cell 14, carries the push-off).
_CELL_GAIN = np.array([1.5, 1.2, 1.0, 0.9, 0.6, 0.8, 0.08, 1.1,
                       0.8, 0.55, 0.75, 0.9, 1.4, 2.3, 0.7, 0.9])
# What a training-data cache records: a change of make_clip's output changes it, so data made
# before is never taken for data made now.
GENERATOR_VERSION = 3
PRESSURE_STEP = 0.25  # N/cm²
ACC_STEP = 1.0 / 2048  # g
GYRO_STEP = 0.07  # deg/s
_ROLL_KNOTS = np.array([0.0, 0.2, 0.5, 0.8, 1.0])  # heel strike, flat, heel off, late push, toe-off
_COP_X = np.array([-0.38, -0.30, -0.05, 0.22, 0.36])
_COP_Y = np.array([-0.04, -0.12, -0.16, 0.0, 0.08])
_SPREAD_X = np.array([0.09, 0.14, 0.28, 0.16, 0.10])
_SPREAD_Y = 0.25
_MIRROR = np.array([1.0, -1.0, 1.0])  # the left insole's axes against a right-handed frame
_IMU_AXES = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # IMU x,y,z in foot axes
_DATASET_TAG = 0x53324D  # keeps make_dataset's clip seeds apart from plain integer seeds
_FIELD_TAG = 0x464C44  # spawn key of the field variations' stream, so the nominal draws stay as they are
# Centre of pressure along the insole at the roll knots, as far forward as the shared real walks
# put it (mid-stance CoP +0.11 against the nominal -0.07); FieldSensors.cop_forward blends to it.
_COP_X_FORWARD = np.array([-0.38, -0.29, 0.16, 0.27, 0.36])


@dataclass(frozen=True)
class FieldSensors:
    """What differs between one pair of real insoles in a shoe and the nominal sensor model, drawn
    per clip by `random_field_sensors` (the nominal model is the lab's: rigid mounting, one cell
    sensitivity, no impacts).

    - heel-strike impact: the shoe's sole rings down after initial contact; the IMU feels a damped
      oscillation, mostly vertical, of a lognormal peak (median `shock_g`), and the foot's slap a
      pitch-rate transient;
    - insole in the shoe: the insole rolls and yaws against the foot, most in swing (`wobble_deg`
      rms, a smooth random rotation of the IMU about the insole's long and vertical axes);
    - pressure: one sensitivity per insole and per cell (foam, calibration), a narrower load patch
      (`patch`), a centre of pressure that moves forward earlier in stance (`cop_forward`), an
      insole size apart from the wearer's height;
    - sensor noise levels of this pair."""

    shock_g: float
    shock_sigma: float
    ring_hz: float
    ring_tau_s: float
    wobble_deg: Tuple[float, float]  # swing, stance (roll; yaw is half of it)
    insole_gain: Tuple[float, float]  # L, R
    cell_gain: np.ndarray  # [2, 16]
    patch: float  # x the load patch's spread
    cop_forward: float  # 0 nominal .. 1 the real walks' mid-stance CoP
    size: float  # x insole area
    acc_noise_g: float
    gyro_noise_dps: float


@dataclass(frozen=True)
class SideTiming:
    """When each insole of a pair samples (`make_clip(field=True)`): each runs on its own clock, so
    its samples fall `phase_s` after the device-rate grid (the earlier side at 0, the other within
    one period), and a share `drop` of each side's samples never arrives (radio, a full buffer);
    `seed` picks which."""

    phase_s: Tuple[float, float]  # L, R
    drop: Tuple[float, float]
    seed: int


def random_side_timing(rng: np.random.Generator) -> SideTiming:
    late = float(rng.uniform(0.0, 1.0 / DEVICE_HZ))
    phase = (0.0, late) if rng.random() < 0.5 else (late, 0.0)
    return SideTiming(phase_s=phase, drop=(float(rng.uniform(0.0, 0.01)), float(rng.uniform(0.0, 0.01))),
                      seed=int(rng.integers(2**31)))


def random_field_sensors(rng: np.random.Generator) -> FieldSensors:
    return FieldSensors(
        shock_g=float(rng.uniform(2.5, 5.0)), shock_sigma=float(rng.uniform(0.5, 0.9)),
        ring_hz=float(rng.uniform(12.0, 25.0)), ring_tau_s=float(rng.uniform(0.01, 0.025)),
        wobble_deg=(float(rng.uniform(1.5, 4.5)), float(rng.uniform(1.0, 3.0))),
        insole_gain=(float(rng.uniform(0.8, 1.25)), float(rng.uniform(0.8, 1.25))),
        cell_gain=np.exp(rng.normal(0.0, 0.25, (2, 16))),
        patch=float(rng.uniform(0.65, 1.0)), cop_forward=float(rng.uniform(0.4, 1.2)),
        size=float(rng.uniform(0.9, 1.1)),
        acc_noise_g=float(rng.uniform(0.003, 0.015)), gyro_noise_dps=float(rng.uniform(0.1, 0.8)),
    )


@dataclass
class SyntheticClip:
    """One synthetic recording and its ground truth (float32 arrays, L insole before R)."""

    fps: int  # 30, the model rate of joints / poses66 / insole
    joints: np.ndarray  # [F, 22, 3] global joint positions, m, Y up
    poses66: np.ndarray  # [F, 66] docs/authors-model.md §1 pose vectors (root displacement + 21 relative joints)
    insole: np.ndarray  # [F, 50] model input: world-frame, gravity-removed acceleration
    insole_imu_frame: np.ndarray  # [F, 50] as the device reports (IMU-frame acceleration, 1 g up)
    joints_100: np.ndarray  # [N, 22, 3]
    insole_100: np.ndarray  # [N, 50] world-frame acceleration
    insole_100_imu_frame: np.ndarray  # [N, 50]
    t_100: np.ndarray  # [N] s
    t: np.ndarray  # [F] s
    segments: np.ndarray  # [F] segment label per 30 Hz frame (str)
    segments_100: np.ndarray  # [N]
    height: float  # m
    mass: float  # kg
    imu_pos_100: np.ndarray  # [N, 2, 3] IMU position, m
    imu_rot_100: np.ndarray  # [N, 2, 3, 3] IMU orientation (IMU frame -> world) used by the recipe
    contact_100: np.ndarray  # [N, 2] bool, foot on the ground
    frame_to_sample: np.ndarray = field(repr=False)  # [F] the 100 Hz sample each 30 Hz frame reads
    device_hz: int = DEVICE_HZ
    timing: Optional[SideTiming] = None  # None: both sides sample together at the 100 Hz instants

    def samples(self) -> Iterator[Sample]:
        """The device stream: per 100 Hz instant a left then a right Sample (IMU-frame values); with
        `timing`, each side at its own instants (in time order) and with its lost samples left out."""
        if self.timing is not None:
            yield from self._timed_samples(self.timing)
            return
        raw = self.insole_100_imu_frame
        for n in range(len(self.t_100)):
            t_us = int(round(float(self.t_100[n]) * 1e6))
            for s, side in enumerate(SIDES):
                row = raw[n, s * FEATURES_PER_SIDE : (s + 1) * FEATURES_PER_SIDE]
                yield Sample(
                    side=side, seq=n & 0xFFFF, t_us=t_us,
                    pressure=row[PRESSURE].copy(), acc=row[ACC].copy(), gyro=row[GYRO].copy(),
                    force=float(row[FORCE]), cop=row[COP].copy(),
                )


    def _timed_samples(self, timing: SideTiming) -> Iterator[Sample]:
        # A side's reading at its own instant: the 100 Hz signal interpolated there (held at the
        # clip's end) and quantised again as the device quantises; force and CoP interpolated.
        t = np.asarray(self.t_100, np.float64)
        raw = self.insole_100_imu_frame.astype(np.float64)
        rng = np.random.default_rng(timing.seed)
        streams = []
        for s, side in enumerate(SIDES):
            o = s * FEATURES_PER_SIDE
            at = t + timing.phase_s[s]
            rows = np.stack([np.interp(at, t, raw[:, o + c]) for c in range(FEATURES_PER_SIDE)], -1)
            rows[:, PRESSURE] = np.maximum(_quantise(rows[:, PRESSURE], PRESSURE_STEP), 0.0)
            rows[:, ACC] = _quantise(rows[:, ACC], ACC_STEP)
            rows[:, GYRO] = _quantise(rows[:, GYRO], GYRO_STEP)
            keep = rng.random(len(t)) >= timing.drop[s]
            keep[0] = keep[-1] = True  # the recording's edges stay where the clip's are
            t_us = np.rint(at * 1e6).astype(np.int64)
            streams += [(int(t_us[n]), s, n, side, rows[n].astype(np.float32)) for n in np.nonzero(keep)[0]]
        streams.sort(key=lambda x: (x[0], x[1]))
        for t_us_n, _, n, side, row in streams:
            yield Sample(side=side, seq=int(n) & 0xFFFF, t_us=t_us_n, pressure=row[PRESSURE].copy(),
                         acc=row[ACC].copy(), gyro=row[GYRO].copy(), force=float(row[FORCE]), cop=row[COP].copy())


# ----------------------------------------------------------------------------- conversions


def world_acc_from_imu(acc_imu: np.ndarray, rot: np.ndarray, side: str) -> np.ndarray:
    """docs/authors-model.md §1 recipe: [..., 3] IMU-frame g -> world frame, gravity removed (g).

    rot [..., 3, 3] maps IMU axes to world; the left insole's Y is negated before rotating.
    """
    a = acc_imu * _MIRROR if side == "L" else acc_imu
    out = np.einsum("...ij,...j->...i", rot, a)
    out[..., 1] -= 1.0
    return out


def so3_log(rot: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations (angle < pi) -> [..., 3] rotation vectors (rad)."""
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                     rot[..., 1, 0] - rot[..., 0, 1]], -1)
    sin = np.sin(angle)
    # angle / (2 sin) -> 1/2 near zero (Taylor), exact otherwise
    scale = np.where(angle < 1e-6, 0.5 + angle**2 / 12, angle / (2 * np.where(sin == 0, 1, sin)))
    return skew * scale[..., None]


# ----------------------------------------------------------------------------- sensor model


def _smooth_noise(rng: np.random.Generator, n: int, width_s: float, hz: int) -> np.ndarray:
    """Slow zero-mean noise with unit standard deviation ([n])."""
    width = max(3, int(width_s * hz) | 1)
    w = np.hanning(width + 2)[1:-1]
    x = np.convolve(rng.standard_normal(n + width - 1), w / w.sum(), mode="valid")
    return x / max(x.std(), 1e-12)


def cell_pressures(force: np.ndarray, roll: np.ndarray, side_step: np.ndarray, sway: np.ndarray,
                   area: np.ndarray, cop_x: np.ndarray = _COP_X, patch: float = 1.0,
                   sensitivity: Optional[np.ndarray] = None) -> np.ndarray:
    """Unquantised cell pressures [N, 16] (N/cm²) for a foot load (N) at a stance roll (0..1).

    cop_x: CoP along the insole at the roll knots; patch: x the load patch's spread; sensitivity
    [16]: what each cell reads per unit of the pressure on it (the load itself sums to the force)."""
    x_c = np.interp(roll, _ROLL_KNOTS, cop_x) * (1 - 0.5 * side_step) + sway[:, 0]
    y_c = np.interp(roll, _ROLL_KNOTS, _COP_Y) + sway[:, 1]
    sx = np.interp(roll, _ROLL_KNOTS, _SPREAD_X) * patch
    k = _CELL_GAIN * np.exp(
        -0.5 * ((CELL_X - x_c[:, None]) / sx[:, None]) ** 2 - 0.5 * ((CELL_Y - y_c[:, None]) / (_SPREAD_Y * patch)) ** 2
    )  # [N, 16]
    p = force[:, None] * k / np.maximum(k @ area, 1e-300)[:, None]
    return p if sensitivity is None else p * sensitivity


def force_and_cop(pressure: np.ndarray, area: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Quantised cells [N, 16] -> total force [N] (N, whole newtons) and CoP [N, 2] (0 when unloaded)."""
    weighted = pressure * area
    total = weighted.sum(-1)
    cop = np.stack([weighted @ CELL_X, weighted @ CELL_Y], -1) / np.where(total > 0, total, 1.0)[:, None]
    return np.round(total), np.where(total[:, None] > 0, cop, 0.0)


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(x / step) * step


def _wobble(motion: gait.GaitMotion, idx: np.ndarray, field: FieldSensors,
            frng: np.random.Generator) -> np.ndarray:
    """[len(idx), 2, 3, 3] the insole's rotation against the foot (foot frame): roll about the long
    axis and yaw about the vertical, smooth random, larger in swing than in stance."""
    out = []
    for f in range(2):
        swing = 1.0 - gait._hann_smooth(motion.contact[:, f].astype(np.float64), 0.1)[idx]
        amp = np.radians(field.wobble_deg[0] * swing + field.wobble_deg[1] * (1.0 - swing))
        roll = amp * _smooth_noise(frng, len(idx), 0.15, DEVICE_HZ)
        yaw = 0.5 * amp * _smooth_noise(frng, len(idx), 0.15, DEVICE_HZ)
        out.append(gait.rot_z(roll) @ gait.rot_y(yaw))
    return np.stack(out, 1)


def _impacts(motion: gait.GaitMotion, sel: np.ndarray, field: FieldSensors,
             frng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """Heel-strike ring-down at the device samples `sel` (grid indices): world-frame acceleration
    [N, 2, 3] (g) and a pitch-rate transient about the insole's across axis [N, 2] (deg/s)."""
    t = motion.t[sel]
    acc = np.zeros((len(sel), 2, 3))
    pitch = np.zeros((len(sel), 2))
    for f in range(2):
        c = motion.contact[:, f]
        for i in np.flatnonzero(c[1:] & ~c[:-1]) + 1:
            ts = motion.t[i]
            near = (t >= ts) & (t < ts + 6 * field.ring_tau_s)
            if not near.any():
                continue
            peak = field.shock_g * float(np.exp(frng.normal(0.0, field.shock_sigma)))
            u = t[near] - ts
            # The time derivative of a damped sine (scaled to 1 at contact), less its mean over the
            # samples it covers: summed as the samples are (by an INS, by an orientation filter) it
            # adds nothing, so the sole's vibration leaves the foot's velocity and orientation as the
            # motion has them.
            omega, tau = 2 * np.pi * field.ring_hz, field.ring_tau_s
            ring = np.exp(-u / tau) * (np.cos(omega * u) - np.sin(omega * u) / (omega * tau))
            ring -= ring.mean()
            fwd = motion.foot_rot[i, f][:, 2] * np.array([1.0, 0.0, 1.0])
            fwd /= max(float(np.linalg.norm(fwd)), 1e-9)
            acc[near, f] += peak * ring[:, None] * (np.array([0.0, 1.0, 0.0]) - 0.6 * fwd)
            pitch[near, f] += 25.0 * peak * ring
    return acc, pitch


def _sensor_frames(motion: gait.GaitMotion, rng: np.random.Generator, n100: int, noise: bool,
                   residual: bool = False, field: Optional[FieldSensors] = None,
                   frng: Optional[np.random.Generator] = None) -> dict:
    """Insole readings at the 100 Hz sample times (and one sample either side for derivatives)."""
    i0 = gait.LEAD_S * gait.GRID_HZ
    idx = i0 + _DECIM_100 * np.arange(-1, n100 + 1)  # samples -1 .. N
    h = 1.0 / DEVICE_HZ
    body = motion.body
    imu_rel = body.foot_points()["imu"]
    area = CELL_AREA * (body.height / 1.75) ** 2 * (field.size if field else 1.0)
    # --- IMU pose: the foot frame, pitched by the shoe's drop and slightly rolled, axes re-ordered.
    pos = motion.joints[idx][:, gait.ANKLES] + np.einsum("nfij,j->nfi", motion.foot_rot[idx], imu_rel)
    # Mounted mirror-symmetrically: both insoles read a small +y at rest, as in the recordings.
    mounts = [
        gait.rot_x(np.radians(rng.uniform(6.0, 14.0))) @ gait.rot_z(-sign * np.radians(rng.uniform(0.0, 5.0)))
        for sign in (1.0, -1.0)
    ]
    insole = _wobble(motion, idx, field, frng) if field else np.broadcast_to(np.eye(3), (len(idx), 2, 3, 3))
    rot = np.stack([motion.foot_rot[idx, f] @ insole[:, f] @ mounts[f] @ _IMU_AXES for f in range(2)], 1)
    acc_world = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / (h * h) / gait.GRAVITY  # [N, 2, 3] g
    if field:
        shock, slap = _impacts(motion, idx[1:-1], field, frng)
        acc_world = acc_world + shock
    rel = np.einsum("nfji,nfjk->nfik", rot[:-1], rot[1:])  # R[n-1]^T R[n], samples 0 .. N
    step = np.degrees(so3_log(rel)) / h  # [N + 1, 2, 3] deg/s, mean rate over each sample interval
    # A gyro samples the rate at the instant, as the accelerometer's central difference does: the
    # mean of the intervals either side (the interval ahead alone would lead by half a sample).
    rate = 0.5 * (step[:-1] + step[1:])  # [N, 2, 3]
    if field:
        rate[..., 1] += slap  # IMU y is the foot's left: the pitch axis
    specific = acc_world.copy()
    specific[..., 1] += 1.0  # an accelerometer feels the floor pushing up: +1 g at rest
    acc_imu = np.einsum("nfji,nfj->nfi", rot[1:-1], specific)
    acc_imu[:, 0] *= _MIRROR
    rate[:, 0] *= -_MIRROR
    # --- load: total force shared by the feet in contact, weight shifting slowly when standing.
    n = n100
    sel = idx[1:-1]
    shift = 0.12 * _smooth_noise(rng, n, 3.0, DEVICE_HZ)
    share = motion.load[sel] * np.stack([1 + shift, 1 - shift], -1)
    share = share / np.maximum(share.sum(-1, keepdims=True), 1e-12)
    foot_force = motion.force[sel, None] * share  # [N, 2]
    idle = (1 - motion.gait[sel])[:, None]
    out = np.zeros((n, FEATURES))
    for f in range(2):
        sway = 0.03 * idle * np.stack([_smooth_noise(rng, n, 2.0, DEVICE_HZ) for _ in range(2)], -1)
        if field:
            cop_x = _COP_X + field.cop_forward * (_COP_X_FORWARD - _COP_X)
            p = cell_pressures(foot_force[:, f], motion.roll[sel, f], motion.side[sel], sway, area, cop_x,
                               field.patch, field.insole_gain[f] * field.cell_gain[f])
        else:
            p = cell_pressures(foot_force[:, f], motion.roll[sel, f], motion.side[sel], sway, area)
        acc, gyro = acc_imu[:, f], rate[:, f]
        acc_sd, gyro_sd = (field.acc_noise_g, field.gyro_noise_dps) if field else (0.01, 0.5)
        if noise:
            p = p + np.where(p > 0.1, rng.normal(0.0, 0.12, p.shape), 0.0)
            acc = acc + rng.normal(0.0, acc_sd, acc.shape) + rng.uniform(-0.01, 0.01, 3)
            gyro = gyro + rng.normal(0.0, gyro_sd, gyro.shape) + rng.uniform(-1.0, 1.0, 3)
        if residual:
            # the shoe and sock press a few cells lightly whatever the load, swing included
            p = p + np.maximum(rng.normal(-0.1, 0.12, p.shape), 0.0)
        p = np.maximum(_quantise(p, PRESSURE_STEP), 0.0)
        force, cop = force_and_cop(p, area)
        o = f * FEATURES_PER_SIDE
        out[:, o + PRESSURE.start : o + PRESSURE.stop] = p
        out[:, o + ACC.start : o + ACC.stop] = _quantise(acc, ACC_STEP)
        out[:, o + GYRO.start : o + GYRO.stop] = _quantise(gyro, GYRO_STEP)
        out[:, o + FORCE] = force
        out[:, o + COP.start : o + COP.stop] = cop
    world = out.copy()
    for f, side in enumerate(SIDES):
        o = f * FEATURES_PER_SIDE
        world[:, o + ACC.start : o + ACC.stop] = world_acc_from_imu(out[:, o + ACC.start : o + ACC.stop],
                                                                    rot[1:-1, f], side)
    return {"imu_frame": out, "world": world, "imu_pos": pos[1:-1], "imu_rot": rot[1:-1],
            "contact": motion.contact[sel]}


# ----------------------------------------------------------------------------- clips


def _rng(seed: Union[int, Sequence[int]]) -> np.random.Generator:
    try:
        return np.random.default_rng(seed)
    except (TypeError, ValueError):
        raise BridgeError(f"seed {seed!r} is not a non-negative integer (or a sequence of them)") from None


def _field_rng(seed: Union[int, Sequence[int]]) -> np.random.Generator:
    """The field variations' stream: a child of the clip's seed that no plain seed gives."""
    try:
        return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_FIELD_TAG,)))
    except (TypeError, ValueError, OverflowError):
        raise BridgeError(f"seed {seed!r} is not a non-negative integer (or a sequence of them)") from None


def make_clip(duration_s: float = 60.0, seed: Union[int, Sequence[int]] = 0, *,
              segments: Optional[Sequence[gait.SegmentSpec]] = None, height: Optional[float] = None,
              noise: bool = True, residual_pressure: bool = False, stand_first_s: float = 0.0,
              field: bool = False) -> SyntheticClip:
    """A synthetic recording: same seed, same clip.

    segments: None for a random sequence lasting duration_s, or a list of `gait.Segment` /
    (kind, duration_s) pairs (kinds: stand, walk, turn, jog, side_step, stop; a pair gets random
    speeds); then the clip lasts their total and duration_s is ignored.
    stand_first_s: with random segments, the person first stands still this long (within duration_s),
    as a wearer does while the insoles calibrate their orientation (firmware_bridge.imu_frame).
    height: body height in m (random in 1.55..1.95 when None). noise=False leaves out the random
    sensor noise and biases (readings are still quantised like the device's).
    residual_pressure: add the in-shoe residual pressure real insoles read with the foot off the
    ground (a cell or two at 0.25 N/cm², a few newtons in all; the shared walks read 0-10 N in
    swing), so that 'no load' is not exactly zero.
    field: vary what real insoles and walkers show and the nominal model leaves out, each drawn from
    a child stream of the seed (the nominal draws stay the same): the person's gait style
    (`gait.random_style`), walks at 0.5-2 m/s and turns at 0.4-1.5 m/s or a walkway session
    (`gait.field_segments`; (kind, duration) pairs get the same paces), and the insoles' impacts,
    wobble in the shoe, sensitivities and noise (`FieldSensors`). Training uses it; the demo and the
    tests' clips are nominal.
    """
    rng = _rng(seed)
    frng = _field_rng(seed) if field else None
    body = gait.make_body(rng, height)
    if segments is None:
        if not duration_s > 0:
            raise BridgeError(f"duration_s {duration_s} must be > 0 seconds")
        if not 0 <= stand_first_s < duration_s:
            raise BridgeError(f"stand_first_s {stand_first_s} must be >= 0 and shorter than the clip ({duration_s} s)")
        plan = gait.random_segments(duration_s - stand_first_s, rng)
        if frng is not None:
            plan = gait.field_segments(duration_s - stand_first_s, frng)
        if stand_first_s > 0:
            plan = [gait.Segment("stand", float(stand_first_s)), *plan]
    else:
        plan = gait.resolve_segments(segments, rng)
        if frng is not None:  # the speeds drawn for (kind, duration) pairs come from the field's ranges
            plan = [gait.field_pace(seg, frng) if not isinstance(spec, gait.Segment) else seg
                    for seg, spec in zip(plan, segments)]
        duration_s = float(sum(s.duration_s for s in plan))
    style = gait.random_style(frng) if frng is not None else None
    sensors_field = random_field_sensors(frng) if frng is not None else None
    motion = gait.make_motion(plan, duration_s, body, rng, style)
    n100 = int(round(duration_s * DEVICE_HZ))
    n30 = int(round(duration_s * MODEL_HZ))
    sensors = _sensor_frames(motion, rng, n100, noise, residual_pressure, sensors_field, frng)
    timing = random_side_timing(frng) if frng is not None else None  # drawn last: the draws before stay

    i0 = gait.LEAD_S * gait.GRID_HZ
    i100 = i0 + _DECIM_100 * np.arange(n100)
    i30 = i0 + _DECIM_30 * np.arange(-1, n30)  # frame -1 gives the first frame's displacement
    origin = motion.joints[i30[0], 0] * np.array([1.0, 0.0, 1.0])  # root of frame -1 on the origin
    joints30 = motion.joints[i30] - origin
    disp = joints30[1:, 0] - joints30[:-1, 0]  # [F, 3]
    rel = joints30[1:, 1:] - joints30[1:, :1]  # [F, 21, 3] relative to the root, world orientation
    poses66 = np.concatenate([disp, rel.reshape(n30, 63)], -1)
    pick = np.rint(np.arange(n30) * DEVICE_HZ / MODEL_HZ).astype(int)  # nearest device sample
    labels = np.asarray(gait.SEGMENT_KINDS)
    f32 = np.float32
    return SyntheticClip(
        fps=MODEL_HZ,
        joints=joints30[1:].astype(f32),
        poses66=poses66.astype(f32),
        insole=sensors["world"][pick].astype(f32),
        insole_imu_frame=sensors["imu_frame"][pick].astype(f32),
        joints_100=(motion.joints[i100] - origin).astype(f32),
        insole_100=sensors["world"].astype(f32),
        insole_100_imu_frame=sensors["imu_frame"].astype(f32),
        t_100=(np.arange(n100) / DEVICE_HZ),
        t=(np.arange(n30) / MODEL_HZ),
        segments=labels[motion.label[i30[1:]]],
        segments_100=labels[motion.label[i100]],
        height=body.height,
        mass=body.mass,
        imu_pos_100=(sensors["imu_pos"] - origin).astype(f32),
        imu_rot_100=sensors["imu_rot"].astype(f32),
        contact_100=sensors["contact"],
        frame_to_sample=pick,
        timing=timing,
    )


def dataset_seed(seed: int, index: int) -> Tuple[int, int, int]:
    """The seed make_dataset gives clip `index`; never equal to a plain integer seed."""
    return (int(seed), int(index), _DATASET_TAG)


def make_dataset(n_clips: int, duration_s: float, seed: int, *, window: int = 100,
                 stride: int = 50) -> Tuple[np.ndarray, np.ndarray]:
    """Training windows from n_clips random clips: insole [N, W, 50] (model units), poses [N, W, 66].

    Clip i uses make_clip(duration_s, dataset_seed(seed, i)), so integer seeds (demos, tests)
    never coincide with training clips.
    """
    if n_clips < 1 or window < 1 or stride < 1:
        raise BridgeError(f"make_dataset: n_clips={n_clips} window={window} stride={stride}: use values >= 1")
    if int(round(duration_s * MODEL_HZ)) < window:
        raise BridgeError(f"make_dataset: {duration_s} s clips are shorter than window={window} frames")
    insoles, poses = [], []
    for i in range(n_clips):
        clip = make_clip(duration_s, dataset_seed(seed, i))
        frames = len(clip.t)
        for start in range(0, frames - window + 1, stride):
            insoles.append(clip.insole[start : start + window])
            poses.append(clip.poses66[start : start + window])
    return np.stack(insoles), np.stack(poses)


@dataclass
class RecordedClip:
    """A clip as a real recording reaches the model: its device samples through the same frame
    pipeline as `s2m replay` (firmware_bridge.frames.stream_frames: in-the-wild orientation filter,
    calibration, 30 Hz resampling), with the ground truth turned into that pipeline's world frame."""

    insole: np.ndarray  # [F, 50] float32 model frames, exactly what a replay of clip.samples() gives
    poses66: np.ndarray  # [F, 66] float32 ground truth in the insoles' world frame
    joints: np.ndarray  # [F, 22, 3] float32 ditto
    yaw: np.ndarray  # [F] rad: the turn about +Y from the clip's frame to the insoles' (calibrated heading)


def turn_about_vertical(v: np.ndarray, angle: float) -> np.ndarray:
    """[..., 3] vectors turned by `angle` about +Y (x' = cos x + sin z, z' = cos z - sin x)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * z, y, c * z - s * x], -1)


def recorded_frames(clip: SyntheticClip, gain: Optional[float] = None,
                    calibration_s: Optional[float] = None) -> RecordedClip:
    """Run clip.samples() through the replay's frame pipeline and align the ground truth with it.

    The pipeline's world frame takes its heading from each insole at calibration, which the clip's
    own world frame does not share: the heading offset is the least-squares turn from the clip's
    world-frame foot acceleration to the pipeline's (both feet pooled), and the ground truth is
    turned by it frame by frame, so poses and insole frames agree as they would for a recorded
    person (root displacement and joints in the insoles' frame; the root height kept).
    """
    from ..frames import stream_frames
    from ..imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN

    table = stream_frames(clip.samples(), DEFAULT_GAIN if gain is None else gain,
                          DEFAULT_CALIBRATION_S if calibration_s is None else calibration_s)
    n = len(clip.t)
    if len(table) != n or not np.allclose(table.t_s, clip.t, atol=1e-6):
        raise BridgeError(f"the frame pipeline gave {len(table)} frames for a clip of {n}: the clip's samples "
                          "must be evenly spaced and complete")
    # The calibrated heading drifts slowly (yaw is unobservable from gravity), so the offset is
    # followed over time: least squares over a 10 s window, the whole clip's fit where the feet
    # hardly accelerate (standing).
    cross = np.zeros(n)
    dot = np.zeros(n)
    for lo in (ACC.start, FEATURES_PER_SIDE + ACC.start):
        a = table.features[:, lo : lo + 3].astype(np.float64)
        b = clip.insole[:, lo : lo + 3].astype(np.float64)
        cross += a[:, 0] * b[:, 2] - a[:, 2] * b[:, 0]
        dot += a[:, 0] * b[:, 0] + a[:, 2] * b[:, 2]
    win = np.hanning(min(int(10 * MODEL_HZ), n - 1 - n % 2) + 1)  # odd, no longer than the clip
    local_cross, local_dot = np.convolve(cross, win, "same"), np.convolve(dot, win, "same")
    yaw = np.arctan2(local_cross + 1e-3 * cross.sum(), local_dot + 1e-3 * dot.sum())  # [F]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    v = clip.poses66.reshape(n, 22, 3).astype(np.float64)
    v = np.stack([c * v[..., 0] + s * v[..., 2], v[..., 1], c * v[..., 2] - s * v[..., 0]], -1)
    poses = v.reshape(n, 66)
    root = np.cumsum(v[:, 0], axis=0)
    root[:, 1] = clip.joints[:, 0, 1]
    joints = np.concatenate([root[:, None], root[:, None] + v[:, 1:]], 1)
    return RecordedClip(table.features.astype(np.float32), poses.astype(np.float32), joints.astype(np.float32),
                        yaw.astype(np.float32))


def as_recorded(clip: SyntheticClip, gain: Optional[float] = None,
                calibration_s: Optional[float] = None) -> SyntheticClip:
    """The clip as a replay of its recording sees it: `insole` is the frame pipeline's output
    (`recorded_frames`), and every ground-truth position (30 Hz and device-rate joints, IMU
    positions and orientations, `poses66`) and the device-rate world-frame acceleration are turned
    into the pipeline's calibrated heading. `insole_imu_frame` and `insole_100_imu_frame` are the
    device's own readings and stay as they are."""
    rec = recorded_frames(clip, gain, calibration_s)
    yaw_100 = np.interp(clip.t_100, clip.t, rec.yaw.astype(np.float64))
    c, s = np.cos(yaw_100), np.sin(yaw_100)
    turn = np.array([[c, np.zeros_like(c), s], [np.zeros_like(c), np.ones_like(c), np.zeros_like(c)],
                     [-s, np.zeros_like(c), c]]).transpose(2, 0, 1)  # [N, 3, 3], as turn_about_vertical
    f32 = np.float32
    world_100 = clip.insole_100.astype(np.float64).copy()
    for lo in (ACC.start, FEATURES_PER_SIDE + ACC.start):
        world_100[:, lo : lo + 3] = np.einsum("nij,nj->ni", turn, world_100[:, lo : lo + 3])
    # Device-rate positions: the turned root path (interpolated) plus root-relative offsets turned.
    old_root = clip.joints_100[:, :1].astype(np.float64)  # [N, 1, 3]
    new_root = np.stack([np.interp(clip.t_100, clip.t, rec.joints[:, 0, k]) for k in range(3)], -1)[:, None]

    def moved(points: np.ndarray) -> np.ndarray:  # [N, k, 3]
        return (new_root + np.einsum("nij,nkj->nki", turn, points.astype(np.float64) - old_root)).astype(f32)

    return replace(
        clip,
        joints=rec.joints, poses66=rec.poses66, insole=rec.insole,
        joints_100=moved(clip.joints_100), insole_100=world_100.astype(f32), imu_pos_100=moved(clip.imu_pos_100),
        imu_rot_100=np.einsum("nij,nkjl->nkil", turn, clip.imu_rot_100.astype(np.float64)).astype(f32),
    )
