"""The insoles' own gait report for a recording, and the reconstruction's root path beside it.

Shared by `s2m gait` and `s2m replay`: device-rate samples are read from OpenGo exports and
session files (an `.npz` of 30 Hz frames has none), then analysed by firmware_bridge.gait_report.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from firmware_bridge.errors import BridgeError
from firmware_bridge.gait_report import GaitReport, InsoleSeries, analyse, series_from_recording
from firmware_bridge.opengo import read_opengo

from .errors import S2MError
from .session_file import FORMAT_KEY, read_session_table


def _is_session_file(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096).decode("utf-8", "replace")
    return any(line.startswith(f"# {FORMAT_KEY}:") for line in head.splitlines())


def load_series(path: Path) -> Dict[str, InsoleSeries]:
    """Both sides' device-rate samples of an OpenGo export or a session file."""
    if not path.is_file():
        raise S2MError(f"{path}: no such recording")
    if _is_session_file(path):
        return series_from_recording(read_session_table(path)[0])
    return series_from_recording(read_opengo(path, fill="keep", trim=False))


def root_path_m(root: np.ndarray) -> float:
    """The length of the root's path on the floor (x, z), metres."""
    floor = np.asarray(root, np.float64).reshape(-1, 3)[:, [0, 2]]
    return float(np.linalg.norm(np.diff(floor, axis=0), axis=1).sum())


def gait_report_of(path: Path, kind: str) -> Tuple[Optional[GaitReport], str]:
    """(the insoles' own gait report of a recording, "") or (None, why not): it needs device-rate
    samples, which OpenGo exports and session files have."""
    if kind not in ("opengo", "session"):
        return None, "an .npz has no device-rate samples for the insoles' own distance"
    try:
        return analyse(load_series(path)), ""
    except (BridgeError, S2MError) as e:
        return None, f"insoles' distance not measured ({e})"


def insoles_distance(path: Path, kind: str) -> Tuple[Optional[float], Optional[int], str]:
    """(walking distance m, steps, "") of the insoles' own gait report of a recording, or (None,
    None, why not) (`gait_report_of`)."""
    report, note = gait_report_of(path, kind)
    if report is None:
        return None, None, note
    return float(report.walking_distance_m), len(report.steps), ""


def distance_line(root_path: float, distance: Optional[float], steps: Optional[int], note: str) -> str:
    """`s2m replay`'s comparison: the reconstruction's root path on the floor beside the distance
    the insoles' own gait report measures (`insoles_distance`)."""
    if distance is None:
        return f"root path {root_path:.2f} m ({note})" if note.startswith("an .npz") else \
            f"root path {root_path:.2f} m; {note}"
    return f"root path {root_path:.2f} m; insoles (s2m gait): {distance:.2f} m walked in {steps} steps"
