"""The shared-memory pose ring with real processes: writer and readers are separate Pythons.

This file is also the child program (`python tests/test_ring.py writer|reader ...`), so every
writer and reader below runs in its own process, talking to the parent through pipes. Every
record's payload is derived from its seq (`payload`), so a reader can check each record it gets
and a torn one cannot hide.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
import zlib
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Tuple

import numpy as np
import pytest
from conftest import SLOWDOWN

from s2m_embedded import ring
from s2m_embedded.errors import S2MError
from s2m_embedded.ring import PoseReader, PoseRecord, PoseWriter

S2M = [sys.executable, "-m", "s2m_embedded.cli"]  # the `s2m` command, whatever PATH holds

HERE = Path(__file__).resolve()
FORMAT_DOC = HERE.parent.parent / "s2m_embedded" / "RING_FORMAT.md"


# --- self-checking payload ------------------------------------------------------------------
def payload(seqs: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """joints [n, 22, 3], root [n, 3], t [n], flags [n] for records `seqs`: all fields differ per seq."""
    s = np.asarray(seqs, np.int64)[:, None]
    joints = ((s * 66 + np.arange(66)) % (1 << 24)).astype(np.float32).reshape(-1, 22, 3)  # exact in f32
    root = -(((s * 3 + np.arange(3)) % (1 << 24)).astype(np.float32))
    t = s[:, 0] * 0.001
    flags = ((s[:, 0] * 2654435761) & 0xFFFFFFFF).astype(np.uint32)
    return joints, root, t, flags


def count_bad(
    seqs: np.ndarray, joints: np.ndarray, root: np.ndarray, t: np.ndarray, flags: np.ndarray
) -> int:
    """Records whose payload is not exactly the one written for their seq (torn or wrong)."""
    if len(seqs) == 0:
        return 0
    want = payload(seqs)
    ok = (
        np.all(joints.reshape(len(seqs), -1) == want[0].reshape(len(seqs), -1), axis=1)
        & np.all(root == want[1], axis=1)
        & (t == want[2])
        & (flags == want[3])
    )
    return int(np.count_nonzero(~ok))


# --- child programs -------------------------------------------------------------------------
def child_writer(a: argparse.Namespace) -> None:
    """Create the ring, say 'ready', wait for 'go', write `total` records, close; report speed."""
    w = PoseWriter(a.name, a.capacity, fps=30.0)
    print("ready", flush=True)
    sys.stdin.readline()
    spent = 0.0
    for start in range(0, a.total, a.chunk):
        joints, root, t, flags = payload(np.arange(start, min(a.total, start + a.chunk)))
        t0 = time.perf_counter()
        if a.chunk == 1:
            w.write(joints[0], root[0], float(t[0]), int(flags[0]))
        else:
            w.write_many(joints, root, t, flags)
        spent += time.perf_counter() - t0
        if a.pause:
            time.sleep(a.pause)
    print("written", flush=True)
    if a.hold:
        sys.stdin.readline()  # the parent lets us close when its readers are where it wants them
    w.close(unlink=not a.keep)
    print(json.dumps({"written": w.written, "write_s": spent}), flush=True)


def child_reader(a: argparse.Namespace) -> None:
    """Read until end of stream, verifying every record; report counts as JSON."""
    r = PoseReader(a.name, start="oldest", verify_crc=not a.no_crc, wait=10.0)
    start = r.position
    print("attached", flush=True)
    got: List[np.ndarray] = []
    gaps: List[Tuple[int, int]] = []
    bad = 0
    t0 = time.perf_counter()
    while True:
        if a.mode == "list":
            recs = r.read()
            seqs = np.array([x.seq for x in recs], np.uint64)
            if recs:
                bad += count_bad(
                    seqs,
                    np.stack([x.joints for x in recs]),
                    np.stack([x.root for x in recs]),
                    np.array([x.t for x in recs]),
                    np.array([x.flags for x in recs], np.uint32),
                )
        else:
            b = r.read_batch()
            seqs = b.seq
            bad += count_bad(b.seq, b.joints, b.root, b.t, b.flags)
        got.append(seqs)
        gaps.extend(r.gaps)
        if len(seqs) == 0 and r.overrun == 0:
            if r.eof:
                break
            time.sleep(0.0005)
        elif a.sleep:
            time.sleep(a.sleep)
    seconds = time.perf_counter() - t0
    # Every seq from the start position must be either returned once or inside a reported gap.
    written = r.written
    cover = np.zeros(written, np.int32)
    all_seqs = np.concatenate(got).astype(np.int64) if got else np.zeros(0, np.int64)
    np.add.at(cover, all_seqs, 1)
    for first, n in gaps:
        cover[first : first + n] += 1
    report = {
        "start": start,
        "written": written,
        "received": r.received,
        "lost": r.lost,
        "gap_lost": sum(n for _, n in gaps),
        "bad": bad,
        "torn": r.torn,
        "corrupt": r.corrupt,
        "increasing": bool(np.all(np.diff(all_seqs) > 0)),
        "exact": bool(np.all(cover[start:] == 1) and not cover[:start].any()),
        "seconds": seconds,
    }
    r.close()
    print(json.dumps(report), flush=True)


def child_attach(a: argparse.Namespace) -> None:
    """Attach as a careless reader would (no close) and exit: must neither unlink nor warn."""
    if a.portable:
        ring._DEV_SHM = "/nonexistent"  # take the SharedMemory path other systems use
    r = PoseReader(a.name)
    r.read()
    print("attached", flush=True)


def _child_main(argv: List[str]) -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="role", required=True)
    w = sub.add_parser("writer")
    w.add_argument("name")
    w.add_argument("--capacity", type=int, default=1024)
    w.add_argument("--total", type=int, default=1000)
    w.add_argument("--chunk", type=int, default=64)
    w.add_argument("--pause", type=float, default=0.0)
    w.add_argument("--hold", action="store_true")
    w.add_argument("--keep", action="store_true")
    r = sub.add_parser("reader")
    r.add_argument("name")
    r.add_argument("--mode", choices=("list", "batch"), default="list")
    r.add_argument("--no-crc", action="store_true")
    r.add_argument("--sleep", type=float, default=0.0)
    at = sub.add_parser("attach")
    at.add_argument("name")
    at.add_argument("--portable", action="store_true")
    a = p.parse_args(argv)
    {"writer": child_writer, "reader": child_reader, "attach": child_attach}[a.role](a)


# --- parent-side plumbing -------------------------------------------------------------------
class Child:
    """A subprocess whose stdout lines arrive through a queue, so waits can time out."""

    def __init__(self, args: List[str]) -> None:
        self.proc = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.lines: queue.Queue[Optional[str]] = queue.Queue()
        self._stderr: List[str] = []
        threading.Thread(target=self._pump, daemon=True).start()
        threading.Thread(target=lambda: self._stderr.extend(self.proc.stderr), daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def expect(self, timeout: float = 20.0) -> str:
        try:
            timeout *= SLOWDOWN
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(
                f"{self.proc.args[2:4]} said nothing for {timeout}s; stderr: {self.stderr}"
            ) from None
        assert line is not None, f"{self.proc.args[2:4]} ended early (rc {self.proc.wait()}): {self.stderr}"
        return line

    def send(self, text: str) -> None:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def finish(self, timeout: float = 60.0) -> int:
        rc = self.proc.wait(timeout=timeout * SLOWDOWN)
        time.sleep(0.05)  # let the pump threads drain
        return rc

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def child(*args: object) -> Child:
    return Child([sys.executable, str(HERE), *map(str, args)])


@pytest.fixture
def ring_name() -> Iterator[str]:
    name = f"s2mtest-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    yield name
    try:  # a failed test may leave the segment behind
        shm = shared_memory.SharedMemory(name=name)
        shm.close()
        shm.unlink()
    except FileNotFoundError:
        pass


@pytest.fixture
def children() -> Iterator[List[Child]]:
    started: List[Child] = []
    yield started
    for c in started:
        c.kill()


# --- the big one: 10^6 records, 2 concurrent readers ----------------------------------------
def test_million_records_two_readers_no_torn_reads(ring_name: str, children: List[Child]) -> None:
    total = 1_000_000
    writer = child("writer", ring_name, "--capacity", 1024, "--total", total, "--chunk", 64)
    children.append(writer)
    assert writer.expect() == "ready"
    # A: read() lists with CRC checks, as fast as it can. B: arrays, seqlock only (no CRC), and
    # slow on purpose, so the writer laps it while it copies: its losses must still be exact.
    fast = child("reader", ring_name, "--mode", "list")
    slow = child("reader", ring_name, "--mode", "batch", "--no-crc", "--sleep", 0.02)
    children.extend([fast, slow])
    assert fast.expect() == "attached" and slow.expect() == "attached"
    t0 = time.perf_counter()
    writer.send("go")
    assert writer.expect(60) == "written"
    wall = time.perf_counter() - t0
    w = json.loads(writer.expect(60))
    reports = {name: json.loads(c.expect(60)) for name, c in (("fast", fast), ("slow", slow))}
    for c in children:
        assert c.finish() == 0, c.stderr
    assert w["written"] == total
    for name, rep in reports.items():
        assert rep["start"] == 0, name
        assert rep["bad"] == 0, f"{name} reader returned torn/wrong records: {rep}"
        assert rep["corrupt"] == 0, rep
        assert rep["received"] + rep["lost"] == total, rep
        assert rep["gap_lost"] == rep["lost"], rep
        assert rep["increasing"] and rep["exact"], rep
        assert rep["received"] > 0, rep
    assert reports["slow"]["lost"] > 0, "the slow reader should have been lapped"
    print(
        f"\nring: {total} records in {w['write_s']:.2f}s of write calls = {total / w['write_s']:,.0f} rec/s "
        f"(wall {wall:.2f}s with 2 readers); fast reader got {reports['fast']['received']} "
        f"lost {reports['fast']['lost']} torn-caught {reports['fast']['torn']}; slow reader got "
        f"{reports['slow']['received']} lost {reports['slow']['lost']} torn-caught {reports['slow']['torn']}"
    )


def test_single_record_writes_are_read_intact(ring_name: str, children: List[Child]) -> None:
    writer = child("writer", ring_name, "--capacity", 256, "--total", 50_000, "--chunk", 1)
    children.append(writer)
    assert writer.expect() == "ready"
    reader = child("reader", ring_name, "--mode", "batch")
    children.append(reader)
    assert reader.expect() == "attached"
    writer.send("go")
    assert writer.expect(60) == "written"
    w = json.loads(writer.expect(60))
    rep = json.loads(reader.expect(60))
    assert rep["bad"] == 0 and rep["exact"] and rep["received"] + rep["lost"] == 50_000, rep
    print(f"\nring: write() one at a time: {50_000 / w['write_s']:,.0f} rec/s")


def test_slow_reader_detects_its_overrun_exactly(ring_name: str, children: List[Child]) -> None:
    writer = child("writer", ring_name, "--capacity", 64, "--total", 1000, "--hold")
    children.append(writer)
    assert writer.expect() == "ready"
    with PoseReader(ring_name) as reader:  # attached before anything is written: position 0
        assert reader.read() == [] and reader.position == 0
        writer.send("go")
        assert writer.expect() == "written"
        records = reader.read()
        # 1000 written into 64 slots: seqs 0..935 were overwritten before this reader looked.
        assert [r.seq for r in records] == list(range(936, 1000))
        assert reader.lost == 936 and reader.overrun == 936 and reader.gaps == ((0, 936),)
        assert count_bad(*_arrays(records)) == 0
        assert reader.read() == [] and reader.overrun == 0 and reader.lost == 936
        assert not reader.closed and not reader.eof
        writer.send("close")
        assert json.loads(writer.expect())["written"] == 1000
        assert writer.finish() == 0
        assert reader.closed and reader.eof  # the mapping outlives the writer's unlink


def test_reader_lapped_between_reads_counts_each_missing_record(ring_name: str) -> None:
    with PoseWriter(ring_name, 16) as w, PoseReader(ring_name, start="newest") as r:
        _write(w, 0, 10)
        assert [x.seq for x in r.read(max_records=4)] == [0, 1, 2, 3]
        _write(w, 10, 30)  # 40 written, slots hold 24..39; the reader wanted 4
        batch = r.read_batch()
        assert batch.seq.tolist() == list(range(24, 40)) and batch.lost == 20 and batch.gaps == ((4, 20),)
        assert r.lost == 20 and r.received == 20


def _write(w: PoseWriter, first: int, n: int) -> None:
    joints, root, t, flags = payload(np.arange(first, first + n))
    w.write_many(joints, root, t, flags)


def _arrays(records: list) -> tuple:
    return (
        np.array([r.seq for r in records], np.uint64),
        np.stack([r.joints for r in records]),
        np.stack([r.root for r in records]),
        np.array([r.t for r in records]),
        np.array([r.flags for r in records], np.uint32),
    )


# --- damaged records, names, errors, resource tracker ---------------------------------------
def test_damaged_record_is_never_returned(ring_name: str) -> None:
    with PoseWriter(ring_name, 8) as w, PoseReader(ring_name) as r:
        _write(w, 0, 5)
        raw = shared_memory.SharedMemory(name=ring_name)  # same process as the writer: stays registered
        raw.buf[64 + 2 * 320 + 100] ^= 0x01  # flip one bit in record 2's joints: markers still agree
        records = r.read()
        raw.close()
        assert [x.seq for x in records] == [0, 1, 3, 4]
        assert r.corrupt == 1 and r.lost == 1 and r.gaps == ((2, 1),)


# --- stores made visible out of order (what a weakly ordered CPU may show a reader) ----------
# The writer's stores of one record, as byte ranges of its slot (-1: the header's write_count).
_STORES = {"seq": (0, 8), "payload": (8, 296), "crc": (296, 300), "seq_end": (304, 312), "count": (-1, -1)}


def _store(buf: memoryview, capacity: int, seq: int, image: bytes, which: str) -> None:
    """Make one of record `seq`'s stores visible in the segment (image: the record's 320 bytes)."""
    if which == "count":
        buf[32:40] = struct.pack("<Q", seq + 1)
        return
    lo, hi = _STORES[which]
    base = 64 + (seq % capacity) * 320
    buf[base + lo : base + hi] = image[lo:hi]


def _image(seq: int) -> bytes:
    joints, root, t, flags = payload(np.array([seq]))
    rec = np.zeros((), ring.RECORD_DTYPE)
    rec["seq"], rec["t"], rec["joints"], rec["root"], rec["flags"], rec["seq_end"] = seq, t[0], joints[0], root[0], \
        flags[0], seq
    rec["crc"] = zlib.crc32(rec.tobytes()[: ring.CRC_SPAN])
    return rec.tobytes()


def test_a_reader_never_returns_a_record_whose_stores_it_saw_out_of_order(ring_name: str) -> None:
    """Every order of one record's five stores (claim, payload, CRC, confirmation, count),
    a read after each: no wrong record is ever returned, and each seq ends returned or counted lost."""
    import itertools

    capacity, first = 4, 6
    orders = list(itertools.permutations(_STORES))
    with PoseWriter(ring_name, capacity) as w, PoseReader(ring_name) as r:
        _write(w, 0, first)  # every slot holds an older lap: what an out-of-order store mixes with
        r.read()
        lost_start = r.lost
        raw = shared_memory.SharedMemory(name=ring_name)  # same process as the writer: stays registered
        buf = raw.buf
        got: List[PoseRecord] = []
        outcome: Dict[Tuple[str, ...], str] = {}
        try:
            for k, order in enumerate(orders):
                seq, image = first + k, _image(first + k)
                lost_before = r.lost
                for which in order:
                    _store(buf, capacity, seq, image, which)
                    got += r.read()
                got += r.read()
                outcome[order] = "lost" if r.lost > lost_before else "returned"
        finally:
            del buf
            raw.close()
        seqs, joints, root, t, flags = _arrays(got)
        assert count_bad(seqs, joints, root, t, flags) == 0  # the CRC over seq..flags admits no mix
        assert len(set(seqs.tolist())) == len(got)
        lost = r.lost - lost_start
        assert len(got) + lost == len(orders)  # every seq accounted for exactly once
        print(f"{len(got)} of {len(orders)} store orders returned their record, {lost} counted lost")
        in_order = ("seq", "payload", "crc", "seq_end", "count")
        assert outcome[in_order] == "returned"
        # The count published before anything else: the reader waits for the slot, loses nothing.
        assert outcome[("count", "seq", "payload", "crc", "seq_end")] == "returned"
        # The payload changed after its CRC and both markers were visible: rejected, counted lost.
        late_payload = ("seq", "crc", "seq_end", "count", "payload")
        assert outcome[late_payload] == "lost" and r.corrupt >= 1


def test_names_with_and_without_leading_slash(ring_name: str) -> None:
    with PoseWriter("/" + ring_name, 4) as w, PoseReader(ring_name) as r, PoseReader("/" + ring_name) as r2:
        assert w.name == ring_name and r.name == ring_name
        w.write(np.zeros((22, 3)), np.zeros(3), 1.5, flags=7)
        assert [(x.seq, x.t, x.flags) for x in r.read()] == [(0, 1.5, 7)]
        assert [x.seq for x in r2.read()] == [0]
    assert not Path("/dev/shm", ring_name).exists() or sys.platform != "linux"


def test_errors_are_clear(ring_name: str) -> None:
    with pytest.raises(S2MError, match="does not exist"):
        PoseReader(ring_name)
    with pytest.raises(S2MError, match="invalid"):
        PoseReader("a/b")
    foreign = shared_memory.SharedMemory(name=ring_name, create=True, size=4096)
    try:
        foreign.buf[:8] = b"NOTARING"
        with pytest.raises(S2MError, match="not an s2m pose ring"):
            PoseReader(ring_name)
        with pytest.raises(S2MError, match="not an s2m pose ring"):
            PoseWriter(ring_name, 8)  # and it must not destroy someone else's segment
        foreign.buf[:8] = b"S2MRING\x00"
        foreign.buf[8:12] = struct.pack("<I", 2)
        with pytest.raises(S2MError, match="version 2"):
            PoseReader(ring_name)
    finally:
        foreign.close()
        foreign.unlink()
    with PoseWriter(ring_name, 8) as w:
        with pytest.raises(S2MError, match="expected"):
            w.write(np.zeros((21, 3)), np.zeros(3), 0.0)
        with pytest.raises(S2MError, match="expected"):
            w.write_many(np.zeros((2, 22, 3)), np.zeros((3, 3)), [0.0, 1.0])
        with pytest.raises(S2MError, match="in use"):
            PoseWriter(ring_name, 8)
    with pytest.raises(S2MError, match="capacity"):
        PoseWriter(ring_name, 1)


def test_stale_ring_is_replaced_but_a_live_one_is_not(ring_name: str, children: List[Child]) -> None:
    writer = child("writer", ring_name, "--capacity", 8, "--total", 3, "--hold", "--keep")
    children.append(writer)
    assert writer.expect() == "ready"
    with pytest.raises(S2MError, match=r"in use by a running writer \(pid \d+\)"):
        PoseWriter(ring_name, 8)
    writer.send("go")
    assert writer.expect() == "written"
    writer.send("close")
    assert json.loads(writer.expect())["written"] == 3 and writer.finish() == 0
    with PoseReader(ring_name) as r:  # closed but kept: still readable after its writer left
        assert [x.seq for x in r.read()] == [0, 1, 2] and r.eof
    # Pretend the writer died without closing: open flag, pid of the exited process.
    raw = shared_memory.SharedMemory(name=ring_name)
    resource_tracker.unregister(raw._name, "shared_memory")
    raw.buf[28:32] = struct.pack("<I", 0)
    raw.close()
    with PoseReader(ring_name) as r:
        assert not r.closed and not r.writer_alive()
    with PoseWriter(ring_name, 8) as w:
        assert w.written == 0
        with PoseReader(ring_name) as r:
            assert r.read() == [] and r.writer_pid == os.getpid()


def test_other_process_readers_neither_unlink_nor_warn(ring_name: str) -> None:
    with PoseWriter(ring_name, 8) as w:
        _write(w, 0, 3)
        for how in ("--portable", "--portable", "", ""):
            proc = subprocess.run(
                [sys.executable, str(HERE), "attach", ring_name, *how.split()],
                capture_output=True,
                text=True,
                timeout=30 * SLOWDOWN,
            )
            assert proc.returncode == 0 and proc.stdout.strip() == "attached", proc.stderr
            assert "leaked" not in proc.stderr and "resource_tracker" not in proc.stderr, proc.stderr
        with PoseReader(ring_name) as r:  # still there after the readers exited
            assert [x.seq for x in r.read()] == [0, 1, 2]


def test_more_than_capacity_in_one_write_many(ring_name: str) -> None:
    with PoseWriter(ring_name, 8) as w, PoseReader(ring_name) as r:
        joints, root, t, flags = payload(np.arange(0, 20))
        assert w.write_many(joints, root, t, flags) == range(0, 20)
        b = r.read_batch()
        assert b.seq.tolist() == list(range(12, 20)) and b.lost == 12
        assert count_bad(b.seq, b.joints, b.root, b.t, b.flags) == 0


# --- the document is right: a reader that knows only RING_FORMAT.md ---------------------------
_STRUCT = {"u32": "I", "u64": "Q", "f64": "d", "f32": "f"}


def doc_tables() -> Dict[str, Dict[str, Tuple[int, int, str]]]:
    """{'Header': {field: (offset, size, struct format)}, 'Record': {...}} parsed from the doc."""
    tables: Dict[str, Dict[str, Tuple[int, int, str]]] = {}
    current = None
    for line in FORMAT_DOC.read_text().splitlines():
        heading = re.match(r"## (Header|Record) \((\d+) bytes", line)
        if heading:
            current = tables.setdefault(heading.group(1), {"": (0, int(heading.group(2)), "")})
            continue
        row = re.match(r"\|\s*(\d+)\s*\|\s*(\d+)\s*\|\s*([\w\[\]]+)\s*\|\s*`(\w+)`", line)
        if current is not None and row:
            offset, size, ctype, field = int(row[1]), int(row[2]), row[3], row[4]
            base, *dims = re.findall(r"\w+", ctype)
            count = int(np.prod([int(d) for d in dims])) if dims else 1
            fmt = f"<{count}s" if base == "char" else f"<{count}{_STRUCT[base]}"
            assert struct.calcsize(fmt) == size, f"RING_FORMAT.md: {field} is {ctype} but size {size}"
            current[field] = (offset, size, fmt)
    return tables


def test_format_doc_tables_tile_header_and_record() -> None:
    tables = doc_tables()
    for name in ("Header", "Record"):
        fields = tables[name]
        total = fields.pop("")[1]
        spans = sorted((off, size) for off, size, _ in fields.values())
        position = 0
        for off, size in spans:
            assert off == position, f"{name}: gap or overlap at byte {position} in RING_FORMAT.md"
            position = off + size
        assert position == total, f"{name}: fields cover {position} of {total} bytes"


def test_struct_only_reader_follows_the_document(ring_name: str, children: List[Child]) -> None:
    """Parse a ring written by another process with `struct` and the doc's offsets only."""
    tables = doc_tables()
    hdr, rec = tables["Header"], tables["Record"]
    writer = child("writer", ring_name, "--capacity", 32, "--total", 50, "--chunk", 7, "--hold")
    children.append(writer)
    assert writer.expect() == "ready"
    writer.send("go")
    assert writer.expect() == "written"
    shm = shared_memory.SharedMemory(name=ring_name)
    resource_tracker.unregister(shm._name, "shared_memory")
    buf = bytes(shm.buf)  # the writer is idle: one snapshot is enough
    shm.close()

    def field(table: Dict[str, Tuple[int, int, str]], name: str, base: int = 0):
        off, _, fmt = table[name]
        values = struct.unpack_from(fmt, buf, base + off)
        return values[0] if len(values) == 1 else values

    assert field(hdr, "magic") == b"S2MRING\x00" and field(hdr, "version") == 1
    capacity, rsize, hsize = field(hdr, "capacity"), field(hdr, "record_size"), field(hdr, "header_size")
    assert (capacity, rsize, hsize, field(hdr, "joints")) == (32, 320, 64, 22)
    assert field(hdr, "write_count") == 50 and field(hdr, "closed") == 0
    assert field(hdr, "fps") == 30.0 and field(hdr, "writer_pid") == writer.proc.pid
    crc_span = rec["crc"][0]
    for seq in range(50 - capacity, 50):
        base = hsize + (seq % capacity) * rsize
        assert field(rec, "seq", base) == seq and field(rec, "seq_end", base) == seq
        assert zlib.crc32(buf[base : base + crc_span]) == field(rec, "crc", base)
        joints, root, t, flags = payload(np.array([seq]))
        assert np.array_equal(np.array(field(rec, "joints", base), np.float32), joints.ravel())
        assert np.array_equal(np.array(field(rec, "root", base), np.float32), root.ravel())
        assert field(rec, "t", base) == t[0] and field(rec, "flags", base) == flags[0]
    writer.send("close")
    assert json.loads(writer.expect())["written"] == 50


C_READER = r"""
#define _DEFAULT_SOURCE /* usleep */
#include <fcntl.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

static uint32_t crc32_ieee(const unsigned char *p, size_t n) {
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        c ^= p[i];
        for (int k = 0; k < 8; k++) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
    }
    return c ^ 0xFFFFFFFFu;
}

int main(int argc, char **argv) {
    char path[256];
    snprintf(path, sizeof path, "/%s", argv[1]);
    int fd = shm_open(path, O_RDONLY, 0);
    if (fd < 0) { perror("shm_open"); return 3; }
    struct stat st;
    fstat(fd, &st);
    unsigned char *base = mmap(NULL, (size_t)st.st_size, PROT_READ, MAP_SHARED, fd, 0);
    if (base == MAP_FAILED || memcmp(base, "S2MRING\0", 8) != 0) return 4;
    uint32_t version, hsize, cap, rsize;
    memcpy(&version, base + 8, 4); memcpy(&hsize, base + 12, 4);
    memcpy(&cap, base + 16, 4); memcpy(&rsize, base + 20, 4);
    if (version != 1 || rsize != 320) return 5;
    _Atomic uint32_t *closed = (_Atomic uint32_t *)(base + 28);
    _Atomic uint64_t *write_count = (_Atomic uint64_t *)(base + 32);
    uint64_t n = atomic_load_explicit(write_count, memory_order_acquire);
    uint64_t next = n > cap ? n - cap : 0, got = 0, lost = 0;
    printf("start %llu\n", (unsigned long long)next);
    for (;;) {
        uint32_t was_closed = atomic_load_explicit(closed, memory_order_acquire);
        n = atomic_load_explicit(write_count, memory_order_acquire);
        if (n > cap && next < n - cap) { lost += n - cap - next; next = n - cap; }
        if (next >= n) { if (was_closed) break; usleep(100); continue; }
        while (next < n) {
            unsigned char *slot = base + hsize + (next % cap) * rsize, rec[320];
            uint64_t end = atomic_load_explicit((_Atomic uint64_t *)(slot + 304), memory_order_acquire);
            memcpy(rec, slot, sizeof rec);
            atomic_thread_fence(memory_order_acquire);
            uint64_t begin = atomic_load_explicit((_Atomic uint64_t *)slot, memory_order_relaxed);
            uint32_t crc;
            memcpy(&crc, rec + 296, 4);
            if (end == next && begin == next && crc32_ieee(rec, 296) == crc) {
                double t; float v[69]; uint32_t flags;
                memcpy(&t, rec + 8, 8); memcpy(v, rec + 16, sizeof v); memcpy(&flags, rec + 292, 4);
                printf("%llu %.17g", (unsigned long long)next, t);
                for (int i = 0; i < 69; i++) printf(" %.9g", v[i]);
                printf(" %u\n", flags);
                got++; next++;
            } else if ((end != UINT64_MAX && end > next) || (begin != UINT64_MAX && begin > next)) {
                lost++; next++;
            } else {
                break;  /* not visible yet: poll again */
            }
        }
    }
    printf("end %llu %llu\n", (unsigned long long)got, (unsigned long long)lost);
    return 0;
}
"""


def test_c_reader_follows_a_live_writer(ring_name: str, children: List[Child], tmp_path: Path) -> None:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler: the struct-only reader above still checks the document")
    exe = tmp_path / "ring_reader"
    (tmp_path / "ring_reader.c").write_text(C_READER)
    subprocess.run(
        [cc, "-O2", "-std=c11", "-o", str(exe), str(tmp_path / "ring_reader.c"), "-lrt"], check=True
    )
    total = 20_000
    writer = child("writer", ring_name, "--capacity", 256, "--total", total, "--chunk", 16)
    children.append(writer)
    assert writer.expect() == "ready"
    reader = subprocess.Popen([str(exe), ring_name], stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.2)  # let it attach
        writer.send("go")
        out, _ = reader.communicate(timeout=60 * SLOWDOWN)
    finally:
        if reader.poll() is None:
            reader.kill()
    assert reader.returncode == 0
    lines = out.splitlines()
    start = int(lines[0].split()[1])
    got, lost = map(int, lines[-1].split()[1:])
    rows = np.array([line.split() for line in lines[1:-1]], dtype=np.float64)  # [got, 72]
    assert len(rows) == got and got + lost == total - start and got > 0
    seqs = rows[:, 0].astype(np.int64)
    assert np.all(np.diff(seqs) > 0)
    assert (
        count_bad(
            seqs,
            rows[:, 2:68].astype(np.float32),
            rows[:, 68:71].astype(np.float32),
            rows[:, 1],
            rows[:, 71].astype(np.uint32),
        )
        == 0
    )
    assert writer.expect(60) == "written"


# --- s2m tail as a subprocess ---------------------------------------------------------------
def tail(*args: object) -> Child:
    return Child([*S2M, "tail", *map(str, args)])


def test_tail_follows_until_the_writer_closes(ring_name: str, children: List[Child]) -> None:
    tailer = tail(ring_name, "--from-start", "--wait", 20)  # started before the ring exists
    children.append(tailer)
    time.sleep(0.3)
    writer = child("writer", ring_name, "--capacity", 512, "--total", 300, "--chunk", 10, "--pause", 0.005)
    children.append(writer)
    assert writer.expect() == "ready"
    writer.send("go")
    lines = [tailer.expect() for _ in range(300)]
    assert tailer.finish(30) == 0, tailer.stderr  # exits by itself once the writer closes
    poses = [json.loads(line) for line in lines]
    assert [p["seq"] for p in poses] == list(range(300))
    joints, root, t, flags = payload(np.arange(300))
    assert np.array_equal(np.array([p["joints"] for p in poses], np.float32), joints)
    assert np.array_equal(np.array([p["root"] for p in poses], np.float32), root)
    assert [p["t"] for p in poses] == t.tolist() and [p["flags"] for p in poses] == flags.tolist()


def test_tail_count_and_no_follow(ring_name: str, children: List[Child]) -> None:
    writer = child("writer", ring_name, "--capacity", 64, "--total", 100, "--hold")
    children.append(writer)
    assert writer.expect() == "ready"
    writer.send("go")
    assert writer.expect() == "written"
    dump = subprocess.run(
        [*S2M, "tail", ring_name, "--no-follow"], capture_output=True, text=True, timeout=30 * SLOWDOWN
    )
    assert dump.returncode == 0, dump.stderr
    assert [json.loads(x)["seq"] for x in dump.stdout.splitlines()] == list(range(36, 100))
    first3 = subprocess.run(
        [*S2M, "tail", "/" + ring_name, "--from-start", "-n", "3", "--decimals", "1"],
        capture_output=True,
        text=True,
        timeout=30 * SLOWDOWN,
    )
    assert first3.returncode == 0, first3.stderr
    assert [json.loads(x)["seq"] for x in first3.stdout.splitlines()] == [36, 37, 38]
    writer.send("close")
    assert json.loads(writer.expect())["written"] == 100


def test_tail_errors_are_one_line(ring_name: str, children: List[Child]) -> None:
    missing = subprocess.run([*S2M, "tail", ring_name], capture_output=True, text=True, timeout=30 * SLOWDOWN)
    assert missing.returncode == 2 and missing.stdout == ""
    assert missing.stderr.count("\n") == 1 and "does not exist" in missing.stderr
    # A writer killed mid-stream never closes the ring: tail must notice and not hang.
    writer = child("writer", ring_name, "--capacity", 64, "--total", 5, "--hold")
    children.append(writer)
    assert writer.expect() == "ready"
    writer.send("go")
    assert writer.expect() == "written"
    tailer = tail(ring_name, "--from-start")
    children.append(tailer)
    assert [json.loads(tailer.expect())["seq"] for _ in range(5)] == list(range(5))
    os.kill(writer.proc.pid, signal.SIGKILL)
    assert tailer.finish(20) == 2
    assert "gone without closing" in tailer.stderr and tailer.stderr.count("\n") == 1


if __name__ == "__main__":
    _child_main(sys.argv[1:])
