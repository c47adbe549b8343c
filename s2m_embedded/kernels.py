"""Elementwise kernels of the transformer: exact GELU, LayerNorm, softmax.

A naive NumPy transformer at Step2Motion's size spends more time here than in matrix products:
every NumPy operation is a pass over memory and a temporary. These kernels work in place on
float32 buffers supplied by the caller. Several cores run them on their own share of the token
rows (model.py, workers.py), so the elementwise work is split like the matrix products.
"""
from __future__ import annotations

import math
import os

import numpy as np

LN_EPS = 1e-5  # torch.nn.LayerNorm default, used by every norm of the authors' networks
# NumPy cannot set the CPU's flush-to-zero mode, and arithmetic on subnormal floats (below
# 1.2e-38, what exp() of anything under -87 gives) is ~100x slower on x86 and ARM alike; so
# exponents are floored at -80. exp(-80) = 1.8e-35: invisible next to the 1 of a softmax row's
# maximum or of GELU's x.
EXP_FLOOR = np.float32(-80.0)
EXP_SAFE = 80.0  # |s| below this: exp(s) is a normal float32 and sums of thousands stay finite

# Normal upper tail Q(a) = phi(a) * t * P(t), t = 1 / (1 + p a), a >= 0: the classic five-term
# approximation of the normal distribution (Abramowitz & Stegun 26.2.17, |error| < 7.5e-8,
# below float32 resolution of values near 1). The 1/sqrt(2 pi) of phi is folded into P.
_P = 0.2316419
_B = np.array([0.319381530, -0.356563782, 1.781477937, -1.821255978, 1.330274429]) / math.sqrt(2 * math.pi)
_B32 = [np.float32(b) for b in _B]


_ONES: dict = {}


def _ones(n: int) -> np.ndarray:
    """A float32 column of n ones: row sums as a BLAS matrix-vector product."""
    col = _ONES.get(n)
    if col is None:
        col = _ONES[n] = np.ones((n, 1), np.float32)
    return col


def gelu_(x: np.ndarray, a: np.ndarray, t: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Exact (erf) GELU, x * Phi(x), in place on x; a, t, poly are scratch of x's shape.

    gelu(x) = max(x, 0) - |x| Q(|x|), which is x - x Q(x) for x >= 0 and x Q(-x) = x Phi(x)
    for x < 0, so one tail evaluation on |x| serves both signs.
    """
    np.abs(x, out=a)
    np.multiply(a, np.float32(_P), out=t)
    t += np.float32(1.0)
    np.reciprocal(t, out=t)  # t = 1 / (1 + p |x|)
    np.multiply(t, _B32[4], out=poly)
    for b in _B32[3::-1]:
        poly += b
        poly *= t
    np.multiply(a, a, out=t)  # t is free again: phi(|x|) without its constant, exp(-x^2 / 2)
    t *= np.float32(-0.5)
    np.maximum(t, EXP_FLOOR, out=t)  # no subnormal results: they slow every later pass ~100x
    np.exp(t, out=t)
    poly *= t
    poly *= a  # |x| Q(|x|)
    np.maximum(x, np.float32(0.0), out=x)
    x -= poly
    return x


def standardize_(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """LayerNorm without its affine part over the last axis: out = (x - mean) / sqrt(var + eps).

    The affine part (gamma, beta) is folded into the linear layer that follows every norm.
    """
    d = x.shape[-1]
    mean = np.matmul(x, _ones(d))  # BLAS matvec: row sums, ~4x faster than .mean(-1)
    mean *= np.float32(1.0 / d)
    np.subtract(x, mean, out=out)
    var = np.einsum("...i,...i->...", out, out)[..., None]  # sum of squares without a temporary
    var *= np.float32(1.0 / d)
    var += np.float32(LN_EPS)
    np.sqrt(var, out=var)
    np.reciprocal(var, out=var)
    out *= var
    return out


def softmax_rows_(s: np.ndarray, bound: float = float("inf")) -> np.ndarray:
    """exp(s - rowmax) in place over the last axis; returns the row sums [..., 1].

    The division is left to the caller, who applies it to the much smaller (P V) product.
    `bound` is an upper bound of |s| known to the caller: below EXP_SAFE, exp(s) can neither
    overflow nor turn subnormal, so the max-subtraction (a reduction and two passes over
    s, the most expensive part of a softmax in NumPy) is skipped. The result is the same
    softmax up to rounding.
    """
    if bound >= EXP_SAFE:
        m = s.max(axis=-1, keepdims=True)
        np.subtract(s, m, out=s)
        np.maximum(s, EXP_FLOOR, out=s)  # exp(-80) = 1.8e-35 stays a normal float32 (see EXP_FLOOR)
    np.exp(s, out=s)
    return np.matmul(s, _ones(s.shape[-1]))  # row sums: a BLAS matvec is ~4x faster than .sum(-1)



def dot_bound(q: np.ndarray, k: np.ndarray) -> float:
    """An upper bound of |q_i . k_j| over all rows (Cauchy-Schwarz): max |q_i| * max |k_j|."""
    qq = np.einsum("...i,...i->...", q, q).max()
    kk = np.einsum("...i,...i->...", k, k).max()
    return float(np.sqrt(qq) * np.sqrt(kk))


def default_threads() -> int:
    """Threads for the runtime: $S2M_THREADS, else the cores this process may use."""
    env = os.environ.get("S2M_THREADS")
    if env:
        return max(1, int(env))
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
