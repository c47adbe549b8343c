"""The insole serial protocol: one COBS-framed, CRC-32-checked binary frame per `Sample`.

This module is the specification (PROTOCOL.md says the same in prose; firmware/s2m_frame.c is
the C reference encoder). Version 1, all integers and floats little-endian:

    offset size  field
         0    1  version        = 1
         1    1  side           0 = left, 1 = right
         2    2  seq            uint16, +1 per sample and side, wraps 65535 -> 0
         4    8  t_us           uint64 microseconds of the device clock (never wraps in practice:
                                the firmware extends its 32-bit micros() counter by counting wraps)
        12   64  pressure[16]   float32, N/cm²
        76   12  acc[3]         float32, g, IMU frame
        88   12  gyro[3]        float32, deg/s, IMU frame
       100    4  force          float32, N
       104    8  cop[2]         float32, fraction of insole size
       112    4  crc            CRC-32 (IEEE 802.3, as zlib.crc32) of bytes 0..111

The 116 raw bytes are COBS-encoded (no 0x00 inside, 117 bytes) and sent as
`0x00 + cobs + 0x00` (119 bytes on the wire). The leading delimiter costs one byte and buys
resynchronisation on the very next frame after a truncated one; empty chunks between two
delimiters are ignored.

A received chunk is rejected (and counted, its bytes added to `bytes_skipped`) when its COBS
is malformed or it is too short, its CRC fails, its version is not 1, its length is not 116,
its side byte is not 0/1, or any payload float is NaN/Inf. Everything else becomes a Sample.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, fields
from typing import List

import numpy as np

from .errors import BridgeError
from .features import SIDES
from .samples import Sample

VERSION = 1
DELIMITER = 0x00

_HEADER = struct.Struct("<BBHQ")  # version, side, seq, t_us
_FLOATS = 25  # 16 pressures + acc[3] + gyro[3] + force + cop[2]
_CRC = struct.Struct("<I")
PAYLOAD_OFFSET = _HEADER.size  # 12
CRC_OFFSET = PAYLOAD_OFFSET + 4 * _FLOATS  # 112
FRAME_LEN = CRC_OFFSET + _CRC.size  # 116 raw bytes
WIRE_LEN = 1 + FRAME_LEN + 1 + 1  # delimiter + COBS (one overhead byte for < 254) + delimiter

# A chunk longer than this without a delimiter is noise: drop it instead of buffering forever.
MAX_CHUNK = 4 * WIRE_LEN

_SIDE_CODE = {"L": 0, "R": 1}
_UINT64_LIMIT = 1 << 64
_FLOAT_DTYPE = np.dtype("<f4")


def crc32(data: bytes) -> int:
    """CRC-32/IEEE (reflected poly 0xEDB88320, init and xorout 0xFFFFFFFF), as zlib.crc32."""
    return zlib.crc32(data) & 0xFFFFFFFF


def cobs_encode(raw: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: `raw` re-encoded without any 0x00 byte."""
    out = bytearray()
    pieces = bytes(raw).split(b"\x00")
    for i, piece in enumerate(pieces):
        # Canonical COBS: the data ends with a full 254-byte block, so no empty block follows it.
        ends_full = i == len(pieces) - 1 and len(piece) > 0 and len(piece) % 254 == 0
        # A run of 254 non-zero bytes gets code 0xFF, which implies no zero after it.
        while len(piece) >= 254:
            out.append(0xFF)
            out += piece[:254]
            piece = piece[254:]
        if not ends_full:
            out.append(len(piece) + 1)
            out += piece
    return bytes(out)


def cobs_decode(chunk: bytes) -> bytes | None:
    """Inverse of `cobs_encode`; None when a code byte points past the end of `chunk`."""
    out = bytearray()
    i, n = 0, len(chunk)
    while i < n:
        code = chunk[i]
        if code == 0:
            return None  # never produced by the encoder; delimiters are split off before
        end = i + code
        if end > n:
            return None
        out += chunk[i + 1 : end]
        if code != 0xFF and end < n:
            out.append(0)
        i = end
    return bytes(out)


def pack(sample: Sample) -> bytes:
    """The 116 raw (un-stuffed) bytes of `sample`'s frame, CRC included."""
    side = _SIDE_CODE.get(sample.side)
    if side is None:
        raise BridgeError(f"protocol.encode: side must be 'L' or 'R', got {sample.side!r}")
    seq, t_us = int(sample.seq), int(sample.t_us)
    if not 0 <= seq <= 0xFFFF:
        raise BridgeError(f"protocol.encode: seq must be 0..65535 (mask it with & 0xFFFF), got {seq}")
    if not 0 <= t_us < _UINT64_LIMIT:
        raise BridgeError(f"protocol.encode: t_us must be 0..2**64-1 microseconds, got {t_us}")
    # [25] float32 in frame order; NaN/Inf are encoded as they are (the decoder rejects them).
    payload = np.ascontiguousarray(sample.features(), dtype=_FLOAT_DTYPE).tobytes()
    body = _HEADER.pack(VERSION, side, seq, t_us) + payload
    return body + _CRC.pack(crc32(body))


def encode(sample: Sample) -> bytes:
    """One Sample as the bytes a device sends: 0x00 + COBS(frame) + 0x00."""
    return b"\x00" + cobs_encode(pack(sample)) + b"\x00"


@dataclass
class DecoderStats:
    """What the decoder saw. Every byte that is not a delimiter ends in a sample or in `bytes_skipped`."""

    samples: int = 0
    crc_errors: int = 0
    malformed: int = 0  # bad COBS, too short to hold a CRC, or an over-long chunk
    bad_version: int = 0
    bad_length: int = 0
    bad_side: int = 0
    non_finite: int = 0
    bytes_skipped: int = 0

    @property
    def rejected(self) -> int:
        """Chunks that did not become a sample."""
        return self.crc_errors + self.malformed + self.bad_version + self.bad_length + self.bad_side + (
            self.non_finite
        )

    def copy(self) -> DecoderStats:
        return DecoderStats(**{f.name: getattr(self, f.name) for f in fields(self)})


def unpack(raw: bytes) -> Sample | str:
    """A raw (un-stuffed) frame -> Sample, or the name of the DecoderStats counter it fails."""
    if len(raw) < 1 + _CRC.size:
        return "malformed"
    (crc,) = _CRC.unpack_from(raw, len(raw) - _CRC.size)
    if crc32(raw[: -_CRC.size]) != crc:
        return "crc_errors"
    if raw[0] != VERSION:
        return "bad_version"
    if len(raw) != FRAME_LEN:
        return "bad_length"
    _, side, seq, t_us = _HEADER.unpack_from(raw, 0)
    if side > 1:
        return "bad_side"
    values = np.frombuffer(raw, _FLOAT_DTYPE, _FLOATS, PAYLOAD_OFFSET).astype(np.float32)  # [25]
    if not np.isfinite(values).all():
        return "non_finite"
    return Sample(
        side=SIDES[side],
        seq=seq,
        t_us=t_us,
        pressure=values[0:16].copy(),
        acc=values[16:19].copy(),
        gyro=values[19:22].copy(),
        force=float(values[22]),
        cop=values[23:25].copy(),
    )


class Decoder:
    """Bytes in any pieces -> Samples. Keeps a partial frame across `feed` calls; never raises on data."""

    def __init__(self) -> None:
        self._pending = bytearray()  # bytes after the last delimiter
        self._overflowed = False  # inside an over-long chunk: skip to the next delimiter
        self.stats = DecoderStats()

    def feed(self, data: bytes) -> List[Sample]:
        """Decode every chunk that `data` completes; the tail waits for the next call."""
        out: List[Sample] = []
        buf = self._pending
        buf += data
        start = 0
        while True:
            end = buf.find(DELIMITER, start)
            if end < 0:
                break
            if self._overflowed:
                # The tail of an over-long chunk: its start is already counted.
                self._overflowed = False
                self.stats.bytes_skipped += end - start
            elif end > start:
                self._chunk(bytes(buf[start:end]), out)
            start = end + 1
        del buf[:start]
        if len(buf) > MAX_CHUNK:
            self._drop_overlong(len(buf))
            buf.clear()
        return out

    def reset(self) -> int:
        """Forget a partial frame (the port was reopened); returns the bytes dropped."""
        dropped = len(self._pending)
        if self._overflowed:
            self.stats.bytes_skipped += dropped
        elif dropped:
            self._count("malformed", dropped)
        self._pending.clear()
        self._overflowed = False
        return dropped

    def _drop_overlong(self, n: int) -> None:
        # One over-long chunk counts once as malformed, however many feeds it spans.
        if not self._overflowed:
            self.stats.malformed += 1
            self._overflowed = True
        self.stats.bytes_skipped += n

    def _count(self, reason: str, n: int) -> None:
        setattr(self.stats, reason, getattr(self.stats, reason) + 1)
        self.stats.bytes_skipped += n

    def _chunk(self, chunk: bytes, out: List[Sample]) -> None:
        raw = cobs_decode(chunk) if len(chunk) <= MAX_CHUNK else None
        result = unpack(raw) if raw is not None else "malformed"
        if isinstance(result, str):
            self._count(result, len(chunk))
            return
        self.stats.samples += 1
        out.append(result)


def decode_all(data: bytes) -> List[Sample]:
    """Every sample in a complete byte stream (a convenience for files and tests)."""
    return Decoder().feed(bytes(data) + b"\x00")
