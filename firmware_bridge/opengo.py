"""Moticon OpenGo text exports -> `Recording` (device-rate table, samples, 30 Hz frames).

An export is UTF-8 text: `# Key: value` header lines (kept in `Recording.meta`: Start time,
Duration, Sensor insoles, Size, Name, Notes, ...), then a `# time` line naming the tab-separated
columns, then one row per device tick (10..100 Hz, derived here from the time column). A side
with no sample at a tick has empty cells. Columns are found by name (the part before the
`[unit]`, case and spacing ignored), so column order does not matter and columns this reader
does not use may hold anything (text, empty cells): numeric ones (step counts, CoP velocity,
...) land in `Recording.extra` (NaN where a cell is empty or not a number); the event columns
the OpenGo software writes when a user marks events (`Left Events label[]`, `Left Events[]`,
the same for the right) become `Recording.events`, a list of (time, side, label, value).

Streaming. `read_opengo` reads the file once in blocks of rows (memory independent of the file's
length: one block of text and its parsed rows at a time) to check every row and find the rate,
the rows to keep and the events. The returned Recording reads the rows again from the file when
they are used: `samples()` and `blocks()` stream them block by block; `t_s`, `raw`, `valid` and
`extra` load the whole table on first use (about 220 bytes per row) and keep it.

Rows and samples. `raw` holds every kept row; `valid[:, side]` says whether the side really had
a sample there. The fill policy only decides what `raw` shows for the other rows: "duplicate"
holds the side's last real sample (its first one before it has any), "keep" leaves NaN, "drop"
removes every row where either side is missing. `trim` (default) drops the rows before the
first and after the last row with both sides (an insole switched on later, or off earlier).
`samples()`, `frames()` and `world_frames()` use real samples only, so a live stream of the same
samples yields the same frames (`resample`). The device sequence number of a row is its tick
index on the time column, round((t - t_first) * rate), so a tick absent from the export counts
as a lost sample.
"""
from __future__ import annotations

import io
import math
import os
import re
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Tuple, Union

import numpy as np

from .errors import BridgeError
from .features import ACC, COP, FEATURES, FEATURES_PER_SIDE, FORCE, GYRO, PRESSURE, SIDES, side_offset
from .imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN, samples_to_world
from .resample import SEQ_MODULO, Resampled, SideSeries, resample_samples, resample_series
from .samples import Sample

FILL_POLICIES = ("duplicate", "drop", "keep")
_SIDE_WORDS = {"L": "left", "R": "right"}
BLOCK_BYTES = 4 << 20  # text parsed at a time
MAX_LINE_BYTES = 1 << 20  # no export line comes near this; a longer one is not an export
MAX_HEADER_LINES = 10_000
MAX_EVENTS = 10_000  # marked events kept (a user marks a few; an export marking every row is cut here)
# |time| in seconds: any clock in microseconds fits int64 below this (127 000 years), twice over
MAX_TIME_S = 4e12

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
_EVENT_KEY = re.compile(r"^(?:(left|right) )?events?( label)?$")


class Event(NamedTuple):
    """A marked event of an export: time (s, the file's clock), side ("L", "R" or "" when the
    column names none), label (text, "" when the file has no label column) and value (a number,
    NaN when empty, or the cell's text when it is not a number)."""

    t_s: float
    side: str
    label: str
    value: Union[float, str]


class RowBlock(NamedTuple):
    """Consecutive kept rows of a recording (`Recording.blocks`)."""

    t_s: np.ndarray  # [n] float64
    raw: np.ndarray  # [n, 50] float32, filled by the recording's policy
    valid: np.ndarray  # [n, 2] bool
    extra: Dict[str, np.ndarray]  # name -> [n] float64 (empty unless asked for)


@dataclass(frozen=True)
class _Layout:
    """Where things are in one export."""

    names: List[str]  # every column of the '# time' line
    used: List[int]  # time column, then the 50 feature columns in frame order
    extra: List[int]  # numeric columns this reader does not use
    events: Dict[str, Tuple[Optional[int], Optional[int]]]  # side -> (label column, value column)
    data_offset: int  # byte offset of the first line after the '# time' line
    first_line: int  # its 1-based line number


@dataclass
class _Backing:
    """What a file-backed Recording needs to read its rows again."""

    path: Path
    layout: _Layout
    end: Optional[int]  # byte offset where reading stops (None: end of file)
    first: int  # first kept row (index among the data rows)
    last: int  # last kept row
    count: int  # rows kept
    fill: str
    t_first: float  # time of the first kept row
    t_last: float  # time of the last kept row
    first_real: List[Optional[np.ndarray]]  # per side, its first real sample's 25 features
    stamp: Tuple[int, int]  # (size, mtime_ns) when read: a changed file is refused


class Recording:
    """One OpenGo export: device-rate rows of both insoles, plus what the header said.

    Built in memory (`Recording(meta, rate_hz, t_s, raw, valid)`) or by `read_opengo`, which
    leaves the rows in the file until they are used (module docstring).
    """

    def __init__(self, meta: Dict[str, str], rate_hz: float, t_s: Optional[np.ndarray] = None,
                 raw: Optional[np.ndarray] = None, valid: Optional[np.ndarray] = None,
                 extra: Optional[Dict[str, np.ndarray]] = None, source: str = "",
                 events: Optional[List[Event]] = None, *, backing: Optional[_Backing] = None) -> None:
        if backing is None and (t_s is None or raw is None or valid is None):
            raise BridgeError("Recording: give t_s, raw and valid (or read a file with read_opengo)")
        self.meta = meta  # header lines "# Key: value"
        self.rate_hz = float(rate_hz)  # device rate, from the time column
        self.source = source  # the file it came from
        self.events: List[Event] = list(events or [])
        self.events_omitted = 0  # marked events past MAX_EVENTS, counted only
        self._backing = backing
        self._t_s = t_s  # [N] float64, seconds, as exported
        self._raw = raw  # [N, 50] float32, frame layout, acceleration in the IMU frame
        self._valid = valid  # [N, 2] bool, (left, right): a real sample in that row
        self._extra = extra if extra is not None or backing is not None else {}

    # ---- the table (loaded on first use for a file-backed recording) ----

    def __len__(self) -> int:
        return len(self._t_s) if self._t_s is not None else self._backing.count  # type: ignore[union-attr]

    @property
    def t_s(self) -> np.ndarray:
        self._load()
        return self._t_s  # type: ignore[return-value]

    @property
    def raw(self) -> np.ndarray:
        self._load()
        return self._raw  # type: ignore[return-value]

    @property
    def valid(self) -> np.ndarray:
        self._load()
        return self._valid  # type: ignore[return-value]

    @property
    def extra(self) -> Dict[str, np.ndarray]:
        """Numeric columns this reader does not use: header name -> [N] float64, NaN = empty."""
        if self._extra is None:
            parts = list(self.blocks(extra=True))
            names = [self._backing.layout.names[c] for c in self._backing.layout.extra]  # type: ignore[union-attr]
            self._extra = {n: np.concatenate([p.extra[n] for p in parts]) if parts else np.zeros(0)
                           for n in names}
        return self._extra

    def _load(self) -> None:
        if self._t_s is not None:
            return
        parts = list(self.blocks())
        self._t_s = np.concatenate([p.t_s for p in parts])
        self._raw = np.concatenate([p.raw for p in parts])
        self._valid = np.concatenate([p.valid for p in parts])

    @property
    def t_first(self) -> float:
        """Time of the first row (s)."""
        return float(self._t_s[0]) if self._t_s is not None else self._backing.t_first  # type: ignore

    @property
    def t_last(self) -> float:
        """Time of the last row (s)."""
        return float(self._t_s[-1]) if self._t_s is not None else self._backing.t_last  # type: ignore

    def blocks(self, extra: bool = False) -> Iterator[RowBlock]:
        """The kept rows in time order, a block at a time (from the file unless already loaded)."""
        if self._t_s is not None and (not extra or self._extra is not None):
            yield RowBlock(self._t_s, self._raw, self._valid, dict(self._extra or {}))  # type: ignore[arg-type]
            return
        assert self._backing is not None
        yield from _kept_blocks(self._backing, extra)

    @property
    def t_us(self) -> np.ndarray:
        """[N] int64 microseconds: the clock samples and frames use."""
        return np.round(self.t_s * 1e6).astype(np.int64)

    @property
    def sequence(self) -> np.ndarray:
        """[N] int64 device tick index of each row (not wrapped)."""
        if len(self) == 0:
            return np.zeros(0, np.int64)
        return np.round((self.t_s - self.t_first) * self.rate_hz).astype(np.int64)

    def samples(self) -> Iterator[Sample]:
        """Real samples in time order, left before right at equal times (what a device would send)."""
        if len(self) == 0:
            return
        t0 = self.t_first
        for block in self.blocks():
            t_us = np.round(block.t_s * 1e6).astype(np.int64).tolist()
            seq = (np.round((block.t_s - t0) * self.rate_hz).astype(np.int64) % SEQ_MODULO).tolist()
            valid = block.valid.tolist()
            raw = block.raw
            for i in range(len(t_us)):
                for col, side in enumerate(SIDES):
                    if not valid[i][col]:
                        continue
                    off = side_offset(side)
                    values = raw[i, off:off + FEATURES_PER_SIDE]  # [25]
                    yield Sample(side=side, seq=seq[i], t_us=t_us[i],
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
        """[F, 50] frames for the model: world-frame, gravity-free acceleration (docs/authors-model.md §1)."""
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


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        # older exports are latin-1 (only the '²' of a unit differs); decide line by line
        return "\n".join(_decode_line(line) for line in data.split(b"\n"))


def _decode_line(line: bytes) -> str:
    try:
        return line.decode("utf-8")
    except UnicodeDecodeError:
        return line.decode("latin-1")


def _open(path: Path):  # type: ignore[no-untyped-def]
    try:
        if path.exists() and not path.is_file():
            raise BridgeError(f"{path}: not a regular file (a folder, FIFO or device): give an OpenGo text export")
        return open(path, "rb")
    except OSError as exc:
        reason = exc.strerror or exc
        raise BridgeError(f"{path}: cannot read the recording ({reason}): check the path") from None


def _read_header(path: Path, f: io.BufferedReader) -> Tuple[Dict[str, str], List[str], int, int]:
    """(meta, column names, byte offset after the '# time' line, its line number) from the leading '#' lines."""
    meta: Dict[str, str] = {}
    for number in range(1, MAX_HEADER_LINES + 1):
        data = f.readline(MAX_LINE_BYTES + 1)
        if len(data) > MAX_LINE_BYTES:
            raise BridgeError(f"{path}:{number}: line longer than {MAX_LINE_BYTES} bytes: not an OpenGo export")
        line = _decode_line(data).rstrip("\r\n")
        if number == 1:
            line = line.lstrip("\ufeff")
        if not line.startswith("#"):
            break
        body = line[1:].strip()
        if re.match(r"time(\t|[,;]|$)", body.lower()):  # a comma or ';' here is reported as such
            return meta, [name.strip() for name in line[1:].split("\t")], f.tell(), number
        key, _, value = body.partition(":")
        if key.strip():
            meta[key.strip()] = value.strip()
    raise BridgeError(
        f"{path}: not a Moticon OpenGo export: no '# time' column line (a '#' line starting with 'time', "
        "then tab-separated column names) before the data: export the recording as text from OpenGo")


def _map_columns(path: Path, names: List[str], line_no: int) -> Tuple[List[int], List[int], Dict[str, Tuple]]:
    """(time + 50 feature columns, extra numeric columns, event columns per side) of the file's columns."""
    by_key: Dict[str, int] = {}
    for col, name in enumerate(names[1:], start=1):
        key = column_key(name)
        if key in by_key:
            raise BridgeError(f"{path}:{line_no}: column {name!r} appears twice in the '# time' line: "
                              "fix the export's header")
        by_key[key] = col
    feature_cols = [0] * FEATURES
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
        shown = ", ".join(repr(m) for m in missing[:4])
        more = f" and {len(missing) - 4} more of the 50" if len(missing) > 4 else ""
        raise BridgeError(f"{path}:{line_no}: not a Moticon OpenGo export of both insoles: the '# time' line "
                          f"lacks {shown}{more}{hint}")
    events: Dict[str, List[Optional[int]]] = {}
    used = set(feature_cols) | {0}
    for key, col in by_key.items():
        match = _EVENT_KEY.match(key)
        if match and col not in used:
            side = {"left": "L", "right": "R"}.get(match.group(1) or "", "")
            events.setdefault(side, [None, None])[0 if match.group(2) else 1] = col
            used.add(col)
    extra = [c for c in range(1, len(names)) if c not in used]
    return [0] + feature_cols, extra, {s: (c[0], c[1]) for s, c in events.items()}


def _parse_cell(text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return float(text.replace(",", "."))  # decimal comma; raises again if still not a number


def _lenient(text: str) -> float:
    try:
        return _parse_cell(text)
    except ValueError:
        return math.nan


class _Chunk(NamedTuple):
    numbers: List[int]  # 1-based line number of each row
    table: np.ndarray  # [n, 51] float64: time, then the 50 features in frame order (NaN = empty)
    extra: Optional[np.ndarray]  # [n, extras] float64 when asked for
    events: List[Event]


def _data_blocks(path: Path, f: io.BufferedReader, first_line: int,
                 end: Optional[int]) -> Iterator[Tuple[bytes, int]]:
    """Blocks of whole data lines (bytes, the last newline cut) with the line number of the first."""
    tail = b""
    number = first_line + 1  # of the first line in the next block
    remaining = None if end is None else end - f.tell()
    while True:
        size = BLOCK_BYTES if remaining is None else min(BLOCK_BYTES, remaining)
        block = f.read(size) if size > 0 else b""
        if remaining is not None:
            remaining -= len(block)
        if block:
            data = tail + block
            cut = data.rfind(b"\n")
            if cut < 0:
                if len(data) > MAX_LINE_BYTES:
                    raise BridgeError(f"{path}:{number}: line longer than {MAX_LINE_BYTES} bytes: the file is "
                                      "damaged or not an OpenGo export")
                tail = data
                continue
            tail, data = data[cut + 1:], data[:cut]
        elif tail:
            data, tail = tail, b""
        else:
            return
        yield data, number
        number += data.count(b"\n") + 1


def _split_lines(data: bytes, number: int) -> Tuple[List[str], List[int]]:
    """The data lines of a block as text (without '#' and blank lines) and their line numbers."""
    lines = _decode(data).replace("\r", "").split("\n")
    kept = [(i, line) for i, line in enumerate(lines) if line and line[0] != "#" and not line.isspace()]
    return [line for _, line in kept], [number + i for i, _ in kept]


def _plain_rows(data: bytes, layout: _Layout) -> Optional[np.ndarray]:
    """The used columns of a block of plain rows (no comment, blank or short lines) at C speed,
    straight from the bytes; None when the block needs a closer look."""
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n")  # Windows line ends (the OpenGo software's)
        data = data[:-1] if data.endswith(b"\r") else data  # the block's last line (its newline is cut)
    if not data or b"\r" in data or data[:1] == b"#" or b"\n#" in data or b"\n\n" in data:
        return None
    if not _cells_fit(data.count(b"\t"), data.count(b"\n") + 1, layout,
                      lambda: max(line.count(b"\t") for line in data.split(b"\n"))):
        return None
    return _load_numbers(data, layout)


def _cells_fit(tabs: int, lines: int, layout: _Layout, most_tabs: Callable[[], int]) -> bool:
    """No row has more cells than the '# time' line names (rows with fewer, their trailing cells
    left out, are fine as long as the used columns are there: loadtxt checks that)."""
    full = lines * (len(layout.names) - 1)
    return tabs == full or (tabs < full and most_tabs() <= len(layout.names) - 1)


def _load_numbers(data: bytes, layout: _Layout) -> Optional[np.ndarray]:
    # empty cells -> 'nan' (twice: adjacent empties overlap), also at the start and end of lines
    data = data.replace(b"\t\t", b"\tnan\t").replace(b"\t\t", b"\tnan\t")
    data = data.replace(b"\t\n", b"\tnan\n").replace(b"\n\t", b"\nnan\t")
    if data.endswith(b"\t"):
        data += b"nan"
    if data.startswith(b"\t"):
        data = b"nan" + data
    try:
        return np.loadtxt(io.BytesIO(data), delimiter="\t", usecols=layout.used, comments=None, ndmin=2,
                          dtype=np.float64, encoding="latin-1")
    except ValueError:
        return None


def _parse_fast(lines: List[str], layout: _Layout) -> Optional[np.ndarray]:
    """Like `_plain_rows` for lines already split out of a block (comment or blank lines removed)."""
    counts = [line.count("\t") for line in lines]
    if not _cells_fit(sum(counts), len(lines), layout, lambda: max(counts)):
        return None
    return _load_numbers("\n".join(lines).encode("utf-8"), layout)


def _cells(path: Path, line: str, number: int, n_cols: int) -> List[str]:
    cells = line.split("\t")
    if len(cells) > n_cols:
        if any(c.strip() for c in cells[n_cols:]):
            raise BridgeError(f"{path}:{number}: {len(cells)} cells but the '# time' line names "
                              f"{n_cols} columns: the file is damaged or not one export")
        del cells[n_cols:]
    elif len(cells) < n_cols:
        cells += [""] * (n_cols - len(cells))
    return cells


def _parse_slow(path: Path, lines: List[str], numbers: List[int], layout: _Layout) -> np.ndarray:
    n_cols = len(layout.names)
    out = np.empty((len(lines), len(layout.used)), np.float64)
    for r, (line, number) in enumerate(zip(lines, numbers)):
        cells = _cells(path, line, number, n_cols)
        for j, c in enumerate(layout.used):
            try:
                out[r, j] = _parse_cell(cells[c])
            except ValueError:
                raise BridgeError(f"{path}:{number}: column {layout.names[c]!r}: {cells[c].strip()!r} is "
                                  "not a number: the file is damaged or not an OpenGo export") from None
    return out


def _parse_chunk(path: Path, data: bytes, number: int, layout: _Layout, want_extra: bool) -> Optional[_Chunk]:
    """The rows of one block (None when it holds none)."""
    table = _plain_rows(data, layout)
    split: Optional[Tuple[List[str], List[int]]] = None
    if table is None or want_extra or layout.events:
        split = _split_lines(data, number)
    if table is None:
        assert split is not None
        lines, numbers = split
        if not lines:
            return None
        table = _parse_fast(lines, layout)
        if table is None:
            table = _parse_slow(path, lines, numbers, layout)
    else:
        numbers = list(range(number, number + len(table)))
    empty_time = np.isnan(table[:, 0])
    if empty_time.any():
        raise BridgeError(f"{path}:{numbers[int(np.argmax(empty_time))]}: the time cell is empty: "
                          "every OpenGo row has a time")
    extra = None
    events: List[Event] = []
    if split is not None and (want_extra or layout.events):
        n_cols = len(layout.names)
        rows = [_cells(path, line, line_no, n_cols) for line, line_no in zip(*split)]
        if want_extra:
            extra = np.array([[_lenient(cells[c]) for c in layout.extra] for cells in rows],
                             np.float64).reshape(len(rows), len(layout.extra))
        for side, (label_col, value_col) in layout.events.items():
            cols = [c for c in (label_col, value_col) if c is not None]
            get: Callable = itemgetter(*cols) if len(cols) > 1 else (lambda cells, c=cols[0]: (cells[c],))
            for r, cells in enumerate(rows):
                texts = [t.strip() for t in get(cells)]
                if any(texts):
                    label = texts[0] if label_col is not None else ""
                    value_text = texts[-1] if value_col is not None else ""
                    try:
                        value: Union[float, str] = _parse_cell(value_text)
                    except ValueError:
                        value = value_text
                    events.append(Event(float(table[r, 0]), side, label, value))
        events.sort(key=lambda e: e.t_s)
    return _Chunk(numbers, table, extra, events)


def _chunks(path: Path, layout: _Layout, end: Optional[int], want_extra: bool,
            stamp: Optional[Tuple[int, int]] = None) -> Iterator[_Chunk]:
    with _open(path) as f:
        if stamp is not None and not _unchanged(_stamp(f), stamp, end):
            raise BridgeError(f"{path}: the file changed after it was read: read it again")
        f.seek(layout.data_offset)
        for data, number in _data_blocks(path, f, layout.first_line, end):
            chunk = _parse_chunk(path, data, number, layout, want_extra)
            if chunk is not None:
                yield chunk


def _unchanged(now: Tuple[int, int], then: Tuple[int, int], end: Optional[int]) -> bool:
    """The bytes read are still there: the same file, or (reading up to `end`) one that only grew."""
    return now == then if end is None else now[0] >= end and then[0] >= end


def _stamp(f: io.BufferedReader) -> Tuple[int, int]:
    st = os.fstat(f.fileno())
    return st.st_size, st.st_mtime_ns


def _side_valid(features: np.ndarray) -> np.ndarray:
    """[n, 2] bool: all 25 features of the side are finite (float32)."""
    return np.stack([np.isfinite(features[:, side_offset(s):side_offset(s) + FEATURES_PER_SIDE]).all(axis=1)
                     for s in SIDES], axis=1)


def _fill_block(raw: np.ndarray, valid: np.ndarray, fill: str, carry: List[Optional[np.ndarray]]) -> None:
    """What `raw` shows where a side has no sample (module docstring), in place; `carry` holds
    each side's last real features from the blocks before (updated)."""
    for col, side in enumerate(SIDES):
        block = slice(side_offset(side), side_offset(side) + FEATURES_PER_SIDE)
        rows = valid[:, col]
        if rows.all():
            carry[col] = raw[-1, block].copy()
            continue
        raw[~rows, block] = np.nan
        if fill != "duplicate":
            continue
        last = np.maximum.accumulate(np.where(rows, np.arange(len(rows)), -1))
        held = raw[np.maximum(last, 0), block]
        if carry[col] is not None:
            held[last < 0] = carry[col]
        else:
            held[last < 0] = np.nan
        raw[:, block] = held
        if rows.any():
            carry[col] = raw[int(np.nonzero(rows)[0][-1]), block].copy()


def _kept_blocks(backing: _Backing, want_extra: bool) -> Iterator[RowBlock]:
    carry = [None if v is None else v.copy() for v in backing.first_real]
    extra_names = [backing.layout.names[c] for c in backing.layout.extra]
    base = 0
    for chunk in _chunks(backing.path, backing.layout, backing.end, want_extra, backing.stamp):
        n = len(chunk.table)
        lo, hi = max(backing.first - base, 0), min(backing.last - base + 1, n)
        base += n
        if lo >= hi:
            if base > backing.last:
                break
            continue
        table = chunk.table[lo:hi]
        with np.errstate(over="ignore"):  # a value beyond float32 becomes inf and so counts as missing
            raw = table[:, 1:].astype(np.float32)
        valid = _side_valid(raw)
        keep = slice(None) if backing.fill != "drop" else valid.all(axis=1)
        t_s, raw, valid = table[keep, 0], raw[keep], valid[keep]
        extra = {}
        if want_extra and chunk.extra is not None:
            extra = {name: chunk.extra[lo:hi][keep, j] for j, name in enumerate(extra_names)}
        if len(t_s):
            _fill_block(raw, valid, backing.fill, carry)
            yield RowBlock(t_s, raw, valid, extra)
        if base > backing.last:
            break


@dataclass
class _Scan:
    """What one pass over the rows finds."""

    rows: int = 0
    both: int = 0
    first_both: Optional[int] = None
    last_both: Optional[int] = None
    t_first_row: float = math.nan
    t_first_both: float = math.nan
    t_last_both: float = math.nan
    t_previous: Optional[float] = None
    steps_us: Dict[int, int] = field(default_factory=dict)  # time step (µs) -> count
    first_real: List[Optional[np.ndarray]] = field(default_factory=lambda: [None, None])
    events: List[Event] = field(default_factory=list)
    events_omitted: int = 0

    def add(self, path: Path, chunk: _Chunk) -> None:
        t = chunk.table[:, 0]
        odd = ~(np.abs(t) <= MAX_TIME_S)  # NaN too
        if odd.any():
            row = int(np.argmax(odd))
            raise BridgeError(f"{path}:{chunk.numbers[row]}: time {t[row]:g} is not a time in seconds (finite, "
                              f"under {MAX_TIME_S:g}): the file is damaged or not an OpenGo export")
        if self.t_previous is None:
            steps, first_row = np.diff(t), 1  # step k leads to row k + 1
        else:
            steps, first_row = np.diff(np.concatenate([[self.t_previous], t])), 0
        bad = steps <= 0
        if bad.any():
            row = int(np.argmax(bad)) + first_row
            before = t[row - 1] if row > 0 else self.t_previous
            raise BridgeError(f"{path}:{chunk.numbers[row]}: time {t[row]:g} does not increase from "
                              f"{before:g} on the row before: the rows are out of order or repeated")
        values, counts = np.unique(np.round(steps * 1e6).astype(np.int64), return_counts=True)
        for v, c in zip(values.tolist(), counts.tolist()):
            self.steps_us[v] = self.steps_us.get(v, 0) + c
        with np.errstate(over="ignore"):  # a value beyond float32 becomes inf and so counts as missing
            features = chunk.table[:, 1:].astype(np.float32)
        valid = _side_valid(features)
        both = valid.all(axis=1)
        if self.rows == 0:
            self.t_first_row = float(t[0])
        if both.any():
            rows = np.nonzero(both)[0]
            if self.first_both is None:
                self.first_both = self.rows + int(rows[0])
                self.t_first_both = float(t[rows[0]])
            self.last_both = self.rows + int(rows[-1])
            self.t_last_both = float(t[rows[-1]])
        for col, side in enumerate(SIDES):
            if self.first_real[col] is None and valid[:, col].any():
                off = side_offset(side)
                self.first_real[col] = features[int(np.argmax(valid[:, col])), off:off + FEATURES_PER_SIDE].copy()
        self.both += int(both.sum())
        self.rows += len(t)
        self.t_previous = float(t[-1])
        room = MAX_EVENTS - len(self.events)
        self.events += chunk.events[:max(room, 0)]
        self.events_omitted += max(0, len(chunk.events) - max(room, 0))

    def rate(self, path: Path) -> float:
        """Device rate: 1 / the median time step."""
        if self.rows == 0:
            raise BridgeError(f"{path}: no data rows after the '# time' line: the recording is empty")
        if self.rows < 2:
            raise BridgeError(f"{path}: only one data row: too short to derive the sample rate")
        total = sum(self.steps_us.values())
        ordered = sorted(self.steps_us.items())
        wanted = [(total - 1) // 2, total // 2]  # the middle one (two: their mean) of the sorted steps
        found: List[int] = []
        seen = 0
        for value, count in ordered:
            while wanted and wanted[0] < seen + count:
                found.append(value)
                wanted.pop(0)
            seen += count
        rate = 1e6 / (sum(found) / len(found))
        return float(round(rate)) if abs(rate - round(rate)) < 1e-6 * rate else rate


def read_opengo(path: Union[str, Path], fill: str = "duplicate", trim: bool = True,
                end_offset: Optional[int] = None) -> Recording:
    """Read a Moticon OpenGo text export (module docstring); `fill` in FILL_POLICIES.

    `end_offset`: read only the bytes before it (a file still being written: up to its last
    complete line)."""
    if fill not in FILL_POLICIES:
        raise BridgeError(f"fill policy {fill!r} is not one of {', '.join(FILL_POLICIES)}")
    path = Path(path)
    with _open(path) as f:
        stamp = _stamp(f)
        meta, names, data_offset, header_line = _read_header(path, f)
    used, extra, events = _map_columns(path, names, header_line)
    layout = _Layout(names, used, extra, events, data_offset, header_line)
    scan = _Scan()
    for chunk in _chunks(path, layout, end_offset, want_extra=False, stamp=stamp):
        scan.add(path, chunk)
    rate = scan.rate(path)
    if trim or fill == "drop":
        if scan.first_both is None or scan.last_both is None:
            raise BridgeError(f"{path}: no row has samples of both insoles, so trimming leaves nothing: "
                              "pass trim=False to read it anyway")
        t_first, t_last = scan.t_first_both, scan.t_last_both
    else:
        t_first, t_last = scan.t_first_row, float(scan.t_previous)  # type: ignore[arg-type]
    first, last = (scan.first_both, scan.last_both) if trim else (0, scan.rows - 1)
    count = scan.both if fill == "drop" else last - first + 1  # type: ignore[operator]
    if count < 2:
        raise BridgeError(f"{path}: fewer than two usable rows (fill={fill!r}, trim={trim}): nothing to read")
    backing = _Backing(path, layout, end_offset, int(first), int(last), int(count), fill,  # type: ignore[arg-type]
                       t_first, t_last, scan.first_real, stamp)
    recording = Recording(meta=meta, rate_hz=rate, source=str(path), events=scan.events, backing=backing,
                          extra=None)
    recording.events_omitted = scan.events_omitted
    return recording


def read_header(path: Union[str, Path]) -> Tuple[Dict[str, str], List[str]]:
    """(meta, column names) of an export, reading only its header."""
    path = Path(path)
    with _open(path) as f:
        meta, names, _, _ = _read_header(path, f)
    return meta, names


__all__ = ["Event", "FILL_POLICIES", "Recording", "RowBlock", "column_key", "column_unit", "read_header",
           "read_opengo"]
