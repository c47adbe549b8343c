"""Pose files: `.npz`, `.jsonl` and `.bvh`, chosen by extension; whole-clip and streaming writers.

Every file appears complete or not at all. A whole-clip writer writes a temporary file beside the
target and renames it over the target (atomic on POSIX). The streaming writer of `s2m run` appends
to `OUT.partial` files while the session runs and renames/converts them on `close()`: a session that
is killed leaves `*.partial` files, never a truncated `OUT`.

The commands hand these writers poses in the outputs' world frame (floor.py: floor at y = 0, Y up,
metres, x = z = 0 where the root starts); the writers keep the coordinates they are given.

- `.npz` (numpy, no pickles): `global_joints` [F, 22, 3], `root` [F, 3], `relative_joints` [F, 21, 3]
  (metres, Y up, world orientation), `poses_normalized` [F, 66] (model units), `insole` [F, 50]
  (the model's input frames, world-frame acceleration) when known, `flags` [F] uint32, `t` [F] float64
  seconds, `fps` (scalar), `joint_names` [22], `config` (JSON text: model, sampler, source, ...),
  with ground truth `metrics` (JSON text, cm) and, for an input with marked events (OpenGo event
  columns), `events` (JSON text: a list of {"t", "side", "label", "value", "frame"}).
  `s2m replay OUT.npz` reconstructs it again.
- `.jsonl`: one pose a line, {"frame": i, "t": s, "flags": f, "root": [x, y, z], "joints": [[x, y, z] x 22]}
  (metres, 6 decimals), the same fields as `s2m tail` prints (with "frame" for "seq"); the frame
  nearest a marked event also has "events": [{"t", "side", "label", "value"}].
- `.bvh`: `bvh.write_bvh` on the UnderPressure skeleton or `--skeleton`, feet on the floor (its bones
  are the template's, so the root is set again for them: the median pose's lowest foot on y = 0).

Pose flags (`flags`, also the ring records' flags): bit 0 an insole frame was interpolated across
lost samples, bit 1 an insole was silent and its last features were held (firmware_bridge.frames),
bit 2 the first pose after `s2m run` changed the number of sampler steps (a seam). With the contact
stage (contact.py, on by default in replay, run and demo): bits 3-6 the insoles' contact state, left
heel, left toe, right heel, right toe loaded; bits 7 and 8 the left and right foot locked by the stage
(lock weight at least one half). Bit 9 the first pose after a clock gap (no insole sample for longer
than --max-gap: the time between has no poses, `t` jumps; firmware_bridge.resample; reconstruction
starts afresh there, sequence.py "Segments").

Contact state, when the stage ran: the `.npz` has `contact` [F, 4] uint8 (L heel, L toe, R heel, R toe
loaded, 0/1) and `foot_lock` [F, 2] float32 (the stage's lock weight, L and R, 0..1); each `.jsonl`
line has "contact": [lh, lt, rh, rt] and "lock": [l, r]. When the insoles' INS guided the stage's root
(`--contact ins`, contact_ins.py), the `.npz` also has `ins_step` [F, 2] float64 (the INS's body step
into each frame, x and z, metres) and `ins_weight` [F] float64 (0..1, how much of it was taken), and
for the swinging feet `ins_foot_rel` [F, 2, 2] float64 (each foot's INS place against the body, x and
z, metres, L then R), `ins_foot_height` [F, 2] float64 (its height above its stances, metres) and
`ins_foot_weight` [F, 2] float64 (0..1), so a replay of the `.npz`, which has no device-rate samples,
makes the same poses.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np

from .atomic import PARTIAL_SUFFIX, atomic_file
from .bvh import write_bvh
from .errors import S2MError
from .sequence import Motion
from .skeleton import JOINT_NAMES, Skeleton

F32 = np.float32
KINDS = ("bvh", "npz", "jsonl")
JSON_DECIMALS = 6  # 1 µm: below float32's resolution at a few metres

FLAG_STEPS_CHANGED = 4  # bits 0 and 1 are the input's (firmware_bridge.resample)
FLAG_CONTACT_SHIFT = 3  # bits 3..6: L heel, L toe, R heel, R toe loaded
FLAG_LOCK_SHIFT = 7  # bits 7, 8: L, R foot locked

SkeletonArg = Union[Skeleton, str, "os.PathLike[str]", None]

# One pose of the streaming spool: everything the final files need, fixed size, so a spool cut
# short by a crash still reads back as whole records.
SPOOL_DTYPE = np.dtype([
    ("joints", "<f4", (22, 3)), ("root", "<f4", (3,)), ("relative", "<f4", (21, 3)),
    ("normalized", "<f4", (66,)), ("insole", "<f4", (50,)), ("flags", "<u4"), ("t", "<f8"),
    ("contact", "u1", (4,)), ("lock", "<f4", (2,)), ("staged", "u1"),
])


def contact_flags(motion: Motion) -> np.ndarray:
    """[F] uint32 flag bits of the contact stage's state (0 when it did not run)."""
    n = len(motion)
    if motion.contact is None or motion.lock is None:
        return np.zeros(n, np.uint32)
    c = np.asarray(motion.contact, np.uint32).reshape(n, 4)
    locked = (np.asarray(motion.lock).reshape(n, 2) >= 0.5).astype(np.uint32)
    bits = np.zeros(n, np.uint32)
    for i in range(4):
        bits |= c[:, i] << np.uint32(FLAG_CONTACT_SHIFT + i)
    for i in range(2):
        bits |= locked[:, i] << np.uint32(FLAG_LOCK_SHIFT + i)
    return bits


def output_kind(path: Union[str, Path]) -> str:
    """'bvh', 'npz' or 'jsonl' from the file name, or S2MError."""
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in KINDS:
        raise S2MError(f"-o {path}: unknown output type {Path(path).suffix or '(no extension)'!r}; "
                       f"name the file .bvh, .npz or .jsonl")
    return suffix


def check_outputs(paths: Sequence[Union[str, Path]]) -> List[Path]:
    """Validate output paths before any work is done: known extension, existing folder, no repeats."""
    out: List[Path] = []
    for p in paths:
        path = Path(p)
        output_kind(path)
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise S2MError(f"-o {path}: folder {folder} does not exist; create it first")
        if path.is_dir():
            raise S2MError(f"-o {path}: is a folder; give a file name ending in .bvh, .npz or .jsonl")
        if any(path.resolve() == q.resolve() for q in out):
            raise S2MError(f"-o {path}: given twice")
        out.append(path)
    return out


def _frame_times(n: int, fps: float, start: int = 0) -> np.ndarray:
    return (np.arange(start, start + n, dtype=np.float64)) / fps


def _flags_or_zero(flags: Optional[np.ndarray], n: int) -> np.ndarray:
    if flags is None:
        return np.zeros(n, np.uint32)
    f = np.asarray(flags, np.uint32)
    if f.shape != (n,):
        raise S2MError(f"flags have shape {list(f.shape)}, [{n}] expected")
    return f


def npz_arrays(motion: Motion, *, config: Dict[str, Any], insole: Optional[np.ndarray] = None,
               flags: Optional[np.ndarray] = None, t: Optional[np.ndarray] = None,
               metrics: Optional[Dict[str, float]] = None,
               events: Optional[Sequence[Dict[str, Any]]] = None,
               extra: Optional[Dict[str, np.ndarray]] = None) -> Dict[str, np.ndarray]:
    """The arrays of a pose `.npz` (module docstring); `extra`: more arrays (the INS guide)."""
    n = len(motion)
    arrays: Dict[str, np.ndarray] = {
        "global_joints": np.asarray(motion.global_joints, F32),
        "root": np.asarray(motion.root, F32),
        "relative_joints": np.asarray(motion.relative_joints, F32),
        "poses_normalized": np.asarray(motion.poses_normalized, F32),
        "flags": _flags_or_zero(flags, n) | contact_flags(motion),
        "t": _frame_times(n, motion.fps, motion.start) if t is None else np.asarray(t, np.float64),
        "fps": np.asarray(motion.fps, np.float64),
        "joint_names": np.asarray(JOINT_NAMES),
        "config": np.asarray(json.dumps(config, sort_keys=True, default=str)),
    }
    if insole is not None:
        arrays["insole"] = np.asarray(insole, F32)
    if motion.contact is not None and motion.lock is not None:
        arrays["contact"] = np.asarray(motion.contact, np.uint8)
        arrays["foot_lock"] = np.asarray(motion.lock, F32)
    if metrics is not None:
        arrays["metrics"] = np.asarray(json.dumps(metrics, sort_keys=True))
    if events is not None:
        arrays["events"] = np.asarray(json.dumps(list(events), sort_keys=True))
    for k, v in (extra or {}).items():
        arrays[k] = np.asarray(v)
    return arrays


def write_npz(path: Union[str, Path], motion: Motion, *, config: Dict[str, Any],
              insole: Optional[np.ndarray] = None, flags: Optional[np.ndarray] = None,
              t: Optional[np.ndarray] = None, metrics: Optional[Dict[str, float]] = None,
              events: Optional[Sequence[Dict[str, Any]]] = None, extra: Optional[Dict[str, np.ndarray]] = None) -> None:
    """Write a pose `.npz` atomically."""
    arrays = npz_arrays(motion, config=config, insole=insole, flags=flags, t=t, metrics=metrics, events=events,
                        extra=extra)
    with atomic_file(Path(path), "wb") as f:
        np.savez(f, **arrays)


def jsonl_lines(joints: np.ndarray, root: np.ndarray, flags: np.ndarray, t: np.ndarray,
                first_frame: int = 0, events: Optional[Sequence[Dict[str, Any]]] = None,
                contact: Optional[np.ndarray] = None, lock: Optional[np.ndarray] = None) -> List[str]:
    """One JSON line (with its newline) per pose.  joints [n, 22, 3], root [n, 3], flags [n], t [n].

    `events` (dicts with a "frame" key, as `event_records` gives) add an "events" list to the line
    of their frame; the contact stage's contact [n, 4] and lock [n, 2] add "contact" and "lock"."""
    # float32 -> float64 before rounding, so 0.123456 prints as such and not as 0.12345600128173828
    j = np.round(np.asarray(joints, np.float64), JSON_DECIMALS).tolist()
    r = np.round(np.asarray(root, np.float64), JSON_DECIMALS).tolist()
    at: Dict[int, List[Dict[str, Any]]] = {}
    for e in events or ():
        if e.get("frame") is not None:
            at.setdefault(int(e["frame"]), []).append({k: v for k, v in e.items() if k != "frame"})
    staged = contact is not None and lock is not None
    cs = np.asarray(contact).tolist() if staged else None
    ls = np.round(np.asarray(lock, np.float64), 3).tolist() if staged else None
    lines = []
    for i, (ji, ri, fi, ti) in enumerate(zip(j, r, np.asarray(flags).tolist(), np.asarray(t).tolist())):
        record: Dict[str, Any] = {"frame": first_frame + i, "t": round(float(ti), 6), "flags": int(fi), "root": ri,
                                  "joints": ji}
        if cs is not None and ls is not None:
            record["contact"], record["lock"] = cs[i], ls[i]
        if first_frame + i in at:
            record["events"] = at[first_frame + i]
        lines.append(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")  # never a bare NaN
    return lines


def event_records(events: Sequence[Sequence[Any]], frame_t: np.ndarray, fps: float) -> List[Dict[str, Any]]:
    """Marked events (time s, side, label, value) as JSON-safe dicts, each with the index of the
    frame nearest its time ("frame": None when no frame lies within one frame period)."""
    out: List[Dict[str, Any]] = []
    times = np.asarray(frame_t, np.float64)
    for t_s, side, label, value in events:
        frame = None
        if len(times):
            after = int(np.searchsorted(times, t_s))
            k = min((i for i in (after - 1, after) if 0 <= i < len(times)), key=lambda i: abs(times[i] - t_s))
            frame = k if abs(times[k] - t_s) <= 1.0 / fps else None
        if isinstance(value, float) and not np.isfinite(value):
            value = None  # JSON has no NaN
        out.append({"t": round(float(t_s), 6), "side": side, "label": label, "value": value, "frame": frame})
    return out


def write_jsonl(path: Union[str, Path], motion: Motion, *, flags: Optional[np.ndarray] = None,
                t: Optional[np.ndarray] = None, events: Optional[Sequence[Dict[str, Any]]] = None) -> None:
    """Write poses as JSON lines atomically."""
    n = len(motion)
    times = _frame_times(n, motion.fps, motion.start) if t is None else t
    lines = jsonl_lines(motion.global_joints, motion.root, _flags_or_zero(flags, n) | contact_flags(motion), times,
                        motion.start, events, motion.contact, motion.lock)
    with atomic_file(Path(path), "w") as f:
        f.writelines(lines)


def write_outputs(paths: Sequence[Union[str, Path]], motion: Motion, *, config: Dict[str, Any],
                  insole: Optional[np.ndarray] = None, flags: Optional[np.ndarray] = None,
                  t: Optional[np.ndarray] = None, skeleton: SkeletonArg = None,
                  metrics: Optional[Dict[str, float]] = None,
                  events: Optional[Sequence[Dict[str, Any]]] = None,
                  failed: Optional[Dict[Path, str]] = None,
                  extra: Optional[Dict[str, np.ndarray]] = None) -> List[Path]:
    """Write `motion` to every path, the format chosen by its extension; returns the paths written.

    `events` (`event_records`) go into the `.npz` (`events`, JSON text) and onto their frames'
    `.jsonl` lines. With `failed` (a dict), an output that cannot be written (a full disk) is
    recorded there with its reason and the others are still written; without, the error is raised."""
    written = []
    for p in paths:
        path = Path(p)
        kind = output_kind(path)
        try:
            if kind == "npz":
                write_npz(path, motion, config=config, insole=insole, flags=flags, t=t, metrics=metrics,
                          events=events, extra=extra)
            elif kind == "jsonl":
                write_jsonl(path, motion, flags=flags, t=t, events=events)
            else:
                write_bvh(path, motion.global_joints, fps=motion.fps, skeleton=skeleton, floor_median=True)
        except (OSError, S2MError) as e:
            if failed is None:
                raise
            failed[path] = getattr(e, "strerror", None) or str(e)
            continue
        written.append(path)
    return written


class StreamingOutputs:
    """The files of a live session: poses are appended as they come, the files finalised on close().

    `.jsonl` outputs are written line by line to `OUT.jsonl.partial`; `.npz` and `.bvh` need the whole
    clip (a BVH's floor height, an npz's arrays), so each one's poses go to its own binary spool
    (`OUT.partial`, records of SPOOL_DTYPE) that close() converts. close() renames or converts
    every `.partial` into its final name and removes the spools; a killed session leaves only
    `.partial` files.

    Outputs fail alone: a write that fails (a full disk, a folder removed) is reported once with
    its path (`report`), that output is dropped (its `.partial` stays, never renamed) and the
    others go on. `failed` maps each failed output to its reason.
    """

    def __init__(self, paths: Sequence[Union[str, Path]], *, fps: float, config: Dict[str, Any],
                 skeleton: SkeletonArg = None, report: Optional[Callable[[str], None]] = None) -> None:
        self.paths = check_outputs(paths)
        self.fps = float(fps)
        self.config = config
        self.skeleton = skeleton
        self.frames = 0
        self.failed: Dict[Path, str] = {}
        self._report = report or (lambda line: print(line, file=sys.stderr, flush=True))
        self._files: Dict[Path, Any] = {}  # output -> its open .partial (text for jsonl, spool otherwise)
        self._closed = False
        try:
            for path in self.paths:
                if output_kind(path) == "jsonl":
                    self._files[path] = open(_partial(path), "w", encoding="utf-8", newline="\n")
                else:
                    self._files[path] = open(_partial(path), "wb")
        except OSError as e:
            self.abort()
            raise S2MError(f"cannot create output file ({e}); check that the folder is writable") from None

    def _fail(self, path: Path, e: BaseException) -> None:
        reason = getattr(e, "strerror", None) or str(e)
        self.failed[path] = reason
        f = self._files.pop(path, None)
        if f is not None:
            with contextlib.suppress(OSError):
                f.close()
        self._report(f"output {path} failed ({reason}); its poses so far stay in {_partial(path)}, "
                     "the other outputs go on")

    def append(self, motion: Motion, *, flags: np.ndarray, t: np.ndarray, insole: np.ndarray) -> None:
        """Add poses (a Motion of n frames, with their flags [n], times [n] and insole frames [n, 50])."""
        n = len(motion)
        if n == 0:
            return
        flags = np.asarray(flags, np.uint32) | contact_flags(motion)
        lines: Optional[List[str]] = None
        raw: Optional[bytes] = None
        for path, f in list(self._files.items()):
            try:
                if output_kind(path) == "jsonl":
                    if lines is None:
                        lines = jsonl_lines(motion.global_joints, motion.root, flags, t, self.frames, None,
                                            motion.contact, motion.lock)
                    f.writelines(lines)
                else:
                    if raw is None:
                        rec = np.zeros(n, SPOOL_DTYPE)
                        rec["joints"], rec["root"] = motion.global_joints, motion.root
                        rec["relative"], rec["normalized"] = motion.relative_joints, motion.poses_normalized
                        rec["insole"], rec["flags"], rec["t"] = insole, flags, t
                        if motion.contact is not None and motion.lock is not None:
                            rec["contact"], rec["lock"], rec["staged"] = motion.contact, motion.lock, 1
                        raw = rec.tobytes()
                    f.write(raw)
            except OSError as e:
                self._fail(path, e)
        self.frames += n

    def flush(self) -> None:
        """Push what was appended to the OS (called about once a second: a crash loses little)."""
        for path, f in list(self._files.items()):
            try:
                f.flush()
            except OSError as e:
                self._fail(path, e)

    def close(self) -> List[Path]:
        """Finalise every output that has not failed; returns the files written (none when no pose
        was appended)."""
        if self._closed:
            return []
        self._closed = True
        written: List[Path] = []
        for path, f in list(self._files.items()):
            try:
                f.flush()
                os.fsync(f.fileno())
                f.close()
                del self._files[path]
                if not self.frames:
                    os.unlink(_partial(path))
                elif output_kind(path) == "jsonl":
                    os.replace(_partial(path), path)
                    written.append(path)
                else:
                    self._convert_spool(path)
                    written.append(path)
            except (OSError, S2MError, ValueError) as e:
                self._fail(path, e)
        return sorted(written, key=self.paths.index)

    def abort(self) -> None:
        """Close the files without finalising: what was written stays in the `.partial` files."""
        self._closed = True
        for f in self._files.values():
            with contextlib.suppress(OSError):
                f.close()
        self._files = {}

    def _convert_spool(self, path: Path) -> None:
        spool = _partial(path)
        rec = read_spool(spool)
        staged = len(rec) > 0 and bool(rec["staged"].all())
        motion = Motion(rec["joints"], rec["root"], rec["relative"], rec["normalized"], fps=self.fps,
                        contact=rec["contact"] if staged else None, lock=rec["lock"] if staged else None)
        if output_kind(path) == "npz":
            write_npz(path, motion, config=self.config, insole=rec["insole"], flags=rec["flags"], t=rec["t"])
        else:
            write_bvh(path, motion.global_joints, fps=self.fps, skeleton=self.skeleton, floor_median=True)
        os.unlink(spool)


def _partial(path: Path) -> Path:
    return path.with_name(path.name + PARTIAL_SUFFIX)


def read_spool(path: Union[str, Path]) -> np.ndarray:
    """The whole records of a streaming spool (a crash may have cut the last one)."""
    data = Path(path).read_bytes()
    whole = len(data) - len(data) % SPOOL_DTYPE.itemsize
    return np.frombuffer(data[:whole], SPOOL_DTYPE).copy()
