"""Resampling device samples to 30 Hz frames: counts, values, gaps, and streaming == batch."""
from __future__ import annotations

from typing import Iterable, List, Optional, Sequence

import numpy as np
import pytest

from firmware_bridge import BridgeError
from firmware_bridge.features import FEATURES_PER_SIDE
from firmware_bridge.opengo import read_opengo
from firmware_bridge.resample import (
    Flag,
    Frame,
    FrameAssembler,
    Gap,
    Resampled,
    resample_samples,
)
from firmware_bridge.samples import Sample

SLOPES = np.linspace(-3.0, 5.0, FEATURES_PER_SIDE)  # per feature, units per second
OFFSETS = np.linspace(10.0, 20.0, FEATURES_PER_SIDE)


def ramp_value(side: str, t_s: float) -> np.ndarray:
    """Feature values that grow linearly in time (right side offset so sides differ)."""
    shift = 0.0 if side == "L" else 100.0
    return (OFFSETS + shift + SLOPES * t_s).astype(np.float32)


def make_sample(side: str, seq: int, t_us: int, values: np.ndarray) -> Sample:
    return Sample(side=side, seq=seq % 65536, t_us=t_us, pressure=values[0:16].copy(),
                  acc=values[16:19].copy(), gyro=values[19:22].copy(), force=float(values[22]),
                  cop=values[23:25].copy())


def ramp_stream(rate_hz: float, duration_s: float, start_us: Sequence[int] = (0, 0),
                lost: Optional[dict] = None, end_s: Optional[dict] = None) -> List[Sample]:
    """Both sides ticking at rate_hz, L before R at equal times; `lost[side]` = tick indices to drop."""
    lost = lost or {}
    end_s = end_s or {}
    n = int(round(duration_s * rate_hz)) + 1
    out: List[Sample] = []
    for k in range(n):
        for side, start in zip("LR", start_us):
            t_us = start + int(round(k * 1e6 / rate_hz))
            if k in lost.get(side, ()) or t_us > end_s.get(side, np.inf) * 1e6:
                continue
            out.append(make_sample(side, k, t_us, ramp_value(side, t_us / 1e6)))
    return sorted(out, key=lambda s: (s.t_us, s.side))


def stream(samples: Iterable[Sample], rate: float = 30.0, max_gap_s: float = 0.2) -> tuple:
    assembler = FrameAssembler(rate=rate, max_gap_s=max_gap_s)
    frames: List[Frame] = []
    for sample in samples:
        frames += assembler.push(sample)
    frames += assembler.flush()
    return frames, assembler


def assert_same(frames: List[Frame], batch: Resampled) -> None:
    """Streaming frames equal the batch result bit for bit (times, features, flags)."""
    assert len(frames) == len(batch.t_s)
    assert np.array_equal(np.array([f.t_s for f in frames]), batch.t_s)
    got = np.stack([f.features for f in frames]) if frames else np.zeros((0, 50), np.float32)
    assert got.dtype == np.float32
    assert np.array_equal(got, batch.features, equal_nan=True)
    assert np.array_equal(np.array([f.flags for f in frames], np.uint8).reshape(-1, 2), batch.flags)


def test_100hz_ramp_to_30hz_counts_times_and_values() -> None:
    samples = ramp_stream(100.0, 2.0)  # t = 0 .. 2.00 s
    batch = resample_samples(samples)
    assert len(batch.t_s) == 61  # 0, 1/30, ..., 2.0
    assert np.allclose(batch.t_s, np.arange(61) / 30.0, atol=1e-12)
    for side, block in (("L", slice(0, 25)), ("R", slice(25, 50))):
        expected = np.stack([ramp_value(side, t) for t in batch.t_s])
        assert np.allclose(batch.features[:, block], expected, atol=2e-5, rtol=1e-6)
    assert np.all(batch.flags == Flag.VALID)
    assert batch.gaps == []
    frames, _ = stream(samples)
    assert_same(frames, batch)


@pytest.mark.parametrize("rate_hz", [25.0, 50.0, 73.0, 120.0])
def test_any_device_rate(rate_hz: float) -> None:
    samples = ramp_stream(rate_hz, 3.0)
    batch = resample_samples(samples)
    assert len(batch.t_s) == 91
    expected = np.stack([ramp_value("R", t) for t in batch.t_s])
    assert np.allclose(batch.features[:, 25:], expected, atol=5e-5, rtol=1e-6)
    frames, _ = stream(samples)
    assert_same(frames, batch)


def test_other_output_rate() -> None:
    batch = resample_samples(ramp_stream(100.0, 1.0), rate=60.0)
    assert len(batch.t_s) == 61
    assert np.allclose(np.diff(batch.t_s), 1 / 60)


def test_both_sides_on_one_clock_with_an_offset_start() -> None:
    # the right insole starts 40 ms later: frames use the earliest sample as t0, and the right
    # side's first frames hold its first sample (a short lead gap, flagged FILLED)
    samples = ramp_stream(100.0, 1.0, start_us=(0, 40_000))
    batch = resample_samples(samples)
    assert batch.t_s[0] == 0.0
    lead = batch.t_s < 0.04
    assert np.all(batch.flags[lead, 1] == Flag.FILLED)
    assert np.all(batch.flags[~lead, 1] == Flag.VALID)
    assert np.array_equal(batch.features[0, 25:], ramp_value("R", 0.04))
    # between 40 ms ticks the right side is interpolated on the shared clock
    k = 10  # t = 1/3 s
    assert np.allclose(batch.features[k, 25:], ramp_value("R", k / 30), atol=5e-5)
    frames, _ = stream(samples)
    assert_same(frames, batch)


def test_short_gap_is_interpolated_and_flagged_filled() -> None:
    lost = {"L": set(range(50, 56))}  # 60 ms without left samples, t = 0.50 .. 0.55
    samples = ramp_stream(100.0, 2.0, lost=lost)
    batch = resample_samples(samples)
    inside = (batch.t_s > 0.49) & (batch.t_s < 0.56)
    assert inside.sum() == 2  # frames at 0.5 and 0.5333
    assert np.all(batch.flags[inside, 0] == Flag.FILLED)
    assert np.all(batch.flags[~inside, 0] == Flag.VALID)
    assert np.all(batch.flags[:, 1] == Flag.VALID)
    # linear interpolation across the gap keeps a ramp exact
    expected = np.stack([ramp_value("L", t) for t in batch.t_s[inside]])
    assert np.allclose(batch.features[inside, :25], expected, atol=5e-5)
    assert batch.gaps == []
    frames, assembler = stream(samples)
    assert_same(frames, batch)
    assert assembler.gaps == []


def test_long_gap_is_missing_and_reported() -> None:
    lost = {"R": set(range(100, 150))}  # no right samples for 0.5 s: last at 0.99, next at 1.50
    samples = ramp_stream(100.0, 3.0, lost=lost)
    batch = resample_samples(samples, max_gap_s=0.2)
    inside = (batch.t_s > 0.99) & (batch.t_s < 1.50)
    assert inside.sum() == 15
    assert np.all(batch.flags[inside, 1] == Flag.MISSING)
    assert np.all(np.isnan(batch.features[inside, 25:]))
    assert np.all(batch.flags[~inside, 1] == Flag.VALID)
    assert not np.isnan(batch.features[:, :25]).any()
    assert batch.gaps == [Gap("R", 0.99, 1.5)]
    frames, assembler = stream(samples)
    assert_same(frames, batch)
    assert assembler.gaps == batch.gaps
    # with a longer tolerance the same hole is only FILLED
    relaxed = resample_samples(samples, max_gap_s=0.6)
    assert np.all(relaxed.flags[inside, 1] == Flag.FILLED) and relaxed.gaps == []


def test_silent_side_does_not_stall_the_stream() -> None:
    # the right insole dies at 1.0 s: frames keep coming (right MISSING) while the left streams
    samples = ramp_stream(100.0, 3.0, end_s={"R": 1.0})
    assembler = FrameAssembler()
    emitted = 0
    for sample in samples:
        emitted += len(assembler.push(sample))
    # before flush, frames reach to within max_gap_s (+ one frame) of the newest sample
    assert emitted >= int((3.0 - 0.2) * 30) - 1
    frames = assembler.flush()
    assert frames  # the last frames are decided at flush
    batch = resample_samples(samples)
    assert np.all(batch.flags[batch.t_s > 1.2, 1] == Flag.MISSING)
    assert batch.gaps == [Gap("R", 1.0, 3.0)]
    assert assembler.gaps == batch.gaps


def test_edges_trailing_short_gap_held_and_absent_side() -> None:
    samples = ramp_stream(100.0, 1.0, end_s={"L": 0.9})  # left stops 100 ms before the end
    batch = resample_samples(samples)
    tail = batch.t_s > 0.9
    assert np.all(batch.flags[tail, 0] == Flag.FILLED)
    assert np.array_equal(batch.features[-1, :25], ramp_value("L", 0.9))
    frames, _ = stream(samples)
    assert_same(frames, batch)

    only_right = [s for s in samples if s.side == "R"]
    batch = resample_samples(only_right)
    assert np.all(batch.flags[:, 0] == Flag.MISSING) and np.all(batch.flags[:, 1] == Flag.VALID)
    assert batch.gaps == [Gap("L", 0.0, 1.0)]
    frames, assembler = stream(only_right)
    assert_same(frames, batch)
    assert assembler.gaps == batch.gaps


def test_sequence_wrap_is_not_a_lost_sample() -> None:
    samples = ramp_stream(100.0, 1.0)
    for s in samples:
        s.seq = (s.seq + 65500) % 65536  # wraps at tick 36
    batch = resample_samples(samples)
    assert np.all(batch.flags == Flag.VALID)


def test_duplicates_reordering_and_nan_are_dropped() -> None:
    clean = ramp_stream(100.0, 1.0)
    dirty: List[Sample] = []
    for i, s in enumerate(clean):
        dirty.append(s)
        if i % 7 == 3:
            dirty.append(s)  # duplicate
        if i % 11 == 5 and i > 2:
            dirty.append(clean[i - 2])  # an old sample again (reordered)
    bad = make_sample("L", 999, clean[-1].t_us + 10_000, ramp_value("L", 2.0))
    bad.acc[1] = np.nan
    dirty.append(bad)
    frames, assembler = stream(dirty)
    assert_same(frames, resample_samples(clean))
    assert assembler.dropped == (len(dirty) - len(clean))
    assert_same(frames, resample_samples(dirty))


def test_equal_times_in_either_side_order() -> None:
    samples = ramp_stream(100.0, 1.0, lost={"L": {20, 21}, "R": {40}})
    right_first = sorted(samples, key=lambda s: (s.t_us, s.side != "R"))
    frames, _ = stream(right_first)
    assert_same(frames, resample_samples(samples))


@pytest.mark.parametrize("seed", range(12))
def test_random_losses_stream_equals_batch(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rate = float(rng.choice([50.0, 100.0, 200.0]))
    n = int(4.0 * rate)
    lost = {side: set(np.nonzero(rng.random(n + 1) < rng.uniform(0.0, 0.3))[0].tolist()) for side in "LR"}
    if seed % 3 == 0:  # plus one long hole on a random side
        start = int(rng.integers(0, n - 60))
        lost["LR"[seed % 2]] |= set(range(start, start + int(0.4 * rate)))
    samples = ramp_stream(rate, 4.0, start_us=(0, int(rng.integers(0, 30_000))), lost=lost)
    max_gap_s = float(rng.uniform(0.03, 0.3))
    batch = resample_samples(samples, max_gap_s=max_gap_s)
    frames, assembler = stream(samples, max_gap_s=max_gap_s)
    assert_same(frames, batch)
    assert assembler.gaps == batch.gaps


def test_real_recordings_stream_equals_batch(recordings_dir) -> None:
    for name in ("opengo_walk_fast.txt", "opengo_walk_normal.txt"):
        for trim in (True, False):
            recording = read_opengo(recordings_dir / name, trim=trim)
            batch = recording.resampled()
            frames, assembler = stream(recording.samples())
            assert_same(frames, batch)
            assert assembler.gaps == batch.gaps
            assert np.array_equal(recording.frames(), batch.features, equal_nan=True)


def test_real_recording_flags_where_cells_are_empty(recordings_dir) -> None:
    recording = read_opengo(recordings_dir / "opengo_walk_fast.txt")
    batch = recording.resampled()
    # independent expectation: a frame is FILLED for a side when the real samples around it
    # are more than one tick apart (the export has empty cells between them)
    for col in range(2):
        t = recording.t_s[recording.valid[:, col]]
        after = np.searchsorted(t, batch.t_s - 1e-9)
        before = np.clip(after - 1, 0, None)
        exact = np.isclose(t[np.clip(after, 0, len(t) - 1)], batch.t_s, atol=1e-9)
        spans_hole = (t[np.clip(after, 0, len(t) - 1)] - t[before]) > 0.015
        expected = np.where(spans_hole & ~exact, Flag.FILLED, Flag.VALID)
        assert np.array_equal(batch.flags[:, col], expected)
    assert (batch.flags == Flag.FILLED).sum() == 3  # two in the 60 ms left hole, one at 6.46 s
    # a VALID frame between two rows is their linear interpolation, read straight from the text
    k = 5  # t = 0.6 + 5/30 = 0.7667, between rows 0.76 and 0.77
    rows = {round(float(x), 2): i for i, x in enumerate(recording.t_s)}
    a, b = recording.raw[rows[0.76]], recording.raw[rows[0.77]]
    w = (batch.t_s[k] - 0.76) / 0.01
    assert np.allclose(batch.features[k], a + w * (b - a), atol=1e-4)


def test_bad_arguments_and_use_after_flush() -> None:
    with pytest.raises(BridgeError, match="rate"):
        FrameAssembler(rate=0.0)
    with pytest.raises(BridgeError, match="max_gap_s"):
        resample_samples([], max_gap_s=-1.0)
    assembler = FrameAssembler()
    assert assembler.flush() == []
    with pytest.raises(BridgeError, match="after flush"):
        assembler.push(make_sample("L", 0, 0, ramp_value("L", 0.0)))
    with pytest.raises(BridgeError, match="side"):
        FrameAssembler().push(make_sample("X", 0, 0, ramp_value("L", 0.0)))
    empty = resample_samples([])
    assert empty.features.shape == (0, 50) and empty.gaps == []
