"""The ring and `s2m tail` against hostile segments: lying headers, a FIFO in the ring's place, a
segment truncated under a live writer and reader, and names that are not names."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import crafted
import pytest

from s2m_embedded.errors import S2MError
from s2m_embedded.ring import PoseWriter

SHM = Path("/dev/shm")
pytestmark = pytest.mark.skipif(not SHM.is_dir(), reason="needs Linux /dev/shm")


@pytest.fixture
def name() -> str:
    n = f"s2m-hostile-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    yield n
    (SHM / n).unlink(missing_ok=True)


def tail(*args: str, timeout: float = 10) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "tail", *args], capture_output=True,
                          text=True, cwd=crafted.REPO, timeout=timeout)
    return proc, time.monotonic() - t0


def poke(name: str, offset: int, fmt: str, value: int) -> None:
    with open(SHM / name, "r+b") as f:
        f.seek(offset)
        f.write(struct.pack(fmt, value))


@pytest.mark.parametrize("bad", [".", "..", " poses", "poses ", "po\nses", "po\tses", "\x7f"])
def test_names_that_are_not_names_are_refused(bad: str) -> None:
    with pytest.raises(S2MError, match="invalid"):
        PoseWriter(bad, 8)
    proc, _ = tail(bad)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("count", [1000, 2**63, 2**64 - 2])
def test_closed_ring_whose_count_runs_ahead_of_its_slots_ends_at_once(name: str, count: int) -> None:
    import numpy as np

    w = PoseWriter(name, 64)
    for i in range(5):
        w.write(np.zeros((22, 3)), np.zeros(3), i / 30)
    w.close(unlink=False)
    poke(name, 32, "<Q", count)  # write_count
    for args in (["--from-start"], ["--no-follow"], []):
        proc, took = tail(name, *args)
        assert proc.returncode == 0, proc.stderr
        assert took < 5, took  # interpreter start included; the loop itself ends at once
        lines = proc.stdout.splitlines()
        assert len(lines) == (0 if not args else 5), (args, proc.stdout[-300:])


def test_open_ring_lying_about_its_count_ends_no_follow(name: str) -> None:
    import numpy as np

    with PoseWriter(name, 64) as w:
        for i in range(3):
            w.write(np.zeros((22, 3)), np.zeros(3), i / 30)
        poke(name, 32, "<Q", 50)
        proc, took = tail(name, "--no-follow")
        assert proc.returncode == 0 and len(proc.stdout.splitlines()) == 3, proc.stderr
        assert "never appeared" in proc.stderr and took < 6


def test_a_fifo_in_the_rings_place_is_refused_without_blocking(name: str) -> None:
    os.mkfifo(SHM / name)
    proc, took = tail(name)
    assert proc.returncode == 2 and "not a shared-memory segment" in proc.stderr, proc.stderr
    with pytest.raises(S2MError, match="not a shared-memory segment"):
        PoseWriter(name, 8)


WRITER = """
import sys, time, numpy as np
from s2m_embedded.ring import PoseWriter
w = PoseWriter(sys.argv[1], 256)
print("ready", flush=True)
def burst(n):
    for i in range(n):
        w.write(np.full((22, 3), i, np.float32), np.zeros(3, np.float32), i / 30.0)
        w.write_many(np.zeros((3, 22, 3), np.float32), np.zeros((3, 3), np.float32), [0.0, 0.1, 0.2])
        time.sleep(0.001)
burst(200)
time.sleep(float(sys.argv[2]))  # idle: the segment is cut meanwhile
burst(200)
w.close()
print("repairs", w.repairs, flush=True)
"""


def test_truncated_segment_stops_readers_with_exit_2_and_the_writer_restores_it(name: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(crafted.REPO)}
    writer = subprocess.Popen([sys.executable, "-c", WRITER, name, "6"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert writer.stdout.readline().strip() == "ready"
        reader = subprocess.Popen([sys.executable, "-m", "s2m_embedded.cli", "tail", name, "--from-start"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=crafted.REPO, env=env)
        assert reader.stdout.readline().startswith('{"seq":')  # attached and following; the writer idles
        threading.Thread(target=reader.stdout.read, daemon=True).start()  # drained, so it never blocks
        time.sleep(0.5)
        os.truncate(SHM / name, 64)
        rc = reader.wait(timeout=10)
        err = reader.stderr.read()
        assert rc == 2, (rc, err)  # not -7 (SIGBUS)
        assert len(err.strip().splitlines()) == 1 and "cut to 64 bytes" in err, err
        out, werr = writer.communicate(timeout=20)
        assert writer.returncode == 0, werr
        assert "repairs 1" in out or "repairs 2" in out, out
        assert "restored it" in werr
    finally:
        writer.kill()


IDLE_WRITER = """
import sys, time, numpy as np
from s2m_embedded.ring import PoseWriter
w = PoseWriter(sys.argv[1], 64)
if sys.argv[3] == "keep":  # a crash must leave the segment behind: no resource tracker cleaning up after us
    from multiprocessing import resource_tracker
    resource_tracker.unregister(w._shm._name, "shared_memory")
for i in range(3):
    w.write(np.full((22, 3), i, np.float32), np.zeros(3, np.float32), i / 30.0)
print("ready", flush=True)
time.sleep(float(sys.argv[2]))  # alive, writing nothing
for i in range(3, 5):
    w.write(np.full((22, 3), i, np.float32), np.zeros(3, np.float32), i / 30.0)
w.close()
"""


def _writer(name: str, idle_s: float, keep: bool = False) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", IDLE_WRITER, name, str(idle_s), "keep" if keep else "-"],
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(crafted.REPO)})
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_an_open_ring_whose_writer_pid_lies_ends_tail_and_follow(name: str) -> None:
    """The writer was killed without closing the ring, and the header's writer_pid names a live
    process that is not the writer (a reused pid): the stalled heartbeat ends the readers."""
    import signal

    from s2m_embedded.ring import WRITER_SILENT_S, PoseReader, WriterGone

    writer = _writer(name, 60, keep=True)
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    bystander = subprocess.Popen(["sleep", "60"])
    try:
        poke(name, 48, "<I", bystander.pid)
        proc, took = tail(name, "--from-start", timeout=30)
        print(f"tail on a ring whose writer_pid lies: exit {proc.returncode} in {took:.1f} s")
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stdout.splitlines()) == 3  # what was written, then the end
        assert len(proc.stderr.strip().splitlines()) == 1 and "no sign of life" in proc.stderr, proc.stderr
        assert WRITER_SILENT_S <= took < WRITER_SILENT_S + 10, took  # interpreter start included, on a busy machine
        with PoseReader(name) as reader:
            t0 = time.monotonic()
            with pytest.raises(WriterGone, match="no sign of life"):
                assert len(list(reader.follow())) == 3
            assert WRITER_SILENT_S <= time.monotonic() - t0 < WRITER_SILENT_S + 2
        from s2m_embedded.viewer.server import LiveFeed

        feed = LiveFeed(name)  # the browser viewer's reader ends too, saying why
        feed.start()
        feed.join(WRITER_SILENT_S + 5)
        assert feed.ended and feed.poses == 3 and "no sign of life" in (feed.error or ""), feed.error
    finally:
        bystander.kill()
        bystander.wait()


def test_a_live_writer_idle_longer_than_the_silence_limit_keeps_its_reader(name: str) -> None:
    from s2m_embedded.ring import WRITER_SILENT_S

    writer = _writer(name, WRITER_SILENT_S + 3)  # its heartbeat goes on meanwhile
    try:
        proc, took = tail(name, "--from-start", timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert [line.split(",")[0] for line in proc.stdout.splitlines()] == [f'{{"seq":{i}' for i in range(5)]
        assert writer.wait(timeout=20) == 0
    finally:
        writer.kill()
