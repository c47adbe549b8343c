"""Synthetic insole recordings with ground truth, for demos, training and tests without hardware.

`gait` makes procedural full-body locomotion; `clips` puts a sensor model under its feet and
returns what two insoles would have reported, with the poses that produced it.
"""
from . import gait
from .clips import (
    CELL_AREA,
    DEVICE_HZ,
    GENERATOR_VERSION,
    MODEL_HZ,
    RecordedClip,
    SyntheticClip,
    as_recorded,
    dataset_seed,
    make_clip,
    make_dataset,
    recorded_frames,
)

__all__ = ["CELL_AREA", "DEVICE_HZ", "GENERATOR_VERSION", "MODEL_HZ", "RecordedClip", "SyntheticClip",
           "recorded_frames", "as_recorded", "dataset_seed", "gait", "make_clip", "make_dataset"]
