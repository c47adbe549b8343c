"""`s2m simulate` and `s2m run` as a new user runs them: the synthetic device feeds a session end to
end, and ports that do not answer, sessions without outputs and lost readers are reported at once."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import List, Tuple

import numpy as np
import pytest
from conftest import REPO

from s2m_embedded.random_bundle import random_bundle

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
TINY = {"input_dim": 50, "input_T": 20, "output_dim": 66, "hidden_dim": 32, "num_layers": 1,
        "transformer_n_heads": 2, "transformer_d_ff": 48, "diffusion_T": 8, "prediction_mode": "x0",
        "p_uncond": 0.2, "model_type": "transformer", "normalizer": "default"}


class Proc:
    """A subprocess whose stderr lines are collected with their arrival times."""

    def __init__(self, args: List[str]) -> None:
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        self.lines: List[Tuple[float, str]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def wait_for(self, text: str, timeout: float = 30) -> float:
        deadline = time.monotonic() + timeout
        while True:
            for t, line in list(self.lines):
                if text in line:
                    return t
            if time.monotonic() > deadline or self.p.poll() is not None:
                time.sleep(0.2)
                raise AssertionError(f"no {text!r} in stderr:\n{self.stderr}")
            time.sleep(0.05)

    def finish(self, timeout: float = 60) -> int:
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


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return random_bundle(tmp_path_factory.mktemp("live") / "tiny.s2m.npz", TINY)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_simulator(*args: str) -> Tuple[Proc, str]:
    sim = Proc([*CLI, "simulate", *args])
    line = sim.p.stdout.readline().strip()
    assert line.startswith("/dev/"), (line, sim.stderr)
    return sim, line


def test_synthetic_simulation_feeds_a_session_end_to_end(tiny: Path, tmp_path: Path) -> None:
    sim, device = start_simulator("--synthetic", "6", "--speed", "2")
    out = tmp_path / "live.npz"
    run = Proc([*CLI, "run", "--model", str(tiny), "--port", device, "-o", str(out), "--idle-exit", "1.5",
                "--threads", "1"])
    try:
        assert run.finish(timeout=90) == 0, run.stderr
        assert sim.finish(timeout=30) == 0, sim.stderr  # it ended with its recording, not killed
    finally:
        run.kill()
        sim.kill()
    assert "stopped (input idle)" in run.stderr and "duration reached" not in run.stderr, run.stderr
    assert "simulate: sent 1200 frames, lost 0" in sim.stderr, sim.stderr  # 6 s x 100 Hz x 2 insoles
    with np.load(out) as npz:
        assert npz["global_joints"].shape == (180, 22, 3)  # every frame of the 6 s got its pose
        assert np.isfinite(npz["global_joints"]).all()
        np.testing.assert_allclose(np.diff(npz["t"]), 1 / 30, atol=1e-6)


def test_simulator_stops_when_its_reader_is_gone_and_reports_on_sigterm(tmp_path: Path) -> None:
    sim, device = start_simulator("--synthetic", "600", "--speed", "1")
    try:
        with open(device, "rb", buffering=0) as host:  # a host that reads a little, then leaves
            time.sleep(0.3)
            assert host.read(64)
        left = time.monotonic()
        assert sim.finish(timeout=20) == 0, sim.stderr
        took = time.monotonic() - left
    finally:
        sim.kill()
    assert 4.5 < took < 12, took
    assert "stopped: the host closed the port" in sim.stderr and "simulate: sent " in sim.stderr, sim.stderr

    sim, device = start_simulator("--synthetic", "600", "--speed", "1")
    try:
        with open(device, "rb", buffering=0) as host:
            time.sleep(0.3)
            assert host.read(64)
            sim.p.send_signal(signal.SIGTERM)
            assert sim.finish(timeout=20) == 130, sim.stderr  # stopped by a signal, summary first
    finally:
        sim.kill()
    assert "simulate: sent " in sim.stderr and "stopped: interrupted" in sim.stderr, sim.stderr


def test_refused_network_port_fails_at_once(tiny: Path) -> None:
    port = free_port()
    started = time.monotonic()
    proc = subprocess.run([*CLI, "run", "--model", str(tiny), "--port", f"socket://127.0.0.1:{port}", "--discard"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot connect" in lines[0] and "refused" in lines[0], proc.stderr
    assert "--wait-for-port" in lines[0]
    assert time.monotonic() - started < 30  # the interpreter's start on a loaded machine; no connect wait


def test_waiting_for_a_network_port_reports_and_retries(tiny: Path) -> None:
    port = free_port()
    run = Proc([*CLI, "run", "--model", str(tiny), "--port", f"socket://127.0.0.1:{port}", "--discard",
                "--wait-for-port", "--threads", "1"])
    server = socket.socket()
    try:
        first = run.wait_for(f"waiting for socket://127.0.0.1:{port}")
        assert "refused" in run.stderr
        status = run.wait_for("NO INPUT: socket://")
        assert status - first < 2.5, run.stderr  # the status line says why, within its period
        server.bind(("127.0.0.1", port))
        server.listen(1)
        server.settimeout(10)
        opened = time.monotonic()
        conn, _ = server.accept()  # the retries (backoff at most 2 s) find it
        assert time.monotonic() - opened < 4
        conn.close()
        run.p.send_signal(signal.SIGTERM)
        assert run.finish(timeout=30) == 0, run.stderr
    finally:
        server.close()
        run.kill()
    assert "stopped (SIGTERM)" in run.stderr, run.stderr


def test_a_session_without_outputs_is_refused_unless_discard(tiny: Path) -> None:
    proc = subprocess.run([*CLI, "run", "--model", str(tiny), "--port", "/dev/null"], capture_output=True, text=True,
                          timeout=60, cwd=REPO)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "no -o, --ring or --record" in proc.stderr and "--discard" in proc.stderr
