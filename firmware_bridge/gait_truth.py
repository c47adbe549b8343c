"""A gait report against the ground truth of a synthetic clip (tests and benchmarks/gait_report.py).

Truth, from the clip's own motion (not from its sensor readings):
- events: `contact_100` (foot geometrically on the floor) changing between two 100 Hz samples;
  the event is placed halfway between them, so the truth itself is exact to +-5 ms;
- strides: the floor displacement of the insole IMU between the middles of consecutive true
  stances (where the foot is flat), `imu_pos_100`;
- distance: per foot the sum of those, averaged over both feet.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List

import numpy as np

from .features import SIDES
from .gait_report import GaitReport

MATCH_S = 0.1


@dataclass
class TruthErrors:
    event_errors_ms: Dict[str, np.ndarray]  # "IC" / "TO" -> signed errors (detected - true), ms
    missed_events: int  # true events with no detection within MATCH_S
    extra_events: int  # detections with no true event within MATCH_S
    stride_errors_pct: np.ndarray  # signed relative stride length errors, %
    distance_true_m: float
    distance_m: float

    @property
    def distance_error_pct(self) -> float:
        return 100.0 * (self.distance_m - self.distance_true_m) / self.distance_true_m

    @property
    def event_median_abs_ms(self) -> float:
        allerr = np.concatenate(list(self.event_errors_ms.values()))
        return float(np.median(np.abs(allerr))) if len(allerr) else float("nan")


def true_events(t: np.ndarray, contact: np.ndarray) -> Dict[str, np.ndarray]:
    """contact [n] bool -> {"IC": times, "TO": times} halfway between the samples around each change."""
    half = 0.5 * (t[1:] + t[:-1])
    return {"IC": half[~contact[:-1] & contact[1:]], "TO": half[contact[:-1] & ~contact[1:]]}


def _stance_mids(contact: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate([[0], contact.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return (starts + ends - 1) // 2


def compare(report: GaitReport, t: np.ndarray, contact: np.ndarray, imu_pos: np.ndarray) -> TruthErrors:
    """Errors of `report` against a clip's truth: t [n] s, contact [n, 2], imu_pos [n, 2, 3] m."""
    errors: Dict[str, List[float]] = {"IC": [], "TO": []}
    missed = extra = 0
    stride_err: List[float] = []
    dist_true, dist = [], []
    for f, side in enumerate(SIDES):
        foot = report.events.feet[side]
        truth = true_events(t, contact[:, f])
        detected = {"IC": foot.initial_contact_s, "TO": foot.toe_off_s}
        for kind in ("IC", "TO"):
            tr, det = truth[kind], detected[kind]
            if len(tr) and len(det):
                gap = det[None, :] - tr[:, None]
                nearest = gap[np.arange(len(tr)), np.argmin(np.abs(gap), axis=1)]
                ok = np.abs(nearest) <= MATCH_S
                errors[kind] += list(1000.0 * nearest[ok])
                missed += int((~ok).sum())
                extra += int((np.min(np.abs(gap), axis=0) > MATCH_S).sum())
            else:
                missed += len(tr)
                extra += len(det)
        mids = _stance_mids(contact[:, f])
        true_len = np.hypot(*np.diff(imu_pos[mids, f][:, [0, 2]].astype(np.float64), axis=0).T)
        true_ic = t[mids[1:]]  # one true stride per true stance after the first
        dist_true.append(float(true_len.sum()))
        dist.append(report.foot_distance_m[side])
        for step in report.steps:
            if step.side != side or step.stride_length_m is None:
                continue
            # the true stride whose landing stance contains this contact
            k = int(np.searchsorted(true_ic, step.initial_contact_s))
            if k < len(true_len) and true_len[k] > 0.2:
                stride_err.append(100.0 * (step.stride_length_m - true_len[k]) / true_len[k])
    return TruthErrors({k: np.asarray(v) for k, v in errors.items()}, missed, extra, np.asarray(stride_err),
                       float(np.mean(dist_true)), float(np.mean(dist)))
