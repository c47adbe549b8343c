"""The C reference encoder (firmware_bridge/firmware) against the Python decoder, bit for bit."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge import Sample
from firmware_bridge.protocol import Decoder, cobs_encode, encode

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware_bridge" / "firmware"
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
WARNINGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]

pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH")


def _compile(out: Path, flags: list) -> subprocess.CompletedProcess:
    sources = [str(FIRMWARE / "s2m_frame.c"), str(FIRMWARE / "host_encode.c")]
    return subprocess.run([CC, *WARNINGS, *flags, *sources, "-o", str(out)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def host_encode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    exe = tmp_path_factory.mktemp("firmware") / "host_encode"
    # Sanitizers catch out-of-bounds writes in the encoder; not every toolchain ships them.
    result = _compile(exe, ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"])
    if result.returncode != 0:
        result = _compile(exe, [])
    assert result.returncode == 0, result.stderr
    return exe


def _random_samples(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(n):
        # Random finite float32 bit patterns (any sign, exponent, mantissa; subnormals and -0.0 too).
        bits = rng.integers(0, 2**32, 25, dtype=np.uint64).astype(np.uint32)
        exponent = (bits >> 23) & 0xFF
        bits[exponent == 0xFF] &= np.uint32(0xBF7FFFFF)  # keep them finite
        bits[i % 25] = [0x00000000, 0x80000000, 0x00000001, 0x7F7FFFFF, 0x3F800000][i % 5]
        values = bits.view(np.float32)
        t_us = [0, 2**32 - 1, 2**32, 2**64 - 1, int(rng.integers(0, 2**63))][i % 5]
        samples.append(Sample("LR"[i % 2], int(rng.integers(0, 65536)) if i > 1 else 65535 * i, t_us,
                              values[0:16].copy(), values[16:19].copy(), values[19:22].copy(),
                              float(values[22]), values[23:25].copy()))
    return samples


def _as_text(samples: list) -> str:
    lines = []
    for s in samples:
        words = " ".join(f"{b:08x}" for b in s.features().view(np.uint32))
        lines.append(f"{'LR'.index(s.side)} {s.seq} {s.t_us} {words}")
    return "\n".join(lines) + "\n"


def test_c_frames_decode_bit_exactly_and_match_python(host_encode: Path) -> None:
    samples = _random_samples(400, seed=4)
    run = subprocess.run([str(host_encode), "frames"], input=_as_text(samples).encode(), capture_output=True)
    assert run.returncode == 0, run.stderr.decode()
    assert run.stdout == b"".join(encode(s) for s in samples)  # byte for byte
    decoder = Decoder()
    decoded = decoder.feed(run.stdout)
    assert decoder.stats.rejected == 0
    assert len(decoded) == len(samples)
    for got, sent in zip(decoded, samples):
        assert (got.side, got.seq, got.t_us) == (sent.side, sent.seq, sent.t_us)
        assert np.array_equal(got.features().view(np.uint32), sent.features().view(np.uint32))


def test_c_encoded_nan_is_rejected_by_the_decoder(host_encode: Path) -> None:
    s = _random_samples(1, seed=5)[0]
    s.gyro[1] = np.float32(np.nan)
    run = subprocess.run([str(host_encode), "frames"], input=_as_text([s]).encode(), capture_output=True)
    assert run.returncode == 0
    decoder = Decoder()
    assert decoder.feed(run.stdout) == []
    assert decoder.stats.non_finite == 1


def test_c_refuses_a_bad_side(host_encode: Path) -> None:
    line = "2 0 0 " + " ".join(["00000000"] * 25) + "\n"
    run = subprocess.run([str(host_encode), "frames"], input=line.encode(), capture_output=True)
    assert run.returncode == 3 and run.stdout == b""


def test_c_cobs_matches_python_at_block_edges(host_encode: Path) -> None:
    rng = np.random.default_rng(6)
    buffers = [b"", b"\x00", b"\x00\x00", bytes(range(1, 255)), bytes(range(1, 256)), bytes(range(0, 255)),
               bytes(range(2, 256)) + b"\x00", bytes([7]) * 508, bytes([7]) * 509 + b"\x00"]
    for n in (100, 253, 254, 255, 600):
        raw = rng.integers(1, 256, n, dtype=np.uint8)
        raw[rng.random(n) < 0.05] = 0
        buffers.append(raw.tobytes())
    text = "".join(b.hex() + "\n" for b in buffers)
    run = subprocess.run([str(host_encode), "cobs"], input=text.encode(), capture_output=True)
    assert run.returncode == 0, run.stderr.decode()
    assert run.stdout.decode().splitlines() == [cobs_encode(b).hex() for b in buffers]


def test_c_extends_a_wrapping_32_bit_clock(host_encode: Path) -> None:
    readings = [5, 4_000_000_000, 2**32 - 1, 3, 1_000, 2**31, 10]
    run = subprocess.run([str(host_encode), "extend"], input="\n".join(map(str, readings)).encode(),
                         capture_output=True)
    expected, high, last = [], 0, 0
    for r in readings:
        high += 2**32 if r < last else 0
        last = r
        expected.append(high + r)
    assert [int(x) for x in run.stdout.split()] == expected


def test_encoder_is_freestanding(tmp_path: Path) -> None:
    """What the microcontroller compiles: no libc, no malloc, no stdio (no undefined symbols)."""
    obj = tmp_path / "s2m_frame.o"
    result = subprocess.run([CC, *WARNINGS, "-ffreestanding", "-fno-builtin", "-c",
                             str(FIRMWARE / "s2m_frame.c"), "-o", str(obj)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no nm to list the object's undefined symbols")
    undefined = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True).stdout.split()
    assert undefined == []
    source = (FIRMWARE / "s2m_frame.c").read_text() + (FIRMWARE / "s2m_frame.h").read_text()
    includes = sorted({line.split()[1] for line in source.splitlines() if line.startswith("#include")})
    assert includes == ['"s2m_frame.h"', "<stddef.h>", "<stdint.h>"]
    assert "malloc(" not in source and "printf(" not in source
