"""The paper's accuracy metrics (docs/authors-model.md §5, Table 1), in centimetres.

All four compare predicted and ground-truth global joints [F, 22, 3] (metres, Y up, joint 0 = root):

- MPJPE: mean distance of the 21 non-root joints, each taken relative to its skeleton's root, so a
  drifting root trajectory does not count twice;
- MPJPE_legs: the same over the leg joints 1-8 (hips to toes of both legs);
- MPJVE_legs: mean distance of the leg joints' root-relative velocities, (p[f] - p[f-1]) * fps, cm/s;
- MRPE: mean distance of the root positions. The model's root starts at the origin and its height is
  relative (docs/authors-model.md §1), so both trajectories are first moved to start at their frame 0.

Frames where the ground truth is not finite (mocap dropouts) are left out of every mean (a velocity
needs both of its frames).
"""
from __future__ import annotations

from typing import Dict

import numpy as np

from .errors import S2MError

CM = 100.0  # metres -> centimetres
LEG_JOINTS = slice(0, 8)  # joints 1..8 among the 21 root-relative ones
METRIC_NAMES = ("MPJPE", "MPJPE_legs", "MPJVE_legs", "MRPE")
UNITS = {"MPJPE": "cm", "MPJPE_legs": "cm", "MPJVE_legs": "cm/s", "MRPE": "cm"}


def check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple:
    """Both as float64 [F, 22, 3] of equal length, or S2MError saying which is off."""
    p = np.asarray(pred, np.float64)
    g = np.asarray(gt, np.float64)
    for name, a in (("predicted joints", p), ("ground-truth joints", g)):
        if a.ndim != 3 or a.shape[1:] != (22, 3):
            raise S2MError(f"{name} have shape {list(a.shape)}, [frames, 22, 3] expected")
    if len(p) != len(g):
        raise S2MError(f"predicted joints have {len(p)} frames, ground truth {len(g)}: "
                       "they must cover the same frames")
    if len(p) == 0:
        raise S2MError("no frames to compare")
    return p, g


def root_relative(joints: np.ndarray) -> np.ndarray:
    """[F, 22, 3] global joints -> [F, 21, 3] joints 1..21 minus the root."""
    return joints[:, 1:] - joints[:, :1]


def _mean_distance(a: np.ndarray, b: np.ndarray, frames: np.ndarray) -> float:
    """Mean Euclidean distance over the kept frames and all joints, in cm.  a, b [F, J, 3]."""
    if not frames.any():
        raise S2MError("the ground truth has no finite frame to compare with")
    return float(np.linalg.norm(a[frames] - b[frames], axis=-1).mean() * CM)


def _finite_frames(gt: np.ndarray) -> np.ndarray:
    return np.isfinite(gt).all(axis=(1, 2))  # [F]


def mpjpe(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean per-joint position error of the 21 root-relative joints, cm."""
    p, g = check_pair(pred, gt)
    return _mean_distance(root_relative(p), root_relative(g), _finite_frames(g))


def mpjpe_legs(pred: np.ndarray, gt: np.ndarray) -> float:
    """MPJPE over the leg joints 1-8 (root-relative), cm."""
    p, g = check_pair(pred, gt)
    return _mean_distance(root_relative(p)[:, LEG_JOINTS], root_relative(g)[:, LEG_JOINTS], _finite_frames(g))


def mpjve_legs(pred: np.ndarray, gt: np.ndarray, fps: float = 30.0) -> float:
    """Mean per-joint velocity error of the root-relative leg joints, cm/s."""
    p, g = check_pair(pred, gt)
    if len(p) < 2:
        raise S2MError("velocities need at least 2 frames")
    ok = _finite_frames(g)
    vp = np.diff(root_relative(p)[:, LEG_JOINTS], axis=0) * fps  # [F-1, 8, 3] m/s
    vg = np.diff(root_relative(g)[:, LEG_JOINTS], axis=0) * fps
    return _mean_distance(vp, vg, ok[1:] & ok[:-1])


def mrpe(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean root position error, both trajectories starting at their first finite frame, cm."""
    p, g = check_pair(pred, gt)
    ok = _finite_frames(g)
    if not ok.any():
        raise S2MError("the ground truth has no finite frame to compare with")
    first = int(np.argmax(ok))
    pr = p[:, 0] - p[first, 0]  # [F, 3]
    gr = g[:, 0] - g[first, 0]
    return _mean_distance(pr[:, None], gr[:, None], ok)


def compute_metrics(pred: np.ndarray, gt: np.ndarray, fps: float = 30.0) -> Dict[str, float]:
    """All four metrics: {"MPJPE": cm, "MPJPE_legs": cm, "MPJVE_legs": cm/s, "MRPE": cm}."""
    out = {"MPJPE": mpjpe(pred, gt), "MPJPE_legs": mpjpe_legs(pred, gt), "MRPE": mrpe(pred, gt)}
    out["MPJVE_legs"] = mpjve_legs(pred, gt, fps) if len(gt) >= 2 else float("nan")
    return {k: out[k] for k in METRIC_NAMES}


def format_metrics(metrics: Dict[str, float]) -> str:
    """'MPJPE 7.20 cm · MPJPE_legs 6.50 cm · MPJVE_legs 26.10 cm/s · MRPE 94.00 cm'."""
    return " · ".join(f"{k} {metrics[k]:.2f} {UNITS[k]}" for k in METRIC_NAMES if k in metrics)
