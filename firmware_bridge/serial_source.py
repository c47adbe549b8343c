"""Insole samples from serial ports: pyserial transport, protocol decoding, drop and gap tracking.

Layers, in the spirit of pyserial's `serial.threaded`: a reader thread per port owns the
transport (open, read, reconnect with exponential backoff) and hands bytes to a
`protocol.Decoder`; `SequenceTracker` and `ClockMapper` turn decoded samples into one stream
per side; the caller iterates Samples (or 30 Hz Frames through `FrameAssembler`).

Rules the stream follows:
- Sequence numbers (per side, 16-bit wrap): a sample 1..32767 ahead of the side's last accepted
  one is accepted and the skipped numbers are counted as drops (and a `SerialGap` is recorded);
  a duplicate or a sample from the past half of the circle (late, reordered) is discarded and
  counted as stale. After a reconnect or a device reset the next sample is accepted whatever
  its number, and a `SerialGap` says why. The numbers cannot count past half their circle: when
  the device clock says more time passed since the side's last sample than a quarter of the
  circle's samples take (`SEQ_TRUSTED_TICKS` of the side's sample period: 164 s at 100 Hz; 5 s
  while the period is not yet known), the sample is accepted whatever its number (a clock jump or
  a long silence, reason "jump", nothing counted as lost: how many were lost is unknown).
- Time: `clock="device"` keeps the device timestamps (one device serving both insoles, or
  synchronised devices); `clock="host"` anchors each port's device clock to the host's monotonic
  clock at the first sample after every (re)connect (two independent devices, one per side;
  alignment is as good as the first sample's latency, a few ms over USB). A side whose clock
  jumps back by more than `RESET_BACKSTEP_US` is a rebooted device: its port is re-anchored so
  time keeps increasing, as the FrameAssembler needs.
- Order: one port delivers in the device's order. Two ports are merged in time order (the
  FrameAssembler needs the sides roughly in step): a sample waits until the other side has one
  at least as late, or at most `merge_wait_s` when the other side is silent.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, fields
from typing import Any, Callable, Deque, Dict, Iterator, List, Optional, Sequence, Tuple

from .errors import BridgeError
from .features import SIDES
from .protocol import Decoder, DecoderStats
from .resample import MAX_CLOCK_GAP_S, Frame, FrameAssembler
from .samples import Sample
from .sources import SourceStats

SEQ_MODULO = 1 << 16
SEQ_HALF = SEQ_MODULO // 2
RESET_BACKSTEP_US = 1_000_000  # a clock going back more than this is a rebooted device
# A time step between two samples of one side longer than this many sample periods is one that
# the 16-bit numbers cannot measure (they wrap after 65536; a sample 32768 ahead looks stale):
# half the numbers' own reach, a margin for a period that drifts.
SEQ_TRUSTED_TICKS = SEQ_HALF // 2
UNKNOWN_PERIOD_TRUST_US = int(MAX_CLOCK_GAP_S * 1e6)  # before a side's period is known
DEFAULT_BAUDRATE = 460_800  # 2 insoles x 100 Hz x 119 bytes x 10 bits = 238 kbit/s
READ_TIMEOUT_S = 0.05  # how long a read waits for a first byte: the stop/close latency
SOCKET_READ_CHUNK = 4096
CONNECT_TIMEOUT_S = 1.5  # socket:// connect: an unreachable host is reported within 2 s, then retried


def _bounded_connects() -> None:
    """pyserial's socket:// handler waits POLL_TIMEOUT (5 s) for a connection; bound it, so that an
    unreachable host is reported and retried as quickly as a refused one."""
    try:
        from serial.urlhandler import protocol_socket
    except ImportError:  # pragma: no cover - a pyserial without the socket handler
        return
    protocol_socket.POLL_TIMEOUT = min(getattr(protocol_socket, "POLL_TIMEOUT", CONNECT_TIMEOUT_S),
                                       CONNECT_TIMEOUT_S)


def probe(url: str, baudrate: int = 460_800) -> Optional[str]:
    """Open and close `url` once: None when it opens, else why not (for a check before a session)."""
    _bounded_connects()
    serial = _pyserial()
    try:
        serial.serial_for_url(url, baudrate=baudrate, timeout=READ_TIMEOUT_S).close()
    except (serial.SerialException, OSError, ValueError) as e:
        return str(e)
    return None
DEFAULT_QUEUE = 20_000  # samples buffered for a slow consumer (100 s of two insoles)
MERGE_WAIT_S = 0.25  # two ports: how long one side's samples wait for the other side's


def _pyserial() -> Any:
    """pyserial, imported when a port is opened: the clock and sequence rules here need none."""
    import serial

    return serial


@dataclass(frozen=True)
class SerialGap:
    """A break in one side's sample stream."""

    side: str
    # "drop" (sequence numbers skipped), "reconnect" (port lost and back), "reset" (device rebooted),
    # "jump" (the device clock moved further than the sequence numbers can count)
    reason: str
    missing: int  # samples lost according to the sequence numbers (0 when they cannot tell)
    t_us: int  # time of the first sample after the gap, on the source's timeline
    port: str


class SequenceTracker:
    """Per side: accept the next sample (counting skipped numbers) or call it stale."""

    def __init__(self) -> None:
        self._last: Dict[str, int] = {}

    def check(self, side: str, seq: int) -> Optional[int]:
        """Missing numbers before `seq` (>= 0) if it is accepted, None if it is stale."""
        last = self._last.get(side)
        if last is None:
            self._last[side] = seq
            return 0
        ahead = (seq - last) % SEQ_MODULO
        if ahead == 0 or ahead >= SEQ_HALF:
            return None
        self._last[side] = seq
        return ahead - 1

    def forget(self, side: str) -> Optional[int]:
        """Restart `side` (reconnect, reset); returns its last accepted number."""
        return self._last.pop(side, None)


class ClockMapper:
    """Device timestamps of one port -> the source's timeline (see the module docstring)."""

    def __init__(self, mode: str, now_us: Callable[[], int]) -> None:
        self.mode = mode
        self._now_us = now_us
        self._offset_us: Optional[int] = 0 if mode == "device" else None
        self._last: Optional[Tuple[int, int]] = None  # (timeline µs, host µs) of the newest sample

    def reanchor(self) -> None:
        """Forget the host anchor (the port reconnected: the device may have rebooted)."""
        if self.mode == "host":
            self._offset_us = None

    def map(self, t_us: int) -> int:
        if self._offset_us is None:
            self._offset_us = self._now_us() - t_us
        out = t_us + self._offset_us
        self._note(out)
        return out

    def is_reset(self, t_us: int, side_last_us: Optional[int]) -> bool:
        """True when `t_us` lands well before the side's previous sample: the device rebooted."""
        if side_last_us is None or self._offset_us is None:
            return False
        return t_us + self._offset_us < side_last_us - RESET_BACKSTEP_US

    def continue_after_reset(self, t_us: int) -> None:
        """Re-anchor so the rebooted clock continues where the old one stopped, plus host time since."""
        last_out, last_host = self._last if self._last is not None else (0, self._now_us())
        elapsed = max(1, self._now_us() - last_host)
        self._offset_us = last_out + elapsed - t_us

    def _note(self, out: int) -> None:
        if self._last is None or out >= self._last[0]:
            self._last = (out, self._now_us())


def _monotonic_us() -> int:
    return time.monotonic_ns() // 1000


def _check_url(url: object, name: str) -> str:
    if not isinstance(url, str) or not url:
        raise BridgeError(f"SerialSource: {name} must be a device path or pyserial URL "
                          f"(/dev/ttyACM0, loop://, socket://host:port), got {url!r}")
    return url


class _Port:
    """One serial port: its reader thread, decoder and clock."""

    def __init__(self, source: SerialSource, url: str, sides: Sequence[str]) -> None:
        self.source = source
        self.url = url
        self.sides = tuple(sides)
        self.decoder = Decoder()
        self.clock = ClockMapper(source.clock, source._now_us)
        self.serial: Optional[Any] = None  # a pyserial SerialBase while open
        self.was_open = False  # opened at least once: a later open is a reconnect
        self.last_error = ""
        self.lock = threading.Lock()  # guards `serial` between the reader and `write`
        self.thread = threading.Thread(target=self._run, name=f"s2m-serial {url}", daemon=True)
        self._chunked = url.startswith(("socket://", "rfc2217://"))  # in_waiting only says "some"

    def open(self) -> bool:
        if self.url.startswith("socket://"):
            _bounded_connects()
        try:
            port = _pyserial().serial_for_url(self.url, baudrate=self.source.baudrate, timeout=READ_TIMEOUT_S)
        except (_pyserial().SerialException, OSError, ValueError) as e:
            self.last_error = str(e)
            return False
        with self.lock:
            self.serial = port
        reopened, self.was_open = self.was_open, True
        if reopened:
            self.source._reconnected(self)
        return True

    def close(self) -> None:
        with self.lock:
            port, self.serial = self.serial, None
        if port is not None:
            try:
                port.close()
            except (_pyserial().SerialException, OSError):
                pass

    def _run(self) -> None:
        try:
            self._serve()
        except Exception as e:  # a dead reader must not look like a quiet device
            self.source._fail(f"serial reader for {self.url} stopped on an internal error "
                              f"({type(e).__name__}: {e}); please report it")
            self.close()

    def _serve(self) -> None:
        stop = self.source._stop
        delay_first, delay_max = self.source.backoff
        delay = delay_first
        while not stop.is_set():
            if self.serial is None:
                if not self.open():
                    if stop.wait(delay):
                        break
                    delay = min(delay * 2.0, delay_max)
                    continue
                delay = delay_first
            self._pump()
            self.close()
            self.source._decoder_done(self)
            if stop.is_set():
                break
            if not self.source.reconnect:
                self.source._fail(f"serial port {self.url} was lost ({self.last_error}); "
                                  "pass reconnect=True to wait for it to come back")
                break
            self.source._lost(self)
        self.close()

    def _pump(self) -> None:
        """Read until the port fails or the source stops."""
        port = self.serial
        stop = self.source._stop
        while port is not None and not stop.is_set():
            try:
                size = SOCKET_READ_CHUNK if self._chunked else max(1, port.in_waiting)
                data = port.read(size)
            except Exception as e:  # the transport boundary: any failure means "port lost"
                self.last_error = f"{type(e).__name__}: {e}"
                return
            if data:
                self.source._deliver(self, self.decoder.feed(data))


class SerialSource:
    """Samples of both insoles from one serial port (`url`) or one per side (`url`, `url_right`).

    Iterate it for Samples, or call `frames()` for 30 Hz Frames. Close it (or use `with`) to stop
    the reader threads. `stats()` and `gaps` can be read at any time from any thread.
    """

    def __init__(
        self,
        url: str,
        *,
        url_right: Optional[str] = None,
        baudrate: int = DEFAULT_BAUDRATE,
        reconnect: bool = True,
        backoff: Tuple[float, float] = (0.05, 2.0),
        clock: Optional[str] = None,
        idle_timeout: Optional[float] = None,
        max_queue: int = DEFAULT_QUEUE,
        merge_wait_s: float = MERGE_WAIT_S,
    ) -> None:
        _check_url(url, "url")
        if url_right is not None:
            _check_url(url_right, "url_right")
        if not (len(backoff) == 2 and 0 < backoff[0] <= backoff[1]):
            raise BridgeError("SerialSource: backoff must be (first_s, max_s) with 0 < first <= max, "
                              f"got {backoff!r}")
        clock = clock or "device"
        if clock not in ("device", "host"):
            raise BridgeError(f"SerialSource: clock must be 'device' or 'host', got {clock!r}")
        if idle_timeout is not None and not idle_timeout > 0:
            raise BridgeError(f"SerialSource: idle_timeout must be > 0 seconds or None, got {idle_timeout!r}")
        self.baudrate = int(baudrate)
        self.reconnect = bool(reconnect)
        self.backoff = (float(backoff[0]), float(backoff[1]))
        self.clock = clock
        self.idle_timeout = idle_timeout
        self._now_us = _monotonic_us
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._queue: Deque[Sample] = collections.deque()
        self._max_queue = int(max_queue)
        self._held: Dict[str, Deque[Tuple[Sample, float]]] = {s: collections.deque() for s in SIDES}
        self._merge_wait_s = float(merge_wait_s)
        self._failure: Optional[str] = None
        self._stats = SourceStats()
        self._gaps: List[SerialGap] = []
        self._tracker = SequenceTracker()
        self._last_t: Dict[str, int] = {}
        self._last_device_t: Dict[str, Tuple[int, int]] = {}  # side -> (device µs, seq) of its last sample
        self._period_us: Dict[str, int] = {}  # side -> its last time step between consecutive numbers
        self._pending_reason: Dict[str, str] = {}  # side -> why its next sample follows a gap
        self._finished_decoders = DecoderStats()  # counts of decoders already replaced
        if url_right is None:
            self._ports = [_Port(self, url, SIDES)]
        else:
            self._ports = [_Port(self, url, ("L",)), _Port(self, url_right, ("R",))]
        self._merge = len(self._ports) > 1
        for port in self._ports:
            if not port.open() and not self.reconnect:
                self.close()
                raise BridgeError(f"cannot open serial port {port.url}: {port.last_error}; "
                                  "check the device path (or pass reconnect=True to wait for it)")
        for port in self._ports:
            port.thread.start()

    # ---- consumer side ------------------------------------------------------------------------

    def get(self, timeout: Optional[float] = None) -> Optional[Sample]:
        """The next sample, or None after `timeout` seconds (or once the source is closed)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                ended = self._failure is not None or self._stop.is_set()
                self._release_held(force=ended)
                if self._queue:
                    return self._queue.popleft()
                if self._failure is not None:
                    raise BridgeError(self._failure)
                if self._stop.is_set():
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                # Held samples of a two-port merge fall due without any new data arriving.
                wake = self._merge_wait_s / 4 if any(self._held.values()) else None
                self._cond.wait(wake if left is None else left if wake is None else min(left, wake))

    def __iter__(self) -> Iterator[Sample]:
        """Samples until close(), a lost port without reconnect, or `idle_timeout` without data."""
        while True:
            sample = self.get(timeout=self.idle_timeout)
            if sample is None:
                return
            yield sample

    def frames(self, rate: float = 30.0, max_gap_s: float = 0.2) -> Iterator[Frame]:
        """The samples as `rate` Hz Frames (resample.FrameAssembler); flushed when the stream ends."""
        assembler = FrameAssembler(rate=rate, max_gap_s=max_gap_s)
        for sample in self:
            yield from assembler.push(sample)
        yield from assembler.flush()

    def write(self, data: bytes, side: Optional[str] = None) -> int:
        """Send bytes to the device (the port of `side`, default the first): commands, or a loop:// test."""
        port = self._ports[-1] if side == "R" and len(self._ports) == 2 else self._ports[0]
        with port.lock:
            if port.serial is None:
                raise BridgeError(f"serial port {port.url} is not open (device absent?): try again later")
            try:
                return int(port.serial.write(data) or 0)
            except (_pyserial().SerialException, OSError) as e:
                raise BridgeError(f"writing to serial port {port.url} failed: {e}") from e

    def stats(self) -> SourceStats:
        """A consistent snapshot of the counters, decoder counts included."""
        with self._cond:
            snap = self._stats.copy()
            decoded = [self._finished_decoders] + [p.decoder.stats.copy() for p in self._ports]
        snap.crc_errors = sum(d.crc_errors for d in decoded)
        snap.rejected = sum(d.rejected for d in decoded)
        snap.bytes_skipped = sum(d.bytes_skipped for d in decoded)
        return snap

    @property
    def gaps(self) -> List[SerialGap]:
        with self._cond:
            return list(self._gaps)

    @property
    def ports(self) -> List[str]:
        return [p.url for p in self._ports]

    def port_problems(self) -> List[Tuple[str, str]]:
        """(url, why it does not open) for each port that is not open now (retried with backoff)."""
        return [(p.url, p.last_error or "not open") for p in self._ports if p.serial is None]

    def close(self) -> None:
        """Stop the reader threads and close the ports; buffered samples can still be read."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for port in self._ports:
            if port.thread.is_alive() and port.thread is not threading.current_thread():
                port.thread.join(timeout=2.0)
            port.close()

    def __enter__(self) -> SerialSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- reader-thread side -------------------------------------------------------------------

    def _deliver(self, port: _Port, samples: List[Sample]) -> None:
        if not samples:
            return
        with self._cond:
            for sample in samples:
                self._admit(port, sample)
            self._release_held(force=False)
            self._cond.notify_all()

    def _admit(self, port: _Port, sample: Sample) -> None:
        """Sequence, clock and queue rules for one decoded sample (holding the lock)."""
        side = sample.side
        stats = self._stats
        if side not in port.sides:
            stats.wrong_port += 1
            return
        if port.clock.is_reset(sample.t_us, self._last_t.get(side)):
            stats.resets += 1
            port.clock.continue_after_reset(sample.t_us)
            for s in port.sides:
                self._tracker.forget(s)
                self._pending_reason[s] = "reset"
        reason = self._pending_reason.get(side)
        beyond = self._beyond_sequence(side, sample.t_us)
        if reason is None and beyond:
            reason = "jump"  # the numbers may have wrapped: the clock says this sample is new
        if reason is not None:
            previous = self._tracker.forget(side)
            missing = 0 if previous is None or reason in ("reset", "jump") or beyond \
                else (sample.seq - previous - 1) % SEQ_MODULO
            missing = missing if missing < SEQ_HALF else 0
            self._tracker.check(side, sample.seq)
        else:
            checked = self._tracker.check(side, sample.seq)
            if checked is None:
                stats.stale += 1
                return
            missing = checked
        self._note_device_time(side, sample.t_us, sample.seq, consecutive=reason is None and missing == 0)
        sample.t_us = port.clock.map(sample.t_us)
        self._last_t[side] = sample.t_us
        if reason is not None or missing:
            self._pending_reason.pop(side, None)
            self._gaps.append(SerialGap(side, reason or "drop", missing, sample.t_us, port.url))
            stats.drops += missing
            stats.drops_by_side[side] += missing
        stats.samples += 1
        stats.samples_by_side[side] += 1
        if self._merge:
            self._held[side].append((sample, time.monotonic()))
        else:
            self._enqueue(sample)

    def _beyond_sequence(self, side: str, t_us: int) -> bool:
        """True when the device clock moved further since the side's last sample than its sequence
        numbers can count (they wrap): whatever the number says, the sample is not stale."""
        last = self._last_device_t.get(side)
        if last is None:
            return False
        period = self._period_us.get(side)
        trusted = SEQ_TRUSTED_TICKS * period if period is not None else UNKNOWN_PERIOD_TRUST_US
        return t_us - last[0] > trusted

    def _note_device_time(self, side: str, t_us: int, seq: int, consecutive: bool) -> None:
        last = self._last_device_t.get(side)
        if consecutive and last is not None and (seq - last[1]) % SEQ_MODULO == 1 and t_us > last[0]:
            self._period_us[side] = t_us - last[0]
        self._last_device_t[side] = (t_us, seq)

    def _enqueue(self, sample: Sample) -> None:
        if len(self._queue) >= self._max_queue:
            self._queue.popleft()
            self._stats.overflows += 1
        self._queue.append(sample)

    def _release_held(self, force: bool) -> None:
        """Two ports: move held samples to the queue in time order (holding the lock)."""
        left, right = self._held["L"], self._held["R"]
        now = time.monotonic()
        while left or right:
            if left and right:
                first = left if left[0][0].t_us <= right[0][0].t_us else right
            else:
                first = left or right
                if not force and now - first[0][1] < self._merge_wait_s:
                    break  # the other side may still deliver an earlier sample
            self._enqueue(first.popleft()[0])

    def _reconnected(self, port: _Port) -> None:
        with self._cond:
            self._stats.reconnects += 1

    def _lost(self, port: _Port) -> None:
        with self._cond:
            port.clock.reanchor()
            for side in port.sides:
                self._pending_reason[side] = "reconnect"

    def _decoder_done(self, port: _Port) -> None:
        """The port closed: a partial frame is lost; fold the decoder's counts into the totals."""
        with self._cond:
            port.decoder.reset()
            done = port.decoder.stats
            total = self._finished_decoders
            for f in fields(DecoderStats):
                setattr(total, f.name, getattr(total, f.name) + getattr(done, f.name))
            port.decoder = Decoder()

    def _fail(self, message: str) -> None:
        with self._cond:
            self._failure = message
            self._cond.notify_all()
