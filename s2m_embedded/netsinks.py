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

A window's poses come at once; each sink's own thread sends them paced at the pose rate (times
`pace` for a paced replay; at once when pace is 0), so a consumer sees a steady stream, and the
session never waits for the network. Its queue is bounded: when poses come faster than they can
be sent the oldest are dropped and counted. A consumer that is not there costs a counter: a send
that fails (ECONNREFUSED after an ICMP port-unreachable, a full socket buffer, no route) is
counted as lost, never raised. `status()` gives the rate and the loss for the status line.
"""
from __future__ import annotations

import collections
import errno
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Deque, List, Tuple

import numpy as np

from . import osc
from .cmd_tail import format_lines
from .errors import S2MError
from .outputs import FLAG_CONTACT_SHIFT, FLAG_LOCK_SHIFT, contact_flags
from .ring import PoseBatch
from .sequence import FPS, Motion
from .skeleton import JOINT_NAMES

QUEUE_S = 10.0  # seconds of poses a sink holds before its oldest are dropped
CATCH_UP_S = 2.0  # a backlog longer than this is sent at once instead of paced
LSL_CHANNELS = 73
JSON_DECIMALS = 5  # as `s2m tail`'s default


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


class PacedSink:
    """The queue, the sender thread and the counters every network sink shares."""

    label = "net"

    def __init__(self, *, fps: float = FPS, pace: float = 1.0) -> None:
        self.fps = float(fps)
        self.pace = float(pace)
        self._queue: Deque[Tuple[int, float, int, np.ndarray, np.ndarray]] = collections.deque()
        self._limit = max(64, int(QUEUE_S * self.fps))
        self._cond = threading.Condition()
        self._stop = False
        self._draining = False
        self.sent = 0  # poses sent
        self.lost = 0  # poses not sent: dropped from a full queue, or the send failed
        self.errors: collections.Counter = collections.Counter()  # errno name -> count
        self._seq = 0
        self._status_mark = (time.monotonic(), 0)
        self._thread = threading.Thread(target=self._run, name=f"s2m-{self.label}", daemon=True)
        self._thread.start()

    # -- the pose-sink interface -------------------------------------------------------------
    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        joints = np.asarray(poses.global_joints, np.float32)
        root = np.asarray(poses.root, np.float32)
        flags = np.asarray(flags, np.uint32) | contact_flags(poses)  # the contact stage's state, when it ran
        with self._cond:
            for k in range(len(joints)):
                if len(self._queue) >= self._limit:
                    self._queue.popleft()
                    self.lost += 1
                self._queue.append((poses.start + k, float(t[k]), int(flags[k]), joints[k], root[k]))
            self._cond.notify()

    def flush(self) -> None:
        pass

    def close(self) -> List[Path]:
        """Send what is queued (paced, at most a few seconds), then stop."""
        with self._cond:
            self._draining = True
            self._cond.notify()
        self._thread.join(timeout=CATCH_UP_S + 3.0)
        self.abort()
        return []

    def abort(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=2.0)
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
        return f"{self.label} {rate:.1f}/s lost {self.lost}{why}"

    def summary(self) -> str:
        return f"{self.label}: sent {self.sent} poses, lost {self.lost}" + (
            " (" + ", ".join(f"{k} {v}" for k, v in self.errors.most_common()) + ")" if self.errors else "")

    # -- the sender thread -------------------------------------------------------------------
    def _run(self) -> None:
        due = time.monotonic()
        while True:
            with self._cond:
                while not self._queue and not self._stop and not self._draining:
                    self._cond.wait(0.5)
                if self._stop or (self._draining and not self._queue):
                    return
                item = self._queue.popleft()
                backlog = len(self._queue)
            if self.pace > 0:
                period = 1.0 / (self.fps * self.pace)
                now = time.monotonic()
                due = max(due + period, now - period)  # a sink that was idle starts at once
                if backlog * period < CATCH_UP_S and due > now:
                    time.sleep(due - now)
                else:
                    due = now
            try:
                self._send(*item)
                self.sent += 1
            except OSError as e:
                self.lost += 1
                self.errors[errno.errorcode.get(e.errno or 0, type(e).__name__)] += 1

    def _send(self, seq: int, t: float, flags: int, joints: np.ndarray, root: np.ndarray) -> None:
        raise NotImplementedError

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
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)  # a full buffer is a lost pose, never a wait
        self.label = f"{self.scheme}://{host}:{port}"
        super().__init__(**kw)

    scheme = "udp"

    def _emit(self, datagrams: List[bytes]) -> None:
        for d in datagrams:
            self.sock.sendto(d, self.address)

    def _close_transport(self) -> None:
        self.sock.close()


class UdpJsonSink(_Datagrams):
    """One JSON datagram per pose (module docstring)."""

    scheme = "udp"

    def _send(self, seq: int, t: float, flags: int, joints: np.ndarray, root: np.ndarray) -> None:
        batch = PoseBatch(np.array([seq], np.uint64), np.array([t]), joints[None], root[None],
                          np.array([flags], np.uint32), 0, ())
        self._emit([format_lines(batch, JSON_DECIMALS)[0].encode("utf-8")])


def contact_bits(flags: int) -> List[int]:
    """L heel, L toe, R heel, R toe loaded, L locked, R locked (0/1) from pose flags."""
    return [(flags >> (FLAG_CONTACT_SHIFT + i)) & 1 for i in range(4)] + \
           [(flags >> (FLAG_LOCK_SHIFT + i)) & 1 for i in range(2)]


class OscSink(_Datagrams):
    """OSC messages per pose (module docstring)."""

    scheme = "osc"

    def _send(self, seq: int, t: float, flags: int, joints: np.ndarray, root: np.ndarray) -> None:
        self._emit([
            osc.message("/s2m/frame", [int(seq) & 0x7FFFFFFF, float(t), int(flags) & 0x7FFFFFFF]),
            osc.floats("/s2m/joints", joints.reshape(-1).tolist()),
            osc.floats("/s2m/root", root.tolist()),
            osc.message("/s2m/contact", contact_bits(int(flags))),
        ])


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

    def _send(self, seq: int, t: float, flags: int, joints: np.ndarray, root: np.ndarray) -> None:
        sample = joints.reshape(-1).tolist() + root.tolist() + [float(b) for b in contact_bits(flags)[:4]]
        self.outlet.push_sample(sample)

    def _close_transport(self) -> None:
        self.outlet = None


def make_sink(spec: str, *, fps: float = FPS, pace: float = 1.0) -> PacedSink:
    kind, where = parse_publish(spec)
    factory: Callable[..., PacedSink] = {"udp": UdpJsonSink, "osc": OscSink, "lsl": LslSink}[kind]
    return factory(where, fps=fps, pace=pace)

