"""BVH writer and reader: positions -> BVH on a template -> positions, checked against an independent
forward kinematics written here, against pymotion (the Step2Motion authors' motion library), and on the
authors' own skeleton files."""
from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Tuple

import numpy as np
import pytest

from s2m_embedded.bvh import (
    ROTATION_ORDERS,
    euler_to_matrix,
    load_skeleton,
    matrix_to_euler,
    parse_bvh,
    read_bvh,
    write_bvh,
)
from s2m_embedded.errors import S2MError
from s2m_embedded.skeleton import (
    JOINT_NAMES,
    PARENTS,
    ROLL_SIDE_JOINTS,
    Skeleton,
    fit_rotations,
    underpressure_skeleton,
)

MM = 1e-3
FPS = 30.0


# ---------------------------------------------------------------------------------------------------
# Independent helpers (deliberately not the package's code)


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


BASIC = {"x": rot_x, "y": rot_y, "z": rot_z}


def random_rotations(rng: np.random.Generator, shape: Tuple[int, ...]) -> np.ndarray:
    """Uniformly random rotation matrices [*shape, 3, 3] from random unit quaternions."""
    q = rng.normal(size=shape + (4,))
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]
    return np.stack(rows, axis=-1).reshape(shape + (3, 3))


def pose(offsets: np.ndarray, local: np.ndarray, root: np.ndarray) -> np.ndarray:
    """Plain per-frame, per-joint forward kinematics: [F, 22, 3]."""
    frames = len(root)
    out = np.zeros((frames, 22, 3))
    for f in range(frames):
        glob = [None] * 22
        for j, p in enumerate(PARENTS):
            if p < 0:
                glob[j], out[f, j] = local[f, j], root[f]
            else:
                glob[j] = glob[p] @ local[f, j]
                out[f, j] = out[f, p] + glob[p] @ offsets[j]
    return out


def walk(frames: int, seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """A synthetic walk (local rotations, root) on the S1 template, root height starting at 0 like the
    model's cumulative root: legs swing in antiphase, knees bend, arms swing, the body turns slowly."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / FPS
    phase = 2 * np.pi * 0.9 * t
    local = np.broadcast_to(np.eye(3), (frames, 22, 3, 3)).copy()
    heading = 0.3 * t
    jitter = np.radians(3.0) * rng.standard_normal((frames, 22))
    for f in range(frames):
        local[f, 0] = rot_y(heading[f]) @ rot_x(0.05 * np.sin(2 * phase[f]))
        for hip, knee, ankle, shift in ((1, 2, 3, 0.0), (5, 6, 7, np.pi)):
            local[f, hip] = rot_x(-0.45 * np.sin(phase[f] + shift)) @ rot_z(jitter[f, hip])
            local[f, knee] = rot_x(0.6 * (1 + np.sin(phase[f] + shift + 1.2)))
            local[f, ankle] = rot_x(-0.25 * np.sin(phase[f] + shift + 0.5))
        for j in (9, 10, 11, 12, 13):
            local[f, j] = rot_y(jitter[f, j]) @ rot_x(jitter[f, j + 1])
        local[f, 15] = rot_z(-1.2) @ rot_y(0.3 * np.sin(phase[f] + np.pi))
        local[f, 19] = rot_z(1.2) @ rot_y(-0.3 * np.sin(phase[f]))
        local[f, 16] = rot_y(-0.4)
        local[f, 20] = rot_y(0.4)
    speed = 1.2
    root = np.stack([speed * np.cumsum(np.sin(heading)) / FPS,
                     0.02 * np.sin(2 * phase),
                     speed * np.cumsum(np.cos(heading)) / FPS], axis=-1)
    return local, root


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors (radians); atan2 keeps small angles exact where arccos of a dot cannot."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def bone_vectors(positions: np.ndarray) -> np.ndarray:
    """[F, 21, 3] child minus parent for joints 1..21."""
    return positions[:, 1:] - positions[:, list(PARENTS[1:])]


def soles(positions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """[F] lowest foot joint above its rest-pose height (the S1 rest pose stands on y = 0)."""
    rest = np.cumsum([offsets[0], offsets[1], offsets[2], offsets[3], offsets[4]], axis=0)[:, 1]
    rest_r = np.cumsum([offsets[0], offsets[5], offsets[6], offsets[7], offsets[8]], axis=0)[:, 1]
    heights = {3: rest[3], 4: rest[4], 7: rest_r[3], 8: rest_r[4]}
    return np.min([positions[:, j, 1] - h for j, h in heights.items()], axis=0)


def require_pymotion():
    """pymotion (pip install upc-pymotion), or skip; fail under S2M_REQUIRE_TORCH=1 like conftest."""
    try:
        from pymotion.io.bvh import BVH
        from pymotion.ops import skeleton_np
    except ImportError:
        reason = "pymotion is not installed: pip install upc-pymotion==0.3.4"
        if os.environ.get("S2M_REQUIRE_TORCH") == "1":
            pytest.fail(f"{reason} (S2M_REQUIRE_TORCH=1 forbids skipping)")
        pytest.skip(reason)
    return BVH, skeleton_np


def pymotion_positions(path: Path) -> Tuple[np.ndarray, list]:
    BVH, skeleton_np = require_pymotion()
    bvh = BVH()
    bvh.load(str(path))
    rotations, local_positions, parents, _, _, _ = bvh.get_data()
    # per-frame local positions rather than the OFFSETs, so joints with position channels count too
    positions, _ = skeleton_np.fk(rotations, local_positions[:, 0, :], local_positions, parents)
    return positions, list(bvh.data["names"])


S1 = underpressure_skeleton()


# ---------------------------------------------------------------------------------------------------
# The template and the reader on the authors' files


def test_default_template_is_the_underpressure_s1_file(skeletons_dir: Path) -> None:
    loaded = load_skeleton(skeletons_dir / "UPSkeleton_S1_AMASS.bvh")
    assert loaded.names == JOINT_NAMES
    np.testing.assert_allclose(loaded.offsets, S1.offsets, atol=1e-9)
    np.testing.assert_allclose(loaded.end_sites, S1.end_sites, atol=1e-9)


@pytest.mark.parametrize("subject", ["S1", "S4", "S6", "S9"])
def test_reader_agrees_with_pymotion_on_the_authors_files(skeletons_dir: Path, subject: str) -> None:
    path = skeletons_dir / f"UPSkeleton_{subject}_AMASS.bvh"
    _, ours = read_bvh(path)
    theirs, names = pymotion_positions(path)
    assert names == list(JOINT_NAMES)
    assert np.abs(ours - theirs).max() < MM
    # the file's one frame is a real posture, not the rest pose: the check compares something
    assert np.abs(theirs[0, 15:18, 1] - theirs[0, 14, 1]).max() > 0.1


# ---------------------------------------------------------------------------------------------------
# (a) exact round trip when the bone lengths match the template


@pytest.mark.parametrize("order", ["auto", "zxy", "zyx", "xyz"])
def test_round_trip_with_template_bones_is_exact(tmp_path: Path, order: str) -> None:
    rng = np.random.default_rng(1)
    frames = 60
    local = random_rotations(rng, (frames, 22))     # any rotation, beyond 90 and 180 degrees included
    root = np.cumsum(rng.normal(scale=0.05, size=(frames, 3)), axis=0)
    joints = pose(S1.offsets, local, root)
    out = tmp_path / "walk.bvh"
    write_bvh(out, joints.astype(np.float32), skeleton=S1, rotation_order=order, on_floor=False)
    skeleton, back = read_bvh(out)
    assert back.shape == (frames, 22, 3) and back.dtype == np.float32
    # float32 input (the runtime's) carries ~1e-7 m; the file's 6 decimals another 1e-6
    assert np.abs(back - joints).max() < MM
    np.testing.assert_allclose(skeleton.offsets, S1.offsets, atol=1e-6)
    assert parse_bvh(out).frame_time == pytest.approx(1 / FPS, abs=1e-8)


def test_auto_rotation_orders_are_written_per_joint(tmp_path: Path) -> None:
    local, root = walk(10)
    out = tmp_path / "w.bvh"
    write_bvh(out, pose(S1.offsets, local, root))
    bvh = parse_bvh(out)
    assert bvh.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert bvh.channels[JOINT_NAMES.index("LeftLeg")] == ("Zrotation", "Yrotation", "Xrotation")
    assert bvh.channels[JOINT_NAMES.index("LeftArm")] == ("Zrotation", "Xrotation", "Yrotation")
    assert sorted(bvh.end_sites) == [4, 8, 13, 17, 21]


def test_fit_recovers_the_torso_rotations() -> None:
    rng = np.random.default_rng(2)
    local = random_rotations(rng, (20, 22))
    joints = pose(S1.offsets, local, np.zeros((20, 3)))
    fitted = fit_rotations(S1, joints)
    # hips and chest have a full frame (bone + left-right axis): their rotation is recovered, not just
    # their bone direction; Spine and Spine1 only their bone (twist-free), so compare globals of Spine3
    np.testing.assert_allclose(fitted[:, 0], local[:, 0], atol=1e-9)
    glob_true = local[:, 0] @ local[:, 9] @ local[:, 10] @ local[:, 11]
    glob_fit = fitted[:, 0] @ fitted[:, 9] @ fitted[:, 10] @ fitted[:, 11]
    np.testing.assert_allclose(glob_fit, glob_true, atol=1e-9)


# ---------------------------------------------------------------------------------------------------
# (b) bone lengths that differ from the template: directions kept


def test_mismatched_bone_lengths_keep_bone_directions(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    frames = 90
    local, root = walk(frames, seed=3)
    # another body: each bone 0.8-1.25 x the template's, left and right unequal
    other = S1.offsets * rng.uniform(0.8, 1.25, size=(22, 1))
    joints = pose(other, local, root)
    out = tmp_path / "b.bvh"
    write_bvh(out, joints, on_floor=False)
    _, back = read_bvh(out)
    # every bone gets the template's length and the observed direction (float32 file: ~1e-5 rad)
    lengths = np.linalg.norm(bone_vectors(back), axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(S1.bone_lengths()[1:], lengths.shape), atol=2e-6)
    assert np.degrees(angle_between(bone_vectors(back), bone_vectors(joints))).max() < 0.01
    # the root follows joint 0; other joints are off by the accumulated bone-length differences
    assert np.abs(back[:, 0] - joints[:, 0]).max() < 1e-5
    assert np.abs(back - joints).max() > 0.05


def test_noisy_positions_keep_primary_bones_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    frames = 90
    local, root = walk(frames, seed=4)
    truth = pose(S1.offsets * rng.uniform(0.8, 1.25, size=(22, 1)), local, root)
    joints = truth + rng.normal(scale=0.005, size=truth.shape)   # 5 mm, as a reconstruction might wobble
    out = tmp_path / "noisy.bvh"
    write_bvh(out, joints, on_floor=False)
    _, back = read_bvh(out)
    seen = np.degrees(angle_between(bone_vectors(back), bone_vectors(joints)))   # [F, 21]
    roll_side = [j - 1 for j in ROLL_SIDE_JOINTS]
    primary = [j for j in range(21) if j not in roll_side]
    # a joint's primary bone (17 of the 21) points where observed, whatever the noise
    assert seen[:, primary].max() < 0.01
    # the four roll-side bones (hips -> up legs, chest -> shoulders) follow the pelvis / chest frame,
    # whose roll comes from the noisy left-right axis: documented residual against the noise-free pose
    # ~3.5 degrees median, ~11 max for 5 mm noise on 8-10 cm bones (about noise / bone length)
    truth_error = np.degrees(angle_between(bone_vectors(back), bone_vectors(truth)))[:, roll_side]
    assert np.median(truth_error) < 6.0
    assert truth_error.max() < 20.0


def test_golden_reconstruction_writes_cleanly(tmp_path: Path, official_dir: Path) -> None:
    # the official fixture's whole-sequence output (random weights: odd bodies, real data layout)
    joints = np.load(official_dir / "golden.npz")["global_joints"]
    out = tmp_path / "golden.bvh"
    write_bvh(out, joints)
    _, back = read_bvh(out)
    assert np.all(np.isfinite(back)) and back.shape == joints.shape
    errors = np.degrees(angle_between(bone_vectors(back), bone_vectors(joints.astype(np.float64))))
    exact = [j for j in range(21) if j + 1 not in ROLL_SIDE_JOINTS]
    assert errors[:, exact].max() < 1e-2


# ---------------------------------------------------------------------------------------------------
# (c) pymotion reads the file to the same positions


def test_pymotion_loads_our_file_with_the_same_positions(tmp_path: Path) -> None:
    require_pymotion()
    local, root = walk(120, seed=4)
    joints = pose(S1.offsets, local, root)
    out = tmp_path / "pym.bvh"
    write_bvh(out, joints)
    _, ours = read_bvh(out)
    theirs, names = pymotion_positions(out)
    assert names == list(JOINT_NAMES)
    assert np.abs(theirs - ours).max() < MM
    # and both are the input up to the floor shift, which is one vertical offset for the clip
    shift = theirs - joints
    assert np.abs(shift - shift[0, 0]).max() < MM
    assert np.abs(shift[0, 0, [0, 2]]).max() < MM


# ---------------------------------------------------------------------------------------------------
# (d) feet on the floor


def test_feet_stand_on_the_floor_for_the_whole_clip(tmp_path: Path) -> None:
    frames = 150
    local, root = walk(frames, seed=5)
    root[60:75, 1] += 0.25 * np.sin(np.linspace(0, np.pi, 15))   # a jump: it must survive
    joints = pose(S1.offsets, local, root)                       # root starts at 0: feet near -0.9
    out = tmp_path / "floor.bvh"
    write_bvh(out, joints)
    _, back = read_bvh(out)
    sole = soles(back.astype(np.float64), S1.offsets)
    assert abs(sole.min()) < MM
    assert sole[65:70].min() > 0.1                       # in the air during the jump
    lift = back[:, 0, 1] - joints[:, 0, 1]
    assert np.ptp(lift) < MM and lift[0] > 0.8           # one shift, about the hips' height


def test_floor_window_follows_a_drifting_root(tmp_path: Path) -> None:
    frames = 600
    local, root = walk(frames, seed=6)
    root[:, 1] += np.linspace(0.0, 0.5, frames)           # 0.5 m of drift over 20 s
    joints = pose(S1.offsets, local, root)
    whole, windowed = tmp_path / "whole.bvh", tmp_path / "windowed.bvh"
    write_bvh(whole, joints)
    write_bvh(windowed, joints, floor_window_s=1.0)
    sole_whole = soles(read_bvh(whole)[1].astype(np.float64), S1.offsets)
    sole_win = soles(read_bvh(windowed)[1].astype(np.float64), S1.offsets)
    assert sole_whole[-30:].min() > 0.4                   # one shift leaves the late steps floating
    assert sole_win.min() > -MM                           # never below the floor
    lowest_per_second = sole_win.reshape(20, 30).min(axis=1)
    assert lowest_per_second.max() < 0.02                  # and back on it every second


def test_without_floor_placement_the_root_is_untouched(tmp_path: Path) -> None:
    local, root = walk(30)
    joints = pose(S1.offsets, local, root)
    out = tmp_path / "raw.bvh"
    write_bvh(out, joints, on_floor=False)
    assert np.abs(read_bvh(out)[1][:, 0] - joints[:, 0]).max() < 1e-5


# ---------------------------------------------------------------------------------------------------
# (e) Euler angles, gimbal lock and degenerate bones


@pytest.mark.parametrize("order", ROTATION_ORDERS)
def test_euler_matches_the_bvh_channel_product(order: str) -> None:
    rng = np.random.default_rng(7)
    angles = rng.uniform(-np.pi, np.pi, size=(50, 3))
    expected = np.stack([BASIC[order[0]](a) @ BASIC[order[1]](b) @ BASIC[order[2]](c) for a, b, c in angles])
    np.testing.assert_allclose(euler_to_matrix(angles, order), expected, atol=1e-12)


@pytest.mark.parametrize("order", ROTATION_ORDERS)
def test_euler_round_trip_including_gimbal_lock(order: str) -> None:
    rng = np.random.default_rng(8)
    n = 200
    angles = rng.uniform(-np.pi, np.pi, size=(n, 3))
    middle = np.concatenate([
        np.full(20, np.pi / 2), np.full(20, -np.pi / 2),                   # exactly locked
        np.pi / 2 - np.array([1e-6, 1e-9, 1e-12, 1e-15] * 5),              # almost locked
        -np.pi / 2 + np.array([1e-6, 1e-9, 1e-12, 1e-15] * 5),
        rng.uniform(-np.pi / 2, np.pi / 2, size=n - 80),
    ])
    angles[:, 1] = middle
    rotations = euler_to_matrix(angles, order)
    special = np.stack([np.eye(3), rot_x(np.pi), rot_y(np.pi), rot_z(np.pi), rot_x(np.pi) @ rot_y(np.pi / 2)])
    rotations = np.concatenate([rotations, special])
    back = euler_to_matrix(matrix_to_euler(rotations, order), order)
    assert np.abs(back - rotations).max() < 1e-9
    euler = matrix_to_euler(rotations, order)
    assert np.all(np.abs(euler[:, 1]) <= np.pi / 2 + 1e-12)


def test_right_handed_sign_convention() -> None:
    # +90 degrees about Z turns X onto Y: the BVH (and Blender, pymotion) convention
    turned = euler_to_matrix(np.radians([90.0, 0.0, 0.0]), "zxy") @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(turned, [0.0, 1.0, 0.0], atol=1e-12)


def test_gimbal_poses_survive_the_file(tmp_path: Path) -> None:
    # knees bent exactly 90 degrees about X and the body pitched 90 degrees: the middle angle of ZXY
    frames = 8
    local = np.broadcast_to(np.eye(3), (frames, 22, 3, 3)).copy()
    local[:, 2] = rot_x(np.pi / 2)
    local[:, 6] = rot_x(-np.pi / 2)
    local[4:, 0] = rot_x(np.pi / 2) @ rot_y(0.7)
    local[:, 15] = rot_z(np.pi / 2) @ rot_x(0.3)
    joints = pose(S1.offsets, local, np.zeros((frames, 3)))
    for order in ("zxy", "zyx", "auto"):
        out = tmp_path / f"gimbal-{order}.bvh"
        write_bvh(out, joints, rotation_order=order, on_floor=False)
        assert np.abs(read_bvh(out)[1] - joints).max() < MM


def test_degenerate_bones_do_not_produce_nan(tmp_path: Path) -> None:
    local, root = walk(6)
    joints = pose(S1.offsets, local, root)
    joints[0] = joints[0, 0]                              # every joint at one point
    joints[1, 2] = joints[1, 1]                           # a zero-length thigh
    joints[2, [1, 5]] = joints[2, 0] + [0.0, 0.1, 0.0]    # hip axis parallel to the spine: no roll
    upside_down = np.broadcast_to(np.eye(3), (1, 22, 3, 3)).copy()
    upside_down[0, 1] = rot_x(np.pi)                      # thigh exactly opposite its rest direction
    joints[3] = pose(S1.offsets, upside_down, root[3:4])[0]
    out = tmp_path / "degenerate.bvh"
    write_bvh(out, joints, on_floor=False)
    _, back = read_bvh(out)
    assert np.all(np.isfinite(back))
    spine = angle_between(back[2, 9] - back[2, 0], joints[2, 9] - joints[2, 0])
    assert spine < 1e-5                                    # the primary bone still exact without roll
    thigh = angle_between(back[3, 2] - back[3, 1], joints[3, 2] - joints[3, 1])
    assert thigh < 1e-5


# ---------------------------------------------------------------------------------------------------
# Other templates, other files


def test_another_subject_as_template(tmp_path: Path, skeletons_dir: Path) -> None:
    template = skeletons_dir / "UPSkeleton_S4_AMASS.bvh"
    s4 = load_skeleton(template)
    local, root = walk(40, seed=9)
    joints = pose(S1.offsets, local, root)
    out = tmp_path / "s4.bvh"
    write_bvh(out, joints, skeleton=template)                 # a path, as `--skeleton BVH` passes it
    skeleton, back = read_bvh(out)
    np.testing.assert_allclose(skeleton.offsets, s4.offsets, atol=1e-6)
    assert np.abs(S1.bone_lengths() - s4.bone_lengths()).max() > 0.005   # a different body indeed
    lengths = np.linalg.norm(bone_vectors(back), axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(s4.bone_lengths()[1:], lengths.shape), atol=2e-6)


def _rig_text(units: float = 100.0) -> str:
    """A hand-written rig in centimetres with a namespace prefix, an extra spine joint, a finger, a
    6-channel joint and channel orders of all kinds."""
    names = {j: f"rig:{n}" for j, n in enumerate(JOINT_NAMES)}
    o = S1.offsets * units
    rot_orders = ["Yrotation Xrotation Zrotation", "Xrotation Zrotation Yrotation",
                  "Zrotation Yrotation Xrotation"]
    lines = ["HIERARCHY", f"ROOT {names[0]}", "{", f"OFFSET {o[0][0]} {o[0][1]} {o[0][2]}",
             "CHANNELS 6 Zposition Xposition Yposition Yrotation Xrotation Zrotation"]
    kids = {j: [c for c, p in enumerate(PARENTS) if p == j] for j in range(22)}

    def joint(j: int) -> None:
        offset = o[j]
        if j == 11:                                    # Spine1 -> Spine2 -> Spine3 in this rig
            lines.extend(["JOINT rig:Spine2", "{", f"OFFSET 0 {0.5 * o[11][1]} 0",
                          "CHANNELS 3 Xrotation Yrotation Zrotation"])
            offset = o[11] - [0, 0.5 * o[11][1], 0]
        lines.extend([f"JOINT {names[j]}", "{", f"OFFSET {offset[0]} {offset[1]} {offset[2]}"])
        if j == 10:
            lines.append(f"CHANNELS 6 Xposition Yposition Zposition {rot_orders[j % 3]}")
        else:
            lines.append(f"CHANNELS 3 {rot_orders[j % 3]}")
        for c in kids[j]:
            joint(c)
        if j == 17:
            finger = ["JOINT rig:LeftHandIndex1", "{", "OFFSET 8 0 0",
                      "CHANNELS 3 Zrotation Xrotation Yrotation"]
            lines.extend(finger + ["End Site", "{", "OFFSET 3 0 0", "}", "}"])
        elif not kids[j]:
            lines.extend(["End Site", "{", "OFFSET 0 5 0", "}"])
        if j == 11:
            lines.append("}")
        lines.append("}")

    for c in kids[0]:
        joint(c)
    lines.append("}")
    return "\n".join(lines) + "\n"


def _rig_channels() -> list:
    """(joint or 'Spine2', channel list) in file order, mirroring _rig_text."""
    rot_orders = ["yxz", "xzy", "zyx"]
    out = [(0, "zxy" + "yxz")]
    stack = [c for c, p in enumerate(PARENTS) if p == 0][::-1]
    while stack:
        j = stack.pop()
        if j == 11:
            out.append(("Spine2", "xyz"))
        out.append((j, ("xyz" if j == 10 else "") + rot_orders[j % 3]))
        if j == 17:
            out.append(("Finger", "zxy"))
        stack.extend([c for c, p in enumerate(PARENTS) if p == j][::-1])
    return out


def test_reader_handles_any_channel_order_units_and_extra_joints(tmp_path: Path) -> None:
    rng = np.random.default_rng(10)
    frames = 5
    spec = _rig_channels()
    width = sum(len(chans) for _, chans in spec)
    motion = rng.uniform(-180, 180, size=(frames, width))
    motion[:, :3] = rng.normal(scale=100, size=(frames, 3))               # root position, cm
    path = tmp_path / "rig.bvh"
    path.write_text(_rig_text() + f"MOTION\nFrames: {frames}\nFrame Time: 0.01\n"
                    + "\n".join(" ".join(f"{v:.9f}" for v in row) for row in motion) + "\n")
    # expected positions by hand: walk the file's joints with their own channel values
    offsets_cm = S1.offsets * 100
    file_offsets = {j: offsets_cm[j] for j in range(22)}
    file_offsets[11] = offsets_cm[11] - [0, 0.5 * offsets_cm[11][1], 0]
    file_offsets["Spine2"] = np.array([0, 0.5 * offsets_cm[11][1], 0])
    file_parent = {j: PARENTS[j] for j in range(22)}
    file_parent[11], file_parent["Spine2"] = "Spine2", 10
    expected = np.zeros((frames, 22, 3))
    for f in range(frames):
        column, glob, where = 0, {}, {}
        for joint, chans in spec:
            translation = np.array(file_offsets.get(joint, [0.0, 0.0, 0.0]), dtype=float)
            rot = np.eye(3)
            n_pos = 3 if len(chans) == 6 else 0
            for k, axis in enumerate(chans):
                value = motion[f, column + k]
                if k < n_pos:
                    translation["xyz".index(axis)] = value
                else:
                    rot = rot @ BASIC[axis](np.radians(value))
            column += len(chans)
            if joint == "Finger":
                continue
            p = file_parent[joint]
            if p == -1:
                glob[joint], where[joint] = rot, translation
            else:
                glob[joint], where[joint] = glob[p] @ rot, where[p] + glob[p] @ translation
        expected[f] = [where[j] for j in range(22)]
    skeleton, back = read_bvh(path)
    assert np.abs(back - expected / 100).max() < 1e-6                    # metres, from centimetres
    assert skeleton.names[0] == "rig:Hips"
    np.testing.assert_allclose(skeleton.offsets[11], S1.offsets[11], atol=1e-9)   # Spine2 folded in
    np.testing.assert_allclose(skeleton.end_sites[17], [0.08, 0, 0], atol=1e-9)    # the first finger
    theirs, _ = pymotion_positions(path)
    names = [n for n in parse_bvh(path).names]
    ours_in_file_order = np.stack([theirs[:, names.index(f"rig:{n}")] for n in JOINT_NAMES], axis=1)
    assert np.abs(ours_in_file_order / 100 - back).max() < MM


def test_writing_on_a_foreign_rig_keeps_its_names(tmp_path: Path) -> None:
    rig = tmp_path / "rig.bvh"
    rig.write_text(_rig_text())                                            # no MOTION: a template only
    local, root = walk(20, seed=11)
    joints = pose(S1.offsets, local, root)
    out = tmp_path / "on-rig.bvh"
    write_bvh(out, joints, skeleton=rig, on_floor=False)
    skeleton, back = read_bvh(out)
    assert skeleton.names == tuple(f"rig:{n}" for n in JOINT_NAMES)
    assert np.abs(back - joints).max() < MM       # same bone lengths as S1, so exact again


# ---------------------------------------------------------------------------------------------------
# Errors a user can fix: one line, naming the file, the place and the fix


def _assert_one_line(err: pytest.ExceptionInfo, *needles: str) -> None:
    text = str(err.value)
    assert "\n" not in text
    for needle in needles:
        assert needle in text, text


def test_missing_joint_is_named(tmp_path: Path, skeletons_dir: Path) -> None:
    text = (skeletons_dir / "UPSkeleton_S1_AMASS.bvh").read_text().replace("LeftToeBase", "LeftToe")
    path = tmp_path / "no-toe.bvh"
    path.write_text(text)
    with pytest.raises(S2MError) as err:
        load_skeleton(path)
    _assert_one_line(err, str(path), "'LeftToeBase'", "rename")
    with pytest.raises(S2MError) as err:
        write_bvh(tmp_path / "out.bvh", np.zeros((2, 22, 3)), skeleton=path)
    _assert_one_line(err, "'LeftToeBase'")
    assert not (tmp_path / "out.bvh").exists()


def test_wrong_parent_is_reported(tmp_path: Path, skeletons_dir: Path) -> None:
    # swap the names of a foot and a shin: LeftLeg is then below LeftFoot
    text = (skeletons_dir / "UPSkeleton_S1_AMASS.bvh").read_text()
    text = text.replace("JOINT LeftLeg", "JOINT Tmp").replace("JOINT LeftFoot", "JOINT LeftLeg")
    path = tmp_path / "swapped.bvh"
    path.write_text(text.replace("JOINT Tmp", "JOINT LeftFoot"))
    with pytest.raises(S2MError) as err:
        load_skeleton(path)
    _assert_one_line(err, str(path), "hierarchy")


@pytest.mark.parametrize("damage, needles", [
    (lambda t: t[: t.index("MOTION") + 40], ("truncated",)),
    (lambda t: t.replace("Yrotation Zrotation\n", "Yrotation Wrotation\n", 1), (":9:", "'Wrotation'")),
    (lambda t: t.replace("-0.426126 0.000027", "-0.426126", 1), (":13:", "'CHANNELS'")),
    (lambda t: t.replace("Frame Time: 0.004167", "Frame Time: -1"), ("Frame Time",)),
    (lambda t: t[: t.index("MOTION")], ("no MOTION",)),
    (lambda t: t.replace("MOTION", "MOTION\nJOINT x", 1), ("Frames",)),
])
def test_malformed_files_are_reported(tmp_path: Path, skeletons_dir: Path, damage, needles) -> None:
    path = tmp_path / "bad.bvh"
    path.write_text(damage((skeletons_dir / "UPSkeleton_S1_AMASS.bvh").read_text()))
    with pytest.raises(S2MError) as err:
        read_bvh(path)
    _assert_one_line(err, str(path), *needles)


@pytest.mark.parametrize("joints, needle", [
    (np.zeros((5, 21, 3)), "shape"),
    (np.zeros((0, 22, 3)), "shape"),
    (np.full((3, 22, 3), np.nan), "frame 0, joint 0"),
])
def test_bad_positions_are_reported(tmp_path: Path, joints: np.ndarray, needle: str) -> None:
    with pytest.raises(S2MError) as err:
        write_bvh(tmp_path / "x.bvh", joints)
    _assert_one_line(err, needle)


def test_unwritable_place_is_reported(tmp_path: Path) -> None:
    local, root = walk(3)
    with pytest.raises(S2MError) as err:
        write_bvh(tmp_path / "missing-folder" / "x.bvh", pose(S1.offsets, local, root))
    _assert_one_line(err, "missing-folder", "folder exists")


def test_skeleton_needs_22_joints() -> None:
    with pytest.raises(S2MError):
        Skeleton(JOINT_NAMES[:21], np.zeros((21, 3)), np.zeros((21, 3)))


# ---------------------------------------------------------------------------------------------------
# Atomic writes


def test_a_reader_never_sees_a_partial_file(tmp_path: Path) -> None:
    local, root = walk(300, seed=12)
    joints = pose(S1.offsets, local, root)
    out = tmp_path / "live.bvh"
    write_bvh(out, joints[:10])
    seen, problems = [], []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            text = out.read_text()
            frames = int(text.split("Frames:")[1].split()[0])
            rows = text.split("Frame Time:")[1].strip().split("\n")[1:]
            seen.append(frames)
            if len(rows) != frames or len(rows[-1].split()) != 69:
                problems.append((frames, len(rows)))

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        for n in range(10, 300, 10):
            write_bvh(out, joints[:n])
    finally:
        stop.set()
        watcher.join()
    assert not problems
    assert len(set(seen)) > 1                 # the watcher did see the file change
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.bvh"]   # no temporary files left


def test_a_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    local, root = walk(20)
    out = tmp_path / "keep.bvh"
    write_bvh(out, pose(S1.offsets, local, root))
    before = out.read_bytes()
    with pytest.raises(S2MError):
        write_bvh(out, pose(S1.offsets, local, root), rotation_order="abc")
    with pytest.raises(S2MError):
        write_bvh(out, np.full((4, 22, 3), np.inf))
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.bvh"]
