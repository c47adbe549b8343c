"""A failing output (a full disk) is reported with its path while the session goes on: the other
outputs are complete, the exit status is 1, and the summary's sample count for a --record file
is what that file holds."""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import crafted
import numpy as np
import pytest

from s2m_embedded.bvh import read_bvh

CLI = [sys.executable, "-m", "s2m_embedded.cli"]


def synthetic_recording(path: Path, seconds: float = 8.0) -> Path:
    from firmware_bridge.samples import Sample
    from s2m_embedded.session_file import SessionRecorder

    rng = np.random.default_rng(0)
    rec = SessionRecorder(path, {"Gain": "1.0"})
    for i in range(int(seconds * 100)):
        for side in "LR":
            rec.add(Sample(side, i % 65536, 1_000_000 + i * 10_000,
                           pressure=rng.random(16, np.float32) * 5, acc=np.array([0, 0, 1], np.float32),
                           gyro=rng.standard_normal(3).astype(np.float32), force=200.0,
                           cop=np.zeros(2, np.float32)))
    return rec.close()


@contextlib.contextmanager
def small_disk(folder: Path, kib: int):
    """A tmpfs of `kib` KiB at `folder` (root only), else None."""
    folder.mkdir()
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(folder)],
                        capture_output=True).returncode == 0 if os.geteuid() == 0 else False
    try:
        yield folder if ok else None
    finally:
        if ok:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def test_a_full_disk_loses_only_its_own_output(tmp_path: Path) -> None:
    recording = synthetic_recording(tmp_path / "walk.txt")
    good = tmp_path / "good"
    good.mkdir()
    full = tmp_path / "full"
    full.mkdir()
    os.symlink("/dev/full", full / "out.npz.partial")  # every write there fails with ENOSPC
    with small_disk(tmp_path / "small", 48) as small:
        record = (small or full) / "rec.txt"
        if small is None:
            os.symlink("/dev/full", full / "rec.txt.partial")
        sim = subprocess.Popen([*CLI, "simulate", str(recording), "--speed", "4", "--loop"],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            device = sim.stdout.readline().strip()
            assert device.startswith("/dev/"), device
            run = subprocess.run([*CLI, "run", "--port", device, "--steps", "1", "--min-steps", "1",
                                  "--duration", "8", "-o", str(full / "out.npz"), "-o", str(good / "out.jsonl"),
                                  "-o", str(good / "out.bvh"), "--record", str(record)],
                                 capture_output=True, text=True, cwd=crafted.REPO, timeout=90)
        finally:
            sim.kill()
            sim.wait()
        err = run.stderr
        assert run.returncode == 1, err
        assert "Traceback" not in err
        assert f"output {full / 'out.npz'} failed (No space left on device)" in err, err
        assert f"--record {record}.partial: No space left on device" in err, err
        # the survivors are complete and agree
        lines = (good / "out.jsonl").read_text().splitlines()
        assert lines and all(json.loads(line)["frame"] == i for i, line in enumerate(lines))
        assert read_bvh(good / "out.bvh")[1].shape[0] == len(lines)
        assert not (full / "out.npz").exists() and not record.exists()
        # the summary's count is what the partial recording holds
        summary = [line for line in err.splitlines() if "recording failed" in line]
        assert len(summary) == 1, err
        held = int(summary[0].split(" holds ")[1].split()[0])
        if small is not None:
            from s2m_embedded.session_file import read_session

            assert held == len(read_session(Path(f"{record}.partial")).samples) > 0
        else:
            assert held == 0


@pytest.fixture(autouse=True)
def _time_limit():
    t0 = time.monotonic()
    yield
    assert time.monotonic() - t0 < 100
