"""BVH motion files: write reconstructed joint positions as joint rotations on a skeleton template, and
read any BVH (hierarchy + motion, any channel order) back to positions of the 22 Step2Motion joints.

What `write_bvh` writes:
- The hierarchy of the template (default: the UnderPressure S1 skeleton), its bone lengths and joint
  names, End Sites on the five leaf joints. Units: metres, Y up, 30 fps unless told.
- The root's CHANNELS are `Xposition Yposition Zposition` then its rotations; the position is the
  root's absolute world position (Blender, MotionBuilder and pymotion read it so).
- Rotations in degrees, intrinsic Euler angles: `CHANNELS 3 Zrotation Xrotation Yrotation` means
  R = Rz @ Rx @ Ry. rotation_order="auto" (default) uses ZXY for the root, spine, head and arms and ZYX
  for the legs, which keeps the gimbal angle (the middle one at +-90 degrees) on axes locomotion rarely
  turns that far: the middle axis is X for the root (pitching over) and Y for the legs (twisting), not
  the knee's bend (X) or the body's heading (Y). Any single order ("zxy", "zyx", ...) may be forced.
  Angles are unwrapped over time, so a turning body yields 370 degrees rather than a jump to 10.
- The root is lowered or raised so the feet stand on the floor y = 0 (see skeleton.floor_offsets).
- The file appears whole or not at all: it is written to a temporary file beside it, then renamed.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, TextIO, Tuple, Union

import numpy as np

from .atomic import atomic_file
from .errors import S2MError
from .skeleton import (
    JOINT_NAMES,
    LEAF_JOINTS,
    NUM_JOINTS,
    PARENTS,
    Skeleton,
    children_of,
    fit_rotations,
    floor_offsets,
    forward_kinematics,
    skeleton_positions,
    underpressure_skeleton,
)

PathLike = Union[str, "os.PathLike[str]"]

ROTATION_ORDERS: Tuple[str, ...] = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")
# rotation_order="auto": legs (joints 1-8) ZYX, everything else ZXY (see the module docstring).
AUTO_ORDERS: Tuple[str, ...] = tuple("zyx" if 1 <= j <= 8 else "zxy" for j in range(NUM_JOINTS))

_AXES = {"x": 0, "y": 1, "z": 2}
_CHANNEL_RE = re.compile(r"^([XYZ])(position|rotation)$", re.IGNORECASE)
# Below this |cos| of the middle angle, the first and last angles turn about the same axis (gimbal lock).
_GIMBAL_COS = 1e-12


# ----------------------------------------------------------------------------------------------------
# Euler angles


def _check_order(order: str) -> Tuple[int, int, int]:
    if order not in ROTATION_ORDERS:
        raise S2MError(f"rotation order {order!r} is not one of {', '.join(ROTATION_ORDERS)}")
    i, j, k = (_AXES[c] for c in order)
    return i, j, k


def axis_rotation(angles: np.ndarray, axis: int) -> np.ndarray:
    """[..., 3, 3] right-handed rotations by angles [...] (radians) about axis 0/1/2 (x/y/z)."""
    c, s = np.cos(angles), np.sin(angles)
    rot = np.zeros(np.shape(angles) + (3, 3))
    a, b = (axis + 1) % 3, (axis + 2) % 3
    rot[..., axis, axis] = 1.0
    rot[..., a, a], rot[..., a, b] = c, -s
    rot[..., b, a], rot[..., b, b] = s, c
    return rot


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """[..., 3, 3] rotation of intrinsic Euler angles [..., 3] (radians, in the order's sequence):
    order "zxy" gives Rz(angles[0]) @ Rx(angles[1]) @ Ry(angles[2]), as a BVH `Zrotation Xrotation
    Yrotation` channel list means."""
    i, j, k = _check_order(order)
    angles = np.asarray(angles, dtype=np.float64)
    first, middle, last = (axis_rotation(angles[..., n], axis) for n, axis in enumerate((i, j, k)))
    return first @ middle @ last


def matrix_to_euler(rotations: np.ndarray, order: str) -> np.ndarray:
    """[..., 3] intrinsic Euler angles (radians) of rotations [..., 3, 3]: the inverse of euler_to_matrix.
    The middle angle lies in [-90, 90] degrees; at exactly +-90 (gimbal lock) the last angle is set to 0
    and the first one carries the whole turn about the shared axis."""
    i, j, k = _check_order(order)
    m = np.asarray(rotations, dtype=np.float64)
    # even orders (xyz, yzx, zxy) and odd ones differ only in the signs of the off-diagonal terms
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    cos_mid = np.hypot(m[..., i, i], m[..., i, j])
    middle = np.arctan2(sign * m[..., i, k], cos_mid)
    first = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    last = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    locked = cos_mid < _GIMBAL_COS
    first = np.where(locked, np.arctan2(sign * m[..., k, j], m[..., j, j]), first)
    last = np.where(locked, 0.0, last)
    return np.stack([first, middle, last], axis=-1)


# ----------------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True, eq=False)
class BvhMotion:
    """A parsed BVH file: any hierarchy (parents before children, in file order) and its motion."""

    path: str
    names: Tuple[str, ...]
    parents: Tuple[int, ...]
    offsets: np.ndarray                       # [J, 3] in the file's units
    channels: Tuple[Tuple[str, ...], ...]     # per joint, e.g. ("Xposition", ..., "Zrotation")
    end_sites: Dict[int, np.ndarray]          # joint -> End Site offset [3]
    frame_time: float                         # seconds; 0 when only the hierarchy was read
    motion: np.ndarray                        # [F, sum of channel counts]


class _Tokens:
    """Whitespace-separated words of the hierarchy, each with its line number, for error messages."""

    def __init__(self, path: str, lines: Sequence[str]) -> None:
        self.path = path
        self.words = [(w, n) for n, line in enumerate(lines, 1) for w in line.split()]
        self.pos = 0
        self.last_line = len(lines)

    def next(self, what: str) -> Tuple[str, int]:
        if self.pos >= len(self.words):
            raise S2MError(f"{self.path}:{self.last_line}: the hierarchy ends early, expected {what}; "
                           "the file is truncated or not a BVH file")
        self.pos += 1
        return self.words[self.pos - 1]

    def expect(self, word: str) -> None:
        got, line = self.next(repr(word))
        if got.lower() != word.lower():
            raise S2MError(f"{self.path}:{line}: expected {word!r}, found {got!r}")

    def number(self, what: str) -> float:
        got, line = self.next(what)
        try:
            return float(got)
        except ValueError:
            raise S2MError(f"{self.path}:{line}: {what} must be a number, found {got!r}") from None

    def vector(self, what: str) -> np.ndarray:
        return np.array([self.number(what) for _ in range(3)])


# names, parents, offsets [J, 3], channels per joint, End Sites
_Hierarchy = Tuple[Tuple[str, ...], Tuple[int, ...], np.ndarray, Tuple[Tuple[str, ...], ...],
                   Dict[int, np.ndarray]]


def _parse_hierarchy(tokens: _Tokens) -> _Hierarchy:
    """Joint names, parents, offsets, channels and End Sites, read until the ROOT's closing brace."""
    path = tokens.path
    tokens.expect("HIERARCHY")
    names: List[str] = []
    parents: List[int] = []
    offsets: List[Optional[np.ndarray]] = []
    channels: List[Tuple[str, ...]] = []
    end_sites: Dict[int, np.ndarray] = {}
    stack: List[int] = []   # the joints whose braces are open
    started = False
    while not started or stack:
        word, line = tokens.next("a joint, OFFSET, CHANNELS, End Site or '}'")
        key = word.upper()
        if key in ("ROOT", "JOINT"):
            if (key == "ROOT") == started or (key == "JOINT" and not stack):
                raise S2MError(f"{path}:{line}: unexpected {word!r}: a BVH file has one ROOT, and every "
                               "JOINT sits inside it (files with several ROOTs are not supported)")
            name, _ = tokens.next("a joint name")
            if name in names:
                raise S2MError(f"{path}:{line}: joint name {name!r} appears twice; "
                               "joint names must be unique")
            tokens.expect("{")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(())
            stack.append(len(names) - 1)
            started = True
        elif key == "END":
            if not stack:
                raise S2MError(f"{path}:{line}: 'End Site' outside any joint")
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_sites[stack[-1]] = tokens.vector("an End Site OFFSET value")
            tokens.expect("}")
        elif key == "OFFSET" and stack:
            offsets[stack[-1]] = tokens.vector("an OFFSET value")
        elif key == "CHANNELS" and stack:
            count_word, count_line = tokens.next("the channel count")
            if not count_word.isdigit():
                raise S2MError(f"{path}:{count_line}: CHANNELS must be followed by a count, "
                               f"found {count_word!r}")
            chans = []
            for _ in range(int(count_word)):
                chan, chan_line = tokens.next("a channel name")
                m = _CHANNEL_RE.match(chan)
                if not m:
                    raise S2MError(f"{path}:{chan_line}: unknown channel {chan!r} of joint "
                                   f"{names[stack[-1]]!r}; expected Xposition..Zposition or "
                                   "Xrotation..Zrotation")
                chans.append(m.group(1).upper() + m.group(2).lower())
            channels[stack[-1]] = tuple(chans)
        elif key == "}" and stack:
            joint = stack.pop()
            if offsets[joint] is None:
                raise S2MError(f"{path}:{line}: joint {names[joint]!r} has no OFFSET")
        else:
            where = f" in joint {names[stack[-1]]!r}" if stack else ""
            raise S2MError(f"{path}:{line}: unexpected {word!r}{where}; "
                           "expected ROOT/JOINT, OFFSET, CHANNELS, End Site or '}'")
    return tuple(names), tuple(parents), np.array(offsets), tuple(channels), end_sites


def _parse_motion(path: str, lines: Sequence[str], first_line: int, width: int) -> Tuple[float, np.ndarray]:
    """Frame time and the [F, width] channel values of the MOTION section (lines after the word MOTION,
    the first of them being line first_line of the file)."""
    text = "\n".join(lines)
    header = re.match(r"\s*Frames:\s*(\d+)\s+Frame\s+Time:\s*(\S+)", text)
    if not header:
        raise S2MError(f"{path}:{first_line}: MOTION must be followed by 'Frames: N' and "
                       "'Frame Time: T' lines")
    count = int(header.group(1))
    body = text[header.end():]
    try:
        dt = float(header.group(2))
        values = np.array(body.split(), dtype=np.float64)
    except ValueError:
        body_line = first_line + text[:header.end()].count("\n")
        bad = next(n for n, row in enumerate(body.split("\n"), body_line) if not _all_numbers(row))
        raise S2MError(f"{path}:{bad}: motion data and Frame Time must be numbers; this line has "
                       "something else") from None
    if values.size != count * width:
        raise S2MError(f"{path}: MOTION holds {values.size} numbers but Frames: {count} x {width} "
                       f"channels needs {count * width}; the file is truncated or its CHANNELS do not "
                       "match the data")
    if not np.all(np.isfinite(values)):
        flat = int(np.flatnonzero(~np.isfinite(values))[0])
        raise S2MError(f"{path}: frame {flat // max(width, 1)} channel {flat % max(width, 1)} "
                       "is not a finite number")
    if not dt > 0:
        raise S2MError(f"{path}: Frame Time must be positive, found {header.group(2)}")
    return dt, values.reshape(count, width)


def _all_numbers(text: str) -> bool:
    try:
        [float(w) for w in text.split()]
    except ValueError:
        return False
    return True


def parse_bvh(path: PathLike, hierarchy_only: bool = False) -> BvhMotion:
    """Read a BVH file as it is (any hierarchy, any channels). hierarchy_only skips the MOTION section,
    which a skeleton template may lack or have wrong."""
    name = os.fspath(path)
    try:
        text = Path(name).read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise S2MError(f"{name}: cannot read the BVH file ({e.strerror})") from None
    lines = text.splitlines()
    motion_at = next((n for n, line in enumerate(lines) if line.strip().upper() == "MOTION"), len(lines))
    tokens = _Tokens(name, lines[:motion_at])
    names, parents, offsets, channels, end_sites = _parse_hierarchy(tokens)
    if tokens.pos < len(tokens.words):
        word, line = tokens.words[tokens.pos]
        raise S2MError(f"{name}:{line}: unexpected {word!r} after the hierarchy's last '}}'")
    width = sum(len(c) for c in channels)
    if hierarchy_only:
        frame_time, motion = 0.0, np.zeros((0, width))
    elif motion_at == len(lines):
        raise S2MError(f"{name}: no MOTION section; the file is truncated")
    else:
        frame_time, motion = _parse_motion(name, lines[motion_at + 1:], motion_at + 2, width)
    return BvhMotion(name, names, parents, offsets, channels, end_sites, frame_time, motion)


def bvh_positions(bvh: BvhMotion) -> np.ndarray:
    """[F, J, 3] world positions of every joint of a parsed file, in its units.

    Rotation channels compose in the order listed (R = R_first @ R_second @ ...). Position channels
    replace the matching components of the joint's OFFSET (for the root: its absolute position).
    """
    frames, joints = bvh.motion.shape[0], len(bvh.names)
    rotations = np.broadcast_to(np.eye(3), (frames, joints, 3, 3)).copy()
    translations = np.repeat(bvh.offsets[None], frames, axis=0)
    column = 0
    for j, chans in enumerate(bvh.channels):
        for chan in chans:
            axis = _AXES[chan[0].lower()]
            values = bvh.motion[:, column]
            column += 1
            if chan.endswith("position"):
                translations[:, j, axis] = values
            else:
                rotations[:, j] = rotations[:, j] @ axis_rotation(np.radians(values), axis)
    positions, _ = forward_kinematics(rotations, translations, bvh.parents)
    return positions


def _canonical(name: str) -> str:
    # "mixamorig:LeftArm" and "Armature|leftarm" name the same joint as "LeftArm"
    return re.split(r"[:|]", name)[-1].lower()


def _match_joints(bvh: BvhMotion) -> List[int]:
    """For each of the 22 joints, its index in the file (exact name, else case/namespace-insensitive)."""
    exact = {n: i for i, n in enumerate(bvh.names)}
    loose: Dict[str, List[int]] = {}
    for i, n in enumerate(bvh.names):
        loose.setdefault(_canonical(n), []).append(i)
    found = []
    for name in JOINT_NAMES:
        if name in exact:
            found.append(exact[name])
        elif len(loose.get(_canonical(name), [])) == 1:
            found.append(loose[_canonical(name)][0])
        else:
            shown = ", ".join(bvh.names[:40]) + (", ..." if len(bvh.names) > 40 else "")
            raise S2MError(f"{bvh.path}: no joint named {name!r} (one of the 22 Step2Motion joints) in this "
                           f"skeleton, which has: {shown}; rename the matching joint to {name!r}")
    for j, p in enumerate(PARENTS):
        if p < 0:
            continue
        ancestor = bvh.parents[found[j]]
        while ancestor >= 0 and ancestor != found[p]:
            ancestor = bvh.parents[ancestor]
        if ancestor != found[p]:
            raise S2MError(f"{bvh.path}: joint {bvh.names[found[j]]!r} is not below "
                           f"{bvh.names[found[p]]!r} in the hierarchy; the Step2Motion skeleton needs "
                           f"{JOINT_NAMES[j]} under {JOINT_NAMES[p]}")
    return found


def _unit_scale(path: str, rest: np.ndarray) -> float:
    """Metres per file unit, guessed from the body's rest-pose size: files in centimetres (most exports)
    or millimetres are recognised because no body spans more than 10 m or less than 10 cm."""
    extent = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))
    if extent < 1e-3:
        raise S2MError(f"{path}: the skeleton's rest pose has no size (all 22 joints at one point)")
    if extent <= 10.0:
        return 1.0
    return 0.01 if extent <= 1000.0 else 0.001


def _rest_globals(bvh: BvhMotion) -> np.ndarray:
    """[J, 3] the file's rest pose (rotations zero; position channels ignored)."""
    rest = np.zeros((len(bvh.names), 3))
    for j, p in enumerate(bvh.parents):
        rest[j] = bvh.offsets[j] + (rest[p] if p >= 0 else 0.0)
    return rest


def _skeleton_from(bvh: BvhMotion) -> Tuple[Skeleton, List[int], float]:
    """The 22-joint template a file defines (metres), which file joint each of ours is, and the scale."""
    found = _match_joints(bvh)
    rest = _rest_globals(bvh)
    scale = _unit_scale(bvh.path, rest[found])
    offsets = np.array([rest[found[j]] - (rest[found[p]] if p >= 0 else 0.0) for j, p in enumerate(PARENTS)])
    file_children = children_of(bvh.parents)
    end_sites = np.zeros((NUM_JOINTS, 3))
    for j in LEAF_JOINTS:
        f = found[j]
        if f in bvh.end_sites:
            end_sites[j] = bvh.end_sites[f]
        elif file_children[f]:
            end_sites[j] = bvh.offsets[file_children[f][0]]   # e.g. a hand's first finger
        else:
            end_sites[j] = 0.5 * offsets[j]                      # no hint: half the incoming bone, onwards
    names = tuple(bvh.names[f] for f in found)
    return Skeleton(names, offsets * scale, end_sites * scale), found, scale


def load_skeleton(path: PathLike) -> Skeleton:
    """A 22-joint template from any BVH file whose joints carry the Step2Motion names (extra joints are
    folded into the bone lengths; centimetre and millimetre files are converted to metres)."""
    skeleton, _, _ = _skeleton_from(parse_bvh(path, hierarchy_only=True))
    return skeleton


def read_bvh(path: PathLike) -> Tuple[Skeleton, np.ndarray]:
    """The file's 22-joint skeleton and the joints' world positions [F, 22, 3] (float32, metres) by
    forward kinematics of its motion."""
    bvh = parse_bvh(path)
    skeleton, found, scale = _skeleton_from(bvh)
    positions = bvh_positions(bvh)[:, found] * scale
    return skeleton, positions.astype(np.float32)


# ----------------------------------------------------------------------------------------------------
# Writing


def _validated_joints(joints: np.ndarray) -> np.ndarray:
    arr = np.asarray(joints)
    if arr.ndim != 3 or arr.shape[1:] != (NUM_JOINTS, 3) or arr.shape[0] == 0:
        raise S2MError(f"joint positions must have shape [frames >= 1, {NUM_JOINTS}, 3], "
                       f"got {list(arr.shape)}")
    if not np.issubdtype(arr.dtype, np.number):
        raise S2MError(f"joint positions must be numbers, got dtype {arr.dtype}")
    # geometry in float64: Euler angles near gimbal lock lose too much in float32; the file is text anyway
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        frame, joint, _ = np.argwhere(bad)[0]
        raise S2MError(f"joint positions are not finite at frame {frame}, joint {joint} "
                       f"({JOINT_NAMES[joint]}); fix or drop those frames")
    return arr


def _resolve_skeleton(skeleton: Union[Skeleton, PathLike, None]) -> Skeleton:
    if skeleton is None:
        return underpressure_skeleton()
    if isinstance(skeleton, Skeleton):
        return skeleton
    return load_skeleton(skeleton)


def _resolve_orders(rotation_order: str) -> Tuple[str, ...]:
    if rotation_order == "auto":
        return AUTO_ORDERS
    _check_order(rotation_order)
    return (rotation_order,) * NUM_JOINTS


def _channel_names(order: str) -> str:
    return " ".join(f"{axis.upper()}rotation" for axis in order)


def _write_hierarchy(out: TextIO, skeleton: Skeleton, orders: Sequence[str]) -> None:
    kids = children_of(PARENTS)

    def joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        x, y, z = skeleton.offsets[j]
        out.write(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {skeleton.names[j]}\n{pad}{{\n")
        out.write(f"{pad}\tOFFSET {x:.6f} {y:.6f} {z:.6f}\n")
        position = "Xposition Yposition Zposition " if j == 0 else ""
        out.write(f"{pad}\tCHANNELS {6 if j == 0 else 3} {position}{_channel_names(orders[j])}\n")
        for child in kids[j]:
            joint(child, depth + 1)
        if not kids[j]:
            ex, ey, ez = skeleton.end_sites[j]
            out.write(f"{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {ex:.6f} {ey:.6f} {ez:.6f}\n{pad}\t}}\n")
        out.write(f"{pad}}}\n")

    out.write("HIERARCHY\n")
    joint(0, 0)


def _depth_first(kids: Sequence[Sequence[int]], j: int = 0) -> List[int]:
    order = [j]
    for child in kids[j]:
        order.extend(_depth_first(kids, child))
    return order


def motion_table(joints: np.ndarray, skeleton: Skeleton, rotation_order: str = "auto", on_floor: bool = True,
                 floor_window_frames: Optional[int] = None, floor_median: bool = False) -> np.ndarray:
    """[F, 3 + 22 * 3] the MOTION rows write_bvh writes: root position (metres), then each joint's Euler
    angles (degrees) in depth-first (= index) order and that joint's rotation order."""
    joints = _validated_joints(joints)
    orders = _resolve_orders(rotation_order)
    local = fit_rotations(skeleton, joints)                     # [F, 22, 3, 3]
    root = joints[:, 0].copy()                                  # [F, 3]
    if on_floor:
        posed = skeleton_positions(skeleton, local, root)       # [F, 22, 3] with the template's bones
        root[:, 1] -= floor_offsets(skeleton, posed, floor_window_frames, median=floor_median)
    columns = [root]
    for j in _depth_first(children_of(PARENTS)):
        # unwrap along time: equal rotations, but no 359 -> 0 jumps for animation tools to interpolate
        columns.append(np.degrees(np.unwrap(matrix_to_euler(local[:, j], orders[j]), axis=0)))
    return np.concatenate(columns, axis=1)


def _write_atomically(path: Path, write: Callable[[TextIO], None]) -> None:
    with atomic_file(path, "w", what="BVH file") as out:
        write(out)


def write_bvh(path: PathLike, joints: np.ndarray, fps: float = 30.0,
              skeleton: Union[Skeleton, PathLike, None] = None, *, rotation_order: str = "auto",
              on_floor: bool = True, floor_window_s: Optional[float] = None, floor_median: bool = False) -> None:
    """Write joint positions [F, 22, 3] (world, metres, Y up) as a BVH file on a skeleton template.

    skeleton: None (the UnderPressure S1 skeleton), a Skeleton, or the path of a BVH file to take the
    skeleton from (see load_skeleton). The file keeps the template's bone lengths; joint rotations are
    fitted to the observed bone directions (skeleton.fit_rotations); the root follows joint 0.
    on_floor: shift the root vertically so the feet stand on y = 0, once for the whole clip, or with
    floor_window_s set, following the lowest foot within a sliding window of that many seconds (for long
    sessions whose root height drifts). floor_median: the floor under the median pose's lowest foot
    rather than under the lowest foot of the clip (skeleton.floor_offsets), as the commands' other
    outputs place it (floor.py).
    """
    if not (np.isfinite(fps) and fps > 0):
        raise S2MError(f"fps must be a positive number, got {fps}")
    if floor_window_s is not None and not (np.isfinite(floor_window_s) and floor_window_s > 0):
        raise S2MError(f"floor_window_s must be a positive number of seconds, got {floor_window_s}")
    template = _resolve_skeleton(skeleton)
    orders = _resolve_orders(rotation_order)
    window = None if floor_window_s is None else max(1, int(round(floor_window_s * fps)))
    table = motion_table(joints, template, rotation_order, on_floor, window, floor_median)

    def write(out: TextIO) -> None:
        _write_hierarchy(out, template, orders)
        out.write(f"MOTION\nFrames: {len(table)}\nFrame Time: {1.0 / fps:.8f}\n")
        np.savetxt(out, table, fmt="%.6f", delimiter=" ")

    _write_atomically(Path(os.fspath(path)), write)
