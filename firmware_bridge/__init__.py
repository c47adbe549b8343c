"""Insole input: bytes from serial, I2C or recorded files -> samples -> 30 Hz feature frames.

The serial source needs pyserial; it is imported on first use of its names, so the rest of the
package (and everything that reads recordings) works without it.
"""
from typing import Any

from .diy_insole import Calibration, DiyInsole
from .errors import BridgeError
from .features import FEATURES
from .imu_frame import AttitudeConfig, InsoleAttitude, WorldFrameStream, samples_to_world, to_world_frame
from .opengo import Recording, read_opengo
from .resample import Flag, Frame, FrameAssembler, Gap, Resampled, resample_samples
from .samples import Sample
from .sources import SampleSource, SourceStats, open_source

_SERIAL_NAMES = ("SerialGap", "SerialSource")

__all__ = [
    "BridgeError", "FEATURES", "Sample",
    "read_opengo", "Recording",
    "FrameAssembler", "Frame", "Flag", "Gap", "Resampled", "resample_samples",
    "WorldFrameStream", "InsoleAttitude", "AttitudeConfig", "samples_to_world", "to_world_frame",
    "DiyInsole", "Calibration", "SampleSource", "SourceStats", "open_source", *_SERIAL_NAMES,
]


def __getattr__(name: str) -> Any:
    if name in _SERIAL_NAMES:
        from . import serial_source

        return getattr(serial_source, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
