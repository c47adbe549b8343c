"""What `s2m run` reads: a `SampleSource`, opened from a URL-like spec through a small registry.

    /dev/ttyACM0, serial:/dev/ttyACM0     a serial port (serial_source.SerialSource)
    socket://host:port, rfc2217://...     pyserial URLs, also serial
    i2c:/dev/i2c-1,/dev/i2c-3             DIY insoles, the left and the right one's bus (i2c_source)
    udp://0.0.0.0:8888, tcp://...         Moticon's live stream (net_source.NetSource)

A source delivers both insoles' samples in roughly time order on one clock (what the 30 Hz
resampler needs), from its own threads: `get(timeout)` never waits for more than `timeout`, so
the consumer can stop at any time. A new kind of source is one `register()` call: its scheme,
what can be checked before the model is loaded, and how it opens. Each opener imports its own
dependencies (pyserial, smbus2), so a source needs only what it uses.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field, fields
from typing import Callable, Dict, Optional, Protocol, Tuple

from .errors import BridgeError
from .features import SIDES
from .samples import Sample


@dataclass
class SourceStats:
    """Counters of a source (a snapshot: `stats()` returns a copy)."""

    samples: int = 0  # accepted for the consumer
    drops: int = 0  # samples known to be lost (missing sequence numbers, skipped ticks)
    stale: int = 0  # duplicates and late samples discarded
    wrong_port: int = 0  # a side arriving on the other side's port (swapped cables?)
    overflows: int = 0  # oldest samples discarded because the consumer fell behind
    reconnects: int = 0
    resets: int = 0
    crc_errors: int = 0
    rejected: int = 0  # every chunk the decoders refused, CRC failures included
    bytes_skipped: int = 0
    samples_by_side: Dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})
    drops_by_side: Dict[str, int] = field(default_factory=lambda: {s: 0 for s in SIDES})

    def copy(self) -> SourceStats:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["samples_by_side"] = dict(self.samples_by_side)
        values["drops_by_side"] = dict(self.drops_by_side)
        return type(self)(**values)


class SampleSource(Protocol):
    """Both insoles' samples, from the source's own threads."""

    def get(self, timeout: Optional[float] = None) -> Optional[Sample]:
        """The next sample, or None after `timeout` seconds (or once closed and drained)."""
        ...

    def stats(self) -> SourceStats:
        ...

    def close(self) -> None:
        """Stop reading; samples already received can still be taken with get()."""
        ...


@dataclass
class SourceOptions:
    """Settings from the command line; each kind of source uses those that apply to it."""

    clock: Optional[str] = None  # "device" or "host" timestamps; None: the source's default
    baudrate: int = 460_800  # serial
    right: Optional[str] = None  # serial: a second port for the right insole
    wait: bool = False  # start even if the device is not there yet
    columns: Optional[str] = None  # network: a column map file (net_source.ColumnMap)


@dataclass(frozen=True)
class SourceKind:
    """One entry of the registry: `open(target, options)`; `check(target, options)` raises early."""

    open: Callable[[str, SourceOptions], SampleSource]
    check: Optional[Callable[[str, SourceOptions], None]] = None
    example: str = ""
    whole_spec: bool = False  # the opener gets the whole spec (pyserial URLs), not what follows the scheme


SOURCES: Dict[str, SourceKind] = {}
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):(.*)$", re.S)


def register(scheme: str, kind: SourceKind) -> None:
    SOURCES[scheme.lower()] = kind


def parse_spec(spec: str) -> Tuple[str, str]:
    """(scheme, target): 'i2c:/dev/i2c-1' -> ('i2c', '/dev/i2c-1'); a bare path is 'serial'."""
    m = _SCHEME.match(spec)
    if m is None or len(m.group(1)) == 1:  # no scheme (a path), or a Windows drive letter
        return "serial", spec
    scheme = m.group(1).lower()
    if scheme not in SOURCES:
        known = ", ".join(k.example for k in SOURCES.values() if k.example)
        raise BridgeError(f"source {spec!r}: unknown kind {scheme!r}; give one of {known}")
    return scheme, spec if SOURCES[scheme].whole_spec else m.group(2)


def check_source(spec: str, options: Optional[SourceOptions] = None) -> None:
    """What can be refused before any work: an unknown kind, a device path that is not there."""
    scheme, target = parse_spec(spec)
    kind = SOURCES[scheme]
    if kind.check is not None:
        kind.check(target, options or SourceOptions())


def open_source(spec: str, options: Optional[SourceOptions] = None) -> SampleSource:
    scheme, target = parse_spec(spec)
    return SOURCES[scheme].open(target, options or SourceOptions())


def source_kind(spec: str) -> str:
    """The registry scheme a spec opens with ('serial', 'i2c', 'udp', ...)."""
    return parse_spec(spec)[0]


# ---- the registry ---------------------------------------------------------------------------------

def _no_columns(target: str, options: SourceOptions) -> None:
    if options.columns:
        raise BridgeError(f"--columns applies to a udp:// or tcp:// source only, not {target}")


def _check_serial(target: str, options: SourceOptions) -> None:
    import os

    _no_columns(target, options)
    for url in (target, options.right):
        if url is None or options.wait:
            continue
        if url.startswith("socket://"):  # a network port nothing answers on: refused at once too
            from .serial_source import probe

            problem = probe(url, options.baudrate)
            if problem is not None:
                raise BridgeError(f"serial port {url}: cannot connect ({problem}); start the device or "
                                  "simulator first, or pass --wait-for-port to wait for it")
            continue
        if "://" in url:
            continue
        if not os.path.exists(url):
            raise BridgeError(f"serial port {url}: no such device; check the path (ls /dev/tty*) "
                              "or pass --wait-for-port")


def _open_serial(target: str, options: SourceOptions) -> SampleSource:
    from .serial_source import SerialSource  # pyserial

    clock = options.clock or ("host" if options.right else "device")
    return SerialSource(target, url_right=options.right, baudrate=options.baudrate, clock=clock, reconnect=True)


def _open_i2c(target: str, options: SourceOptions) -> SampleSource:
    from .i2c_source import I2CSource

    return I2CSource.from_spec(target)


def _check_i2c(target: str, options: SourceOptions) -> None:
    from .i2c_source import parse_i2c_spec

    _no_columns(target, options)
    parse_i2c_spec(target, must_exist=not options.wait)


def _check_net(target: str, options: SourceOptions) -> None:
    from .net_source import ColumnMap, parse_url

    parse_url(target)
    if options.columns:
        ColumnMap.load(options.columns)


def _open_net(target: str, options: SourceOptions) -> SampleSource:
    from .net_source import ColumnMap, NetSource

    columns = ColumnMap.load(options.columns) if options.columns else None
    return NetSource(target, columns=columns, clock=options.clock)


_SERIAL = SourceKind(_open_serial, _check_serial, "/dev/ttyACM0 (serial)")
_PYSERIAL_URL = SourceKind(_open_serial, _check_serial, whole_spec=True)
register("serial", _SERIAL)
for _scheme in ("socket", "rfc2217", "loop", "spy", "alt", "hwgrep", "cp2110"):
    register(_scheme, _PYSERIAL_URL)
register("i2c", SourceKind(_open_i2c, _check_i2c, "i2c:/dev/i2c-1,/dev/i2c-3 (left, right)"))
register("udp", SourceKind(_open_net, _check_net, "udp://0.0.0.0:8888", whole_spec=True))
register("tcp", SourceKind(_open_net, _check_net, "tcp://0.0.0.0:8888", whole_spec=True))
