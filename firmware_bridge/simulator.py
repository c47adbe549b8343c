"""`s2m simulate`: a simulated insole device on a pseudo-terminal, replaying a recording as protocol frames.

    s2m simulate RECORDING [--speed X] [--faults SPEC] [--synthetic SECONDS] [--link PATH] [--loop]
    s2m simulate RECORDING --udp HOST:PORT [--speed X] [--columns FILE] [--unit ms]
    python -m firmware_bridge.simulator ...

With --udp it sends the recording as the network stream of Moticon's software instead (one UDP
datagram of text values per device tick, firmware_bridge/net_source.py), at the recording's pace.

The device path is printed to stdout (first line, flushed); after each replug (fault `unplug`)
the new path is printed on a line of its own, and `--link PATH` keeps a symlink pointing at the
current one, as udev's /dev/serial/by-id links do. With `--split` the left and right insoles get
a port each (two lines, left first; links PATH-L and PATH-R).

The device behaves like a real one: its clock runs whether or not anyone listens, so samples
produced while no host holds the port open (or while unplugged) are lost. The one exception is
the start: replay begins when a host first opens the port, so a replay can be compared with
the file it came from. Writes wait for a slow host (a pty has a small buffer) rather than
losing data; only the faults lose data. A host that had the port and has closed it for 5 s (the
port plugged all that time: long enough for a host to reconnect) ends the replay: a simulation
does not run on alone once its reader is gone. The summary (frames sent, lost, dropped by faults)
ends on stderr however it stops: the recording's end, the host gone, Ctrl-C or SIGTERM.

Fault SPEC, comma separated (probabilities per frame unless said otherwise):
    drop=P        frame not sent                       dup=P        frame sent twice
    truncate=P    only a random prefix of the frame    garbage=P    1..64 random bytes before the frame
    flip=P        per byte: one random bit inverted
    unplug=T[:D[:SIDE]]  at recording time T s (from the first sample) the port disappears for
                  D s (default 1) of recording time, then comes back as a new pty
    stall=T[:D[:SIDE]]   the device stops sending for D s (its samples are lost), port kept open
"""
from __future__ import annotations

import argparse
import math
import os
import random
import select
import signal
import socket
import sys
import termios
import time
import tty
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, Iterator, List, Optional, Sequence, TextIO, Tuple, Union

from .errors import BridgeError
from .features import SIDES
from .protocol import encode
from .samples import Sample

HOST_SETTLE_S = 0.05  # after a host opens the port: pyserial flushes its input right after open()
WRITE_STALL_S = 2.0  # a host that reads nothing for this long loses the frame
DRAIN_TIMEOUT_S = 5.0  # at the end, wait this long for the host to read what was sent
SYNTHETIC_STAND_S = 1.5  # --synthetic: standing still first, longer than the host's IMU calibration
HOST_GONE_S = 5.0  # a host that had the port and left it for this long (port plugged) ends the replay


@dataclass(frozen=True)
class Unplug:
    at_s: float  # recording time, seconds from the first sample
    duration_s: float  # recording time
    side: Optional[str]  # None: every port


@dataclass
class Faults:
    drop: float = 0.0
    dup: float = 0.0
    truncate: float = 0.0
    garbage: float = 0.0
    flip: float = 0.0
    unplugs: List[Unplug] = field(default_factory=list)
    stalls: List[Unplug] = field(default_factory=list)

    def stalled(self, t_s: float, side: str) -> bool:
        return any(u.at_s <= t_s < u.at_s + u.duration_s and u.side in (None, side) for u in self.stalls)


_PROBABILITIES = ("drop", "dup", "truncate", "garbage", "flip")


def parse_faults(spec: str) -> Faults:
    """'drop=0.01,flip=0.001,unplug=5:1' -> Faults (BridgeError naming the bad item otherwise)."""
    faults = Faults()
    for item in filter(None, (part.strip() for part in (spec or "").split(","))):
        name, _, value = item.partition("=")
        name = name.strip()
        try:
            if name in _PROBABILITIES:
                p = float(value)
                if not 0.0 <= p <= 1.0:
                    raise ValueError
                setattr(faults, name, p)
            elif name in ("unplug", "stall"):
                (faults.unplugs if name == "unplug" else faults.stalls).append(_parse_unplug(value))
            else:
                raise BridgeError(f"--faults: unknown fault {name!r} in {item!r}: use "
                                  f"{', '.join(_PROBABILITIES)}, unplug or stall")
        except ValueError:
            timed = name in ("unplug", "stall")
            hint = "T[:D[:L|R]] with T, D >= 0 seconds" if timed else "a probability 0..1"
            raise BridgeError(f"--faults: bad value in {item!r}: expected {hint}") from None
    faults.unplugs.sort(key=lambda u: u.at_s)
    return faults


def _parse_unplug(value: str) -> Unplug:
    parts = value.split(":")
    if not 1 <= len(parts) <= 3:
        raise ValueError
    at_s = float(parts[0])
    duration_s = float(parts[1]) if len(parts) > 1 and parts[1] else 1.0
    side = parts[2].upper() if len(parts) > 2 else None
    if not (at_s >= 0 and duration_s >= 0 and math.isfinite(at_s + duration_s)) or side not in (None, *SIDES):
        raise ValueError
    return Unplug(at_s, duration_s, side)


class FaultInjector:
    """Frame bytes -> the bytes that reach the wire under `faults` (seeded, reproducible)."""

    def __init__(self, faults: Faults, seed: int = 0) -> None:
        self.faults = faults
        self.rng = random.Random(seed)
        self._until_flip = self._flip_distance()
        self.dropped = 0

    def _flip_distance(self) -> float:
        # Bytes until the next flipped byte: geometric, so per-byte flips cost nothing per byte.
        p = self.faults.flip
        if p <= 0:
            return math.inf
        if p >= 1:
            return 0
        return math.floor(math.log(1.0 - self.rng.random()) / math.log(1.0 - p))

    def apply(self, wire: bytes) -> bytes:
        f, rng = self.faults, self.rng
        if f.drop and rng.random() < f.drop:
            self.dropped += 1
            return b""
        out = bytearray()
        if f.garbage and rng.random() < f.garbage:
            out += rng.randbytes(rng.randint(1, 64)) if hasattr(rng, "randbytes") else bytes(
                rng.getrandbits(8) for _ in range(rng.randint(1, 64)))
        frame = wire
        if f.truncate and rng.random() < f.truncate:
            frame = wire[: rng.randrange(1, len(wire))]
        out += frame
        if f.dup and rng.random() < f.dup:
            out += frame
        return self._flip(out)

    def _flip(self, data: bytearray) -> bytes:
        pos = self._until_flip
        while pos < len(data):
            data[int(pos)] ^= 1 << self.rng.randrange(8)
            pos += 1 + self._flip_distance()
        self._until_flip = pos - len(data)
        return bytes(data)


class PtyPort:
    """The device end of a pseudo-terminal: the host opens `path` like a USB serial port."""

    def __init__(self, link: Optional[str], out: TextIO) -> None:
        self.link = link
        self.out = out
        self.master: Optional[int] = None
        self.path = ""
        self.host_since: Optional[float] = None  # when the current host was first seen
        self.had_host = False  # a host has held this pty open
        self.absent_since: Optional[float] = None  # since when a host that had it is gone
        self._poll = select.poll()

    def plug(self) -> None:
        master, slave = os.openpty()
        # Raw from the start: a cooked tty would echo and translate bytes before the host sets raw.
        tty.setraw(slave, termios.TCSANOW)
        self.path = os.ttyname(slave)
        os.close(slave)  # the host's open is now the only one: POLLHUP tells us when it goes
        os.set_blocking(master, False)
        self.master = master
        self._poll = select.poll()
        self._poll.register(master, select.POLLOUT | select.POLLHUP)
        self.host_since = None
        self.had_host = False
        self.absent_since = None
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)  # atomic: a host never sees a missing link while replugging
        print(self.path, file=self.out, flush=True)

    def unplug(self) -> None:
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)
        if self.master is not None:
            os.close(self.master)
        self.master = None
        self.host_since = None

    def host_ready(self) -> bool:
        """A host holds the port open (and had the time to finish pyserial's open())."""
        if self.master is None:
            return False
        events = dict(self._poll.poll(0)).get(self.master, 0)
        now = time.monotonic()
        if events & select.POLLHUP:
            self.host_since = None
            if self.had_host and self.absent_since is None:
                self.absent_since = now
            return False
        self.absent_since = None
        if self.host_since is None:
            self.host_since = now
        ready = now - self.host_since >= HOST_SETTLE_S
        self.had_host = self.had_host or ready
        return ready

    def host_gone(self) -> bool:
        """The host that had this port closed it HOST_GONE_S ago and no host came back since."""
        self.host_ready()
        return self.absent_since is not None and time.monotonic() - self.absent_since >= HOST_GONE_S

    def send(self, data: bytes) -> bool:
        """Write all of `data` unless the host leaves or stalls; False when it was (partly) lost."""
        view = memoryview(data)
        deadline = time.monotonic() + WRITE_STALL_S
        while view:
            if self.master is None:
                return False
            try:
                n = os.write(self.master, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            except OSError:
                return False
            events = dict(self._poll.poll(20)).get(self.master, 0)
            if events & select.POLLHUP or time.monotonic() > deadline:
                return False
        return True

    def drain(self, timeout_s: float) -> None:
        """Wait until the host has read everything sent (closing the master discards unread input)."""
        if self.master is None:
            return
        deadline = time.monotonic() + timeout_s
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        try:
            import fcntl
            import struct

            # FIONREAD counts what the host has not read yet, but not bytes still queued in the
            # kernel's flip buffer on their way to it: only an empty count that lasts is final.
            quiet = 0
            while quiet < 3 and time.monotonic() < deadline:
                pending = struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
                quiet = quiet + 1 if pending == 0 else 0
                time.sleep(0.02)
        except OSError:
            pass
        finally:
            os.close(fd)


class SampleFeed:
    """The samples to replay, in time order, iterable again for every lap: a recording is read
    from its file each time (memory independent of its length), a synthetic walk is a list."""

    def __init__(self, make: Callable[[], Iterator[Sample]], t_first_us: int, t_last_us: int, period_us: int,
                 nonempty: bool = True) -> None:
        self._make = make
        self.t_first_us, self.t_last_us, self.period_us = t_first_us, t_last_us, period_us
        self.nonempty = nonempty

    @staticmethod
    def of_list(samples: Sequence[Sample]) -> SampleFeed:
        if not samples:
            return SampleFeed(lambda: iter(()), 0, 0, 10_000, nonempty=False)
        return SampleFeed(lambda: iter(samples), min(s.t_us for s in samples), max(s.t_us for s in samples),
                          device_period_us(samples))

    def __iter__(self) -> Iterator[Sample]:
        return self._make()

    def __bool__(self) -> bool:
        return self.nonempty


def load_samples(recording: Optional[str], synthetic_s: Optional[float], seed: int, trim: bool = False) -> SampleFeed:
    """The samples to replay, in time order: a recording file, or a synthetic walk. Every row of a
    recording is sent, as `s2m replay` reads it: an export whose rows start with one insole only
    (the other switched on later) makes a device whose other side starts later, so a live run
    sees the samples the offline replay of that export uses. `trim`: leave out the rows before
    the first and after the last with both insoles instead."""
    if synthetic_s is not None:
        from . import synthetic

        if not synthetic_s > 0:
            raise BridgeError(f"--synthetic: duration must be > 0 seconds, got {synthetic_s}")
        # Like a wearer, the synthetic person stands still first while the host calibrates the
        # insoles' orientation (imu_frame: the first second of each side), then walks.
        stand_s = min(SYNTHETIC_STAND_S, synthetic_s / 2)
        clip = synthetic.make_clip(duration_s=synthetic_s, seed=seed, stand_first_s=stand_s)
        return SampleFeed.of_list(list(clip.samples()))
    if not recording:
        raise BridgeError("simulate: give a RECORDING file (Moticon OpenGo export) or --synthetic SECONDS")
    from .opengo import read_opengo

    rec = read_opengo(recording, trim=trim)
    return SampleFeed(rec.samples, int(round(rec.t_first * 1e6)), int(round(rec.t_last * 1e6)),
                      int(round(1e6 / rec.rate_hz)))


def device_period_us(samples: Iterable[Sample]) -> int:
    """The device's sample period: the most common time step between two samples of one side."""
    steps: Dict[int, int] = {}
    last: Dict[str, int] = {}
    for s in samples:
        if s.side in last and s.t_us > last[s.side]:
            step = s.t_us - last[s.side]
            steps[step] = steps.get(step, 0) + 1
        last[s.side] = s.t_us
    return max(steps, key=lambda k: steps[k]) if steps else 10_000


def schedule(samples: Union[SampleFeed, Sequence[Sample]], loop: bool) -> Iterator[Tuple[int, Sample]]:
    """(device time µs from the first sample, sample to send), forever when `loop`.

    Each lap continues the device clock and sequence numbers one period after the previous lap.
    """
    feed = samples if isinstance(samples, SampleFeed) else SampleFeed.of_list(samples)
    if not feed:
        return
    t_first, t_last, period = feed.t_first_us, feed.t_last_us, feed.period_us
    ticks = round((t_last - t_first) / period) + 1  # sequence numbers one lap uses
    lap = 0
    while True:
        shift = lap * ticks * period
        for s in feed:
            seq = (s.seq + lap * ticks) & 0xFFFF
            yield s.t_us - t_first + shift, Sample(s.side, seq, s.t_us + shift, s.pressure, s.acc, s.gyro,
                                                   s.force, s.cop)
        lap += 1
        if not loop:
            return


def records(samples: Iterable[Tuple[int, Sample]]) -> Iterator[Tuple[int, int, Dict[str, Sample]]]:
    """Scheduled samples grouped into network records: (time from the first µs, device time µs,
    side -> sample) for each device time (samples arrive in time order, both sides of a tick together)."""
    group: Dict[str, Sample] = {}
    current: Optional[Tuple[int, int]] = None
    for at_us, sample in samples:
        if current is not None and (sample.t_us != current[1] or sample.side in group):
            yield current[0], current[1], group
            group = {}
        if not group:
            current = (at_us, sample.t_us)
        group[sample.side] = sample
    if group and current is not None:
        yield current[0], current[1], group


def send_network(samples: SampleFeed, target: str, speed: float, loop: bool, columns: Optional[object] = None,
                 unit_us: float = 1e3, counters: Optional[Counters] = None) -> int:
    """Send the samples as the network stream (`net_source`): UDP datagrams to HOST:PORT, one
    record each, at `speed` x real time (0: as fast as possible). Returns the records sent (also
    counted in `counters.sent` as they go, for a summary after an interrupt)."""
    from .net_source import DEFAULT_MAP

    host, port = _host_port(target)
    column_map = columns or DEFAULT_MAP
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sent = 0
    with socket.socket(family, socket.SOCK_DGRAM) as sock:
        wall0 = time.monotonic()
        for at_us, t_us, group in records(schedule(samples, loop)):
            if speed > 0:
                delay = wall0 + at_us / 1e6 / speed - time.monotonic()
                if delay > 0.001:
                    time.sleep(delay)
            left, right = (group[s].features() if s in group else None for s in SIDES)
            line = column_map.format(t_us, left, right, unit_us)  # type: ignore[attr-defined]
            try:
                sock.sendto(line.encode("ascii") + b"\n", (host, port))
            except OSError as e:
                raise BridgeError(f"--udp {target}: cannot send ({e.strerror or e})") from None
            sent += 1
            if counters is not None:
                counters.sent = sent
    return sent


def _host_port(target: str) -> Tuple[str, int]:
    host, sep, port = target.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise BridgeError(f"--udp {target!r}: expected HOST:PORT, e.g. 127.0.0.1:8888")
    return host, int(port)


@dataclass
class Counters:
    sent: int = 0
    lost: int = 0  # no host, unplugged, or a stalled host
    faulted: int = 0  # dropped by the drop fault
    host_gone: bool = False  # the replay ended because its host left

    def summary(self) -> str:
        return (f"simulate: sent {self.sent} frames, lost {self.lost} (no host, stalls), "
                f"dropped {self.faulted} (faults)")


def replay(samples: Sequence[Sample], ports: Dict[str, PtyPort], speed: float, faults: Faults,
           seed: int, loop: bool, counters: Optional[Counters] = None,
           send_log: Optional[TextIO] = None) -> Counters:
    """Send the samples at `speed` x real time (0: as fast as the host reads), counting into
    `counters` (readable when an interrupt ends the replay), until the end or the host is gone.
    With `send_log`, one line `side t_us monotonic_s` for each sample sent: its device time and
    when it was written to the port."""
    injector = FaultInjector(faults, seed)
    counters = Counters() if counters is None else counters
    unplugs = list(faults.unplugs)
    down_until: Dict[PtyPort, float] = {}  # unplugged port -> recording time it comes back
    first = True
    wall0 = 0.0
    for t_us, sample in schedule(samples, loop):
        t_s = t_us / 1e6
        if first:
            _wait_for_hosts(ports.values())
            wall0 = time.monotonic()
            first = False
        if speed > 0:
            delay = wall0 + t_s / speed - time.monotonic()
            if delay > 0.001:
                time.sleep(delay)
        while unplugs and t_s >= unplugs[0].at_s:
            event = unplugs.pop(0)
            for side, port in ports.items():
                if event.side in (None, side) and port not in down_until:
                    port.unplug()
                    down_until[port] = event.at_s + event.duration_s
        for port, back_s in list(down_until.items()):
            if t_s >= back_s:
                port.plug()
                del down_until[port]
        port = ports[sample.side] if sample.side in ports else ports["*"]
        if port.master is not None and port.host_gone():
            counters.host_gone = True
            break
        if faults.stalled(t_s, sample.side):
            counters.lost += 1
            continue
        wire = injector.apply(encode(sample))
        if not wire:
            counters.faulted += 1
        elif port.host_ready() and port.send(wire):
            counters.sent += 1
            if send_log is not None:
                send_log.write(f"{sample.side} {sample.t_us} {time.monotonic():.6f}\n")
        else:
            counters.lost += 1
    return counters


def _wait_for_hosts(ports: Sequence[PtyPort] | object) -> None:
    while not all(p.host_ready() for p in ports):  # type: ignore[union-attr]
        time.sleep(0.01)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", nargs="?", help="Moticon OpenGo text export to replay")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="replay rate, x real time (default 1; 0 = as fast as the host reads)")
    parser.add_argument("--faults", default="", metavar="SPEC",
                        help="e.g. drop=0.01,flip=0.001,garbage=0.01,truncate=0.001,dup=0.001,"
                             "unplug=5:1,stall=8:0.5")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the faults (and synthetic data)")
    parser.add_argument("--synthetic", type=float, metavar="SECONDS",
                        help="replay a synthetic walk of this length instead of a recording")
    parser.add_argument("--link", metavar="PATH", help="keep a symlink at PATH to the current device")
    parser.add_argument("--split", action="store_true", help="one port per insole (left, then right)")
    parser.add_argument("--loop", action="store_true", help="replay forever (until Ctrl-C)")
    parser.add_argument("--send-log", metavar="FILE",
                        help="write `side t_us monotonic_s` for every sample sent (serial device only): when each "
                        "sample left, on the system's monotonic clock, for measuring a host's latency")
    parser.add_argument("--udp", metavar="HOST:PORT",
                        help="send the network stream of Moticon's software instead (UDP datagrams of text "
                             "records, as `s2m run --source udp://...` reads; see firmware_bridge/MOTICON.md)")
    parser.add_argument("--columns", metavar="FILE", help="with --udp: column map of the records (default: MOTICON.md)")
    parser.add_argument("--unit", choices=("s", "ms", "us"), default="ms",
                        help="with --udp: unit of the timestamps sent (default ms)")


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.speed) and args.speed >= 0):
        raise BridgeError(f"--speed must be >= 0 (0 = as fast as possible), got {args.speed}")
    faults = parse_faults(args.faults)
    samples = load_samples(args.recording, args.synthetic, args.seed)
    if not samples:
        raise BridgeError(f"simulate: {args.recording or 'synthetic walk'} holds no samples to replay")
    if args.udp:
        return _run_network(args, samples)
    if args.columns:
        raise BridgeError("simulate: --columns applies to --udp only")
    if args.split:
        ports = {side: PtyPort(f"{args.link}-{side}" if args.link else None, sys.stdout) for side in SIDES}
    else:
        ports = {"*": PtyPort(args.link, sys.stdout)}
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    counters = Counters()
    stopped = ""
    send_log = open(args.send_log, "w", encoding="ascii") if args.send_log else None
    try:
        for port in ports.values():
            port.plug()
        try:
            replay(samples, ports, args.speed, faults, args.seed, args.loop, counters, send_log)
            for port in ports.values():
                port.drain(DRAIN_TIMEOUT_S)
        except KeyboardInterrupt:
            stopped = "interrupted"
    finally:
        if send_log is not None:
            send_log.close()
        for port in ports.values():
            port.unplug()
        signal.signal(signal.SIGTERM, previous)
    if counters.host_gone:
        stopped = f"the host closed the port {HOST_GONE_S:g} s ago"
    print(counters.summary() + (f"; stopped: {stopped}" if stopped else ""), file=sys.stderr, flush=True)
    return 130 if stopped == "interrupted" else 0


def _run_network(args: argparse.Namespace, samples: SampleFeed) -> int:
    from .net_source import ColumnMap

    if args.faults or args.split or args.link:
        raise BridgeError("simulate --udp: --faults, --split and --link apply to the serial device only")
    columns = ColumnMap.load(args.columns) if args.columns else None
    unit_us = {"s": 1e6, "ms": 1e3, "us": 1.0}[args.unit]
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    counters = Counters()
    stopped = ""
    try:
        send_network(samples, args.udp, args.speed, args.loop, columns, unit_us, counters)
    except KeyboardInterrupt:
        stopped = "; stopped: interrupted"
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(f"simulate: sent {counters.sent} records to udp://{args.udp}{stopped}", file=sys.stderr)
    return 130 if stopped else 0


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m firmware_bridge.simulator",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except (BridgeError, OSError) as e:
        print(f"simulate: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
