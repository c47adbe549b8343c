"""The raw input of a live session (`s2m run --record FILE`): writing it and reading it back.

Format. A session recording is a Moticon OpenGo-style text export, so every tool that reads those
reads it: `s2m replay FILE`, `s2m simulate FILE` (replays it as a device), `read_opengo`, a
spreadsheet. UTF-8, tab separated:

    # s2m session: 1                       <- marks the file as a session recording (format version)
    # Recorded by: s2m run 0.1.0
    # Start time: 2025-01-31T10:22:31+01:00
    # Port: /dev/ttyACM0                   (and "Port right", "Clock", "Gain", "Model", "Steps", ...)
    # time<TAB>left pressure 1[N/cm²] ... right center of pressure Y[-0.5...+0.5]<TAB>left sequence ... right arrival
    12.340000<TAB>...25 left cells...<TAB>...25 right cells...<TAB>1234<TAB>1234<TAB>0<TAB>1
    ...
    # End: complete, 3369 samples

One row per sample time (seconds with 6 decimals = the samples' exact microseconds), rows in
increasing time; a side without a sample at that time has empty cells. Values are the samples as
the source delivered them (acceleration in the insole's IMU frame, g), printed with 9 significant
digits so every float32 reads back bit for bit. Four extra columns (OpenGo readers keep them as
extras): each side's device sequence number, and each sample's arrival index (0, 1, 2, ... in the
order the session received them). The recorder holds rows back for `reorder_s` (1 s) so that two
ports whose samples arrive slightly out of time order still give increasing rows.

Complete or partial. While recording, the file is `FILE.partial`; `close()` writes the `# End:`
line and renames it to FILE. A session that was killed leaves `FILE.partial` without the end
line: `read_session` reads it (dropping a cut last line) and says it is partial.

Frames. `firmware_bridge.frames.stream_frames` runs a recording's samples (`read_session`, in
their recorded arrival order) through the same streaming pipeline as the live session, so a
replay sees the live frames.
"""
from __future__ import annotations

import heapq
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, TextIO, Tuple, Union

import numpy as np

from firmware_bridge.errors import BridgeError
from firmware_bridge.features import FEATURES_PER_SIDE, SIDES, side_offset
from firmware_bridge.imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN
from firmware_bridge.opengo import Recording, read_opengo
from firmware_bridge.resample import MAX_CLOCK_GAP_S
from firmware_bridge.samples import Sample

from .atomic import PARTIAL_SUFFIX
from .errors import S2MError

FORMAT_KEY = "s2m session"
FORMAT_VERSION = 1
END_PREFIX = "# End:"
REORDER_S = 1.0

_SIDE_WORD = {"L": "left", "R": "right"}
_QUANTITIES = ([f"pressure {i}[N/cm²]" for i in range(1, 17)]
               + [f"acceleration {a}[g]" for a in "XYZ"]
               + [f"angular {a}[dps]" for a in "XYZ"]
               + ["total force[N]"]
               + [f"center of pressure {a}[-0.5...+0.5]" for a in "XY"])
FEATURE_COLUMNS: Tuple[str, ...] = tuple(f"{_SIDE_WORD[s]} {q}" for s in SIDES for q in _QUANTITIES)
SEQ_COLUMNS: Tuple[str, ...] = ("left sequence", "right sequence")
ARRIVAL_COLUMNS: Tuple[str, ...] = ("left arrival", "right arrival")
_CELLS = "\t".join(["%.9g"] * FEATURES_PER_SIDE)  # 9 significant digits: float32 round trip
_EMPTY_SIDE = "\t" * (FEATURES_PER_SIDE - 1)


def _time_text(t_us: int) -> str:
    """Exact microseconds as seconds: 12340000 -> '12.340000'."""
    sign = "-" if t_us < 0 else ""
    return f"{sign}{abs(t_us) // 1_000_000}.{abs(t_us) % 1_000_000:06d}"


def _side_cells(sample: Optional[Sample]) -> str:
    return _EMPTY_SIDE if sample is None else _CELLS % tuple(sample.features().tolist())


def format_row(t_us: int, left: Optional[Tuple[int, Sample]], right: Optional[Tuple[int, Sample]]) -> str:
    """One row; each side None or (arrival index, sample)."""
    sides = (left, right)
    seqs = "\t".join("" if e is None else str(int(e[1].seq)) for e in sides)
    arrivals = "\t".join("" if e is None else str(e[0]) for e in sides)
    cells = "\t".join(_side_cells(None if e is None else e[1]) for e in sides)
    return f"{_time_text(t_us)}\t{cells}\t{seqs}\t{arrivals}\n"


class SessionRecorder:
    """Writes the samples of a live session to `path` (as `path.partial` until close)."""

    def __init__(self, path: Union[str, Path], meta: Dict[str, str], reorder_s: float = REORDER_S,
                 report: Optional[Callable[[str], None]] = None) -> None:
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self.reorder_us = int(round(reorder_s * 1e6))
        self.samples = 0  # written or waiting to be
        self.refused = 0  # too late to keep the rows in time order, or a second sample of a side at one time
        self._rows: Dict[int, List[Optional[Tuple[int, Sample]]]] = {}
        self._times: List[int] = []  # heap of the pending rows' times
        self._newest_us: Optional[int] = None
        self._written_upto_us: Optional[int] = None
        self.failed: Optional[str] = None  # why writing stopped (a full disk): the session goes on without it
        self._report = report or (lambda line: print(line, file=sys.stderr, flush=True))
        try:
            self._file: Optional[TextIO] = open(self.partial, "w", encoding="utf-8", newline="\n")
        except OSError as e:
            raise S2MError(f"--record {self.path}: cannot create {self.partial} ({e.strerror}); "
                           "check that the folder exists and is writable") from None
        header = {FORMAT_KEY: str(FORMAT_VERSION), **meta}
        for key, value in header.items():
            self._file.write(f"# {key}: {' '.join(str(value).split())}\n")
        self._file.write("# time\t" + "\t".join(FEATURE_COLUMNS + SEQ_COLUMNS + ARRIVAL_COLUMNS) + "\n")

    def _fail(self, e: OSError) -> None:
        """Writing failed (a full disk, a removed folder): stop recording, keep the `.partial` as it is."""
        self.failed = e.strerror or str(e)
        self.abort()
        self._rows.clear()
        self._times.clear()
        self._report(f"--record {self.partial}: {self.failed}; recording stopped (what was written stays in "
                     "the .partial file), the session goes on")

    def held(self) -> int:
        """Samples the recording file holds: all of them once closed, else what its `.partial` reads back."""
        if self.failed is None:
            return self.samples
        try:
            return len(read_session(self.partial).samples)
        except (S2MError, BridgeError, OSError):
            return 0

    def add(self, sample: Sample) -> bool:
        """Record one sample; False (and not recorded) if it cannot be placed in time order. After
        a write failure nothing is recorded any more (and True is returned: nothing was refused)."""
        if self.failed is not None:
            return True
        t = int(sample.t_us)
        if self._written_upto_us is not None and t <= self._written_upto_us:
            self.refused += 1
            return False
        row = self._rows.get(t)
        if row is None:
            row = self._rows[t] = [None, None]
            heapq.heappush(self._times, t)
        column = SIDES.index(sample.side)
        if row[column] is not None:
            self.refused += 1
            return False
        row[column] = (self.samples, sample)
        self.samples += 1
        self._newest_us = t if self._newest_us is None else max(self._newest_us, t)
        try:
            self._write_rows(self._newest_us - self.reorder_us)
        except OSError as e:
            self._fail(e)
        return True

    def _write_rows(self, upto_us: Optional[int]) -> None:
        assert self._file is not None
        while self._times and (upto_us is None or self._times[0] <= upto_us):
            t = heapq.heappop(self._times)
            left, right = self._rows.pop(t)
            self._file.write(format_row(t, left, right))
            self._written_upto_us = t

    def flush(self) -> None:
        """Hand the rows written so far to the OS (a crash then loses at most `reorder_s` more)."""
        if self._file is not None:
            try:
                self._file.flush()
            except OSError as e:
                self._fail(e)

    def close(self) -> Path:
        """Write the pending rows and the end line, rename to the final name; returns it (the
        `.partial` instead if writing failed)."""
        if self._file is None:
            return self.partial if self.failed is not None else self.path
        try:
            self._write_rows(None)
            self._file.write(f"{END_PREFIX} complete, {self.samples} samples\n")
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None
            os.replace(self.partial, self.path)
        except OSError as e:
            self._fail(e)
            return self.partial
        return self.path

    def abort(self) -> None:
        """Stop without finalising: the rows written so far stay in the `.partial` file."""
        if self._file is not None:
            f, self._file = self._file, None
            try:
                f.close()
            except OSError:  # the buffer could not be written (a full disk): what is in the file stays
                pass  # (io closes the descriptor even when the final flush fails)


# ---- reading -----------------------------------------------------------------------------------

@dataclass
class SessionRecording:
    """A session recording read back: its header and its samples in time order."""

    path: Path
    meta: Dict[str, str]
    samples: List[Sample]
    complete: bool  # False for a `.partial` file of a session that did not end cleanly

    @property
    def gain(self) -> float:
        try:
            return float(self.meta.get("Gain", DEFAULT_GAIN))
        except ValueError:
            raise S2MError(f"{self.path}: header 'Gain: {self.meta['Gain']}' is not a number") from None

    @property
    def calibration_s(self) -> float:
        """The IMU calibration window the live session used (sessions recorded without one: the default)."""
        try:
            return float(self.meta.get("Calibration", DEFAULT_CALIBRATION_S))
        except ValueError:
            raise S2MError(f"{self.path}: header 'Calibration: {self.meta['Calibration']}' is not a number") from None

    @property
    def max_gap_s(self) -> float:
        """The clock gap that ended a segment in the live session (sessions recorded without one: the default)."""
        text = self.meta.get("Max gap", repr(MAX_CLOCK_GAP_S))
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise S2MError(f"{self.path}: header 'Max gap: {text}' is not a positive number of seconds")
        return value


def is_session(meta: Dict[str, str]) -> bool:
    return FORMAT_KEY in meta


def _tail_state(path: Path) -> Tuple[bool, bool]:
    """(ends with a newline, has the end line): read from the file's last bytes only."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - 4096))
        tail = f.read()
    lines = tail.decode("utf-8", "replace").splitlines()
    return tail.endswith(b"\n"), bool(lines) and lines[-1].startswith(END_PREFIX)


def _read_recording(path: Path, cut_last_line: bool) -> Recording:
    if not cut_last_line:
        return read_opengo(path, trim=False)
    return read_opengo(path, trim=False, end_offset=_after_last_newline(path))


def _after_last_newline(path: Path) -> int:
    """Byte offset just after the file's last newline (0 without one), read from the end."""
    with open(path, "rb") as f:
        end = f.seek(0, os.SEEK_END)
        while end > 0:
            start = max(0, end - 65536)
            f.seek(start)
            cut = f.read(end - start).rfind(b"\n")
            if cut >= 0:
                return start + cut + 1
            end = start
    return 0


def recording_samples(recording: Recording) -> List[Sample]:
    """The real samples of a recording in arrival order where the file has `arrival` columns (else
    in time order, left first at equal times), with the device sequence numbers of the `sequence`
    columns where it has them."""
    seq_columns = {s: recording.extra.get(name) for s, name in zip(SIDES, SEQ_COLUMNS)}
    arrival_columns = {s: recording.extra.get(name) for s, name in zip(SIDES, ARRIVAL_COLUMNS)}
    derived = recording.sequence
    t_us = recording.t_us
    out: List[Sample] = []
    order: List[float] = []
    for i in range(len(t_us)):
        for column, side in enumerate(SIDES):
            if not recording.valid[i, column]:
                continue
            seqs = seq_columns[side]
            seq = int(seqs[i]) if seqs is not None and math.isfinite(seqs[i]) else int(derived[i])
            v = recording.raw[i, side_offset(side):side_offset(side) + FEATURES_PER_SIDE]  # [25]
            out.append(Sample(side, seq & 0xFFFF, int(t_us[i]), v[0:16].copy(), v[16:19].copy(),
                              v[19:22].copy(), float(v[22]), v[23:25].copy()))
            arrivals = arrival_columns[side]
            order.append(arrivals[i] if arrivals is not None and math.isfinite(arrivals[i]) else len(order))
    if all(arrival_columns[s] is not None for s in SIDES):
        out = [out[k] for k in np.argsort(np.asarray(order), kind="stable")]
    return out


def read_session_table(path: Union[str, Path]) -> Tuple[Recording, bool]:
    """A session recording as a device-rate table (no Sample objects), and whether it is complete."""
    path = Path(path)
    if not path.is_file():
        raise S2MError(f"{path}: no such recording")
    newline_end, has_end = _tail_state(path)
    # a file without its end line may still be growing: read the lines it had when first looked at
    recording = _read_recording(path, cut_last_line=not newline_end or not has_end)
    if not is_session(recording.meta):
        raise S2MError(f"{path}: not an s2m session recording (no '# {FORMAT_KEY}:' header line)")
    version = recording.meta[FORMAT_KEY]
    if version != str(FORMAT_VERSION):
        raise S2MError(f"{path}: session format version {version}, this runtime reads {FORMAT_VERSION}: "
                       "replay it with the s2m version that recorded it")
    return recording, has_end


def read_session(path: Union[str, Path]) -> SessionRecording:
    """Read a session recording (complete, or the `.partial` of a session that was killed)."""
    recording, complete = read_session_table(path)
    return SessionRecording(Path(path), recording.meta, recording_samples(recording), complete=complete)
