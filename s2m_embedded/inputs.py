"""Recordings -> model frames: what `s2m replay` reads.

A recording is one of
- a Moticon OpenGo text export: IMU-frame acceleration, turned into the world frame by the
  in-the-wild orientation filter (firmware_bridge.imu_frame, `gain`), resampled to 30 Hz, with
  the export's marked events;
- a session recorded by `s2m run --record` (session_file.py; its `.partial` too): the same steps
  with the same settings, so the model sees exactly the frames the live session saw;
- an `.npz` with `insole` [F, 50] (model-ready: dataset units, world-frame acceleration) and
  optionally `joints` [F, 22, 3] ground truth (metres). Our own output `.npz` files qualify
  (their `insole` is the model input).

Frames where an insole was silent are filled as `s2m run` does (firmware_bridge.frames.GapFiller).
A clock gap (no sample of either insole for longer than `max_gap_s`) is skipped, as live: the
frames go on after it, the first one flagged FLAG_INPUT_GAP (firmware_bridge.resample).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from firmware_bridge.features import FEATURES
from firmware_bridge.frames import FrameTable, stream_frames
from firmware_bridge.imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN
from firmware_bridge.opengo import Event, read_opengo
from firmware_bridge.resample import FLAG_INPUT_GAP, MAX_CLOCK_GAP_S

from . import bounded
from .errors import S2MError
from .sequence import FPS
from .session_file import FORMAT_KEY, read_session


@dataclass
class ReplayInput:
    """What a recording gives the model: frames, and ground truth when the file has it."""

    frames: FrameTable
    kind: str  # "opengo", "session" or "npz"
    truth: Optional[np.ndarray] = None  # [F, 22, 3]
    gain: Optional[float] = None
    calibration_s: Optional[float] = None  # the IMU calibration window the frames were made with
    notes: List[str] = field(default_factory=list)
    header: Dict[str, str] = field(default_factory=dict)  # a session recording's header lines
    events: List[Event] = field(default_factory=list)  # an OpenGo export's marked events
    max_gap_s: Optional[float] = None  # the clock gap that ends a segment (recordings of samples)
    # an output .npz's INS guide of the contact stage (outputs.py: ins_step [F, 2], ins_weight [F])
    ins_step: Optional[np.ndarray] = None
    ins_weight: Optional[np.ndarray] = None
    # ... and its feet's (ins_foot_rel [F, 2, 2], ins_foot_height [F, 2], ins_foot_weight [F, 2]), or None
    ins_feet: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None

    @property
    def clock_gaps(self) -> int:
        """Frames that start a segment after a clock gap."""
        return int(np.count_nonzero(self.frames.flags & FLAG_INPUT_GAP))


FOOT_GUIDE = ("ins_foot_rel", "ins_foot_height", "ins_foot_weight")
MAX_NPZ_INPUT_BYTES = 1 << 30  # 1 GiB: about 50 hours of 30 Hz insole frames with their poses


def _is_session_file(path: Path) -> bool:
    with bounded.open_regular(path, 1 << 62, "recording") as f:
        head = f.read(4096).decode("utf-8", "replace")
    return any(line.startswith(f"# {FORMAT_KEY}:") for line in head.splitlines())


def _load_npz(path: Path) -> ReplayInput:
    data = bounded.read_npz(path, MAX_NPZ_INPUT_BYTES, ".npz recording", dtypes="biufU")
    for key in ("insole", "joints", "t", "flags", "ins_step", "ins_weight", *FOOT_GUIDE):
        if key in data and data[key].dtype.kind not in "biuf":
            raise S2MError(f"{path}: '{key}' holds {data[key].dtype} values, numbers expected")
    if "insole" not in data:
        raise S2MError(f"{path}: no 'insole' array; an .npz input needs insole [F, 50] "
                       f"(has: {', '.join(sorted(data)) or 'nothing'})")
    insole = np.asarray(data["insole"], np.float32)
    if insole.ndim != 2 or insole.shape[1] != FEATURES:
        raise S2MError(f"{path}: 'insole' has shape {list(insole.shape)}, [frames, 50] expected")
    F = len(insole)
    truth = None
    if "joints" in data:
        truth = np.asarray(data["joints"], np.float32)
        if truth.shape != (F, 22, 3):
            raise S2MError(f"{path}: 'joints' has shape {list(truth.shape)}, [{F}, 22, 3] expected "
                           "(one pose per insole frame)")
    t = np.asarray(data["t"], np.float64) if "t" in data and data["t"].shape == (F,) else np.arange(F) / FPS
    flags = np.asarray(data["flags"], np.uint32) if "flags" in data and data["flags"].shape == (F,) \
        else np.zeros(F, np.uint32)
    result = ReplayInput(FrameTable(t, insole, flags), "npz", truth)
    if "ins_step" in data or "ins_weight" in data:
        step = np.asarray(data.get("ins_step", np.zeros(0)), np.float64)
        weight = np.asarray(data.get("ins_weight", np.zeros(0)), np.float64)
        if step.shape != (F, 2) or weight.shape != (F,):
            raise S2MError(f"{path}: 'ins_step' {list(step.shape)} and 'ins_weight' {list(weight.shape)}: "
                           f"[{F}, 2] and [{F}] expected together (or neither)")
        if not (np.isfinite(step).all() and np.isfinite(weight).all() and weight.min(initial=0) >= 0
                and weight.max(initial=0) <= 1 and np.abs(step).max(initial=0) <= 1.0):
            raise S2MError(f"{path}: 'ins_step' must be finite metres per frame (at most 1) and 'ins_weight' "
                           "within 0..1")
        result.ins_step, result.ins_weight = step, weight
    if any(k in data for k in FOOT_GUIDE):
        rel, height, weight = (np.asarray(data.get(k, np.zeros(0)), np.float64) for k in FOOT_GUIDE)
        if rel.shape != (F, 2, 2) or height.shape != (F, 2) or weight.shape != (F, 2) or result.ins_step is None:
            raise S2MError(f"{path}: {', '.join(FOOT_GUIDE)} {list(rel.shape)}, {list(height.shape)}, "
                           f"{list(weight.shape)}: [{F}, 2, 2], [{F}, 2] and [{F}, 2] expected together, with "
                           "ins_step and ins_weight (or none of them)")
        if not (np.isfinite(rel).all() and np.isfinite(height).all() and np.isfinite(weight).all()
                and np.abs(rel).max(initial=0) <= 5.0 and height.min(initial=0) >= 0 and height.max(initial=0) <= 1
                and weight.min(initial=0) >= 0 and weight.max(initial=0) <= 1):
            raise S2MError(f"{path}: 'ins_foot_rel' must be finite metres (at most 5), 'ins_foot_height' "
                           "0..1 m and 'ins_foot_weight' within 0..1")
        result.ins_feet = (rel, height, weight)
    return result


def load_input(path: Path, gain: Optional[float] = None, calibration_s: Optional[float] = None,
               max_gap_s: Optional[float] = None) -> ReplayInput:
    """Read RECORDING (module docstring) into model frames."""
    if not path.exists():
        raise S2MError(f"{path}: no such recording")
    if not path.is_file():
        raise S2MError(f"{path}: not a regular file (a folder, FIFO or device): give a recording file")
    if path.suffix.lower() == ".npz":
        return _load_npz(path)
    if _is_session_file(path):
        session = read_session(path)
        g = session.gain if gain is None else gain
        c = session.calibration_s if calibration_s is None else calibration_s
        m = session.max_gap_s if max_gap_s is None else max_gap_s
        result = ReplayInput(stream_frames(session.samples, g, c, m), "session", gain=g, header=session.meta,
                             calibration_s=c, max_gap_s=m)
        _note_gaps(result)
        if not session.complete:
            result.notes.append("partial recording: the session did not end cleanly; replaying what was saved")
        return result
    g = DEFAULT_GAIN if gain is None else gain
    # trim=False: rows before the second insole's first sample are kept (the export's time column
    # starts there), so that every frame of the export gets a pose (GapFiller holds that insole back)
    recording = read_opengo(path, trim=False)
    # streamed: the file's rows pass through once, only the 30 Hz frames are kept
    c = DEFAULT_CALIBRATION_S if calibration_s is None else calibration_s
    m = MAX_CLOCK_GAP_S if max_gap_s is None else max_gap_s
    result = ReplayInput(stream_frames(recording.samples(), g, c, m), "opengo", gain=g, events=recording.events,
                         calibration_s=c, max_gap_s=m)
    _note_gaps(result)
    if recording.events_omitted:
        result.notes.append(f"{recording.events_omitted} marked events past the first {len(recording.events)} "
                            "were left out of the outputs")
    return result


def _note_gaps(result: ReplayInput) -> None:
    n = result.clock_gaps
    if n:
        result.notes.append(f"{n} clock gap{'s' if n > 1 else ''} of over {result.max_gap_s:g} s without samples "
                            "skipped: the frames go on after each, the first flagged (bit 9)")
