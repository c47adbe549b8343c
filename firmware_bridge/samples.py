"""One insole at one instant (`Sample`), and the layout of the model's 50-feature frame.

Data flow: bytes -> Sample (this module's type) -> 30 Hz feature frames [F, 50] -> model.
The frame layout is REFERENCE §1: left insole features 0..24, right insole 25..49.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SIDES = ("L", "R")
FEATURES_PER_SIDE = 25
FEATURES = 2 * FEATURES_PER_SIDE

# Offsets inside one side's 25 features.
PRESSURE = slice(0, 16)  # N/cm², cells 1..16 (1..8 heel/mid-foot, 9..16 fore-foot)
ACC = slice(16, 19)  # g (IMU frame in raw frames, world frame gravity-removed for the model)
GYRO = slice(19, 22)  # deg/s, IMU frame
FORCE = 22  # N
COP = slice(23, 25)  # fraction of insole size, -0.5..0.5


def side_offset(side: str) -> int:
    """First feature index of `side` ("L" or "R") in a 50-feature frame."""
    return 0 if side == "L" else FEATURES_PER_SIDE


@dataclass
class Sample:
    """One insole reading as the device reports it (IMU-frame acceleration)."""

    side: str  # "L" or "R"
    seq: int  # device sequence number, 16-bit, wraps
    t_us: int  # device timestamp, microseconds
    pressure: np.ndarray = field(default_factory=lambda: np.zeros(16, np.float32))  # [16] N/cm²
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))  # [3] g, IMU frame
    gyro: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))  # [3] deg/s
    force: float = 0.0  # N
    cop: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))  # [2]

    def features(self) -> np.ndarray:
        """This sample as one side's 25 features, float32, in frame order."""
        out = np.empty(FEATURES_PER_SIDE, np.float32)
        out[PRESSURE] = self.pressure
        out[ACC] = self.acc
        out[GYRO] = self.gyro
        out[FORCE] = self.force
        out[COP] = self.cop
        return out

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sample):
            return NotImplemented
        return (
            self.side == other.side
            and self.seq == other.seq
            and self.t_us == other.t_us
            and np.array_equal(self.features(), other.features(), equal_nan=True)
        )
