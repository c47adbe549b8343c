"""Moticon OpenGo text exports -> `Recording` (device-rate table, samples, 30 Hz frames).

An export is UTF-8 text: `# Key: value` header lines, then a `# time` line naming the
tab-separated columns, then one row per device tick (100 Hz for OpenGo, derived here from the
time column). A side with no sample at a tick has empty cells. Columns are found by name (the
part before the `[unit]`, case and spacing ignored), so column order and extra columns (step
events, CoP velocity, ...) do not matter; extra columns land in `Recording.extra`.

Rows and samples. `raw` holds every kept row; `valid[:, side]` says whether the side really had
a sample there. The fill policy only decides what `raw` shows for the other rows: "duplicate"
holds the side's last real sample (its first one before it has any), "keep" leaves NaN, "drop"
removes every row where either side is missing. `samples()`, `frames()` and `world_frames()` use
real samples only, so a live stream of the same samples yields the same frames (`resample`).
The device sequence number of a row is its tick index on the time column,
round((t - t_first) * rate), so a tick absent from the export counts as a lost sample.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from .errors import BridgeError
from .imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN, samples_to_world
from .resample import SEQ_MODULO, Resampled, SideSeries, resample_samples, resample_series
from .samples import ACC, COP, FEATURES, FEATURES_PER_SIDE, FORCE, GYRO, PRESSURE, SIDES, Sample, side_offset

FILL_POLICIES = ("duplicate", "drop", "keep")
_SIDE_WORDS = {"L": "left", "R": "right"}

# Per side, in feature order: (name without side and unit, accepted units after normalising).
_PRESSURE_UNITS = ("n/cm²", "n/cm2", "n/cm^2")
_SIDE_COLUMNS: List[Tuple[str, Tuple[str, ...]]] = (
    [(f"pressure {i}", _PRESSURE_UNITS) for i in range(1, 17)]
    + [(f"acceleration {a}", ("g",)) for a in "xyz"]
    + [(f"angular {a}", ("dps", "deg/s", "°/s")) for a in "xyz"]
    + [("total force", ("n",))]
    + [(f"center of pressure {a}", ()) for a in "xy"]  # unit is a range label, not checked
)
assert len(_SIDE_COLUMNS) == FEATURES_PER_SIDE


@dataclass
class Recording:
    """One OpenGo export: device-rate rows of both insoles, plus what the header said."""

    meta: Dict[str, str]  # header lines "# Key: value"
    rate_hz: float  # device rate, from the time column
    t_s: np.ndarray  # [N] float64, seconds, as exported
    raw: np.ndarray  # [N, 50] float32, frame layout, acceleration in the IMU frame
    valid: np.ndarray  # [N, 2] bool, (left, right): a real sample in that row
    extra: Dict[str, np.ndarray] = field(default_factory=dict)  # header name -> [N] float64, NaN = empty
    source: str = ""  # the file it came from

    @property
    def t_us(self) -> np.ndarray:
        """[N] int64 microseconds: the clock samples and frames use."""
        return np.round(self.t_s * 1e6).astype(np.int64)

    @property
    def sequence(self) -> np.ndarray:
        """[N] int64 device tick index of each row (not wrapped)."""
        if len(self.t_s) == 0:
            return np.zeros(0, np.int64)
        return np.round((self.t_s - self.t_s[0]) * self.rate_hz).astype(np.int64)

    def samples(self) -> Iterator[Sample]:
        """Real samples in time order, left before right at equal times (what a device would send)."""
        t_us, seq = self.t_us, self.sequence % SEQ_MODULO
        for i in range(len(self.t_s)):
            for col, side in enumerate(SIDES):
                if not self.valid[i, col]:
                    continue
                off = side_offset(side)
                values = self.raw[i, off:off + FEATURES_PER_SIDE]  # [25]
                yield Sample(side=side, seq=int(seq[i]), t_us=int(t_us[i]),
                             pressure=values[PRESSURE].copy(), acc=values[ACC].copy(),
                             gyro=values[GYRO].copy(), force=float(values[FORCE]), cop=values[COP].copy())

    def side_series(self, side: str) -> SideSeries:
        """One side's real samples as arrays."""
        rows = self.valid[:, SIDES.index(side)]
        off = side_offset(side)
        return SideSeries(self.t_us[rows], self.sequence[rows] % SEQ_MODULO,
                          self.raw[rows, off:off + FEATURES_PER_SIDE].copy())

    def resampled(self, rate: float = 30.0, max_gap_s: float = 0.2) -> Resampled:
        """Frames, frame times, per-side flags and long gaps, acceleration in the IMU frame."""
        return resample_series(self.side_series("L"), self.side_series("R"), rate, max_gap_s)

    def frames(self, rate: float = 30.0, max_gap_s: float = 0.2,
               return_flags: bool = False) -> Union[np.ndarray, Tuple[np.ndarray, np.ndarray]]:
        """[F, 50] float32 raw-unit frames at `rate` Hz (and [F, 2] uint8 `Flag`s if asked)."""
        result = self.resampled(rate, max_gap_s)
        return (result.features, result.flags) if return_flags else result.features

    def frame_flags(self, rate: float = 30.0, max_gap_s: float = 0.2) -> np.ndarray:
        """[F, 2] uint8 `Flag` per frame and side (left, right)."""
        return self.resampled(rate, max_gap_s).flags

    def world_resampled(self, rate: float = 30.0, max_gap_s: float = 0.2, *, gain: float = DEFAULT_GAIN,
                        calibration_s: float = DEFAULT_CALIBRATION_S, **tuning: object) -> Resampled:
        """Like `resampled`, acceleration in the world frame, orientation tracked at the device rate
        (`imu_frame`; `tuning` = the other AttitudeConfig fields)."""
        world = samples_to_world(self.samples(), gain=gain, calibration_s=calibration_s, **tuning)
        return resample_samples(world, rate, max_gap_s)

    def world_frames(self, rate: float = 30.0, max_gap_s: float = 0.2, *, gain: float = DEFAULT_GAIN,
                     calibration_s: float = DEFAULT_CALIBRATION_S, return_flags: bool = False,
                     **tuning: object) -> Union[np.ndarray, Tuple[np.ndarray, np.ndarray]]:
        """[F, 50] frames for the model: world-frame, gravity-free acceleration (REFERENCE §1)."""
        result = self.world_resampled(rate, max_gap_s, gain=gain, calibration_s=calibration_s, **tuning)
        return (result.features, result.flags) if return_flags else result.features


# --- parsing ---

def column_key(header_name: str) -> str:
    """'left acceleration X[g]' -> 'left acceleration x' (unit dropped, case and spacing ignored)."""
    return " ".join(header_name.split("[", 1)[0].lower().split())


def column_unit(header_name: str) -> Optional[str]:
    """'left acceleration X[g]' -> 'g'; None without a [unit]."""
    match = re.search(r"\[(.*)\]\s*$", header_name)
    return "".join(match.group(1).lower().split()) if match else None


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as exc:
        reason = exc.strerror or exc
        raise BridgeError(f"{path}: cannot read the recording ({reason}): check the path") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # older exports; only the '²' of a unit differs
    return text.lstrip("\ufeff")


def _split_header(path: Path, lines: Sequence[str]) -> Tuple[Dict[str, str], List[str], int]:
    """(meta, column names, index of the column line) from the leading '#' lines."""
    meta: Dict[str, str] = {}
    for i, line in enumerate(lines):
        if not line.startswith("#"):
            break
        body = line[1:].strip()
        if re.match(r"time(\t|[,;]|$)", body.lower()):  # a comma or ';' here is reported as such
            return meta, [name.strip() for name in line[1:].split("\t")], i
        key, _, value = body.partition(":")
        if key.strip():
            meta[key.strip()] = value.strip()
    raise BridgeError(
        f"{path}: not a Moticon OpenGo export: no '# time' column line (a '#' line starting with 'time', "
        "then tab-separated column names) before the data: export the recording as text from OpenGo")


def _map_columns(path: Path, names: List[str], line_no: int) -> Tuple[np.ndarray, List[int]]:
    """Indices of the 50 frame features in the file's columns, and the indices of extra columns."""
    by_key: Dict[str, int] = {}
    for col, name in enumerate(names[1:], start=1):
        key = column_key(name)
        if key in by_key:
            raise BridgeError(f"{path}:{line_no}: column {name!r} appears twice in the '# time' line: "
                              "fix the export's header")
        by_key[key] = col
    feature_cols = np.empty(FEATURES, np.int64)
    missing: List[str] = []
    for side in SIDES:
        for j, (name, units) in enumerate(_SIDE_COLUMNS):
            key = f"{_SIDE_WORDS[side]} {name}"
            col = by_key.get(key)
            if col is None:
                missing.append(key)
                continue
            unit = column_unit(names[col])
            if units and unit is not None and unit not in units:
                raise BridgeError(f"{path}:{line_no}: column {names[col]!r} is in [{unit}], expected "
                                  f"[{units[0]}]: export with the default OpenGo units")
            feature_cols[side_offset(side) + j] = col
    if missing:
        hint = " (columns must be tab-separated)" if len(names) < 3 else ""
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        shown = ", ".join(repr(m) for m in missing[:3]) + more
        raise BridgeError(f"{path}:{line_no}: not a Moticon OpenGo export of both insoles: the '# time' line "
                          f"lacks {shown}{hint}")
    used = set(feature_cols.tolist()) | {0}
    return feature_cols, [c for c in range(1, len(names)) if c not in used]


def _parse_cell(text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return float(text.replace(",", "."))  # decimal comma; raises again if still not a number


def _parse_rows(path: Path, lines: Sequence[str], first: int,
                names: List[str]) -> Tuple[np.ndarray, List[int]]:
    """([N, columns] float64 table with NaN for empty cells, 1-based line number of each row)."""
    n_cols = len(names)
    rows: List[List[float]] = []
    line_numbers: List[int] = []
    for line_index in range(first, len(lines)):
        line = lines[line_index]
        if not line.strip() or line.startswith("#"):
            continue
        cells = line.split("\t")
        if len(cells) > n_cols:
            if any(c.strip() for c in cells[n_cols:]):
                raise BridgeError(f"{path}:{line_index + 1}: {len(cells)} cells but the '# time' line names "
                                  f"{n_cols} columns: the file is damaged or not one export")
            cells = cells[:n_cols]
        cells += [""] * (n_cols - len(cells))
        try:
            rows.append([_parse_cell(c) for c in cells])
        except ValueError:
            bad = next(j for j, c in enumerate(cells) if not _is_number(c))
            raise BridgeError(f"{path}:{line_index + 1}: column {names[bad]!r}: {cells[bad].strip()!r} is "
                              "not a number: the file is damaged or not an OpenGo export") from None
        if math.isnan(rows[-1][0]):
            raise BridgeError(f"{path}:{line_index + 1}: the time cell is empty: every OpenGo row has a time")
        line_numbers.append(line_index + 1)
    if not rows:
        raise BridgeError(f"{path}: no data rows after the '# time' line: the recording is empty")
    return np.asarray(rows, np.float64), line_numbers


def _is_number(text: str) -> bool:
    try:
        _parse_cell(text)
        return True
    except ValueError:
        return False


def _check_time(path: Path, t: np.ndarray, line_numbers: List[int]) -> float:
    """Device rate from the time column; times must increase."""
    steps = np.diff(t)
    if np.any(steps <= 0):
        row = int(np.nonzero(steps <= 0)[0][0]) + 1
        raise BridgeError(f"{path}:{line_numbers[row]}: time {t[row]:g} does not increase from "
                          f"{t[row - 1]:g} on the row before: the rows are out of order or repeated")
    if len(t) < 2:
        raise BridgeError(f"{path}: only one data row: too short to derive the sample rate")
    rate = 1.0 / float(np.median(steps))
    return float(round(rate)) if abs(rate - round(rate)) < 1e-6 * rate else rate


def _fill(raw: np.ndarray, valid: np.ndarray, fill: str) -> np.ndarray:
    """What `raw` shows for rows where a side has no sample (see the module docstring)."""
    out = raw.copy()
    for col, side in enumerate(SIDES):
        block = slice(side_offset(side), side_offset(side) + FEATURES_PER_SIDE)
        rows = valid[:, col]
        out[~rows, block] = np.nan
        if fill != "duplicate" or not rows.any() or rows.all():
            continue
        # index of the last real row at or before each row; before the first one, the first one
        last = np.maximum.accumulate(np.where(rows, np.arange(len(rows)), -1))
        last[last < 0] = int(np.argmax(rows))
        out[:, block] = out[last, block]
    return out


def _select_rows(valid: np.ndarray, fill: str, trim: bool, path: Path) -> np.ndarray:
    """Boolean mask of the rows to keep."""
    both = valid.all(axis=1)
    keep = np.ones(len(valid), bool)
    if trim:
        if not both.any():
            raise BridgeError(f"{path}: no row has samples of both insoles, so trimming leaves nothing: "
                              "pass trim=False to read it anyway")
        rows = np.nonzero(both)[0]
        span = np.zeros_like(keep)
        span[rows[0]:rows[-1] + 1] = True
        keep &= span
    if fill == "drop":
        keep &= both
    return keep


def read_opengo(path: Union[str, Path], fill: str = "duplicate", trim: bool = True) -> Recording:
    """Read a Moticon OpenGo text export (module docstring); `fill` in FILL_POLICIES."""
    if fill not in FILL_POLICIES:
        raise BridgeError(f"fill policy {fill!r} is not one of {', '.join(FILL_POLICIES)}")
    path = Path(path)
    lines = _read_text(path).splitlines()
    meta, names, header_index = _split_header(path, lines)
    feature_cols, extra_cols = _map_columns(path, names, header_index + 1)
    table, line_numbers = _parse_rows(path, lines, header_index + 1, names)  # [N, columns]
    rate = _check_time(path, table[:, 0], line_numbers)
    raw_all = table[:, feature_cols].astype(np.float32)  # [N, 50]
    valid_all = np.stack([np.all(np.isfinite(raw_all[:, side_offset(s):side_offset(s) + FEATURES_PER_SIDE]),
                                 axis=1) for s in SIDES], axis=1)  # [N, 2]
    keep = _select_rows(valid_all, fill, trim, path)
    if keep.sum() < 2:
        raise BridgeError(f"{path}: fewer than two usable rows (fill={fill!r}, trim={trim}): nothing to read")
    t_s = table[keep, 0]
    valid = valid_all[keep]
    raw = _fill(raw_all[keep], valid, fill)
    extra = {names[c]: table[keep, c].copy() for c in extra_cols}
    return Recording(meta=meta, rate_hz=rate, t_s=t_s, raw=raw, valid=valid, extra=extra, source=str(path))
