"""Offline reconstruction through the streaming Reconstructor, window by window.

Feeding a sequence one window at a time gives the same numbers as `s2m run` on the same frames,
and lets a caller publish each window's poses (a ring, a progress bar) as soon as they exist.
"""
from __future__ import annotations

from typing import Callable, List, Optional

import numpy as np

from .model import Model
from .sequence import Motion, Reconstructor


def reconstruct_windows(model: Model, insole: np.ndarray, *, steps: Optional[int], sampler: str, w: float,
                        seed: int, vertical_th: bool,
                        on_poses: Callable[[Motion, int], None]) -> Motion:
    """Reconstruct the whole sequence window by window; on_poses(new poses, windows done) after each."""
    W = model.window
    rec = Reconstructor(model, steps=steps, sampler=sampler, w=w, seed=seed, vertical_th=vertical_th)
    parts: List[Motion] = []
    windows = 0
    hop = W // 2
    # The first window needs W frames, each later one `hop` more: feed exactly that much per push.
    edges = list(range(W, len(insole), hop))
    start = 0
    for end in edges:
        part = rec.push(insole[start:end])
        start = end
        if len(part):
            windows += 1
            parts.append(part)
            on_poses(part, windows)
    rest = insole[start:]
    if len(rest):
        part = rec.push(rest)
        if len(part):
            windows += 1
            parts.append(part)
            on_poses(part, windows)
    part = rec.flush()
    if len(part):
        windows += 1
        parts.append(part)
        on_poses(part, windows)
    motion = Motion.concat(parts)
    motion.info = {"frames": len(motion), "windows": windows, "steps": rec.steps, "sampler": sampler, "w": w}
    return motion
