"""Where poses go: a `PoseSink` takes each window's new poses as they are made.

    RingSink(PoseWriter)        the shared-memory ring (ring.py), at once or paced to real time
    StreamingFiles(outputs)     `s2m run`'s files, appended as they come (outputs.StreamingOutputs)
    ClipFiles(paths, ...)       `s2m replay`'s files, written whole at the end (outputs.write_outputs)

Every sink gets the poses with their frames' times (source clock, s), pose flags and insole
features, in frame order without gaps. `close()` finalises and returns the files it wrote;
`abort()` stops without finalising (a file sink then leaves only `*.partial` files).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Protocol, Sequence, Union

import numpy as np

from .errors import S2MError
from .outputs import SkeletonArg, StreamingOutputs, contact_flags, write_outputs
from .ring import PoseWriter
from .sequence import FPS, Motion


class PoseSink(Protocol):
    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        """poses [n] starting at frame poses.start; t [n] float64 s, flags [n] uint32, insole [n, 50]."""
        ...

    def flush(self) -> None:
        """Hand what was written to the OS (called about once a second)."""
        ...

    def close(self) -> List[Path]:
        ...

    def abort(self) -> None:
        ...


class RingSink:
    """Poses into a shared-memory ring: at once, or each when due at `pace` x real time."""

    def __init__(self, ring: PoseWriter, pace: float = 0.0) -> None:
        self.ring = ring
        self.pace = float(pace)
        self._t0 = time.monotonic()  # frame 0 is due now

    @property
    def name(self) -> str:
        return self.ring.name

    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        flags = np.asarray(flags, np.uint32) | contact_flags(poses)  # the contact stage's state, when it ran
        if self.pace <= 0:
            self.ring.write_many(poses.global_joints, poses.root, t, flags)
            return
        for k in range(len(poses)):
            delay = self._t0 + (poses.start + k) / (FPS * self.pace) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.ring.write(poses.global_joints[k], poses.root[k], float(t[k]), int(flags[k]))

    def flush(self) -> None:
        pass

    def close(self) -> List[Path]:
        """Readers then see the end of the stream."""
        self.ring.close()
        return []

    def abort(self) -> None:
        self.ring.close()


class StreamingFiles:
    """Pose files appended while a live session runs (outputs.StreamingOutputs)."""

    def __init__(self, outputs: StreamingOutputs) -> None:
        self.outputs = outputs

    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        self.outputs.append(poses, flags=flags, t=t, insole=insole)

    def flush(self) -> None:
        self.outputs.flush()

    def close(self) -> List[Path]:
        return self.outputs.close()

    def abort(self) -> None:
        self.outputs.abort()


class ClipFiles:
    """Pose files written whole once the clip is complete (a BVH's floor, metrics need all of it)."""

    def __init__(self, paths: Sequence[Union[str, Path]], *, config: Dict[str, Any], skeleton: SkeletonArg = None,
                 events: Optional[Sequence[Dict[str, Any]]] = None) -> None:
        self.paths = list(paths)
        self.config = config  # the caller may complete it before close(): it is written then
        self.skeleton = skeleton
        self.events = events
        self.metrics: Optional[Dict[str, float]] = None  # the caller's, written into the .npz at close()
        self.extra: Dict[str, np.ndarray] = {}  # more .npz arrays from the caller (outputs.npz_arrays)
        self.failed: Dict[Path, str] = {}  # outputs that could not be written, and why (the others are)
        self._parts: List[Motion] = []
        self._t: List[np.ndarray] = []
        self._flags: List[np.ndarray] = []
        self._insole: List[np.ndarray] = []

    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        expected = sum(len(p) for p in self._parts)
        if poses.start != expected:
            raise S2MError(f"internal: poses start at frame {poses.start}, expected {expected}")
        self._parts.append(poses)
        self._t.append(np.asarray(t, np.float64))
        self._flags.append(np.asarray(flags, np.uint32))
        self._insole.append(np.asarray(insole, np.float32))

    def flush(self) -> None:
        pass

    def close(self) -> List[Path]:
        parts = [p for p in self._parts if len(p)]
        if not parts or not self.paths:
            return []
        return write_outputs(self.paths, Motion.concat(parts), config=self.config,
                             insole=np.concatenate(self._insole), flags=np.concatenate(self._flags),
                             t=np.concatenate(self._t), skeleton=self.skeleton, metrics=self.metrics,
                             events=self.events, failed=self.failed, extra=self.extra)

    def abort(self) -> None:
        self._parts = []


def close_all(sinks: Sequence[PoseSink]) -> List[Path]:
    """Close every sink in order; the files written."""
    written: List[Path] = []
    for sink in sinks:
        written += sink.close()
    return written


def abort_all(sinks: Sequence[PoseSink]) -> None:
    for sink in sinks:
        sink.abort()
