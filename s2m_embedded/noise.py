"""Noise sources for the sampler: `noise(window, k) -> float32 [W, 63]`.

k = 0 is the window's starting x_T, k = 1..S the draw of its S steps in sampling order (for the
authors' 200-step chain this is their order: docs/authors-model.md §5). Each window draws from its own
stream, so a window's noise does not depend on how windows are batched or streamed: the same
seed gives the same motion offline and live.
"""
from __future__ import annotations

from typing import Dict, Protocol, Tuple

import numpy as np

from .errors import S2MError


class NoiseSource(Protocol):
    def __call__(self, window: int, k: int) -> np.ndarray: ...


class SeededNoise:
    """Standard normal draws from a numpy Generator per window, seeded by (seed, window)."""

    def __init__(self, seed: int, shape: Tuple[int, int]) -> None:
        self.seed, self.shape = int(seed), shape
        self._streams: Dict[int, Tuple[np.random.Generator, int]] = {}

    def __call__(self, window: int, k: int) -> np.ndarray:
        gen, next_k = self._streams.get(window, (None, 0))
        if gen is None or k < next_k:  # (re)start this window's stream and skip to k
            gen, next_k = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(window,))), 0
        while next_k < k:
            gen.standard_normal(self.shape, dtype=np.float32)
            next_k += 1
        self._streams[window] = (gen, k + 1)
        return gen.standard_normal(self.shape, dtype=np.float32)

    def forget(self, window: int) -> None:
        """Drop a finished window's stream (a live session runs for hours)."""
        self._streams.pop(window, None)


class RecordedNoise:
    """Replays recorded draws [N, W, 63] in the authors' order: window by window, S + 1 each."""

    def __init__(self, draws: np.ndarray, steps: int) -> None:
        self.draws = np.asarray(draws, np.float32)
        self.per_window = steps + 1
        if self.draws.ndim != 3 or self.draws.shape[2] != 63:
            raise S2MError(f"recorded noise has shape {self.draws.shape}, [N, W, 63] expected")

    def __call__(self, window: int, k: int) -> np.ndarray:
        i = window * self.per_window + k
        if i >= len(self.draws):
            raise S2MError(
                f"recorded noise has {len(self.draws)} draws; window {window} step {k} needs draw {i} "
                f"({self.per_window} per window): record with the same steps and sequence length"
            )
        return self.draws[i]
