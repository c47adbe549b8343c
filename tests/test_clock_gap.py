"""A jump or silence of the clock longer than --max-gap ends a segment: no frame is made for it, the
first frame after it is flagged, memory and time stay those of the real samples (resampler, replay of
sessions and OpenGo exports, `s2m run` on a serial stream)."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, List, Optional, Tuple

import numpy as np
import pytest
from conftest import REPO
from test_resample import assert_same, ramp_stream

from firmware_bridge.frames import stream_frames
from firmware_bridge.protocol import encode
from firmware_bridge.resample import FLAG_INPUT_GAP, MAX_CLOCK_GAP_S, Flag, Frame, FrameAssembler, resample_samples
from firmware_bridge.samples import Sample
from firmware_bridge.synthetic import make_clip
from s2m_embedded.random_bundle import random_bundle
from s2m_embedded.session_file import SessionRecorder

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
TINY = {"input_dim": 50, "input_T": 20, "output_dim": 66, "hidden_dim": 32, "num_layers": 1,
        "transformer_n_heads": 2, "transformer_d_ff": 48, "diffusion_T": 8, "prediction_mode": "x0",
        "p_uncond": 0.2, "model_type": "transformer", "normalizer": "default"}
CLIP_S = 8.0  # two 4 s segments at 100 Hz: 120 frames each at 30 Hz
FRAMES = 240
MAX_RSS_MB = 300


def stream(samples: List[Sample], max_clock_gap_s: float = MAX_CLOCK_GAP_S) -> Tuple[List[Frame], FrameAssembler]:
    assembler = FrameAssembler(max_clock_gap_s=max_clock_gap_s)
    frames = [f for s in samples for f in assembler.push(s)]
    return frames + assembler.flush(), assembler


def jumped(samples: List[Sample], jump_s: float, at_us: int) -> List[Sample]:
    """The samples with every time from `at_us` on moved `jump_s` later (sequence numbers go on)."""
    shift = int(round(jump_s * 1e6))
    return [replace(s, t_us=s.t_us + shift) if s.t_us >= at_us else s for s in samples]


@pytest.mark.parametrize("jump_s", [1000.0, 1e7])
def test_a_clock_jump_starts_a_segment_in_streaming_and_batch(jump_s: float) -> None:
    samples = jumped(ramp_stream(100.0, 2.0), jump_s, 1_000_000)  # 0..0.99 s, then 1 s + jump on
    t0 = time.monotonic()
    frames, assembler = stream(samples)
    batch = resample_samples(samples)
    assert time.monotonic() - t0 < 5
    assert_same(frames, batch)
    assert len(frames) == 30 + 31  # 0 .. 0.9667 s, then 1 s + jump .. 2 s + jump: real time only
    assert [k for k, f in enumerate(frames) if f.gap] == [30] and batch.breaks == (30,)
    assert frames[30].t_s == pytest.approx(1.0 + jump_s) and frames[29].t_s == pytest.approx(29 / 30)
    assert (batch.flags == Flag.VALID).all() and batch.gaps == [] and assembler.gaps == []
    assert assembler.clock_gaps == [(0.99, pytest.approx(1.0 + jump_s))]


def test_a_shorter_silence_is_still_bridged_and_the_limit_is_a_setting() -> None:
    samples = jumped(ramp_stream(100.0, 2.0), 3.0, 1_000_000)  # 3 s without samples: within 5 s
    frames, _ = stream(samples)
    assert len(frames) == 151 and not any(f.gap for f in frames)  # 0 .. 5 s, the silence MISSING
    assert_same(frames, resample_samples(samples))
    strict = resample_samples(samples, max_clock_gap_s=2.0)
    assert len(strict.t_s) == 61 and strict.breaks == (30,)
    frames, assembler = stream(samples, max_clock_gap_s=2.0)
    assert_same(frames, strict)


def test_one_side_silent_across_the_gap_is_held_not_invented() -> None:
    left = [s for s in ramp_stream(100.0, 2.0) if s.side == "L" or s.t_us < 1_000_000]
    samples = jumped(left, 1e7, 1_000_000)  # the right insole stopped at the jump
    frames, assembler = stream(samples)
    assert_same(frames, resample_samples(samples))
    assert len(frames) == 61 and frames[30].gap
    assert all(f.flags[1] == Flag.MISSING for f in frames[31:])


def clip_samples(jump_s: float) -> List[Sample]:
    clip = make_clip(CLIP_S, seed=3, stand_first_s=1.5)
    return jumped(list(clip.samples()), jump_s, int(CLIP_S / 2 * 1e6))


def test_model_frames_flag_the_first_frame_after_the_gap() -> None:
    table = stream_frames(clip_samples(1e7))
    assert len(table) == FRAMES and table.dropped == 0
    assert np.nonzero(table.flags & FLAG_INPUT_GAP)[0].tolist() == [FRAMES // 2]
    assert np.isfinite(table.features).all()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return random_bundle(tmp_path_factory.mktemp("clock") / "tiny.s2m.npz", TINY)


def session_file(path: Path, samples: List[Sample]) -> Path:
    recorder = SessionRecorder(path, {"Clock": "device"})
    for s in samples:
        assert recorder.add(s)
    recorder.close()
    return path


# Runs the CLI and writes its peak RSS since exec (VmHWM) to a file at exit. The kernel's
# ru_maxrss of a child also counts the pages it shared with its parent before exec (the whole
# pytest process, hundreds of MB in a full run), so it cannot bound the CLI's own memory.
PEAK_WRAPPER = """
import atexit, runpy, sys
def _peak(path=sys.argv.pop(1)):
    with open('/proc/self/status') as f:
        kb = next(line.split()[1] for line in f if line.startswith('VmHWM:'))
    with open(path, 'w') as out:
        out.write(kb)
atexit.register(_peak)
sys.argv[0] = 's2m'
runpy.run_module('s2m_embedded.cli', run_name='__main__')
"""


def measured(args: List[str], timeout: float = 120,
             on_line: Callable[[str], None] = lambda line: None) -> Tuple[int, str, float, float]:
    """(exit status, stderr, wall s, peak RSS MB) of one CLI run (killed after `timeout`)."""
    assert args[:3] == [sys.executable, "-m", "s2m_embedded.cli"], args
    fd, peak_file = tempfile.mkstemp(suffix=".hwm")
    os.close(fd)
    args = [sys.executable, "-c", PEAK_WRAPPER, peak_file, *args[3:]]
    t0 = time.monotonic()
    p = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killer = threading.Timer(timeout, p.kill)
    killer.start()
    lines = []
    for line in p.stderr:  # until the process ends
        lines.append(line)
        on_line(line)
    err = "".join(lines)
    _, status, _ = os.wait4(p.pid, 0)
    killer.cancel()
    p.returncode = os.waitstatus_to_exitcode(status)
    p.stderr.close()
    text = Path(peak_file).read_text()
    os.unlink(peak_file)
    return p.returncode, err, time.monotonic() - t0, (int(text) / 1024 if text else float("inf"))


def check_poses(out: Path) -> None:
    with np.load(out) as npz:
        flags, t = npz["flags"], npz["t"]
        assert len(t) == FRAMES and np.isfinite(npz["global_joints"]).all()
    assert np.nonzero(flags & FLAG_INPUT_GAP)[0].tolist() == [FRAMES // 2]
    assert np.all(np.diff(t[:FRAMES // 2]) < 0.034) and t[FRAMES // 2] - t[FRAMES // 2 - 1] > 1000


@pytest.mark.parametrize("kind, jump_s", [("session", 1e7), ("opengo", 1000.0)])
def test_replay_of_a_recording_with_a_clock_jump(tiny: Path, tmp_path: Path, kind: str, jump_s: float) -> None:
    path = session_file(tmp_path / "jump.txt", clip_samples(jump_s))
    if kind == "opengo":  # the same rows without the session header line: read as a plain export
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
        path.write_text("".join(line for line in lines if not line.startswith("# s2m session")), encoding="utf-8")
    out = tmp_path / "poses.npz"
    rc, err, wall, rss = measured([*CLI, "replay", str(path), "--model", str(tiny), "-o", str(out), "--threads", "1"])
    assert rc == 0, err
    assert "1 clock gap of over 5 s without samples skipped" in err, err
    assert "Traceback" not in err and rss < MAX_RSS_MB, (rss, err)
    check_poses(out)
    print(f"replay {kind} +{jump_s:g} s: {FRAMES} frames, {wall:.1f} s, peak RSS {rss:.0f} MB")


def test_max_gap_is_checked(tiny: Path, tmp_path: Path) -> None:
    path = session_file(tmp_path / "short.txt", clip_samples(0.0))
    for bad in ("0", "nan", "1e9"):
        rc, err, _, _ = measured([*CLI, "replay", str(path), "--model", str(tiny), "-o", str(tmp_path / "x.npz"),
                                  "--max-gap", bad])
        assert rc == 2 and err.count("\n") == 1 and "--max-gap" in err, err


def feed_pty(master: int, samples: List[Sample], stop: threading.Event) -> None:
    """The device: protocol frames of the samples, as fast as the host reads them."""
    time.sleep(0.5)  # the host has just opened the port, and pyserial flushes its input right after
    for s in samples:
        data = encode(s)
        while data and not stop.is_set():
            try:
                data = data[os.write(master, data):]
            except BlockingIOError:
                time.sleep(0.005)
        if stop.is_set():
            return


@pytest.mark.parametrize("jump_s", [1000.0, 1e7])
def test_live_run_on_a_serial_stream_with_a_clock_jump(tiny: Path, tmp_path: Path, jump_s: float) -> None:
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    device = os.ttyname(slave)
    stop = threading.Event()
    feeder = threading.Thread(target=feed_pty, args=(master, clip_samples(jump_s), stop), daemon=True)
    out = tmp_path / "live.npz"

    def started(line: str) -> None:
        if "Ctrl-C to stop" in line:  # the session has its port
            feeder.start()

    try:
        rc, err, wall, rss = measured([*CLI, "run", "--model", str(tiny), "--port", device, "-o", str(out),
                                       "--idle-exit", "2", "--threads", "1"], on_line=started)
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join(5)
        os.close(master)
        os.close(slave)
    assert rc == 0, err
    assert f"{int(CLIP_S * 200)} samples, {FRAMES} frames, {FRAMES} poses" in err, err
    assert rss < MAX_RSS_MB, (rss, err)
    check_poses(out)
    print(f"run +{jump_s:g} s: {FRAMES} frames, {wall:.1f} s, peak RSS {rss:.0f} MB")


def test_a_recorded_session_keeps_its_max_gap_for_replay(tmp_path: Path) -> None:
    from s2m_embedded.inputs import load_input

    samples = jumped(list(make_clip(CLIP_S, seed=3, stand_first_s=1.5).samples()), 3.0, int(CLIP_S / 2 * 1e6))
    recorder = SessionRecorder(tmp_path / "rec.txt", {"Clock": "device", "Max gap": "2.0"})
    for s in samples:
        recorder.add(s)
    recorder.close()
    kept = load_input(tmp_path / "rec.txt")  # the 3 s silence is over the session's 2 s
    assert kept.max_gap_s == 2.0 and kept.clock_gaps == 1 and len(kept.frames) == FRAMES
    bridged = load_input(tmp_path / "rec.txt", max_gap_s=5.0)  # within 5 s: held across, 90 more frames
    assert bridged.clock_gaps == 0 and len(bridged.frames) == FRAMES + 90


@pytest.mark.parametrize("jump_s", [100.0, 400.0, 1000.0, 1e5])
def test_simulate_keeps_every_sample_after_a_clock_jump(tmp_path: Path, jump_s: float) -> None:
    """A recording's sequence numbers count its ticks, so a jump of over 327 s at 100 Hz wraps
    them past the half circle: the host must take the clock's word that the samples are new."""
    from test_simulator import close_when_finished

    from firmware_bridge.opengo import read_opengo
    from firmware_bridge.serial_source import SerialSource

    path = session_file(tmp_path / "jump.txt", clip_samples(jump_s))
    expected = [(s.side, s.t_us) for s in read_opengo(path).samples()]
    proc = subprocess.Popen([*CLI, "simulate", str(path), "--speed", "0"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    src = SerialSource(proc.stdout.readline().strip())
    close_when_finished(src, proc)
    got = [(s.side, s.t_us) for s in src]
    assert proc.wait(timeout=30) == 0
    assert f"sent {len(expected)} frames, lost 0" in proc.stderr.read()
    stats = src.stats()
    assert len(expected) == int(CLIP_S * 200) and got == expected and stats.stale == 0
    gaps = sorted((g.side, g.reason, g.missing) for g in src.gaps)
    ticks = int(round(jump_s * 100))
    if jump_s < 164:  # within what the numbers can count: the ticks skipped are counted as lost
        assert gaps == [("L", "drop", ticks), ("R", "drop", ticks)]
    else:
        assert gaps == [("L", "jump", 0), ("R", "jump", 0)]


# ---- reconstruction restarts at a gap ------------------------------------------------------------

def _frames(model, n: int, seed: int = 0) -> np.ndarray:
    norm = model.normalizer
    rng = np.random.default_rng(seed)
    return (norm.insoles_mean + norm.insoles_std * rng.standard_normal((n, 50))).astype(np.float32)


def _alone(model, frames: np.ndarray, contact: bool):
    from s2m_embedded.sequence import Motion, Reconstructor

    rec = Reconstructor(model, steps=4, contact=contact)
    return Motion.concat([rec.push(frames), rec.flush()])


@pytest.mark.parametrize("cut", [57, 10, 120])  # a long segment each side; a first / a last one shorter than W
@pytest.mark.parametrize("contact", [False, True])
def test_a_segment_gets_the_poses_it_gets_alone(tiny: Path, cut: int, contact: bool) -> None:
    from s2m_embedded import load_model
    from s2m_embedded.live import AdaptiveReconstructor
    from s2m_embedded.sequence import Motion, Reconstructor

    model = load_model(tiny, threads=1)
    W, F = model.window, 130
    x = _frames(model, F)
    rec = Reconstructor(model, steps=4, contact=contact)
    k = min(13, cut)
    parts = [rec.push(x[:k]), rec.push(x[k:cut]), rec.new_segment(), rec.push(x[cut:]), rec.flush()]
    got = Motion.concat(parts)
    assert len(got) == F and got.start == 0
    for a, b in ((0, cut), (cut, F)):
        if b - a >= W:  # each long segment: the poses of its frames reconstructed on their own, bit for bit
            alone = _alone(model, x[a:b], contact)
            assert np.array_equal(got.global_joints[a:b], alone.global_joints), (a, b)
            assert np.array_equal(got.poses_normalized[a:b], alone.poses_normalized), (a, b)
        else:  # a short one: one window of its own frames (its last held), nothing from the other side
            padded = np.concatenate([x[a:b], np.repeat(x[b - 1:b], W - (b - a), axis=0)])
            alone = _alone(model, padded, contact)
            assert np.array_equal(got.poses_normalized[a:b], alone.poses_normalized[: b - a]), (a, b)
    if not contact:  # the batched form too (its batched products round differently)
        from s2m_embedded.sequence import reconstruct

        batched = reconstruct(model, x, steps=4, segments=[cut])
        np.testing.assert_allclose(batched.poses_normalized, got.poses_normalized, atol=1e-5)
        np.testing.assert_allclose(batched.global_joints, got.global_joints, atol=1e-5)
        assert batched.info["segments"] == 2
    # the live form, fed in small pieces, is the same
    live = AdaptiveReconstructor(model, steps=4, sampler="ddpm", w=1.0, seed=0, vertical_th=False)
    pieces = [live.push(x[k:min(k + 7, cut)]) for k in range(0, cut, 7)]
    pieces.append(live.new_segment())
    pieces += [live.push(x[k:k + 7]) for k in range(cut, F, 7)]
    pieces.append(live.flush())
    if not contact:
        assert np.array_equal(Motion.concat([p for p in pieces if len(p)]).global_joints, got.global_joints)


def test_lowering_the_steps_after_a_gap_reaches_back_no_further_than_it(tiny: Path) -> None:
    from s2m_embedded import load_model
    from s2m_embedded.live import AdaptiveReconstructor
    from s2m_embedded.sequence import Motion

    model = load_model(tiny, threads=1)
    x = _frames(model, 130, seed=1)
    live = AdaptiveReconstructor(model, steps=4, sampler="ddpm", w=1.0, seed=0, vertical_th=False)
    parts = [live.push(x[:60]), live.new_segment(), live.push(x[60:85])]
    emitted = live.emitted
    assert emitted == 80  # the segment's first window: 60..79
    parts.append(live.set_steps(3))
    parts += [live.push(x[85:]), live.flush()]
    got = Motion.concat([p for p in parts if len(p)])
    assert len(got) == 130 and live.changes == [(80, 4, 3)]
    alone = AdaptiveReconstructor(model, steps=4, sampler="ddpm", w=1.0, seed=0, vertical_th=False)
    ref = Motion.concat([p for p in (alone.push(x[60:85]), alone.set_steps(3), alone.push(x[85:]), alone.flush())
                         if len(p)])
    assert np.array_equal(got.poses_normalized[60:], ref.poses_normalized)


def _poses(path: Path) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    with np.load(path) as npz:
        return npz["global_joints"], npz["root"], npz["insole"], npz["flags"]


def _ins_guide(path: Path) -> dict:
    """The contact stage's INS guide a pose .npz carries (none from a live session)."""
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files if k.startswith("ins_")}


def _replay_alone(tiny: Path, tmp_path: Path, insole: np.ndarray, name: str,
                  guide: Optional[dict] = None) -> Tuple[np.ndarray, np.ndarray]:
    src = tmp_path / f"{name}.npz"
    np.savez(src, insole=insole, **(guide or {}))
    out = tmp_path / f"{name}-poses.npz"
    proc = subprocess.run([*CLI, "replay", str(src), "--model", str(tiny), "--steps", "4", "-o", str(out),
                           "--threads", "1", "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    joints, root, _, _ = _poses(out)
    return joints, root


def check_segments_alone(tiny: Path, tmp_path: Path, out: Path) -> None:
    """Both segments of `out` (a 4 s clip, a clock gap, 4 s more) are what `s2m replay` makes of
    their model frames alone: the same poses, the second moved on the floor to start where the
    first ended."""
    joints, root, insole, flags = _poses(out)
    cut = FRAMES // 2
    assert np.nonzero(flags & FLAG_INPUT_GAP)[0].tolist() == [cut]
    guide = _ins_guide(out)  # the INS steps of the frames go with them
    first, _ = _replay_alone(tiny, tmp_path, insole[:cut], "first", {k: v[:cut] for k, v in guide.items()})
    assert np.array_equal(joints[:cut], first)
    second, second_root = _replay_alone(tiny, tmp_path, insole[cut:], "second", {k: v[cut:] for k, v in guide.items()})
    shift = joints[cut:] - second
    assert np.abs(shift - shift[0]).max() < 1e-5 and abs(float(shift[0, 0, 1])) < 1e-6  # the same floor
    assert np.allclose(root[cut, [0, 2]] - second_root[0, [0, 2]], root[cut - 1, [0, 2]], atol=1e-5)


def test_replay_restarts_the_windows_at_a_clock_gap(tiny: Path, tmp_path: Path) -> None:
    path = session_file(tmp_path / "jump.txt", clip_samples(1000.0))
    out = tmp_path / "poses.npz"
    proc = subprocess.run([*CLI, "replay", str(path), "--model", str(tiny), "--steps", "4", "-o", str(out),
                           "--threads", "1", "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    check_segments_alone(tiny, tmp_path, out)


def test_live_run_restarts_the_windows_at_a_clock_gap(tiny: Path, tmp_path: Path) -> None:
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    stop = threading.Event()
    feeder = threading.Thread(target=feed_pty, args=(master, clip_samples(1000.0), stop), daemon=True)
    out = tmp_path / "live.npz"

    def started(line: str) -> None:
        if "Ctrl-C to stop" in line:
            feeder.start()

    try:
        # --contact on: each segment is then what a replay of its frames alone makes (live, `ins`
        # guides the root by the strides seen so far, which a replay of the frames has not got)
        rc, err, _, _ = measured([*CLI, "run", "--model", str(tiny), "--port", os.ttyname(slave), "-o", str(out),
                                  "--idle-exit", "2", "--threads", "1", "--steps", "4", "--min-steps", "4",
                                  "--contact", "on"], on_line=started)
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join(5)
        os.close(master)
        os.close(slave)
    assert rc == 0, err
    check_segments_alone(tiny, tmp_path, out)
