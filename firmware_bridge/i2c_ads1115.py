"""TI ADS1115 16-bit ADC over I2C (smbus2), register level, single-shot conversions.

Datasheet facts used (SBAS444): four registers behind a pointer byte, 0x00 conversion (signed
16-bit, two's complement), 0x01 config, 0x02/0x03 comparator thresholds; every register is
16-bit big-endian (MSB first). Config bits: OS[15] (write 1: start a single conversion; read 0:
converting, 1: idle), MUX[14:12] (0b100..0b111: AIN0..AIN3 against GND), PGA[11:9] (full scale
±6.144, ±4.096, ±2.048, ±1.024, ±0.512, ±0.256 V), MODE[8] (1: single-shot), DR[7:5] (8..860
samples/s), COMP_QUE[1:0] = 0b11 disables the comparator (and the ALERT pin). Addresses 0x48..0x4B
(ADDR pin to GND, VDD, SDA, SCL). One LSB is full scale / 32768. A conversion takes 1/DR.

The bus is anything with smbus2.SMBus's `write_i2c_block_data` and `read_i2c_block_data`.
"""
from __future__ import annotations

import time
from typing import Callable, Protocol, Sequence

from .errors import BridgeError

REG_CONVERSION = 0x00
REG_CONFIG = 0x01
REG_LO_THRESH = 0x02
REG_HI_THRESH = 0x03

OS_START = 0x8000  # write: start a conversion; read: 1 = no conversion in progress
MODE_SINGLE_SHOT = 0x0100
COMP_DISABLE = 0x0003
MUX_SINGLE_ENDED = (0b100, 0b101, 0b110, 0b111)  # AIN0..AIN3 against GND
FULL_SCALE_V = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256)  # PGA code 0..5 (6, 7 also 0.256)
DATA_RATES = (8, 16, 32, 64, 128, 250, 475, 860)  # DR code 0..7, samples per second
ADDRESSES = (0x48, 0x49, 0x4A, 0x4B)
CHANNELS = 4


class I2CBus(Protocol):
    """The part of smbus2.SMBus the drivers use."""

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...


def config_word(channel: int, full_scale_v: float, data_rate: int, start: bool = True) -> int:
    """The 16-bit config of a single-shot conversion of AIN`channel` against GND."""
    if channel not in range(CHANNELS):
        raise BridgeError(f"ADS1115: channel must be 0..3, got {channel!r}")
    if full_scale_v not in FULL_SCALE_V:
        raise BridgeError(f"ADS1115: full_scale_v must be one of {FULL_SCALE_V} V, got {full_scale_v!r}")
    if data_rate not in DATA_RATES:
        raise BridgeError(f"ADS1115: data_rate must be one of {DATA_RATES} samples/s, got {data_rate!r}")
    word = (MUX_SINGLE_ENDED[channel] << 12) | (FULL_SCALE_V.index(full_scale_v) << 9)
    word |= MODE_SINGLE_SHOT | (DATA_RATES.index(data_rate) << 5) | COMP_DISABLE
    return word | (OS_START if start else 0)


def to_signed16(msb: int, lsb: int) -> int:
    """Two big-endian bytes -> a two's complement integer."""
    value = (msb << 8) | lsb
    return value - 0x10000 if value & 0x8000 else value


class ADS1115:
    """One ADS1115: start a conversion on a channel, wait for it, read it in volts."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = 0x48,
        *,
        full_scale_v: float = 4.096,
        data_rate: int = 860,
        timeout_s: float = 0.1,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if address not in ADDRESSES:
            raise BridgeError(f"ADS1115: address must be one of 0x48..0x4B (ADDR pin), got {address:#x}")
        config_word(0, full_scale_v, data_rate)  # validates both
        self.bus = bus
        self.address = address
        self.full_scale_v = full_scale_v
        self.data_rate = data_rate
        self.timeout_s = timeout_s
        self._sleep = sleep

    @property
    def volts_per_lsb(self) -> float:
        return self.full_scale_v / 32768.0

    @property
    def conversion_s(self) -> float:
        return 1.0 / self.data_rate

    def check(self) -> None:
        """Write an idle config and read it back: proves an ADS1115 answers at this address.

        A plain register file would echo the word; an ADS1115 reports OS = 1 (idle) instead of
        the 0 written, once any conversion in progress has finished.
        """
        idle = config_word(0, self.full_scale_v, self.data_rate, start=False)
        self._write(REG_CONFIG, idle)
        deadline = time.monotonic() + self.conversion_s + self.timeout_s
        back = self._read(REG_CONFIG)
        while back & ~OS_START == idle and not back & OS_START and time.monotonic() < deadline:
            self._sleep(self.conversion_s * 0.1)
            back = self._read(REG_CONFIG)
        if back != idle | OS_START:
            raise BridgeError(f"I2C device at {self.address:#x} is not an ADS1115: config reads "
                              f"{back:#06x} after writing {idle:#06x}; check the address")

    def start(self, channel: int) -> None:
        """Begin a single-shot conversion of AIN`channel` (returns at once)."""
        self._write(REG_CONFIG, config_word(channel, self.full_scale_v, self.data_rate))

    def ready(self) -> bool:
        """The OS bit: True once the conversion has finished."""
        return bool(self._read(REG_CONFIG) & OS_START)

    def wait(self, presleep: bool = True) -> None:
        """Poll OS until the conversion is done (BridgeError `timeout_s` after its expected end).

        `presleep` first sleeps most of a conversion time, which saves bus traffic; pass False
        when the caller already waited (several chips converting in parallel).
        """
        deadline = time.monotonic() + self.conversion_s + self.timeout_s
        if presleep:
            self._sleep(self.conversion_s * 0.9)
        while not self.ready():
            if time.monotonic() > deadline:
                raise BridgeError(f"ADS1115 at {self.address:#x}: conversion not ready after "
                                  f"{self.timeout_s} s; check its power and the I2C wiring")
            self._sleep(self.conversion_s * 0.1)

    def read_raw(self) -> int:
        """The last conversion, signed 16-bit."""
        return to_signed16(*self._read_bytes(REG_CONVERSION))

    def read_volts(self) -> float:
        return self.read_raw() * self.volts_per_lsb

    def measure(self, channel: int) -> float:
        """One blocking single-shot conversion of AIN`channel`, in volts."""
        self.start(channel)
        self.wait()
        return self.read_volts()

    def _write(self, register: int, word: int) -> None:
        try:
            self.bus.write_i2c_block_data(self.address, register, [(word >> 8) & 0xFF, word & 0xFF])
        except OSError as e:
            raise BridgeError(self._no_answer(e)) from e

    def _read_bytes(self, register: int) -> Sequence[int]:
        try:
            data = self.bus.read_i2c_block_data(self.address, register, 2)
        except OSError as e:
            raise BridgeError(self._no_answer(e)) from e
        if len(data) != 2:
            raise BridgeError(f"ADS1115 at {self.address:#x}: read {len(data)} bytes of register "
                              f"{register}, expected 2")
        return data

    def _read(self, register: int) -> int:
        msb, lsb = self._read_bytes(register)
        return (msb << 8) | lsb

    def _no_answer(self, error: OSError) -> str:
        return (f"ADS1115 at I2C address {self.address:#x} did not answer ({error}); "
                "check the wiring and its ADDR pin")
