"""One insole at one instant (`Sample`).

Data flow: bytes -> Sample (this module's type) -> 30 Hz feature frames [F, 50] (features.py) -> model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# The layout is features.py's; its names stay importable from here for code written against this module.
from .features import (  # noqa: F401
    ACC,
    COP,
    FEATURES,
    FEATURES_PER_SIDE,
    FORCE,
    GYRO,
    PRESSURE,
    SIDES,
    side_offset,
)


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
