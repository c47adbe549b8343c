"""The insole wire protocol: layout, COBS, CRC, decoder state and rejection rules."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge import BridgeError, Sample, protocol
from firmware_bridge.protocol import Decoder, cobs_decode, cobs_encode, decode_all, encode, pack


def make_sample(side: str = "L", seq: int = 7, t_us: int = 123_456, base: float = 1.0) -> Sample:
    return Sample(side, seq, t_us,
                  pressure=(np.arange(16, dtype=np.float32) * 0.25 + base).astype(np.float32),
                  acc=np.array([-0.19, 0.05, 0.97], np.float32),
                  gyro=np.array([-2.45, -3.43, 2.38], np.float32),
                  force=509.0,
                  cop=np.array([-0.2018, -0.0765], np.float32))


def bits(sample: Sample) -> np.ndarray:
    return sample.features().view(np.uint32)


# Canonical COBS examples (Cheshire & Baker; also listed on Wikipedia's COBS page).
COBS_CASES = [
    ("00", "0101"),
    ("0000", "010101"),
    ("001100", "01021101"),
    ("11220033", "0311220233"),
    ("11223344", "0511223344"),
    ("11000000", "0211010101"),
    (bytes(range(1, 255)).hex(), "ff" + bytes(range(1, 255)).hex()),
    (bytes(range(0, 255)).hex(), "01ff" + bytes(range(1, 255)).hex()),
    (bytes(range(1, 256)).hex(), "ff" + bytes(range(1, 255)).hex() + "02ff"),
    ((bytes(range(2, 256)) + b"\0").hex(), "ff" + bytes(range(2, 256)).hex() + "0101"),
    ((bytes(range(3, 256)) + b"\0\x01").hex(), "fe" + bytes(range(3, 256)).hex() + "0201"),
]


@pytest.mark.parametrize("raw,stuffed", COBS_CASES)
def test_cobs_matches_the_canonical_examples(raw: str, stuffed: str) -> None:
    assert cobs_encode(bytes.fromhex(raw)).hex() == stuffed
    assert cobs_decode(bytes.fromhex(stuffed)) == bytes.fromhex(raw)


def test_cobs_round_trips_random_buffers_and_never_emits_zero() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = int(rng.integers(0, 700))
        raw = rng.integers(0, 256, n, dtype=np.uint8)
        raw[rng.random(n) < 0.2] = 0  # zero-rich like float payloads
        stuffed = cobs_encode(raw.tobytes())
        assert 0 not in stuffed
        assert cobs_decode(stuffed) == raw.tobytes()


def test_cobs_decode_refuses_a_code_past_the_end() -> None:
    assert cobs_decode(bytes([0x05, 0x11, 0x22])) is None


def test_frame_layout_is_the_documented_one() -> None:
    # Built here from the spec table, independently of protocol.pack.
    s = make_sample("R", 0xBEEF, 2**40 + 5)
    body = struct.pack("<BBHQ", 1, 1, 0xBEEF, 2**40 + 5) + struct.pack("<25f", *s.features().tolist())
    expected = body + struct.pack("<I", zlib.crc32(body))
    assert len(expected) == protocol.FRAME_LEN == 116
    assert pack(s) == expected
    wire = encode(s)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert len(wire) == protocol.WIRE_LEN == 119
    assert cobs_decode(wire[1:-1]) == expected


def test_crc32_check_value() -> None:
    assert protocol.crc32(b"123456789") == 0xCBF43926  # CRC-32/ISO-HDLC check value


def test_round_trip_is_bit_exact_for_awkward_floats() -> None:
    awkward = np.array([0.0, -0.0, 1e-45, -1e-45, 1.17549435e-38, 3.4028235e38, -3.4028235e38,
                        0.1, -0.25, 6.5, 1e-7, 123456.789, 2.0**-126, 1.0 + 2.0**-23, -7.0, 509.0],
                       np.float32)
    s = Sample("L", 65535, 2**64 - 1, awkward, awkward[:3], awkward[3:6], float(awkward[7]), awkward[8:10])
    (back,) = decode_all(encode(s))
    assert (back.side, back.seq, back.t_us) == ("L", 65535, 2**64 - 1)
    assert np.array_equal(bits(back), bits(s))
    assert back.pressure.dtype == np.float32 and back.pressure.shape == (16,)


def test_decoder_keeps_state_across_any_split() -> None:
    samples = [make_sample("L" if i % 2 else "R", i, 10_000 * i, base=i) for i in range(5)]
    stream = b"".join(encode(s) for s in samples)
    for step in (1, 2, 3, 7, 50, 118, 119, 120, 333):
        d = Decoder()
        got = []
        for i in range(0, len(stream), step):
            got += d.feed(stream[i:i + step])
        assert got == samples, step
        assert d.stats.samples == 5 and d.stats.rejected == 0 and d.stats.bytes_skipped == 0


def test_garbage_before_and_between_frames_is_skipped_and_counted() -> None:
    a, b = make_sample(seq=1), make_sample(seq=2)
    noise = bytes([0x13, 0x37, 0x42]) * 5
    d = Decoder()
    assert d.feed(noise + encode(a) + b"\x99\x98" + encode(b)) == [a, b]
    assert d.stats.bytes_skipped == len(noise) + 2
    assert d.stats.rejected == 2


def test_truncated_frame_costs_only_itself() -> None:
    a, b = make_sample(seq=1), make_sample(seq=2)
    d = Decoder()
    assert d.feed(encode(a)[:60] + encode(b)) == [b]
    assert d.stats.rejected == 1


def test_stream_joined_mid_frame_resyncs_on_next_delimiter() -> None:
    a, b = make_sample(seq=1), make_sample(seq=2)
    d = Decoder()
    assert d.feed(encode(a)[40:] + encode(b)) == [b]


def _refused(raw: bytes) -> Decoder:
    d = Decoder()
    assert d.feed(b"\x00" + cobs_encode(raw) + b"\x00") == []
    return d


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def test_each_rejection_reason_is_counted() -> None:
    good = pack(make_sample())
    flipped = bytearray(good)
    flipped[20] ^= 0x04
    assert _refused(bytes(flipped)).stats.crc_errors == 1
    assert _refused(_with_crc(b"\x02" + good[1:112])).stats.bad_version == 1
    assert _refused(_with_crc(good[:100])).stats.bad_length == 1
    assert _refused(_with_crc(good[:1] + b"\x02" + good[2:112])).stats.bad_side == 1
    assert _refused(b"\x01\x02").stats.malformed == 1
    d = Decoder()
    assert d.feed(b"\x00\x05\x11\x22\x00") == []  # COBS code points past the chunk
    assert d.stats.malformed == 1


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", ["pressure", "acc", "gyro", "force", "cop"])
def test_non_finite_payload_is_rejected(field: str, bad: float) -> None:
    s = make_sample()
    if field == "force":
        s.force = bad
    else:
        getattr(s, field)[-1] = bad
    d = Decoder()
    assert d.feed(encode(s)) == []
    assert d.stats.non_finite == 1 and d.stats.samples == 0


def test_overlong_noise_is_bounded_and_counted_once() -> None:
    d = Decoder()
    noise = bytes(range(1, 256)) * 8  # no delimiter, 2040 bytes
    for i in range(0, len(noise), 100):
        assert d.feed(noise[i:i + 100]) == []
        assert len(d._pending) <= protocol.MAX_CHUNK + 100
    s = make_sample()
    assert d.feed(encode(s)) == [s]
    assert d.stats.malformed == 1
    assert d.stats.bytes_skipped == len(noise)


def test_overlong_chunk_ending_right_at_a_delimiter() -> None:
    d = Decoder()
    d.feed(b"\x07" * (protocol.MAX_CHUNK + 1))
    s = make_sample()
    assert d.feed(b"\x00" + encode(s)) == [s]


def test_reset_drops_a_partial_frame() -> None:
    s = make_sample()
    d = Decoder()
    d.feed(encode(s)[:50])
    assert d.reset() == 49  # the leading delimiter was consumed
    assert d.feed(encode(s)[50:]) == []  # the tail alone is refused
    assert d.feed(encode(s)) == [s]


@pytest.mark.parametrize("kwargs,match", [
    ({"side": "X"}, "side"),
    ({"seq": 65536}, "seq"),
    ({"seq": -1}, "seq"),
    ({"t_us": -1}, "t_us"),
    ({"t_us": 2**64}, "t_us"),
])
def test_encode_refuses_what_the_frame_cannot_carry(kwargs: dict, match: str) -> None:
    s = make_sample()
    for k, v in kwargs.items():
        setattr(s, k, v)
    with pytest.raises(BridgeError, match=match):
        encode(s)


def test_protocol_md_table_matches_the_module() -> None:
    doc = (Path(protocol.__file__).parent / "PROTOCOL.md").read_text(encoding="utf-8")
    table = [line for line in doc.splitlines() if line.startswith("|") and line[1:8].strip().isdigit()]
    rows = [line.split("|")[1:4] for line in table]
    offsets = [int(r[0]) for r in rows]
    sizes = [int(r[1]) for r in rows]
    assert [o + s for o, s in zip(offsets, sizes)][:-1] == offsets[1:]  # contiguous
    assert offsets[-1] == protocol.CRC_OFFSET and offsets[-1] + sizes[-1] == protocol.FRAME_LEN
    assert dict(zip((r[2].strip() for r in rows), offsets))["pressure[16]"] == protocol.PAYLOAD_OFFSET
    assert f"{protocol.WIRE_LEN} bytes" in doc and f"{protocol.MAX_CHUNK} bytes" in doc
