"""The model's 50-feature insole frame, stated once.

A frame is the left insole's 25 features (0..24), then the right insole's (25..49). Within one
side:

    0..15   pressure cells 1..16, N/cm² (1..8 heel and mid-foot, 9..16 fore-foot and toes)
    16..18  acceleration, g (IMU frame in raw samples; world frame, gravity removed, for the model)
    19..21  angular rate, deg/s, IMU frame
    22      total force, N
    23..24  centre of pressure x, y, fraction of the insole's size, -0.5..0.5

The conditioning network embeds a frame as eight components, each with its own MLP and its own
cross-attention head, in the fixed order of `CONDITION_COMPONENTS` (docs/authors-model.md).
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

SIDES = ("L", "R")
FEATURES_PER_SIDE = 25
FEATURES = 2 * FEATURES_PER_SIDE

# Offsets inside one side's 25 features.
PRESSURE = slice(0, 16)  # N/cm², cells 1..16
HEEL = slice(0, 8)  # cells 1..8
TOES = slice(8, 16)  # cells 9..16
ACC = slice(16, 19)  # g
GYRO = slice(19, 22)  # deg/s
IMU = slice(16, 22)  # acceleration then angular rate
FORCE = 22  # N
COP = slice(23, 25)  # fraction of insole size
OTHERS = slice(22, 25)  # force then centre of pressure


def side_offset(side: str) -> int:
    """First feature index of `side` ("L" or "R") in a 50-feature frame."""
    return 0 if side == "L" else FEATURES_PER_SIDE


def in_frame(side: str, part: slice) -> slice:
    """`part` of one side's features as a slice of the 50-feature frame."""
    k = side_offset(side)
    return slice(k + part.start, k + part.stop)


# The conditioning network's eight components, in its order: (checkpoint name, frame slice).
CONDITION_COMPONENTS: Tuple[Tuple[str, slice], ...] = tuple(
    (f"{side.lower()}{name}", in_frame(side, part))
    for side in SIDES
    for name, part in (("pressure_toes", TOES), ("pressure_heel", HEEL), ("imu", IMU), ("others", OTHERS))
)
# Both IMUs, left then right: the displacement predictor's input.
IMU_FEATURES = np.r_[in_frame("L", IMU), in_frame("R", IMU)]
