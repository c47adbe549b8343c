"""A DIY insole on one I2C bus: 16 force-sensing cells on four ADS1115, one IMU -> `Sample`s.

Wiring assumed: cell k (0..15, the feature order of docs/authors-model.md §1: 0..7 heel/mid-foot, 8..15
fore-foot) on ADC `k // 4` (addresses 0x48..0x4B by default), input AIN`k % 4`, each cell in a
voltage divider whose output rises with load. The four ADCs convert in parallel, so a scan is
four conversion times (4.7 ms at 860 samples/s): fast enough for 100 Hz.

Calibration (`Calibration`, savable as JSON):
- cells: pressure = max(0, (v - offset_v) * scale) N/cm². `calibrate_zero` measures every
  cell's unloaded voltage (foot lifted); `calibrate_cell` fits one cell's scale under a known
  pressure (a weight on a puck: pressure = mass * 9.81 / puck area). A linear law per cell is an
  approximation of a force-sensing resistor that is good over the range it was fitted on.
- IMU: `calibrate_gyro` averages the angular rate at rest (the bias) and refuses to store it if
  the insole moved.
Force and centre of pressure follow the Moticon definitions, with cell areas and positions
fitted by least squares on the shared OpenGo recordings (force = sum of pressure x area, CoP =
pressure-weighted mean of the cell positions, as fractions of the insole's size).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, List, Optional, Sequence, Union

import numpy as np

from .errors import BridgeError
from .features import SIDES
from .i2c_ads1115 import ADS1115, CHANNELS, I2CBus
from .i2c_imu import LSM6DS3, MPU6050, ImuReading
from .samples import Sample

CELLS = 16
# cm², cells 1..16: force / pressure of the shared OpenGo exports (least squares, 0.3 N rms residual).
OPENGO_CELL_AREA_CM2 = np.array([12.37, 11.05, 13.36, 13.12, 13.13, 13.02, 17.98, 18.22,
                                 15.66, 12.42, 12.50, 12.68, 10.23, 10.13, 12.50, 6.47], np.float32)
# (x, y) fractions of the insole, x heel -0.5 -> toes +0.5: fitted the same way on the exported
# CoP (both sides agree to ~0.05, no mirroring between left and right in those exports).
OPENGO_CELL_XY = np.array([
    [-0.45, 0.11], [-0.37, -0.16], [-0.26, 0.08], [-0.25, -0.24], [-0.17, 0.05], [-0.10, -0.25],
    [-0.08, 0.26], [-0.12, -0.53], [0.29, 0.40], [0.22, 0.05], [0.23, -0.12], [0.21, -0.31],
    [0.12, -0.42], [0.36, 0.14], [0.51, -0.03], [0.32, -0.22]], np.float32)


@dataclass
class Calibration:
    """Per-insole constants: cell voltage -> N/cm², gyro bias."""

    # [16] V unloaded
    cell_offset_v: np.ndarray = field(default_factory=lambda: np.zeros(CELLS, np.float32))
    # [16] N/cm² per V above the offset
    cell_scale: np.ndarray = field(default_factory=lambda: np.full(CELLS, 10.0, np.float32))
    gyro_bias_dps: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))  # [3]

    def pressures(self, volts: np.ndarray) -> np.ndarray:
        """[16] V -> [16] N/cm² (never negative: an unloaded cell reads 0)."""
        return np.maximum(0.0, (volts - self.cell_offset_v) * self.cell_scale).astype(np.float32)

    def to_json(self) -> str:
        return json.dumps({"cell_offset_v": self.cell_offset_v.tolist(),
                           "cell_scale": self.cell_scale.tolist(),
                           "gyro_bias_dps": self.gyro_bias_dps.tolist()}, indent=1)

    def save(self, path: Union[str, Path]) -> None:
        Path(path).write_text(self.to_json() + "\n", encoding="utf-8")

    @staticmethod
    def load(path: Union[str, Path]) -> Calibration:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            cal = Calibration(np.asarray(data["cell_offset_v"], np.float32),
                              np.asarray(data["cell_scale"], np.float32),
                              np.asarray(data["gyro_bias_dps"], np.float32))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise BridgeError(f"{path}: not a DIY insole calibration file ({e}); "
                              "run the calibration again") from e
        shapes = (cal.cell_offset_v.shape, cal.cell_scale.shape, cal.gyro_bias_dps.shape)
        if shapes != ((CELLS,), (CELLS,), (3,)):
            raise BridgeError(f"{path}: calibration needs 16 cell offsets, 16 scales and 3 gyro biases")
        return cal


def _monotonic_us() -> int:
    return time.monotonic_ns() // 1000


def make_imu(bus: I2CBus, kind: str, address: Optional[int] = None) -> Union[MPU6050, LSM6DS3]:
    """An IMU driver by part name ("mpu6050" or "lsm6ds3")."""
    if kind == "mpu6050":
        return MPU6050(bus, address if address is not None else 0x68)
    if kind == "lsm6ds3":
        return LSM6DS3(bus, address if address is not None else 0x6A)
    raise BridgeError(f"DiyInsole: imu must be 'mpu6050' or 'lsm6ds3', got {kind!r}")


class DiyInsole:
    """One insole: `read()` scans the 16 cells and the IMU into a Sample (seq and t_us included)."""

    def __init__(
        self,
        bus: I2CBus,
        side: str,
        *,
        adc_addresses: Sequence[int] = (0x48, 0x49, 0x4A, 0x4B),
        imu: Union[str, MPU6050, LSM6DS3] = "mpu6050",
        imu_address: Optional[int] = None,
        full_scale_v: float = 4.096,
        data_rate: int = 860,
        calibration: Optional[Calibration] = None,
        cell_area_cm2: np.ndarray = OPENGO_CELL_AREA_CM2,
        cell_xy: np.ndarray = OPENGO_CELL_XY,
        clock_us: Callable[[], int] = _monotonic_us,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if side not in SIDES:
            raise BridgeError(f"DiyInsole: side must be 'L' or 'R', got {side!r}")
        if len(adc_addresses) * CHANNELS != CELLS:
            raise BridgeError(f"DiyInsole: 16 cells need 4 ADS1115 addresses, got {list(adc_addresses)}")
        self.side = side
        self.adcs = [ADS1115(bus, a, full_scale_v=full_scale_v, data_rate=data_rate, sleep=sleep)
                     for a in adc_addresses]
        self.imu = make_imu(bus, imu, imu_address) if isinstance(imu, str) else imu
        self.calibration = calibration or Calibration()
        self.cell_area_cm2 = np.asarray(cell_area_cm2, np.float32)  # [16]
        self.cell_xy = np.asarray(cell_xy, np.float32)  # [16, 2]
        self._clock_us = clock_us
        self._sleep = sleep
        self._seq = 0

    def init(self) -> None:
        """Check every chip answers as the part it should be, and configure the IMU."""
        for adc in self.adcs:
            adc.check()
        self.imu.init()

    # ---- raw readings ------------------------------------------------------------------------

    def read_cells_v(self) -> np.ndarray:
        """[16] volts, cell order; the four ADCs convert channel c at the same time."""
        volts = np.empty(CELLS, np.float32)
        for channel in range(CHANNELS):
            for adc in self.adcs:
                adc.start(channel)
            self._sleep(self.adcs[0].conversion_s)
            for chip, adc in enumerate(self.adcs):
                adc.wait(presleep=False)
                volts[chip * CHANNELS + channel] = adc.read_volts()
        return volts

    def read_imu(self) -> ImuReading:
        return self.imu.read()

    # ---- samples -----------------------------------------------------------------------------

    def read(self) -> Sample:
        """One calibrated sample; seq counts up (16-bit wrap), t_us is taken at the scan start."""
        t_us = int(self._clock_us())
        pressure = self.calibration.pressures(self.read_cells_v())  # [16] N/cm²
        motion = self.read_imu()
        force, cop = self.force_and_cop(pressure)
        sample = Sample(
            side=self.side,
            seq=self._seq,
            t_us=t_us,
            pressure=pressure,
            acc=motion.acc_g.astype(np.float32),
            gyro=(motion.gyro_dps - self.calibration.gyro_bias_dps).astype(np.float32),
            force=force,
            cop=cop,
        )
        self._seq = (self._seq + 1) & 0xFFFF
        return sample

    def force_and_cop(self, pressure: np.ndarray) -> tuple:
        """Total force (N) and centre of pressure ([2], 0 when nothing loads the insole)."""
        load = pressure * self.cell_area_cm2  # [16] N per cell
        force = float(load.sum())
        if force <= 0:
            return 0.0, np.zeros(2, np.float32)
        cop = (load[:, None] * self.cell_xy).sum(axis=0) / force  # [16, 2] -> [2]
        return force, cop.astype(np.float32)

    def stream(self, rate_hz: float = 100.0, count: Optional[int] = None) -> Iterator[Sample]:
        """Samples at `rate_hz` (on a fixed schedule, so a slow scan does not shift the rest)."""
        if not rate_hz > 0:
            raise BridgeError(f"DiyInsole.stream: rate_hz must be > 0, got {rate_hz!r}")
        period = 1.0 / rate_hz
        next_at = time.monotonic()
        n = 0
        while count is None or n < count:
            yield self.read()
            n += 1
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                self._sleep(delay)
            else:
                next_at = time.monotonic()  # fell behind: do not burst to catch up

    # ---- calibration -------------------------------------------------------------------------

    def calibrate_zero(self, n: int = 20) -> np.ndarray:
        """Store each cell's unloaded voltage (mean of `n` scans; lift the foot first)."""
        volts = np.mean([self.read_cells_v() for _ in range(n)], axis=0).astype(np.float32)
        self.calibration.cell_offset_v = volts
        return volts

    def calibrate_cell(self, cell: int, pressure_n_cm2: float, n: int = 10) -> float:
        """Fit cell `cell`'s scale from `n` scans under a known pressure (N/cm²)."""
        if cell not in range(CELLS):
            raise BridgeError(f"DiyInsole.calibrate_cell: cell must be 0..15, got {cell!r}")
        if not pressure_n_cm2 > 0:
            raise BridgeError(f"DiyInsole.calibrate_cell: pressure must be > 0 N/cm², got {pressure_n_cm2!r}")
        v = float(np.mean([self.read_cells_v()[cell] for _ in range(n)]))
        rise = v - float(self.calibration.cell_offset_v[cell])
        if rise <= 1e-3:
            unloaded = float(self.calibration.cell_offset_v[cell])
            raise BridgeError(f"DiyInsole.calibrate_cell: cell {cell} reads {v:.4f} V, not above its "
                              f"unloaded {unloaded:.4f} V; load it (or run calibrate_zero first)")
        scale = pressure_n_cm2 / rise
        self.calibration.cell_scale[cell] = scale
        return scale

    def calibrate_gyro(self, n: int = 100, max_std_dps: float = 0.5) -> np.ndarray:
        """Store the mean angular rate of `n` readings at rest as the gyro bias."""
        rates: List[np.ndarray] = [self.read_imu().gyro_dps for _ in range(n)]
        stack = np.stack(rates).astype(np.float64)  # [n, 3]
        spread = float(stack.std(axis=0).max())
        if spread > max_std_dps:
            raise BridgeError(f"DiyInsole.calibrate_gyro: the insole moved (rate spread {spread:.2f} deg/s > "
                              f"{max_std_dps}); keep it still and calibrate again")
        bias = stack.mean(axis=0).astype(np.float32)
        self.calibration.gyro_bias_dps = bias
        return bias
