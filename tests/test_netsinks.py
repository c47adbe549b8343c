"""Network sinks received by real sockets (UDP JSON, OSC), an LSL inlet where pylsl installs, and
a consumer that is not there costing only a counter."""
from __future__ import annotations

import json
import socket
import time
from typing import List

import numpy as np
import pytest

from s2m_embedded import osc
from s2m_embedded.errors import S2MError
from s2m_embedded.netsinks import contact_bits, make_sink, parse_publish
from s2m_embedded.sequence import Motion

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
