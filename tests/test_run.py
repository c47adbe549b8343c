"""`s2m run` end to end: simulated device on a pty -> `s2m run` -> ring -> reader process, and files."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Callable, List, Tuple

import numpy as np
import pytest
from conftest import shared_path

from s2m_embedded import load_model
from s2m_embedded.bvh import read_bvh
from s2m_embedded.inputs import load_input
from s2m_embedded.live import AdaptiveReconstructor, StepGovernor
from s2m_embedded.outputs import FLAG_STEPS_CHANGED
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.sequence import Motion, Reconstructor

WALK = "opengo_walk_normal.txt"
CLI = [sys.executable, "-m", "s2m_embedded.cli"]


def _model(root: Path, diffusion_T: int) -> Path:
    config = model_config(hidden_dim=32, num_layers=1, transformer_n_heads=2, transformer_d_ff=48, input_T=20,
                          diffusion_T=diffusion_T)
    return random_bundle(root / f"m{diffusion_T}.s2m.npz", config, seed=diffusion_T, scale=0.1,
                         random_normalizer=True)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict:
    """Tiny random models (W 20): T 8, and T 64 to fall behind with."""
    root = tmp_path_factory.mktemp("run_models")
    return {8: _model(root, 8), 64: _model(root, 64)}


@pytest.fixture(scope="module")
def walk() -> Path:
    return shared_path("recordings", WALK)


class Proc:
    """A subprocess whose stderr lines are collected, with their arrival times, by a thread."""

    def __init__(self, args: List[str]) -> None:
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: List[Tuple[float, str]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def wait_for(self, text: str, count: int = 1, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while sum(text in line for _, line in self.lines) < count:
            if time.monotonic() > deadline or self.p.poll() is not None:
                raise AssertionError(f"no {count} x {text!r} in stderr:\n" + self.stderr)
            time.sleep(0.05)

    def wait_until(self, ok: Callable[[str], bool], timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while not any(ok(line) for _, line in list(self.lines)):
            if time.monotonic() > deadline or self.p.poll() is not None:
                raise AssertionError("the awaited line never came in stderr:\n" + self.stderr)
            time.sleep(0.05)

    def finish(self, timeout: float = 30) -> int:
        rc = self.p.wait(timeout=timeout)
        self._thread.join(timeout=5)
        return rc

    @property
    def stderr(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def simulate(recording: Path, speed: float) -> Tuple[subprocess.Popen, str]:
    sim = subprocess.Popen([*CLI, "simulate", str(recording), "--speed", str(speed), "--loop"],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    device = sim.stdout.readline().strip()
    assert device.startswith("/dev/"), device
    return sim, device


READER = textwrap.dedent("""
    import json, sys, numpy as np
    from s2m_embedded.ring import PoseReader
    name, out = sys.argv[1], sys.argv[2]
    reader = PoseReader(name, start="oldest", wait=60.0)
    joints, flags = [], []
    while not reader.eof:
        batch = reader.read_batch()
        joints.append(batch.joints); flags.append(batch.flags)
        if not len(batch.seq):
            reader.wait(0.5)
    np.save(out, np.concatenate(joints))
    print(json.dumps({"received": reader.received, "lost": reader.lost, "torn": reader.torn,
                      "closed": reader.closed}))
""")


def test_live_session_to_ring_and_files_stops_cleanly_on_sigterm(bundles: dict, walk: Path,
                                                                  tmp_path: Path) -> None:
    name = f"s2m_test_run_{os.getpid()}"
    out = {k: tmp_path / f"live.{k}" for k in ("npz", "bvh", "jsonl")}
    record = tmp_path / "session.txt"
    sim, device = simulate(walk, speed=8)
    reader = subprocess.Popen([sys.executable, "-c", READER, name, str(tmp_path / "ring.npy")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # --contact on: the replay below makes the same poses from the recording (with `ins` the live guide
    # sees the strides as they arrive, a replay the whole recording; test_live_ins.py covers it)
    run = Proc([*CLI, "run", "--model", str(bundles[8]), "--port", device, "--steps", "4", "--min-steps", "4",
                "--contact", "on", "--ring", name, "--ring-capacity", "8192", "--record", str(record),
                *[a for p in out.values() for a in ("-o", str(p))]])
    try:
        # at least 200 poses out (a status line says how many), however busy this machine is
        run.wait_until(lambda line: int(re.search(r"poses (\d+)", line).group(1)) >= 200 if "poses " in line
                       else False, timeout=120)
        assert record.with_name("session.txt.partial").exists() and not record.exists()
        run.p.send_signal(signal.SIGTERM)
        assert run.finish(timeout=20) == 0, run.stderr
        stdout, stderr = reader.communicate(timeout=20)
    finally:
        for p in (sim, reader):
            p.kill()
        run.kill()
    assert reader.returncode == 0, stderr
    text = run.stderr
    assert "Traceback" not in text and "stopped (SIGTERM)" in text, text

    # status lines at least once a second, with the promised fields
    status = [(t, line) for t, line in run.lines if "windows/s" in line]
    assert all(b - a < 1.6 for (a, _), (b, _) in zip(status, status[1:])), text
    for field in ("Hz (L ", "frames/s", "drops", "latency", "margin", "steps 4"):
        assert field in status[-1][1], status[-1][1]

    # the files are whole, the partial ones gone
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.bvh", "live.jsonl", "live.npz", "ring.npy",
                                                          "session.txt"]
    npz = np.load(out["npz"])
    F = len(npz["global_joints"])
    assert F > 150 and np.isfinite(npz["global_joints"]).all()
    np.testing.assert_allclose(np.diff(npz["t"]), 1 / 30, atol=1e-6)  # no frame lost or repeated
    assert read_bvh(out["bvh"])[1].shape == (F, 22, 3)
    lines = out["jsonl"].read_text().splitlines()
    assert len(lines) == F and json.loads(lines[-1])["frame"] == F - 1
    config = json.loads(str(npz["config"]))
    assert config["steps"] == 4 and config["step_changes"] == [] and config["frames"] == F

    # the reader process got every pose, then saw the ring closed; the name is gone
    assert json.loads(stdout) == {"received": F, "lost": 0, "torn": 0, "closed": True}
    np.testing.assert_array_equal(np.load(tmp_path / "ring.npy"), npz["global_joints"])
    assert not Path(f"/dev/shm/{name}").exists()

    # the recording replays to the same frames, and (same model, steps, seed from its header) poses
    lines = record.read_text(encoding="utf-8").splitlines()
    assert lines[0] == "# s2m session: 1" and lines[-1].startswith("# End: complete")
    replay = subprocess.run([*CLI, "replay", str(record), "--contact", "on", "-o", str(tmp_path / "replay.npz")],
                            capture_output=True, text=True, timeout=60)
    assert replay.returncode == 0, replay.stderr
    again = np.load(tmp_path / "replay.npz")
    # Stopping bounds the work left: frames received past one more window are recorded but not
    # reconstructed, and the summary says how many. The recording holds exactly those frames more.
    behind = re.search(r"the last (\d+) frames were not reconstructed", text)
    unreconstructed = int(behind.group(1)) if behind else 0
    assert len(again["insole"]) == F + unreconstructed, text
    np.testing.assert_array_equal(again["insole"][:F], npz["insole"])
    np.testing.assert_array_equal(again["t"][:F], npz["t"])
    np.testing.assert_array_equal(load_input(record).frames.features[:F], npz["insole"])
    if not unreconstructed:  # the same clip end, so the same poses (model, steps, seed from its header)
        np.testing.assert_array_equal(again["global_joints"], npz["global_joints"])


def test_falling_behind_lowers_the_steps_and_sigint_stops_cleanly(bundles: dict, walk: Path,
                                                                  tmp_path: Path) -> None:
    sim, device = simulate(walk, speed=20)  # a 20-frame window is due every 17 ms
    run = Proc([*CLI, "run", "--model", str(bundles[64]), "--port", device, "--steps", "64",
                "-o", str(tmp_path / "fast.npz")])
    try:
        run.wait_for("BEHIND")
        run.wait_for("windows/s")
        run.p.send_signal(signal.SIGINT)
        assert run.finish(timeout=20) == 0, run.stderr
    finally:
        sim.kill()
        run.kill()
    text = run.stderr
    assert "lowering steps 64 -> " in text and "stopped (SIGINT)" in text and "Traceback" not in text, text
    npz = np.load(tmp_path / "fast.npz")
    changes = json.loads(str(npz["config"]))["step_changes"]
    assert changes and changes[0][1] == 64 and all(new < old for _, old, new in changes)
    seams = np.nonzero(npz["flags"] & FLAG_STEPS_CHANGED)[0]
    assert seams.tolist() == [frame for frame, _, _ in changes]
    np.testing.assert_allclose(np.diff(npz["t"]), 1 / 30, atol=1e-6)  # every frame still there
    step = np.linalg.norm(np.diff(npz["root"], axis=0), axis=1)
    assert step[seams - 1].max() < 3 * np.median(step) + 1e-3  # the root does not jump at a seam


@pytest.mark.parametrize("catch_up", ["on", "off"])
def test_behind_at_fixed_steps_a_small_hop_catches_up(bundles: dict, walk: Path, tmp_path: Path,
                                                       catch_up: str) -> None:
    sim, device = simulate(walk, speed=20)  # a hop of 2 frames every 3 ms: no window is that fast
    out = tmp_path / "caught.npz"
    run = Proc([*CLI, "run", "--model", str(bundles[64]), "--port", device, "--steps", "64", "--min-steps", "64",
                "--hop", "2", "--catch-up", catch_up, "--contact", "off", "--duration", "4", "-o", str(out)])
    try:
        assert run.finish(timeout=60) == 0, run.stderr
    finally:
        sim.kill()
        run.kill()
    text = run.stderr
    windows = int(re.search(r"poses \([0-9.]+ s\), (\d+) windows", text).group(1))
    npz = np.load(out)
    frames = len(npz["global_joints"])
    np.testing.assert_allclose(np.diff(npz["t"]), 1 / 30, atol=1e-6)  # every frame still there
    regular = (frames - 20) // 2  # windows of 2 frames after the first 20
    caught_config = json.loads(str(npz["config"]))["caught_up_windows"]
    if catch_up == "on":
        caught = int(re.search(r"caught up: (\d+) of (\d+) windows", text).group(1))
        assert 0 < caught <= windows < regular / 2, text  # most windows took the backlog at once
        assert caught_config == caught
    else:
        assert "caught up" not in text and windows >= regular and caught_config == 0, text


def test_user_errors_are_one_line_with_exit_2(bundles: dict, tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*CLI, "run", *args], capture_output=True, text=True, timeout=60)

    for result, words in [
        (run("--model", str(bundles[8]), "--port", "/dev/s2m-no-such-tty", "--discard"), ("no such device",)),
        (run("--model", str(bundles[8]), "--port", "/dev/null", "-o", str(tmp_path / "x.mp4")), ("x.mp4",)),
        (run("--model", str(bundles[8]), "--port", "/dev/null", "--steps", "0", "--discard"), ("--steps 0", "1..8")),
        (run("--model", str(bundles[8]), "--port", "/dev/null", "--record", str(tmp_path / "no" / "r.txt")),
         ("--record", "does not exist")),
        (run("--model", str(bundles[8]), "--port", "/dev/null"), ("no -o, --ring or --record", "--discard")),
    ]:
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
        assert all(w in lines[0] for w in words), lines[0]


# ---- the parts, in process ----------------------------------------------------------------------

def _frames(model, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    norm = model.normalizer
    return (norm.insoles_mean + norm.insoles_std * rng.standard_normal((n, 50))).astype(np.float32)


def _feed(recon, frames: np.ndarray, switch_at: dict) -> List[Motion]:
    """Push frame by frame, lowering the steps when `emitted` reaches a key of switch_at."""
    parts = []
    for k in range(len(frames)):
        parts.append(recon.push(frames[k:k + 1]))
        steps = switch_at.pop(recon.emitted, None) if isinstance(recon, AdaptiveReconstructor) else None
        if steps is not None:
            parts.append(recon.set_steps(steps))
    parts.append(recon.flush())
    return [p for p in parts if len(p)]


def test_adaptive_reconstructor_is_the_plain_one_until_the_steps_change(bundles: dict) -> None:
    model = load_model(bundles[64])
    frames = _frames(model, 157)
    plain = Motion.concat(_feed(Reconstructor(model, steps=16, seed=2), frames, {}))
    kept = _feed(AdaptiveReconstructor(model, steps=16, sampler="ddpm", w=1.0, seed=2, vertical_th=False), frames, {})
    np.testing.assert_array_equal(Motion.concat(kept).global_joints, plain.global_joints)

    adaptive = AdaptiveReconstructor(model, steps=16, sampler="ddpm", w=1.0, seed=2, vertical_th=False)
    parts = _feed(adaptive, frames, {60: 8, 100: 3})
    starts = [p.start for p in parts]
    assert starts == sorted(starts) and all(a.start + len(a) == b.start for a, b in zip(parts, parts[1:]))
    changed = Motion.concat(parts)
    assert len(changed) == 157 and adaptive.steps == 3 and adaptive.changes == [(60, 16, 8), (100, 8, 3)]
    np.testing.assert_array_equal(changed.global_joints[:60], plain.global_joints[:60])
    assert not np.array_equal(changed.global_joints[60:], plain.global_joints[60:])
    # the new reconstructor's root continues from the published one: no jump at the seams
    step = np.linalg.norm(np.diff(changed.root, axis=0), axis=1)
    assert step[[59, 99]].max() < 3 * np.median(step) + 1e-3
    # a change before the first window: a fresh start with the new steps
    early = AdaptiveReconstructor(model, steps=16, sampler="ddpm", w=1.0, seed=2, vertical_th=False)
    early.push(frames[:7])
    assert len(early.set_steps(4)) == 0
    rest = Motion.concat(_feed(early, frames[7:], {}))
    np.testing.assert_array_equal(rest.global_joints,
                                  Motion.concat(_feed(Reconstructor(model, steps=4, seed=2), frames, {})).global_joints)


def test_step_governor() -> None:
    g = StepGovernor(steps=100, min_steps=10)
    assert g.observe(30.0, 1.67, 0, 50, first=True) is None and g.steps == 100  # a first window is not judged
    assert [g.observe(1.0, 1.67, 0, 50) for _ in range(3)] == [None] * 3  # within budget
    # slower windows: the mean of the last 4 must pass 90% of the budget twice before anything changes
    assert [g.observe(t, 1.67, 0, 50) for t in (2.0, 2.2)] == [None, None]
    mean = (1.0 + 2.0 + 2.2 + 2.2) / 4
    assert g.observe(2.2, 1.67, 0, 50) == int(0.7 * 1.67 / (mean / 100)) == g.steps == 63
    assert g.observe(9.0, 1.67, 0, 50) == 10  # 5 budgets: at once, even in the cooldown; the floor
    assert [g.observe(9.0, 1.67, 0, 50) for _ in range(3)] == [None] * 3 and g.at_floor
    # fast windows, but frames pile up: behind all the same (not in the first windows, though:
    # the orientation calibration hands over its first second of frames at once)
    backlog = StepGovernor(steps=50, min_steps=1)
    assert [backlog.observe(0.1, 1.67, n, 50) for n in (60, 120, 180, 240)] == [None, None, None, 49]
    draining = StepGovernor(steps=50, min_steps=1)
    draining.cooldown = 0
    assert [draining.observe(0.1, 1.67, n, 50) for n in (300, 250, 200, 150)] == [None] * 4  # worked off
