"""Offline reconstruction through the streaming Reconstructor, window by window.

Feeding a sequence one window at a time gives the same numbers as `s2m run` on the same frames
(with `--contact on`: live, the INS guides the root by the strides seen so far, live_ins.py, a
replay by the whole recording),
and lets a caller publish each window's poses (a ring, a progress bar) as soon as they exist; the
contact stage runs on each window's poses as they come, as it does live.

`replay_input` is one recording's whole offline replay, the steps `s2m replay` and every task of
`s2m batch` take alike (so their outputs are the same bits): the sampling options completed from
the recording's header and the bundle, every pose placed in the world frame (floor.py), the pose
files written whole, the metrics against a ground truth, the consistency checks and the root path
beside the insoles' own walking distance.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from . import __version__
from .contact import ContactStage, consistency
from .contact_ins import InsTrack, ins_track
from .errors import S2MError
from .floor import FloorPlacement
from .inputs import ReplayInput
from .insole_gait import gait_report_of, root_path_m
from .metrics import compute_metrics
from .model import Model
from .outputs import SkeletonArg, event_records
from .sequence import FPS, Motion, Reconstructor, segment_starts
from .sinks import ClipFiles, PoseSink, abort_all


def reconstruct_windows(model: Model, insole: np.ndarray, *, steps: Optional[int], sampler: str, w: float,
                        seed: int, vertical_th: bool,
                        on_poses: Callable[[Motion, int], None], contact: bool = False,
                        raw_parts: Optional[List[Motion]] = None, hop: Optional[int] = None,
                        segments: Sequence[int] = (), ins: Optional[InsTrack] = None, seam: int = 0) -> Motion:
    """Reconstruct the whole sequence window by window; on_poses(new poses, windows done) after each.

    With `contact`, each window's poses go through the causal contact stage first (as `s2m run`
    does live); the network's own poses are appended to `raw_parts` when it is given. `segments`:
    the frames after a clock gap (sequence.segment_starts), where reconstruction and the contact
    stage start afresh (sequence.py, "Segments"); no part given to on_poses spans one."""
    W = model.window
    rec = Reconstructor(model, steps=steps, sampler=sampler, w=w, seed=seed, vertical_th=vertical_th, hop=hop,
                        seam=seam)
    stage = ContactStage(ins=ins) if contact else None
    parts: List[Motion] = []
    windows = 0

    def emit(part: Motion) -> None:
        nonlocal windows
        if not len(part):
            return
        if raw_parts is not None:
            raw_parts.append(part)
        if stage is not None:
            part = stage.process(part, insole[part.start: part.start + len(part)])
        windows += 1
        parts.append(part)
        on_poses(part, windows)

    # A segment's first window needs W frames, each later one `hop` more: feed exactly that much per push.
    bounds = [0, *sorted(k for k in set(segments) if 0 < k < len(insole)), len(insole)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if a > 0:
            emit(rec.new_segment())
            if contact:
                stage = ContactStage(ins=ins)
        start = a
        for end in range(a + W, b, rec.hop):
            emit(rec.push(insole[start:end]))
            start = end
        if b > start:
            emit(rec.push(insole[start:b]))
    emit(rec.flush())
    motion = Motion.concat(parts)
    motion.info = {"frames": len(motion), "windows": windows, "steps": rec.steps, "sampler": sampler, "w": w,
                   "hop": rec.hop, "seam_blend": rec.seam,
                   "contact": ("ins" if ins is not None else "on") if contact else "off"}
    return motion


@dataclass
class ReplayResult:
    """What `replay_input` made of one recording."""

    motion: Motion  # the poses written, in the world frame (after the contact stage when it ran)
    raw: Motion  # the network's own poses, before the contact stage
    config: Dict[str, Any]  # what the outputs record of how they were made
    written: List[Path]
    failed: Dict[Path, str]  # outputs that could not be written, and why (the others were)
    checks: Dict[str, float]  # consistency of `motion` with the insoles (contact.consistency)
    raw_checks: Optional[Dict[str, float]]  # the same of `raw`; None without the contact stage
    metrics: Optional[Dict[str, float]]  # against the input's ground truth, when it has one
    raw_metrics: Optional[Dict[str, float]]
    root_path_m: float  # the root's path on the floor
    insoles_distance_m: Optional[float]  # the insoles' own gait report (device-rate samples only)
    insoles_steps: Optional[int]
    insoles_note: str  # why there is no insoles' distance, else ""
    reconstruct_s: float  # the windows and the extra sinks' closing
    info: Dict[str, Any] = field(default_factory=dict)  # Motion.info of the reconstruction
    ins_note: str = ""  # with contact "ins": how much of the INS guided the root, or why none did


def check_input(model: Model, data: ReplayInput, sampling: argparse.Namespace, source: Path) -> None:
    """What `replay_input` checks first (a caller may check before it opens its sinks): the sampling
    options completed in place and checked against the model, and enough frames for one window."""
    from .cli_args import resolve_sampling  # the options' defaults and checks, shared with the CLI

    resolve_sampling(sampling, model, data.header)
    F, W = len(data.frames), model.window
    if F < W:
        raise S2MError(f"{source}: {F} frames ({F / FPS:.2f} s at 30 Hz) after dropping {data.frames.dropped} "
                       f"without both insoles; the model needs at least {W}: use a longer recording")


def replay_input(model: Model, model_file: Path, data: ReplayInput, sampling: argparse.Namespace,
                 outputs: Sequence[Path], *, command: str, source: Path, skeleton: SkeletonArg = None,
                 sinks: Sequence[PoseSink] = (), on_window: Optional[Callable[[int], None]] = None,
                 before_files: Optional[Callable[[], None]] = None) -> ReplayResult:
    """One recording's offline replay (module docstring). `sampling` holds steps, sampler, w, seed,
    hop, vertical_th and contact; those left None are completed in place (`check_input`).
    `sinks` get every window's poses, in their order, before the files do, and are closed in the
    reverse order once the last window is out (before the files are written); on any error every
    sink is aborted and no file written.
    `before_files` is called once the poses are all made, just before the files are written."""
    try:
        check_input(model, data, sampling, source)
    except BaseException:
        abort_all(sinks)
        raise
    frames = data.frames
    F, W = len(frames), model.window
    events = event_records(data.events, frames.t_s, FPS) if data.events else None
    files = ClipFiles(list(outputs), config={}, skeleton=skeleton, events=events)
    every: List[PoseSink] = [*sinks, files]
    floor = FloorPlacement()  # every output in the world frame of floor.py
    segments = segment_starts(frames.flags)
    starts = set(segments)
    placed_parts: List[Motion] = []

    def on_poses(part: Motion, done: int) -> None:
        if part.start in starts:
            floor.new_segment()
        placed = floor.place(part)
        placed_parts.append(placed)
        span = slice(part.start, part.start + len(part))
        for sink in every:
            sink.write(placed, frames.t_s[span], frames.flags[span], frames.features[span])
        if on_window is not None:
            on_window(done)

    contact = sampling.contact != "off"
    # the insoles' own gait report (device-rate samples: OpenGo exports and session files), made once:
    # its distance is printed beside the root path, its INS tracks guide the stage's root (contact ins)
    report, insoles_note = gait_report_of(source, data.kind)
    ins: Optional[InsTrack] = None
    ins_note = ""
    if sampling.contact == "ins":
        if data.ins_step is not None and data.ins_weight is not None:
            ins = InsTrack.recorded(data.ins_step, data.ins_weight, *(data.ins_feet or ()))
            ins_note = ins.summary()
        elif report is None:
            ins_note = "INS not used: " + (insoles_note if data.kind in ("opengo", "session")
                                           else "an .npz has no device-rate samples")
        else:
            try:
                ins = ins_track(report, frames.t_s, frames.features, segments)
                ins_note = ins.summary()
            except S2MError as e:
                ins_note = f"INS not used ({e})"
    raw_parts: List[Motion] = []
    t0 = time.monotonic()
    try:
        motion = reconstruct_windows(model, frames.features, steps=sampling.steps, sampler=sampling.sampler,
                                     w=sampling.w, seed=sampling.seed, vertical_th=bool(sampling.vertical_th),
                                     on_poses=on_poses, contact=contact, raw_parts=raw_parts, hop=sampling.hop,
                                     segments=segments, ins=ins, seam=int(sampling.seam_blend))
        for sink in reversed(sinks):  # the last given first: a ring's readers see the end before a paced queue drains
            sink.close()
    except BaseException:
        abort_all(every)
        raise
    reconstruct_s = time.monotonic() - t0
    info = dict(motion.info)
    motion = Motion.concat(placed_parts)  # as the sinks got them: each segment on its own floor
    motion.info = dict(info)
    raw = Motion.concat(raw_parts)
    metrics = compute_metrics(motion.global_joints, data.truth, FPS) if data.truth is not None else None
    raw_metrics = compute_metrics(raw.global_joints, data.truth, FPS) if data.truth is not None and contact \
        else None
    files.config = {
        "command": command, "version": __version__, "source": str(source), "source_kind": data.kind,
        "model": str(model_file), "model_name": model.config.get("name"), "normalizer_id": model.normalizer.id,
        "window": W, "diffusion_T": model.diffusion_steps, "steps": int(info["steps"]),
        "sampler": sampling.sampler, "w": sampling.w, "seed": sampling.seed, "hop": sampling.hop,
        "seam_blend": int(sampling.seam_blend), "vertical_th": bool(sampling.vertical_th), "gain": data.gain,
        "calibration_s": data.calibration_s,
        "fps": FPS, "max_gap_s": data.max_gap_s, "clock_gaps": data.clock_gaps, "frames": F,
        "dropped_frames": frames.dropped, "held_frames": frames.held, "events": len(data.events),
        "contact": info["contact"],
    }
    files.metrics = metrics
    if ins is not None and contact:
        files.extra = ins.guide_arrays()
    if before_files is not None:
        before_files()
    written = files.close()
    checks = consistency(motion.global_joints, frames.features)
    raw_checks = consistency(raw.global_joints, frames.features) if contact else None
    distance = float(report.walking_distance_m) if report is not None else None
    steps = len(report.steps) if report is not None else None
    return ReplayResult(motion=motion, raw=raw, config=files.config, written=written, failed=dict(files.failed),
                        checks=checks, raw_checks=raw_checks, metrics=metrics, raw_metrics=raw_metrics,
                        root_path_m=root_path_m(motion.root), insoles_distance_m=distance, insoles_steps=steps,
                        insoles_note=insoles_note, reconstruct_s=reconstruct_s, info=info, ins_note=ins_note)
