"""6-axis IMUs over I2C (smbus2), register level: InvenSense MPU-6050 and ST LSM6DS3.

Both give acceleration in g and angular rate in deg/s, in the chip's own axes, as `ImuReading`.
Their byte orders differ and the drivers follow each datasheet:

MPU-6050 (RM-MPU-6000A): WHO_AM_I 0x75 reads 0x68. Out of reset it sleeps (PWR_MGMT_1 0x6B =
0x40); writing 0x01 wakes it on the X-gyro PLL clock. SMPLRT_DIV 0x19 (rate = 1 kHz / (1 + div)
with the low-pass filter on), CONFIG 0x1A (DLPF_CFG[2:0]), GYRO_CONFIG 0x1B and ACCEL_CONFIG 0x1C
(full scale in bits 4:3). Data from 0x3B, 14 bytes, BIG-endian int16: accel x, y, z, temperature,
gyro x, y, z. Sensitivity: 16384/8192/4096/2048 LSB/g for ±2/4/8/16 g, 131/65.5/32.8/16.4 LSB per
deg/s for ±250/500/1000/2000 deg/s; temperature = raw / 340 + 36.53 °C.

LSM6DS3 (DocID026899): WHO_AM_I 0x0F reads 0x69 (0x6A on the LSM6DS3TR-C, same registers here).
CTRL1_XL 0x10 (ODR_XL[7:4], FS_XL[3:2]: 00 ±2, 01 ±16, 10 ±4, 11 ±8 g), CTRL2_G 0x11 (ODR_G[7:4],
FS_G[3:2]: 00 245, 01 500, 10 1000, 11 2000 deg/s), CTRL3_C 0x12 (BDU bit 6 keeps the two bytes of a
value from different samples, IF_INC bit 2 auto-increments the address in a burst). STATUS_REG
0x1E (XLDA bit 0, GDA bit 1). Data from 0x20, 14 bytes, LITTLE-endian int16: temperature, gyro
x, y, z, accel x, y, z. Sensitivity: 0.061/0.122/0.244/0.488 mg/LSB, 8.75/17.5/35/70 mdps/LSB;
temperature = 25 + raw / 16 °C. ODR code 4 = 104 Hz.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Dict, Sequence, Tuple

import numpy as np

from .errors import BridgeError
from .i2c_ads1115 import I2CBus


@dataclass
class ImuReading:
    acc_g: np.ndarray  # [3] float32, chip axes
    gyro_dps: np.ndarray  # [3] float32, chip axes
    temperature_c: float


def _int16s(data: Sequence[int], byteorder: str) -> np.ndarray:
    """Pairs of bytes -> signed 16-bit integers ('>' big-endian, '<' little-endian)."""
    return np.frombuffer(bytes(data), dtype=np.dtype(f"{byteorder}i2")).astype(np.int32)


class _I2CDevice:
    name = "I2C device"

    def __init__(self, bus: I2CBus, address: int) -> None:
        self.bus = bus
        self.address = address

    def _read_byte(self, register: int) -> int:
        try:
            return int(self.bus.read_byte_data(self.address, register))
        except OSError as e:
            raise BridgeError(self._no_answer(e)) from e

    def _write_byte(self, register: int, value: int) -> None:
        try:
            self.bus.write_byte_data(self.address, register, value & 0xFF)
        except OSError as e:
            raise BridgeError(self._no_answer(e)) from e

    def _read_block(self, register: int, length: int) -> Sequence[int]:
        try:
            data = self.bus.read_i2c_block_data(self.address, register, length)
        except OSError as e:
            raise BridgeError(self._no_answer(e)) from e
        if len(data) != length:
            raise BridgeError(f"{self.name} at {self.address:#x}: read {len(data)} bytes from register "
                              f"{register:#04x}, expected {length}")
        return data

    def _configure(self, register: int, value: int) -> None:
        """Write a config register and read it back: a silent write failure shows here."""
        self._write_byte(register, value)
        back = self._read_byte(register)
        if back != value:
            raise BridgeError(f"{self.name} at {self.address:#x}: register {register:#04x} reads {back:#04x} "
                              f"after writing {value:#04x}; check the wiring and the chip")

    def _check_id(self, register: int, expected: Tuple[int, ...]) -> int:
        who = self._read_byte(register)
        if who not in expected:
            wanted = "/".join(f"{e:#04x}" for e in expected)
            raise BridgeError(f"I2C device at {self.address:#x} is not a {self.name}: WHO_AM_I reads "
                              f"{who:#04x}, expected {wanted}; check the address and the part")
        return who

    def _no_answer(self, error: OSError) -> str:
        return f"{self.name} at I2C address {self.address:#x} did not answer ({error}); check the wiring"


class MPU6050(_I2CDevice):
    """InvenSense MPU-6050 accelerometer + gyroscope."""

    name = "MPU-6050"
    WHO_AM_I = 0x75
    PWR_MGMT_1 = 0x6B
    SMPLRT_DIV = 0x19
    CONFIG = 0x1A
    GYRO_CONFIG = 0x1B
    ACCEL_CONFIG = 0x1C
    DATA = 0x3B  # ACCEL_XOUT_H
    ID = (0x68,)
    WAKE_PLL_X = 0x01
    ACC_RANGES_G = (2, 4, 8, 16)
    GYRO_RANGES_DPS = (250, 500, 1000, 2000)

    def __init__(self, bus: I2CBus, address: int = 0x68, *, acc_range_g: int = 8,
                 gyro_range_dps: int = 1000, rate_hz: int = 100, dlpf: int = 3) -> None:
        if address not in (0x68, 0x69):
            raise BridgeError(f"MPU-6050: address must be 0x68 or 0x69 (AD0 pin), got {address:#x}")
        _check_choice("MPU-6050 acc_range_g", acc_range_g, self.ACC_RANGES_G)
        _check_choice("MPU-6050 gyro_range_dps", gyro_range_dps, self.GYRO_RANGES_DPS)
        if not (4 <= rate_hz <= 1000 and 1000 % rate_hz == 0):
            raise BridgeError(f"MPU-6050: rate_hz must divide 1000 (4..1000), got {rate_hz!r}")
        if dlpf not in range(1, 7):
            raise BridgeError(f"MPU-6050: dlpf must be 1..6 (1 kHz internal rate), got {dlpf!r}")
        super().__init__(bus, address)
        self.acc_range_g = acc_range_g
        self.gyro_range_dps = gyro_range_dps
        self.rate_hz = rate_hz
        self.dlpf = dlpf

    @property
    def lsb_per_g(self) -> float:
        return 32768.0 / self.acc_range_g

    @property
    def lsb_per_dps(self) -> float:
        return (131.0, 65.5, 32.8, 16.4)[self.GYRO_RANGES_DPS.index(self.gyro_range_dps)]

    def init(self) -> None:
        """Check the chip, wake it, set rate, filter and ranges (each write read back)."""
        self._check_id(self.WHO_AM_I, self.ID)
        self._configure(self.PWR_MGMT_1, self.WAKE_PLL_X)
        self._configure(self.SMPLRT_DIV, 1000 // self.rate_hz - 1)
        self._configure(self.CONFIG, self.dlpf)
        self._configure(self.GYRO_CONFIG, self.GYRO_RANGES_DPS.index(self.gyro_range_dps) << 3)
        self._configure(self.ACCEL_CONFIG, self.ACC_RANGES_G.index(self.acc_range_g) << 3)

    def read(self) -> ImuReading:
        raw = _int16s(self._read_block(self.DATA, 14), ">")  # [7] ax ay az temp gx gy gz
        return ImuReading(
            acc_g=(raw[0:3] / self.lsb_per_g).astype(np.float32),
            gyro_dps=(raw[4:7] / self.lsb_per_dps).astype(np.float32),
            temperature_c=float(raw[3] / 340.0 + 36.53),
        )


class LSM6DS3(_I2CDevice):
    """ST LSM6DS3 accelerometer + gyroscope."""

    name = "LSM6DS3"
    WHO_AM_I = 0x0F
    CTRL1_XL = 0x10
    CTRL2_G = 0x11
    CTRL3_C = 0x12
    STATUS_REG = 0x1E
    DATA = 0x20  # OUT_TEMP_L
    ID = (0x69, 0x6A)
    BDU_IF_INC = 0x44
    XLDA, GDA = 0x01, 0x02
    ODR_HZ: Dict[int, int] = {26: 2, 52: 3, 104: 4, 208: 5, 416: 6, 833: 7, 1660: 8}
    ACC_FS_CODE: Dict[int, int] = {2: 0b00, 16: 0b01, 4: 0b10, 8: 0b11}
    ACC_MG_PER_LSB: Dict[int, float] = {2: 0.061, 4: 0.122, 8: 0.244, 16: 0.488}
    GYRO_FS_CODE: Dict[int, int] = {245: 0b00, 500: 0b01, 1000: 0b10, 2000: 0b11}
    GYRO_MDPS_PER_LSB: Dict[int, float] = {245: 8.75, 500: 17.5, 1000: 35.0, 2000: 70.0}

    def __init__(self, bus: I2CBus, address: int = 0x6A, *, acc_range_g: int = 8,
                 gyro_range_dps: int = 1000, rate_hz: int = 104, timeout_s: float = 0.1,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if address not in (0x6A, 0x6B):
            raise BridgeError(f"LSM6DS3: address must be 0x6A or 0x6B (SA0 pin), got {address:#x}")
        _check_choice("LSM6DS3 acc_range_g", acc_range_g, tuple(self.ACC_FS_CODE))
        _check_choice("LSM6DS3 gyro_range_dps", gyro_range_dps, tuple(self.GYRO_FS_CODE))
        _check_choice("LSM6DS3 rate_hz", rate_hz, tuple(self.ODR_HZ))
        super().__init__(bus, address)
        self.acc_range_g = acc_range_g
        self.gyro_range_dps = gyro_range_dps
        self.rate_hz = rate_hz
        self.timeout_s = timeout_s
        self._sleep = sleep

    def init(self) -> None:
        """Check the chip; block-data-update and auto-increment on; start both sensors."""
        self._check_id(self.WHO_AM_I, self.ID)
        self._configure(self.CTRL3_C, self.BDU_IF_INC)
        odr = self.ODR_HZ[self.rate_hz] << 4
        self._configure(self.CTRL1_XL, odr | self.ACC_FS_CODE[self.acc_range_g] << 2)
        self._configure(self.CTRL2_G, odr | self.GYRO_FS_CODE[self.gyro_range_dps] << 2)

    def data_ready(self) -> bool:
        status = self._read_byte(self.STATUS_REG)
        return status & (self.XLDA | self.GDA) == (self.XLDA | self.GDA)

    def read(self) -> ImuReading:
        """Wait for a new sample of both sensors (STATUS_REG), then burst-read it."""
        deadline = time.monotonic() + self.timeout_s
        while not self.data_ready():
            if time.monotonic() > deadline:
                raise BridgeError(f"LSM6DS3 at {self.address:#x}: no new data after {self.timeout_s} s; "
                                  "was init() called?")
            self._sleep(0.2 / self.rate_hz)
        raw = _int16s(self._read_block(self.DATA, 14), "<")  # [7] temp gx gy gz ax ay az
        return ImuReading(
            acc_g=(raw[4:7] * (self.ACC_MG_PER_LSB[self.acc_range_g] / 1000.0)).astype(np.float32),
            gyro_dps=(raw[1:4] * (self.GYRO_MDPS_PER_LSB[self.gyro_range_dps] / 1000.0)).astype(np.float32),
            temperature_c=float(25.0 + raw[0] / 16.0),
        )


def _check_choice(name: str, value: object, allowed: Tuple[int, ...]) -> None:
    if value not in allowed:
        raise BridgeError(f"{name} must be one of {allowed}, got {value!r}")
