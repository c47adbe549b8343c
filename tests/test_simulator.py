"""`s2m simulate`: a real subprocess on a real pty, read back through SerialSource."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import List

import numpy as np
import pytest
from opengo_files import split_export, write_export

from firmware_bridge import BridgeError
from firmware_bridge.frames import FramePipeline, frame_table
from firmware_bridge.opengo import read_opengo
from firmware_bridge.protocol import encode
from firmware_bridge.resample import Flag
from firmware_bridge.serial_source import SerialSource
from firmware_bridge.simulator import FaultInjector, Faults, Unplug, parse_faults
from s2m_embedded.inputs import load_input

S2M = [sys.executable, "-m", "s2m_embedded.cli"]  # the `s2m` command, whatever PATH holds

WALK = "opengo_walk_normal.txt"


def start(*args: str, cli: bool = False) -> subprocess.Popen:
    command = [*S2M, "simulate"] if cli else [sys.executable, "-m", "firmware_bridge.simulator"]
    return subprocess.Popen([*command, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def close_when_finished(src: SerialSource, proc: subprocess.Popen, timeout: float = 60) -> threading.Thread:
    """End the source's iteration once the simulator has exited (it drains the pty before it does)."""

    def watch() -> None:
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
        time.sleep(0.3)  # the last bytes are in the host's hands; let the reader decode them
        src.close()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def frame_arrays(frames: list) -> tuple:
    features = np.stack([f.features for f in frames])
    flags = np.array([[int(x) for x in f.flags] for f in frames])
    return features, flags


def test_replay_at_speed_20_gives_the_recordings_frames(recordings_dir: Path) -> None:
    path = recordings_dir / WALK
    proc = start(str(path), "--speed", "20", cli=True)
    device = proc.stdout.readline().strip()
    assert device.startswith("/dev/pts/")
    t0 = time.monotonic()
    src = SerialSource(device)
    close_when_finished(src, proc)
    features, flags = frame_arrays(list(src.frames()))
    elapsed = time.monotonic() - t0
    expected, expected_flags = read_opengo(path, trim=False).frames(return_flags=True)
    assert features.shape == expected.shape == (526, 50)  # 0.0 to 17.5 s at 30 Hz
    assert np.array_equal(features, expected, equal_nan=True)
    assert np.array_equal(flags, expected_flags)
    stats = src.stats()
    recording = read_opengo(path, trim=False)  # every row, the one-sided ones too, as replay reads it
    assert stats.samples == int(recording.valid.sum())
    assert stats.crc_errors == 0 and stats.rejected == 0 and stats.reconnects == 0
    assert 16.9 / 20 < elapsed < 10  # paced: 17.5 s of recording at 20x
    assert proc.wait() == 0
    assert "sent 3424 frames, lost 0" in proc.stderr.read()


def test_an_export_whose_insole_starts_late_is_sent_whole_and_gives_replays_frames(recordings_dir: Path,
                                                                                    tmp_path: Path) -> None:
    meta, names, rows = split_export(recordings_dir / WALK)
    cut = [list(r) for r in rows]
    for r in cut:
        t = float(r[0])
        if t < 1.2:
            r[26:51] = [""] * 25  # right switched on 1.2 s late
        if t > 16.8:
            r[1:26] = [""] * 25  # left switched off 0.7 s early
    path = write_export(tmp_path / "late_right.txt", meta, names, cut)
    expected = list(read_opengo(path, trim=False).samples())
    proc = start(str(path), "--speed", "20", cli=True)
    src = SerialSource(proc.stdout.readline().strip())
    close_when_finished(src, proc)
    got = list(src)
    assert proc.wait() == 0
    assert f"sent {len(expected)} frames, lost 0" in proc.stderr.read()
    assert got == expected  # the one-sided rows too: the right side simply starts later
    first_right = next(s.t_us for s in got if s.side == "R")
    leading = [s for s in got if s.t_us < first_right]
    assert first_right >= 1_200_000 and {s.side for s in leading} == {"L"}
    assert len(leading) > 60  # the left insole's from 0.5 s (its own late start) to 1.2 s, at 100 Hz less empty cells
    # what `s2m run` makes of the stream (its frame pipeline) is what `s2m replay` makes of the file
    pipeline = FramePipeline()
    live = frame_table([f for s in got for f in pipeline.push(s)] + pipeline.flush(), pipeline.filler)
    offline = load_input(path).frames
    assert len(live) == len(offline) > 500
    np.testing.assert_array_equal(live.t_s, offline.t_s)
    np.testing.assert_array_equal(live.features, offline.features)
    np.testing.assert_array_equal(live.flags, offline.flags)
    assert live.held == offline.held > 0 and live.dropped == offline.dropped == 0


def test_one_port_per_side(recordings_dir: Path) -> None:
    path = recordings_dir / WALK
    proc = start(str(path), "--speed", "40", "--split")
    left, right = proc.stdout.readline().strip(), proc.stdout.readline().strip()
    assert left != right
    src = SerialSource(left, url_right=right)
    close_when_finished(src, proc)
    features, _ = frame_arrays(list(src.frames()))
    assert np.array_equal(features, read_opengo(path, trim=False).frames(), equal_nan=True)
    assert src.stats().wrong_port == 0


def test_unplug_and_replug_through_the_link(recordings_dir: Path, tmp_path: Path) -> None:
    path = recordings_dir / WALK
    link = tmp_path / "insole"
    proc = start(str(path), "--speed", "10", "--faults", "unplug=6:2", "--link", str(link))
    first = proc.stdout.readline().strip()
    assert os.readlink(link) == first
    src = SerialSource(str(link), backoff=(0.01, 0.05))
    close_when_finished(src, proc)
    frames = list(src.frames())
    second = proc.stdout.readline().strip()
    assert second.startswith("/dev/pts/")  # printed on replug (the number may be reused)
    assert not link.exists()  # removed at exit
    features, flags = frame_arrays(frames)
    expected, expected_flags = read_opengo(path, trim=False).frames(return_flags=True)
    assert len(frames) == len(expected)
    stats, gaps = src.stats(), src.gaps
    assert stats.reconnects == 1
    lost = {g.side: g for g in gaps if g.reason == "reconnect"}
    assert set(lost) == {"L", "R"}
    assert all(200 <= g.missing <= 600 for g in lost.values())  # 2 s unplugged + the time to reopen
    t = np.array([f.t_s for f in frames])
    gap = (t > 6.25) & (t < 7.75)  # T counts from the first sample, at 0.0 s (the left insole's only)
    assert np.all(flags[gap] == Flag.MISSING)
    missing = np.all(flags == Flag.MISSING, axis=1).sum()
    assert 2.0 * 30 * 0.8 <= missing <= 6 * 30
    # Every frame built from consecutive device samples is the recording's frame, before and after.
    assert np.array_equal(flags[t < 5.5], expected_flags[t < 5.5])
    valid = np.all(flags == Flag.VALID, axis=1)
    assert valid[t > 10].sum() > 0.9 * np.all(expected_flags == Flag.VALID, axis=1)[t > 10].sum()
    assert np.array_equal(features[valid], expected[valid])


def test_faults_are_caught_and_nothing_corrupt_gets_through(recordings_dir: Path) -> None:
    path = recordings_dir / WALK
    spec = "drop=0.02,flip=0.0005,garbage=0.02,truncate=0.01,dup=0.02"
    proc = start(str(path), "--speed", "0", "--faults", spec, "--seed", "3")
    src = SerialSource(proc.stdout.readline().strip())
    close_when_finished(src, proc)
    got = list(src)
    stats = src.stats()
    sent = {(s.side, s.seq): s for s in read_opengo(path, trim=False).samples()}
    assert all(g == sent[(g.side, g.seq)] for g in got)  # every delivered sample is a sent one, exactly
    assert len({(g.side, g.seq) for g in got}) == len(got)  # duplicates removed
    assert 0.85 * len(sent) < len(got) < 0.99 * len(sent)
    assert stats.crc_errors > 0 and stats.rejected > stats.crc_errors and stats.stale > 0 and stats.drops > 0
    assert proc.wait() == 0


def test_synthetic_loop_until_terminated(tmp_path: Path) -> None:
    link = tmp_path / "dev"
    proc = start("--synthetic", "1", "--speed", "10", "--loop", "--link", str(link))
    proc.stdout.readline()
    got: List = []
    with SerialSource(str(link)) as src:
        deadline = time.monotonic() + 10
        while len(got) < 500 and time.monotonic() < deadline:  # 2.5 laps of 200 samples
            s = src.get(timeout=0.5)
            if s is not None:
                got.append(s)
        stats = src.stats()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 130
    assert not link.exists()
    assert len(got) == 500 and stats.drops == 0 and stats.stale == 0 and stats.resets == 0
    left = [s for s in got if s.side == "L"]
    assert [s.seq for s in left] == list(range(len(left)))  # laps continue the counter
    assert np.all(np.diff([s.t_us for s in left]) == 10_000)  # and the clock


def test_stall_loses_one_sides_samples_without_a_reconnect() -> None:
    proc = start("--synthetic", "4", "--speed", "10", "--faults", "stall=1:0.5:R")
    src = SerialSource(proc.stdout.readline().strip())
    close_when_finished(src, proc)
    frames = list(src.frames())
    stats = src.stats()
    assert stats.drops_by_side == {"L": 0, "R": 50} and stats.reconnects == 0
    assert [(g.side, g.reason, g.missing) for g in src.gaps] == [("R", "drop", 50)]
    flags = frame_arrays(frames)[1]
    assert (flags[:, 1] == Flag.MISSING).sum() == 15  # 0.5 s at 30 Hz: longer than max_gap_s, not bridged
    assert np.all(flags[:, 0] == Flag.VALID)


@pytest.mark.parametrize("args,message", [
    ([], "give a RECORDING"),
    (["missing-file.txt"], "missing-file.txt"),
    (["--synthetic", "1", "--faults", "drop=2"], "bad value in 'drop=2'"),
    (["--synthetic", "1", "--faults", "melt=0.1"], "unknown fault 'melt'"),
    (["--synthetic", "1", "--speed", "-1"], "--speed"),
])
def test_cli_errors_are_one_line(args: list, message: str) -> None:
    result = subprocess.run([*S2M, "simulate", *args], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr


def test_parse_faults() -> None:
    f = parse_faults("drop=0.01, flip=0.001,unplug=5,unplug=2:0.5:r,stall=3::L")
    assert (f.drop, f.flip) == (0.01, 0.001)
    assert [(u.at_s, u.duration_s, u.side) for u in f.unplugs] == [(2.0, 0.5, "R"), (5.0, 1.0, None)]
    assert f.stalls == [Unplug(3.0, 1.0, "L")]
    assert f.stalled(3.5, "L") and not f.stalled(3.5, "R") and not f.stalled(4.0, "L")
    assert parse_faults("") == Faults()
    for bad in ("unplug=-1", "unplug=1:2:X", "flip=x", "dup"):
        with pytest.raises(BridgeError):
            parse_faults(bad)


def test_fault_injector_rates_and_reproducibility() -> None:
    from firmware_bridge import Sample

    wire = encode(Sample("L", 1, 2))
    injector = FaultInjector(parse_faults("flip=0.01"), seed=1)
    out = b"".join(injector.apply(wire) for _ in range(2000))
    flipped_bits = sum(bin(a ^ b).count("1") for a, b in zip(out, wire * 2000))
    assert len(out) == len(wire) * 2000
    assert 0.8 < flipped_bits / (0.01 * len(out)) < 1.2
    again = FaultInjector(parse_faults("flip=0.01"), seed=1)
    assert b"".join(again.apply(wire) for _ in range(2000)) == out
    dropper = FaultInjector(parse_faults("drop=0.25,dup=0.1"), seed=2)
    sizes = [len(dropper.apply(wire)) for _ in range(4000)]
    assert 0.2 < sizes.count(0) / 4000 < 0.3 and sizes.count(2 * len(wire)) > 200
