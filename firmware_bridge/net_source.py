"""Insole samples from the network: the live stream Moticon's software forwards (UDP or TCP lines).

    NetSource("udp://0.0.0.0:8888")            one datagram per device tick
    NetSource("tcp://0.0.0.0:8888")            the same records as lines of a TCP stream (we listen)

A record is one line of whitespace-separated numbers: a timestamp and both insoles' values at
that tick. Which value is which comes from a column map (`ColumnMap`, `--columns FILE`; the
default and the file format are in MOTICON.md): the timestamp, then for the left and then the
right insole acceleration X Y Z [g], angular X Y Z [dps], centre of pressure X Y, pressure 1..16
[N/cm²], total force [N] (51 values). A datagram may hold several lines (each is a record).

The records carry no sequence number, so the stream's tick counter is derived from the
timestamps: the tick period is the median of the recent timestamp steps, a step of k periods
advances the counter by k and counts k - 1 lost records (drops). The timestamp's unit is the
map's (`timestamp[s]`, `[ms]`, `[us]`), or, for a bare `timestamp`, told from the first steps
(a 10..100 Hz device steps by 0.01..0.1 s, 10..100 ms or 10k..100k µs: never ambiguous).
Time then follows the serial source's rules (`serial_source.ClockMapper`): device clock, or
host clock anchored at the first record; a timestamp well behind the last one is a restarted
stream, one more than MAX_JUMP_S ahead a clock jump, and both continue the timeline from where
it was plus the host time since (a `SerialGap` says why), so the 30 Hz path never sees time go
back or leap.

Bad input is counted, never delivered (`NetStats`, shown on `s2m run`'s status line): bytes that
are not text (undecodable), tokens that are not numbers (malformed), a wrong number of values
(wrong_count), a record over MAX_RECORD_BYTES (too_long), NaN or infinite values (nonfinite: a
side with some is not delivered; a side whose values are all NaN is simply absent at that tick),
a timestamp that does not advance (stale). Bursts (many records arriving at once that span much
more time: the network held them back) and silences (no record for SILENCE_S) are counted too;
the samples of a burst are kept (their timestamps place them). Arrival times of UDP datagrams are
the kernel's (SO_TIMESTAMPNS on Linux), so this process being busy does not look like a burst.
"""
from __future__ import annotations

import collections
import math
import re
import select
import socket
import statistics
import struct
import sys
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Deque, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from .errors import BridgeError
from .features import FEATURES_PER_SIDE, SIDES
from .opengo import column_key
from .resample import MAX_CLOCK_GAP_S, SEQ_MODULO, Frame, FrameAssembler
from .samples import Sample
from .serial_source import DEFAULT_QUEUE, RESET_BACKSTEP_US, ClockMapper, SerialGap, SourceStats

MAX_RECORD_BYTES = 8192  # 51 numbers take about 500 bytes
MAX_JUMP_S = MAX_CLOCK_GAP_S  # a timestamp this far ahead of the last one is a clock jump, not lost records
SILENCE_S = 0.5  # no record for this long counts as a silence
BURST_WALL_S = 0.005  # records arriving within this of each other whose timestamps span more than
BURST_SPAN_S = 0.25  # this are a burst (the network held them back and let them go at once)
READ_TIMEOUT_S = 0.05  # how long a read waits: the stop/close latency
RECV_BUFFER = 4 << 20  # socket receive buffer: seconds of stream while the consumer is busy
MAX_TIME_US = 2.0 ** 53  # timestamps beyond this (285 years) are refused
MAX_GAPS = 10_000  # gap records kept (the oldest are forgotten)
UNIT_STEPS = 4  # timestamp steps looked at to tell the unit of a bare `timestamp`
PERIOD_STEPS = 64  # recent steps the tick period is the median of

_UNITS_US = {"s": 1e6, "ms": 1e3, "us": 1.0, "µs": 1.0}
_SIDE_WORDS = {"left": "L", "right": "R"}
# (name without side and unit) -> index among one side's 25 features (samples.py layout)
_FEATURE_INDEX: Dict[str, int] = {
    **{f"pressure {i}": i - 1 for i in range(1, 17)},
    **{f"acceleration {a}": 16 + k for k, a in enumerate("xyz")},
    **{f"angular {a}": 19 + k for k, a in enumerate("xyz")},
    "total force": 22,
    "center of pressure x": 23, "center of pressure y": 24,
    "cop x": 23, "cop y": 24,
}

DEFAULT_COLUMNS: Tuple[str, ...] = ("timestamp",) + tuple(
    f"{side} {name}" for side in ("left", "right") for name in
    [f"acceleration {a}" for a in "XYZ"] + [f"angular {a}" for a in "XYZ"]
    + [f"center of pressure {a}" for a in "XY"] + [f"pressure {i}" for i in range(1, 17)] + ["total force"])


@dataclass(frozen=True)
class ColumnMap:
    """Which value of a record is which: `names` in record order (MOTICON.md)."""

    names: Tuple[str, ...]
    time_index: int
    time_unit_us: Optional[float]  # µs per timestamp unit; None: told from the stream
    feature_index: np.ndarray  # [2, 25] int: value index of each side's features, in samples.py order

    @property
    def count(self) -> int:
        return len(self.names)

    @staticmethod
    def parse(names: Sequence[str], where: str = "column map") -> ColumnMap:
        """Names like 'timestamp[ms]', 'left acceleration X', 'right pressure 16', 'skip'."""
        index = np.full((2, FEATURES_PER_SIDE), -1, np.int64)
        time_index: Optional[int] = None
        unit_us: Optional[float] = None
        for k, name in enumerate(names):
            key = column_key(name)
            if key in ("skip", "ignore", "-"):
                continue
            if key in ("timestamp", "time"):
                if time_index is not None:
                    raise BridgeError(f"{where}: two timestamp columns (values {time_index + 1} and {k + 1})")
                time_index = k
                match = re.search(r"\[(.*)\]", name)
                if match:
                    unit = match.group(1).strip().lower()
                    if unit not in _UNITS_US:
                        raise BridgeError(f"{where}: timestamp unit [{match.group(1)}] is not one of s, ms, us")
                    unit_us = _UNITS_US[unit]
                continue
            side_word, _, rest = key.partition(" ")
            side = _SIDE_WORDS.get(side_word)
            j = _FEATURE_INDEX.get(rest)
            if side is None or j is None:
                raise BridgeError(f"{where}: value {k + 1} {name!r} is not a known column (e.g. 'timestamp[ms]', "
                                  "'left acceleration X', 'right pressure 16', 'left total force', 'skip')")
            row = SIDES.index(side)
            if index[row, j] >= 0:
                raise BridgeError(f"{where}: {name!r} appears twice (values {index[row, j] + 1} and {k + 1})")
            index[row, j] = k
        if time_index is None:
            raise BridgeError(f"{where}: no 'timestamp' column")
        if (index < 0).any():
            missing = [f"{'left' if r == 0 else 'right'} feature {j + 1}" for r, j in zip(*np.nonzero(index < 0))]
            raise BridgeError(f"{where}: lacks {len(missing)} of the 50 insole values ({', '.join(missing[:4])}"
                              f"{' ...' if len(missing) > 4 else ''}): name every one")
        return ColumnMap(tuple(names), time_index, unit_us, index)

    @staticmethod
    def load(path: Union[str, Path]) -> ColumnMap:
        """A column map file: one name per line, in record order; '#' starts a comment."""
        path = Path(path)
        try:
            if not path.is_file():
                raise BridgeError(f"--columns {path}: no such file (one column name per line, see MOTICON.md)")
            if path.stat().st_size > 1 << 20:
                raise BridgeError(f"--columns {path}: over 1 MiB, not a column map")
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise BridgeError(f"--columns {path}: cannot read it ({e})") from None
        names = [line.split("#", 1)[0].strip() for line in text.splitlines()]
        return ColumnMap.parse([n for n in names if n], where=f"--columns {path}")

    def format(self, t_us: int, left: Optional[np.ndarray], right: Optional[np.ndarray],
               unit_us: float = 1e3) -> str:
        """One record (a line without its newline): the inverse of parsing, for senders and tests.
        A side given as None is sent as NaN values (absent at that tick)."""
        values = ["nan"] * self.count
        decimals = max(0, int(round(math.log10(unit_us))))
        values[self.time_index] = f"{t_us / unit_us:.{decimals}f}"
        for row, features in enumerate((left, right)):
            if features is None:
                continue
            for j, k in enumerate(self.feature_index[row]):
                values[int(k)] = f"{float(features[j]):.9g}"
        return " ".join(values)


DEFAULT_MAP = ColumnMap.parse(DEFAULT_COLUMNS, where="default column map")


@dataclass
class NetStats(SourceStats):
    """SourceStats plus what the network can get wrong (module docstring)."""

    records: int = 0  # lines received (datagrams may hold several)
    undecodable: int = 0
    malformed: int = 0
    wrong_count: int = 0
    too_long: int = 0
    nonfinite: int = 0
    jumps: int = 0
    bursts: int = 0
    silences: int = 0
    silent_s: float = 0.0
    absent: Dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})  # all-NaN sides

    def copy(self) -> NetStats:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in ("samples_by_side", "drops_by_side", "absent"):
            values[name] = dict(values[name])
        return NetStats(**values)

    @property
    def rejected_records(self) -> int:
        return self.undecodable + self.malformed + self.wrong_count + self.too_long

    def note(self) -> str:
        """The status line's part about bad input and the network's pace (empty when nothing happened)."""
        bad = [f"{name.replace('_', ' ')} {getattr(self, name)}" for name in
               ("undecodable", "malformed", "wrong_count", "too_long", "nonfinite", "stale", "jumps")
               if getattr(self, name)]
        pace = [f"{name} {getattr(self, name)}" for name in ("bursts", "silences") if getattr(self, name)]
        parts = ([f"bad input: {', '.join(bad)}"] if bad else []) + ([f"network: {', '.join(pace)}"] if pace else [])
        return " · ".join(parts)


def parse_url(url: str) -> Tuple[str, str, int]:
    """'udp://0.0.0.0:8888' -> ('udp', '0.0.0.0', 8888); IPv6 as udp://[::]:8888."""
    match = re.fullmatch(r"(udp|tcp)://(\[[^\]]*\]|[^:/\[\]]*):(\d{1,5})/?", url.strip()) if isinstance(url, str) \
        else None
    if not match or not 0 <= int(match.group(3)) <= 65535:
        raise BridgeError(f"network source {url!r}: expected udp://HOST:PORT or tcp://HOST:PORT "
                          "(e.g. udp://0.0.0.0:8888 to listen on every interface)")
    host = match.group(2).strip("[]") or "0.0.0.0"
    return match.group(1), host, int(match.group(3))


def _monotonic_us() -> int:
    return time.monotonic_ns() // 1000


class _Stream:
    """Records -> samples: parsing, the tick counter, the clock and the counters (one per source)."""

    def __init__(self, columns: ColumnMap, clock: str, stats: NetStats) -> None:
        self.columns = columns
        self.stats = stats
        self.clock = ClockMapper(clock, _monotonic_us)
        self.unit_us = columns.time_unit_us
        self._early: List[Tuple[float, np.ndarray, List[bool], float]] = []  # before the unit is known
        self._steps: Deque[float] = collections.deque(maxlen=PERIOD_STEPS)  # µs
        self._last_raw_us: Optional[float] = None  # previous record's timestamp, µs, device clock
        self._tick = 0
        self._last_tick: Dict[str, Optional[int]] = {s: None for s in SIDES}
        self._pending: Dict[str, str] = {}  # side -> why its next sample follows a gap
        self._cluster: Optional[Tuple[float, float]] = None  # (arrival s, timestamp µs) of its first record
        self._in_burst = False
        self.gaps: Deque[SerialGap] = collections.deque(maxlen=MAX_GAPS)
        self.url = ""

    def feed(self, data: bytes, now: float) -> List[Sample]:
        """One datagram (or one TCP line): its samples, in time order."""
        out: List[Sample] = []
        for line in data.split(b"\n"):
            if line.strip():
                out += self.record(line, now)
        return out

    def record(self, line: bytes, now: float) -> List[Sample]:
        s = self.stats
        s.records += 1
        if len(line) > MAX_RECORD_BYTES:
            s.too_long += 1
            return []
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            s.undecodable += 1
            return []
        tokens = text.split()
        if len(tokens) != self.columns.count:
            s.wrong_count += 1
            return []
        try:
            values = np.array([float(t) for t in tokens], np.float64)
        except ValueError:
            s.malformed += 1
            return []
        t = values[self.columns.time_index]
        if not math.isfinite(t):
            s.nonfinite += 1
            return []
        if not abs(t) * (self.unit_us or 1.0) < MAX_TIME_US:
            s.malformed += 1  # no clock reads this: the integer timeline would overflow
            return []
        with np.errstate(over="ignore"):  # beyond float32 becomes inf: counted as nonfinite below
            features = values[self.columns.feature_index].astype(np.float32)  # [2, 25]
        present: List[bool] = []
        for row, side in enumerate(SIDES):
            finite = np.isfinite(features[row])
            if finite.all():
                present.append(True)
                continue
            present.append(False)
            if np.isnan(features[row]).all():
                s.absent[side] += 1
            else:
                s.nonfinite += 1
        if self.unit_us is None:
            self._early.append((t, features, present, now))
            return self._decide_unit(now)
        return self._accept(t * self.unit_us, features, present, now)

    def _decide_unit(self, now: float) -> List[Sample]:
        times = [e[0] for e in self._early]
        steps = [b - a for a, b in zip(times, times[1:]) if b > a]
        if len(steps) < UNIT_STEPS:
            if len(self._early) >= 4 * UNIT_STEPS:  # no time steps to tell from: not a usable start
                self.stats.stale += len(self._early)
                self._early = []
            return []
        step = statistics.median(steps)
        per = next((per for per in (1e6, 1e3, 1.0) if 2_000 <= step * per <= 500_000), None)  # 2..500 Hz
        if per is None:
            raise BridgeError(f"network source {self.url}: timestamps step by {step:g} units, which is no device "
                              "rate in s, ms or µs: name the unit in --columns (timestamp[s], timestamp[ms], "
                              "timestamp[us])")
        self.unit_us = per
        early, self._early = self._early, []
        out: List[Sample] = []
        for t, features, present, arrived in early:
            out += self._accept(t * per, features, present, arrived)
        return out

    def _accept(self, t_us_raw: float, features: np.ndarray, present: List[bool], now: float) -> List[Sample]:
        s = self.stats
        reason: Optional[str] = None
        if self._last_raw_us is not None:
            step = t_us_raw - self._last_raw_us
            if step < -RESET_BACKSTEP_US:
                reason = "reset"
                s.resets += 1
            elif step > MAX_JUMP_S * 1e6:
                reason = "jump"
                s.jumps += 1
            elif step <= 0:
                s.stale += 1
                return []
            if reason is None:
                self._steps.append(step)
                period = statistics.median(self._steps)
                ticks = max(1, int(round(step / period)))
            else:
                self.clock.continue_after_reset(int(round(t_us_raw)))
                ticks = 1
            self._tick += ticks
        self._last_raw_us = t_us_raw
        self._note_burst(now, t_us_raw)
        t_us = self.clock.map(int(round(t_us_raw)))
        out: List[Sample] = []
        for row, side in enumerate(SIDES):
            if not present[row]:
                continue
            last = self._last_tick[side]
            why = reason or self._pending.pop(side, None)
            missing = 0 if last is None or why is not None else self._tick - last - 1
            if why is not None or missing:
                self.gaps.append(SerialGap(side, why or "drop", missing, t_us, self.url))
                s.drops += missing
                s.drops_by_side[side] += missing
            self._last_tick[side] = self._tick
            v = features[row]
            out.append(Sample(side, self._tick % SEQ_MODULO, t_us, v[0:16].copy(), v[16:19].copy(), v[19:22].copy(),
                              float(v[22]), v[23:25].copy()))
            s.samples += 1
            s.samples_by_side[side] += 1
        return out

    def _note_burst(self, now: float, t_us: float) -> None:
        if self._cluster is None or now - self._cluster[0] >= BURST_WALL_S:
            self._cluster, self._in_burst = (now, t_us), False
            return
        if not self._in_burst and t_us - self._cluster[1] > BURST_SPAN_S * 1e6:
            self.stats.bursts += 1
            self._in_burst = True

    def lost_connection(self) -> None:
        """A TCP peer went away: the next sample of each side follows a gap."""
        self.clock.reanchor()
        self._last_raw_us = None
        self._steps.clear()
        for side in SIDES:
            self._pending[side] = "reconnect"


class NetSource:
    """Samples of both insoles from a UDP or TCP stream (module docstring).

    The same interface as SerialSource: iterate it (or `get`) for Samples, `frames()` for 30 Hz
    Frames, `stats()` and `gaps` from any thread, `close()` (or `with`) to stop. `address` is the
    bound (host, port), useful with port 0.
    """

    def __init__(self, url: str, *, columns: Optional[ColumnMap] = None, clock: Optional[str] = None,
                 idle_timeout: Optional[float] = None, max_queue: int = DEFAULT_QUEUE) -> None:
        self.kind, host, port = parse_url(url)
        self.url = url
        clock = clock or "device"
        if clock not in ("device", "host"):
            raise BridgeError(f"NetSource: clock must be 'device' or 'host', got {clock!r}")
        if idle_timeout is not None and not idle_timeout > 0:
            raise BridgeError(f"NetSource: idle_timeout must be > 0 seconds or None, got {idle_timeout!r}")
        self.columns = columns or DEFAULT_MAP
        self.idle_timeout = idle_timeout
        self._stats = NetStats()
        self._stream = _Stream(self.columns, clock, self._stats)
        self._stream.url = url
        self._cond = threading.Condition()
        self._queue: Deque[Sample] = collections.deque()
        self._max_queue = int(max_queue)
        self._stop = threading.Event()
        self._failure: Optional[str] = None
        self._last_arrival: Optional[float] = None
        self._silent_since: Optional[float] = None
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        kind = socket.SOCK_DGRAM if self.kind == "udp" else socket.SOCK_STREAM
        self._sock = socket.socket(family, kind)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if self.kind == "udp":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
            self._sock.bind((host, port))
            if self.kind == "tcp":
                self._sock.listen(1)
        except OSError as e:
            self._sock.close()
            raise BridgeError(f"network source {url}: cannot listen on {host}:{port} ({e.strerror or e}): "
                              "choose a free port, or an address of this machine") from None
        self.address: Tuple[str, int] = self._sock.getsockname()[:2]
        self._thread = threading.Thread(target=self._run, name=f"s2m-net {url}", daemon=True)
        self._thread.start()

    # ---- consumer side ----

    def get(self, timeout: Optional[float] = None) -> Optional[Sample]:
        """The next sample, or None after `timeout` seconds (or once the source is closed)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                if self._queue:
                    return self._queue.popleft()
                if self._failure is not None:
                    raise BridgeError(self._failure)
                if self._stop.is_set():
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)

    def __iter__(self) -> Iterator[Sample]:
        while True:
            sample = self.get(timeout=self.idle_timeout)
            if sample is None:
                return
            yield sample

    def frames(self, rate: float = 30.0, max_gap_s: float = 0.2) -> Iterator[Frame]:
        assembler = FrameAssembler(rate=rate, max_gap_s=max_gap_s)
        for sample in self:
            yield from assembler.push(sample)
        yield from assembler.flush()

    def stats(self) -> NetStats:
        with self._cond:
            snap = self._stats.copy()
            if self._silent_since is not None:
                snap.silent_s += time.monotonic() - self._silent_since
            return snap

    def status_note(self) -> str:
        """Bad-input counts for a status line ('' when there were none)."""
        return self.stats().note()

    @property
    def gaps(self) -> List[SerialGap]:
        with self._cond:
            return list(self._stream.gaps)

    @property
    def ports(self) -> List[str]:
        return [self.url]

    def close(self) -> None:
        """Stop the reader thread and close the socket; buffered samples can still be read."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        try:
            self._sock.close()
        except OSError:
            pass

    def __enter__(self) -> NetSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- reader-thread side ----

    def _run(self) -> None:
        try:
            if self.kind == "udp":
                self._serve_udp()
            else:
                self._serve_tcp()
        except BridgeError as e:
            self._fail(str(e))
        except Exception as e:  # a dead reader must not look like a quiet stream
            self._fail(f"network reader for {self.url} stopped on an internal error ({type(e).__name__}: {e}); "
                       "please report it")

    def _serve_udp(self) -> None:
        sock = self._sock
        sock.settimeout(READ_TIMEOUT_S)
        stamped = _kernel_timestamps(sock)
        while not self._stop.is_set():
            try:
                if stamped:
                    data, ancillary, _, _ = sock.recvmsg(65536, socket.CMSG_SPACE(16))
                else:
                    data, ancillary = sock.recv(65536), []
            except socket.timeout:
                self._quiet()
                continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            self._deliver(data, _arrival(ancillary))

    def _serve_tcp(self) -> None:
        listener = self._sock
        listener.settimeout(READ_TIMEOUT_S)
        while not self._stop.is_set():
            try:
                peer, _ = listener.accept()
            except socket.timeout:
                self._quiet()
                continue
            except OSError:
                if self._stop.is_set():
                    return
                raise
            with peer:
                self._read_lines(peer)
            with self._cond:
                self._stream.lost_connection()
                self._stats.reconnects += 1

    def _read_lines(self, peer: socket.socket) -> None:
        buffer = b""
        skipping = False  # inside a line that is already too long
        while not self._stop.is_set():
            ready, _, _ = select.select([peer], [], [], READ_TIMEOUT_S)
            if not ready:
                self._quiet()
                continue
            try:
                data = peer.recv(65536)
            except OSError:
                return
            if not data:
                return
            buffer += data
            cut = buffer.rfind(b"\n")
            if cut < 0:
                if len(buffer) > MAX_RECORD_BYTES:
                    if not skipping:
                        with self._cond:
                            self._stats.records += 1
                            self._stats.too_long += 1
                    buffer, skipping = b"", True
                continue
            lines, buffer = buffer[:cut], buffer[cut + 1:]
            if skipping:
                lines = lines.split(b"\n", 1)[1] if b"\n" in lines else b""
                skipping = False
            self._deliver(lines)

    def _deliver(self, data: bytes, arrival: Optional[float] = None) -> None:
        """`arrival`: when the kernel received the datagram (s, any epoch), so that bursts are the
        network's and not this process being busy; else now."""
        now = time.monotonic()
        with self._cond:
            if self._silent_since is not None:
                self._stats.silent_s += now - self._silent_since
                self._silent_since = None
            self._last_arrival = now
            samples = self._stream.feed(data, now if arrival is None else arrival)
            for sample in samples:
                if len(self._queue) >= self._max_queue:
                    self._queue.popleft()
                    self._stats.overflows += 1
                self._queue.append(sample)
            if samples:
                self._cond.notify_all()

    def _quiet(self) -> None:
        now = time.monotonic()
        with self._cond:
            if self._last_arrival is not None and self._silent_since is None and now - self._last_arrival > SILENCE_S:
                self._stats.silences += 1
                self._silent_since = self._last_arrival

    def _fail(self, message: str) -> None:
        with self._cond:
            self._failure = message
            self._cond.notify_all()


_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)


def _kernel_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival (Linux SO_TIMESTAMPNS); False where it cannot."""
    if _SO_TIMESTAMPNS is None or not hasattr(sock, "recvmsg"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _arrival(ancillary: List[Tuple[int, int, bytes]]) -> Optional[float]:
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            seconds, nanoseconds = struct.unpack("qq", data[:16])
            return seconds + nanoseconds * 1e-9
    return None


def is_net_url(url: str) -> bool:
    return isinstance(url, str) and url.strip().lower().startswith(("udp://", "tcp://"))
