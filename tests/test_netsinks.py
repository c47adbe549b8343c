"""Network sinks received by real sockets (UDP JSON, OSC), an LSL inlet where pylsl installs, and
a consumer that is not there costing only a counter."""
from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import List

import numpy as np
import pytest

from firmware_bridge.synthetic import make_clip
from s2m_embedded import osc
from s2m_embedded.errors import S2MError
from s2m_embedded.netsinks import contact_bits, make_sink, parse_publish
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.sequence import Motion
from s2m_embedded.session_file import SessionRecorder

F = 40


def poses(n: int = F, start: int = 0, seed: int = 0) -> Motion:
    rng = np.random.default_rng(seed)
    j = rng.normal(size=(n, 22, 3)).astype(np.float32)
    return Motion(j, j[:, 0].copy(), np.zeros((n, 21, 3), np.float32), np.zeros((n, 66), np.float32), fps=30.0,
                  start=start)


def flags_of(n: int) -> np.ndarray:
    return (np.arange(n, dtype=np.uint32) * 8) & np.uint32(0x1F8)  # contact and lock bits vary


def listener() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(5.0)
    return s


def receive(s: socket.socket, count: int) -> List[bytes]:
    return [s.recv(65536) for _ in range(count)]


def test_udp_json_datagrams_carry_the_fields_of_tail() -> None:
    rx = listener()
    sink = make_sink(f"udp://127.0.0.1:{rx.getsockname()[1]}", pace=0)
    m, flags = poses(), flags_of(F)
    t = np.arange(F) / 30.0 + 5.0
    sink.write(m, t, flags, np.zeros((F, 50), np.float32))
    got = [json.loads(d) for d in receive(rx, F)]
    sink.close()
    assert sink.sent == F and sink.lost == 0
    assert [g["seq"] for g in got] == list(range(F))
    assert set(got[0]) == {"seq", "t", "flags", "root", "joints"}
    np.testing.assert_allclose([g["joints"] for g in got], m.global_joints, atol=6e-6)
    np.testing.assert_allclose([g["t"] for g in got], t)
    assert [g["flags"] for g in got] == flags.tolist()


def test_osc_messages_per_pose() -> None:
    rx = listener()
    sink = make_sink(f"osc://127.0.0.1:{rx.getsockname()[1]}", pace=0)
    m, flags = poses(start=100), flags_of(F)
    sink.write(m, np.arange(F) / 30.0, flags, np.zeros((F, 50), np.float32))
    msgs = [osc.parse(d) for d in receive(rx, 4 * F)]
    sink.close()
    assert [a for a, _ in msgs[:4]] == ["/s2m/frame", "/s2m/joints", "/s2m/root", "/s2m/contact"]
    frames = [args for a, args in msgs if a == "/s2m/frame"]
    assert [f[0] for f in frames] == list(range(100, 100 + F)) and [f[2] for f in frames] == flags.tolist()
    joints = np.array([args for a, args in msgs if a == "/s2m/joints"], np.float32)
    np.testing.assert_array_equal(joints, m.global_joints.reshape(F, 66))  # float32 exactly
    contact = [args for a, args in msgs if a == "/s2m/contact"]
    assert contact == [contact_bits(int(f)) for f in flags]
    assert {tuple(c[:4]) for c in contact} != {(0, 0, 0, 0)}


def test_osc_encoding_is_padded_big_endian() -> None:
    data = osc.message("/a", [1, 2.5, "hi"])
    assert data == b"/a\0\0,ifs\0\0\0\0" + b"\0\0\0\x01" + b"\x40\x20\0\0" + b"hi\0\0"
    assert osc.parse(data) == ("/a", [1, 2.5, "hi"])
    assert len(osc.floats("/s2m/joints", [0.0] * 66)) % 4 == 0


def test_paced_sink_spreads_a_window_over_its_duration() -> None:
    rx = listener()
    sink = make_sink(f"udp://127.0.0.1:{rx.getsockname()[1]}", pace=1.0)
    n = 15  # half a second of poses handed over at once
    sink.write(poses(n), np.arange(n) / 30.0, np.zeros(n, np.uint32), np.zeros((n, 50), np.float32))
    t0 = time.monotonic()
    receive(rx, n)
    took = time.monotonic() - t0
    sink.close()
    assert 0.35 < took < 1.5, took


def test_a_consumer_that_is_not_there_costs_a_counter() -> None:
    # The limited broadcast address without SO_BROADCAST: every sendto fails (EACCES)
    sink = make_sink("udp://255.255.255.255:9", pace=0)
    sink.write(poses(), np.arange(F) / 30.0, np.zeros(F, np.uint32), np.zeros((F, 50), np.float32))
    sink.close()
    assert sink.sent == 0 and sink.lost == F and "EACCES" in sink.status()
    # a listener that goes away midway: the sink goes on, nothing raised
    rx = listener()
    port = rx.getsockname()[1]
    sink = make_sink(f"osc://127.0.0.1:{port}", pace=0)
    sink.write(poses(5), np.arange(5) / 30.0, np.zeros(5, np.uint32), np.zeros((5, 50), np.float32))
    receive(rx, 20)
    rx.close()
    sink.write(poses(5, 5), np.arange(5) / 30.0, np.zeros(5, np.uint32), np.zeros((5, 50), np.float32))
    sink.close()
    assert sink.sent + sink.lost == 10


def free_udp_port() -> int:
    """A localhost UDP port nobody listens on (bound, then let go)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_consumer_is_backed_off_and_found_again_when_it_listens() -> None:
    port = free_udp_port()
    said: List[str] = []
    down = make_sink(f"udp://127.0.0.1:{port}", pace=1.0, report=said.append, backoff=(0.05, 0.4))
    rx_ok = listener()
    ok = make_sink(f"osc://127.0.0.1:{rx_ok.getsockname()[1]}", pace=1.0, report=said.append)
    n = 60  # 2 s of poses at 30 Hz per window, handed over at once as a session does

    def window(k: int) -> None:
        t0 = time.monotonic()
        for sink in (down, ok):
            sink.write(poses(n, start=k * n), (k * n + np.arange(n)) / 30.0, np.zeros(n, np.uint32),
                       np.zeros((n, 50), np.float32))
        assert time.monotonic() - t0 < 0.2  # write() only queues: the session never waits for the network

    t0 = time.monotonic()
    window(0)
    # the other sink is not held up: its poses come at the pace, one a frame
    first = receive(rx_ok, 4 * 55)
    took = time.monotonic() - t0
    assert 1.5 < took < 3.0, took
    assert osc.parse(first[-4])[1][0] == 54
    assert down.down_since is not None and "UNREACHABLE" in down.status()
    assert [line for line in said if "unreachable" in line] == said and len(said) == 1, said  # one line, no flood
    assert "ECONNREFUSED" in said[0] and f"127.0.0.1:{port}" in said[0]
    # the wait between tries grows, bounded
    gaps = np.diff(down.tries)
    assert len(gaps) >= 4 and gaps[-1] > 0.35 and gaps.max() < 0.4 + 0.3, gaps
    assert np.all(np.diff(gaps) > -0.1), gaps
    # the consumer starts listening: the sink finds it within the longest wait
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(2.0)
    window(1)
    t_listen = time.monotonic()
    got = [json.loads(rx.recv(65536))]
    assert time.monotonic() - t_listen < 0.4 + 0.3
    while len(got) < 10:
        got.append(json.loads(rx.recv(65536)))
    seqs = [g["seq"] for g in got]
    assert seqs == list(range(seqs[0], seqs[0] + 10)) and seqs[0] >= 55  # the live stream, nothing sent late
    time.sleep(0.1)
    assert down.down_since is None and "UNREACHABLE" not in down.status()
    assert len(said) == 2 and "sending again after" in said[1] and "poses lost meanwhile" in said[1], said
    receive(rx_ok, 4 * (2 * n - 55))
    for sink in (down, ok):
        sink.close()
    rx.close()
    assert ok.sent == 2 * n and ok.lost == 0 and not ok.errors
    assert down.sent + down.lost == 2 * n and down.sent >= 10 and down.lost > 30
    assert down.summary().endswith("; unreachable 1 time")


def test_replay_publishing_to_nobody_goes_on_with_one_warning(tmp_path: Path) -> None:
    config = model_config(hidden_dim=16, num_layers=1, transformer_n_heads=2, transformer_d_ff=24, input_T=20,
                          diffusion_T=2)
    bundle = random_bundle(tmp_path / "m.s2m.npz", config, seed=0, scale=0.1, random_normalizer=True)
    session = tmp_path / "walk.txt"
    recorder = SessionRecorder(session, {"Port": "synthetic"})
    for sample in make_clip(segments=[("stand", 1.5), ("walk", 3.0)], seed=0).samples():
        recorder.add(sample)
    recorder.close()
    port = free_udp_port()
    rx = listener()
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)  # read after the replay: hold all its poses
    out = tmp_path / "walk.npz"
    done = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "replay", str(session), "--model", str(bundle),
                           "--steps", "1", "--quiet", "--pace", "4", "--publish", f"udp://127.0.0.1:{port}",
                           "--publish", f"udp://127.0.0.1:{rx.getsockname()[1]}", "-o", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    with np.load(out) as npz:
        frames = len(npz["global_joints"])
    assert frames == 135  # 4.5 s at 30 Hz, all written
    warnings = [line for line in done.stderr.splitlines() if "unreachable (" in line]
    assert len(warnings) == 1 and f"udp://127.0.0.1:{port}" in warnings[0], done.stderr
    sent, lost = map(int, re.search(rf"127.0.0.1:{port}: sent (\d+) poses, lost (\d+)", done.stderr).groups())
    assert sent + lost == frames and 1 <= sent <= 4, done.stderr  # the first, and a try every 0.25 s or more
    assert "unreachable 1 time, still at the end" in done.stderr
    assert f"udp://127.0.0.1:{rx.getsockname()[1]}: sent {frames} poses, lost 0" in done.stderr, done.stderr
    assert len(receive(rx, frames)) == frames
    rx.close()


def test_a_full_queue_drops_the_oldest_and_counts_them() -> None:
    rx = listener()
    sink = make_sink(f"udp://127.0.0.1:{rx.getsockname()[1]}", pace=1.0)
    n = 2000  # far more than the queue's 10 s: the oldest go
    sink.write(poses(n), np.arange(n) / 30.0, np.zeros(n, np.uint32), np.zeros((n, 50), np.float32))
    sink.abort()
    assert sink.lost >= n - 300 - sink.sent and sink.lost > 0


@pytest.mark.parametrize("spec", ["udp://", "osc://host", "tcp://a:1", "udp://a:99999", "lsl2", "osc://:80"])
def test_bad_publish_specs_are_one_line(spec: str) -> None:
    with pytest.raises(S2MError, match="--publish"):
        parse_publish(spec)


def test_lsl_outlet_received_by_an_inlet() -> None:
    pylsl = pytest.importorskip("pylsl", reason="pylsl not installed (pip install pylsl, the 'lsl' extra)")
    name = f"s2m-test-{time.monotonic_ns()}"
    sink = make_sink(f"lsl:{name}", pace=0)
    try:
        streams = pylsl.resolve_byprop("name", name, timeout=10)
        assert streams, "the outlet was not found on this machine"
        inlet = pylsl.StreamInlet(streams[0])
        inlet.open_stream(timeout=10)
        info = inlet.info()
        assert (info.channel_count(), info.nominal_srate(), info.type()) == (73, 30.0, "MoCap")
        assert info.desc().child("channels").child("channel").child_value("label") == "Hips_x"
        time.sleep(0.3)
        m, flags = poses(10), np.full(10, 8 | 64, np.uint32)  # L heel, R toe loaded
        sink.write(m, np.arange(10) / 30.0, flags, np.zeros((10, 50), np.float32))
        got = []
        deadline = time.monotonic() + 10
        while len(got) < 10 and time.monotonic() < deadline:
            sample, _ = inlet.pull_sample(timeout=1.0)
            if sample:
                got.append(sample)
        got_a = np.array(got, np.float32)
        np.testing.assert_array_equal(got_a[:, :66], m.global_joints.reshape(10, 66))
        np.testing.assert_array_equal(got_a[:, 69:73], np.tile([1, 0, 0, 1], (10, 1)))
    finally:
        sink.close()
