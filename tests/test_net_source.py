"""The network source on localhost sockets: UDP datagrams from `s2m simulate --udp` (a real
subprocess), TCP lines, column maps, gaps from timestamps, clock jumps and restarts, and a fuzz of
hostile datagrams whose every kind is counted and none delivered."""
from __future__ import annotations

import random
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import List, Optional

import numpy as np
import pytest
from conftest import REPO

from firmware_bridge import BridgeError
from firmware_bridge.net_source import DEFAULT_COLUMNS, DEFAULT_MAP, ColumnMap, NetSource, parse_url
from firmware_bridge.opengo import read_opengo
from firmware_bridge.samples import Sample
from firmware_bridge.simulator import load_samples, records, schedule, send_network

WALK = "opengo_walk_normal.txt"


def same_samples(got: List[Sample], expected: List[Sample]) -> bool:
    return len(got) == len(expected) and all(
        a.side == b.side and a.t_us == b.t_us and a.seq == b.seq and np.array_equal(a.features(), b.features())
        for a, b in zip(got, expected))


def drain(src: NetSource, idle: float = 0.5) -> List[Sample]:
    out = []
    while True:
        s = src.get(timeout=idle)
        if s is None:
            return out
        out.append(s)


def record(t_ms: float, left: Optional[np.ndarray], right: Optional[np.ndarray], columns: ColumnMap = DEFAULT_MAP,
           unit_us: float = 1e3) -> bytes:
    return columns.format(int(round(t_ms * 1000)), left, right, unit_us).encode("ascii")


def features(k: int) -> np.ndarray:
    return (np.arange(25, dtype=np.float32) + k).astype(np.float32)


def test_simulate_udp_subprocess_delivers_the_recordings_samples(recordings_dir: Path) -> None:
    with NetSource("udp://127.0.0.1:0") as src:
        proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "simulate", str(recordings_dir / WALK),
                               "--udp", f"127.0.0.1:{src.address[1]}", "--speed", "8"],
                              capture_output=True, text=True, timeout=60, cwd=REPO)
        assert proc.returncode == 0, proc.stderr
        got = drain(src)
        stats = src.stats()
    rec = read_opengo(recordings_dir / WALK, trim=False)  # the stream sends every row, as replay reads it
    expected = list(rec.samples())
    assert f"sent {len(rec)} records" in proc.stderr
    assert same_samples(got, expected)  # values, µs times and the tick counter of the export
    assert stats.records == len(rec) == 1750 and stats.rejected_records == 0 and stats.nonfinite == 0
    # the export's missing cells are sides absent at a tick; its skipped tick (16.43 s) is a drop of both
    # the left insole starts 0.5 s late, the right one stops 0.05 s early: absent, not lost
    assert stats.absent == {"L": 50 + 13, "R": 5 + 8} and stats.drops == 13 + 8 + 2
    assert "malformed" not in stats.note() and "nonfinite" not in stats.note()


def test_a_column_map_file_overrides_the_order_and_unit(recordings_dir: Path, tmp_path: Path) -> None:
    names = list(DEFAULT_COLUMNS[1:])
    random.Random(5).shuffle(names)
    mapping = tmp_path / "columns.txt"
    mapping.write_text("# a newer software version\n" + "\n".join(names[:10] + ["skip"] + names[10:])
                       + "\ntimestamp[s]   # seconds\n", encoding="utf-8")
    columns = ColumnMap.load(mapping)
    assert columns.count == 52 and columns.time_index == 51 and columns.time_unit_us == 1e6
    feed = load_samples(str(recordings_dir / WALK), None, 0)
    with NetSource("udp://127.0.0.1:0", columns=columns) as src:
        send_network(feed, f"127.0.0.1:{src.address[1]}", 0, False, columns, unit_us=1e6)
        got = drain(src)
    assert same_samples(got, list(feed))
    # the default map cannot read these records: every one has the wrong count
    with NetSource("udp://127.0.0.1:0") as src:
        send_network(feed, f"127.0.0.1:{src.address[1]}", 0, False, columns, unit_us=1e6)
        assert drain(src) == [] and src.stats().wrong_count == 1750  # every row of the export


def test_bad_column_maps_and_urls_are_one_line_errors(tmp_path: Path) -> None:
    cases = {"unknown": (["timestamp", "left foo"], "value 2 'left foo' is not a known column"),
             "twice": (list(DEFAULT_COLUMNS) + ["left pressure 3"], "'left pressure 3' appears twice"),
             "lacking": (list(DEFAULT_COLUMNS[:-2]), "lacks 2 of the 50 insole values"),
             "no time": (list(DEFAULT_COLUMNS[1:]), "no 'timestamp' column"),
             "unit": (["timestamp[min]"] + list(DEFAULT_COLUMNS[1:]), "unit [min]")}
    for name, (names, words) in cases.items():
        path = tmp_path / f"{name}.txt"
        path.write_text("\n".join(names), encoding="utf-8")
        with pytest.raises(BridgeError, match=re.escape(words)) as err:
            ColumnMap.load(path)
        assert "\n" not in str(err.value)
    with pytest.raises(BridgeError, match="no such file"):
        ColumnMap.load(tmp_path / "absent.txt")
    for url in ("udp://host", "http://x:1", "udp://:99999", "tcp//a:1"):
        with pytest.raises(BridgeError, match="udp://HOST:PORT"):
            parse_url(url)
    assert parse_url("udp://[::1]:8888") == ("udp", "::1", 8888)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(BridgeError, match="cannot listen"):
            NetSource(f"udp://127.0.0.1:{taken.getsockname()[1]}")


def test_tcp_lines_split_anywhere_and_a_reconnect(recordings_dir: Path) -> None:
    feed = load_samples(str(recordings_dir / WALK), None, 0)
    expected = list(feed)
    lines = []
    for _, t_us, group in records(schedule(feed, False)):
        left, right = (group[s].features() if s in group else None for s in "LR")
        lines.append(DEFAULT_MAP.format(t_us, left, right).encode("ascii") + b"\n")
    half = len(lines) // 2
    with NetSource("tcp://127.0.0.1:0") as src:
        rng = random.Random(1)
        for part in (lines[:half], lines[half:]):
            with socket.create_connection(src.address) as peer:
                data = b"".join(part)
                pos = 0
                while pos < len(data):
                    step = rng.randint(1, 700)
                    peer.sendall(data[pos:pos + step])
                    pos += step
            time.sleep(0.3)
        got = drain(src)
        stats = src.stats()
        gaps = src.gaps
    assert stats.reconnects == 2 and stats.records == len(lines)
    assert [(s.side, s.t_us) for s in got] == [(s.side, s.t_us) for s in expected]
    assert all(np.array_equal(a.features(), b.features()) for a, b in zip(got, expected))
    assert [g.reason for g in gaps].count("reconnect") == 2  # the first sample of each side after it


def test_gaps_jumps_and_restarts_from_timestamps() -> None:
    with NetSource("udp://127.0.0.1:0") as src, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        send = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 80.0, 90.0]  # ms: ticks 6 and 7 lost
        send += [1_000_090.0, 1_000_100.0]  # a clock jump of 1000 s
        send += [5.0, 15.0, 15.0, 25.0]  # a restarted stream, then a repeated timestamp
        t_wall = []
        for k, t in enumerate(send):
            tx.sendto(record(t, features(k), features(-k)), src.address)
            t_wall.append(time.monotonic())
            time.sleep(0.01)
        got = drain(src)
        stats = src.stats()
        gaps = src.gaps
    left = [s for s in got if s.side == "L"]
    assert [s.seq for s in left[:8]] == [0, 1, 2, 3, 4, 5, 8, 9]
    assert stats.drops == 2 * 2 and stats.jumps == 1 and stats.resets == 1 and stats.stale == 1
    assert len(left) == len(send) - 1
    t = [s.t_us for s in left]
    assert all(b > a for a, b in zip(t, t[1:]))  # the timeline never goes back nor leaps
    assert t[8] - t[7] < 2_000_000 and t[10] - t[9] < 2_000_000
    assert [g.reason for g in gaps if g.side == "L"] == ["drop", "jump", "reset"]


def test_fuzz_hostile_datagrams_are_counted_and_never_delivered() -> None:
    """Generated datagrams of every bad kind among good records; the counts are exact and every
    delivered sample is a good one, finite, in time order."""
    rng = random.Random(2024)
    kinds = ["good", "undecodable", "malformed", "wrong_count", "too_long", "nonfinite_side", "nan_time", "empty",
             "huge_time", "huge_value"]
    plan = [rng.choice(kinds) for _ in range(2000)]
    expected = {k: plan.count(k) for k in kinds}
    good_t = []
    with NetSource("udp://127.0.0.1:0") as src, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        t_ms = 0.0
        for k, kind in enumerate(plan):
            t_ms += 10.0
            good = record(t_ms, features(k), features(k + 1))
            if kind == "good":
                data = good
                good_t.append(t_ms)
            elif kind == "undecodable":
                data = good[:20] + bytes([rng.randrange(0x80, 0x100)]) + good[20:]
            elif kind == "malformed":
                tokens = good.split()
                tokens[rng.randrange(len(tokens))] = rng.choice([b"x1", b"1..2", b"--3", b"0x1G", b"1e"])
                data = b" ".join(tokens)
            elif kind == "wrong_count":
                tokens = good.split()
                data = b" ".join(tokens[:rng.randrange(1, len(tokens))] if rng.random() < 0.5
                                 else tokens + [b"1"] * rng.randint(1, 5))
            elif kind == "too_long":
                data = good + b" " + b"1" * 9000
            elif kind == "nonfinite_side":
                tokens = good.split()
                tokens[rng.randrange(1, len(tokens))] = rng.choice([b"nan", b"inf", b"-inf", b"1e999"])
                data = b" ".join(tokens)
            elif kind == "nan_time":
                tokens = good.split()
                tokens[0] = rng.choice([b"nan", b"inf"])
                data = b" ".join(tokens)
            elif kind == "huge_time":
                tokens = good.split()
                tokens[0] = rng.choice([b"1e300", b"-9e18", b"123456789012345678901234567890"])
                data = b" ".join(tokens)
            elif kind == "huge_value":  # finite as text, beyond float32
                tokens = good.split()
                tokens[rng.randrange(1, len(tokens))] = rng.choice([b"1e39", b"-3.5e38"])
                data = b" ".join(tokens)
            else:
                data = rng.choice([b"", b"   ", b"\n\n"])
            tx.sendto(data, src.address)
            if k % 200 == 0:
                time.sleep(0.005)
        # a burst after a silence of 0.7 s: 400 ms of records at once (one datagram of 40 lines, as a
        # forwarder that held them back would send)
        time.sleep(0.7)
        burst = []
        for j in range(40):
            t_ms += 10.0
            burst.append(record(t_ms, features(j), features(j)))
            good_t.append(t_ms)
        tx.sendto(b"\n".join(burst), src.address)
        got = drain(src)
        stats = src.stats()
    assert stats.undecodable == expected["undecodable"]
    assert stats.malformed == expected["malformed"] + expected["huge_time"]
    assert stats.wrong_count == expected["wrong_count"] and stats.too_long == expected["too_long"]
    # one bad value withholds one side; a bad timestamp withholds the record
    assert stats.nonfinite == expected["nonfinite_side"] + expected["nan_time"] + expected["huge_value"]
    assert stats.records == len(plan) + 40 - expected["empty"]  # blank datagrams hold no record
    assert stats.bursts >= 1 and stats.silences >= 1 and stats.silent_s >= 0.6
    # the other side of a record with one bad value is good
    assert len(got) == 2 * len(good_t) + expected["nonfinite_side"] + expected["huge_value"]
    assert all(np.isfinite(s.features()).all() for s in got)
    by_side = {side: [s.t_us for s in got if s.side == side] for side in "LR"}
    assert all(all(b > a for a, b in zip(t, t[1:])) for t in by_side.values())
    note = stats.note()
    for word in ("undecodable", "malformed", "wrong count", "too long", "nonfinite", "bursts", "silences"):
        assert word in note
    print(f"fuzz counts: {expected}, bursts {stats.bursts}, silences {stats.silences}, delivered {len(got)}")


def test_an_unknowable_timestamp_unit_fails_in_one_line() -> None:
    with NetSource("udp://127.0.0.1:0") as src, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for k in range(8):
            tx.sendto(DEFAULT_MAP.format(k * 7_000_000, features(k), features(k), unit_us=1.0).encode(), src.address)
        with pytest.raises(BridgeError, match=r"timestamps step by 7e\+06 units.*timestamp\[ms\]") as err:
            src.get(timeout=2.0)
        assert "\n" not in str(err.value)
