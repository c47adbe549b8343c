"""Insole input: bytes from serial, I2C or recorded files -> samples -> 30 Hz feature frames."""
from .diy_insole import Calibration, DiyInsole
from .errors import BridgeError
from .imu_frame import AttitudeConfig, InsoleAttitude, WorldFrameStream, samples_to_world, to_world_frame
from .opengo import Recording, read_opengo
from .resample import Flag, Frame, FrameAssembler, Gap, Resampled, resample_samples
from .samples import FEATURES, Sample
from .serial_source import SerialGap, SerialSource, SourceStats

__all__ = [
    "BridgeError", "FEATURES", "Sample",
    "read_opengo", "Recording",
    "FrameAssembler", "Frame", "Flag", "Gap", "Resampled", "resample_samples",
    "WorldFrameStream", "InsoleAttitude", "AttitudeConfig", "samples_to_world", "to_world_frame",
    "SerialSource", "SerialGap", "SourceStats", "DiyInsole", "Calibration",
]
