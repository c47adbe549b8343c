"""The 22-joint Step2Motion skeleton: joint names, parents, a template, forward kinematics and the fit
of local joint rotations to observed joint positions.

Conventions: metres, Y up, rotation matrices act on column vectors (`world = R @ local`), a joint's
local rotation maps its own frame to its parent's. A template's rest pose is all rotations zero, so
its offsets are the rest-pose bone vectors, expressed in the parent's (= world) frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .errors import S2MError

# index: name <- parent, as in the UnderPressure BVH skeletons (docs/authors-model.md §1). The order is a depth-first
# walk of the hierarchy (children in index order), so it is also the order of a BVH's MOTION columns.
JOINT_NAMES: Tuple[str, ...] = (
    "Hips",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "Spine", "Spine1", "Spine3", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
)
PARENTS: Tuple[int, ...] = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)
NUM_JOINTS = len(JOINT_NAMES)

# Joints whose height decides where the floor is (ankles and toe bases).
FOOT_JOINTS: Tuple[int, ...] = (3, 4, 7, 8)

# Joints whose children do not all follow from one bone direction: (primary child, (a, b)). The primary
# bone is matched exactly; the roll about it comes from the side-to-side vector child a - child b, so
# the pelvis turns with the hip axis and the chest with the shoulder axis.
FRAME_RULES: Dict[int, Tuple[int, Tuple[int, int]]] = {
    0: (9, (1, 5)),     # Hips: spine bone, roll from LeftUpLeg - RightUpLeg
    11: (12, (14, 18)),  # Spine3: neck bone, roll from LeftShoulder - RightShoulder
}

# Bones that only get the roll side of a FRAME_RULES fit: their direction is matched up to the deviation
# of the observed torso shape from the template's (all other bones are matched exactly).
ROLL_SIDE_JOINTS: Tuple[int, ...] = (1, 5, 14, 18)

# The UnderPressure subject S1 skeleton (UPSkeleton_S1_AMASS.bvh), metres: joint offsets and the End Site
# offsets of the five leaf joints. Figures from the UnderPressure / Step2Motion authors' skeleton files,
# MIT licence, Copyright (c) 2026 Jose Luis Ponton (see LICENSE-MIT.txt next to the skeleton files).
_UNDERPRESSURE_S1_OFFSETS = (
    (0.000000, 0.934416, 0.000000),     # Hips
    (0.080975, -0.000289, 0.000032),    # LeftUpLeg
    (0.000000, -0.426126, 0.000027),    # LeftLeg
    (0.000000, -0.415767, 0.000045),    # LeftFoot
    (0.000000, -0.074765, 0.169220),    # LeftToeBase
    (-0.080975, -0.000266, 0.000030),   # RightUpLeg
    (0.000000, -0.426126, 0.000026),    # RightLeg
    (0.000000, -0.415767, 0.000046),    # RightFoot
    (0.000000, -0.074766, 0.169220),    # RightToeBase
    (0.000000, 0.099043, -0.011005),    # Spine
    (0.000000, 0.110507, 0.000000),     # Spine1
    (-0.001324, 0.201542, 0.004224),    # Spine3
    (0.000000, 0.140194, 0.000000),     # Neck
    (0.000000, 0.093777, -0.000244),    # Head
    (0.029549, 0.078518, 0.000000),     # LeftShoulder
    (0.136095, 0.000000, 0.000000),     # LeftArm
    (0.287064, 0.000000, 0.000000),     # LeftForeArm
    (0.236112, 0.000000, 0.000057),     # LeftHand
    (-0.029549, 0.078518, 0.000000),    # RightShoulder
    (-0.136095, 0.000000, 0.000000),    # RightArm
    (-0.287064, 0.000000, 0.000000),    # RightForeArm
    (-0.236112, 0.000000, 0.000057),    # RightHand
)
_UNDERPRESSURE_S1_END_SITES = {
    4: (0.000000, 0.185001, 0.000000),   # LeftToeBase
    8: (0.000000, 0.185001, 0.000000),   # RightToeBase
    13: (0.000000, 0.093777, 0.000000),  # Head
    17: (0.000000, 0.236112, 0.000000),  # LeftHand
    21: (0.000000, 0.236112, 0.000000),  # RightHand
}

# Below these lengths a vector has no usable direction (metres, and |sin| of the angle between two).
_MIN_LENGTH = 1e-9
_MIN_SIN = 1e-6


def children_of(parents: Sequence[int]) -> Tuple[Tuple[int, ...], ...]:
    """Each joint's children, in index order."""
    kids: list = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[p].append(j)
    return tuple(tuple(k) for k in kids)


LEAF_JOINTS: Tuple[int, ...] = tuple(j for j, k in enumerate(children_of(PARENTS)) if not k)


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A template for the 22 joints: per joint its name (as the template spells it), its rest offset from
    its parent (the root's: its rest position), and for the leaf joints the BVH End Site offset."""

    names: Tuple[str, ...]
    offsets: np.ndarray    # [22, 3] metres, float64
    end_sites: np.ndarray  # [22, 3] metres; only the rows of LEAF_JOINTS are used

    def __post_init__(self) -> None:
        if len(self.names) != NUM_JOINTS or self.offsets.shape != (NUM_JOINTS, 3):
            raise S2MError(f"a Skeleton has {NUM_JOINTS} joints, got {len(self.names)} names and "
                             f"offsets of shape {self.offsets.shape}")

    def bone_lengths(self) -> np.ndarray:
        """[22] distance of each joint from its parent (the root's entry is 0)."""
        lengths = np.linalg.norm(self.offsets, axis=-1)
        lengths[0] = 0.0
        return lengths


def underpressure_skeleton() -> Skeleton:
    """The default template: the UnderPressure subject S1 skeleton (the one Step2Motion was trained on)."""
    end_sites = np.zeros((NUM_JOINTS, 3))
    for j, offset in _UNDERPRESSURE_S1_END_SITES.items():
        end_sites[j] = offset
    return Skeleton(JOINT_NAMES, np.array(_UNDERPRESSURE_S1_OFFSETS, dtype=np.float64), end_sites)


def rest_positions(skeleton: Skeleton) -> np.ndarray:
    """[22, 3] world positions of the rest pose (all rotations zero, root at its offset)."""
    positions = np.zeros((NUM_JOINTS, 3))
    for j, p in enumerate(PARENTS):
        positions[j] = skeleton.offsets[j] + (positions[p] if p >= 0 else 0.0)
    return positions


def forward_kinematics(local_rotations: np.ndarray, translations: np.ndarray,
                       parents: Sequence[int]) -> Tuple[np.ndarray, np.ndarray]:
    """Global joint positions and rotations of any hierarchy whose parents come before their children.

    local_rotations [F, J, 3, 3]; translations [F, J, 3] or [J, 3]: each joint's position in its parent's
    frame (the root's: in the world). Returns positions [F, J, 3] and global rotations [F, J, 3, 3].
    """
    frames, joints = local_rotations.shape[:2]
    translations = np.broadcast_to(translations, (frames, joints, 3))
    positions = np.empty((frames, joints, 3))
    rotations = np.empty((frames, joints, 3, 3))
    for j, p in enumerate(parents):
        if p < 0:
            positions[:, j] = translations[:, j]
            rotations[:, j] = local_rotations[:, j]
            continue
        # [F, 3, 3] @ [F, 3, 1] -> [F, 3]: the offset turns with the parent, not with the joint itself
        positions[:, j] = positions[:, p] + np.einsum("fab,fb->fa", rotations[:, p], translations[:, j])
        rotations[:, j] = rotations[:, p] @ local_rotations[:, j]
    return positions, rotations


def skeleton_positions(skeleton: Skeleton, local_rotations: np.ndarray,
                       root_positions: np.ndarray) -> np.ndarray:
    """[F, 22, 3] joint positions of the template posed by local_rotations [F, 22, 3, 3], root at
    root_positions [F, 3]."""
    translations = np.repeat(skeleton.offsets[None], len(root_positions), axis=0)
    translations[:, 0] = root_positions
    positions, _ = forward_kinematics(local_rotations, translations, PARENTS)
    return positions


def _normalize(v: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Unit vectors of v [..., 3] and whether each had a usable length."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = length[..., 0] > _MIN_LENGTH
    return v / np.where(length > _MIN_LENGTH, length, 1.0), ok


def _any_perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each unit vector a [..., 3]."""
    # crossing with the axis a is least aligned with never gives a zero vector
    helper = np.zeros_like(a)
    helper[np.arange(a.shape[0]), np.argmin(np.abs(a), axis=-1)] = 1.0
    return _normalize(np.cross(a, helper))[0]


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N, 3, 3] the smallest rotation turning unit vectors a [N, 3] onto unit vectors b [N, 3]
    (no twist about either)."""
    axis = np.cross(a, b)                # |axis| = sin(angle)
    cos = np.einsum("na,na->n", a, b)
    skew = np.zeros(a.shape[:1] + (3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    skew -= np.swapaxes(skew, 1, 2)
    # Rodrigues with the unnormalised axis: I + K + K^2 / (1 + cos); it breaks down only at 180 degrees.
    opposite = cos < -1.0 + 1e-9
    scale = 1.0 / np.where(opposite, 1.0, 1.0 + cos)
    rot = np.eye(3) + skew + (skew @ skew) * scale[:, None, None]
    if np.any(opposite):
        # half a turn about any axis perpendicular to a
        n = _any_perpendicular(a[opposite])
        rot[opposite] = 2.0 * n[:, :, None] * n[:, None, :] - np.eye(3)
    return rot


def _frame(primary: np.ndarray, secondary: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """[N, 3, 3] orthonormal frames whose columns are: primary's direction, secondary made perpendicular
    to it, their cross product; and whether secondary was usable (not parallel to primary)."""
    u, _ = _normalize(primary)
    side = secondary - np.einsum("na,na->n", secondary, u)[:, None] * u
    secondary_length = np.maximum(np.linalg.norm(secondary, axis=-1), _MIN_LENGTH)
    ok = np.linalg.norm(side, axis=-1) > _MIN_SIN * secondary_length
    v, _ = _normalize(side)
    return np.stack([u, v, np.cross(u, v)], axis=-1), ok


def _check_template_frames(skeleton: Skeleton) -> None:
    for joint, (primary, (a, b)) in FRAME_RULES.items():
        _, ok = _frame(skeleton.offsets[None, primary], skeleton.offsets[None, a] - skeleton.offsets[None, b])
        if not ok[0]:
            raise S2MError(f"template joint {skeleton.names[joint]!r}: the {skeleton.names[primary]!r} "
                           f"bone is parallel to the {skeleton.names[a]}-{skeleton.names[b]} axis, so its "
                           "roll is undefined; use a template in a T-pose or A-pose")


def fit_rotations(skeleton: Skeleton, joints: np.ndarray) -> np.ndarray:
    """Local joint rotations [F, 22, 3, 3] that pose the template like the observed positions
    joints [F, 22, 3] (world, metres).

    Each joint's bone towards its child gets the observed direction: single-child joints by the minimal
    rotation from the parent's frame (no twist), the FRAME_RULES joints (hips, chest) by a two-vector frame
    alignment (primary bone exact, roll from the left-right axis). Leaf joints keep their parent's
    orientation. A bone of zero observed length, or a roll axis parallel to its bone, falls back to the
    parent's orientation / the twist-free rotation.
    """
    _check_template_frames(skeleton)
    frames = joints.shape[0]
    offsets = skeleton.offsets
    kids = children_of(PARENTS)
    global_rot = np.empty((frames, NUM_JOINTS, 3, 3))
    for j, p in enumerate(PARENTS):
        parent_rot = np.broadcast_to(np.eye(3), (frames, 3, 3)) if p < 0 else global_rot[:, p]
        if not kids[j]:
            global_rot[:, j] = parent_rot
            continue
        primary = FRAME_RULES[j][0] if j in FRAME_RULES else kids[j][0]
        observed, has_length = _normalize(joints[:, primary] - joints[:, j])          # [F, 3] world
        rest_dir, _ = _normalize(offsets[None, primary])                              # [1, 3] joint frame
        # the observed bone seen from the parent's frame: [F, 3, 3]^T @ [F, 3] -> [F, 3]
        in_parent = np.einsum("fba,fb->fa", parent_rot, observed)
        in_parent = np.where(has_length[:, None], in_parent, rest_dir)
        rot = parent_rot @ minimal_rotation(np.broadcast_to(rest_dir, (frames, 3)), in_parent)
        if j in FRAME_RULES:
            a, b = FRAME_RULES[j][1]
            rest_frame, _ = _frame(offsets[None, primary], offsets[None, a] - offsets[None, b])
            seen_frame, ok = _frame(joints[:, primary] - joints[:, j], joints[:, a] - joints[:, b])
            ok &= has_length
            aligned = seen_frame @ np.swapaxes(rest_frame, 1, 2)   # maps rest frame columns onto seen ones
            rot = np.where(ok[:, None, None], aligned, rot)
        global_rot[:, j] = rot
    # local = parent^T @ global
    local = np.empty_like(global_rot)
    local[:, 0] = global_rot[:, 0]
    for j, p in enumerate(PARENTS[1:], start=1):
        local[:, j] = np.swapaxes(global_rot[:, p], 1, 2) @ global_rot[:, j]
    return local


def floor_offsets(skeleton: Skeleton, positions: np.ndarray,
                  window_frames: Optional[int] = None, median: bool = False) -> np.ndarray:
    """[F] height of the floor under positions [F, 22, 3] (template bone lengths).

    A foot touches the floor when an ankle or toe joint is as high above it as in the template's rest pose
    (where the floor is y = 0; a template whose feet reach below 0 is lifted so its lowest one is at 0).
    window_frames None: one floor for the whole clip (the lowest sole over the clip), which keeps real
    vertical motion (jumps, stairs). Otherwise the floor follows the lowest sole within +-window/2 frames,
    smoothed over the same span; it never rises above a sole, so feet never sink through it, and it
    absorbs a slow vertical drift of the reconstructed root. median (one floor for the clip only): the
    median over the clip of each pose's lowest sole instead of the lowest one, the rule of the commands'
    world frame (floor.py), under which a standing pose's jitter straddles the floor.
    """
    rest_height = rest_positions(skeleton)[list(FOOT_JOINTS), 1]
    clearance = rest_height - min(0.0, float(rest_height.min()))          # [4]
    sole = np.min(positions[:, list(FOOT_JOINTS), 1] - clearance, axis=1)  # [F]
    frames = len(sole)
    if median:
        return np.full(frames, np.median(sole))
    if window_frames is None or window_frames >= 2 * frames:
        return np.full(frames, sole.min())
    half = max(1, int(window_frames) // 2)
    padded = np.pad(sole, half, mode="edge")
    running_min = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1).min(axis=-1)  # [F]
    # the mean over g within `half` of f of min(sole near g) <= sole[f], since each of those windows holds f
    padded_min = np.pad(running_min, half, mode="edge")
    kernel = np.full(2 * half + 1, 1.0 / (2 * half + 1))
    return np.convolve(padded_min, kernel, mode="valid")
