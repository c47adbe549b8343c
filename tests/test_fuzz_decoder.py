"""Randomised corrupted streams through Decoder (10 000+) and through SerialSource on loop://.

"Intact" frame: its COBS body (the bytes between its two delimiters) arrives unmodified with a
0x00 (or the start of the stream) right before it and a 0x00 right after it, and its payload
is finite. Expected: every intact frame is delivered exactly once, in stream order, and nothing
else is (so duplicated frames are delivered as often as they arrive intact: the decoder is a
framing layer; SerialSource's sequence check is what removes duplicates).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from firmware_bridge import Sample
from firmware_bridge.protocol import MAX_CHUNK, Decoder, encode
from firmware_bridge.serial_source import SerialSource

STREAMS = 20_000


def random_sample(rng: np.random.Generator, i: int) -> Sample:
    values = rng.normal(0, 50, 25).astype(np.float32)
    if rng.random() < 0.2:  # arbitrary finite bit patterns too
        bits = rng.integers(0, 2**32, 25, dtype=np.uint64).astype(np.uint32)
        bits[(bits >> 23) & 0xFF == 0xFF] &= np.uint32(0xBF7FFFFF)
        values = bits.view(np.float32)
    if rng.random() < 0.05:  # a sensor fault: NaN or Inf somewhere
        values[rng.integers(0, 25)] = rng.choice([np.nan, np.inf, -np.inf])
    seqs = [int(rng.integers(0, 65536)), 65535 - int(rng.integers(0, 3)), int(rng.integers(0, 3))]
    times = [int(rng.integers(0, 2**40)), 2**32 - 1, 2**32, 2**64 - 1 - int(rng.integers(0, 9)), 0]
    # Picked as Python ints: numpy's choice would round 2**64 - 1 through float64.
    seq, t_us = seqs[int(rng.integers(0, 3))], times[int(rng.integers(0, 5))]
    return Sample("LR"[i % 2], seq, t_us, values[0:16].copy(), values[16:19].copy(), values[19:22].copy(),
                  float(values[22]), values[23:25].copy())


def finite(s: Sample) -> bool:
    return bool(np.isfinite(s.features()).all())


@dataclass
class Stream:
    data: bytes
    frames: List[Tuple[int, int, int]]  # (segment start offset, segment length, pool index)


def mutate(wire: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(wire)
    kind = rng.integers(0, 8)
    if kind == 0:  # bit flips anywhere, delimiters included
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:  # truncated: the device reset mid-frame
        del b[int(rng.integers(1, len(b))):]
    elif kind == 2:  # joined mid-frame
        del b[:int(rng.integers(1, len(b)))]
    elif kind == 3:  # a byte lost
        del b[int(rng.integers(0, len(b)))]
    elif kind == 4:  # a byte gained
        b.insert(int(rng.integers(0, len(b) + 1)), int(rng.integers(0, 256)))
    elif kind == 5:  # leading delimiter lost (intact anyway when the previous frame ended cleanly)
        del b[0]
    elif kind == 6:  # trailing delimiter lost
        del b[-1]
    else:  # a burst of noise over part of the frame
        start = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, 20))
        b[start:start + n] = rng.integers(0, 256, min(n, len(b) - start), dtype=np.uint8).tobytes()
    return bytes(b)


def noise(rng: np.random.Generator) -> bytes:
    r = rng.random()
    if r < 0.05:  # longer than any frame, no delimiter: the over-long path
        return rng.integers(1, 256, int(rng.integers(MAX_CHUNK, 2 * MAX_CHUNK)), dtype=np.uint8).tobytes()
    raw = rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8)
    if r < 0.5:
        raw[raw == 0] = 1  # no delimiter: it glues onto its neighbours
    return raw.tobytes()


def make_stream(rng: np.random.Generator, wires: List[bytes], pick) -> Stream:
    out = bytearray()
    frames = []
    for _ in range(int(rng.integers(1, 12))):
        if rng.random() < 0.15:
            out += noise(rng)
            continue
        index = pick()
        wire = wires[index]
        segment = wire if rng.random() < 0.6 else mutate(wire, rng)
        frames.append((len(out), len(segment), index))
        out += segment
        if rng.random() < 0.05:  # duplicated frame
            frames.append((len(out), len(segment), index))
            out += segment
    return Stream(bytes(out), frames)


def intact(stream: Stream, wires: List[bytes], pool: List[Sample]) -> Tuple[List[Sample], int]:
    """The samples a correct decoder must deliver, and how many intact frames carry NaN/Inf."""
    data = stream.data
    delivered, non_finite = [], 0
    for start, length, index in stream.frames:
        body = wires[index][1:-1]
        at = data.find(body, start, start + length)
        if at < 0:
            continue  # the body itself was modified
        end = at + len(body)
        if (at == 0 or data[at - 1] == 0) and end < len(data) and data[end] == 0:
            if finite(pool[index]):
                delivered.append(pool[index])
            else:
                non_finite += 1
    return delivered, non_finite


def feed_in_pieces(decoder: Decoder, data: bytes, rng: np.random.Generator) -> List[Sample]:
    if rng.random() < 0.02:
        cuts = list(range(1, len(data)))  # byte by byte
    else:
        cuts = sorted(rng.integers(0, len(data) + 1, int(rng.integers(0, 8))).tolist())
    out: List[Sample] = []
    last = 0
    for cut in [*cuts, len(data)]:
        out += decoder.feed(data[last:cut])
        last = cut
    return out


def test_twenty_thousand_corrupted_streams_through_the_decoder() -> None:
    rng = np.random.default_rng(20240601)
    pool = [random_sample(rng, i) for i in range(3000)]
    wires = [encode(s) for s in pool]
    totals = {"intact": 0, "rejected": 0}
    for _ in range(STREAMS):
        # Random picks: repeats are duplicates, any order is a reordering, wild seq/t are wraps and jumps.
        stream = make_stream(rng, wires, lambda: int(rng.integers(0, len(pool))))
        expected, non_finite = intact(stream, wires, pool)
        decoder = Decoder()
        got = feed_in_pieces(decoder, stream.data, rng)  # no exception may escape
        assert got == expected
        for g, e in zip(got, expected):  # bit for bit, not just equal as floats
            assert np.array_equal(g.features().view(np.uint32), e.features().view(np.uint32))
        assert decoder.stats.non_finite == non_finite
        decoder.reset()
        nonzero = len(stream.data) - stream.data.count(0)
        assert decoder.stats.bytes_skipped + 117 * len(got) == nonzero  # every byte accounted for
        totals["intact"] += len(expected)
        totals["rejected"] += decoder.stats.rejected
    assert totals["intact"] > 40_000 and totals["rejected"] > 20_000  # both paths well exercised


def test_one_decoder_across_many_streams_keeps_its_promises() -> None:
    rng = np.random.default_rng(7)
    pool = [random_sample(rng, i) for i in range(500)]
    wires = [encode(s) for s in pool]
    parts, frames = [], []
    offset = 0
    for _ in range(500):
        s = make_stream(rng, wires, lambda: int(rng.integers(0, len(pool))))
        frames += [(start + offset, length, index) for start, length, index in s.frames]
        parts.append(s.data)
        offset += len(s.data)
    whole = Stream(b"".join(parts), frames)
    expected, _ = intact(whole, wires, pool)
    decoder = Decoder()
    assert feed_in_pieces(decoder, whole.data, rng) == expected


def sequential_pool(rng: np.random.Generator, n: int) -> List[Sample]:
    """Two insoles counting up from near the 16-bit wrap, 100 Hz, with forward clock jumps."""
    out = []
    t = 1_000_000
    for i in range(n):
        if rng.random() < 0.01:
            t += int(rng.integers(100_000, 900_000))  # a clock jump (forward, under the reset threshold)
        for side in "LR":
            s = random_sample(rng, 0)
            out.append(Sample(side, (65000 + i) & 0xFFFF, t, s.pressure, s.acc, s.gyro, s.force, s.cop))
        t += 10_000
    return out


def source_model(decoded: List[Sample]) -> Tuple[List[Sample], int, int]:
    """What SerialSource must make of the decoder's output: (delivered, drops, stale)."""
    last: Dict[str, Optional[int]] = {"L": None, "R": None}
    delivered, drops, stale = [], 0, 0
    for s in decoded:
        previous = last[s.side]
        ahead = 1 if previous is None else (s.seq - previous) % 65536
        if ahead == 0 or ahead >= 32768:
            stale += 1
            continue
        drops += ahead - 1
        last[s.side] = s.seq
        delivered.append(s)
    return delivered, drops, stale


def test_corrupted_streams_through_serial_source_on_loop() -> None:
    rng = np.random.default_rng(99)
    pool = sequential_pool(rng, 2500)
    wires = [encode(s) for s in pool]
    cursor = [0]

    def next_index() -> int:
        # Mostly the next frame; sometimes a step back (reordered, duplicated) or a skip (lost).
        step = int(rng.choice([1, 1, 1, 1, 1, 1, 0, -1, -3, 2, 5]))
        cursor[0] = int(np.clip(cursor[0] + step, 0, len(pool) - 1))
        return cursor[0]

    parts, frames, offset = [], [], 0
    while cursor[0] < len(pool) - 1 and len(parts) < 1000:
        s = make_stream(rng, wires, next_index)
        frames += [(start + offset, length, index) for start, length, index in s.frames]
        parts.append(s.data)
        offset += len(s.data)
    parts.append(b"\x00")  # ends the last chunk, as the next frame's delimiter would
    whole = Stream(b"".join(parts), frames)
    decoded, _ = intact(whole, wires, pool)
    expected, drops, stale = source_model(decoded)

    with SerialSource("loop://") as src:
        src.write(whole.data)
        got: List[Sample] = []
        deadline = time.monotonic() + 20
        while len(got) < len(expected) and time.monotonic() < deadline:
            sample = src.get(timeout=0.1)
            if sample is not None:
                got.append(sample)
        assert src.get(timeout=0.2) is None  # nothing beyond the expected
        stats = src.stats()
    assert len(expected) > 1500
    assert got == expected
    assert (stats.drops, stats.stale, stats.resets) == (drops, stale, 0)
    assert stats.samples == len(expected) and stats.crc_errors > 0
