"""One world frame in every output: a standing pose's feet on y = 0 in npz, jsonl, bvh, the ring and demo.npz."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from firmware_bridge import synthetic
from s2m_embedded.bvh import read_bvh
from s2m_embedded.floor import FloorPlacement, sole_heights
from s2m_embedded.sequence import Motion

TOLERANCE_M = 0.02  # where a standing pose's feet are: the median frame's lowest sole
JITTER_M = 0.035  # any single frame: the demo model's standing poses jitter by about +-2 cm

READER = textwrap.dedent("""
    import sys, numpy as np
    from s2m_embedded.ring import PoseReader
    reader = PoseReader(sys.argv[1], start="oldest", wait=60.0)
    joints = []
    while not reader.eof:
        batch = reader.read_batch()
        joints.append(batch.joints)
        if not len(batch.seq):
            reader.wait(0.5)
    np.save(sys.argv[2], np.concatenate(joints))
""")


def s2m(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO)


def assert_on_floor(joints: np.ndarray, what: str, slack: float = 0.0) -> None:
    soles = sole_heights(joints)
    assert np.isfinite(soles).all(), what
    typical, worst = float(np.median(soles)), float(np.abs(soles).max())
    assert abs(typical) <= TOLERANCE_M, f"{what}: the standing feet are {typical * 100:.1f} cm from y = 0"
    assert worst <= JITTER_M + slack, f"{what}: a frame's feet are {worst * 100:.1f} cm from y = 0"


def leg_length_spread(joints: np.ndarray) -> float:
    """Largest change (m) of a leg's hip-knee-ankle length from its median over the frames: a BVH
    keeps its template's bone lengths, so a frame whose legs the model made shorter or longer
    stands that much higher or lower there."""
    j = joints.astype(np.float64)
    out = 0.0
    for hip, knee, ankle in ((1, 2, 3), (5, 6, 7)):
        length = np.linalg.norm(j[:, knee] - j[:, hip], axis=-1) + np.linalg.norm(j[:, ankle] - j[:, knee], axis=-1)
        out = max(out, float(np.abs(length - np.median(length)).max()))
    return out


def test_placement_lifts_raw_poses_by_one_constant() -> None:
    rng = np.random.default_rng(0)
    joints = rng.standard_normal((120, 22, 3)).astype(np.float32) * 0.01
    joints[:, :, 1] -= 0.9  # the model's frame: hips near 0, feet far below
    raw = Motion(joints, joints[:, 0].copy(), joints[:, 1:] - joints[:, :1], np.zeros((120, 66), np.float32))
    placement = FloorPlacement()
    first, rest = placement.place(raw_slice(raw, 0, 100)), placement.place(raw_slice(raw, 100, 120))
    lift = first.global_joints - raw.global_joints[:100]
    assert np.allclose(lift[..., [0, 2]], 0) and np.allclose(lift[..., 1], placement.offset)
    assert np.allclose(rest.global_joints - raw.global_joints[100:], lift[0, 0])  # later parts: the same lift
    assert np.allclose(np.median(sole_heights(first.global_joints)), 0, atol=1e-6)
    np.testing.assert_array_equal(first.relative_joints, raw.relative_joints[:100])
    assert raw.global_joints[0, 0, 1] < -0.8  # the model's own arrays are untouched
    raw.contact = np.ones((120, 4), np.uint8)
    assert FloorPlacement().place(raw).contact is raw.contact  # other fields travel with the poses


def raw_slice(m: Motion, a: int, b: int) -> Motion:
    return Motion(m.global_joints[a:b], m.root[a:b], m.relative_joints[a:b], m.poses_normalized[a:b], start=a)


@pytest.fixture(scope="module")
def standing(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 s of a synthetic person standing still: model-ready insole frames and the ground truth."""
    clip = synthetic.make_clip(segments=[("stand", 8.0)], seed=4)
    path = tmp_path_factory.mktemp("standing") / "standing.npz"
    np.savez(path, insole=clip.insole, joints=clip.joints)
    assert_on_floor(clip.joints, "synthetic ground truth")
    return path


def test_every_replay_output_stands_on_the_floor(standing: Path, tmp_path: Path) -> None:
    name = f"s2m_test_floor_{os.getpid()}"
    outs = [tmp_path / f"stand.{k}" for k in ("npz", "jsonl", "bvh")]
    reader = subprocess.Popen([sys.executable, "-c", READER, name, str(tmp_path / "ring.npy")], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        proc = s2m("replay", standing, "--quiet", "--ring", name, "--pace", "8", *[a for o in outs for a in ("-o", o)])
        _, err = reader.communicate(timeout=60)
    finally:
        reader.kill()
    assert proc.returncode == 0, proc.stderr
    assert reader.returncode == 0, err
    with np.load(outs[0]) as npz:
        joints, root = npz["global_joints"], npz["root"]
    assert joints.shape == (240, 22, 3)
    np.testing.assert_array_equal(root, joints[:, 0])
    assert_on_floor(joints, ".npz")
    jsonl = np.array([json.loads(line)["joints"] for line in outs[1].read_text().splitlines()])
    np.testing.assert_allclose(jsonl, joints, atol=1e-6)
    assert_on_floor(jsonl, ".jsonl")
    slack = leg_length_spread(joints)
    assert slack < 0.03, f"the model's standing legs change length by {slack * 100:.1f} cm"
    assert_on_floor(read_bvh(outs[2])[1], ".bvh", slack=slack)
    ring = np.load(tmp_path / "ring.npy")
    np.testing.assert_array_equal(ring, joints)
    assert_on_floor(ring, "ring")
    # the hips stand about a metre up, not at the origin's height
    assert 0.7 < float(np.median(joints[:, 0, 1])) < 1.2


def test_demo_npz_holds_prediction_and_truth_in_one_frame(tmp_path: Path) -> None:
    proc = s2m("demo", "--seconds", "6", "-o", tmp_path / "demo")
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "demo" / "demo.npz") as npz:
        pred, truth = npz["global_joints"], npz["joints"]
    first = slice(0, 100)
    for joints, what in ((pred, "prediction"), (truth, "ground truth")):
        soles = sole_heights(joints[first])
        assert abs(float(np.median(soles))) <= TOLERANCE_M, (what, np.median(soles))
    # both start at the origin horizontally (one frame's step from it), hips at standing height
    np.testing.assert_allclose(pred[0, 0, [0, 2]], 0, atol=0.1)
    np.testing.assert_allclose(truth[0, 0, [0, 2]], 0, atol=0.1)
    assert abs(float(pred[0, 0, 1] - truth[0, 0, 1])) < 0.1
