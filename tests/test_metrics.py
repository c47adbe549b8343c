"""The paper's metrics (docs/authors-model.md §5) on poses whose errors are known by construction."""
from __future__ import annotations

import numpy as np
import pytest

from s2m_embedded import S2MError
from s2m_embedded.metrics import compute_metrics, format_metrics, mpjpe, mpjpe_legs, mpjve_legs, mrpe


def walk(frames: int = 40, seed: int = 0) -> np.ndarray:
    """Plausible global joints [F, 22, 3]: a root moving forward, joints jittering around it."""
    rng = np.random.default_rng(seed)
    root = np.stack([np.linspace(0, 2, frames), np.full(frames, 0.9), np.zeros(frames)], axis=1)
    rel = rng.normal(0, 0.3, (1, 21, 3)) + rng.normal(0, 0.02, (frames, 21, 3))
    return np.concatenate([root[:, None], root[:, None] + rel], axis=1).astype(np.float32)


def test_identical_poses_score_zero() -> None:
    gt = walk()
    m = compute_metrics(gt, gt)
    assert m == {"MPJPE": 0.0, "MPJPE_legs": 0.0, "MPJVE_legs": 0.0, "MRPE": 0.0}


def test_a_rigid_translation_costs_nothing_but_a_drift_costs_mrpe() -> None:
    gt = walk()
    assert compute_metrics(gt + np.float32([5.0, -0.9, 3.0]), gt)["MRPE"] == pytest.approx(0, abs=1e-4)
    drift = gt.copy()
    k = np.arange(len(gt), dtype=np.float64)
    drift += (0.01 * k)[:, None, None] * np.array([1.0, 0.0, 0.0])  # 1 cm more per frame, every joint
    m = compute_metrics(drift, gt)
    assert m["MRPE"] == pytest.approx(k.mean(), rel=1e-4)  # cm
    assert m["MPJPE"] == pytest.approx(0, abs=1e-4)  # root-relative: the drift does not count there


def test_one_leg_joint_off_by_10_cm() -> None:
    gt = walk()
    pred = gt.copy()
    pred[:, 3, 2] += 0.10  # LeftFoot, 10 cm along z, every frame
    assert mpjpe(pred, gt) == pytest.approx(10 / 21, rel=1e-4)
    assert mpjpe_legs(pred, gt) == pytest.approx(10 / 8, rel=1e-4)
    assert mpjve_legs(pred, gt) == pytest.approx(0, abs=1e-3)
    assert mrpe(pred, gt) == 0.0


def test_velocity_error_of_an_alternating_offset() -> None:
    gt = walk(frames=11)
    pred = gt.copy()
    pred[1::2, 7, 0] += 0.01  # RightFoot 1 cm off on odd frames: every velocity is off by 1 cm x 30
    assert mpjve_legs(pred, gt, fps=30.0) == pytest.approx(30.0 / 8, rel=1e-3)  # cm/s, 1 of 8 leg joints
    assert mpjve_legs(pred, gt, fps=60.0) == pytest.approx(60.0 / 8, rel=1e-3)


def test_metrics_match_a_direct_loop_on_random_poses() -> None:
    gt, pred = walk(seed=1), walk(seed=2)
    rel_p = [[pred[f, j] - pred[f, 0] for j in range(1, 22)] for f in range(len(gt))]
    rel_g = [[gt[f, j] - gt[f, 0] for j in range(1, 22)] for f in range(len(gt))]
    dist = [[float(np.linalg.norm(np.float64(a) - b)) for a, b in zip(pf, gf)] for pf, gf in zip(rel_p, rel_g)]
    assert mpjpe(pred, gt) == pytest.approx(100 * np.mean(dist), rel=1e-5)
    assert mpjpe_legs(pred, gt) == pytest.approx(100 * np.mean([d[:8] for d in dist]), rel=1e-5)
    step_p = [[np.float64(rel_p[f][j]) - rel_p[f - 1][j] for j in range(8)] for f in range(1, len(gt))]
    step_g = [[np.float64(rel_g[f][j]) - rel_g[f - 1][j] for j in range(8)] for f in range(1, len(gt))]
    vel = [np.linalg.norm(30 * (a - b)) for pf, gf in zip(step_p, step_g) for a, b in zip(pf, gf)]
    assert mpjve_legs(pred, gt) == pytest.approx(100 * np.mean(vel), rel=1e-5)
    root = [np.linalg.norm((np.float64(pred[f, 0]) - pred[0, 0]) - (np.float64(gt[f, 0]) - gt[0, 0]))
            for f in range(len(gt))]
    assert mrpe(pred, gt) == pytest.approx(100 * np.mean(root), rel=1e-5)


def test_frames_without_ground_truth_are_left_out() -> None:
    gt = walk()
    pred = gt.copy()
    pred[:, 1, 0] += 0.21  # LeftUpLeg 21 cm off: MPJPE 1 cm
    holey = gt.copy()
    holey[5] = np.nan  # a mocap dropout
    assert mpjpe(pred, holey) == pytest.approx(1.0, rel=1e-4)
    assert np.isfinite(list(compute_metrics(pred, holey).values())).all()


def test_mismatched_inputs_are_one_line_errors() -> None:
    gt = walk()
    with pytest.raises(S2MError, match=r"40 frames, ground truth 39"):
        mpjpe(gt, gt[1:])
    with pytest.raises(S2MError, match=r"\[frames, 22, 3\]"):
        mpjpe(gt[:, :21], gt[:, :21])
    with pytest.raises(S2MError, match="no finite frame"):
        mpjpe(gt, np.full_like(gt, np.nan))


def test_format_names_units() -> None:
    text = format_metrics({"MPJPE": 7.2, "MPJPE_legs": 6.5, "MPJVE_legs": 26.1, "MRPE": 94.0})
    assert text == "MPJPE 7.20 cm · MPJPE_legs 6.50 cm · MPJVE_legs 26.10 cm/s · MRPE 94.00 cm"
