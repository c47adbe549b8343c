"""The output world frame: every pose the runtime writes or publishes stands on a floor at y = 0.

The model's root starts at the origin and its height is relative (REFERENCE §1): raw poses have
the hips near y = 0 and the feet about a metre below. Every output (`.npz`, `.jsonl`, `.bvh`, the
shared-memory ring, `s2m demo`'s files) is moved up by one constant per session, so that:

- origin: x = z = 0 is where the root (hips) starts (the first pose is one frame's step from it);
  y = 0 is the floor;
- Y is up, right-handed; X and Z span the floor. The horizontal axes are those of the input's
  world frame: for insoles, the heading they had during the IMU calibration (no compass, so a walk
  heads wherever the wearer faced then); the skeleton's rest pose faces +Z with its left on +X;
- metres and seconds, 30 poses a second.

The floor is where the feet are in the session's first window (W poses): the median over those
frames of each pose's lowest sole, a sole being an ankle or toe joint less its height in the
template's rest pose (ankles 9.2 cm, toe bases 1.7 cm above the floor for the UnderPressure S1
skeleton, as skeleton.floor_offsets). The median and not the minimum: in walking one foot is on the
ground in most frames, and a standing pose's small vertical jitter (about +-1.5 cm with the demo
model) then straddles the floor instead of floating above its lowest frame. It is fixed once the
first window is reconstructed, so a live session and `s2m replay` of its recording place it
identically; vertical drift of the model's root later in a long session is kept (as real vertical
motion, stairs or jumps, is): the demo model drifts by a few cm over tens of seconds.

After a clock gap (a new segment, sequence.py) the model starts afresh from its origin: the floor
is found again from the segment's first window, and the segment is moved on the floor so that its
root starts where the last pose before the gap stood (where the wearer went meanwhile is unknown).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from .sequence import Motion
from .skeleton import FOOT_JOINTS, Skeleton, rest_positions, underpressure_skeleton

F32 = np.float32


def sole_heights(joints: np.ndarray, skeleton: Optional[Skeleton] = None) -> np.ndarray:
    """[F] height of the lowest sole of each pose [F, 22, 3]: 0 for feet standing on y = 0."""
    rest = rest_positions(skeleton or underpressure_skeleton())[list(FOOT_JOINTS), 1]
    clearance = rest - min(0.0, float(rest.min()))
    return np.min(np.asarray(joints, np.float64)[:, list(FOOT_JOINTS), 1] - clearance, axis=1)


class FloorPlacement:
    """Moves a session's poses into the output frame; `place` each part in order (module docstring)."""

    def __init__(self) -> None:
        self.offset: Optional[float] = None  # metres added to every y, fixed by the segment's first window
        self.shift = np.zeros(2, F32)  # metres added to x, z: where the current segment starts
        self._last_xz = np.zeros(2, F32)  # the root of the last pose placed

    def new_segment(self) -> None:
        """The next part starts a segment (after a clock gap): a floor of its own, its root moved to
        where the last pose placed stood."""
        self.offset = None
        self.shift = self._last_xz.copy()

    def place(self, part: Motion) -> Motion:
        """`part` lifted onto the floor (a new Motion; the model's own arrays are left as they are)."""
        if not len(part):
            return part
        if self.offset is None:
            self.offset = -float(np.median(sole_heights(part.global_joints)))
        move = np.array([self.shift[0], self.offset, self.shift[1]], F32)
        placed = replace(part, global_joints=part.global_joints + move, root=part.root + move, info=dict(part.info))
        self._last_xz = placed.root[-1, [0, 2]].astype(F32)
        # every other field (contact state, foot locks, ...) as it was
        return placed
