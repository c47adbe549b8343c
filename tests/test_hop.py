"""The hop between windows: plans, the fast runtime against the NumPy reference, streaming against
offline, and `--hop` on the command line. Tiny random bundles, no torch."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from s2m_embedded import S2MError, blas, bundle, load_model
from s2m_embedded import reference as ref
from s2m_embedded.live import AdaptiveReconstructor, choose_setting
from s2m_embedded.live_session import window_budget
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.seams import DEFAULT_SEAM_BLEND
from s2m_embedded.sequence import Motion, Reconstructor, plan_windows, reconstruct

F32 = np.float32
SEQ_TOL = 1e-5  # as tests/test_reference.py: a sampled sequence within 1e-5 of its largest value
CLI = [sys.executable, "-m", "s2m_embedded.cli"]


@pytest.fixture(scope="module", autouse=True)
def _blas_one_thread():
    with blas.single_threaded():
        yield


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """W 12 (hops 1..6), T 9, weights large enough that every part of the network matters."""
    config = model_config(hidden_dim=24, num_layers=1, transformer_n_heads=3, transformer_d_ff=40, input_T=12,
                          diffusion_T=9)
    path = random_bundle(tmp_path_factory.mktemp("hop") / "m.s2m.npz", config, seed=4, scale=0.2,
                         random_normalizer=True)
    manifest, arrays = bundle.read(path)
    return path, manifest, arrays, load_model(path, threads=1)


def _raw(manifest, frames: int, seed: int) -> np.ndarray:
    n = manifest["normalizer"]
    rng = np.random.default_rng(seed)
    return (np.asarray(n["insoles_mean"]) + np.asarray(n["insoles_std"]) * rng.standard_normal((frames, 50))
            ).astype(F32)


def _rel(got: np.ndarray, want: np.ndarray) -> float:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape
    return float(np.abs(got - want).max() / max(1.0, np.abs(want).max()))


def test_plans_cover_exactly_F_frames_for_every_hop() -> None:
    for W in (8, 12, 100):
        for hop in sorted({1, 2, 3, W // 4, W // 2 - 1, W // 2} - {0}):
            for F in range(W, 3 * W + 5):
                plans = plan_windows(F, W, hop)
                assert ref.plan_windows(F, W, hop) == [(p.start, p.overlap) for p in plans], (W, hop, F)
                assert plans[-1].start + W == F and sum(W - p.overlap for p in plans) == F
                # every regular window is hop frames after the one before and inpaints W - hop
                for a, b in zip(plans, plans[1:-1]):
                    assert b.start - a.start == hop and b.overlap == W - hop
                assert all(0 < p.overlap < W for p in plans[1:])
    assert plan_windows(250, 100) == plan_windows(250, 100, 50)  # W/2 is the default


@pytest.mark.parametrize("hop", [0, 7, -1, 13])
def test_a_hop_outside_1_to_half_is_refused(small, hop: int) -> None:
    _, manifest, _, model = small
    with pytest.raises(S2MError, match="hop"):
        plan_windows(40, 12, hop)
    with pytest.raises(S2MError, match=r"1\.\.6"):
        Reconstructor(model, hop=hop)
    with pytest.raises(S2MError, match="hop"):
        reconstruct(model, _raw(manifest, 30, 0), steps=2, hop=hop)


@pytest.mark.parametrize("hop,F", [(1, 17), (2, 31), (3, 12), (4, 29), (5, 40), (6, 37)])
def test_fast_equals_the_reference_for_every_hop(small, hop: int, F: int) -> None:
    _, manifest, arrays, model = small
    raw = _raw(manifest, F, seed=hop)
    want = ref.reconstruct_reference(manifest, arrays, raw, steps=3, seed=hop, hop=hop)
    for batch in (1, 2, 5):
        got = reconstruct(model, raw, steps=3, seed=hop, hop=hop, batch=batch)
        assert len(got) == F and got.info["hop"] == hop
        assert _rel(got.poses_normalized, want["poses_normalized"]) <= SEQ_TOL, batch
        assert _rel(got.global_joints, want["global_joints"]) <= SEQ_TOL, batch
    if hop < 6 and F > 12:  # past one window the hop changes the poses (another chain), not only their count
        other = ref.reconstruct_reference(manifest, arrays, raw, steps=3, seed=hop, hop=6)
        assert _rel(other["poses_normalized"], want["poses_normalized"]) > 1e-3


@pytest.mark.parametrize("hop", [1, 3, 5, 6])
def test_streaming_equals_offline_for_every_hop(small, hop: int) -> None:
    _, manifest, _, model = small
    F = 47
    raw = _raw(manifest, F, seed=20 + hop)
    offline = reconstruct(model, raw, steps=3, sampler="ddim", w=0.6, seed=2, hop=hop, batch=3)
    rec = Reconstructor(model, steps=3, sampler="ddim", w=0.6, seed=2, hop=hop)
    parts, i = [], 0
    for n in [1, 11, 2, 1, 7, 4, 30]:
        part = rec.push(raw[i:i + n])
        i += n
        assert part.start == sum(len(p) for p in parts)
        parts.append(part)
        if i >= F:
            break
    parts.append(rec.flush())
    live = Motion.concat(parts)
    assert len(live) == F
    assert _rel(live.poses_normalized, offline.poses_normalized) <= SEQ_TOL
    assert _rel(live.global_joints, offline.global_joints) <= SEQ_TOL


def test_a_window_emits_hop_frames_as_soon_as_they_are_in(small) -> None:
    _, manifest, _, model = small
    raw = _raw(manifest, 30, seed=1)
    rec = AdaptiveReconstructor(model, steps=2, sampler="ddpm", w=1.0, seed=0, vertical_th=False, hop=2)
    assert rec.hop == 2 and rec.frames_needed() == 12
    assert len(rec.push(raw[:11])) == 0 and len(rec.push(raw[11:12])) == 12
    assert rec.frames_needed() == 2
    assert len(rec.push(raw[12:13])) == 0 and len(rec.push(raw[13:14])) == 2
    # lowering the steps restarts the chain one window back and goes on with the same hop
    rec.set_steps(1)
    assert rec.emitted == 14 and rec.frames_needed() == 2
    out = rec.push(raw[14:20])
    assert (out.start, len(out)) == (14, 6)


def test_catching_up_runs_one_window_for_the_backlog(small) -> None:
    _, manifest, _, model = small
    W, F = 12, 48  # (F - W) a multiple of W/2: no clip-end window
    raw = _raw(manifest, F, seed=5)
    # frames a hop at a time: no backlog, so catching up changes nothing
    rec = Reconstructor(model, steps=3, seed=1, hop=2, catch_up=True)
    steady = Motion.concat([rec.push(raw[:W])] + [rec.push(raw[i:i + 2]) for i in range(W, F, 2)])
    assert rec.caught_up == 0
    assert _rel(steady.global_joints, reconstruct(model, raw, steps=3, seed=1, hop=2).global_joints) <= SEQ_TOL
    # half a window waiting each time: each window emits all of it, as windows W/2 apart would
    rec = Reconstructor(model, steps=3, seed=1, hop=2, catch_up=True)
    assert rec.frames_usable() == W
    parts = [rec.push(raw[:W])]
    assert rec.frames_needed() == 2 and rec.frames_usable() == W // 2
    for i in range(W, F, W // 2):
        parts.append(rec.push(raw[i:i + W // 2]))
        assert len(parts[-1]) == W // 2
    assert rec.caught_up == (F - W) // (W // 2)
    caught = Motion.concat(parts)
    assert _rel(caught.global_joints, reconstruct(model, raw, steps=3, seed=1, hop=W // 2).global_joints) <= SEQ_TOL
    # without catch_up the same pushes keep the hop: several windows of 2 frames each
    rec = Reconstructor(model, steps=3, seed=1, hop=2)
    assert rec.frames_usable() == W
    kept = Motion.concat([rec.push(raw[:W])] + [rec.push(raw[i:i + W // 2]) for i in range(W, F, W // 2)])
    assert rec.caught_up == 0 and _rel(kept.global_joints, steady.global_joints) <= SEQ_TOL
    # a backlog of 3 frames at hop 2: one window of 3, the next back at the hop
    rec = AdaptiveReconstructor(model, steps=3, sampler="ddpm", w=1.0, seed=1, vertical_th=False, hop=2,
                                catch_up=True)
    rec.push(raw[:W])
    assert len(rec.push(raw[W:W + 3])) == 3 and rec.caught_up == 1 and rec.frames_needed() == 2
    assert len(rec.push(raw[W + 3:W + 5])) == 2 and rec.caught_up == 1


def test_replay_hop_option(small, tmp_path: Path) -> None:
    path, manifest, _, model = small
    raw = _raw(manifest, 40, seed=3)
    src = tmp_path / "clip.npz"
    np.savez(src, insole=raw)
    out = tmp_path / "out.npz"
    done = subprocess.run([*CLI, "replay", str(src), "--model", str(path), "--steps", "2", "--hop", "3",
                           "--contact", "off", "--seam-blend", "0", "--quiet", "-o", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    want = reconstruct(model, raw, steps=2, hop=3)
    got = np.load(out)
    shift = got["global_joints"] - want.global_joints  # the outputs stand on the floor: one vertical offset
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0, 0], shift.shape), atol=1e-5)
    assert abs(shift[0, 0, 0]) < 1e-6 and abs(shift[0, 0, 2]) < 1e-6
    assert '"hop": 3' in str(got["config"])
    bad = subprocess.run([*CLI, "replay", str(src), "--model", str(path), "--hop", "7", "--quiet"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "--hop 7" in bad.stderr, bad.stderr


def test_choose_setting_meets_the_target_with_the_most_steps() -> None:
    per_step = lambda s: 0.01 * s  # noqa: E731 - 10 ms a step, no fixed cost
    c = choose_setting(per_step, 0.3, 100, max_steps=20, min_steps=1)
    # 18 steps: 0.18 s a window keeps up from hop 8 (0.18 <= 0.7 x 8 / 30) and meets 0.3 s up to hop 8
    assert (c.steps, c.hop, c.met) == (18, 8, True)
    assert c.mean_latency_s == pytest.approx(7 / 60 + 0.18) and c.max_latency_s == pytest.approx(7 / 30 + 0.18)
    wide = choose_setting(per_step, 0.5, 100, max_steps=20, min_steps=1)  # 20 steps: hops 9..19, the middle
    assert (wide.steps, wide.hop) == (20, 14)
    # and no hop meets both with more steps
    for s in range(c.steps + 1, 21):
        ws = per_step(s)
        assert not any(ws <= 0.7 * h / 30 and (h - 1) / 60 + ws <= 0.3 for h in range(1, 51)), s
    fixed = choose_setting(per_step, 0.3, 100, max_steps=20, min_steps=1, hop=5)
    assert (fixed.hop, fixed.steps, fixed.met) == (5, 11, True)
    assert choose_setting(per_step, 0.3, 100, 20, 1, steps=4).steps == 4


def test_choose_setting_says_when_the_target_cannot_be_met() -> None:
    slow = lambda s: 0.5 + 0.1 * s  # noqa: E731
    c = choose_setting(slow, 0.3, 100, max_steps=20, min_steps=3)
    assert not c.met and c.steps == 3
    assert c.hop == 35  # the lowest-latency hop that still keeps up: 0.8 s <= 0.7 x 35 / 30
    hopeless = choose_setting(lambda s: 5.0, 0.3, 100, 20, 1)
    assert not hopeless.met and hopeless.hop == 50 and hopeless.steps == 1


def test_window_budget_is_capped_by_the_latency_target() -> None:
    assert window_budget(50, 1.0) == pytest.approx(50 / 30)
    assert window_budget(50, 2.0) == pytest.approx(25 / 30)
    assert window_budget(10, 1.0, latency=0.3) == pytest.approx(0.3 - 9 / 60)
    assert window_budget(4, 1.0, latency=1.0) == pytest.approx(4 / 30)
    assert window_budget(50, 1.0, latency=0.2) == pytest.approx(50 / 30)  # nothing left: the hop's budget


def _simulate(seconds: float, speed: float):
    sim = subprocess.Popen([*CLI, "simulate", "--synthetic", str(seconds), "--speed", str(speed)],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    device = sim.stdout.readline().strip()
    assert device.startswith("/dev/"), device
    return sim, device


def test_run_with_a_hop_replays_to_the_same_poses(small, tmp_path: Path) -> None:
    path = small[0]
    sim, device = _simulate(6, speed=1)
    record, live = tmp_path / "session.txt", tmp_path / "live.npz"
    try:
        # --contact on and --catch-up off: the replay below makes the same poses (live, `ins` guides the
        # root by the strides seen so far, a replay by the whole recording; a live window that catches
        # up emits more than the hop)
        run = subprocess.run([*CLI, "run", "--model", str(path), "--port", device, "--steps", "2", "--min-steps", "2",
                              "--hop", "2", "--catch-up", "off", "--idle-exit", "1.5", "--contact", "on",
                              "--record", str(record),
                              "-o", str(live)],
                             capture_output=True, text=True, timeout=120)
    finally:
        sim.kill()
    assert run.returncode == 0, run.stderr
    assert "hop 2" in run.stderr and "frame-to-pose latency" in run.stderr, run.stderr
    header = record.read_text(encoding="utf-8")
    assert "Hop: 2" in header and f"Seam-blend: {DEFAULT_SEAM_BLEND}" in header  # the replay repeats both
    replay = subprocess.run([*CLI, "replay", str(record), "--quiet", "--contact", "on",
                             "-o", str(tmp_path / "replay.npz")],
                            capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stderr
    a, b = np.load(live), np.load(tmp_path / "replay.npz")
    assert '"hop": 2' in str(a["config"]) and '"hop": 2' in str(b["config"])
    # A session that was behind when the input stopped leaves frames out; its last window is then
    # the clip end of fewer frames. Up to that window the poses are the replay's, frame for frame.
    n = len(a["global_joints"])
    regular = n - (n - 12) % 2
    assert n > 60 and (n == len(b["global_joints"]) or "not reconstructed" in run.stderr), run.stderr
    np.testing.assert_array_equal(a["global_joints"][:regular], b["global_joints"][:regular])


def test_run_latency_target_picks_and_reports_hop_and_steps(small, tmp_path: Path) -> None:
    path = small[0]
    sim, device = _simulate(8, speed=1)
    try:
        run = subprocess.run([*CLI, "run", "--model", str(path), "--port", device, "--steps", "9", "--latency", "0.3",
                              "--idle-exit", "1.5", "-o", str(tmp_path / "live.npz")],
                             capture_output=True, text=True, timeout=120)
    finally:
        sim.kill()
    assert run.returncode == 0, run.stderr
    line = next(line for line in run.stderr.splitlines() if "latency target 0.3 s" in line)
    assert "one window takes" in line and " at 2 steps" in line and " at 8 steps" in line, line
    config = json.loads(str(np.load(tmp_path / "live.npz")["config"]))
    assert config["latency_target_s"] == 0.3 and 1 <= config["hop"] <= 6 and 1 <= config["steps"] <= 9
    assert f"hop {config['hop']}, {config['steps']} steps" in line, line
    bad = subprocess.run([*CLI, "run", "--model", str(path), "--port", "/dev/null", "--latency", "0", "--discard"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--latency" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
