"""The elementwise kernels against float64 references, including the branches the model rarely takes."""
import math

import numpy as np
import pytest

from s2m_embedded.kernels import (
    CENTRING_LIMIT,
    FOLDED_COLS,
    LN_EPS,
    exp_limits,
    folded_weights,
    gelu_,
    softmax_rows_,
    standardize_,
    standardize_folded_,
)

F32 = np.float32


def _layernorm64(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float64)
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(x.var(-1, keepdims=True) + LN_EPS)


@pytest.mark.parametrize("offset", [0.0, 1.0, 30.0, 1000.0])  # mean^2 / var of 0, 1, 900, 1e6
def test_folded_layernorm_then_linear_equals_layernorm_then_linear(offset):
    rng = np.random.default_rng(1)
    x = (rng.standard_normal((2, 37, 64)) * 2.0 + offset).astype(F32)
    x[0, 0] += 5.0 * offset  # rows of both kinds in one call
    w = (rng.standard_normal((64, 48)) * 0.1).astype(F32)
    b = rng.standard_normal(48).astype(F32)
    out = np.empty((2, 37, 64 + FOLDED_COLS), F32)
    out[..., -1] = 1.0
    got = standardize_folded_(x, out) @ folded_weights(w, b)
    want = _layernorm64(x) @ w.astype(np.float64) + b
    # no worse than the plain two-pass float32 LayerNorm (whose mean itself rounds at large offsets)
    two_pass = standardize_(x, np.empty_like(x)) @ w + b
    limit = max(2e-5 * np.abs(want).max(), 1.5 * np.abs(two_pass - want).max())
    assert np.abs(got - want).max() <= limit
    # the centring is done by the product (last-but-one column) unless the rows' mean is large
    explicit = (offset ** 2) > CENTRING_LIMIT * 4.0
    assert (np.abs(out[..., 64]).max() == 0.0) == explicit


def test_folded_layernorm_accepts_strided_row_blocks():
    rng = np.random.default_rng(2)
    h = rng.standard_normal((3, 40, 32)).astype(F32)
    block = h[:, 10:30]  # a token-row share of every window: not contiguous
    out = np.empty((3, 20, 32 + FOLDED_COLS), F32)
    out[..., -1] = 1.0
    standardize_folded_(block, out)
    w = np.eye(32, dtype=F32)
    got = out @ folded_weights(w, np.zeros(32, F32))
    np.testing.assert_allclose(got, _layernorm64(block), atol=3e-6)


@pytest.mark.parametrize("base2", [True, False])
def test_gelu_is_exact_erf_gelu_over_the_whole_range(base2):
    x = np.concatenate([np.linspace(-15, 15, 20001), [-1e4, -40, -13.4, -13.2, 13.2, 40, 1e4, 0.0]]).astype(F32)
    want = np.array([v * 0.5 * (1 + math.erf(v / math.sqrt(2))) for v in x.astype(np.float64)])
    s = np.empty((3,) + x.shape, F32)
    got = gelu_(x.copy(), s[0], s[1], s[2], base2)
    assert np.isfinite(got).all()
    small = np.abs(x) <= 1
    assert np.abs(got - want)[small].max() <= 2e-7  # absolute near 0
    pos = x > 1
    assert (np.abs(got - want)[pos] / want[pos]).max() <= 3e-7  # relative where it is x-like
    neg = x < -1
    assert np.abs(got - want)[neg].max() <= 3e-7  # the tail x Q(-x): A&S bound 7.5e-8 on Q, times |x|
    assert got[x <= -13.4].max() == 0.0 and (got[x >= 13.2] == x[x >= 13.2]).all()


@pytest.mark.parametrize("base2", [True, False])  # both bases: which one runs depends on the CPU (fast_exp2)
@pytest.mark.parametrize("scale", [1.0, 60.0])  # below and above the safe bound: no max-subtraction / with it
def test_softmax_rows_in_either_base(scale, base2):
    rng = np.random.default_rng(3)
    s = (rng.standard_normal((4, 30, 50)) * scale).astype(F32)
    bound = float(np.abs(s).max())
    assert (bound < exp_limits(base2)[1]) == (scale == 1.0)
    s64 = s.astype(np.float64)
    p64 = (np.exp2 if base2 else np.exp)(s64 - s64.max(-1, keepdims=True))
    want = p64 / p64.sum(-1, keepdims=True)
    e = s.copy()
    sums = softmax_rows_(e, bound, base2)
    got = e / sums
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, atol=2e-7, rtol=2e-6)
