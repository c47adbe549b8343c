"""Diffusion samplers over an x0-predicting network: the authors' DDPM, respaced DDPM, DDIM.

A scheduler is its `timesteps` (the network's t, in sampling order, T first) plus
`step(x0_pred, t, x, z) -> x at the next (lower) noise level`. A reduced step count is a
property of the scheduler alone: the network is always called with the original t.

The tables are built in float32 exactly as the authors do (docs/authors-model.md §4): linspace, cumprod and
the divisions all in float32. It matters: their c1[1] is 0.99983, not 1.
"""
from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from .errors import S2MError

F32 = np.float32
BETA_START, BETA_END = 1e-4, 0.02


def linspace_f32(start: float, end: float, n: int) -> np.ndarray:
    """torch.linspace in float32, bit for bit: each half stepped from its own end with a float32
    step and one rounding per element (torch's kernel uses fused multiply-adds; the float64
    products below are exact, so rounding the float64 sum once gives the same float32)."""
    if n == 1:
        return np.array([start], F32)
    start32, end32 = F32(start), F32(end)
    step = np.float64((end32 - start32) / F32(n - 1))
    i = np.arange(n)
    lo = np.float64(start32) + step * i
    hi = np.float64(end32) - step * (n - 1 - i)
    return np.where(i < n // 2, lo, hi).astype(F32)


def alpha_bar_table(T: int) -> np.ndarray:
    """alpha-bar_t for t = 0..T in float32 (alpha-bar_0 = 1).

    torch's float32 cumprod accumulates in float64 and rounds each prefix once; so do we.
    """
    betas = np.concatenate([np.zeros(1, F32), linspace_f32(BETA_START, BETA_END, T)])
    return np.cumprod((F32(1.0) - betas).astype(np.float64)).astype(F32)


def respaced_timesteps(T: int, steps: int) -> np.ndarray:
    """The evenly spaced subset of 1..T a reduced sampler visits, in sampling order.

    t_i = T - floor(i (T - 1) / (S - 1) + 1/2) for i = 0..S-1, in integer arithmetic: starts
    at T (pure noise), ends at t = 1, strictly decreasing; S = T is the authors' full chain.
    T = 200, S = 10: 200, 178, 156, 134, 112, 89, 67, 45, 23, 1.
    """
    if not 1 <= steps <= T:
        raise S2MError(f"steps must be in 1..{T} (the model's diffusion_T), got {steps}")
    if steps == 1:
        return np.array([T], np.int64)
    i = np.arange(steps, dtype=np.int64)
    return T - (2 * i * (T - 1) + (steps - 1)) // (2 * (steps - 1))


class DDPM:
    """Ancestral DDPM with x0 prediction over `timesteps` (all of 1..T: the authors' sampler).

    For a subset t_1 > t_2 > ... the chain is respaced: alpha-bar is kept at the visited
    steps and each step's beta is recomputed as 1 - abar(t_k) / abar(t_{k+1}).
    """

    name = "ddpm"

    def __init__(self, T: int, steps: Optional[int] = None) -> None:
        self.T = T
        self.timesteps = respaced_timesteps(T, steps or T)
        abar_all = alpha_bar_table(T)
        # visited levels, sampling order, with the final level 0 (abar = 1) appended
        abar = np.concatenate([abar_all[self.timesteps], np.ones(1, F32)])
        a_t, a_prev = abar[:-1], abar[1:]
        if len(self.timesteps) == T:  # the authors' chain: their own betas, not recomputed ones
            beta = linspace_f32(BETA_START, BETA_END, T)[self.timesteps - 1]
        else:
            beta = (F32(1.0) - a_t / a_prev).astype(F32)
        alpha = F32(1.0) - beta
        one_minus = F32(1.0) - a_t
        self._c1 = (beta * np.sqrt(a_prev) / one_minus).astype(F32)
        self._c2 = (np.sqrt(alpha) * (F32(1.0) - a_prev) / one_minus).astype(F32)
        self._sigma = np.sqrt(beta * (F32(1.0) - a_prev) / one_minus).astype(F32)
        self._index: Dict[int, int] = {int(t): k for k, t in enumerate(self.timesteps)}

    def coefficients(self, t: int) -> tuple:
        k = self._index[int(t)]
        return self._c1[k], self._c2[k], self._sigma[k]

    def step(self, x0_pred: np.ndarray, t: int, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """x at the next level: c1 x0 + c2 x + sigma z (z drawn at every step, t = 1 included)."""
        c1, c2, sigma = self.coefficients(t)
        out = x0_pred * c1
        out += c2 * x
        out += sigma * z
        return out


class DDIM:
    """Deterministic DDIM (eta = 0) with x0 prediction; z is accepted and ignored."""

    name = "ddim"

    def __init__(self, T: int, steps: Optional[int] = None) -> None:
        self.T = T
        self.timesteps = respaced_timesteps(T, steps or T)
        abar_all = alpha_bar_table(T)
        abar = np.concatenate([abar_all[self.timesteps], np.ones(1, F32)])
        self._sqrt_a, self._sqrt_1a = np.sqrt(abar[:-1]), np.sqrt(F32(1.0) - abar[:-1])
        self._sqrt_a_prev, self._sqrt_1a_prev = np.sqrt(abar[1:]), np.sqrt(F32(1.0) - abar[1:])
        self._index = {int(t): k for k, t in enumerate(self.timesteps)}

    def step(self, x0_pred: np.ndarray, t: int, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        k = self._index[int(t)]
        eps = (x - self._sqrt_a[k] * x0_pred) / self._sqrt_1a[k]
        return (self._sqrt_a_prev[k] * x0_pred + self._sqrt_1a_prev[k] * eps).astype(F32)


SAMPLERS = {"ddpm": DDPM, "ddim": DDIM}


def make_scheduler(name: str, T: int, steps: Optional[int] = None) -> DDPM | DDIM:
    try:
        cls = SAMPLERS[name]
    except KeyError:
        raise S2MError(f"unknown sampler {name!r}; choose one of {', '.join(SAMPLERS)}") from None
    return cls(T, steps)
