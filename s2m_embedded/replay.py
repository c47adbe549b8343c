"""Offline reconstruction through the streaming Reconstructor, window by window.

Feeding a sequence one window at a time gives the same numbers as `s2m run` on the same frames,
and lets a caller publish each window's poses (a ring, a progress bar) as soon as they exist; the
contact stage runs on each window's poses as they come, as it does live.
"""
from __future__ import annotations

from typing import Callable, List, Optional

import numpy as np

from .contact import ContactStage
from .model import Model
from .sequence import Motion, Reconstructor


def reconstruct_windows(model: Model, insole: np.ndarray, *, steps: Optional[int], sampler: str, w: float,
                        seed: int, vertical_th: bool,
                        on_poses: Callable[[Motion, int], None], contact: bool = False,
                        raw_parts: Optional[List[Motion]] = None, hop: Optional[int] = None) -> Motion:
    """Reconstruct the whole sequence window by window; on_poses(new poses, windows done) after each.

    With `contact`, each window's poses go through the causal contact stage first (as `s2m run`
    does live); the network's own poses are appended to `raw_parts` when it is given."""
    W = model.window
    rec = Reconstructor(model, steps=steps, sampler=sampler, w=w, seed=seed, vertical_th=vertical_th, hop=hop)
    stage = ContactStage() if contact else None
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

    # The first window needs W frames, each later one `hop` more: feed exactly that much per push.
    edges = list(range(W, len(insole), rec.hop))
    start = 0
    for end in edges:
        emit(rec.push(insole[start:end]))
        start = end
    if len(insole) > start:
        emit(rec.push(insole[start:]))
    emit(rec.flush())
    motion = Motion.concat(parts)
    motion.info = {"frames": len(motion), "windows": windows, "steps": rec.steps, "sampler": sampler, "w": w,
                   "hop": rec.hop, "contact": "on" if contact else "off"}
    return motion
