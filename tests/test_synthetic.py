"""Synthetic gait + insole data: physical plausibility, sensor conventions, determinism, API."""
from __future__ import annotations

from typing import List, Tuple

import numpy as np
import pytest

from firmware_bridge.errors import BridgeError
from firmware_bridge.features import FEATURES_PER_SIDE
from firmware_bridge.samples import Sample
from firmware_bridge.synthetic import CELL_AREA, dataset_seed, gait, make_clip, make_dataset

G = 9.81
ACC = {"L": slice(16, 19), "R": slice(41, 44)}
GYRO = {"L": slice(19, 22), "R": slice(44, 47)}
FORCE = {"L": 22, "R": 47}
COP_X = {"L": 23, "R": 48}
PRESSURE = {"L": slice(0, 16), "R": slice(25, 41)}
SIDES = ("L", "R")


def runs(mask: np.ndarray) -> List[Tuple[int, int]]:
    """[start, stop) of every run of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.where(edges == 1)[0], np.where(edges == -1)[0]))


def speed(x: np.ndarray, hz: float) -> np.ndarray:
    return np.linalg.norm(np.gradient(x.astype(np.float64), 1.0 / hz, axis=0), axis=-1)


def rodrigues(w: np.ndarray) -> np.ndarray:
    """[N, 3] rotation vectors -> [N, 3, 3] (written here, independent of the module)."""
    angle = np.linalg.norm(w, axis=-1)[:, None, None]
    k = w / np.maximum(angle[:, 0], 1e-12)
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx -= kx.transpose(0, 2, 1)
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    rel = np.einsum("nji,njk->nik", a, b)
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def mixed():
    """A noise-free clip crossing every kind of segment."""
    segs = [("walk", 5.0), ("turn", 4.0), ("stop", 2.2), ("jog", 5.0), ("side_step", 3.0), ("stand", 2.5)]
    return make_clip(seed=11, segments=segs, noise=False)


@pytest.fixture(scope="module")
def walk():
    return make_clip(seed=4, segments=[gait.Segment("walk", 10.0, speed=1.3)], height=1.8)


@pytest.fixture(scope="module")
def random_clip():
    return make_clip(60.0, seed=0)


# ----------------------------------------------------------------------------- API and layout


def test_shapes_dtypes_and_labels(random_clip):
    c = random_clip
    assert c.fps == 30 and c.device_hz == 100
    assert c.joints.shape == (1800, 22, 3) and c.poses66.shape == (1800, 66)
    assert c.insole.shape == c.insole_imu_frame.shape == (1800, 50)
    assert c.joints_100.shape == (6000, 22, 3) and c.insole_100_imu_frame.shape == (6000, 50)
    assert c.t_100.shape == (6000,) and np.allclose(np.diff(c.t_100), 0.01)
    for a in (c.joints, c.poses66, c.insole, c.insole_imu_frame, c.joints_100, c.insole_100_imu_frame):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    assert set(c.segments) <= set(gait.SEGMENT_KINDS) and len(set(c.segments)) >= 4
    assert 1.55 <= c.height <= 1.95


def test_same_seed_same_clip_other_seed_other_clip():
    a, b, other = make_clip(8.0, seed=3), make_clip(8.0, seed=3), make_clip(8.0, seed=4)
    assert np.array_equal(a.joints_100, b.joints_100)
    assert np.array_equal(a.insole_100_imu_frame, b.insole_100_imu_frame)
    assert np.array_equal(a.segments, b.segments) and a.height == b.height
    assert not np.allclose(a.joints_100, other.joints_100)


def test_heights_vary_and_can_be_set():
    heights = [make_clip(2.0, seed=s).height for s in range(8)]
    assert all(1.55 <= h <= 1.95 for h in heights) and np.ptp(heights) > 0.1
    short = make_clip(seed=1, segments=[("stand", 2.0)], height=1.6)
    tall = make_clip(seed=1, segments=[("stand", 2.0)], height=1.9)
    assert short.height == 1.6
    # Standing head height scales with the body (head joint about 0.94 of the height up).
    for c in (short, tall):
        assert abs(c.joints[:, 13, 1].mean() / c.height - 0.94) < 0.02
    assert tall.mass > 0 and 40 < short.mass < 110


def test_bad_arguments_raise_one_line_errors():
    with pytest.raises(BridgeError, match="unknown kind 'run'") as e:
        make_clip(seed=0, segments=[("walk", 2.0), ("run", 3.0)])
    assert "\n" not in str(e.value) and "segment 1" in str(e.value)
    with pytest.raises(BridgeError, match="height"):
        make_clip(5.0, seed=0, height=3.0)
    with pytest.raises(BridgeError, match="duration"):
        make_clip(seed=0, segments=[("walk", -1.0)])


# ----------------------------------------------------------------------------- skeleton and feet


def test_bones_are_rigid_and_feet_stay_above_the_floor(mixed):
    j = mixed.joints_100.astype(np.float64)
    for child, parent in enumerate(gait.PARENTS):
        if parent >= 0:
            length = np.linalg.norm(j[:, child] - j[:, parent], axis=-1)
            assert length.std() < 2e-4, gait.JOINT_NAMES[child]
    assert j[:, list(gait.TOES), 1].min() > 0.005
    assert j[:, list(gait.ANKLES), 1].min() > 0.05
    # The legs never cross, side steps included: the left ankle stays on the body's left.
    left = j[:, 1] - j[:, 5]
    left /= np.linalg.norm(left, axis=-1, keepdims=True)
    assert np.einsum("ni,ni->n", j[:, 3] - j[:, 7], left).min() > 0.03


def test_stance_feet_do_not_slide_and_swing_feet_move(mixed):
    j = mixed.joints_100
    stances = 0
    for f, (ankle, toe) in enumerate(zip(gait.ANKLES, gait.TOES)):
        v_ankle, v_toe = speed(j[:, ankle], 100), speed(j[:, toe], 100)
        for start, stop in runs(mixed.contact_100[:, f]):
            if stop - start < 15 or start == 0 or stop == len(j):
                continue
            stances += 1
            if stop - start >= 45:  # walking or standing (a jogging heel leaves before mid-stance)
                n = stop - start
                middle = slice(start + n // 4, start + n // 2)
                # Foot flat (after the heel roll, before the heel rises): the whole foot is still.
                assert v_ankle[middle].max() < 0.03 and v_toe[middle].max() < 0.03
            # Push-off: the heel rises about the planted ball: the ankle lifts, the toe joint
            # (just above the ball) hardly moves.
            late = slice(stop - (stop - start) // 4, stop - 1)
            assert np.all(v_toe[late] <= 0.2 * v_ankle[late] + 0.01) and v_ankle[late].max() > 0.3
        swing = ~mixed.contact_100[:, f]
        assert v_ankle[swing].max() > 2.0  # jogging swings are fast
    assert stances > 20


def test_walking_speed_cadence_and_turning():
    segs = [gait.Segment("walk", 8.0, speed=0.8), gait.Segment("walk", 8.0, speed=1.6),
            gait.Segment("turn", 8.0, speed=1.0, turn_rate=0.5),
            gait.Segment("side_step", 6.0, side_speed=0.5)]
    c = make_clip(seed=2, segments=segs, noise=False, height=1.75)
    root = c.joints[:, 0].astype(np.float64)
    hips = c.joints[:, 1] - c.joints[:, 5]  # right hip -> left hip: the body's left
    heading = np.unwrap(np.arctan2(-hips[:, 2], hips[:, 0]))

    def window(t0: float, t1: float) -> slice:
        return slice(int(t0 * 30), int(t1 * 30))

    for (t0, t1), v in (((3, 7), 0.8), ((11, 15), 1.6)):
        s = window(t0, t1)
        travelled = np.linalg.norm(root[s.stop, [0, 2]] - root[s.start, [0, 2]]) / (t1 - t0)
        assert abs(travelled - v) < 0.1 * v
    slow, fast = (len(runs(c.contact_100[int(t0 * 100):int(t1 * 100), 0])) for t0, t1 in ((3, 7), (11, 15)))
    assert fast > slow  # faster walking: more steps in the same time
    turned = heading[window(17, 23).stop] - heading[window(17, 23).start]
    assert abs(turned - 0.5 * 6.0) < 0.4
    # Side steps: the body moves to its left, not forward.
    s = window(26.0, 29.0)
    move = root[s.stop] - root[s.start]
    left = hips[s.start] / np.linalg.norm(hips[s.start])
    assert np.dot(move, left) / 3.0 > 0.4 and abs(np.dot(move, [-left[2], 0, left[0]])) < 0.2


def test_a_short_stop_plants_both_feet(mixed):
    in_stop = mixed.segments_100 == "stop"
    planted = mixed.contact_100.all(axis=1) & in_stop
    longest = max((b - a for a, b in runs(planted)), default=0)
    assert longest >= 50  # at least half a second standing still on both feet
    a, b = max(runs(planted), key=lambda r: r[1] - r[0])
    assert speed(mixed.joints_100[a:b, 0], 100).max() < 0.1  # only a little sway


# ----------------------------------------------------------------------------- pressure and force


def test_pressure_rolls_from_heel_to_toes_in_walking_stance(walk):
    c = walk
    area = CELL_AREA * (c.height / 1.75) ** 2
    checked = 0
    for side in SIDES:
        x = c.insole_100_imu_frame
        for start, stop in runs(x[:, FORCE[side]] > 0):
            if stop - start < 40 or start == 0 or stop == len(x) or c.t_100[start] < 1.0:
                continue
            cells = x[start:stop, PRESSURE[side]] * area
            heel = cells[:, :8].sum(1) / np.maximum(cells.sum(1), 1e-9)
            n = stop - start
            assert heel[: n // 10].mean() > 0.8  # heel strike loads cells 1-8
            assert heel[-n // 10 :].mean() < 0.2  # push-off loads cells 9-16
            cop = x[start:stop, COP_X[side]]
            ranks = np.argsort(np.argsort(cop))
            assert np.corrcoef(np.arange(n), ranks)[0, 1] > 0.9  # CoP moves heel -> toe
            assert cop[: n // 10].mean() < -0.2 and cop[-n // 10 :].mean() > 0.15
            checked += 1
    assert checked >= 12


def test_pressures_are_quantised_and_force_and_cop_follow_the_cells(walk):
    x = walk.insole_100_imu_frame.astype(np.float64)
    area = CELL_AREA * (walk.height / 1.75) ** 2
    for side in SIDES:
        p = x[:, PRESSURE[side]]
        assert np.allclose(p * 4, np.round(p * 4)) and p.min() >= 0
        assert np.array_equal(x[:, FORCE[side]], np.round(p @ area))
        cop = x[:, COP_X[side]]
        assert np.all(np.abs(cop) <= 0.5) and np.all(cop[x[:, FORCE[side]] == 0] == 0)


def test_quiet_standing_force_is_body_weight_shared_by_both_feet():
    c = make_clip(seed=6, segments=[("stand", 6.0)])
    weight = c.mass * G
    x = c.insole_100_imu_frame
    total = x[:, FORCE["L"]] + x[:, FORCE["R"]]
    assert abs(total.mean() / weight - 1) < 0.02
    assert np.all(np.abs(total / weight - 1) < 0.06)
    share = x[:, FORCE["L"]] / total
    assert 0.25 < share.min() and share.max() < 0.75 and share.std() > 0.005  # weight shifts a little
    # At rest the IMU reads gravity (the shoe pitches it toe-down: x < 0, z close to 1 g).
    for side in SIDES:
        acc = x[:, ACC[side]]
        assert abs(np.linalg.norm(acc, axis=1).mean() - 1) < 0.02
        assert -0.3 < acc[:, 0].mean() < -0.05 and acc[:, 2].mean() > 0.95


def test_force_has_its_dynamic_part_and_vanishes_off_the_ground(walk):
    weight = walk.mass * G
    x = walk.insole_100_imu_frame
    total = x[:, FORCE["L"]] + x[:, FORCE["R"]]
    steady = slice(100, None)
    assert abs(total[steady].mean() / weight - 1) < 0.05  # the floor carries the body on average
    assert total[steady].max() > 1.1 * weight and total[steady].min() < 0.85 * weight
    for f, side in enumerate(SIDES):
        off = ~walk.contact_100[:, f]
        assert off.mean() > 0.3 and np.all(x[off, FORCE[side]] == 0) and np.all(x[off, PRESSURE[side]] == 0)
    jog = make_clip(seed=5, segments=[gait.Segment("jog", 8.0, speed=2.6)])
    xj = jog.insole_100_imu_frame
    flight = ~jog.contact_100.any(axis=1)
    assert flight[100:].mean() > 0.1  # both feet in the air between steps
    assert np.all(xj[flight, FORCE["L"]] + xj[flight, FORCE["R"]] == 0)
    assert (xj[:, FORCE["L"]] + xj[:, FORCE["R"]]).max() > 1.8 * jog.mass * G


# ----------------------------------------------------------------------------- IMU


def test_world_acceleration_is_the_second_derivative_of_the_imu_position(mixed, walk):
    for clip, tol_rms, tol_max in ((mixed, 0.002, 0.01), (walk, 0.02, 0.08)):
        p = clip.imu_pos_100.astype(np.float64)
        fd = (p[2:] - 2 * p[1:-1] + p[:-2]) / 0.01**2 / G  # [N-2, 2, 3] g
        for f, side in enumerate(SIDES):
            diff = clip.insole_100[1:-1, ACC[side]] - fd[:, f]
            assert np.sqrt(np.mean(diff**2)) < tol_rms and np.abs(diff).max() < tol_max
    # The IMU rides on the foot: a fixed distance from the ankle joint.
    for f, ankle in enumerate(gait.ANKLES):
        d = np.linalg.norm(mixed.imu_pos_100[:, f] - mixed.joints_100[:, ankle], axis=-1)
        assert d.std() < 1e-4
    assert np.abs(mixed.insole_100[:, ACC["L"]]).max() > 2.0  # feet really accelerate


def test_reference_recipe_turns_raw_imu_acceleration_into_the_model_input(walk):
    """docs/authors-model.md §1: negate the left local Y, rotate by the foot orientation, subtract 1 g on Y."""
    for c in (walk, make_clip(6.0, seed=9, noise=False)):
        for f, side in enumerate(SIDES):
            raw = c.insole_100_imu_frame[:, ACC[side]].astype(np.float64)
            if side == "L":
                raw = raw * [1.0, -1.0, 1.0]
            world = np.einsum("nij,nj->ni", c.imu_rot_100[:, f].astype(np.float64), raw) - [0.0, 1.0, 0.0]
            assert np.abs(world - c.insole_100[:, ACC[side]]).max() < 1e-5
            # The 30 Hz frames read the nearest device sample, converted the same way.
            assert np.array_equal(c.insole[:, ACC[side]], c.insole_100[c.frame_to_sample, ACC[side]])
            assert np.array_equal(c.insole_imu_frame, c.insole_100_imu_frame[c.frame_to_sample])
        others = [i for i in range(50) if i not in range(16, 19) and i not in range(41, 44)]
        assert np.array_equal(c.insole[:, others], c.insole_imu_frame[:, others])


def test_gyro_integrates_back_to_the_foot_orientation(mixed, walk):
    for clip, span, tol_deg in ((mixed, len(mixed.t_100) - 1, 1.0), (walk, 100, 3.0)):
        for f, side in enumerate(SIDES):
            rate = np.radians(clip.insole_100_imu_frame[:, GYRO[side]].astype(np.float64))
            if side == "L":
                rate = rate * [-1.0, 1.0, -1.0]  # mirrored frame: an axial vector flips x and z
            rot = clip.imu_rot_100[:, f].astype(np.float64)
            steps = rodrigues(0.5 * (rate[:-1] + rate[1:]) * 0.01)  # instantaneous samples: trapezoid
            for start in range(0, len(rot) - span, span):
                est = [rot[start]]
                for n in range(start, start + span):
                    est.append(est[-1] @ steps[n])
                err = angle_between(np.array(est), rot[start : start + span + 1])
                assert err.max() < tol_deg, (side, start, err.max())
    # Pitching dominates walking, with the same sign on both feet in swing (as the recordings show).
    swing_pitch = [walk.insole_100_imu_frame[~walk.contact_100[:, f], GYRO[s].start + 1].mean()
                   for f, s in enumerate(SIDES)]
    assert all(v < -60 for v in swing_pitch)


# ----------------------------------------------------------------------------- model layout


def test_poses66_is_the_reference_layout(random_clip):
    c = random_clip
    d = c.poses66[:, :3].astype(np.float64)
    root = np.cumsum(d, axis=0) + (c.joints[0, 0] - d[0])
    assert np.abs(root - c.joints[:, 0]).max() < 1e-3
    rel = c.poses66[:, 3:].reshape(-1, 21, 3)
    assert np.allclose(rel, c.joints[:, 1:] - c.joints[:, :1], atol=1e-5)
    assert np.allclose(c.joints[0, 0, [0, 2]], d[0, [0, 2]], atol=1e-6)  # frame -1 at the origin
    # 30 Hz frames sit on the 100 Hz track (t = k / 30).
    j100 = c.joints_100.astype(np.float64)
    t = c.t[:-1]
    lo = np.floor(t * 100 + 1e-9).astype(int)
    w = (t * 100 - lo)[:, None, None]
    interp = (1 - w) * j100[lo] + w * j100[lo + 1]
    assert np.abs(interp - c.joints[:-1]).max() < 0.005


def test_samples_stream_for_the_simulated_device():
    c = make_clip(seed=1, segments=[("walk", 2.0)])
    samples = list(c.samples())
    assert len(samples) == 2 * len(c.t_100) == 400
    assert all(isinstance(s, Sample) for s in samples)
    assert [s.side for s in samples[:4]] == ["L", "R", "L", "R"]
    left = samples[0::2]
    assert [s.seq for s in left[:3]] == [0, 1, 2]
    assert np.all(np.diff([s.t_us for s in left]) == 10_000)
    for n in (0, 57, 199):
        for k in range(2):
            expect = c.insole_100_imu_frame[n, k * FEATURES_PER_SIDE : (k + 1) * FEATURES_PER_SIDE]
            assert np.array_equal(samples[2 * n + k].features(), expect)


def test_make_dataset_windows_training_clips():
    insole, poses = make_dataset(2, 10.0, seed=5, stride=50)
    assert insole.shape == (10, 100, 50) and poses.shape == (10, 100, 66)
    assert insole.dtype == poses.dtype == np.float32
    clip1 = make_clip(10.0, dataset_seed(5, 1))
    assert np.array_equal(insole[5], clip1.insole[:100]) and np.array_equal(poses[6], clip1.poses66[50:150])
    held_out = make_clip(10.0, seed=5)  # an integer seed is never a training clip
    assert not np.allclose(held_out.insole[:100], insole[0])
    dense, _ = make_dataset(1, 10.0, seed=5, stride=10)
    assert len(dense) == 21
    with pytest.raises(BridgeError, match="window"):
        make_dataset(1, 2.0, seed=0)


# ----------------------------------------------------------------------------- as a recording reads it


def test_recorded_frames_are_what_a_replay_of_the_samples_gives():
    from firmware_bridge.frames import stream_frames
    from firmware_bridge.synthetic import as_recorded, recorded_frames

    clip = make_clip(20.0, seed=21, stand_first_s=2.0)
    rec = recorded_frames(clip)
    replayed = stream_frames(clip.samples())
    assert np.array_equal(rec.insole, replayed.features)  # the very frames `s2m replay` would make
    # The truth is turned about +Y only: bones, heights and speeds stay; the turn is what aligns the
    # clip's world-frame foot acceleration with the pipeline's (calibrated heading).
    n = len(clip.t)
    for child, parent in enumerate(gait.PARENTS):
        if parent >= 0:
            la = np.linalg.norm(clip.joints[:, child] - clip.joints[:, parent], axis=-1)
            lb = np.linalg.norm(rec.joints[:, child] - rec.joints[:, parent], axis=-1)
            assert np.abs(la - lb).max() < 1e-4
    np.testing.assert_allclose(rec.joints[:, :, 1], clip.joints[:, :, 1], atol=1e-4)
    disp = clip.poses66[:, :3]
    np.testing.assert_allclose(np.linalg.norm(rec.poses66[:, [0, 2]], axis=1), np.linalg.norm(disp[:, [0, 2]], axis=1),
                               atol=1e-5)
    c, s = np.cos(rec.yaw)[:, None], np.sin(rec.yaw)[:, None]
    for side in SIDES:
        truth = clip.insole[:, ACC[side]].astype(np.float64)
        x, y, z = truth[:, :1], truth[:, 1:2], truth[:, 2:]
        turned = np.concatenate([c * x + s * z, y, c * z - s * x], 1)
        path = rec.insole[:, ACC[side]]
        assert np.abs(path - turned)[:, [0, 2]].mean() < 0.5 * np.abs(path - truth)[:, [0, 2]].mean()
    assert len(rec.insole) == n
    full = as_recorded(clip)
    assert np.array_equal(full.insole, rec.insole) and np.array_equal(full.joints, rec.joints)
    np.testing.assert_allclose(full.joints_100[clip.frame_to_sample], full.joints, atol=0.03)
    assert np.array_equal(full.insole_100_imu_frame, clip.insole_100_imu_frame)  # the device's own readings



# ----------------------------------------------------------------------------- field variations


def _strikes(contact: np.ndarray) -> np.ndarray:
    return np.flatnonzero(contact[1:] & ~contact[:-1]) + 1


# A nominal clip's readings and joints as the generator made them before the field variations
# existed: drawing those from their own stream must leave every nominal clip as it was.
_NOMINAL_21_READINGS = [
    [3.25, -0.1509, -0.0068, 0.9863, -0.91, 704.0], [4.0, -0.1572, -0.0, 0.9663, -0.7, 774.0],
    [4.25, -0.1592, -0.0, 1.001, 0.07, 759.0], [4.0, -0.1533, -0.0122, 0.9937, -1.82, 685.0],
    [3.75, -0.1597, -0.022, 0.9971, -0.28, 579.0], [4.0, -0.1665, 0.0078, 0.9946, -1.19, 544.0],
    [4.5, -0.1646, -0.0034, 0.9922, -0.91, 617.0]]
_NOMINAL_21_TOE = [[-0.1543, 0.01987, -0.06934], [-2.07101, 0.01987, -2.55673], [-3.93059, 0.01979, -5.0952]]


def test_nominal_clips_are_unchanged_and_field_clips_vary_gait_and_insoles():
    nominal = make_clip(6.0, 21)
    np.testing.assert_allclose(nominal.insole_100_imu_frame[::97, [0, 16, 17, 18, 19, 22]], _NOMINAL_21_READINGS,
                               atol=2e-4)
    np.testing.assert_allclose(nominal.joints[::61, 4], _NOMINAL_21_TOE, atol=2e-5)
    field = make_clip(6.0, 21, field=True)
    # the same person (drawn from the nominal stream), other readings and another walk
    assert field.height == nominal.height and field.mass == nominal.mass
    assert np.abs(field.insole - nominal.insole).max() > 1.0
    assert np.abs(field.joints - nominal.joints).max() > 0.1
    # the field stream is a child of the seed that no plain seed reaches
    from firmware_bridge.synthetic.clips import _FIELD_TAG
    assert not np.allclose(make_clip(6.0, (21, _FIELD_TAG)).insole, field.insole)
    with pytest.raises(BridgeError, match="seed"):
        make_clip(6.0, -3, field=True)


def test_field_paces_span_slow_to_fast_walking_and_walkways_turn_back():
    rng = np.random.default_rng(5)
    walks = [s for _ in range(40) for s in gait.field_segments(60.0, rng) if s.kind == "walk"]
    speeds = np.array([s.speed for s in walks])
    assert speeds.min() < 0.65 and speeds.max() > 1.85 and np.all((speeds >= 0.45) & (speeds <= 2.1))
    session = gait.walkway_segments(60.0, np.random.default_rng(2))
    turns = [s for s in session if s.kind == "turn"]
    assert turns and all(abs(abs(s.turn_rate * s.duration_s) - np.pi) < 1e-9 for s in turns)
    assert all(abs(s.turn_rate) < 0.03 for s in session if s.kind == "walk")
    # a walkway clip goes out and comes back along one line
    clip = make_clip(segments=session[:3], seed=2, field=True)
    x = clip.joints[:, 0, [0, 2]].astype(np.float64)
    out = np.linalg.norm(x - x[0], axis=-1)
    assert out.max() > 3.0 and out[-1] < 0.8 * out.max()


def test_field_insoles_ring_at_heel_strike_and_wobble_in_the_shoe():
    segs = [gait.Segment("stand", 2.0), gait.Segment("walk", 20.0, speed=1.3)]
    nominal, field = make_clip(seed=8, segments=segs), make_clip(seed=8, segments=segs, field=True)

    def shock(clip) -> float:  # 90th percentile of the largest vertical acceleration within 60 ms of a strike
        peaks = []
        for f in range(2):
            up = clip.insole_100[:, f * FEATURES_PER_SIDE + 17]
            peaks += [up[i: i + 7].max() for i in _strikes(clip.contact_100[:, f]) if i + 7 < len(up)]
        return float(np.percentile(peaks, 90))

    def swing_roll_rate(clip) -> float:  # gyro about the insole's long axis, in swing
        f = 1
        return float(clip.insole_100_imu_frame[~clip.contact_100[:, f], f * FEATURES_PER_SIDE + 19].std())

    assert shock(field) > 2.0 * shock(nominal)
    # the sole rings and comes back to rest: no net push on the foot that the motion does not make
    walking = slice(300, None)
    for o in (17, FEATURES_PER_SIDE + 17):
        assert abs(field.insole_100[walking, o].mean() - nominal.insole_100[walking, o].mean()) < 0.01
    assert swing_roll_rate(field) > 1.3 * swing_roll_rate(nominal)
    # standing: each insole reads the same weight share with its own sensitivity
    standing = slice(20, 150)
    ratio = [c.insole_100[standing, 22].mean() / c.insole_100[standing, 47].mean() for c in (nominal, field)]
    assert abs(ratio[1] - ratio[0]) > 0.02


def test_field_insoles_sample_on_their_own_clocks_and_lose_a_few_samples():
    from firmware_bridge.frames import stream_frames
    from firmware_bridge.resample import FLAG_INPUT_FILLED
    from firmware_bridge.synthetic import recorded_frames

    nominal = make_clip(20.0, 5)
    assert nominal.timing is None
    clip = make_clip(20.0, 5, field=True)
    timing = clip.timing
    assert timing is not None and min(timing.phase_s) == 0.0 and max(timing.phase_s) < 0.01
    samples = list(clip.samples())
    for k, side in enumerate(SIDES):
        own = [s for s in samples if s.side == side]
        t = np.array([s.t_us for s in own])
        seq = np.array([s.seq for s in own])
        # its own instants: the grid shifted by its phase, each lost sample a gap in its sequence
        assert np.array_equal(t, np.rint((clip.t_100[seq] + timing.phase_s[k]) * 1e6).astype(np.int64))
        lost = len(clip.t_100) - len(own)
        assert lost == int((np.diff(seq) - 1).sum())
        assert lost <= 0.02 * len(clip.t_100)
        # readings stay quantised as the device's
        p = np.stack([s.pressure for s in own])
        assert np.allclose(p / 0.25, np.round(p / 0.25))
    assert np.all(np.diff([s.t_us for s in samples]) >= 0)  # one stream in time order
    assert sum(len(clip.t_100) - sum(s.side == side for s in samples) for side in SIDES) > 0
    table = stream_frames(clip.samples())
    assert len(table) == len(clip.t)
    assert (table.flags & FLAG_INPUT_FILLED).any()  # frames across a lost sample are marked
    rec = recorded_frames(clip)  # the training path takes it as it comes
    assert np.array_equal(rec.insole, table.features)
    # the late side's frames are its readings interpolated a few milliseconds later: close to the
    # clip's own frames, not equal
    late = int(np.argmax(timing.phase_s))
    sl = slice(late * FEATURES_PER_SIDE, late * FEATURES_PER_SIDE + 16)
    diff = np.abs(table.features[:, sl] - clip.insole_imu_frame[:, sl]).mean()
    assert 0.0 < diff < 0.5
