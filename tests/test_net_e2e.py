"""End to end through real processes: `s2m simulate --udp` -> UDP on localhost -> `s2m run --source
udp://...` -> shared-memory ring -> `s2m tail`, against `s2m replay` of the same export, with hostile
datagrams among the records (counted, never fed to the model)."""
from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from conftest import REPO

from firmware_bridge.net_source import DEFAULT_MAP
from s2m_embedded.inputs import load_input

FAST = "opengo_walk_fast.txt"
CLI = [sys.executable, "-m", "s2m_embedded.cli"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc: subprocess.Popen, words: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        seen.append(line)
        if words in line:
            return "".join(seen)
    raise AssertionError(f"no {words!r} from {proc.args}: {''.join(seen)}")


def send_garbage(port: int, sim: subprocess.Popen) -> dict:
    """Datagrams that must never reach the model, sent while the simulator runs; their counts."""
    rng = random.Random(7)
    good = DEFAULT_MAP.format(1_000_000, np.ones(25, np.float32), np.ones(25, np.float32)).encode()
    makers = {
        "undecodable": lambda: good[:30] + b"\xff\xfe" + good[30:],
        "malformed": lambda: good.replace(b"1", b"one", 1),
        "wrong_count": lambda: b" ".join(good.split()[:rng.randint(1, 50)]),
        "too_long": lambda: b"1 " * 5000,
        "nonfinite": lambda: b"nan " + good.split(b" ", 1)[1],
    }
    sent = {k: 0 for k in makers}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        time.sleep(0.3)
        while sim.poll() is None:
            kind = rng.choice(sorted(makers))
            tx.sendto(makers[kind](), ("127.0.0.1", port))
            sent[kind] += 1
            time.sleep(0.01)
    return sent


def test_udp_stream_to_ring_and_tail_gives_the_replayed_frames(recordings_dir: Path, tmp_path: Path) -> None:
    port = free_udp_port()
    name = f"s2m_test_udp_{os.getpid()}"
    live, record = tmp_path / "live.npz", tmp_path / "rec.txt"
    # --contact on: a replay of the export makes the same poses (live, `ins` guides the root by the strides
    # seen so far, a replay by the whole recording)
    run = subprocess.Popen([*CLI, "run", "--source", f"udp://127.0.0.1:{port}", "--steps", "2", "--min-steps", "2",
                            "--contact", "on", "--ring", name, "--ring-capacity", "4096", "-o", str(live),
                            "--record", str(record), "--idle-exit", "1.5"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO)
    tail = None
    try:
        started = wait_for_line(run, "Ctrl-C to stop", 60)
        tail = subprocess.Popen([*CLI, "tail", name, "--from-start"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=REPO)
        sim = subprocess.Popen([*CLI, "simulate", str(recordings_dir / FAST), "--udp", f"127.0.0.1:{port}",
                                "--speed", "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        sent = send_garbage(port, sim)  # hostile datagrams among the records, while they stream
        assert sim.wait(timeout=60) == 0, sim.stderr.read()
        rest = run.stderr.read()
        assert run.wait(timeout=60) == 0, started + rest
        tail_out, tail_err = tail.communicate(timeout=30)
        assert tail.returncode == 0, tail_err
    finally:
        for p in (run, tail):
            if p is not None and p.poll() is None:
                p.kill()
    text = started + rest
    assert "stopped (input idle)" in text and "Traceback" not in text, text
    counts = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in sent.items())
    assert f"udp://127.0.0.1:{port}: bad input: {counts}" in text, text  # the summary, exact
    assert "· bad input: " in text.split("stopped (")[0]  # and on the status lines while it ran

    replay_npz = tmp_path / "replay.npz"
    replay = subprocess.run([*CLI, "replay", str(recordings_dir / FAST), "--steps", "2", "--quiet", "--contact", "on",
                             "-o", str(replay_npz)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert replay.returncode == 0, replay.stderr
    with np.load(replay_npz) as r, np.load(live) as lv:
        assert len(r["t"]) == len(load_input(recordings_dir / FAST).frames) >= 284  # every frame of the export
        np.testing.assert_array_equal(lv["insole"], r["insole"])  # the same model frames
        np.testing.assert_array_equal(lv["t"], r["t"])
        np.testing.assert_array_equal(lv["global_joints"], r["global_joints"])  # and the same poses
        expected = r["global_joints"]
    poses = [json.loads(line) for line in tail_out.splitlines()]
    assert [p["seq"] for p in poses] == list(range(len(expected)))
    np.testing.assert_allclose(np.array([p["joints"] for p in poses]), expected, atol=6e-6)  # tail prints 10 µm
    # the --record file of the UDP session replays to the same frames too
    again = subprocess.run([*CLI, "replay", str(record), "--steps", "2", "--quiet", "-o", str(tmp_path / "again.npz")],
                           capture_output=True, text=True, timeout=120, cwd=REPO)
    assert again.returncode == 0, again.stderr
    with np.load(tmp_path / "again.npz") as a, np.load(live) as lv:
        np.testing.assert_array_equal(a["insole"], lv["insole"])


def test_source_arguments_are_checked_in_one_line(tmp_path: Path) -> None:
    columns = tmp_path / "columns.txt"
    columns.write_text("timestamp\nleft pressure 1\n", encoding="utf-8")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        busy = taken.getsockname()[1]
        cases = [
            (["--port", "loop://", "--columns", str(columns)], "--columns applies to a udp:// or tcp:// source"),
            (["--source", "udp://127.0.0.1:1", "--port-right", "loop://"], "--port-right: only for serial ports"),
            (["--source", "udp://nohost"], "expected udp://HOST:PORT"),
            (["--source", f"udp://127.0.0.1:{busy}"], "cannot listen on 127.0.0.1"),
            (["--source", "udp://127.0.0.1:0", "--columns", str(columns)], "lacks 49 of the 50 insole values"),
        ]
        for args, words in cases:
            result = subprocess.run([*CLI, "run", *args, "--duration", "1", "--discard"], capture_output=True,
                                    text=True, timeout=60, cwd=REPO)
            lines = result.stderr.strip().splitlines()
            assert result.returncode == 2 and len(lines) == 1 and words in lines[0], (args, result.stderr)
