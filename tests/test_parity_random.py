"""The NumPy runtime against the independent PyTorch reference, random weights,
configs other than the authors' (d, layers, heads, W, T), after torch.save -> torch-free
reader -> bundle -> load_model."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import require_torch

from s2m_embedded import load_model
from s2m_embedded.noise import RecordedNoise
from s2m_embedded.sequence import reconstruct
from weights_tools.convert import convert

CONFIGS = {
    "d64-L1-H2-W40-T30": dict(hidden_dim=64, num_layers=1, transformer_n_heads=2, transformer_d_ff=96,
                              input_T=40, diffusion_T=30),
    "d96-L3-H3-W24-T50": dict(hidden_dim=96, num_layers=3, transformer_n_heads=3, transformer_d_ff=128,
                              input_T=24, diffusion_T=50),
    "d128-L2-H8-W60-T20": dict(hidden_dim=128, num_layers=2, transformer_n_heads=8, transformer_d_ff=256,
                               input_T=60, diffusion_T=20),
}


@pytest.fixture(scope="module", params=list(CONFIGS))
def pair(request, tmp_path_factory):
    """(reference models, NumPy model) of one random model directory."""
    require_torch()
    from weights_tools import torch_reference as ref
    from weights_tools.random_model import make_model_dir
    root = tmp_path_factory.mktemp(request.param)
    d = make_model_dir(root / "model", seed=len(request.param), **CONFIGS[request.param])
    convert(d, root / "m.s2m.npz")
    return ref.load_model_dir(d), load_model(root / "m.s2m.npz")


def _insole(model, frames: int, seed: int) -> np.ndarray:
    """Raw insole frames with the normalizer's statistics (so normalized inputs are ~N(0, 1))."""
    rng = np.random.default_rng(seed)
    n = model.normalizer
    return (n.insoles_mean + n.insoles_std * rng.standard_normal((frames, 50))).astype(np.float32)


def test_networks_match(pair) -> None:
    from weights_tools import torch_reference as ref
    refm, m = pair
    W, T = m.window, m.diffusion_steps
    rng = np.random.default_rng(0)
    B = 3
    c = rng.standard_normal((B, W, 50)).astype(np.float32)
    x = rng.standard_normal((B, W, 63)).astype(np.float32)
    cond = m.condition(c)
    emb_ref = ref.condition(refm, c)
    assert np.abs(cond.embeddings - emb_ref.numpy()).max() <= 5e-5
    assert np.abs(m.displacement(c) - ref.displacement(refm, c).numpy()).max() <= 5e-5
    ts = np.array([1, T // 2, T])
    for t in (1, T // 2, T, ts):
        got_c, want_c = m.denoise(x, t, cond), ref.denoise(refm, x, t, emb_ref).numpy()
        got_u, want_u = m.denoise(x, t, None), ref.denoise(refm, x, t, None).numpy()
        assert np.abs(got_c - want_c).max() <= 5e-5, t
        assert np.abs(got_u - want_u).max() <= 5e-5, t
        assert np.abs(got_c - got_u).max() > 1e-3  # the conditioning really acts
    # the batched guided call (cond rows then uncond rows) equals the two separate passes
    both = m.denoise(np.concatenate([x, x]), 3, cond, uncond_rows=B)
    np.testing.assert_allclose(both[:B], m.denoise(x, 3, cond), atol=2e-6)
    np.testing.assert_allclose(both[B:], m.denoise(x, 3, None), atol=2e-6)


@pytest.mark.parametrize("w", [1.0, 0.6])
def test_sequence_matches_authors_loop(pair, w: float) -> None:
    from weights_tools import torch_reference as ref
    refm, m = pair
    W, T = m.window, m.diffusion_steps
    F = W + 3 * (W // 2)  # F - W a multiple of half: the authors' loop emits exactly F frames
    raw = _insole(m, F, 1)
    draws = np.random.default_rng(2).standard_normal((4 * (T + 1), W, 63)).astype(np.float32)
    mine = reconstruct(m, raw, w=w, noise=RecordedNoise(draws, T), batch=3)
    theirs = ref.reconstruct_sequence(refm, raw, w=w, noise=draws)
    assert theirs.pred_normalized.shape == (F, 66) == mine.poses_normalized.shape
    assert np.abs(mine.poses_normalized - theirs.pred_normalized).max() <= 2e-4
    assert np.abs(mine.global_joints - theirs.global_joints).max() <= 1e-4


@pytest.mark.parametrize("sampler,steps", [("ddpm", 7), ("ddim", 7), ("ddim", None)])
def test_reduced_step_samplers_match(pair, sampler: str, steps) -> None:
    from weights_tools import torch_reference as ref
    refm, m = pair
    W, T = m.window, m.diffusion_steps
    raw = _insole(m, W, 3)
    S = steps or T
    draws = np.random.default_rng(4).standard_normal((S + 1, W, 63)).astype(np.float32)
    mine = reconstruct(m, raw, steps=steps, sampler=sampler, noise=RecordedNoise(draws, S))
    c = m.normalizer.normalize_insole(raw)
    theirs = ref.sample_window(refm, c, steps=steps, sampler=sampler, noise=draws)
    assert np.abs(mine.poses_normalized[:, 3:] - theirs).max() <= 2e-4
