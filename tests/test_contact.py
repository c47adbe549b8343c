"""The contact stage: IK geometry, planted feet, easing, causal = offline, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_bridge import synthetic
from s2m_embedded import contact
from s2m_embedded.errors import S2MError
from s2m_embedded.sequence import Motion

F32 = np.float32


def _motion(joints: np.ndarray, start: int = 0) -> Motion:
    j = np.asarray(joints, F32)
    root = j[:, 0].copy()
    return Motion(j.copy(), root, (j[:, 1:] - j[:, :1]).copy(), np.zeros((len(j), 66), F32), start=start)


@pytest.fixture(scope="module")
def walk():
    """A synthetic walk whose root the 'model' got wrong: a tenth too short, drifting
    sideways and sinking, like a displacement predictor that under-reads the stride. The legs are
    the true ones, so a stage that plants the feet has everything it needs to be exact."""
    clip = synthetic.make_clip(10.0, 7, segments=[("walk", 10.0)])
    truth = clip.joints.astype(np.float64)
    t = np.arange(len(truth)) / 30.0
    root = truth[:, 0].copy()
    root[:, [0, 2]] = root[0, [0, 2]] + 0.9 * (root[:, [0, 2]] - root[0, [0, 2]])
    root[:, 0] += 0.03 * t
    root[:, 1] -= 0.94 + 0.01 * t  # hips near y = 0 like the network's output, slowly sinking
    joints = truth - truth[:, :1] + root[:, None]
    return clip, truth, _motion(joints)


def test_ik_keeps_bone_lengths_and_knee_plane():
    rng = np.random.default_rng(3)
    n = 500
    hip = rng.normal(0, 0.1, (n, 3))
    knee = hip + rng.normal(0, 1, (n, 3)) * 0.1 + [0, -0.4, 0.05]
    ankle = knee + rng.normal(0, 1, (n, 3)) * 0.1 + [0, -0.4, -0.05]
    target = ankle + rng.normal(0, 0.08, (n, 3))
    forward = np.tile([0.0, 0.0, 1.0], (n, 1))
    new_knee, new_ankle = contact.two_bone_ik(hip, knee, ankle, target, forward)
    l1, l2 = np.linalg.norm(knee - hip, axis=1), np.linalg.norm(ankle - knee, axis=1)
    np.testing.assert_allclose(np.linalg.norm(new_knee - hip, axis=1), l1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(new_ankle - new_knee, axis=1), l2, atol=1e-12)
    reach = np.linalg.norm(target - hip, axis=1)
    ok = (reach < l1 + l2 - 1e-3) & (reach > np.abs(l1 - l2) + 1e-3)
    assert ok.sum() > 200
    np.testing.assert_allclose(new_ankle[ok], target[ok], atol=1e-9)
    # the knee keeps its hinge: a target in the plane of the leg keeps the knee in that plane, on
    # the side it was bent to
    axis0 = ankle - hip
    bend0 = knee - hip
    normal = np.cross(axis0, bend0)
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    a, b = rng.uniform(0.7, 1.0, n), rng.uniform(-0.2, 0.2, n)
    in_plane = hip + a[:, None] * axis0 + b[:, None] * bend0
    k3, a3 = contact.two_bone_ik(hip, knee, ankle, in_plane, forward)
    assert np.abs(np.sum((k3 - hip) * normal, 1)).max() < 1e-9
    assert np.abs(np.sum((a3 - hip) * normal, 1)).max() < 1e-9
    assert np.all(np.sum(np.cross(a3 - hip, k3 - hip) * normal, 1) > 0)  # the same way round
    # out of reach: the leg straightens towards the target and keeps its lengths
    far = hip + (target - hip) * 10
    k2, a2 = contact.two_bone_ik(hip, knee, ankle, far, forward)
    np.testing.assert_allclose(np.linalg.norm(a2 - k2, axis=1), l2, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(a2 - hip, axis=1), l1 + l2, atol=1e-5)


def test_planted_feet_stay_put_and_root_follows(walk):
    clip, truth, motion = walk
    out = contact.apply_contact(motion, clip.insole)
    raw_skate = contact.skate(motion.global_joints, clip.insole)
    skate = contact.skate(out.global_joints, clip.insole)
    assert raw_skate > 5.0, raw_skate  # the wrong root makes the feet slide
    assert skate < 1.5, (raw_skate, skate)
    # feet on the floor y = 0: the loaded ankles stand at the template-sized clearance
    stance = contact.stance_mask(clip.insole)
    ankle_y = np.concatenate([out.global_joints[stance[:, k], a, 1] for k, a in ((0, 3), (1, 7))])
    true_y = np.concatenate([truth[stance[:, k], a, 1] for k, a in ((0, 3), (1, 7))])
    assert abs(np.median(ankle_y) - np.median(true_y)) < 0.01
    assert np.min(out.global_joints[:, [3, 4, 7, 8], 1]) > 0.0  # no joint of a foot through the floor
    # the bone lengths are the Motion's own
    assert contact.bone_length_error(motion.global_joints, out.global_joints) < 1e-5
    # contact state: the heel and toe groups are told apart and mostly agree with the truth
    assert out.contact.shape == (len(truth), 4) and out.contact.dtype == np.uint8
    heel_only = (out.contact[:, 0] == 1) & (out.contact[:, 1] == 0)
    toe_only = (out.contact[:, 0] == 0) & (out.contact[:, 1] == 1)
    assert heel_only.any() and toe_only.any()
    down = clip.contact_100[clip.frame_to_sample]  # [F, 2] the generator's own contact
    loaded = out.contact.reshape(-1, 2, 2).max(axis=2).astype(bool)
    assert (loaded == down).mean() > 0.85
    assert out.lock.shape == (len(truth), 2) and 0.0 <= out.lock.min() and out.lock.max() <= 1.0


def test_root_follows_the_feet_alone(walk):
    """Trusting the feet alone, the root walks the true path whatever the model's root said."""
    clip, truth, motion = walk
    params = contact.ContactParams(root_trust=0.0, root_hold=0.0)
    out = contact.apply_contact(motion, clip.insole, params=params)
    assert contact.skate(out.global_joints, clip.insole) < 1.5

    def path(j: np.ndarray) -> np.ndarray:
        return np.asarray(j[:, 0, [0, 2]] - j[0, 0, [0, 2]], np.float64)

    raw_err = np.linalg.norm(path(motion.global_joints) - path(truth), axis=1).mean()
    err = np.linalg.norm(path(out.global_joints) - path(truth), axis=1).mean()
    assert err < 0.2 and err < raw_err / 2, (raw_err, err)


def test_no_pop_at_lock_transitions(walk):
    clip, truth, motion = walk
    out = contact.apply_contact(motion, clip.insole)
    jump = contact.transition_jump(out.global_joints, clip.insole)
    truth_jump = contact.transition_jump(truth, clip.insole)
    assert jump <= truth_jump * 1.05 + 0.5, (jump, truth_jump)
    # the hips never jump either: the root's step stays near the truth's at every frame
    step = np.linalg.norm(np.diff(out.root.astype(np.float64), axis=0), axis=1)
    assert step.max() < np.linalg.norm(np.diff(truth[:, 0], axis=0), axis=1).max() + 0.02


def test_eased_lock_has_no_pop_even_when_the_model_foot_hovers():
    """A foot the model holds 6 cm above the floor and moving when the pressure says it landed: the
    lock pulls it down and stops it over ease_frames, never in one frame; when it lifts, it is free at
    once and leaves from where it stood."""
    clip = synthetic.make_clip(6.0, 11, segments=[("walk", 6.0)])
    j = clip.joints.astype(np.float64).copy()
    drift = np.zeros_like(j)
    drift[:, [3, 4], 1] += 0.06  # the left foot hovers
    drift[:, [3, 4], 2] += 0.04 * np.sin(np.arange(len(j)) / 3.0)[:, None]  # and wobbles
    motion = _motion(j + drift)
    params = contact.ContactParams(ease_frames=4)
    out = contact.apply_contact(motion, clip.insole, params=params)
    lock = out.lock[:, 0].astype(np.float64)
    assert np.diff(lock).max() <= 0.85  # smoothstep in over 4 frames: at most 0.84 a frame
    assert np.diff(lock).min() == -1.0  # released at once
    rel = out.relative_joints.astype(np.float64)
    raw = motion.relative_joints.astype(np.float64)
    moved = np.linalg.norm(rel[:, 2] - raw[:, 2], axis=1)  # left ankle, root-relative
    assert np.abs(np.diff(moved)).max() < 0.05  # never more than a fraction of the 7 cm offset per frame


def test_causal_chunks_equal_offline(walk):
    clip, truth, motion = walk
    loads = contact.foot_loads(clip.insole)
    ref = np.percentile(loads[:, :, 2], 95, axis=0)
    whole = contact.ContactStage(reference=ref, floor=-0.9, scale=1.0).process(motion, clip.insole)
    stage = contact.ContactStage(reference=ref, floor=-0.9, scale=1.0)
    rng = np.random.default_rng(0)
    parts, start = [], 0
    while start < len(motion):
        n = int(rng.integers(1, 60))
        sl = slice(start, min(start + n, len(motion)))
        chunk = Motion(motion.global_joints[sl], motion.root[sl], motion.relative_joints[sl],
                       motion.poses_normalized[sl], start=start)
        parts.append(stage.process(chunk, clip.insole[sl]))
        start = sl.stop
    live = Motion.concat(parts)
    np.testing.assert_array_equal(live.global_joints, whole.global_joints)
    np.testing.assert_array_equal(live.contact, whole.contact)
    np.testing.assert_array_equal(live.lock, whole.lock)
    # the live defaults (reference forces from what it has seen, floor from the first chunk) settle
    # on the offline result once a few strides are in
    adaptive = contact.ContactStage()
    parts = []
    for s in range(0, len(motion), 50):
        sl = slice(s, min(s + 50, len(motion)))
        chunk = Motion(motion.global_joints[sl], motion.root[sl], motion.relative_joints[sl],
                       motion.poses_normalized[sl], start=s)
        parts.append(adaptive.process(chunk, clip.insole[sl]))
    live = Motion.concat(parts)
    offline = contact.apply_contact(motion, clip.insole)
    assert (live.contact[150:] == offline.contact[150:]).mean() > 0.97
    assert contact.skate(live.global_joints, clip.insole) < 1.5


def test_device_rate_loads_match_frames(walk):
    clip, _, motion = walk
    loads = contact.device_rate_loads(clip.insole_100, clip.frame_to_sample, 100 / 30)
    assert loads.shape == (len(motion), 2, 3)
    frame_loads = contact.foot_loads(clip.insole)
    # the same forces, smoothed over each frame's three or four samples
    assert np.corrcoef(loads[:, 0, 2], frame_loads[:, 0, 2])[0, 1] > 0.97
    out = contact.apply_contact(motion, clip.insole, loads=loads)
    assert contact.skate(out.global_joints, clip.insole) < 1.5


def test_bad_input_is_refused(walk):
    clip, _, motion = walk
    with pytest.raises(S2MError, match=r"\[50\]|50\]"):
        contact.apply_contact(motion, clip.insole[:, :40])
    with pytest.raises(S2MError, match="insole frames"):
        contact.ContactStage().process(motion, clip.insole[:-1])
    stage = contact.ContactStage()
    first = Motion(motion.global_joints[:50], motion.root[:50], motion.relative_joints[:50],
                   motion.poses_normalized[:50])
    stage.process(first, clip.insole[:50])
    gap = Motion(motion.global_joints[60:90], motion.root[60:90], motion.relative_joints[60:90],
                 motion.poses_normalized[60:90], start=60)
    with pytest.raises(S2MError, match="frame 50 expected"):
        stage.process(gap, clip.insole[60:90])
    with pytest.raises(S2MError, match="ease_frames"):
        contact.ContactStage(contact.ContactParams(ease_frames=0))
    with pytest.raises(S2MError, match="swing_blend_frames"):
        contact.ContactStage(contact.ContactParams(swing_blend_frames=0))


def _s2m(args: list, cwd, timeout: float = 180):
    import subprocess
    import sys

    from conftest import REPO

    env = dict(__import__("os").environ)
    env["PYTHONPATH"] = str(REPO) + (":" + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_contact_flag_end_to_end(tmp_path):
    """`s2m replay` with the default stage writes the contact state (npz arrays, jsonl fields, flag
    bits) and prints skate / agreement; `--contact off` writes the network's raw output."""
    import json

    from s2m_embedded.outputs import FLAG_CONTACT_SHIFT, FLAG_LOCK_SHIFT

    clip = synthetic.make_clip(5.0, 21, segments=[("walk", 5.0)])
    src = tmp_path / "walk.npz"
    np.savez(src, insole=clip.insole, joints=clip.joints)
    runs = {}
    for mode in ("on", "off"):
        out = tmp_path / mode
        out.mkdir()
        r = _s2m(["replay", str(src), "--steps", "2", "--contact", mode, "--quiet",
                  "-o", str(out / "p.npz"), "-o", str(out / "p.jsonl")], tmp_path)
        assert r.returncode == 0, r.stderr
        runs[mode] = (np.load(out / "p.npz"), (out / "p.jsonl").read_text().splitlines(), r.stderr)
    on, on_lines, on_err = runs["on"]
    off, off_lines, off_err = runs["off"]
    assert "contact stage: skate in stance" in on_err and "(raw " in on_err
    assert "no contact stage" in off_err
    assert on["contact"].shape == (len(clip.insole), 4) and on["foot_lock"].shape == (len(clip.insole), 2)
    assert "contact" not in off.files and "foot_lock" not in off.files
    bits = (on["flags"] >> FLAG_CONTACT_SHIFT) & 0xF
    expect = sum(on["contact"][:, i].astype(np.uint32) << i for i in range(4))
    np.testing.assert_array_equal(bits, expect)
    locked = (on["flags"] >> FLAG_LOCK_SHIFT) & 0x3
    np.testing.assert_array_equal(locked & 1, on["foot_lock"][:, 0] >= 0.5)
    assert (off["flags"] >> FLAG_CONTACT_SHIFT).max() == 0
    first = json.loads(on_lines[10])
    assert first["contact"] == on["contact"][10].tolist() and len(first["lock"]) == 2
    assert "contact" not in json.loads(off_lines[10])
    # the stage changed only the root and the legs; the raw output's skate is what it was
    np.testing.assert_array_equal(on["relative_joints"][:, 8:], off["relative_joints"][:, 8:])
    assert contact.skate(on["global_joints"], clip.insole) < 0.2 * contact.skate(off["global_joints"], clip.insole)
    config = json.loads(str(on["config"]))
    assert config["contact"] == "on"

    r = _s2m(["demo", "-o", str(tmp_path / "demo"), "--seconds", "4", "--steps", "2"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "contact stage" in r.stdout and "without the contact stage" in r.stdout
    assert "contact" in np.load(tmp_path / "demo" / "demo.npz").files
    r = _s2m(["demo", "-o", str(tmp_path / "raw"), "--seconds", "4", "--steps", "2", "--contact", "off"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "contact stage" not in r.stdout
    assert "contact" not in np.load(tmp_path / "raw" / "demo.npz").files
    r = _s2m(["replay", str(src), "--contact", "maybe"], tmp_path)
    assert r.returncode == 2 and "--contact" in r.stderr


def test_toes_never_go_through_the_floor():
    """A model whose toes point 5 cm into the floor, in stance and in swing: the stage turns the foot
    bones up about the ankles (lengths kept) so that no toe joint is below the floor."""
    clip = synthetic.make_clip(6.0, 12, segments=[("walk", 6.0)])
    j = clip.joints.astype(np.float64).copy()
    j[:, [4, 8], 1] -= 0.05
    raw = _motion(j)
    assert raw.global_joints[:, [4, 8], 1].min() < -0.02
    out = contact.apply_contact(raw, clip.insole)
    assert out.global_joints[:, [3, 4, 7, 8], 1].min() > 0.0
    assert contact.bone_length_error(raw.global_joints, out.global_joints) < 1e-5


def test_a_model_jump_at_landing_is_not_passed_on():
    """The model throws the left foot 20 cm forward for the rest of a window just as it lands (a
    window seam): the locked foot follows at most max_foot_step a frame, never in one jump."""
    clip = synthetic.make_clip(6.0, 13, segments=[("walk", 6.0)])
    j = clip.joints.astype(np.float64).copy()
    stance = contact.stance_mask(clip.insole)[:, 0]
    land = int(np.nonzero(stance[1:] & ~stance[:-1])[0][1]) + 1  # the second left landing
    j[land:land + 50, [2, 3, 4], 2] += 0.2  # knee, ankle and toe, as a seam leaves them
    raw = _motion(j)
    out = contact.apply_contact(raw, clip.insole)
    params = contact.ContactParams()
    step = np.linalg.norm(np.diff(out.global_joints[:, 3].astype(np.float64), axis=0), axis=1)
    raw_step = np.linalg.norm(np.diff(raw.global_joints[:, 3].astype(np.float64), axis=0), axis=1)
    near = slice(land - 1, land + 8)
    assert raw_step[near].max() > 0.15
    assert step[near].max() <= params.max_foot_step + 1e-4, step[near]


def _swing_frames(insole: np.ndarray, foot: int) -> np.ndarray:
    """Frames in the middle of a foot's swings: at least 3 frames from either end of its stance."""
    stance = contact.stance_mask(insole)[:, foot]
    near = np.zeros(len(stance), bool)
    for f in np.nonzero(stance[1:] != stance[:-1])[0] + 1:
        near[max(0, f - 3):f + 4] = True
    return np.nonzero(~stance & ~near)[0]


def test_a_model_jump_in_swing_is_spread_and_let_go():
    """The model throws the swinging left leg 25 cm forward (a window seam in mid-swing) and keeps it
    there for the rest of the window: the free foot's step changes by at most swing_accel in that
    frame, the offset is let go over swing_blend_frames, and then the foot is the model's again."""
    clip = synthetic.make_clip(6.0, 13, segments=[("walk", 6.0)])
    j = clip.joints.astype(np.float64).copy()
    params = contact.ContactParams()
    seam = int(_swing_frames(clip.insole, 0)[4])
    j[seam:seam + 50, [2, 3, 4], 2] += 0.25  # knee, ankle and toe
    raw = _motion(j)
    out = contact.apply_contact(raw, clip.insole)
    ankle = out.global_joints[:, 3].astype(np.float64)
    step = np.diff(ankle, axis=0)  # step[i]: frame i -> i + 1
    raw_step = np.linalg.norm(np.diff(raw.global_joints[:, 3].astype(np.float64), axis=0), axis=1)
    raw_accel = np.linalg.norm(np.diff(np.diff(raw.global_joints[:, 3].astype(np.float64), axis=0), axis=0), axis=1)
    assert raw_accel[seam - 2] > 0.2
    accel = np.linalg.norm(step[seam - 1] - step[seam - 2])
    assert accel <= params.swing_accel + 1e-4, accel
    # the jump is spread: no step near the seam is more than a third of the model's
    assert np.linalg.norm(step[seam - 3:seam + 6], axis=1).max() < 0.6 * raw_step[seam - 1]
    # let go: the foot against the body is the model's again once the blend is over, if still free
    after = seam + params.swing_blend_frames
    rel_out = out.global_joints[after, 3] - out.global_joints[after, 0]
    rel_raw = raw.global_joints[after, 3] - raw.global_joints[after, 0]
    if out.lock[after, 0] == 0.0:
        np.testing.assert_allclose(rel_out, rel_raw, atol=2e-3)


def test_a_foot_released_behind_the_model_foot_leaves_without_a_jump():
    """A model whose stance foot skates 25 cm forward (the planted foot stays behind it): at toe-off the
    foot is free at once and catches up over the swing, its steps never far above the model's."""
    clip = synthetic.make_clip(6.0, 17, segments=[("walk", 6.0)])
    j = clip.joints.astype(np.float64).copy()
    stance = contact.stance_mask(clip.insole)[:, 0]
    skate = np.zeros(len(j))
    run = 0.0
    for f in range(1, len(j)):
        run = run + 0.25 / 15 if stance[f] else 0.0  # forward during stance, back to the truth at lift
        skate[f] = min(run, 0.25)
    j[:, [2, 3, 4], 2] += skate[:, None]
    raw = _motion(j)
    out = contact.apply_contact(raw, clip.insole)
    jump = contact.transition_jump(out.global_joints, clip.insole)
    raw_jump = contact.transition_jump(raw.global_joints, clip.insole)
    truth_jump = contact.transition_jump(clip.joints, clip.insole)
    assert raw_jump > 20.0  # the model's foot snaps back at every lift
    assert jump <= truth_jump + 0.5, (jump, truth_jump)
    assert contact.skate(out.global_joints, clip.insole) < 0.1 * contact.skate(raw.global_joints, clip.insole)
