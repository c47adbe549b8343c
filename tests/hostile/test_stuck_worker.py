"""A worker process stopped with SIGSTOP (or hung) is killed after at most 2 s of silence and the
call is redone in the parent: the reconstruction finishes, finite, with one warning."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import crafted
import pytest

SCRIPT = r"""
import json, os, signal, sys, time, warnings
import numpy as np
from s2m_embedded import load_model
from s2m_embedded.sequence import reconstruct
m = load_model(sys.argv[1], threads=2, parallel="processes")
pool = m.execution.workers
if pool is None or not pool.children:
    print(json.dumps({"skip": "no worker processes here"})); sys.exit(0)
pid = pool.children[0].pid
frames = (np.random.default_rng(0).random((400, 50)) * 3).astype(np.float32)
t0 = time.monotonic(); reconstruct(m, frames, steps=2); normal = time.monotonic() - t0
os.kill(pid, signal.SIGSTOP)  # stopped before the call: it is sure to be waited for, however fast the call
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    t0 = time.monotonic(); out = reconstruct(m, frames, steps=6); stuck = time.monotonic() - t0
try:
    os.kill(pid, 0); gone = False
except ProcessLookupError:
    gone = True
print(json.dumps({"normal": normal, "stuck": stuck, "finite": bool(np.isfinite(out.global_joints).all()),
                  "frames": len(out), "gone": gone, "warnings": [str(w.message) for w in caught]}))
"""


def test_a_stopped_worker_is_killed_and_its_call_redone(tmp_path) -> None:
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the model runs no worker processes")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(crafted.DEMO_BUNDLE)], capture_output=True, text=True,
                          cwd=crafted.REPO, timeout=120, env={**os.environ, "PYTHONPATH": str(crafted.REPO)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in r:
        pytest.skip(r["skip"])
    assert r["finite"] and r["frames"] == 400 and r["gone"], r
    assert any("did not answer for 2 s" in w for w in r["warnings"]), r
    # at most the 2 s wait (and the kill) on top of a run in one process
    assert r["stuck"] < 3 * r["normal"] + 2.0 + 5.0, r


def _children(pid: int) -> list:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


def test_run_ends_within_5_s_of_sigterm_with_a_stopped_worker(tmp_path) -> None:
    import signal
    import time

    from test_output_faults import synthetic_recording

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the model runs no worker processes")
    recording = synthetic_recording(tmp_path / "walk.txt", seconds=6.0)
    cli = [sys.executable, "-m", "s2m_embedded.cli"]
    sim = subprocess.Popen([*cli, "simulate", str(recording), "--speed", "2", "--loop"], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True, cwd=crafted.REPO)
    run = None
    try:
        device = sim.stdout.readline().strip()
        run = subprocess.Popen([*cli, "run", "--port", device, "--steps", "4", "--min-steps", "4",
                                "-o", str(tmp_path / "o.jsonl")], stderr=subprocess.PIPE, text=True, cwd=crafted.REPO)
        deadline = time.monotonic() + 60
        while not _children(run.pid):
            assert time.monotonic() < deadline and run.poll() is None, "no worker process appeared"
            time.sleep(0.1)
        time.sleep(4.0)  # windows are running
        for pid in _children(run.pid):
            os.kill(pid, signal.SIGSTOP)
        time.sleep(0.5)
        t0 = time.monotonic()
        run.send_signal(signal.SIGTERM)
        rc = run.wait(timeout=30)
        took = time.monotonic() - t0
        err = run.stderr.read()
        print(f"SIGTERM with a stopped worker: exit {rc} in {took:.2f} s")
        assert took < 5.0, (took, err)
        assert rc in (0, 1), err
        assert "Traceback" not in err
    finally:
        sim.kill()
        if run is not None and run.poll() is None:
            run.kill()


def test_replay_ends_on_sigterm_with_a_stopped_worker_and_leaves_no_output(tmp_path) -> None:
    import signal
    import time

    from test_output_faults import synthetic_recording

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the model runs no worker processes")
    # 35 windows at 100 steps: tens of seconds even on a fast machine (at 10 steps one took 2.2 s,
    # over before the signal came)
    recording = synthetic_recording(tmp_path / "walk.txt", seconds=60.0)
    outs = [tmp_path / f"poses.{ext}" for ext in ("npz", "jsonl", "bvh")]
    replay = subprocess.Popen([sys.executable, "-m", "s2m_embedded.cli", "replay", str(recording), "--steps", "100",
                               *[a for p in outs for a in ("-o", str(p))]], stderr=subprocess.PIPE, text=True,
                              cwd=crafted.REPO)
    try:
        deadline = time.monotonic() + 60
        while not _children(replay.pid):
            assert time.monotonic() < deadline and replay.poll() is None, "no worker process appeared"
            time.sleep(0.1)
        time.sleep(2.0)  # windows are running
        workers = _children(replay.pid)
        for pid in workers:
            os.kill(pid, signal.SIGSTOP)
        time.sleep(0.5)
        t0 = time.monotonic()
        replay.send_signal(signal.SIGTERM)
        rc = replay.wait(timeout=30)
        took = time.monotonic() - t0
        err = replay.stderr.read()
    finally:
        if replay.poll() is None:
            replay.kill()
            replay.wait()
    print(f"replay, SIGTERM with a stopped worker: exit {rc} in {took:.2f} s")
    assert took < 5.0, (took, err)
    assert rc == 128 + signal.SIGTERM, err
    assert "Traceback" not in err and err.splitlines()[-1] == "s2m replay: stopped by SIGTERM: no output written", err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.txt"]  # no output, no .partial file
    for pid in workers:  # reaped: not left behind stopped
        assert not os.path.exists(f"/proc/{pid}"), pid
