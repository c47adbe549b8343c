"""Shared-memory pose ring: one writer hands poses to any number of readers in other processes.

The writer never blocks: it overwrites the oldest record. Each reader keeps its own position,
and counts exactly the records it missed because the writer lapped it. The binary layout is in
RING_FORMAT.md (next to this file) so that readers in other languages can be written.

Torn records. A record is guarded by its sequence number written twice: `seq` before the
payload and `seq_end` after it. A reader loads `seq_end`, then the payload, then `seq`, and
keeps the record only if both equal the sequence number it wants: a writer that started to
overwrite the slot has already changed `seq`. Those orders hold on x86-64 (TSO); CPython issues no
memory fences, so on weakly ordered CPUs (ARMv8, the boards we target) stores and loads may be seen
out of order. Correctness does not rest on them: a copy is returned only if its own `seq` field is
the one wanted and its CRC-32 over `seq .. flags` matches, and a copy mixing two writes fails that
check (so `verify_crc=False` is for x86-64 only); the markers only tell a pending record
from an overwritten one (RING_FORMAT.md, "Memory ordering", lists each order and what breaking it
costs).
"""

from __future__ import annotations

import mmap
import os
import stat
import sys
import threading
import time
import weakref
import zlib
from multiprocessing import resource_tracker, shared_memory
from typing import Callable, Iterator, List, NamedTuple, Optional, Tuple, Union

import numpy as np

from .errors import S2MError

MAGIC = b"S2MRING\x00"
VERSION = 1
JOINTS = 22
HEADER_SIZE = 64
RECORD_SIZE = 320  # 5 cache lines, so a record never shares a line with its neighbour
CRC_SPAN = 296  # the CRC covers record bytes [0, 296): seq .. flags
EMPTY = 0xFFFF_FFFF_FFFF_FFFF  # marker of a slot never written (no real seq reaches it)
MAX_CAPACITY = 1 << 24  # 5 GiB of records: anything larger is a typo

# Little-endian, fixed offsets: the same table as RING_FORMAT.md.
HEADER_DTYPE = np.dtype(
    {
        "names": [
            "magic",
            "version",
            "header_size",
            "capacity",
            "record_size",
            "joints",
            "closed",
            "write_count",
            "fps",
            "writer_pid",
            "heartbeat",
            "created_ns",
        ],
        "formats": ["S8", "<u4", "<u4", "<u4", "<u4", "<u4", "<u4", "<u8", "<f8", "<u4", "<u4", "<u8"],
        "offsets": [0, 8, 12, 16, 20, 24, 28, 32, 40, 48, 52, 56],
        "itemsize": HEADER_SIZE,
    }
)
RECORD_DTYPE = np.dtype(
    {
        "names": ["seq", "t", "joints", "root", "flags", "crc", "seq_end"],
        "formats": ["<u8", "<f8", ("<f4", (JOINTS, 3)), ("<f4", (3,)), "<u4", "<u4", "<u8"],
        "offsets": [0, 8, 16, 280, 292, 296, 304],
        "itemsize": RECORD_SIZE,
    }
)
_WRITE_COUNT_OFFSET = 32
# The writer's sign of life (RING_FORMAT.md, "Writer liveness"): it adds 1 to the header's
# `heartbeat` this often while the ring is open, records or not; a reader takes a writer whose
# `write_count` and `heartbeat` have both stood still for WRITER_SILENT_S as gone, whatever
# `writer_pid` says (a pid can be reused by another process, or be written wrong).
HEARTBEAT_S = 0.25
WRITER_SILENT_S = 5.0
_CLOSED_OFFSET = 28
_SEQ_END_OFFSET = 304
_CHUNK = 4096  # records a reader copies out per step: bounds its private memory
_RETRIES = 3  # re-reads of a record whose CRC disagrees before calling it corrupt

# Names of rings whose writer lives in this process: a reader here must not unregister them
# from the resource tracker, or the writer's own unlink would confuse it.
_OWNED: set = set()


class PoseRecord(NamedTuple):
    """One pose as read from the ring (arrays are private copies, safe to keep)."""

    seq: int  # 0, 1, 2, ... in write order
    t: float  # seconds on the writer's clock
    joints: np.ndarray  # [22, 3] float32 global joint positions, metres, Y up
    root: np.ndarray  # [3] float32
    flags: int  # writer-defined bits


class PoseBatch(NamedTuple):
    """The records of one read as arrays, plus what was lost since the previous read."""

    seq: np.ndarray  # [n] uint64, increasing
    t: np.ndarray  # [n] float64
    joints: np.ndarray  # [n, 22, 3] float32
    root: np.ndarray  # [n, 3] float32
    flags: np.ndarray  # [n] uint32
    lost: int  # records overwritten before this reader got them
    gaps: Tuple[Tuple[int, int], ...]  # (first lost seq, how many) for each run of lost records

    def records(self) -> List[PoseRecord]:
        return [
            PoseRecord(s, t, j, r, f)
            for s, t, j, r, f in zip(
                self.seq.tolist(), self.t.tolist(), self.joints, self.root, self.flags.tolist()
            )
        ]


def normalize_name(name: str) -> str:
    """The shared-memory name without its leading slash ('/poses' and 'poses' are one ring)."""
    bare = str(name).lstrip("/")
    if (not bare or "/" in bare or len(bare) > 200 or bare in (".", "..") or bare != bare.strip()
            or any(ord(c) < 32 or ord(c) == 127 for c in bare)):
        raise S2MError(
            f"ring name {name!r} is invalid: use 1-200 printable characters without '/', not '.' or '..', "
            "without leading or trailing spaces (a leading '/' is allowed)"
        )
    return bare


class RingTruncated(S2MError):
    """The ring's segment was cut shorter than its layout while mapped (by another process)."""


_DEV_SHM = "/dev/shm"  # where Linux keeps POSIX shared memory (shm_open is an open() there)


class WriterGone(S2MError):
    """The ring is still open but its writer is gone (or stopped, or hung): no more records will come."""

    def __init__(self, reader: PoseReader) -> None:
        pid = reader.writer_pid
        why = (f"its writer (pid {pid}) is gone without closing the ring" if not _pid_alive(pid) else
               f"its writer shows no sign of life (no record, no heartbeat) for {WRITER_SILENT_S:g} s: it is "
               f"stopped, hung or gone (pid {pid} is not it, or is stuck)")
        super().__init__(f"ring {reader.name!r}: {why}; restart the writer")


class _Segment:
    """An existing segment mapped by a reader, invisible to multiprocessing's resource tracker.

    SharedMemory(name) before Python 3.13 registers the segment with this process's resource
    tracker, which unlinks it (and warns about a "leak") when the reader exits; undoing that
    with unregister() breaks a writer in the same process. So on Linux a reader maps
    /dev/shm/NAME read-only (it cannot disturb the writer either); elsewhere it uses
    SharedMemory(track=False) on 3.13+, or SharedMemory plus unregister on older Pythons.
    """

    def __init__(self, name: str) -> None:
        self._mmap: Optional[mmap.mmap] = None
        self._shm: Optional[shared_memory.SharedMemory] = None
        self._fd: Optional[int] = None
        self.name = name
        if os.path.isdir(_DEV_SHM):
            # O_NONBLOCK: a FIFO put in the ring's place must not block the open
            fd = os.open(os.path.join(_DEV_SHM, name), os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
            try:
                st = os.fstat(fd)
                if not stat.S_ISREG(st.st_mode):
                    raise S2MError(f"{_DEV_SHM}/{name} is not a shared-memory segment: not an s2m pose ring")
                self.size = st.st_size
                if self.size:
                    self._mmap = mmap.mmap(fd, self.size, access=mmap.ACCESS_READ)
            except BaseException:
                os.close(fd)
                raise
            self._fd = fd  # kept: check_size() fstats it before the mapped pages are touched
            self.buf = memoryview(self._mmap if self._mmap is not None else b"")
        elif sys.version_info >= (3, 13):
            self._shm = shared_memory.SharedMemory(name=name, track=False)
        else:
            self._shm = shared_memory.SharedMemory(name=name)
            if name not in _OWNED:
                resource_tracker.unregister(self._shm._name, "shared_memory")  # type: ignore[attr-defined]
        if self._shm is not None:
            self.size = self._shm.size
            self.buf = self._shm.buf

    def check_size(self, needed: int) -> None:
        """Refuse to go on if the segment was cut below `needed` bytes since it was mapped:
        touching a mapped page past the end of the file would kill this process with SIGBUS."""
        fd = self._fd if self._fd is not None else getattr(self._shm, "_fd", None)
        if fd is None or fd < 0:
            return
        size = os.fstat(fd).st_size
        if size < needed:
            raise RingTruncated(
                f"ring {self.name!r}: its shared-memory segment was cut to {size} bytes ({needed} needed) by "
                "another process; the ring is unusable: restart its writer"
            )

    def close(self) -> None:
        if self._shm is not None:
            self._shm.close()
        else:
            self.buf.release()
            if self._mmap is not None:
                self._mmap.close()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: it exists
    try:  # Linux: a killed writer whose parent has not reaped it yet is a zombie, not alive
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


def _crc(raw: memoryview, index: int) -> int:
    start = index * RECORD_SIZE
    return zlib.crc32(raw[start : start + CRC_SPAN])


def _slices(first_slot: int, count: int, capacity: int) -> List[slice]:
    """Slot ranges covering `count` records from `first_slot`, split where the ring wraps."""
    end = first_slot + count
    if end <= capacity:
        return [slice(first_slot, end)]
    return [slice(first_slot, capacity), slice(0, end - capacity)]


class _Views:
    """NumPy arrays over one mapped segment (all must be dropped before the segment closes)."""

    def __init__(self, shm: Union[shared_memory.SharedMemory, _Segment], capacity: int) -> None:
        buf = shm.buf
        self.header = np.ndarray((), HEADER_DTYPE, buffer=buf)
        self.records = np.ndarray((capacity,), RECORD_DTYPE, buffer=buf, offset=HEADER_SIZE)
        self.raw = np.ndarray((capacity, RECORD_SIZE), np.uint8, buffer=buf, offset=HEADER_SIZE)
        # The markers and counters as plain aligned integers: each assignment is one 8-byte store.
        self.seq = np.ndarray((capacity,), "<u8", buffer=buf, offset=HEADER_SIZE, strides=(RECORD_SIZE,))
        self.seq_end = np.ndarray(
            (capacity,), "<u8", buffer=buf, offset=HEADER_SIZE + _SEQ_END_OFFSET, strides=(RECORD_SIZE,)
        )
        self.write_count = np.ndarray((1,), "<u8", buffer=buf, offset=_WRITE_COUNT_OFFSET)
        self.closed = np.ndarray((1,), "<u4", buffer=buf, offset=_CLOSED_OFFSET)


class PoseWriter:
    """The one writer of a ring: `write` never blocks, the oldest record is overwritten.

    with PoseWriter("poses", 1024, fps=30.0) as ring:
        ring.write(joints, root, t)       # joints [22, 3], root [3]
    # leaving the block marks the ring closed (readers see end of stream) and unlinks it
    """

    def __init__(self, name: str, capacity: int, *, fps: float = 30.0) -> None:
        self.name = normalize_name(name)
        if not isinstance(capacity, (int, np.integer)) or not 2 <= int(capacity) <= MAX_CAPACITY:
            raise S2MError(
                f"ring {self.name!r}: capacity {capacity!r} must be an integer in 2..{MAX_CAPACITY}"
            )
        try:
            self.fps = float(fps)
        except (TypeError, ValueError):
            self.fps = float("nan")
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise S2MError(f"ring {self.name!r}: fps {fps!r} must be a positive number")
        self.capacity = int(capacity)
        self._shm: Optional[shared_memory.SharedMemory] = _create(
            self.name, HEADER_SIZE + self.capacity * RECORD_SIZE
        )
        _OWNED.add(self.name)
        self._v: Optional[_Views] = _Views(self._shm, self.capacity)
        self._next = 0
        self._stage = np.zeros(1, RECORD_DTYPE)  # private copies records are assembled in
        self._one = np.zeros((), RECORD_DTYPE)
        self._one_raw = self._one.reshape(1).view(np.uint8)  # [320]
        self._one_bytes = memoryview(self._one_raw).cast("B")
        self.repairs = 0  # times the segment was found cut short and restored
        self._initialize()
        self._beating = threading.Event()
        self._beat_lock = threading.Lock()  # the mapping is not closed under a beat
        # the thread holds the writer weakly: a writer dropped without close() is not kept alive by it
        self._beater = threading.Thread(target=_heartbeat, args=(weakref.ref(self), self._beating),
                                        name=f"ring-{self.name}-heartbeat", daemon=True)
        self._beater.start()

    def _beat(self) -> bool:
        """One heartbeat (False once closed); skipped while the segment is cut short (the next
        write restores it): a store into a page past the file's end would be SIGBUS."""
        with self._beat_lock:
            if self._v is None or self._shm is None:
                return False
            fd = getattr(self._shm, "_fd", -1)
            try:
                if fd >= 0 and os.fstat(fd).st_size < HEADER_SIZE + self.capacity * RECORD_SIZE:
                    return True
            except OSError:
                return False
            h = self._v.header
            h["heartbeat"] = (int(h["heartbeat"]) + 1) & 0xFFFF_FFFF
            return True

    def _initialize(self) -> None:
        v = self._views()
        v.seq[:] = EMPTY
        v.seq_end[:] = EMPTY
        h = v.header
        h["version"] = VERSION
        h["header_size"] = HEADER_SIZE
        h["capacity"] = self.capacity
        h["record_size"] = RECORD_SIZE
        h["joints"] = JOINTS
        h["closed"] = 0
        h["write_count"] = 0
        h["fps"] = self.fps
        h["writer_pid"] = os.getpid()
        h["created_ns"] = time.time_ns()
        h["magic"] = MAGIC  # last: a reader that sees the magic sees a complete header

    def _views(self) -> _Views:
        if self._v is None:
            raise S2MError(f"ring {self.name!r} is closed: create a new PoseWriter to write again")
        return self._v

    @property
    def written(self) -> int:
        """Records written so far (the seq the next record gets)."""
        return self._next

    def _check_segment(self) -> None:
        """If another process cut the segment short, restore its size and header before writing
        (a store past the end of the file would kill this process with SIGBUS); the records it
        held are gone, readers attached to it stop with an error and can attach again."""
        shm = self._shm
        fd = getattr(shm, "_fd", -1)
        if shm is None or fd < 0:
            return
        size = HEADER_SIZE + self.capacity * RECORD_SIZE
        if os.fstat(fd).st_size >= size:
            return
        os.ftruncate(fd, size)
        self._initialize()
        self._views().write_count[0] = self._next
        self.repairs += 1
        print(f"ring {self.name!r}: its segment was cut by another process; restored it (the records it "
              "held are lost, its readers must attach again)", file=sys.stderr)

    def write(self, joints: np.ndarray, root: np.ndarray, t: float, flags: int = 0) -> int:
        """Append one pose (joints [22, 3], root [3], t seconds); returns its seq."""
        v = self._views()
        self._check_segment()
        joints = np.asarray(joints, np.float32)
        root = np.asarray(root, np.float32)
        if joints.shape != (JOINTS, 3) or root.shape != (3,):
            raise S2MError(
                f"ring {self.name!r}: write got joints {list(joints.shape)} and root {list(root.shape)}, "
                f"expected [{JOINTS}, 3] and [3]"
            )
        # The same steps as _publish for one record, without its batch bookkeeping (3x faster).
        seq = self._next
        slot = seq % self.capacity
        one = self._one
        one["seq"] = seq
        one["t"] = t
        one["joints"] = joints
        one["root"] = root
        one["flags"] = flags
        one["crc"] = zlib.crc32(self._one_bytes[:CRC_SPAN])
        v.seq[slot] = seq
        v.raw[slot, 8:_SEQ_END_OFFSET] = self._one_raw[8:_SEQ_END_OFFSET]
        v.seq_end[slot] = seq
        self._next = seq + 1
        v.write_count[0] = self._next
        return seq

    def write_many(self, joints: np.ndarray, root: np.ndarray, t, flags=0) -> range:
        """Append n poses (joints [n, 22, 3], root [n, 3], t [n], flags int or [n]); returns their seqs."""
        v = self._views()
        joints = np.asarray(joints, np.float32)
        root = np.asarray(root, np.float32)
        n = joints.shape[0] if joints.ndim == 3 else -1
        if joints.shape != (n, JOINTS, 3):
            raise S2MError(
                f"ring {self.name!r}: joints has shape {list(joints.shape)}, expected [n, {JOINTS}, 3]"
            )
        if root.shape != (n, 3):
            raise S2MError(f"ring {self.name!r}: root has shape {list(root.shape)}, expected [{n}, 3]")
        t = np.broadcast_to(np.asarray(t, np.float64), (n,)) if np.ndim(t) == 0 else np.asarray(t, np.float64)
        flags = np.broadcast_to(np.asarray(flags), (n,)) if np.ndim(flags) == 0 else np.asarray(flags)
        if t.shape != (n,) or flags.shape != (n,):
            raise S2MError(
                f"ring {self.name!r}: t and flags must have {n} entries, got {t.shape} and {flags.shape}"
            )
        self._check_segment()
        first = self._next
        # More than a ring's worth in one call: only the last `capacity` could survive anyway,
        # but every seq is still consumed so readers count them as lost, not as never written.
        for start in range(0, n, self.capacity):
            stop = min(n, start + self.capacity)
            self._publish(v, joints[start:stop], root[start:stop], t[start:stop], flags[start:stop])
        return range(first, self._next)

    def _publish(
        self, v: _Views, joints: np.ndarray, root: np.ndarray, t: np.ndarray, flags: np.ndarray
    ) -> None:
        n = len(joints)
        if len(self._stage) < n:
            self._stage = np.zeros(max(n, 2 * len(self._stage)), RECORD_DTYPE)
        stage = self._stage[:n]
        seqs = np.arange(self._next, self._next + n, dtype=np.uint64)
        stage["seq"] = seqs
        stage["t"] = t
        stage["joints"] = joints
        stage["root"] = root
        stage["flags"] = flags
        stage["seq_end"] = seqs
        raw = memoryview(stage.view(np.uint8)).cast("B")  # [n * 320] bytes
        stage["crc"] = [_crc(raw, i) for i in range(n)]
        staged = stage.view(np.uint8).reshape(n, RECORD_SIZE)
        # Seqlock order, each step for the whole batch: claim the slots (seq), fill the
        # payloads, confirm them (seq_end), then publish the count readers go by.
        done = 0
        pieces = _slices(self._next % self.capacity, n, self.capacity)
        for piece in pieces:
            v.seq[piece] = seqs[done : done + piece.stop - piece.start]
            done += piece.stop - piece.start
        done = 0
        for piece in pieces:
            v.raw[piece, 8:_SEQ_END_OFFSET] = staged[
                done : done + piece.stop - piece.start, 8:_SEQ_END_OFFSET
            ]
            done += piece.stop - piece.start
        done = 0
        for piece in pieces:
            v.seq_end[piece] = seqs[done : done + piece.stop - piece.start]
            done += piece.stop - piece.start
        self._next += n
        v.write_count[0] = self._next

    def close(self, unlink: bool = True) -> None:
        """Mark the ring closed (readers see end of stream); unlink the name unless told not to."""
        if self._shm is None:
            return
        self._beating.set()
        with self._beat_lock:
            if self._v is not None:
                self._v.closed[0] = 1
            self._v = None  # NumPy views must go before the mapping can close
        if self._beater is not threading.current_thread():
            self._beater.join(timeout=2 * HEARTBEAT_S)
        shm, self._shm = self._shm, None
        shm.close()
        _OWNED.discard(self.name)
        if unlink:
            try:
                shm.unlink()
            except FileNotFoundError:
                pass
        else:
            # Kept for later readers: the resource tracker must not unlink it when we exit.
            resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]

    def __enter__(self) -> PoseWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _heartbeat(writer: Callable[[], Optional[PoseWriter]], stop: threading.Event) -> None:
    """Add 1 to the header's heartbeat every HEARTBEAT_S until the writer closes (the writer's sign
    of life between records, RING_FORMAT.md)."""
    while not stop.wait(HEARTBEAT_S):
        w = writer()
        if w is None or not w._beat():
            return
        del w


def _create(name: str, size: int) -> shared_memory.SharedMemory:
    """Create the segment; replace a stale ring of that name (closed, or its writer is gone)."""
    try:
        return shared_memory.SharedMemory(name=name, create=True, size=size)
    except FileExistsError:
        pass
    stale = _inspect(name)
    if stale is None:
        pass  # vanished meanwhile
    elif stale == "foreign":
        raise S2MError(f"shared memory {name!r} exists and is not an s2m pose ring: choose another ring name")
    elif isinstance(stale, int):
        raise S2MError(
            f"ring {name!r} is in use by a running writer (pid {stale}): stop it or choose another ring name"
        )
    try:
        old = shared_memory.SharedMemory(name=name)
        old.close()
        old.unlink()  # unlink also unregisters it from this process's resource tracker
    except FileNotFoundError:
        pass
    return shared_memory.SharedMemory(name=name, create=True, size=size)


def _inspect(name: str):
    """None if gone, 'foreign' if not a ring, 'stale' if closed/orphaned, else the live writer pid."""
    try:
        shm = _Segment(name)
    except FileNotFoundError:
        return None
    try:
        if shm.size < HEADER_SIZE:
            return "foreign"
        header = bytes(shm.buf[:HEADER_SIZE])
    finally:
        shm.close()
    h = np.frombuffer(header, HEADER_DTYPE)[0]
    if bytes(h["magic"]).ljust(8, b"\x00") != MAGIC:
        return "foreign"
    pid = int(h["writer_pid"])
    if name in _OWNED:
        return os.getpid()  # a writer in this very process still holds it
    if int(h["closed"]) or not _pid_alive(pid) or pid == os.getpid():
        return "stale"
    return pid


class PoseReader:
    """One reader of a ring, in any process: `read()` returns the records new since the last call.

    start="oldest" begins with the oldest record still in the ring, "newest" with the next one
    written. `lost` counts every record (since the start position) that was overwritten before
    this reader got it; `overrun` and `gaps` describe the last read. Records with a bad CRC or a
    torn copy are never returned. `eof` is true once the writer closed the ring and every
    record was read or counted lost.
    """

    def __init__(
        self, name: str, *, start: str = "oldest", verify_crc: bool = True, wait: float = 0.0
    ) -> None:
        if start not in ("oldest", "newest"):
            raise S2MError(f"PoseReader start={start!r}: use 'oldest' or 'newest'")
        self.name = normalize_name(name)
        self.verify_crc = verify_crc
        self._shm: Optional[_Segment] = _open(self.name, wait)
        try:
            header = _check_header(self.name, self._shm, wait)
        except S2MError:
            self._shm.close()
            self._shm = None
            raise
        self.capacity = int(header["capacity"])
        self._needed = HEADER_SIZE + self.capacity * RECORD_SIZE
        self._final: Optional[int] = None  # once closed: the count of records actually in the slots
        self.fps = float(header["fps"])
        self.writer_pid = int(header["writer_pid"])
        self.created_ns = int(header["created_ns"])
        # the writer's progress as last seen: (write_count, heartbeat), and when it last changed
        self._progress = (int(header["write_count"]), int(header["heartbeat"]))
        self._progress_at = time.monotonic()
        self._v: Optional[_Views] = _Views(self._shm, self.capacity)
        views = self._v
        for array in (
            views.header,
            views.records,
            views.raw,
            views.seq,
            views.seq_end,
            views.write_count,
            views.closed,
        ):
            array.flags.writeable = False  # a reader must never disturb the writer
        count = self.written
        self._next = max(0, count - self.capacity) if start == "oldest" else count
        self.lost = 0  # total records this reader missed
        self.received = 0  # total records returned
        self.corrupt = 0  # records whose CRC stayed wrong after re-reads (counted in lost too)
        self.torn = 0  # copies caught half-overwritten (seqlock) or with a bad CRC, never returned
        self.overrun = 0  # records lost in the last read
        self.gaps: Tuple[Tuple[int, int], ...] = ()  # runs of lost seqs in the last read

    # --- state -------------------------------------------------------------------------------
    def _views(self) -> _Views:
        if self._v is None:
            raise S2MError(f"reader of ring {self.name!r} is closed")
        return self._v

    @property
    def position(self) -> int:
        """The seq this reader will return next."""
        return self._next

    @property
    def written(self) -> int:
        """Records the writer has written so far (once the ring is closed, no more than its slots
        hold: a header whose count runs ahead of the records never written is not believed)."""
        v = self._views()
        self._shm.check_size(self._needed)  # type: ignore[union-attr]
        count = int(v.write_count[0])
        if self._final is None and v.closed[0]:
            ends = v.seq_end[v.seq_end != EMPTY]
            self._final = int(ends.max()) + 1 if ends.size else 0
        return count if self._final is None else min(count, self._final)

    @property
    def closed(self) -> bool:
        """The writer has closed the ring (more records may still be waiting to be read)."""
        v = self._views()
        self._shm.check_size(self._needed)  # type: ignore[union-attr]
        return bool(v.closed[0])

    @property
    def eof(self) -> bool:
        """Closed and nothing left: every record was read or counted lost."""
        closed = self.closed  # flag first: the count the writer left before closing is final
        return closed and self._next >= self.written

    def writer_silent_s(self) -> float:
        """Seconds since this reader last saw the writer's `write_count` or `heartbeat` change
        (measured between calls: call it at least every second or so)."""
        v = self._views()
        self._shm.check_size(self._needed)  # type: ignore[union-attr]
        now = time.monotonic()
        progress = (int(v.write_count[0]), int(v.header["heartbeat"]))
        if progress != self._progress:
            self._progress, self._progress_at = progress, now
        return now - self._progress_at

    def writer_alive(self) -> bool:
        """Whether the writer still writes: False once its process is gone (a crash that left the
        ring open), or once it showed no progress, no record and no heartbeat, for
        WRITER_SILENT_S (a pid reused by another process, a writer stopped or hung)."""
        silent = self.writer_silent_s()
        return _pid_alive(self.writer_pid) and silent < WRITER_SILENT_S

    # --- reading -----------------------------------------------------------------------------
    def read(self, max_records: Optional[int] = None) -> List[PoseRecord]:
        """The records written since the last call (at most max_records), oldest first."""
        return self.read_batch(max_records).records()

    def read_batch(self, max_records: Optional[int] = None) -> PoseBatch:
        """Like read(), as arrays: seq [n], t [n], joints [n, 22, 3], root [n, 3], flags [n]."""
        v = self._views()
        closed = self.closed  # before the count: a closed ring's count is final
        count = self.written
        gaps: List[Tuple[int, int]] = []
        self._skip_to(count - self.capacity, gaps)
        end = count if max_records is None else min(count, self._next + max(0, int(max_records)))
        parts: List[np.ndarray] = []
        while self._next < end:
            step = min(end - self._next, _CHUNK)
            got, stopped = self._read_chunk(v, self._next, step, gaps, closed)
            parts.append(got)
            if stopped:
                break
        records = _gather(parts, RECORD_DTYPE)
        lost = sum(n for _, n in gaps)
        self.received += len(records)
        self.overrun = lost
        self.gaps = tuple(gaps)
        return PoseBatch(
            records["seq"],
            records["t"],
            records["joints"],
            records["root"],
            records["flags"],
            lost,
            self.gaps,
        )

    def _skip_to(self, seq: int, gaps: List[Tuple[int, int]]) -> None:
        """Count everything before `seq` as lost (the writer has overwritten it)."""
        if seq > self._next:
            _add_gap(gaps, self._next, seq - self._next)
            self.lost += seq - self._next
            self._next = seq

    def _read_chunk(self, v: _Views, first: int, count: int, gaps: List[Tuple[int, int]], closed: bool = False):
        """Copy records first..first+count-1 out; returns (good records, stopped early). In a closed
        ring a record not visible yet never will be: it counts as lost instead of being waited for."""
        pieces = _slices(first % self.capacity, count, self.capacity)
        # Seqlock order: confirmations, then payloads, then claims (the writer's in reverse).
        ends = _gather([v.seq_end[p] for p in pieces], np.uint64)  # [count]
        copy = _gather([v.records[p] for p in pieces], RECORD_DTYPE)  # [count] records, private
        begins = _gather([v.seq[p] for p in pieces], np.uint64)  # [count]
        want = np.arange(first, first + count, dtype=np.uint64)
        good = (ends == want) & (begins == want) & (copy["seq"] == want) & (copy["seq_end"] == want)
        if self.verify_crc:
            raw = memoryview(copy.view(np.uint8)).cast("B")
            crc = copy["crc"]
            for i in np.flatnonzero(good).tolist():
                if _crc(raw, i) != int(crc[i]):
                    good[i] = False
        overwritten = ((ends != EMPTY) & (ends > want)) | ((begins != EMPTY) & (begins > want))
        self.torn += int(np.count_nonzero(~good & (ends == want)))  # copies the seqlock or CRC caught
        keep = np.ones(count, bool)
        for i in np.flatnonzero(~good).tolist():
            seq = first + i
            state, record = ("lost", None) if overwritten[i] else self._reread(v, seq)
            if state == "ok":
                copy[i] = record
            elif state == "pending" and not closed:
                # Count published but record not visible yet (weak ordering): retry next read.
                self._next = seq
                return copy[:i][keep[:i]], True
            else:
                keep[i] = False
                _add_gap(gaps, seq, 1)
                self.lost += 1
        self._next = first + count
        return copy[keep], False

    def _reread(self, v: _Views, seq: int):
        """Read one slot again: ('ok', record), ('lost', None) or ('pending', None)."""
        slot = seq % self.capacity
        for _ in range(_RETRIES):
            end = int(v.seq_end[slot])
            record = v.records[slot].copy()
            begin = int(v.seq[slot])
            newer = [m for m in (end, begin) if m != EMPTY and m > seq]
            if newer:
                return "lost", None  # overwritten by a later lap
            if end != seq or begin != seq:
                return "pending", None
            if (
                int(record["seq"]) == seq
                and int(record["seq_end"]) == seq
                and (not self.verify_crc or zlib.crc32(record.tobytes()[:CRC_SPAN]) == int(record["crc"]))
            ):
                return "ok", record
        self.corrupt += 1  # markers agree but the bytes do not: damaged, not torn
        return "lost", None

    def wait(self, timeout: float, poll: float = 0.002) -> bool:
        """Sleep until a record is waiting or the ring is closed; False if timeout passed first."""
        deadline = time.monotonic() + timeout
        while self.written <= self._next and not self.closed:
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll)
        return True

    def follow(self, poll: float = 0.002) -> Iterator[PoseRecord]:
        """Every record from the current position until the writer closes the ring; WriterGone if
        it stops without closing it (writer_alive)."""
        last_check = time.monotonic()
        while True:
            records = self.read()
            yield from records
            if not records:
                if self.eof:
                    return
                now = time.monotonic()
                if now - last_check >= HEARTBEAT_S:
                    last_check = now
                    if not self.writer_alive():
                        raise WriterGone(self)
                time.sleep(poll)

    def close(self) -> None:
        """Detach (never unlinks: the ring belongs to its writer)."""
        self._v = None
        if self._shm is not None:
            shm, self._shm = self._shm, None
            shm.close()

    def __enter__(self) -> PoseReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _gather(parts: List[np.ndarray], dtype) -> np.ndarray:
    """Copy `parts` one after the other into one new array of exactly `dtype`.

    np.concatenate would repack a padded record dtype (308 instead of 320 bytes per record),
    moving the bytes the CRC covers.
    """
    out = np.empty(sum(len(p) for p in parts), dtype)
    done = 0
    for part in parts:
        out[done : done + len(part)] = part
        done += len(part)
    return out


def _add_gap(gaps: List[Tuple[int, int]], first: int, count: int) -> None:
    if gaps and gaps[-1][0] + gaps[-1][1] == first:
        gaps[-1] = (gaps[-1][0], gaps[-1][1] + count)
    else:
        gaps.append((first, count))


def _open(name: str, wait: float) -> _Segment:
    deadline = time.monotonic() + wait
    sizing_deadline = time.monotonic() + max(wait, 0.5)
    while True:
        try:
            segment = _Segment(name)
            # A writer creating the segment sizes it just after creating it: a reader that opens it
            # in between sees 0 bytes. Wait for the size as for the name (then _check_header refuses).
            if segment.size < HEADER_SIZE and time.monotonic() < sizing_deadline:
                segment.close()
                time.sleep(0.01)
                continue
            return segment
        except FileNotFoundError:
            if time.monotonic() >= deadline:
                raise S2MError(
                    f"ring {name!r} does not exist: start its writer (s2m run --ring NAME) or check the name"
                ) from None
            time.sleep(0.01)
        except PermissionError:
            raise S2MError(f"ring {name!r}: permission denied: run as the writer's user") from None


def _check_header(name: str, shm: _Segment, wait: float) -> np.ndarray:
    """The validated header (a copy); waits briefly for a writer still initializing it."""
    if shm.size < HEADER_SIZE:
        raise S2MError(f"shared memory {name!r} is not an s2m pose ring ({shm.size} bytes): check the name")
    deadline = time.monotonic() + max(wait, 0.5)
    view = np.ndarray((), HEADER_DTYPE, buffer=shm.buf)
    while True:
        header = view.copy()
        magic = bytes(header["magic"]).ljust(8, b"\x00")
        if magic != b"\x00" * 8 or time.monotonic() >= deadline:
            break
        time.sleep(0.01)  # a writer creates the segment zeroed and writes the magic last
    del view
    if magic != MAGIC:
        raise S2MError(
            f"shared memory {name!r} is not an s2m pose ring (magic {magic!r}, expected {MAGIC!r})"
        )
    version = int(header["version"])
    if version != VERSION:
        raise S2MError(
            f"ring {name!r} has layout version {version}, this s2m reads version {VERSION}: "
            f"use matching s2m versions for writer and reader"
        )
    layout = (int(header["header_size"]), int(header["record_size"]), int(header["joints"]))
    if layout != (HEADER_SIZE, RECORD_SIZE, JOINTS):
        raise S2MError(
            f"ring {name!r}: header_size/record_size/joints are {layout}, version {VERSION} "
            f"requires {(HEADER_SIZE, RECORD_SIZE, JOINTS)}: the writer is broken"
        )
    capacity = int(header["capacity"])
    if capacity < 2 or shm.size < HEADER_SIZE + capacity * RECORD_SIZE:
        raise S2MError(
            f"ring {name!r}: capacity {capacity} needs {HEADER_SIZE + capacity * RECORD_SIZE} bytes, "
            f"the segment has {shm.size}: the writer is broken"
        )
    return header
