"""SerialSource over real pyserial transports: loop://, socket:// to a real TCP server, ptys."""
from __future__ import annotations

import os
import socket
import threading
import time
import tty
from typing import List

import numpy as np
import pytest

from firmware_bridge import BridgeError, Sample
from firmware_bridge.protocol import encode
from firmware_bridge.serial_source import SequenceTracker, SerialSource


def sample(side: str, seq: int, t_us: int, value: float = 1.0) -> Sample:
    return Sample(side, seq & 0xFFFF, t_us, np.full(16, value, np.float32), np.array([0, 0, 1], np.float32),
                  np.zeros(3, np.float32), 100.0, np.zeros(2, np.float32))


def both_sides(seqs, t0_us: int = 1_000_000, period_us: int = 10_000) -> List[Sample]:
    out = []
    for i, seq in enumerate(seqs):
        for side in "LR":
            out.append(sample(side, seq, t0_us + i * period_us, value=float(i)))
    return out


def collect(src: SerialSource, n: int, timeout: float = 5.0) -> List[Sample]:
    got: List[Sample] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        s = src.get(timeout=0.05)
        if s is not None:
            got.append(s)
    return got


def test_sequence_tracker_wraps_and_refuses_the_past() -> None:
    tr = SequenceTracker()
    assert tr.check("L", 65534) == 0
    assert tr.check("L", 65535) == 0
    assert tr.check("L", 1) == 1  # 0 was lost across the wrap
    assert tr.check("L", 1) is None  # duplicate
    assert tr.check("L", 0) is None  # late
    assert tr.check("L", 1 + 32767) == 32766  # the far edge of "ahead"
    assert tr.check("R", 5) == 0  # sides are independent
    assert tr.forget("L") == 32768 and tr.check("L", 3) == 0


def test_loop_delivers_samples_in_order_with_counts() -> None:
    sent = both_sides(range(65530, 65530 + 30))  # crosses the 16-bit wrap
    with SerialSource("loop://") as src:
        src.write(b"".join(encode(s) for s in sent))
        got = collect(src, len(sent))
        stats = src.stats()
    assert got == sent
    assert stats.samples == 60 and stats.drops == 0 and stats.stale == 0 and stats.crc_errors == 0
    assert stats.samples_by_side == {"L": 30, "R": 30}


def test_drops_duplicates_and_reordering_are_classified() -> None:
    left = [sample("L", s, 1_000_000 + 10_000 * i) for i, s in enumerate([65534, 65535, 1, 1, 0, 2, 6])]
    right = [sample("R", s, 1_000_000 + 10_000 * i) for i, s in enumerate([10, 11, 12])]
    with SerialSource("loop://") as src:
        src.write(b"".join(encode(s) for s in left + right))
        got = collect(src, 8)
        time.sleep(0.1)
        stats, gaps = src.stats(), src.gaps
    assert [(s.side, s.seq) for s in got] == [("L", 65534), ("L", 65535), ("L", 1), ("L", 2), ("L", 6),
                                              ("R", 10), ("R", 11), ("R", 12)]
    assert stats.stale == 2  # the duplicate 1 and the late 0
    assert stats.drops == 4 and stats.drops_by_side == {"L": 4, "R": 0}  # 0, then 3, 4, 5
    assert [(g.side, g.reason, g.missing) for g in gaps] == [("L", "drop", 1), ("L", "drop", 3)]


def test_corruption_is_counted_and_never_delivered() -> None:
    a, b, c = both_sides(range(3))[::2]
    bad = bytearray(encode(b))
    bad[40] ^= 0x10
    with SerialSource("loop://") as src:
        src.write(encode(a) + b"\x01\x02garbage" + bytes(bad) + encode(c))
        got = collect(src, 2)
        time.sleep(0.1)
        stats = src.stats()
    assert got == [a, c]
    assert stats.crc_errors == 1 and stats.rejected == 2 and stats.bytes_skipped > 100
    assert stats.drops == 1  # b's sequence number is missing


def test_device_reset_keeps_time_increasing() -> None:
    before = both_sides(range(100, 110), t0_us=50_000_000)
    after = both_sides(range(0, 10), t0_us=20_000)  # rebooted: clock and counter restart
    with SerialSource("loop://") as src:
        src.write(b"".join(encode(s) for s in before))
        got = collect(src, 20)
        src.write(b"".join(encode(s) for s in after))
        got += collect(src, 20)
        stats, gaps = src.stats(), src.gaps
    assert len(got) == 40 and stats.resets == 1 and stats.stale == 0
    for side in "LR":
        times = [s.t_us for s in got if s.side == side]
        assert all(b > a for a, b in zip(times, times[1:]))
        assert [s.seq for s in got if s.side == side][10:] == list(range(10))
    assert sorted((g.side, g.reason) for g in gaps) == [("L", "reset"), ("R", "reset")]
    # After the reset the device's own steps are kept: 10 ms between its samples.
    right_after = [s.t_us for s in got if s.side == "R"][10:]
    assert np.all(np.diff(right_after) == 10_000)


def test_two_ports_host_clock_and_wrong_port() -> None:
    with SerialSource("loop://", url_right="loop://", clock="host") as src:
        assert src.ports == ["loop://", "loop://"]
        now_us = time.monotonic_ns() // 1000
        src.write(b"".join(encode(sample("L", i, 5_000 + 10_000 * i)) for i in range(5)), side="L")
        src.write(b"".join(encode(sample("R", i, 9_000_000 + 10_000 * i)) for i in range(5)), side="R")
        src.write(encode(sample("R", 99, 0)), side="L")  # a right sample on the left port
        got = collect(src, 10)
        time.sleep(0.1)
        stats = src.stats()
    assert stats.wrong_port == 1 and stats.samples_by_side == {"L": 5, "R": 5}
    for side in "LR":
        times = np.array([s.t_us for s in got if s.side == side])
        assert np.all(np.diff(times) == 10_000)  # device steps kept
        assert abs(times[0] - now_us) < 2_000_000  # anchored on the host clock, not the device's


def test_queue_overflow_drops_the_oldest() -> None:
    sent = both_sides(range(50))
    with SerialSource("loop://", max_queue=10) as src:
        src.write(b"".join(encode(s) for s in sent))
        deadline = time.monotonic() + 5
        while src.stats().samples < 100 and time.monotonic() < deadline:
            time.sleep(0.02)
        got = collect(src, 10, timeout=1)
        stats = src.stats()
    assert stats.overflows == 90 and got == sent[-10:]


class FlakyDevice:
    """A TCP 'device' that serves one batch of frames per connection, then hangs up."""

    def __init__(self, batches: List[bytes], port: int = 0) -> None:
        self.batches = batches
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.connections = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def start(self) -> FlakyDevice:
        self.sock.listen(1)
        self.thread.start()
        return self

    def _serve(self) -> None:
        for batch in self.batches:
            conn, _ = self.sock.accept()
            self.connections += 1
            time.sleep(0.1)  # pyserial's socket open() discards whatever arrives during it
            conn.sendall(batch)
            time.sleep(0.1)  # let the host read before the hang-up
            conn.close()
        self.sock.close()


def test_socket_device_that_hangs_up_and_comes_back() -> None:
    first, second = both_sides(range(0, 40)), both_sides(range(50, 90), t0_us=1_500_000)
    device = FlakyDevice([b"".join(map(encode, first)), b"".join(map(encode, second))]).start()
    with SerialSource(f"socket://127.0.0.1:{device.port}", backoff=(0.02, 0.1)) as src:
        got = collect(src, 160)
        stats, gaps = src.stats(), src.gaps
    assert got == first + second
    assert stats.reconnects == 1 and device.connections == 2
    assert stats.drops == 20  # 10 sequence numbers per side while the device was away
    assert sorted((g.side, g.reason, g.missing) for g in gaps) == [("L", "reconnect", 10),
                                                                  ("R", "reconnect", 10)]


def test_lost_port_without_reconnect_raises_after_the_buffered_samples() -> None:
    sent = both_sides(range(5))
    device = FlakyDevice([b"".join(map(encode, sent))]).start()
    src = SerialSource(f"socket://127.0.0.1:{device.port}", reconnect=False)
    got = collect(src, 10)
    with pytest.raises(BridgeError, match="was lost .*reconnect=True"):
        src.get(timeout=2)
    src.close()
    assert got == sent


def test_waits_for_a_device_that_is_not_there_yet() -> None:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    sent = both_sides(range(10))
    with SerialSource(f"socket://127.0.0.1:{port}", backoff=(0.02, 0.05)) as src:
        time.sleep(0.2)  # connection refused a few times
        FlakyDevice([b"".join(map(encode, sent))], port=port).start()
        got = collect(src, 20)
        assert src.stats().reconnects == 0  # the first connection is not a reconnect
    assert got == sent


def test_pty_device_vanishing_is_survived() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    with SerialSource(path, backoff=(0.02, 0.05)) as src:
        time.sleep(0.1)
        os.write(master, b"".join(map(encode, both_sides(range(3)))))
        got = collect(src, 6)
        time.sleep(0.05)
        os.close(master)  # unplugged: the host's read fails
        deadline = time.monotonic() + 2
        while not src._ports[0].last_error and time.monotonic() < deadline:
            time.sleep(0.01)
        assert src._ports[0].last_error
        assert src.get(timeout=0.1) is None  # nothing, but no exception either
    assert len(got) == 6


def test_frames_match_the_batch_resampler(recordings_dir) -> None:
    from firmware_bridge.opengo import read_opengo

    recording = read_opengo(recordings_dir / "opengo_walk_fast.txt")
    samples = list(recording.samples())
    src = SerialSource("loop://")
    writer = threading.Thread(target=lambda: src.write(b"".join(map(encode, samples))))
    writer.start()

    def close_when_delivered() -> None:
        writer.join()
        deadline = time.monotonic() + 10
        while src.stats().samples < len(samples) and time.monotonic() < deadline:
            time.sleep(0.02)
        src.close()

    threading.Thread(target=close_when_delivered, daemon=True).start()
    frames = list(src.frames())
    expected, flags = recording.frames(return_flags=True)
    assert np.array_equal(np.stack([f.features for f in frames]), expected, equal_nan=True)
    assert np.array_equal(np.array([[int(x) for x in f.flags] for f in frames]), flags)


@pytest.mark.parametrize("kwargs,match", [
    ({"url": ""}, "url"),
    ({"url": "loop://", "url_right": 3}, "url_right"),
    ({"url": "loop://", "backoff": (1.0, 0.5)}, "backoff"),
    ({"url": "loop://", "clock": "gps"}, "clock"),
    ({"url": "loop://", "idle_timeout": 0}, "idle_timeout"),
    ({"url": "/dev/no-such-s2m", "reconnect": False}, "cannot open serial port /dev/no-such-s2m"),
])
def test_bad_arguments_are_one_line_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(BridgeError, match=match) as info:
        SerialSource(**kwargs)
    assert "\n" not in str(info.value)


def test_idle_timeout_ends_iteration() -> None:
    with SerialSource("loop://", idle_timeout=0.2) as src:
        src.write(encode(sample("L", 1, 10)))
        t0 = time.monotonic()
        assert len(list(src)) == 1
        assert 0.15 < time.monotonic() - t0 < 2


def test_write_to_a_closed_port_is_an_error() -> None:
    src = SerialSource("loop://")
    src.close()
    with pytest.raises(BridgeError, match="not open"):
        src.write(b"\x00")
