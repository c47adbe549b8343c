"""Bounded fuzzing of the parsers of untrusted files: the checkpoint reader, the bundle loader, the
session-file reader and the OpenGo export reader (through `s2m replay`'s input loader). Each case is
a mutation of a valid file (bytes flipped, cut, repeated; lines of the text formats deleted,
repeated, swapped or given odd cells; for the zip formats also the pickle, the `.npy` headers or the
manifest mutated inside a well-formed zip); a case must load or be refused with the parser's own
error, never crash or take more than 200 MB.

S2M_FUZZ_CASES sets the number of cases per parser (default 120, for CI); S2M_FUZZ_SEED the seed.
By hand: `S2M_FUZZ_CASES=5000 python3 -m pytest -q tests/hostile/test_fuzz.py`.
"""
from __future__ import annotations

import io
import json
import os
import random
import zipfile
from pathlib import Path
from typing import Callable, List, Tuple

import crafted
import numpy as np
import pytest
from test_readers_bounded import run_under_limit

CASES = int(os.environ.get("S2M_FUZZ_CASES", "120"))
SEED = int(os.environ.get("S2M_FUZZ_SEED", "1"))
INTERESTING = [0, 1, 0x7F, 0x80, 0xFF, 0x7FFFFFFF, 0xFFFFFFFF, 2**63 - 1]


def mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(6)
        at = rng.randrange(max(len(b), 1))
        if op == 0 and b:
            b[at] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            b[at] = rng.randrange(256)
        elif op == 2:
            del b[at:at + rng.randint(1, 16)]
        elif op == 3:
            b[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op == 4:
            n = rng.choice(INTERESTING)
            b[at:at + 8] = n.to_bytes(8, "little")
        else:
            b = b[:at]
    return bytes(b)


def rezip(data: bytes, rng: random.Random, pick: Callable[[str], bool], mutate: Callable[[bytes], bytes]) -> bytes:
    """The zip with one member (chosen by `pick`) mutated, written back as a well-formed zip."""
    src = zipfile.ZipFile(io.BytesIO(data))
    names = [n for n in src.namelist() if pick(n)] or src.namelist()
    victim = rng.choice(names)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            raw = src.read(info)
            dst.writestr(info, mutate(raw) if info.filename == victim else raw)
    return out.getvalue()


def fuzz_files(folder: Path, seed_file: Path, suffix: str,
               structured: Callable[[random.Random, bytes], bytes]) -> List[Tuple[str, Path]]:
    folder.mkdir(parents=True)
    rng = random.Random(SEED)
    data = seed_file.read_bytes()
    cases = []
    for i in range(CASES):
        mutated = structured(rng, data) if rng.random() < 0.7 else mutate_bytes(rng, data)
        path = folder / f"case{i:05d}{suffix}"
        path.write_bytes(mutated)
        cases.append((f"case{i}", path))
    return cases


def assert_survived(report: dict) -> None:
    bad = [r for r in report["results"] if r["outcome"] not in ("refused", "accepted")]
    assert not bad, "\n".join(f"{r['path']}: {r['outcome']} {r['message']}" for r in bad[:10])
    slow = [r for r in report["results"] if r["seconds"] > 10]
    assert not slow, slow[:3]
    assert (report["hwm_after_kb"] - report["rss_before_kb"]) / 1024 <= 200
    outcomes = [r["outcome"] for r in report["results"]]
    print(f"{len(outcomes)} cases: {outcomes.count('refused')} refused, {outcomes.count('accepted')} accepted")


def test_fuzz_checkpoint_reader(tmp_path: Path) -> None:
    seed = crafted.valid_checkpoint(tmp_path / "seed.pth")

    def structured(rng: random.Random, data: bytes) -> bytes:
        return rezip(data, rng, lambda n: n.endswith("data.pkl") or rng.random() < 0.3,
                     lambda raw: mutate_bytes(rng, raw))
    report = run_under_limit("checkpoint", fuzz_files(tmp_path / "f", seed, ".pth", structured), tmp_path)
    assert_survived(report)


def _small_bundle(path: Path) -> Path:
    """A valid bundle of a tiny config (d 8, one layer, W 2, T 2): 8 KB, so each case is cheap."""
    from s2m_embedded import bundle

    config = {**crafted.AUTHORS_CONFIG, "hidden_dim": 8, "num_layers": 1, "transformer_n_heads": 2,
              "transformer_d_ff": 8, "input_T": 2, "diffusion_T": 2}
    rng = np.random.default_rng(0)
    arrays = {net: {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}
              for net, shapes in bundle.expected_shapes(config).items()}
    norm = {k: ([0.0] * n if "mean" in k else [1.0] * n) for k, n in bundle.NORMALIZER_FIELDS.items()}
    bundle.write(path, {"config": config, "normalizer": {**norm, "id": 3}, "normalizer_id": 3,
                        "sources": {"model.pth": {"sha256": "0" * 64, "bytes": 1}}}, arrays)
    return path


def test_fuzz_bundle_loader(tmp_path: Path) -> None:
    seed = _small_bundle(tmp_path / "seed.s2m.npz")
    report = run_under_limit("bundle", [("seed", seed), ("demo", crafted.DEMO_BUNDLE)], tmp_path)
    assert [r["outcome"] for r in report["results"]] == ["accepted", "accepted"], report

    def mutate_manifest(rng: random.Random, raw: bytes) -> bytes:
        text = bytes(np.load(io.BytesIO(raw))).decode()
        obj = json.loads(text)
        keys = list(obj)
        k = rng.choice(keys)
        obj[k] = rng.choice([None, [], {}, -1, 2**70, "x", 1e308, [obj[k]], {"a": obj[k]}])
        return crafted.manifest_member(obj) if rng.random() < 0.5 else mutate_bytes(rng, crafted.manifest_member(obj))

    def structured(rng: random.Random, data: bytes) -> bytes:
        if rng.random() < 0.5:
            return rezip(data, rng, lambda n: n == "__manifest__.npy", lambda raw: mutate_manifest(rng, raw))
        return rezip(data, rng, lambda n: True, lambda raw: mutate_bytes(rng, raw[:128]) + raw[128:])
    report = run_under_limit("bundle", fuzz_files(tmp_path / "f", seed, ".s2m.npz", structured), tmp_path)
    assert_survived(report)


def _session_seed(path: Path) -> Path:
    from firmware_bridge.samples import Sample
    from s2m_embedded.session_file import SessionRecorder

    rng = np.random.default_rng(0)
    rec = SessionRecorder(path, {"Gain": "0.5", "Port": "/dev/ttyX"})
    for i in range(300):
        for side in "LR":
            rec.add(Sample(side, i % 65536, 1_000_000 + i * 10_000 + (side == "R") * 3,
                           pressure=rng.random(16, np.float32) * 10, acc=rng.standard_normal(3).astype(np.float32),
                           gyro=rng.standard_normal(3).astype(np.float32), force=float(rng.random() * 400),
                           cop=(rng.random(2, np.float32) - 0.5)))
    return rec.close()


def mutate_lines(rng: random.Random, data: bytes, header_lines: List[bytes]) -> bytes:
    """A text export with 1-3 of its lines deleted, repeated, swapped, given an odd cell, replaced
    by a header line (`header_lines`) or mutated byte-wise."""
    lines = data.split(b"\n")
    for _ in range(rng.randint(1, 3)):
        at = rng.randrange(len(lines))
        op = rng.randrange(6)
        if op == 0:
            del lines[at]
        elif op == 1:
            lines.insert(at, lines[rng.randrange(len(lines))])
        elif op == 2:
            cells = lines[at].split(b"\t")
            cells[rng.randrange(len(cells))] = rng.choice(
                [b"", b"nan", b"inf", b"-1e400", b"1e39", b"x", b"99999999999999999999", b"-0", b"\xff"])
            lines[at] = b"\t".join(cells)
        elif op == 3:
            lines[at] = rng.choice(header_lines)
        elif op == 4:
            j = rng.randrange(len(lines))
            lines[at], lines[j] = lines[j], lines[at]
        else:
            lines[at] = mutate_bytes(rng, lines[at])
    return b"\n".join(lines)


def test_fuzz_opengo_reader(tmp_path: Path) -> None:
    """An OpenGo export (a session's rows without the session header), read as `s2m replay` reads it."""
    from firmware_bridge.synthetic import make_clip
    from s2m_embedded.session_file import SessionRecorder

    rec = SessionRecorder(tmp_path / "session.txt", {})
    for sample in make_clip(4.0, seed=1, stand_first_s=1.5).samples():
        rec.add(sample)
    session = rec.close().read_bytes().split(b"\n")
    seed = tmp_path / "seed.txt"
    seed.write_bytes(b"\n".join(line for line in session if not line.startswith(b"# s2m session")))
    report = run_under_limit("recording", [("seed", seed)], tmp_path)
    assert report["results"][0]["outcome"] == "accepted", report
    headers = [b"# Gain: nan", b"# time", b"\t" * 60, b"# time\tleft total force[N]", b"", b"#", b"0.5",
               b"# Start time: 1e999", b"\xef\xbb\xbf# time"]
    report = run_under_limit("recording", fuzz_files(tmp_path / "f", seed, ".txt",
                                                     lambda rng, data: mutate_lines(rng, data, headers)), tmp_path)
    assert_survived(report)


def test_fuzz_session_file_reader(tmp_path: Path) -> None:
    seed = _session_seed(tmp_path / "seed.txt")
    report = run_under_limit("session", [("seed", seed)], tmp_path)
    assert report["results"][0]["outcome"] == "accepted", report

    def structured(rng: random.Random, data: bytes) -> bytes:
        lines = data.split(b"\n")
        for _ in range(rng.randint(1, 3)):
            at = rng.randrange(len(lines))
            op = rng.randrange(6)
            if op == 0:
                del lines[at]
            elif op == 1:
                lines.insert(at, lines[rng.randrange(len(lines))])
            elif op == 2:
                cells = lines[at].split(b"\t")
                cells[rng.randrange(len(cells))] = rng.choice(
                    [b"", b"nan", b"inf", b"-1e400", b"1e39", b"x", b"99999999999999999999", b"-0", b"\xff"])
                lines[at] = b"\t".join(cells)
            elif op == 3:
                lines[at] = rng.choice([b"# s2m session: 2", b"# Gain: nan", b"# Gain: 1e999", b"# End: complete, 7",
                                        b"# time", b"\t" * 60, b"# s2m session: 1"])
            elif op == 4:
                j = rng.randrange(len(lines))
                lines[at], lines[j] = lines[j], lines[at]
            else:
                lines[at] = mutate_bytes(rng, lines[at])
        return b"\n".join(lines)
    report = run_under_limit("session", fuzz_files(tmp_path / "f", seed, ".txt", structured), tmp_path)
    assert_survived(report)


@pytest.fixture(autouse=True)
def _quiet_numpy():
    with np.errstate(all="ignore"):
        yield


@pytest.mark.parametrize("time", [b"1e39", b"nan", b"-inf", b"5e12"])
def test_a_time_beyond_any_clock_is_refused_in_one_line(tmp_path: Path, time: bytes) -> None:
    """Found by the fuzzer (S2M_FUZZ_CASES=5000, seed 23): a row whose time is 1e39 made the rate
    scan cast an out-of-range step to int64 (a RuntimeWarning, then nonsense)."""
    import warnings

    from firmware_bridge.errors import BridgeError
    from s2m_embedded.errors import S2MError
    from s2m_embedded.session_file import read_session

    lines = _session_seed(tmp_path / "seed.txt").read_bytes().split(b"\n")
    at = next(i for i, line in enumerate(lines) if line[:1].isdigit()) + 50
    lines[at] = time + lines[at][lines[at].index(b"\t"):]
    path = tmp_path / "odd.txt"
    path.write_bytes(b"\n".join(lines))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises((BridgeError, S2MError)) as caught:
            read_session(path)
    message = str(caught.value)
    assert f"{path}:{at + 1}:" in message and "\n" not in message, message
    assert "not a time in seconds" in message or "time cell is empty" in message, message  # nan reads as empty
