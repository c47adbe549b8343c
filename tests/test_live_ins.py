"""The live INS guide (live_ins.py): the contact stage's root from the strides seen so far, chunk by
chunk as `s2m run` emits them, and end to end through a simulated device."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np
import pytest
from conftest import shared_path

from firmware_bridge import synthetic
from firmware_bridge.opengo import read_opengo
from firmware_bridge.samples import Sample
from s2m_embedded import contact
from s2m_embedded.errors import S2MError
from s2m_embedded.live_ins import LiveIns
from s2m_embedded.sequence import Motion

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
F32 = np.float32


def _short_root(clip: synthetic.SyntheticClip) -> Motion:
    """The truth's legs on a root that covers only 60 % of the way: the network's shuffle on real walks."""
    j = clip.joints.astype(np.float64)
    root = j[:, 0].copy()
    root[:, [0, 2]] = root[0, [0, 2]] + 0.6 * (root[:, [0, 2]] - root[0, [0, 2]])
    root[:, 1] -= 0.95
    joints = j - j[:, :1] + root[:, None]
    return Motion(joints.astype(F32), root.astype(F32), (joints[:, 1:] - joints[:, :1]).astype(F32),
                  np.zeros((len(j), 66), F32))


def _path(joints: np.ndarray) -> float:
    xz = np.asarray(joints, np.float64)[:, 0, [0, 2]]
    return float(np.linalg.norm(np.diff(xz, axis=0), axis=1).sum())


def _live(motion: Motion, insole: np.ndarray, t: np.ndarray, samples: List[Sample], hop: int = 50,
          lead_s: float = 0.05, guide: Optional[LiveIns] = None) -> tuple:
    """The stage fed as `s2m run` feeds it: the first 100 poses, then `hop` at a time, each chunk after
    the samples up to its last frame (and `lead_s` beyond: samples arrive before the window is done)."""
    guide = guide or LiveIns()
    stage = contact.ContactStage(ins=guide.track)
    edges = [0, *range(100, len(motion), hop), len(motion)]
    parts, i = [], 0
    for a, b in zip(edges, edges[1:]):
        while i < len(samples) and samples[i].t_us <= round((t[b - 1] + lead_s) * 1e6):
            guide.add(samples[i])
            i += 1
        guide.extend(a, t[a:b], insole[a:b], motion.root[a:b])
        parts.append(stage.process(motion.frames(a, b), insole[a:b]))
    live = Motion.concat(parts)
    live.info = {"contact": sorted({m.info["contact"] for m in parts})}
    return live, guide


@pytest.fixture(scope="module")
def walk():
    clip = synthetic.make_clip(40.0, 31, stand_first_s=2.0, segments=None)
    return clip, _short_root(clip), list(clip.samples())


def test_the_live_guide_walks_the_way_the_insoles_measured(walk) -> None:
    clip, motion, samples = walk
    live, guide = _live(motion, clip.insole, clip.t, samples)
    alone = contact.apply_contact(motion, clip.insole)
    truth = _path(clip.joints)
    assert _path(alone.global_joints) < 0.75 * truth  # the stage alone keeps the short stride
    assert abs(_path(live.global_joints) - truth) < 0.15 * truth, (_path(live.global_joints), truth)
    assert guide.computations >= 20 and 0.5 < guide.track.weight.mean() <= 1.0
    assert "ins" in live.info["contact"]
    # planted feet stay planted, the guide moves the body between them
    assert contact.skate(live.global_joints, clip.insole) < 2.0
    # the guided root changes its velocity smoothly: no jump in position, none in speed
    step = np.linalg.norm(np.diff(live.root.astype(np.float64)[:, [0, 2]], axis=0), axis=1)
    assert np.abs(np.diff(step)).max() < 0.02


def test_a_small_hop_is_guided_too(walk) -> None:
    """With a hop of 6 frames every chunk lies after the guide's last covered frame: the measured
    speed carries it."""
    clip, motion, samples = walk
    live, guide = _live(motion, clip.insole, clip.t, samples, hop=6)
    truth = _path(clip.joints)
    assert abs(_path(live.global_joints) - truth) < 0.15 * truth, (_path(live.global_joints), truth)
    assert guide.track.weight[100:].mean() > 0.7 and guide.failures == 0


def test_a_chunk_s_rows_depend_on_nothing_after_it(walk) -> None:
    """Samples that arrived later than a chunk's frames (the input runs ahead of the network) change
    none of its rows, and rows once made are never revised."""
    clip, motion, samples = walk
    _, early = _live(motion, clip.insole, clip.t, samples, lead_s=0.0)
    _, late = _live(motion, clip.insole, clip.t, samples, lead_s=1.0)
    np.testing.assert_array_equal(early.track.step, late.track.step)
    np.testing.assert_array_equal(early.track.weight, late.track.weight)


def test_a_clock_gap_starts_the_guide_afresh_and_bad_order_is_refused(walk) -> None:
    clip, motion, samples = walk
    guide = LiveIns()
    for s in samples[:2000]:
        guide.add(s)
    guide.extend(0, clip.t[:300], clip.insole[:300])
    assert len(guide.track.weight) == 300
    with pytest.raises(S2MError, match="frames from 500, 300 expected"):
        guide.extend(500, clip.t[500:550], clip.insole[500:550])
    guide.reset()
    guide.extend(300, clip.t[300:330], clip.insole[300:330])  # nothing held: the network's steps
    assert not guide.track.weight[300:].any()
    with pytest.raises(S2MError, match="window"):
        LiveIns(window_s=2.0)


def test_s2m_run_with_the_live_guide_covers_the_distance_walked(tmp_path: Path) -> None:
    """The shared normal walk from a simulated device through `s2m run` (bundled model, defaults):
    the root path within 15 % of the insoles' own gait report, and much nearer it than `--contact on`."""
    walk = shared_path("recordings", "opengo_walk_normal.txt")
    from firmware_bridge.gait_report import analyse_recording

    distance = analyse_recording(read_opengo(walk)).walking_distance_m
    paths = {}
    for mode in ("ins", "on"):
        sim = subprocess.Popen([*CLI, "simulate", str(walk), "--speed", "2"], stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL, text=True)
        try:
            device = sim.stdout.readline().strip()
            assert device.startswith("/dev/"), device
            out = tmp_path / f"{mode}.npz"
            run = subprocess.run([*CLI, "run", "--port", device, "--contact", mode, "--idle-exit", "2",
                                  "--threads", "1", "-o", str(out)],
                                 capture_output=True, text=True, timeout=180)
        finally:
            sim.kill()
        assert run.returncode == 0, run.stderr
        paths[mode] = _path(np.load(out)["global_joints"])
    assert abs(paths["ins"] - distance) < 0.15 * distance, (paths, distance)
    # and it is the guide that does it: the stage alone (the network's steps) is much further off
    assert abs(paths["ins"] - distance) < 0.5 * abs(paths["on"] - distance), (paths, distance)
