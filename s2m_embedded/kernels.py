"""Elementwise kernels of the transformer: exact GELU, LayerNorm, softmax, and attention.

A naive NumPy transformer at Step2Motion's size spends more time here than in matrix products:
every NumPy operation is a pass over memory and a temporary. The kernels with a trailing
underscore work in place on float32 buffers supplied by the caller; `gelu`, `standardize`,
`standardize_folded` and `attend` below them are what model.py calls, with per-thread buffers.
Several cores run them on their own share of the token rows (parallel/), so the elementwise work
is split like the matrix products.
"""
from __future__ import annotations

import math
import os
import threading
from typing import Tuple

import numpy as np

from .errors import S2MError

F32 = np.float32

LN_EPS = 1e-5  # torch.nn.LayerNorm default, used by every norm of the authors' networks
LOG2E = 1.0 / math.log(2.0)


def fast_exp2() -> bool:
    """Whether this machine's NumPy has the faster float32 exponential in base 2.

    NumPy's float32 exp2 is a vectorised (SVML) loop only where the CPU has AVX512_SKX; its exp is
    vectorised from AVX2 on. Measured on 360,000 values: a Xeon with AVX512_SKX 96 us exp2 against
    184 us exp; an AMD EPYC with AVX2 only 975 us exp2 against 490 us exp. Softmax is
    base-independent (softmax(s) = 2^(s log2 e) / sum 2^(s log2 e)) and the base change is free
    where the exponent comes out of a product: the base's log(e) is folded into the attention's
    query weights (model.py) and into GELU's constant. A CPU feature, not a timing, decides, so
    every process of a run folds and exponentiates alike; $S2M_EXP_BASE (2 or e) overrides it.
    """
    env = os.environ.get("S2M_EXP_BASE", "").strip().lower()
    if env in ("2", "e"):
        return env == "2"
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # NumPy 1.x
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as features
        except ImportError:
            return False
    return bool(features.get("AVX512_SKX"))


BASE2 = fast_exp2()
# exponents are kept in units of the chosen base: s log_b(e)
EXP_UNIT = LOG2E if BASE2 else 1.0
# NumPy cannot set the CPU's flush-to-zero mode, and arithmetic on subnormal floats (below
# 1.2e-38, what 2^s gives for s under -126) is ~100x slower on x86 and ARM alike; so
# softmax exponents are floored at 2^-115 = 2.4e-35: invisible next to the 1 of a softmax
# row's maximum. In either base: -115 (base 2), -115 ln 2 (base e).
_FLOOR_2, _SAFE_2 = -115.0, 115.0  # |s| below this (base 2): 2^s is a normal float32 and sums of thousands stay finite


def exp_limits(base2: bool = BASE2) -> Tuple[np.float32, float]:
    """(floor, safe bound) of softmax exponents in the units of the base."""
    unit = 1.0 if base2 else math.log(2.0)
    return np.float32(_FLOOR_2 * unit), _SAFE_2 * unit


EXP_FLOOR, EXP_SAFE = exp_limits()

# Normal upper tail Q(a) = phi(a) * t * P(t), t = 1 / (1 + p a), a >= 0: the classic five-term
# approximation of the normal distribution (Abramowitz & Stegun 26.2.17, |error| < 7.5e-8,
# below float32 resolution of values near 1). The 1/sqrt(2 pi) of phi is folded into P.
_P = 0.2316419
_B = np.array([0.319381530, -0.356563782, 1.781477937, -1.821255978, 1.330274429]) / math.sqrt(2 * math.pi)
_B32 = [np.float32(b) for b in _B]
_INV_P = np.float32(1.0 / _P)


_ONES: dict = {}


def _ones(n: int) -> np.ndarray:
    """A float32 column of n ones: row sums as a BLAS matrix-vector product."""
    col = _ONES.get(n)
    if col is None:
        col = _ONES[n] = np.ones((n, 1), np.float32)
    return col


def gelu_(x: np.ndarray, a: np.ndarray, t: np.ndarray, poly: np.ndarray, base2: bool = BASE2) -> np.ndarray:
    """Exact (erf) GELU, x * Phi(x), in place on x; a, t, poly are scratch of x's shape.

    gelu(x) = max(x, 0) - |x| Q(|x|), which is x - x Q(x) for x >= 0 and x Q(-x) = x Phi(x)
    for x < 0, so one tail evaluation on |x| serves both signs. Each line is one pass over
    memory, so the algebra is arranged for few of them: 1 / (1 + p a) as (1/p) / (1/p + a),
    phi's exp(-a^2 / 2) as a division by exp(a^2 / 2) (2^(a^2 log2(e) / 2) where exp2 is the
    faster: fast_exp2; past |x| = 13.3 that is inf and the tail exactly 0, with no subnormal and
    no clamp), max(x, 0) as (x + |x|) / 2.
    """
    np.abs(x, out=a)
    np.add(a, _INV_P, out=t)
    np.divide(_INV_P, t, out=t)  # t = 1 / (1 + p |x|)
    np.multiply(t, _B32[4], out=poly)
    for b in _B32[3::-1]:
        poly += b
        poly *= t
    np.multiply(a, a, out=t)  # t is free again
    t *= np.float32(0.5 * LOG2E) if base2 else np.float32(0.5)
    with np.errstate(over="ignore"):  # inf is the intended value there (see above)
        (np.exp2 if base2 else np.exp)(t, out=t)
    poly /= t
    poly *= a  # |x| Q(|x|)
    x += a
    x *= np.float32(0.5)  # max(x, 0), exactly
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


FOLDED_COLS = 2  # columns standardize_folded_ appends: -mean / sigma, and a 1 for the bias
CENTRING_LIMIT = 16.0  # mean^2 / var above this: centre explicitly (see standardize_folded_)


def standardize_folded_(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """LayerNorm without affine in the form the linear layer after it absorbs: out [..., d + 2].

    out[..., :d] = x / sigma and out[..., d] = -mean / sigma; the caller keeps out[..., d + 1]
    at 1. Then out @ [W; 1^T W; b] = ((x - mean) / sigma) W + b: the matrix product does the
    centring and adds the bias (folded_weights builds those weights). This replaces two broadcast
    passes over the rows, which NumPy runs at half the speed of plain ones, by one (3x faster
    than standardize_ on 600 rows of 256, measured). sigma comes from E[x^2] - mean^2; that
    cancels badly only when |mean| is large against sigma (the official model's LayerNorm
    inputs have mean^2 / var below 1), so rows past CENTRING_LIMIT are centred explicitly.
    """
    d = x.shape[-1]
    body = out[..., :d]
    mean = np.matmul(x, _ones(d))[..., 0]  # [...]: BLAS matvec row sums
    mean *= np.float32(1.0 / d)
    var = np.einsum("...i,...i->...", x, x)  # sum of squares without a temporary
    var *= np.float32(1.0 / d)
    mean2 = mean * mean
    var -= mean2
    src = x
    if (mean2 > CENTRING_LIMIT * var).any():  # rare: the two-pass form, exact in any case
        src = np.subtract(x, mean[..., None], out=body)
        var = np.einsum("...i,...i->...", body, body)
        var *= np.float32(1.0 / d)
        mean = np.zeros_like(mean)
    np.maximum(var, np.float32(0.0), out=var)
    var += np.float32(LN_EPS)
    np.sqrt(var, out=var)
    r = np.reciprocal(var, out=var)  # 1 / sigma
    np.einsum("...i,...->...i", src, r, out=body)  # einsum's row scaling: 1.5x a broadcast multiply
    np.multiply(mean, r, out=out[..., d])
    np.negative(out[..., d], out=out[..., d])
    return out


def softmax_rows_(s: np.ndarray, bound: float = float("inf"), base2: bool = BASE2) -> np.ndarray:
    """b^(s - rowmax) in place over the last axis (s in units of the base b: 2 or e, fast_exp2);
    returns the row sums [..., 1].

    The division is left to the caller, who applies it to the much smaller (P V) product.
    `bound` is an upper bound of |s| known to the caller: below the safe bound (exp_limits), b^s
    can neither overflow nor turn subnormal, so the max-subtraction (a reduction and two passes
    over s, the most expensive part of a softmax in NumPy) is skipped. The result is the same
    softmax up to rounding.
    """
    floor, safe = exp_limits(base2)
    if bound >= safe:
        m = s.max(axis=-1, keepdims=True)
        np.subtract(s, m, out=s)
        np.maximum(s, floor, out=s)  # b^floor = 2.4e-35 stays a normal float32 (see exp_limits)
    (np.exp2 if base2 else np.exp)(s, out=s)
    return np.matmul(s, _ones(s.shape[-1]))  # row sums: a BLAS matvec is ~4x faster than .sum(-1)


def dot_bound(q: np.ndarray, k: np.ndarray) -> float:
    """An upper bound of |q_i . k_j| over all rows (Cauchy-Schwarz): max |q_i| * max |k_j|."""
    qq = np.einsum("...i,...i->...", q, q).max()
    kk = np.einsum("...i,...i->...", k, k).max()
    return float(np.sqrt(qq) * np.sqrt(kk))


def folded_weights(w_t: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[in, out] weights and [out] bias of a linear after a LayerNorm -> [in + 2, out]: W, the
    column sums 1^T W (which centre the input: standardize_folded_), and b."""
    w64 = w_t.astype(np.float64)
    return np.ascontiguousarray(np.vstack([w_t, w64.sum(axis=0)[None], b[None]]), F32)


# ---- what the model calls: the kernels above on per-thread buffers ------------------------
_workspace = threading.local()


def _scratch(shape: Tuple[int, ...], tag: str, ones_column: bool = False) -> np.ndarray:
    """A per-thread float32 buffer reused across steps: fresh large arrays cost page faults.

    ones_column: its last column is 1 (set once, never written by the callers): a matrix
    product of it with weights that carry the bias as their last row adds the bias for free.
    """
    bufs = _workspace.__dict__.setdefault("bufs", {})
    buf = bufs.get((tag, shape))
    if buf is None:
        buf = bufs[(tag, shape)] = np.empty(shape, F32)
        if ones_column:
            buf[..., -1] = 1.0
    return buf


GELU_ROWS = 128  # rows per pass: GELU's four [rows, d_ff] buffers then stay in the core's L2


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU in place, in blocks of rows.  [rows, n] -> [rows, n]"""
    if x.ndim != 2 or len(x) <= 2 * GELU_ROWS:
        s = _scratch((3,) + x.shape, "gelu")
        return gelu_(x, s[0], s[1], s[2])
    s = _scratch((3, GELU_ROWS, x.shape[1]), "gelu")
    for i in range(0, len(x), GELU_ROWS):
        n = min(GELU_ROWS, len(x) - i)
        gelu_(x[i: i + n], s[0, :n], s[1, :n], s[2, :n])
    return x


def standardize_folded(x: np.ndarray) -> np.ndarray:
    """LayerNorm without affine, in folded form for the next linear (`folded_weights`).  [..., d] -> [..., d + 2]

    The result lives in a per-thread buffer: every caller consumes it at once (a matmul).
    """
    out = _scratch(x.shape[:-1] + (x.shape[-1] + FOLDED_COLS,), "norm+2", ones_column=True)
    return standardize_folded_(x, out)


def standardize(x: np.ndarray) -> np.ndarray:
    """LayerNorm without affine (folded into the next linear).  [..., d] -> [..., d]

    The result lives in a per-thread buffer: every caller consumes it at once (a matmul).
    """
    return standardize_(x, _scratch(x.shape, "norm"))


def attend(q: np.ndarray, k: np.ndarray, v: np.ndarray) -> np.ndarray:
    """softmax(q k^T) v per head, q in the base's units (scale and EXP_UNIT already in it), heads
    concatenated per token.

    q [b, h, Nq, e], k, v [b, h, Nk, e] -> [b Nq, h e]. q, k, v may be strided views of a
    packed projection (BLAS reads them in place); the heads' outputs are written straight into
    token-major rows, so no transposed copy is made on either side.
    """
    b, h, nq, e = q.shape
    out = np.empty((b, nq, h, e), F32)
    for i in range(b):  # one window's weights at a time stay in the core's cache (2-8 % faster)
        s = np.matmul(q[i], k[i].swapaxes(-1, -2))  # [h, Nq, Nk]
        sums = softmax_rows_(s, dot_bound(q[i], k[i]))  # [h, Nq, 1]
        np.matmul(s, v[i], out=out[i].transpose(1, 0, 2))  # [h, Nq, e] view of the rows
        # normalise the small [Nq, e] product rather than the [Nq, Nk] weights, token-major
        # (contiguous rows: half the time of the same product on the head-major view)
        out[i] *= np.reciprocal(sums).transpose(1, 0, 2)  # [Nq, h, e] *= [Nq, h, 1]
    return out.reshape(b * nq, h * e)


def available_cores() -> int:
    """The cores this process may use (its affinity mask on Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def default_threads() -> int:
    """Threads for the runtime: $S2M_THREADS, else the cores this process may use."""
    env = os.environ.get("S2M_THREADS")
    if env:
        return check_threads(env, "S2M_THREADS")
    return available_cores()


def check_threads(value: object, option: str = "--threads") -> int:
    """A thread count a command line gave: 1..available_cores(), else S2MError. More threads than
    cores only take turns on them (each step waits for the slowest share), so they are refused."""
    cores = available_cores()
    try:
        n = int(str(value))
    except ValueError:
        n = 0
    if not 1 <= n <= cores:
        raise S2MError(f"{option} {value}: this process may use {cores} core{'s' * (cores != 1)}; "
                       f"give 1..{cores}")
    return n
