"""The contact stage's root guided by the insoles' own foot-mounted INS (contact_ins.py): against
synthetic ground truth, on the shared real walks, its fallback where the INS is not trusted, and the
guide an output `.npz` carries."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_path

from firmware_bridge import synthetic
from firmware_bridge.features import ACC
from firmware_bridge.gait_report import analyse, series_from_samples
from s2m_embedded import contact
from s2m_embedded.contact_ins import InsTrack, track_from_series
from s2m_embedded.demo import default_model_path, final_root_error, path_length
from s2m_embedded.floor import FloorPlacement, sole_heights
from s2m_embedded.insole_gait import load_series, root_path_m
from s2m_embedded.metrics import compute_metrics
from s2m_embedded.model import load_model
from s2m_embedded.sequence import Motion, reconstruct

REPO = Path(__file__).resolve().parents[1]
F32 = np.float32


def _short_strides(clip: synthetic.SyntheticClip, scale: float = 0.5) -> Motion:
    """The clip's own poses with the root's horizontal travel cut to `scale` (hips near y = 0 as the
    network's are): a network whose legs barely stride, as on the real walks."""
    truth = clip.joints.astype(np.float64)
    root = truth[:, 0].copy()
    root[:, [0, 2]] = root[0, [0, 2]] + scale * (root[:, [0, 2]] - root[0, [0, 2]])
    root[:, 1] -= truth[0, 0, 1]
    rel = truth[:, 1:] - truth[:, :1]
    joints = np.concatenate([root[:, None], root[:, None] + rel], axis=1)
    return Motion(joints.astype(F32), root.astype(F32), rel.astype(F32), np.zeros((len(root), 66), F32))


@pytest.fixture(scope="module")
def jog():
    """15 s from standing (walk, jog, turns) with its device stream's INS guide."""
    clip = synthetic.make_clip(15.0, 9, stand_first_s=2.0)
    series = series_from_samples(clip.samples())
    return clip, series, track_from_series(series, clip.t, clip.insole)


def _placed(m: Motion) -> np.ndarray:
    return FloorPlacement().place(m).global_joints.astype(np.float64)


def test_the_ins_guide_walks_the_true_path_in_the_motions_frame(jog) -> None:
    clip, _, track = jog
    assert track.strides >= 20 and track.rejected == 0 and track.coverage > 0.85
    assert min(track.agreement.values()) > 0.95
    body = np.cumsum(track.step, axis=0)  # the guide's path, from the origin
    true = clip.joints[:, 0, [0, 2]].astype(np.float64) - clip.joints[0, 0, [0, 2]]
    travelled = path_length(clip.joints)
    guide_path = float(np.linalg.norm(track.step, axis=1).sum())
    assert abs(guide_path - travelled) < 0.05 * travelled
    # in the clip's own frame, whatever heading its insoles had: the end lands near the truth's
    assert np.linalg.norm(body[-1] - true[-1]) < 0.03 * travelled


def test_fused_root_follows_the_measured_strides_not_the_short_ones(jog) -> None:
    clip, _, track = jog
    truth = clip.joints
    raw = _short_strides(clip)
    on = contact.apply_contact(raw, clip.insole)
    fused = contact.apply_contact(raw, clip.insole, ins=track)
    assert on.info["contact"] == "on" and fused.info["contact"] == "ins"
    j_on, j_ins = _placed(on), _placed(fused)
    travelled = path_length(truth)
    assert path_length(j_on) < 0.7 * travelled  # the stage alone keeps the short path
    assert abs(path_length(j_ins) - travelled) < 0.1 * travelled
    assert final_root_error(j_ins, truth) < 0.2 * final_root_error(j_on, truth)
    m_on, m_ins = compute_metrics(j_on, truth), compute_metrics(j_ins, truth)
    assert m_ins["MRPE"] < 0.1 * m_on["MRPE"] and m_ins["MRPE"] < 15.0
    # these legs are the truth's own: the feet's INS can only cost a little in swing, the root's none
    body_only = contact.apply_contact(raw, clip.insole, ins=replace(track, foot_rel=None))
    assert compute_metrics(_placed(body_only), truth)["MPJPE_legs"] <= m_on["MPJPE_legs"] + 0.3
    assert m_ins["MPJPE_legs"] <= m_on["MPJPE_legs"] + 1.5
    # the stage's own guarantees hold: bone lengths, planted feet on the floor, no added pops
    assert contact.bone_length_error(raw.global_joints, fused.global_joints) < 1e-5
    stance = contact.stance_mask(clip.insole).all(axis=1)
    assert np.median(np.abs(sole_heights(fused.global_joints)[stance])) < 0.01
    assert contact.skate(j_ins, clip.insole) <= contact.skate(j_on, clip.insole) + 1.0
    # the stage on the true motion shows what its ease-out at a jog's toe-off costs; fusion adds nothing
    exact = contact.apply_contact(_short_strides(clip, 1.0), clip.insole)
    assert contact.transition_jump(j_ins, clip.insole) <= contact.transition_jump(exact.global_joints,
                                                                                  clip.insole) + 2.0


def _still_legs(clip: synthetic.SyntheticClip) -> Motion:
    """`_short_strides` whose feet hardly swing as well: each leg joint against the root is the truth's
    averaged over 1.5 s, so the feet stay under the body, as the network's do on the real walks."""
    m = _short_strides(clip)
    rel = np.asarray(m.relative_joints, np.float64).copy()
    w = np.hanning(47)[1:-1]
    w /= w.sum()
    for j in range(8):  # joints 1..8: both legs
        for i in range(3):
            pad = np.pad(rel[:, j, i], len(w) // 2, mode="edge")
            rel[:, j, i] = np.convolve(pad, w, "valid")
    root = np.asarray(m.root, np.float64)
    joints = np.concatenate([root[:, None], root[:, None] + rel], axis=1)
    return Motion(joints.astype(F32), root.astype(F32), rel.astype(F32), np.zeros((len(root), 66), F32))


def _swing_speed(joints: np.ndarray, insole: np.ndarray) -> float:
    """Median horizontal ankle speed (m/s) over both feet's swing frames (no stance by the metric)."""
    stance = contact.stance_mask(insole)
    v = [np.linalg.norm(np.diff(joints[:, a, [0, 2]], axis=0), axis=1)[~stance[1:, k]] * 30.0
         for k, a in enumerate((3, 7))]
    return float(np.median(np.concatenate(v)))


def test_swinging_feet_follow_their_own_ins_where_the_legs_do_not_swing(jog) -> None:
    clip, _, track = jog
    truth = clip.joints.astype(np.float64)
    raw = _still_legs(clip)
    body_only = _placed(contact.apply_contact(raw, clip.insole, ins=replace(track, foot_rel=None)))
    # the default share (half the way to each foot's own INS) and the whole way
    fused = contact.apply_contact(raw, clip.insole, ins=track)
    j = _placed(fused)
    whole = _placed(contact.apply_contact(raw, clip.insole, ins=track,
                                          params=contact.ContactParams(ins_swing_share=1.0)))
    true_swing = _swing_speed(truth, clip.insole)
    assert _swing_speed(raw.global_joints, clip.insole) < 0.5 * true_swing  # the legs hardly swing
    for x in (j, whole):
        assert abs(_swing_speed(x, clip.insole) - true_swing) < 0.2 * true_swing  # the lock eases out and in
    legs_body, legs, legs_whole = (compute_metrics(x, truth)["MPJPE_legs"] for x in (body_only, j, whole))
    assert legs < 0.6 * legs_body and legs_whole < 0.6 * legs_body
    # a swinging foot clears the floor as the truth's does, and lands where it stands
    stance = contact.stance_mask(clip.insole)
    for k, a in enumerate((3, 7)):
        for x in (j, whole):  # the height the INS measures is taken whole at any share
            lift, true_lift = (np.percentile(y[~stance[:, k], a, 1], 95) - np.median(y[stance[:, k], a, 1])
                               for y in (x, truth))
            assert abs(lift - true_lift) < 0.05
    # a stance ankle rolls with these averaged feet as it does without the feet's INS
    assert contact.skate(j, clip.insole) < contact.skate(body_only, clip.insole) + 1.5
    assert np.median(np.abs(sole_heights(fused.global_joints)[stance.all(axis=1)])) < 0.01
    assert contact.bone_length_error(raw.global_joints, fused.global_joints) < 1e-5
    # leaving the floor, the foot takes up the INS's speed without a jump; without the feet's INS, the
    # free foot's continuity catches up with the body the same way
    assert contact.transition_jump(j, clip.insole) < 1.6 * contact.transition_jump(truth, clip.insole)
    assert contact.transition_jump(body_only, clip.insole) < 1.6 * contact.transition_jump(truth, clip.insole)


def test_fusion_with_the_bundled_network_is_no_worse_against_the_truth() -> None:
    model = load_model(default_model_path(), threads=1)
    clip = synthetic.make_clip(12.0, 1001, stand_first_s=2.0)
    raw = reconstruct(model, clip.insole, steps=4, seed=1)
    track = track_from_series(series_from_samples(clip.samples()), clip.t, clip.insole)
    truth = clip.joints
    travelled = path_length(truth)
    j_on = _placed(contact.apply_contact(raw, clip.insole))
    j_ins = _placed(contact.apply_contact(raw, clip.insole, ins=track))
    m_on, m_ins = compute_metrics(j_on, truth), compute_metrics(j_ins, truth)
    # better, or already within a few percent of the distance walked (a network that gets the root right)
    assert m_ins["MRPE"] < m_on["MRPE"] or m_ins["MRPE"] < 3.0 * travelled
    assert final_root_error(j_ins, truth) <= max(final_root_error(j_on, truth), 0.02 * travelled)
    assert abs(path_length(j_ins) - travelled) < 0.1 * travelled


def _with_acc(series: dict, side: str, scale: float, lo_s: float = -1.0, hi_s: float = 1e9) -> dict:
    """A copy of `series` whose `side` accelerometer reads `scale` times too much between lo_s and hi_s
    (a knocked or failing IMU)."""
    out = dict(series)
    s = series[side]
    x = s.features.copy()
    rows = (s.t_s >= lo_s) & (s.t_s < hi_s)
    x[rows, ACC] *= scale
    out[side] = replace(s, features=x)
    return out


def test_untrusted_strides_fall_back_to_the_networks_steps_without_a_jump(jog) -> None:
    clip, series, _ = jog
    # the right IMU misreads for 1.5 s of the walk: those strides come out far too long and are dropped
    bad = track_from_series(_with_acc(series, "R", 4.0, 6.0, 7.5), clip.t, clip.insole)
    assert 1 <= bad.rejected <= 4
    dropped = np.nonzero(bad.weight == 0.0)[0]
    assert np.any((dropped > 6.0 * 30) & (dropped < 7.5 * 30))
    raw = _short_strides(clip)
    fused = contact.apply_contact(raw, clip.insole, ins=bad)
    root_step = np.linalg.norm(np.diff(fused.root[:, [0, 2]].astype(np.float64), axis=0), axis=1)
    true_step = np.linalg.norm(np.diff(clip.joints[:, 0, [0, 2]].astype(np.float64), axis=0), axis=1)
    assert root_step.max() <= 1.3 * true_step.max()  # switching the source moves the velocity, never the position


def test_a_foot_whose_imu_disagrees_with_the_frames_is_not_used(jog) -> None:
    clip, series, _ = jog
    # the left insole's frames came from another recording: its INS acceleration does not match them
    frames = clip.insole.copy()
    lo = ACC.start
    frames[:, lo:lo + 3] = np.roll(frames[:, lo:lo + 3], 45, axis=0)
    track = track_from_series(series, clip.t, frames)
    assert track.agreement["L"] < 0.8 and track.agreement["R"] > 0.95
    assert track.weight.max() == 0.0
    # an INS that is never trusted gives exactly the stage without it
    raw = _short_strides(clip)
    alone = contact.apply_contact(raw, clip.insole, ins=track)
    plain = contact.apply_contact(raw, clip.insole)
    assert alone.info["contact"] == "on"
    np.testing.assert_allclose(alone.global_joints, plain.global_joints, atol=1e-5)


def _s2m(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.parametrize("name", ["opengo_walk_normal.txt", "opengo_walk_fast.txt"])
def test_real_walks_root_path_comes_within_15_percent_of_the_insoles_distance(name: str, tmp_path: Path) -> None:
    walk = shared_path("recordings", name)
    out = tmp_path / "walk.npz"
    result = _s2m("replay", str(walk), "--steps", "4", "--threads", "1", "--quiet", "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert "INS fused" in result.stderr
    distance = analyse(load_series(walk)).walking_distance_m  # the insoles' own gait report
    with np.load(out) as npz:
        root, joints = npz["root"], npz["global_joints"]
        assert json.loads(str(npz["config"]))["contact"] == "ins"
        assert npz["ins_step"].shape == (len(root), 2) and npz["ins_weight"].shape == (len(root),)
    assert abs(root_path_m(root) - distance) < 0.15 * distance
    assert np.abs(sole_heights(joints)).min() < 0.01  # still on the floor y = 0


def test_the_guide_an_npz_carries_is_checked(tmp_path: Path) -> None:
    clip = synthetic.make_clip(5.0, 3)
    step = np.zeros((len(clip.t), 2))
    step[10, 0] = np.nan
    src = tmp_path / "bad.npz"
    np.savez(src, insole=clip.insole, ins_step=step, ins_weight=np.ones(len(clip.t)))
    result = _s2m("replay", str(src), "--steps", "2", "-o", str(tmp_path / "out.npz"))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "ins_step" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.npz").exists()
    np.savez(src, insole=clip.insole, ins_step=step[:, :1])
    result = _s2m("replay", str(src), "--steps", "2", "-o", str(tmp_path / "out.npz"))
    assert result.returncode == 2 and "[150, 2]" in result.stderr


def test_recorded_guide_is_the_same_track() -> None:
    track = InsTrack.recorded(np.zeros((3, 2)), np.array([0.0, 0.5, 1.0]))
    assert len(track) == 3 and track.coverage == pytest.approx(1 / 3)
    assert "recording's own INS guide" in track.summary()


def test_a_session_file_gets_the_guide_of_its_own_samples(jog, tmp_path: Path) -> None:
    """`s2m run --record` files replay with the INS: their frames and samples share one clock."""
    from s2m_embedded.inputs import load_input
    from s2m_embedded.session_file import SessionRecorder

    clip, _, _ = jog
    path = tmp_path / "session.txt"
    recorder = SessionRecorder(path, {"Clock": "device"})
    for sample in clip.samples():
        assert recorder.add(sample)
    recorder.close()
    data = load_input(path)
    assert data.kind == "session"
    track = track_from_series(load_series(path), data.frames.t_s, data.frames.features)
    assert min(track.agreement.values()) > 0.99 and track.coverage > 0.85
    travelled = path_length(clip.joints)
    assert abs(float(np.linalg.norm(track.step, axis=1).sum()) - travelled) < 0.05 * travelled


def test_the_demo_uses_the_ins_and_its_npz_replays_with_the_guide(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = _s2m("demo", "-o", str(out), "--steps", "2", "--seconds", "8", "--threads", "1")
    assert result.returncode == 0, result.stderr
    with np.load(out / "demo.npz") as npz:
        assert json.loads(str(npz["config"]))["contact"] == "ins"
        assert npz["ins_weight"].max() == 1.0 and npz["ins_step"].shape == (240, 2)
    again = _s2m("replay", str(out / "demo.npz"), "--steps", "2", "--threads", "1", "--quiet",
                 "-o", str(tmp_path / "again.npz"))
    assert again.returncode == 0, again.stderr
    assert "INS fused (the recording's own INS guide)" in again.stderr
