"""DIY insoles on I2C buses as a sample source: `s2m run --source i2c:/dev/i2c-1,/dev/i2c-3`.

    i2c:LEFT_BUS,RIGHT_BUS[?imu=mpu6050|lsm6ds3&rate=100&calibration=LEFT.json,RIGHT.json]

One insole per bus (diy_insole.DiyInsole: four ADS1115 take the four addresses an ADS1115 can
have, so a second insole needs a second bus), the left one first. Each insole is read by its own
thread on a fixed schedule at `rate` Hz; both threads put their samples into one queue, stamped
with the host's monotonic clock at the start of each scan, so the two sides share one time base
and arrive in about time order. A failed transfer (a loose cable, a chip that stopped answering)
is counted and the thread tries again after a pause; the session goes on with the samples that
arrive. The buses are opened with smbus2, imported only here.
"""
from __future__ import annotations

import collections
import os
import threading
import time
from dataclasses import dataclass, fields
from typing import Any, Deque, Dict, List, Optional, Sequence, Tuple
from urllib.parse import parse_qs

from .diy_insole import Calibration, DiyInsole
from .errors import BridgeError
from .features import SIDES
from .samples import Sample
from .sources import SourceStats

DEFAULT_RATE_HZ = 100.0
DEFAULT_QUEUE = 20_000  # samples buffered for a slow consumer (100 s of two insoles)
RETRY_S = 0.5  # pause after a failed transfer
IMUS = ("mpu6050", "lsm6ds3")


@dataclass
class I2CStats(SourceStats):
    """SourceStats plus the transfers that failed."""

    bus_errors: int = 0

    def copy(self) -> I2CStats:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["samples_by_side"] = dict(self.samples_by_side)
        values["drops_by_side"] = dict(self.drops_by_side)
        return I2CStats(**values)


@dataclass(frozen=True)
class I2CSpec:
    buses: Tuple[str, str]  # left, right
    imu: str = "mpu6050"
    rate_hz: float = DEFAULT_RATE_HZ
    calibrations: Tuple[Optional[str], Optional[str]] = (None, None)


def parse_i2c_spec(target: str, must_exist: bool = False) -> I2CSpec:
    """'/dev/i2c-1,/dev/i2c-3?imu=lsm6ds3' -> I2CSpec (what follows `i2c:`)."""
    where = f"--source i2c:{target}"
    path, _, query = target.partition("?")
    buses = [b for b in path.split(",") if b]
    if len(buses) != 2:
        raise BridgeError(f"{where}: give the left and the right insole's bus, e.g. i2c:/dev/i2c-1,/dev/i2c-3 "
                          "(one insole per bus: its four ADCs take all four ADS1115 addresses)")
    if must_exist:
        for bus in buses:
            if not os.path.exists(bus):
                raise BridgeError(f"{where}: no I2C bus {bus}; check the path (ls /dev/i2c-*, enable I2C) "
                                  "or pass --wait-for-port")
    options = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    unknown = sorted(set(options) - {"imu", "rate", "calibration"})
    if unknown:
        raise BridgeError(f"{where}: unknown option {unknown[0]!r}; the options are imu, rate, calibration")
    imu = options.get("imu", "mpu6050")
    if imu not in IMUS:
        raise BridgeError(f"{where}: imu={imu!r}; give one of {', '.join(IMUS)}")
    try:
        rate = float(options.get("rate", DEFAULT_RATE_HZ))
    except ValueError:
        rate = float("nan")
    if not 1.0 <= rate <= 1000.0:
        raise BridgeError(f"{where}: rate={options.get('rate')!r}; give samples per second, 1..1000")
    calibrations: Tuple[Optional[str], Optional[str]] = (None, None)
    if "calibration" in options:
        files = options["calibration"].split(",")
        if len(files) != 2 or not all(files):
            raise BridgeError(f"{where}: calibration= takes two files, the left and the right insole's")
        calibrations = (files[0], files[1])
    return I2CSpec((buses[0], buses[1]), imu, rate, calibrations)


def open_bus(path: str) -> Any:
    """An smbus2.SMBus on `path` (/dev/i2c-N)."""
    try:
        import smbus2
    except ImportError:
        raise BridgeError("I2C insoles need smbus2: pip install smbus2") from None
    try:
        return smbus2.SMBus(path)
    except OSError as e:
        raise BridgeError(f"cannot open I2C bus {path}: {e.strerror or e}; check the path and its permissions "
                          "(the user needs the i2c group)") from None


class I2CSource:
    """Samples of two DiyInsoles (left, right), each read by its own thread (module docstring)."""

    def __init__(self, insoles: Sequence[DiyInsole], *, rate_hz: float = DEFAULT_RATE_HZ,
                 max_queue: int = DEFAULT_QUEUE, buses: Sequence[Any] = ()) -> None:
        if sorted(i.side for i in insoles) != sorted(SIDES):
            raise BridgeError("I2CSource: give one left and one right DiyInsole")
        self.insoles = list(insoles)
        self.period_s = 1.0 / rate_hz
        self._buses = list(buses)
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._queue: Deque[Sample] = collections.deque()
        self._max_queue = int(max_queue)
        self._stats = I2CStats()
        self.last_error: Optional[str] = None
        for insole in self.insoles:
            insole.init()  # a missing or wrong chip is named now, before the session starts
        self._threads = [threading.Thread(target=self._run, args=(insole,), name=f"s2m-i2c-{insole.side}",
                                          daemon=True) for insole in self.insoles]
        for thread in self._threads:
            thread.start()

    @classmethod
    def from_spec(cls, target: str) -> I2CSource:
        spec = parse_i2c_spec(target)
        buses: List[Any] = []
        try:
            insoles = []
            for side, path, calibration in zip(SIDES, spec.buses, spec.calibrations):
                bus = open_bus(path)
                buses.append(bus)
                insoles.append(DiyInsole(bus, side, imu=spec.imu,
                                         calibration=Calibration.load(calibration) if calibration else None))
            return cls(insoles, rate_hz=spec.rate_hz, buses=buses)
        except BaseException:
            _close_buses(buses)
            raise

    def get(self, timeout: Optional[float] = None) -> Optional[Sample]:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                if self._queue:
                    return self._queue.popleft()
                if self._stop.is_set():
                    return None
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)

    def stats(self) -> I2CStats:
        with self._cond:
            return self._stats.copy()

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for thread in self._threads:
            if thread.is_alive() and thread is not threading.current_thread():
                thread.join(timeout=2.0)
        _close_buses(self._buses)
        self._buses = []

    def __enter__(self) -> I2CSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, insole: DiyInsole) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            try:
                sample = insole.read()
            except (OSError, BridgeError) as e:
                with self._cond:
                    self._stats.bus_errors += 1
                    self.last_error = f"{insole.side}: {e}"
                self._stop.wait(RETRY_S)
                next_at = time.monotonic()
                continue
            self._enqueue(sample)
            next_at += self.period_s
            delay = next_at - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_at = time.monotonic()  # fell behind: do not burst to catch up

    def _enqueue(self, sample: Sample) -> None:
        with self._cond:
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()
                self._stats.overflows += 1
            self._queue.append(sample)
            self._stats.samples += 1
            by_side: Dict[str, int] = self._stats.samples_by_side
            by_side[sample.side] = by_side.get(sample.side, 0) + 1
            self._cond.notify_all()


def _close_buses(buses: Sequence[Any]) -> None:
    for bus in buses:
        close = getattr(bus, "close", None)
        if close is not None:
            try:
                close()
            except OSError:
                pass
