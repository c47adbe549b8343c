"""`s2m replay`, the output writers and the session recording format, on real recordings."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import List

import numpy as np
import pytest
from conftest import shared_path

from firmware_bridge.frames import FramePipeline, fill_gaps, frame_table, stream_frames
from firmware_bridge.imu_frame import samples_to_world
from firmware_bridge.opengo import read_opengo
from firmware_bridge.resample import FLAG_INPUT_HELD, resample_samples
from firmware_bridge.samples import Sample
from s2m_embedded import S2MError, load_model
from s2m_embedded.bvh import read_bvh
from s2m_embedded.inputs import load_input
from s2m_embedded.outputs import StreamingOutputs, read_spool
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.replay import reconstruct_windows
from s2m_embedded.sequence import Motion, reconstruct
from s2m_embedded.session_file import SessionRecorder, read_session

FAST = "opengo_walk_fast.txt"  # 10 s, the left insole starts late
NORMAL = "opengo_walk_normal.txt"  # 17.5 s
CLI = [sys.executable, "-m", "s2m_embedded.cli", "replay"]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    """A tiny random model: W 20, T 8 (no torch needed)."""
    config = model_config(hidden_dim=32, num_layers=1, transformer_n_heads=2, transformer_d_ff=48, input_T=20,
                          diffusion_T=8)
    return random_bundle(tmp_path_factory.mktemp("replay_model") / "m.s2m.npz", config, seed=0, scale=0.1,
                         random_normalizer=True)


@pytest.fixture(scope="module")
def recordings() -> Path:
    return shared_path("recordings")


def s2m(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def assert_user_error(result: subprocess.CompletedProcess, *words: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for w in words:
        assert w in lines[0], lines[0]


@pytest.fixture(scope="module")
def replayed(bundle: Path, recordings: Path, tmp_path_factory) -> dict:
    """`s2m replay` of a real OpenGo export to all three formats."""
    out = tmp_path_factory.mktemp("replayed")
    result = s2m(str(recordings / FAST), "--model", str(bundle), "--steps", "4",
                 "-o", str(out / "walk.bvh"), "-o", str(out / "walk.npz"), "-o", str(out / "walk.jsonl"))
    assert result.returncode == 0, result.stderr
    return {"dir": out, "stderr": result.stderr, "npz": dict(np.load(out / "walk.npz"))}


def test_replay_of_a_real_recording_writes_npz_bvh_jsonl(replayed: dict, recordings: Path) -> None:
    npz, out = replayed["npz"], replayed["dir"]
    expected = load_input(recordings / FAST).frames  # world frame, 30 Hz, gap-filled
    F = len(expected)
    assert F == 302  # the export's 10.06 s at 30 Hz (the late left insole held backwards)
    assert np.array_equal(npz["insole"], expected.features) and np.array_equal(npz["t"], expected.t_s)
    assert npz["global_joints"].shape == (F, 22, 3) and npz["root"].shape == (F, 3)
    assert npz["relative_joints"].shape == (F, 21, 3) and npz["poses_normalized"].shape == (F, 66)
    assert np.isfinite(npz["global_joints"]).all() and float(npz["fps"]) == 30.0
    np.testing.assert_array_equal(npz["global_joints"][:, 0], npz["root"])
    np.testing.assert_allclose(npz["global_joints"][:, 1:], npz["root"][:, None] + npz["relative_joints"], atol=1e-6)
    config = json.loads(str(npz["config"]))
    assert config["steps"] == 4 and config["sampler"] == "ddpm" and config["source_kind"] == "opengo"
    assert config["frames"] == F and config["window"] == 20
    assert list(npz["joint_names"][:2]) == ["Hips", "LeftUpLeg"]

    lines = (out / "walk.jsonl").read_text().splitlines()
    assert len(lines) == F
    first, last = json.loads(lines[0]), json.loads(lines[-1])
    assert first["frame"] == 0 and last["frame"] == F - 1
    np.testing.assert_allclose(last["joints"], npz["global_joints"][-1], atol=1e-6)
    np.testing.assert_allclose(last["root"], npz["root"][-1], atol=1e-6)

    skeleton, positions = read_bvh(out / "walk.bvh")
    assert positions.shape == (F, 22, 3)
    # the root is written as is, only raised or lowered onto the floor
    np.testing.assert_allclose(positions[:, 0, [0, 2]], npz["root"][:, [0, 2]], atol=1e-5)
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*"))

    stderr = replayed["stderr"]
    assert f"{F} frames ({F / 30:.2f} s at 30 Hz)" in stderr and "x real time" in stderr
    assert "x 4 steps (ddpm, w 1)" in stderr and "Traceback" not in stderr


def test_window_by_window_replay_matches_the_whole_sequence_reconstruction(bundle: Path, recordings: Path) -> None:
    model = load_model(bundle)
    frames = load_input(recordings / NORMAL).frames.features
    seen: List[int] = []
    streamed = reconstruct_windows(model, frames, steps=4, sampler="ddpm", w=1.0, seed=3, vertical_th=False,
                                   on_poses=lambda part, done: seen.append(done))
    whole = reconstruct(model, frames, steps=4, seed=3)
    assert len(streamed) == len(frames) == 526
    assert seen == list(range(1, len(seen) + 1)) and seen[-1] == whole.info["windows"]
    np.testing.assert_allclose(streamed.global_joints, whole.global_joints, atol=2e-5)


def test_npz_input_with_ground_truth_prints_the_metrics(replayed: dict, bundle: Path, tmp_path: Path) -> None:
    npz = replayed["npz"]
    truth = npz["global_joints"].copy()
    truth[:, 1, 0] += 0.21  # LeftUpLeg 21 cm off -> MPJPE 1 cm, MPJPE_legs 21/8 cm
    src = tmp_path / "clip.npz"
    # the INS guide of the contact stage travels with the frames: without it (an .npz has no device-rate
    # samples) the root would follow the network's steps, not the insoles' strides
    guide = {k: v for k, v in npz.items() if k.startswith("ins_")}
    assert {"ins_step", "ins_weight", "ins_foot_rel", "ins_foot_height", "ins_foot_weight"} <= set(guide)
    np.savez(src, insole=npz["insole"], joints=truth, **guide)
    out = tmp_path / "again.npz"
    result = s2m(str(src), "--model", str(bundle), "--steps", "4", "-o", str(out))
    assert result.returncode == 0, result.stderr
    metrics = json.loads(result.stdout)["metrics"]
    assert metrics["MPJPE"] == pytest.approx(1.0, abs=1e-3)
    assert metrics["MPJPE_legs"] == pytest.approx(21 / 8, abs=1e-3)
    assert metrics["MRPE"] == pytest.approx(0.0, abs=1e-3) and metrics["MPJVE_legs"] == pytest.approx(0, abs=1e-2)
    assert "MPJPE 1.00 cm" in result.stderr
    again = np.load(out)
    assert json.loads(str(again["metrics"])) == metrics
    np.testing.assert_array_equal(again["global_joints"], npz["global_joints"])  # same frames, seed, steps


READER = textwrap.dedent("""
    import json, sys, numpy as np
    from s2m_embedded.ring import PoseReader
    name, out = sys.argv[1], sys.argv[2]
    reader = PoseReader(name, start="oldest", wait=30.0)
    joints, seqs = [], []
    while not reader.eof:
        batch = reader.read_batch()
        joints.append(batch.joints); seqs.append(batch.seq)
        if not len(batch.seq):
            reader.wait(0.5)
    np.save(out, np.concatenate(joints))
    print(json.dumps({"received": reader.received, "lost": reader.lost, "torn": reader.torn,
                      "seqs_in_order": bool(np.all(np.diff(np.concatenate(seqs).astype(np.int64)) == 1))}))
""")


def test_replay_publishes_every_pose_to_a_ring_reader_process(bundle: Path, recordings: Path,
                                                              tmp_path: Path) -> None:
    name = f"s2m_test_replay_{os.getpid()}"
    reader = subprocess.Popen([sys.executable, "-c", READER, name, str(tmp_path / "ring.npy")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        result = s2m(str(recordings / FAST), "--model", str(bundle), "--steps", "2", "--ring", name,
                     "--pace", "10", "-o", str(tmp_path / "out.npz"))
        stdout, stderr = reader.communicate(timeout=30)
    finally:
        reader.kill()
    assert result.returncode == 0, result.stderr
    assert reader.returncode == 0, stderr
    stats = json.loads(stdout)
    assert stats == {"received": 302, "lost": 0, "torn": 0, "seqs_in_order": True}
    np.testing.assert_array_equal(np.load(tmp_path / "ring.npy"), np.load(tmp_path / "out.npz")["global_joints"])
    assert not Path(f"/dev/shm/{name}").exists()  # closed and unlinked


# ---- the session recording format ---------------------------------------------------------------

def jostled(samples: List[Sample], late_us: int = 25_000) -> List[Sample]:
    """Arrival order of two ports: the right insole's samples arrive 25 ms late (each side in order)."""
    return sorted(samples, key=lambda s: s.t_us + (late_us if s.side == "R" else 0))


def test_session_recording_reads_back_bit_for_bit(recordings: Path, tmp_path: Path) -> None:
    samples = list(read_opengo(recordings / FAST, trim=False).samples())
    path = tmp_path / "session.txt"
    recorder = SessionRecorder(path, {"Gain": "0.5", "Port": "/dev/ttyX"})
    arrivals = jostled(samples)
    assert arrivals != samples
    assert all(recorder.add(s) for s in arrivals)
    assert recorder.partial.exists() and not path.exists()  # a running recording never looks complete
    recorder.close()
    assert path.exists() and not recorder.partial.exists()
    assert path.read_text(encoding="utf-8").splitlines()[-1] == f"# End: complete, {len(samples)} samples"
    session = read_session(path)
    assert session.complete and session.gain == 0.5 and session.meta["Port"] == "/dev/ttyX"
    assert session.samples == arrivals  # arrival order, float32 values, µs times and device seqs exact
    # other OpenGo readers read it too, the simulator among them
    from firmware_bridge.simulator import load_samples

    replayed = list(load_samples(str(path), None, 0))
    # every sample, the left insole's late start included, in time order as the export holds them
    assert [(s.side, s.t_us) for s in replayed] == [(s.side, s.t_us) for s in samples]
    assert all(np.array_equal(a.features(), b.features()) for a, b in zip(replayed, samples))


def _silent_right(samples: List[Sample]) -> List[Sample]:
    t0 = samples[0].t_us
    return [s for s in samples if not (s.side == "R" and 6e6 < s.t_us - t0 < 6.6e6)]  # 0.6 s without R


def test_streaming_frames_equal_the_batch_ones_across_a_silent_insole(recordings: Path) -> None:
    silent = _silent_right(list(read_opengo(recordings / NORMAL).samples()))
    pipeline = FramePipeline(gain=1.0)
    live = frame_table([f for s in silent for f in pipeline.push(s)] + pipeline.flush(), pipeline.filler)
    batch = fill_gaps(resample_samples(samples_to_world(silent, gain=1.0)))
    assert len(live) == len(batch) > 500
    assert np.array_equal(live.features, batch.features) and np.array_equal(live.t_s, batch.t_s)
    assert np.array_equal(live.flags, batch.flags)
    held = batch.flags & FLAG_INPUT_HELD
    assert 10 <= np.count_nonzero(held) == batch.held <= 18  # 0.6 s minus the 0.2 s gap tolerance, 30 Hz
    assert np.isfinite(batch.features).all()


def test_a_recording_replays_the_live_frames_even_with_skewed_arrival(recordings: Path, tmp_path: Path) -> None:
    arrivals = jostled(_silent_right(list(read_opengo(recordings / NORMAL).samples())))
    pipeline = FramePipeline(gain=0.7)
    recorder = SessionRecorder(tmp_path / "s.txt", {"Gain": "0.7"})
    live = []
    for s in arrivals:
        assert recorder.add(s)
        live += pipeline.push(s)
    live += pipeline.flush()
    recorder.close()
    session = read_session(tmp_path / "s.txt")
    replayed = stream_frames(session.samples, session.gain)
    assert np.array_equal(np.stack([f.features for f in live]), replayed.features)
    assert np.array_equal([f.flags for f in live], replayed.flags)
    # (in time order instead, the right insole's first frames after its silence would differ)


def test_a_killed_session_leaves_a_readable_partial_file(recordings: Path, bundle: Path, tmp_path: Path) -> None:
    samples = list(read_opengo(recordings / NORMAL).samples())
    path = tmp_path / "killed.txt"
    recorder = SessionRecorder(path, {"Gain": "1.0"})
    for s in samples[:2000]:
        recorder.add(s)
    recorder.flush()
    recorder.abort()  # as after SIGKILL: no end line, no rename
    with open(recorder.partial, "a", encoding="utf-8") as f:
        f.write("12.345\t1.25\t0.5")  # a row cut in the middle
    assert not path.exists()
    session = read_session(recorder.partial)
    assert not session.complete
    written = session.samples
    assert 1500 < len(written) < 2000 and written == samples[:len(written)]  # the cut row is dropped
    result = s2m(str(recorder.partial), "--model", str(bundle), "--steps", "2", "-o", str(tmp_path / "k.npz"))
    assert result.returncode == 0, result.stderr
    assert "partial recording" in result.stderr


# ---- output writers -----------------------------------------------------------------------------

def _motion(n: int, start: int = 0) -> Motion:
    rng = np.random.default_rng(start)
    rel = rng.normal(0, 0.3, (n, 21, 3)).astype(np.float32)
    root = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0).astype(np.float32)
    joints = np.concatenate([root[:, None], root[:, None] + rel], axis=1)
    return Motion(joints, root, rel, rng.normal(size=(n, 66)).astype(np.float32), start=start)


def test_streaming_outputs_are_partial_until_closed(tmp_path: Path) -> None:
    paths = [tmp_path / "s.npz", tmp_path / "s.bvh", tmp_path / "s.jsonl"]
    outputs = StreamingOutputs(paths, fps=30.0, config={"command": "test"})
    parts = [_motion(25, 0), _motion(10, 25)]
    for m in parts:
        outputs.append(m, flags=np.arange(len(m), dtype=np.uint32), t=np.arange(len(m)) / 30.0,
                       insole=np.ones((len(m), 50), np.float32))
    outputs.flush()
    assert not any(p.exists() for p in paths)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bvh.partial", "s.jsonl.partial", "s.npz.partial"]
    assert len(read_spool(tmp_path / "s.npz.partial")) == 35 and len(read_spool(tmp_path / "s.bvh.partial")) == 35
    assert outputs.close() == paths
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.bvh", "s.jsonl", "s.npz"]
    npz = np.load(paths[0])
    whole = Motion.concat(parts)
    np.testing.assert_array_equal(npz["global_joints"], whole.global_joints)
    np.testing.assert_array_equal(npz["relative_joints"], whole.relative_joints)
    assert npz["flags"].tolist() == list(range(25)) + list(range(10))
    assert len(paths[2].read_text().splitlines()) == 35 and read_bvh(paths[1])[1].shape == (35, 22, 3)


def test_an_aborted_stream_leaves_only_partial_files(tmp_path: Path) -> None:
    outputs = StreamingOutputs([tmp_path / "a.npz", tmp_path / "a.jsonl"], fps=30.0, config={})
    outputs.append(_motion(5), flags=np.zeros(5, np.uint32), t=np.zeros(5), insole=np.zeros((5, 50), np.float32))
    outputs.flush()
    outputs.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.jsonl.partial", "a.npz.partial"]
    spool = tmp_path / "a.npz.partial"
    spool.write_bytes(spool.read_bytes()[:-7])  # a record cut by the crash
    assert len(read_spool(spool)) == 4


# ---- errors -------------------------------------------------------------------------------------

def test_user_errors_are_one_line_with_exit_2(bundle: Path, recordings: Path, tmp_path: Path) -> None:
    rec = str(recordings / FAST)
    assert_user_error(s2m(str(tmp_path / "nope.txt"), "--model", str(bundle)), "nope.txt", "no such recording")
    assert_user_error(s2m(rec, "--model", str(bundle), "-o", str(tmp_path / "x.fbx")), "x.fbx", ".bvh, .npz or .jsonl")
    assert_user_error(s2m(rec, "--model", str(bundle), "-o", str(tmp_path / "no" / "x.npz")), "does not exist")
    assert_user_error(s2m(rec, "--model", str(bundle), "--steps", "9"), "--steps 9", "1..8")
    assert_user_error(s2m(rec, "--model", str(tmp_path / "missing.s2m.npz")), "missing.s2m.npz")
    np.savez(tmp_path / "short.npz", insole=np.zeros((12, 50), np.float32))
    assert_user_error(s2m(str(tmp_path / "short.npz"), "--model", str(bundle)), "12 frames", "at least 20")
    np.savez(tmp_path / "bad.npz", pressure=np.zeros((30, 16)))
    assert_user_error(s2m(str(tmp_path / "bad.npz"), "--model", str(bundle)), "no 'insole' array")
    (tmp_path / "notes.txt").write_text("hello\n")
    assert_user_error(s2m(str(tmp_path / "notes.txt"), "--model", str(bundle)), "not a Moticon OpenGo export")
    debug = s2m("--debug", str(tmp_path / "nope.txt"), "--model", str(bundle))
    assert debug.returncode != 0 and "Traceback" in debug.stderr
    with pytest.raises(S2MError, match="no such recording"):
        load_input(tmp_path / "nope.txt")
