"""Insole input: bytes from serial, I2C or recorded files -> samples -> 30 Hz feature frames."""
from .errors import BridgeError
from .samples import FEATURES, Sample

__all__ = ["BridgeError", "FEATURES", "Sample"]
