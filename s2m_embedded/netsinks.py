"""Poses over the network, behind the pose-sink interface (write / flush / close / abort).

    --publish udp://HOST:PORT   one JSON datagram per pose, the fields of `s2m tail`:
                                {"seq", "t", "flags", "root": [x, y, z], "joints": [[x, y, z] x 22]}
    --publish osc://HOST:PORT   OSC 1.0 messages per pose (osc.py), one datagram each:
                                /s2m/frame  i seq, f t (s), i flags
                                /s2m/joints 66 f: the 22 joints' x, y, z in joint order (metres, Y up)
                                /s2m/root   3 f
                                /s2m/contact i L heel, i L toe, i R heel, i R toe (loaded 0/1),
                                             i L locked, i R locked (the contact stage; flag bits 3-8)
    --publish lsl[:NAME]        a Lab Streaming Layer outlet (pylsl, imported only here), stream NAME
                                (default "s2m"), type "MoCap", 73 float32 channels at 30 Hz:
                                0-65 the joints' x, y, z (joint j at 3j..3j+2, metres), 66-68 root,
                                69-72 contact L heel, L toe, R heel, R toe; the channel labels say so

A window's poses come at once; one thread sends every sink's poses paced at the pose rate (times
`pace` for a paced replay; at once when pace is 0), so a consumer sees a steady stream, and the
session never waits for the network (a backlog of more than 2 s goes four times faster until it is
shorter, spread out still: a burst would overflow the receivers' socket buffers). Its queue is
bounded: when poses come faster than they can be sent the oldest are dropped and counted. A
consumer that is not there costs a counter, never the session: a send that fails is counted as
lost, never raised. A full socket buffer loses that pose only. Any other failure (ECONNREFUSED
after an ICMP port-unreachable: the UDP socket is connected so that the kernel reports it; no
route; a host that is down) means the consumer is unreachable: one warning line, then the sink
backs off (no sends; the poses that come due meanwhile are lost, counted, and never sent late)
and tries again on a fresh socket after 0.25 s, then 0.5, 1, 2 and at most 4 s between tries.
Once sends go through again (three in a row: a refused datagram shows only on the send after it)
one line says so, with the time it was unreachable and the poses lost meanwhile. `status()` gives
the rate and the loss for the status line (and `UNREACHABLE` while backing off).
"""
from __future__ import annotations

import collections
import errno
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Deque, List, Optional, Tuple

import numpy as np

from . import osc
from .cmd_tail import format_lines
from .errors import S2MError
from .outputs import FLAG_CONTACT_SHIFT, FLAG_LOCK_SHIFT, contact_flags
from .ring import PoseBatch
from .sequence import FPS, Motion
from .skeleton import JOINT_NAMES

QUEUE_S = 10.0  # seconds of poses a sink holds before its oldest are dropped
CATCH_UP_S = 2.0  # a backlog longer than this is sent CATCH_UP_SPEED times faster
CATCH_UP_SPEED = 4.0
SLACK_S = 0.005  # a pose due this soon goes now: the sinks' sends share one wake-up
LSL_CHANNELS = 73
JSON_DECIMALS = 5  # as `s2m tail`'s default
BACKOFF_S = (0.25, 4.0)  # an unreachable consumer: first and longest wait between tries, doubling
RECOVERED_SENDS = 3  # sends in a row that must go through before a consumer counts as back
TRANSIENT = {errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS, errno.EINTR}  # a full buffer: that pose only


def parse_publish(spec: str) -> Tuple[str, Any]:
    """'udp://HOST:PORT', 'osc://HOST:PORT' or 'lsl[:NAME]' -> (kind, (host, port) or name)."""
    text = str(spec)
    if text == "lsl" or text.startswith("lsl:"):
        name = text[4:] or "s2m"
        return "lsl", name
    scheme, sep, rest = text.partition("://")
    host, colon, port = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or scheme not in ("udp", "osc") or not colon or not host or not port.isdigit() \
            or not 1 <= int(port) <= 65535:
        raise S2MError(f"--publish {spec}: give udp://HOST:PORT, osc://HOST:PORT or lsl[:NAME] "
                       "(e.g. osc://192.168.1.20:9000)")
    return scheme, (host, int(port))


class _Pacer(threading.Thread):
    """The one sender thread of every network sink in the process: each pose period it sends each
    sink's next pose that is due (one wake-up a period for all sinks, not one per sink)."""

    def __init__(self) -> None:
        super().__init__(name="s2m-net-sinks", daemon=True)
        self.cond = threading.Condition()
        self.sinks: List[PacedSink] = []

    def run(self) -> None:
        while True:
            ready: List[Tuple[PacedSink, Any]] = []
            with self.cond:
                now = time.monotonic()
                wait = 0.5
                for sink in self.sinks:
                    if not sink._queue:
                        continue
                    if sink._take_due(now):
                        ready.append((sink, sink._queue.popleft()))
                        sink._sending += 1
                    else:
                        wait = min(wait, sink._due - now)
                if not ready:
                    self.cond.wait(max(0.0, wait))
                    continue
            for sink, item in ready:  # the sends outside the lock: write() never waits for the network
                sink._deliver(item)
            with self.cond:
                for sink, _ in ready:
                    sink._sending -= 1
                self.cond.notify_all()  # a closing sink waits for its queue to empty and its last send


_PACER: Optional[_Pacer] = None
_PACER_LOCK = threading.Lock()


def _pacer() -> _Pacer:
    global _PACER
    with _PACER_LOCK:
        if _PACER is None or not _PACER.is_alive():
            _PACER = _Pacer()
            _PACER.start()
        return _PACER


class PacedSink:
    """The queue, the pacing and the counters every network sink shares (sent by one thread, _Pacer)."""

    label = "net"

    def __init__(self, *, fps: float = FPS, pace: float = 1.0, report: Optional[Callable[[str], None]] = None,
                 backoff: Tuple[float, float] = BACKOFF_S) -> None:
        self.fps = float(fps)
        self.pace = float(pace)
        self.report = report  # warnings (unreachable, back again), from the sender thread; else stderr
        self.backoff = (float(backoff[0]), float(backoff[1]))
        self.retry_at: Optional[float] = None  # while unreachable: when the next try may go
        self.delay = self.backoff[0]  # the wait before the next try after a failed one
        self.down_since: Optional[float] = None  # the first failure of the current outage
        self.outages = 0  # times the consumer became unreachable
        self.tries: List[float] = []  # when each try after a wait went (the last 64)
        self._good = 0  # sends in a row that went through since the outage began
        self._lost_down = 0  # poses lost in the current outage
        self._closed = False  # aborted: a send the sender thread had already taken goes nowhere
        self._queue: Deque[Any] = collections.deque()  # each pose, encoded for _send
        self._limit = max(64, int(QUEUE_S * self.fps))
        self._due = 0.0  # when the next pose may go
        self.sent = 0  # poses sent
        self._sending = 0  # poses the sender thread has taken from the queue and not yet delivered
        self.lost = 0  # poses not sent: dropped from a full queue, or the send failed
        self.errors: collections.Counter = collections.Counter()  # errno name -> count
        self._status_mark = (time.monotonic(), 0)
        self._pacer = _pacer()
        with self._pacer.cond:
            self._pacer.sinks.append(self)

    # -- the pose-sink interface -------------------------------------------------------------
    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        if not len(poses):
            return
        flags = np.asarray(flags, np.uint32) | contact_flags(poses)  # the contact stage's state, when it ran
        # Encoded here, a window at a time: numpy's per-call costs are paid once per window, not per pose.
        encoded = self._encode(poses.start, np.asarray(t, np.float64), flags,
                               np.asarray(poses.global_joints, np.float32), np.asarray(poses.root, np.float32))
        with self._pacer.cond:
            for item in encoded:
                if len(self._queue) >= self._limit:
                    self._queue.popleft()
                    self.lost += 1
                self._queue.append(item)
            self._pacer.cond.notify_all()

    def flush(self) -> None:
        pass

    def close(self) -> List[Path]:
        """Send what is queued (paced, at most a few seconds more; nothing more to an unreachable
        consumer), then stop."""
        deadline = time.monotonic() + CATCH_UP_S + QUEUE_S / CATCH_UP_SPEED + 1.0
        with self._pacer.cond:
            while (self._queue or self._sending) and self.down_since is None and time.monotonic() < deadline:
                self._pacer.cond.wait(0.1)
        self.abort()
        return []

    def abort(self) -> None:
        with self._pacer.cond:
            self._closed = True
            if self in self._pacer.sinks:
                self._pacer.sinks.remove(self)
            self.lost += len(self._queue)
            self._queue.clear()
        self._close_transport()

    # -- counters ----------------------------------------------------------------------------
    def status(self) -> str:
        """'<label> <rate>/s lost <n>' since the last call (the status line's field)."""
        now = time.monotonic()
        t0, sent0 = self._status_mark
        self._status_mark = (now, self.sent)
        rate = (self.sent - sent0) / max(1e-6, now - t0)
        why = ""
        if self.errors:
            why = " (" + ", ".join(f"{k} {v}" for k, v in self.errors.most_common(2)) + ")"
        down = self.down_since
        state = f" UNREACHABLE {now - down:.0f} s" if down is not None else ""
        return f"{self.label} {rate:.1f}/s lost {self.lost}{why}{state}"

    def summary(self) -> str:
        text = f"{self.label}: sent {self.sent} poses, lost {self.lost}" + (
            " (" + ", ".join(f"{k} {v}" for k, v in self.errors.most_common()) + ")" if self.errors else "")
        if self.outages:
            text += f"; unreachable {self.outages} time{'s' * (self.outages > 1)}"
            if self.down_since is not None:
                text += f", still at the end ({time.monotonic() - self.down_since:.1f} s)"
        return text

    # -- called by the pacer -----------------------------------------------------------------
    def _take_due(self, now: float) -> bool:
        """Whether the next pose goes now (under the pacer's lock); moves the clock on if so."""
        if self.pace <= 0:
            return True
        period = 1.0 / (self.fps * self.pace)
        if len(self._queue) * period > CATCH_UP_S:
            period /= CATCH_UP_SPEED  # far behind: catch up faster, still spread (a burst would overflow receivers)
        if self._due < now - period:
            self._due = now  # idle until now: start at once
        if self._due <= now + SLACK_S:
            self._due = max(self._due, now - period) + period
            return True
        return False

    def _deliver(self, item: Any) -> None:
        now = time.monotonic()
        if self._closed:
            self.lost += 1
            return
        if self.retry_at is not None:
            if now < self.retry_at:  # backing off: this pose is lost, not sent late
                self.lost += 1
                self._lost_down += 1
                return
            self.retry_at = None  # a try, on a fresh transport (_reset_transport closed the old one)
            self.tries = (self.tries + [now])[-64:]
        try:
            self._send(item)
        except OSError as e:
            self.lost += 1
            self.errors[errno.errorcode.get(e.errno or 0, type(e).__name__)] += 1
            if e.errno not in TRANSIENT and not self._closed:
                self._unreachable(now, e)
            return
        self.sent += 1
        if self.down_since is not None:
            self._good += 1
            if self._good >= RECOVERED_SENDS:
                self._say(f"{self.label}: sending again after {now - self.down_since:.1f} s unreachable "
                          f"({self._lost_down} poses lost meanwhile)")
                self.down_since = None
                self.delay = self.backoff[0]

    def _unreachable(self, now: float, e: OSError) -> None:
        """A failed send that is not a full buffer: back off (growing, bounded), reconnect to try again."""
        self._reset_transport()
        self._good = 0
        self._lost_down += 1
        if self.down_since is None:
            self.down_since = now
            self.outages += 1
            self._lost_down = 1
            self.delay = self.backoff[0]
            name = errno.errorcode.get(e.errno or 0, type(e).__name__)
            self._say(f"warning: {self.label} unreachable ({name}: {e.strerror or e}); the session goes on, "
                      f"poses for it are dropped and it is tried again every {self.backoff[0]:g} s, "
                      f"growing to {self.backoff[1]:g} s")
        else:
            self.delay = min(self.delay * 2.0, self.backoff[1])
        self.retry_at = now + self.delay

    def _say(self, line: str) -> None:
        try:
            if self.report is not None:
                self.report(line)
            else:
                print(f"s2m: {line}", file=sys.stderr, flush=True)
        except Exception:  # a warning that cannot be shown must not stop the sender thread
            pass

    def _encode(self, start: int, t: np.ndarray, flags: np.ndarray, joints: np.ndarray,
                root: np.ndarray) -> List[Any]:
        """One item per pose for _send (joints [n, 22, 3], root [n, 3])."""
        raise NotImplementedError

    def _send(self, item: Any) -> None:
        raise NotImplementedError

    def _reset_transport(self) -> None:
        """After a failure: the next send starts on a fresh transport (a reconnect)."""

    def _close_transport(self) -> None:
        pass


class _Datagrams(PacedSink):
    def __init__(self, address: Tuple[str, int], **kw: Any) -> None:
        host, port = address
        try:
            family, _, _, _, sockaddr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as e:
            raise S2MError(f"--publish {self.scheme}://{host}:{port}: cannot resolve {host!r} ({e.strerror}); "
                           "give an IP address or a known host name") from None
        self.address = sockaddr
        self.family = family
        self.sock: Optional[socket.socket] = None  # connected on the first send, again after a failure
        self._sock_lock = threading.Lock()  # the sender thread opens it, close() may come from another
        self.label = f"{self.scheme}://{host}:{port}"
        super().__init__(**kw)

    scheme = "udp"

    def _send(self, item: List[bytes]) -> None:
        sock = self.sock
        if sock is None:
            sock = socket.socket(self.family, socket.SOCK_DGRAM)
            sock.setblocking(False)  # a full buffer is a lost pose, never a wait
            try:
                # connected: the kernel then reports an ICMP port- or host-unreachable on the next send
                sock.connect(self.address)
            except OSError:
                sock.close()
                raise
            with self._sock_lock:
                if self._closed:  # aborted meanwhile: this pose goes nowhere
                    sock.close()
                    raise OSError(errno.EBADF, "the sink is closed")
                self.sock = sock
        for d in item:
            sock.send(d)

    def _reset_transport(self) -> None:
        self._close_transport()

    def _close_transport(self) -> None:
        with self._sock_lock:
            sock, self.sock = self.sock, None
        if sock is not None:
            sock.close()


class UdpJsonSink(_Datagrams):
    """One JSON datagram per pose (module docstring)."""

    scheme = "udp"

    def _encode(self, start: int, t: np.ndarray, flags: np.ndarray, joints: np.ndarray,
                root: np.ndarray) -> List[Any]:
        seqs = np.arange(start, start + len(joints), dtype=np.uint64)
        batch = PoseBatch(seqs, t, joints, root, flags, 0, ())
        return [[line.encode("utf-8")] for line in format_lines(batch, JSON_DECIMALS)]


def contact_bits(flags: int) -> List[int]:
    """L heel, L toe, R heel, R toe loaded, L locked, R locked (0/1) from pose flags."""
    return [(flags >> (FLAG_CONTACT_SHIFT + i)) & 1 for i in range(4)] + \
           [(flags >> (FLAG_LOCK_SHIFT + i)) & 1 for i in range(2)]


class OscSink(_Datagrams):
    """OSC messages per pose (module docstring)."""

    scheme = "osc"

    def _encode(self, start: int, t: np.ndarray, flags: np.ndarray, joints: np.ndarray,
                root: np.ndarray) -> List[Any]:
        rows = joints.reshape(len(joints), -1).tolist()
        roots = root.tolist()
        out = []
        for k, (f, tk) in enumerate(zip(flags.tolist(), t.tolist())):
            out.append([osc.message("/s2m/frame", [(start + k) & 0x7FFFFFFF, float(tk), f & 0x7FFFFFFF]),
                        osc.floats("/s2m/joints", rows[k]), osc.floats("/s2m/root", roots[k]),
                        osc.message("/s2m/contact", contact_bits(f))])
        return out


def lsl_channel_labels() -> List[str]:
    labels = [f"{name}_{axis}" for name in JOINT_NAMES for axis in "xyz"]
    labels += [f"root_{axis}" for axis in "xyz"]
    labels += ["contact_left_heel", "contact_left_toe", "contact_right_heel", "contact_right_toe"]
    assert len(labels) == LSL_CHANNELS
    return labels


class LslSink(PacedSink):
    """A Lab Streaming Layer outlet (module docstring); pylsl is imported here only."""

    def __init__(self, name: str, **kw: Any) -> None:
        try:
            import pylsl  # type: ignore[import-not-found]
        except ImportError:
            raise S2MError("--publish lsl: pylsl is not installed; `pip install pylsl` (it brings liblsl)") from None
        fps = float(kw.get("fps", FPS))
        info = pylsl.StreamInfo(name, "MoCap", LSL_CHANNELS, fps, "float32", f"s2m-{name}")
        channels = info.desc().append_child("channels")
        for label in lsl_channel_labels():
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", "metres" if not label.startswith("contact") else "bool")
        self.outlet = pylsl.StreamOutlet(info)
        self.label = f"lsl:{name}"
        super().__init__(**kw)

    def _encode(self, start: int, t: np.ndarray, flags: np.ndarray, joints: np.ndarray,
                root: np.ndarray) -> List[Any]:
        rows = np.concatenate([joints.reshape(len(joints), -1), root], 1).tolist()
        return [row + [float(b) for b in contact_bits(f)[:4]] for row, f in zip(rows, flags.tolist())]

    def _send(self, item: List[float]) -> None:
        self.outlet.push_sample(item)

    def _close_transport(self) -> None:
        self.outlet = None


def make_sink(spec: str, *, fps: float = FPS, pace: float = 1.0, report: Optional[Callable[[str], None]] = None,
              backoff: Tuple[float, float] = BACKOFF_S) -> PacedSink:
    kind, where = parse_publish(spec)
    factory: Callable[..., PacedSink] = {"udp": UdpJsonSink, "osc": OscSink, "lsl": LslSink}[kind]
    return factory(where, fps=fps, pace=pace, report=report, backoff=backoff)

