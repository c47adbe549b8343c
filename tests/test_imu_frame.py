"""The in-the-wild IMU frame: synthetic gait with known orientation, and the real recordings."""
from __future__ import annotations

import math
from pathlib import Path
from typing import List, NamedTuple

import numpy as np
import pytest

from firmware_bridge import BridgeError, read_opengo
from firmware_bridge.imu_frame import (
    AttitudeConfig,
    InsoleAttitude,
    WorldFrameStream,
    samples_to_world,
    tilt_deg,
    to_world_frame,
)
from firmware_bridge.resample import FrameAssembler
from firmware_bridge.samples import Sample

RATE = 100.0
STILL_S = 2.0  # standing before walking; the filter calibrates on the first 1 s
STEP_S = 1.0  # one step per second ...
SWING_S = 0.4  # ... the foot moving for 0.4 s of it, flat and still for the rest
MIRROR_Y = np.diag([1.0, -1.0, 1.0])


def rot(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


# the insole IMU has Z up when the foot is flat (as in the real recordings), a few degrees off
MOUNT = rot(0, -math.pi / 2) @ rot(1, math.radians(8)) @ rot(0, math.radians(5))


def turn_sign(step: int) -> int:
    return 1 if (step // 5) % 2 == 0 else -1  # five steps turning left, five turning right


def foot_angles(t: float) -> tuple:
    """(heading, pitch, roll) of the foot in radians: smooth swings, 12 degree turn per step."""
    if t < STILL_S:
        return 0.0, 0.0, 0.0
    step, tau = divmod(t - STILL_S, STEP_S)
    step = int(step)
    finished = step + (1 if tau >= SWING_S else 0)
    heading = math.radians(12) * sum(turn_sign(j) for j in range(finished))
    if tau >= SWING_S:
        return heading, 0.0, 0.0
    u = tau / SWING_S
    envelope = math.sin(math.pi * u) ** 2
    heading += math.radians(12) * turn_sign(step) * (u - math.sin(2 * math.pi * u) / (2 * math.pi))
    pitch = math.radians(35) * envelope * math.sin(2 * math.pi * u + 0.4)
    roll = math.radians(10) * envelope * math.sin(4 * math.pi * u)
    return heading, pitch, roll


def sensor_to_world(t: float) -> np.ndarray:
    heading, pitch, roll = foot_angles(t)
    return rot(1, heading) @ rot(2, pitch) @ rot(0, roll) @ MOUNT


def foot_acceleration(t: float) -> np.ndarray:
    """World-frame linear acceleration (g): forward push and brake, lift and set down, in swing."""
    if t < STILL_S or (t - STILL_S) % STEP_S >= SWING_S:
        return np.zeros(3)
    u = ((t - STILL_S) % STEP_S) / SWING_S
    envelope = math.sin(math.pi * u) ** 2
    local = envelope * np.array([2.5 * math.sin(2 * math.pi * u), 1.2 * math.sin(4 * math.pi * u),
                                 0.3 * math.sin(2 * math.pi * u)])
    return rot(1, foot_angles(t)[0]) @ local


def body_rate_dps(t: float, h: float = 1e-6) -> np.ndarray:
    """Angular rate in the sensor frame, from R^T dR/dt of the analytic orientation."""
    skew = sensor_to_world(t).T @ (sensor_to_world(t + h) - sensor_to_world(t - h)) / (2 * h)
    return np.degrees([skew[2, 1], skew[0, 2], skew[1, 0]])


class Gait(NamedTuple):
    t_us: np.ndarray  # [N]
    acc: np.ndarray  # [N, 3] g, sensor frame (what the insole reports)
    gyro: np.ndarray  # [N, 3] deg/s, with bias and noise
    up_in_sensor: np.ndarray  # [N, 3] true world-up in the sensor frame
    vertical: np.ndarray  # [N] true world vertical linear acceleration, g


def make_gait(duration_s: float, bias_dps=(1.5, -2.0, 1.0), drift_dps_per_min=(0.4, -0.4, 0.3),
              gyro_noise_dps: float = 0.15, acc_noise_g: float = 0.004, seed: int = 0) -> Gait:
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * RATE) + 1) / RATE
    acc, gyro, up, vertical = [], [], [], []
    for ti in t:
        r = sensor_to_world(ti)
        linear = foot_acceleration(ti)
        acc.append(r.T @ (linear + [0.0, 1.0, 0.0]))  # an accelerometer reads +1 g up at rest
        gyro.append(body_rate_dps(ti))
        up.append(r.T @ [0.0, 1.0, 0.0])
        vertical.append(linear[1])
    walking_min = np.clip(t - STILL_S, 0, None) / 60.0
    bias = np.asarray(bias_dps) + np.outer(walking_min, drift_dps_per_min)
    gyro = np.array(gyro) + bias + rng.normal(0, gyro_noise_dps, (len(t), 3))
    acc = np.array(acc) + rng.normal(0, acc_noise_g, (len(t), 3))
    return Gait(np.round(t * 1e6).astype(np.int64), acc.astype(np.float32), gyro.astype(np.float32),
                np.array(up), np.array(vertical))


def track(side: str, gait: Gait, **settings) -> tuple:
    """Run one side's filter over the gait: (tilt error per sample in degrees, world acc [N, 3])."""
    attitude = InsoleAttitude(side, AttitudeConfig(**settings))
    window = gait.t_us < 1_000_000
    attitude.calibrate(gait.acc[window], gait.gyro[window])
    mirror = MIRROR_Y if side == "L" else np.eye(3)  # the left insole's local frame has Y negated
    tilt, world = np.empty(len(gait.t_us)), np.empty((len(gait.t_us), 3))
    for i in range(len(gait.t_us)):
        world[i] = attitude.update(int(gait.t_us[i]), gait.acc[i], gait.gyro[i])
        tilt[i] = tilt_deg(attitude.quaternion, tuple(mirror @ gait.up_in_sensor[i]))
    return tilt, world


@pytest.fixture(scope="module")
def gait() -> Gait:
    return make_gait(STILL_S + 60.0)


@pytest.mark.parametrize("side", ["L", "R"])
def test_correction_keeps_tilt_within_one_degree_for_a_minute(gait: Gait, side: str) -> None:
    assert np.abs(gait.gyro).max() > 300  # real gait-like rates ...
    assert np.linalg.norm(gait.acc, axis=1).max() > 2.0  # ... and accelerations
    tilt, world = track(side, gait)
    assert tilt.max() <= 1.0
    assert tilt[-500:].max() <= 1.0  # the last 5 s
    assert np.sqrt(np.mean((world[:, 1] - gait.vertical) ** 2)) < 0.01  # g


def test_pure_integration_drifts(gait: Gait) -> None:
    tilt, world = track("R", gait, gain=0.0)
    assert tilt[-1] > 5.0  # the bias drift after calibration is integrated into the attitude
    assert np.sqrt(np.mean((world[:, 1] - gait.vertical) ** 2)) > 0.03
    corrected, _ = track("R", gait)
    assert corrected[-1] < tilt[-1] / 5


def test_pure_integration_without_bias_or_noise_is_accurate() -> None:
    clean = make_gait(STILL_S + 20.0, bias_dps=(0, 0, 0), drift_dps_per_min=(0, 0, 0), gyro_noise_dps=0.0,
                      acc_noise_g=0.0)
    for side in "LR":  # the mirrored left frame must integrate as consistently as the right one
        tilt, world = track(side, clean, gain=0.0)
        assert tilt.max() < 0.5
        assert np.abs(world[:, 1] - clean.vertical).max() < 0.02


def test_left_and_right_agree_on_the_same_motion(gait: Gait) -> None:
    left_tilt, left_world = track("L", gait)
    right_tilt, right_world = track("R", gait)
    assert np.allclose(left_tilt, right_tilt, atol=1e-3)
    assert np.allclose(left_world[:, 1], right_world[:, 1], atol=1e-4)  # vertical: mirror-free


def test_calibration_sets_up_and_initial_heading() -> None:
    flat = np.tile([0.0, 0.0, 1.0], (100, 1))
    gyro = np.tile([0.5, -1.0, 2.0], (100, 1))
    right, left = InsoleAttitude("R"), InsoleAttitude("L")
    right.calibrate(flat, gyro)
    left.calibrate(flat, gyro)
    # shortest rotation taking IMU Z (up) to world Y: IMU X stays world X, IMU Y becomes -Z
    from firmware_bridge.imu_frame import quat_rotate
    assert np.allclose(quat_rotate(right.quaternion, (1, 0, 0)), (1, 0, 0))
    assert np.allclose(quat_rotate(right.quaternion, (0, 1, 0)), (0, 0, -1))
    assert np.allclose(quat_rotate(right.quaternion, (0, 0, 1)), (0, 1, 0))
    assert np.allclose(np.degrees(right.gyro_bias), (0.5, -1.0, 2.0))
    assert np.allclose(np.degrees(left.gyro_bias), (-0.5, -1.0, -2.0))  # mirrored pseudo-vector
    # any resting orientation: the world acceleration of the resting foot is zero
    rng = np.random.default_rng(3)
    for side in "LR":
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        reading = q.T @ [0.0, 1.0, 0.0]
        attitude = InsoleAttitude(side)
        attitude.calibrate(np.tile(reading, (50, 1)), np.zeros((50, 3)))
        for k in range(50):
            world = attitude.update(k * 10_000, reading, np.zeros(3))
        assert np.abs(world).max() < 1e-6


def test_calibration_refuses_data_that_is_not_at_rest() -> None:
    with pytest.raises(BridgeError, match=r"insole L: mean acceleration .* 0.00 g.*source_frame='world'"):
        InsoleAttitude("L").calibrate(np.zeros((10, 3)), np.zeros((10, 3)))
    with pytest.raises(BridgeError, match="gain=-1"):
        to_world_frame(np.zeros((4, 50)), 100.0, gain=-1.0)
    with pytest.raises(BridgeError, match="unknown IMU frame setting.*speed"):
        WorldFrameStream(speed=2)
    with pytest.raises(BridgeError, match="source_frame 'earth'"):
        samples_to_world([], source_frame="earth")
    with pytest.raises(BridgeError, match=r"\[N, 50\]"):
        to_world_frame(np.zeros((4, 49)), 100.0)


def test_gain_zero_means_no_accelerometer_at_all(gait: Gait) -> None:
    attitude = InsoleAttitude("R", AttitudeConfig(gain=0.0, bias_gain=0.5))
    attitude.calibrate(gait.acc[:100], gait.gyro[:100])
    start_bias = attitude.gyro_bias
    for i in range(100, 1000):
        attitude.update(int(gait.t_us[i]), gait.acc[i], gait.gyro[i])
    assert attitude.gyro_bias == start_bias


def gait_samples(gait: Gait) -> List[Sample]:
    out = []
    for i in range(len(gait.t_us)):
        for side in "LR":
            out.append(Sample(side=side, seq=i % 65536, t_us=int(gait.t_us[i]),
                              pressure=np.full(16, 1.0, np.float32), acc=gait.acc[i].copy(),
                              gyro=gait.gyro[i].copy(), force=100.0, cop=np.zeros(2, np.float32)))
    return out


def test_stream_batch_and_table_forms_agree(gait: Gait) -> None:
    samples = gait_samples(gait)[:2 * 800]
    stream = WorldFrameStream()
    streamed: List[Sample] = []
    for k, sample in enumerate(samples):
        out = stream.push(sample)
        if k < 2 * 99:
            assert out == []  # held back while the 1 s calibration window is open
        streamed += out
    streamed += stream.flush()
    assert [(s.side, s.t_us) for s in streamed] == [(s.side, s.t_us) for s in samples]  # same order
    batch = samples_to_world(samples)
    assert all(a == b for a, b in zip(streamed, batch)) and len(batch) == len(samples)
    pairs = zip(samples[::2], samples[1::2])
    table = np.stack([np.concatenate([left.features(), right.features()]) for left, right in pairs])
    world_table = to_world_frame(table, RATE)
    assert np.array_equal(world_table[:, 16:19], np.stack([s.acc for s in batch[::2]]))
    assert np.array_equal(world_table[:, 41:44], np.stack([s.acc for s in batch[1::2]]))
    assert np.array_equal(np.delete(world_table, np.r_[16:19, 41:44], axis=1),
                          np.delete(table, np.r_[16:19, 41:44], axis=1))  # gyro stays in the IMU frame
    # a recording shorter than the calibration window is calibrated at flush
    short = samples_to_world(samples[:40])
    assert len(short) == 40 and np.isfinite(np.stack([s.acc for s in short])).all()


def test_non_finite_samples_do_not_poison_the_filter(gait: Gait) -> None:
    samples = gait_samples(gait)[:2 * 300]
    broken = [Sample(side=s.side, seq=s.seq, t_us=s.t_us, pressure=s.pressure, acc=s.acc.copy(), gyro=s.gyro,
                     force=s.force, cop=s.cop) for s in samples]
    broken[401].acc[0] = np.nan  # a right sample at 2.0 s
    clean_out, broken_out = samples_to_world(samples), samples_to_world(broken)
    assert np.isnan(broken_out[401].acc).all()
    assert all(a == b for i, (a, b) in enumerate(zip(clean_out, broken_out)) if i < 401 or i % 2 == 0)
    # one interval integrated over 20 ms instead of 2 x 10 ms: a tiny difference, no NaN
    assert np.isfinite(broken_out[-1].acc).all()
    assert np.allclose(clean_out[-1].acc, broken_out[-1].acc, atol=5e-3)


def test_pass_through_for_world_frame_data(recordings_dir: Path) -> None:
    rec = read_opengo(recordings_dir / "opengo_walk_fast.txt")
    assert np.array_equal(to_world_frame(rec.raw, rec.rate_hz, source_frame="world"), rec.raw)
    samples = list(rec.samples())[:50]
    assert samples_to_world(samples, source_frame="world") == samples


def standing(frames: np.ndarray, side_offset: int, after_s: float, t_s: np.ndarray) -> np.ndarray:
    """Frames where the foot is still: gyro within 5 deg/s of its resting value for >= 0.5 s."""
    gyro = frames[:, side_offset + 19:side_offset + 22]
    rest = np.median(gyro[:20], axis=0)
    still = np.linalg.norm(gyro - rest, axis=1) < 5.0
    run = np.convolve(still.astype(float), np.ones(15), mode="same") >= 15  # centred 0.5 s
    return run & (t_s > t_s[0] + after_s)


@pytest.mark.parametrize("name", ["opengo_walk_fast.txt", "opengo_walk_normal.txt"])
def test_real_recordings_vertical_acceleration_averages_zero_while_standing(recordings_dir: Path,
                                                                           name: str) -> None:
    rec = read_opengo(recordings_dir / name)
    result = rec.world_resampled()
    frames, t = result.features, result.t_s
    assert frames.shape == rec.frames().shape
    for off in (0, 25):
        after_walk = standing(frames, off, 3.0, t)  # standing after several metres of walking
        assert after_walk.sum() > 30
        assert abs(frames[after_walk, off + 17].mean()) < 0.03  # g
        assert np.abs(frames[after_walk, off + 16:off + 19].mean(axis=0)).max() < 0.03
        at_start = standing(frames, off, 0.0, t) & (t < t[0] + 1.5)
        assert abs(frames[at_start, off + 17].mean()) < 0.03
        assert abs(frames[:, off + 17].mean()) < 0.03  # the foot ends where it started vertically
        assert frames[:, off + 17].std() > 0.3  # the walking itself is there
    # without bias removal or correction, the gyro bias (~5 deg/s) tilts the frame within seconds
    drifting = rec.world_resampled(gain=0.0, remove_gyro_bias=False).features
    still = standing(frames, 25, 3.0, t)
    assert np.abs(drifting[still, 41:44].mean(axis=0)).max() > 0.05


def test_world_frames_stream_equals_batch(recordings_dir: Path) -> None:
    rec = read_opengo(recordings_dir / "opengo_walk_normal.txt", trim=False)
    batch = rec.world_resampled()
    converter, assembler = WorldFrameStream(), FrameAssembler()
    frames = []
    for sample in rec.samples():
        for world in converter.push(sample):
            frames += assembler.push(world)
    for world in converter.flush():
        frames += assembler.push(world)
    frames += assembler.flush()
    assert np.array_equal(np.stack([f.features for f in frames]), batch.features, equal_nan=True)
    assert np.array_equal(np.array([f.flags for f in frames], np.uint8), batch.flags)
    assert np.array_equal(rec.world_frames(), batch.features, equal_nan=True)
    # the table form on evenly spaced 100 Hz rows (fill="keep": NaN where a side is missing)
    fast = read_opengo(recordings_dir / "opengo_walk_fast.txt", fill="keep")
    table = to_world_frame(fast.raw, fast.rate_hz)
    by_sample = samples_to_world(fast.samples())
    left_rows = np.nonzero(fast.valid[:, 0])[0]
    left_acc = np.stack([s.acc for s in by_sample if s.side == "L"])
    assert np.array_equal(table[left_rows, 16:19], left_acc)
    assert np.isnan(table[~fast.valid[:, 0], 16:19]).all()
