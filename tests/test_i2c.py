"""I2C drivers (ADS1115, MPU-6050, LSM6DS3) and the DIY insole, against emulated chips.

The emulators below are the hardware boundary: register maps that behave like the datasheets
(pointer registers, conversion time and the OS bit, big- or little-endian data, auto-increment
or not, sleep and power-down states, full-scale settings), reached through the smbus2 SMBus
methods the drivers call. They know nothing about the drivers.
"""
from __future__ import annotations

import errno
import time
from typing import Dict, List, Optional, Sequence

import numpy as np
import pytest

from firmware_bridge import BridgeError
from firmware_bridge.diy_insole import OPENGO_CELL_AREA_CM2, OPENGO_CELL_XY, Calibration, DiyInsole
from firmware_bridge.i2c_ads1115 import ADS1115, config_word
from firmware_bridge.i2c_imu import LSM6DS3, MPU6050
from firmware_bridge.protocol import decode_all, encode

# ---- emulated hardware ---------------------------------------------------------------------------


class EmulatedBus:
    """An I2C bus as smbus2.SMBus shows it: a missing address NACKs (OSError EREMOTEIO)."""

    BLOCK_MAX = 32  # I2C_SMBUS_BLOCK_MAX: smbus2 refuses longer block transfers

    def __init__(self) -> None:
        self.devices: Dict[int, object] = {}

    def attach(self, address: int, device: object) -> None:
        self.devices[address] = device

    def _device(self, address: int):
        if address not in self.devices:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        return self.devices[address]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        if len(data) > self.BLOCK_MAX:
            raise ValueError("Data length cannot exceed 32 bytes")
        self._device(i2c_addr).write(register, bytes(data))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> List[int]:
        if length > self.BLOCK_MAX:
            raise ValueError("Desired block length over 32 bytes")
        device = self._device(i2c_addr)
        device.write(register, b"")  # pointer write, then a repeated-start read
        return list(device.read(length))

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._device(i2c_addr).write(register, bytes([value]))

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        device = self._device(i2c_addr)
        device.write(register, b"")
        return device.read(1)[0]


class EmulatedADS1115:
    """ADS1115 register map: pointer, 16-bit big-endian registers, single-shot conversions in 1/DR."""

    FULL_SCALE = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256, 0.256, 0.256)
    RATES = (8, 16, 32, 64, 128, 250, 475, 860)

    def __init__(self) -> None:
        self.inputs_v = [0.0, 0.0, 0.0, 0.0]
        self.config = 0x8583  # power-on default: idle, AIN0-AIN1, ±2.048 V, single-shot, 128 SPS
        self.conversion = 0
        self.thresholds = [0x8000, 0x7FFF]
        self.pointer = 0
        self.stalled = False  # a broken chip that never finishes
        self._done_at: Optional[float] = None
        self._result = 0
        self.conversions = 0

    def _input(self, mux: int) -> float:
        v = self.inputs_v
        pairs = {0: v[0] - v[1], 1: v[0] - v[3], 2: v[1] - v[3], 3: v[2] - v[3]}
        return pairs[mux] if mux < 4 else v[mux - 4]

    def _code(self) -> int:
        full_scale = self.FULL_SCALE[(self.config >> 9) & 7]
        volts = self._input((self.config >> 12) & 7)
        return int(np.clip(round(volts / (full_scale / 32768.0)), -32768, 32767))

    def _settle(self) -> None:
        if self._done_at is not None and not self.stalled and time.monotonic() >= self._done_at:
            self.conversion = self._result & 0xFFFF
            self._done_at = None

    def write(self, pointer: int, payload: bytes) -> None:
        self._settle()
        self.pointer = pointer & 0x03
        if not payload:
            return
        if len(payload) != 2:
            raise OSError(errno.EIO, "ADS1115 registers take exactly 2 bytes")
        word = (payload[0] << 8) | payload[1]
        if self.pointer == 1:
            self.config = word & 0x7FFF  # OS reads back as status, not as written
            if word & 0x8000 and self._done_at is None:
                # The input is sampled at the start of the conversion; the result appears 1/DR later.
                self._result = self._code()
                self._done_at = time.monotonic() + 1.0 / self.RATES[(word >> 5) & 7]
                self.conversions += 1
        elif self.pointer >= 2:
            self.thresholds[self.pointer - 2] = word
        # pointer 0: the conversion register is read-only

    def read(self, n: int) -> bytes:
        self._settle()
        if self.pointer == 0:
            value = self.conversion
        elif self.pointer == 1:
            value = self.config | (0 if self._done_at is not None else 0x8000)
        else:
            value = self.thresholds[self.pointer - 2]
        word = bytes([value >> 8, value & 0xFF])
        return (word * (n // 2 + 1))[:n]  # no auto-increment: the same register again


class EmulatedMPU6050:
    """MPU-6050 register map: asleep at power-on, big-endian data from 0x3B, auto-increment."""

    ACC_LSB = (16384.0, 8192.0, 4096.0, 2048.0)
    GYRO_LSB = (131.0, 65.5, 32.8, 16.4)

    def __init__(self, who_am_i: int = 0x68, gyro_bias_dps=(0.0, 0.0, 0.0), noise_dps: float = 0.0,
                 seed: int = 0) -> None:
        self.regs = bytearray(128)
        self.who_am_i = who_am_i
        self._reset()
        self.acc_g = np.array([0.0, 0.0, 1.0])
        self.gyro_dps = np.zeros(3)
        self.temperature_c = 25.0
        self.gyro_bias_dps = np.asarray(gyro_bias_dps, float)
        self.noise_dps = noise_dps
        self.rng = np.random.default_rng(seed)
        self.pointer = 0

    def _reset(self) -> None:
        self.regs[:] = bytes(128)
        self.regs[0x6B] = 0x40  # SLEEP
        self.regs[0x75] = self.who_am_i

    def _sample(self) -> None:
        if self.regs[0x6B] & 0x40:
            return  # asleep: data registers keep their last values
        acc_lsb = self.ACC_LSB[(self.regs[0x1C] >> 3) & 3]
        gyro_lsb = self.GYRO_LSB[(self.regs[0x1B] >> 3) & 3]
        rate = self.gyro_dps + self.gyro_bias_dps + self.rng.normal(0, self.noise_dps, 3)
        values = np.concatenate([np.round(self.acc_g * acc_lsb), [round((self.temperature_c - 36.53) * 340)],
                                 np.round(rate * gyro_lsb)])
        raw = np.clip(values, -32768, 32767).astype(">i2").tobytes()
        self.regs[0x3B:0x49] = raw

    def write(self, pointer: int, payload: bytes) -> None:
        self.pointer = pointer
        for i, byte in enumerate(payload):
            register = pointer + i
            if register == 0x75:
                continue  # read-only
            if register == 0x6B and byte & 0x80:
                self._reset()  # DEVICE_RESET clears itself
                continue
            self.regs[register] = byte

    def read(self, n: int) -> bytes:
        if self.pointer <= 0x3B < self.pointer + n or 0x3B <= self.pointer <= 0x48:
            self._sample()
        out = bytes(self.regs[self.pointer:self.pointer + n])
        self.pointer += n
        return out


class EmulatedLSM6DS3:
    """LSM6DS3 register map: power-down at reset, little-endian data from 0x20, IF_INC, data-ready flags."""

    ODR = {0: 0.0, 1: 12.5, 2: 26, 3: 52, 4: 104, 5: 208, 6: 416, 7: 833, 8: 1660}
    ACC_MG = {0: 0.061, 1: 0.488, 2: 0.122, 3: 0.244}
    GYRO_MDPS = {0: 8.75, 1: 17.5, 2: 35.0, 3: 70.0}

    def __init__(self, ctrl3_c: int = 0x04) -> None:
        self.regs = bytearray(128)
        self.regs[0x0F] = 0x69
        self.regs[0x12] = ctrl3_c
        self.acc_g = np.array([0.0, 0.0, 1.0])
        self.gyro_dps = np.zeros(3)
        self.temperature_c = 30.0
        self.pointer = 0
        self._last_read = {"xl": -1e9, "g": -1e9}

    def _period(self, register: int) -> float:
        odr = self.ODR.get(self.regs[register] >> 4, 0.0)
        return 1.0 / odr if odr else float("inf")

    def _status(self) -> int:
        now = time.monotonic()
        xl = now - self._last_read["xl"] >= self._period(0x10)
        g = now - self._last_read["g"] >= self._period(0x11)
        return int(xl) | int(g) << 1

    def _sample(self) -> None:
        now = time.monotonic()
        if self.regs[0x10] >> 4:
            acc = np.round(self.acc_g * 1000.0 / self.ACC_MG[(self.regs[0x10] >> 2) & 3])
            self.regs[0x28:0x2E] = np.clip(acc, -32768, 32767).astype("<i2").tobytes()
            self._last_read["xl"] = now
        if self.regs[0x11] >> 4:
            gyro = np.round(self.gyro_dps * 1000.0 / self.GYRO_MDPS[(self.regs[0x11] >> 2) & 3])
            self.regs[0x22:0x28] = np.clip(gyro, -32768, 32767).astype("<i2").tobytes()
            temp = np.array([round((self.temperature_c - 25.0) * 16)])
            self.regs[0x20:0x22] = temp.astype("<i2").tobytes()
            self._last_read["g"] = now

    def write(self, pointer: int, payload: bytes) -> None:
        self.pointer = pointer
        for i, byte in enumerate(payload):
            if pointer + i not in (0x0F, 0x1E):  # read-only
                self.regs[pointer + i] = byte

    def read(self, n: int) -> bytes:
        if self.pointer == 0x1E:
            return bytes([self._status()] * n)
        if 0x20 <= self.pointer <= 0x2D:
            self._sample()
        if self.regs[0x12] & 0x04:  # IF_INC: the address advances during a burst
            out = bytes(self.regs[self.pointer:self.pointer + n])
            self.pointer += n
            return out
        return bytes([self.regs[self.pointer]] * n)


def no_sleep(seconds: float) -> None:
    time.sleep(min(seconds, 0.0005))


# ---- ADS1115 -------------------------------------------------------------------------------------


@pytest.fixture
def adc_bus():
    bus = EmulatedBus()
    chip = EmulatedADS1115()
    bus.attach(0x48, chip)
    return bus, chip


def test_config_word_matches_the_datasheet_bits() -> None:
    # OS=1, MUX=100 (AIN0/GND), PGA=001 (±4.096), MODE=1, DR=111 (860), COMP_QUE=11
    assert config_word(0, 4.096, 860) == 0b1_100_001_1_111_0_0_0_11 == 0xC3E3
    assert config_word(3, 0.256, 8, start=False) == 0b0_111_101_1_000_0_0_0_11


@pytest.mark.parametrize("full_scale", [6.144, 4.096, 2.048, 1.024, 0.512, 0.256])
def test_ads1115_reads_each_channel_at_each_full_scale(adc_bus, full_scale: float) -> None:
    bus, chip = adc_bus
    chip.inputs_v = [0.11 * full_scale, 0.37 * full_scale, 0.62 * full_scale, 0.93 * full_scale]
    adc = ADS1115(bus, 0x48, full_scale_v=full_scale, data_rate=860)
    lsb = full_scale / 32768
    for channel, volts in enumerate(chip.inputs_v):
        assert adc.measure(channel) == pytest.approx(volts, abs=lsb)
    assert EmulatedADS1115.FULL_SCALE[(chip.config >> 9) & 7] == full_scale  # PGA bits as configured
    assert (chip.config >> 12) & 7 == 0b111 and chip.conversions == 4  # last: AIN3 against GND


def test_ads1115_two_complement_and_clipping(adc_bus) -> None:
    bus, chip = adc_bus
    adc = ADS1115(bus, 0x48, full_scale_v=2.048)
    chip.inputs_v = [-0.5, 3.3, 0.0, 0.0]
    assert adc.measure(0) == pytest.approx(-0.5, abs=1e-4)  # negative code, big-endian 0xF0 0x00
    assert adc.read_raw() == -8000
    assert adc.measure(1) == pytest.approx(2.048 * 32767 / 32768)  # clipped at full scale


def test_ads1115_result_only_after_the_conversion_time(adc_bus) -> None:
    bus, chip = adc_bus
    adc = ADS1115(bus, 0x48, full_scale_v=4.096, data_rate=8)  # 125 ms per conversion
    chip.inputs_v[2] = 1.0
    adc.start(2)
    assert not adc.ready()  # OS bit reads 0 while converting
    assert adc.read_raw() == 0  # the conversion register still holds the previous result
    t0 = time.monotonic()
    adc.wait()
    assert time.monotonic() - t0 > 0.1
    assert adc.ready()
    assert adc.read_volts() == pytest.approx(1.0, abs=1e-3)


def test_ads1115_samples_the_input_at_conversion_start(adc_bus) -> None:
    bus, chip = adc_bus
    adc = ADS1115(bus, 0x48, data_rate=64)
    chip.inputs_v[0] = 0.5
    adc.start(0)
    chip.inputs_v[0] = 2.5  # changes after the sample was taken
    adc.wait()
    assert adc.read_volts() == pytest.approx(0.5, abs=1e-3)


def test_ads1115_timeout_absent_chip_and_bad_settings(adc_bus) -> None:
    bus, chip = adc_bus
    chip.stalled = True
    adc = ADS1115(bus, 0x48, timeout_s=0.02)
    with pytest.raises(BridgeError, match="not ready"):
        adc.measure(0)
    with pytest.raises(BridgeError, match="0x49 did not answer"):
        ADS1115(bus, 0x49).measure(0)
    with pytest.raises(BridgeError, match="full_scale_v"):
        ADS1115(bus, 0x48, full_scale_v=5.0)
    with pytest.raises(BridgeError, match="data_rate"):
        ADS1115(bus, 0x48, data_rate=100)
    with pytest.raises(BridgeError, match="0x48..0x4B"):
        ADS1115(bus, 0x50)


def test_ads1115_check_detects_a_device_that_is_not_one(adc_bus) -> None:
    bus, chip = adc_bus
    ADS1115(bus, 0x48).check()
    bus.attach(0x49, EmulatedLSM6DS3())  # answers, but is no ADS1115
    with pytest.raises(BridgeError, match="not an ADS1115"):
        ADS1115(bus, 0x49).check()


# ---- IMUs ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("acc_range,gyro_range", [(2, 250), (4, 500), (8, 1000), (16, 2000)])
def test_mpu6050_big_endian_reads_at_each_range(acc_range: int, gyro_range: int) -> None:
    bus = EmulatedBus()
    chip = EmulatedMPU6050()
    bus.attach(0x68, chip)
    imu = MPU6050(bus, acc_range_g=acc_range, gyro_range_dps=gyro_range)
    chip.acc_g = np.array([0.3, -0.71, 0.98]) * acc_range / 2
    chip.gyro_dps = np.array([-120.5, 33.25, 240.0]) * gyro_range / 250
    chip.temperature_c = 31.2
    imu.init()
    assert chip.regs[0x6B] == 0x01 and chip.regs[0x19] == 9  # awake, 1 kHz / (1 + 9) = 100 Hz
    reading = imu.read()
    assert reading.acc_g == pytest.approx(chip.acc_g, abs=1.0 / imu.lsb_per_g)
    assert reading.gyro_dps == pytest.approx(chip.gyro_dps, abs=1.0 / imu.lsb_per_dps)
    assert reading.temperature_c == pytest.approx(31.2, abs=0.01)
    assert reading.acc_g.dtype == np.float32


def test_mpu6050_reads_nothing_while_asleep_and_checks_who_am_i() -> None:
    bus = EmulatedBus()
    chip = EmulatedMPU6050()
    bus.attach(0x68, chip)
    imu = MPU6050(bus)
    assert np.all(imu.read().acc_g == 0)  # never woken: registers still zero
    imu.init()
    assert imu.read().acc_g[2] == pytest.approx(1.0, abs=1e-3)
    bus.attach(0x69, EmulatedMPU6050(who_am_i=0x70))
    with pytest.raises(BridgeError, match="WHO_AM_I reads 0x70"):
        MPU6050(bus, 0x69).init()


@pytest.mark.parametrize("acc_range,gyro_range", [(2, 245), (4, 500), (8, 1000), (16, 2000)])
def test_lsm6ds3_little_endian_reads_at_each_range(acc_range: int, gyro_range: int) -> None:
    bus = EmulatedBus()
    chip = EmulatedLSM6DS3()
    bus.attach(0x6A, chip)
    imu = LSM6DS3(bus, acc_range_g=acc_range, gyro_range_dps=gyro_range, sleep=no_sleep)
    chip.acc_g = np.array([-0.45, 0.2, 0.9]) * acc_range / 2
    chip.gyro_dps = np.array([100.0, -50.5, 7.25]) * gyro_range / 245
    imu.init()
    reading = imu.read()
    acc_lsb = imu.ACC_MG_PER_LSB[acc_range] / 1000
    gyro_lsb = imu.GYRO_MDPS_PER_LSB[gyro_range] / 1000
    assert reading.acc_g == pytest.approx(chip.acc_g, abs=acc_lsb)
    assert reading.gyro_dps == pytest.approx(chip.gyro_dps, abs=gyro_lsb)
    assert reading.temperature_c == pytest.approx(30.0, abs=0.07)


def test_lsm6ds3_turns_auto_increment_on_and_waits_for_data() -> None:
    bus = EmulatedBus()
    chip = EmulatedLSM6DS3(ctrl3_c=0x00)  # left without IF_INC by earlier firmware: bursts would repeat
    bus.attach(0x6B, chip)
    imu = LSM6DS3(bus, 0x6B, rate_hz=52, sleep=no_sleep)
    chip.acc_g = np.array([0.1, 0.2, 0.3])
    with pytest.raises(BridgeError, match="no new data"):
        LSM6DS3(bus, 0x6B, timeout_s=0.01, sleep=no_sleep).read()  # powered down: never ready
    imu.init()
    assert chip.regs[0x12] & 0x44 == 0x44
    first = imu.read()
    t0 = time.monotonic()
    second = imu.read()  # the next sample exists only one ODR period later
    assert time.monotonic() - t0 >= 0.8 / 52
    assert first.acc_g == pytest.approx([0.1, 0.2, 0.3], abs=3e-4)
    assert second.acc_g == pytest.approx(first.acc_g)


# ---- DIY insole ----------------------------------------------------------------------------------


def diy_bus(imu_kind: str = "mpu6050", **imu_kwargs) -> tuple:
    bus = EmulatedBus()
    adcs = [EmulatedADS1115() for _ in range(4)]
    for i, chip in enumerate(adcs):
        bus.attach(0x48 + i, chip)
    imu = EmulatedMPU6050(**imu_kwargs) if imu_kind == "mpu6050" else EmulatedLSM6DS3()
    bus.attach(0x68 if imu_kind == "mpu6050" else 0x6A, imu)
    return bus, adcs, imu


def set_cells(adcs: List[EmulatedADS1115], volts: np.ndarray) -> None:
    for cell, v in enumerate(volts):
        adcs[cell // 4].inputs_v[cell % 4] = float(v)


def test_diy_insole_reads_cells_in_order_and_counts_sequence() -> None:
    bus, adcs, _ = diy_bus()
    volts = np.linspace(0.1, 1.6, 16)
    set_cells(adcs, volts)
    insole = DiyInsole(bus, "R", sleep=no_sleep)
    insole.init()
    assert insole.read_cells_v() == pytest.approx(volts, abs=2e-4)
    insole._seq = 65534
    samples = [insole.read() for _ in range(3)]
    assert [s.seq for s in samples] == [65534, 65535, 0]
    assert all(s.side == "R" for s in samples)
    assert samples[0].t_us < samples[1].t_us < samples[2].t_us


def test_diy_insole_calibration_to_n_per_cm2_force_and_cop() -> None:
    bus, adcs, mpu = diy_bus(gyro_bias_dps=(1.5, -0.7, 0.3), noise_dps=0.05)
    rng = np.random.default_rng(3)
    unloaded = rng.uniform(0.05, 0.3, 16)  # every cell's divider has its own offset
    true_scale = rng.uniform(4.0, 12.0, 16)  # N/cm² per volt, per cell
    insole = DiyInsole(bus, "L", sleep=no_sleep)
    insole.init()
    set_cells(adcs, unloaded)
    insole.calibrate_zero(n=3)
    for cell in range(16):
        known = 8.0  # N/cm²: a weight on a puck
        loaded = unloaded.copy()
        loaded[cell] += known / true_scale[cell]
        set_cells(adcs, loaded)
        insole.calibrate_cell(cell, known, n=2)
    bias = insole.calibrate_gyro(n=60)
    assert bias == pytest.approx([1.5, -0.7, 0.3], abs=0.05)

    pressure = rng.uniform(0, 20, 16)
    pressure[[3, 9]] = 0.0
    set_cells(adcs, unloaded + pressure / true_scale)
    mpu.gyro_dps = np.array([10.0, 0.0, -5.0])
    sample = insole.read()
    assert sample.pressure == pytest.approx(pressure, abs=0.02)
    assert sample.force == pytest.approx(float((pressure * OPENGO_CELL_AREA_CM2).sum()), rel=2e-3)
    cop = (pressure[:, None] * OPENGO_CELL_AREA_CM2[:, None] * OPENGO_CELL_XY).sum(0) / (
        pressure * OPENGO_CELL_AREA_CM2).sum()
    assert sample.cop == pytest.approx(cop, abs=2e-3)
    assert sample.gyro == pytest.approx([10.0, 0.0, -5.0], abs=0.25)  # bias removed
    assert sample.acc == pytest.approx([0.0, 0.0, 1.0], abs=1e-3)
    (wired,) = decode_all(encode(sample))  # and it travels through the serial protocol unchanged
    assert wired == sample


def test_diy_insole_unloaded_reads_zero_and_refuses_bad_calibration(tmp_path) -> None:
    bus, adcs, mpu = diy_bus(noise_dps=3.0)
    set_cells(adcs, np.full(16, 0.2))
    insole = DiyInsole(bus, "L", sleep=no_sleep)
    insole.init()
    insole.calibrate_zero(n=2)
    sample = insole.read()
    assert np.all(sample.pressure == 0) and sample.force == 0 and np.all(sample.cop == 0)
    with pytest.raises(BridgeError, match="moved"):
        insole.calibrate_gyro(n=30)
    with pytest.raises(BridgeError, match="not above its unloaded"):
        insole.calibrate_cell(4, 5.0, n=1)
    bad = tmp_path / "cal.json"
    bad.write_text('{"cell_offset_v": [1, 2]}')
    with pytest.raises(BridgeError, match="cal.json"):
        Calibration.load(bad)


def test_calibration_round_trips_through_json(tmp_path) -> None:
    cal = Calibration(np.linspace(0, 1, 16, dtype=np.float32), np.linspace(5, 6, 16, dtype=np.float32),
                      np.array([0.5, -0.25, 1.0], np.float32))
    cal.save(tmp_path / "cal.json")
    back = Calibration.load(tmp_path / "cal.json")
    assert np.array_equal(back.cell_offset_v, cal.cell_offset_v)
    assert np.array_equal(back.cell_scale, cal.cell_scale)
    assert np.array_equal(back.gyro_bias_dps, cal.gyro_bias_dps)


def test_diy_insole_with_lsm6ds3_streams_at_a_fixed_rate() -> None:
    bus, adcs, imu = diy_bus("lsm6ds3")
    imu.acc_g = np.array([0.0, 1.0, 0.0])
    insole = DiyInsole(bus, "R", imu="lsm6ds3", sleep=time.sleep)
    insole.init()
    t0 = time.monotonic()
    samples = list(insole.stream(rate_hz=50, count=10))
    elapsed = time.monotonic() - t0
    assert len(samples) == 10 and elapsed >= 9 / 50 * 0.9
    assert samples[-1].acc == pytest.approx([0.0, 1.0, 0.0], abs=1e-3)


def test_diy_insole_missing_chip_is_named() -> None:
    bus, adcs, _ = diy_bus()
    del bus.devices[0x4A]
    with pytest.raises(BridgeError, match="0x4a did not answer"):
        DiyInsole(bus, "L", sleep=no_sleep).init()
