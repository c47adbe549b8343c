"""Insole input: bytes from serial, I2C, the network or recorded files -> samples -> 30 Hz frames.

Optional drivers are imported where they are used: pyserial when a serial port is opened,
smbus2 when an I2C bus is, so reading recordings needs neither.
"""
from .diy_insole import Calibration, DiyInsole
from .errors import BridgeError
from .features import FEATURES
from .imu_frame import AttitudeConfig, InsoleAttitude, WorldFrameStream, samples_to_world, to_world_frame
from .opengo import Recording, read_opengo
from .resample import Flag, Frame, FrameAssembler, Gap, Resampled, resample_samples
from .samples import Sample
from .serial_source import SerialGap, SerialSource
from .sources import SampleSource, SourceStats, open_source

__all__ = [
    "BridgeError", "FEATURES", "Sample",
    "read_opengo", "Recording",
    "FrameAssembler", "Frame", "Flag", "Gap", "Resampled", "resample_samples",
    "WorldFrameStream", "InsoleAttitude", "AttitudeConfig", "samples_to_world", "to_world_frame",
    "DiyInsole", "Calibration", "SampleSource", "SourceStats", "open_source", "SerialGap", "SerialSource",
]
