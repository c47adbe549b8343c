"""Every input frame gets a pose: an insole that starts late is held backwards, the IMU calibration
window is reconstructed too, and `--calibration 0` takes a recording that starts in motion."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path

from firmware_bridge.errors import BridgeError
from firmware_bridge.frames import FramePipeline, GapFiller, stream_frames
from firmware_bridge.resample import FLAG_INPUT_HELD, Flag
from firmware_bridge.synthetic import make_clip

CLI = [sys.executable, "-m", "s2m_embedded.cli"]


def test_a_side_that_starts_late_is_held_backwards_from_its_first_frame() -> None:
    filler = GapFiller()
    rng = np.random.default_rng(1)
    rows = rng.standard_normal((6, 50)).astype(np.float32)
    missing_left = [Flag.MISSING, Flag.VALID]
    out = []
    for i in range(3):  # the left insole is not there yet: nothing comes out, nothing is lost
        row = rows[i].copy()
        row[:25] = np.nan
        assert filler.push(i / 30, row, missing_left) == []
    for i in range(3, 6):
        out += filler.push(i / 30, rows[i], [Flag.VALID, Flag.VALID])
    assert [round(f.t_s * 30) for f in out] == [0, 1, 2, 3, 4, 5]
    for f in out[:3]:
        np.testing.assert_array_equal(f.features[:25], rows[3][:25])  # the left's first real frame
        assert f.flags & FLAG_INPUT_HELD
    for k, f in enumerate(out[:3]):
        np.testing.assert_array_equal(f.features[25:], rows[k][25:])  # the right side as it was
    assert not any(f.flags & FLAG_INPUT_HELD for f in out[3:])
    assert filler.dropped == 0 and filler.held == 3

    never = GapFiller()
    row = rows[0].copy()
    row[25:] = np.nan
    assert never.push(0.0, row, [Flag.VALID, Flag.MISSING]) == [] and never.flush() == [] and never.dropped == 1


def test_an_export_of_d_seconds_gives_d_times_30_poses(tmp_path: Path) -> None:
    recording = shared_path("recordings", "opengo_walk_fast.txt")  # the left insole starts 0.6 s late
    out = tmp_path / "fast.npz"
    proc = subprocess.run([*CLI, "replay", str(recording), "--quiet", "--steps", "2", "-o", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    with np.load(out) as npz:
        t, flags, joints = npz["t"], npz["flags"], npz["global_joints"]
    assert len(joints) == 302  # 00:10.059 at 30 Hz, the export's own time column from 0.00
    np.testing.assert_allclose(t, np.arange(302) / 30, atol=1e-9)
    assert (flags[:18] & FLAG_INPUT_HELD).all() and not (flags[18:] & FLAG_INPUT_HELD).any()
    assert np.isfinite(joints).all()
    assert "18 frames with a silent insole held" in proc.stderr


def test_the_calibration_window_gets_poses_and_can_be_zero() -> None:
    standing_first = make_clip(duration_s=6.0, seed=2, stand_first_s=1.5)
    frames = stream_frames(standing_first.samples())
    assert len(frames) == 180 and np.isfinite(frames.features).all()  # the first second too
    assert frames.t_s[0] == 0.0

    moving = make_clip(duration_s=6.0, seed=2)  # walks from the first sample
    with pytest.raises(BridgeError, match="--calibration 0"):
        stream_frames(moving.samples())
    frames = stream_frames(moving.samples(), calibration_s=0.0)
    assert len(frames) == 180 and np.isfinite(frames.features).all()
    # with the insole taken as lying flat and the tilt corrected in stance, the world-frame vertical
    # acceleration averages about 0 over the walk (gravity removed)
    vertical = frames.features[:, [17, 42]]
    assert abs(float(vertical[60:].mean())) < 0.15, vertical[60:].mean()

    pipeline = FramePipeline(calibration_s=0.0)
    made = [f for s in moving.samples() for f in pipeline.push(s)] + pipeline.flush()
    np.testing.assert_array_equal(np.stack([f.features for f in made]), frames.features)


def test_calibration_option_is_checked_and_recorded(tmp_path: Path) -> None:
    proc = subprocess.run([*CLI, "replay", "x.txt", "--calibration", "-1"], capture_output=True, text=True,
                          timeout=60, cwd=REPO)
    assert proc.returncode == 2 and "--calibration -1" in proc.stderr and len(proc.stderr.splitlines()) == 1
