"""The plain NumPy reference (s2m_embedded/reference.py) as the oracle, without torch.

It is checked against the authors' golden outputs (fixtures/official), and the fast runtime is
checked against it on random bundles of other sizes: every network, every sampler, guidance on
and off, whole sequences (frame counts, the clip end, streaming) and every way of using several
cores. Nothing here imports torch; tests/test_torch_reference.py and tests/test_parity_random.py
are the second, independent oracle.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict

import numpy as np
import pytest
from conftest import shared_path

from s2m_embedded import Motion, Reconstructor, blas, bundle, load_model, make_scheduler, plan_windows, reconstruct
from s2m_embedded import reference as ref
from s2m_embedded.random_bundle import model_config, random_bundle

F32 = np.float32
# Sizes unlike the authors' (d 256, 2 layers, 4 heads, d_ff 512, W 100, T 200): odd head
# widths, 1 to 3 layers, W and T small so that the reference runs whole sequences in seconds.
CONFIGS = {
    "d24-L1-H3-W10-T9": dict(hidden_dim=24, num_layers=1, transformer_n_heads=3, transformer_d_ff=40,
                             input_T=10, diffusion_T=9),
    "d40-L3-H5-W14-T13": dict(hidden_dim=40, num_layers=3, transformer_n_heads=5, transformer_d_ff=72,
                              input_T=14, diffusion_T=13),
    "d48-L2-H2-W8-T17": dict(hidden_dim=48, num_layers=2, transformer_n_heads=2, transformer_d_ff=36,
                             input_T=8, diffusion_T=17),
}
# Weights of N(0, 0.2^2): attention is peaked and the insoles move the output, so an error in
# any part of the network shows (the bench's 0.05 leaves attention nearly uniform).
SCALE = 0.2
# Per network call the fast path is within 3e-6 of the reference (relative to the output's
# largest value); a whole sampled sequence within 1e-6 of its largest value, ~1e-5 allowed.
CALL_TOL = 1e-5
SEQ_TOL = 1e-5


@pytest.fixture(scope="module", autouse=True)
def _blas_one_thread():
    # The reference runs many small products; OpenBLAS's pool only spins on a shared machine.
    with blas.single_threaded():
        yield


def rel_err(got: np.ndarray, want: np.ndarray) -> float:
    """Largest difference, relative to the largest value of the reference (at least 1)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (got.shape, want.shape)
    return float(np.abs(got - want).max() / max(1.0, np.abs(want).max()))


def raw_insole(manifest: Dict, frames: int, seed: int) -> np.ndarray:
    """Raw insole frames with the normalizer's statistics (normalized inputs ~N(0, 1))."""
    n = manifest["normalizer"]
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(n["insoles_mean"]), np.asarray(n["insoles_std"])
    return (mean + std * rng.standard_normal((frames, 50))).astype(F32)


class Random:
    """One random bundle: its path, manifest and arrays (the reference's input), a one-thread model."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.manifest, self.arrays = bundle.read(path)
        self.config = self.manifest["config"]
        self.model = load_model(path, threads=1)
        self.W, self.T = self.config["input_T"], self.config["diffusion_T"]


@pytest.fixture(scope="module", params=list(CONFIGS))
def rnd(request, tmp_path_factory) -> Random:
    path = tmp_path_factory.mktemp(request.param) / "m.s2m.npz"
    seed = list(CONFIGS).index(request.param)
    return Random(random_bundle(path, model_config(**CONFIGS[request.param]), seed=seed, scale=SCALE,
                                random_normalizer=True))


# ---------------------------------------------------------------- the reference against the authors

@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """(manifest, arrays, golden outputs) of the official-format fixture, converted without torch."""
    from weights_tools.convert import convert

    directory = shared_path("fixtures", "official")  # skips (naming S2M_FIXTURES) when absent
    out = tmp_path_factory.mktemp("official") / "official.s2m.npz"
    convert(directory, out)
    manifest, arrays = bundle.read(out)
    with np.load(directory / "golden.npz") as g:
        golden = {k: g[k] for k in g.files}
    return out, manifest, arrays, golden


def test_reference_networks_match_the_authors_outputs(official) -> None:
    _, manifest, arrays, g = official
    config, norm = manifest["config"], manifest["normalizer"]
    W = config["input_T"]
    c_norm = (g["insole_raw"][:W] - np.asarray(norm["insoles_mean"], F32)) / np.asarray(norm["insoles_std"], F32)
    assert np.abs(c_norm - g["step_c_norm"][0]).max() <= 1e-6
    C = ref.condition(arrays, g["step_c_norm"])
    assert np.abs(C - g["control_embeddings"]).max() < 1e-5
    assert np.abs(ref.displacement(arrays, config, g["step_c_norm"]) - g["trans_out"]).max() < 1e-5
    for t in (1, 100, 200):
        cond = ref.denoise(arrays, config, g["step_x_t"], t, C)
        uncond = ref.denoise(arrays, config, g["step_x_t"], t, None)
        assert np.abs(cond - g[f"step_t{t}_cond"]).max() < 1e-5, t
        assert np.abs(uncond - g[f"step_t{t}_uncond"]).max() < 1e-5, t
        assert np.abs(cond - g[f"step_t{t}_uncond"]).max() > 0.1  # the insoles act: the check is not vacuous


def test_fast_model_matches_the_reference_at_the_authors_size(official) -> None:
    """The official weights (d 256, 2 layers, 4 heads, W 100): a short chain, both ways."""
    path, manifest, arrays, g = official
    m = load_model(path, threads=1)
    raw = g["insole_raw"][:manifest["config"]["input_T"]]
    want = ref.reconstruct_reference(manifest, arrays, raw, steps=2, seed=7)
    got = reconstruct(m, raw, steps=2, seed=7)
    assert rel_err(got.poses_normalized, want["poses_normalized"]) <= SEQ_TOL
    assert rel_err(got.global_joints, want["global_joints"]) <= SEQ_TOL


@pytest.mark.slow
def test_reference_sequence_matches_the_authors_sequence(official) -> None:
    """The whole golden sequence: 4 windows of 200 steps with the authors' noise (minutes)."""
    _, manifest, arrays, g = official
    out = ref.reconstruct_reference(manifest, arrays, g["insole_raw"], noise=g["noise"])
    assert out["poses_normalized"].shape == (250, 66)
    assert np.abs(out["poses_normalized"] - g["pred_normalized"]).max() <= 2e-4
    assert np.abs(out["poses"] - g["pred_denormalized"]).max() <= 1e-4
    assert np.abs(out["global_joints"] - g["global_joints"]).max() <= 1e-4


# ---------------------------------------------------------------- samplers and windows

@pytest.mark.parametrize("sampler,T,steps", [("ddpm", 200, None), ("ddpm", 200, 10), ("ddpm", 13, 5),
                                             ("ddim", 200, 10), ("ddim", 17, None), ("ddpm", 9, 1)])
def test_sampler_steps_match_the_runtime_schedulers(sampler: str, T: int, steps) -> None:
    sched = make_scheduler(sampler, T, steps)
    ts = ref.sampling_timesteps(T, steps or T)
    np.testing.assert_array_equal(ts, sched.timesteps)
    rng = np.random.default_rng(T)
    x0, x, z = (rng.standard_normal((2, 5, 63)).astype(F32) for _ in range(3))
    for k, t in enumerate(ts):
        want = ref.sample_step(sampler, T, ts, k, x0, x, z)
        assert np.abs(sched.step(x0, int(t), x, z) - want).max() <= 2e-6 * np.abs(want).max(), (k, t)


def test_authors_float32_quirk_is_in_the_reference() -> None:
    c1, _, sigma = ref.ddpm_coefficients(200, ref.sampling_timesteps(200, 200))
    assert abs(float(c1[-1]) - 0.99983) < 1e-5 and sigma[-1] == 0  # t = 1: not 1, as the authors'


def test_window_plans_match_the_runtime() -> None:
    for W in (8, 10, 100):
        for F in range(W, 4 * W + 3):
            assert ref.plan_windows(F, W) == [(p.start, p.overlap) for p in plan_windows(F, W)], (F, W)
            plans = ref.plan_windows(F, W)
            assert plans[-1][0] + W == F and sum(W - ov for _, ov in plans) == F


# ---------------------------------------------------------------- the fast model against the reference

def test_networks_match_the_reference(rnd: Random) -> None:
    m, arrays, config, W, T = rnd.model, rnd.arrays, rnd.config, rnd.W, rnd.T
    rng = np.random.default_rng(W)
    B = 3
    c = rng.standard_normal((B, W, 50)).astype(F32)
    x = rng.standard_normal((B, W, 63)).astype(F32)
    C = ref.condition(arrays, c)
    cond = m.condition(c)
    assert rel_err(cond.embeddings, C) <= CALL_TOL
    assert rel_err(m.displacement(c), ref.displacement(arrays, config, c)) <= CALL_TOL
    for t in (1, T // 2, T, np.array([1, T // 2 + 1, T])):
        want_c, want_u = ref.denoise(arrays, config, x, t, C), ref.denoise(arrays, config, x, t, None)
        assert rel_err(m.denoise(x, t, cond), want_c) <= CALL_TOL, t
        assert rel_err(m.denoise(x, t, None), want_u) <= CALL_TOL, t
        assert rel_err(want_c, want_u) > 0.05  # the insoles move the output
        f = W // 2 + 1  # only frames f.. wanted: those must still be exact
        assert rel_err(m.denoise(x, t, cond, keep_from=f)[:, f:], want_c[:, f:]) <= CALL_TOL, t
    # the guided sampler's batched call: conditioned rows, then unconditioned ones
    both = m.denoise(np.concatenate([x, x[:2]]), 2, cond, uncond_rows=2)
    assert rel_err(both[:B], ref.denoise(arrays, config, x, 2, C)) <= CALL_TOL
    assert rel_err(both[B:], ref.denoise(arrays, config, x[:2], 2, None)) <= CALL_TOL


# (sampler, steps, guidance w): full and respaced chains, guidance off (1), on (< 1), past 1
SAMPLINGS = {
    "d24-L1-H3-W10-T9": [("ddpm", None, 1.0), ("ddim", 4, 0.3)],
    "d40-L3-H5-W14-T13": [("ddpm", 5, 0.5), ("ddim", 3, 1.5)],
    "d48-L2-H2-W8-T17": [("ddim", None, 1.0), ("ddpm", 7, 0.7)],
}


def test_sampled_sequences_match_the_reference(rnd: Random, request) -> None:
    name = request.node.callspec.params["rnd"]
    raw = raw_insole(rnd.manifest, 2 * rnd.W - 3, seed=5)  # 3 windows, the last one shifted to the clip end
    for sampler, steps, w in SAMPLINGS[name]:
        want = ref.reconstruct_reference(rnd.manifest, rnd.arrays, raw, steps=steps, sampler=sampler, w=w, seed=3)
        got = reconstruct(rnd.model, raw, steps=steps, sampler=sampler, w=w, seed=3)
        assert len(got) == len(raw)
        assert rel_err(got.poses_normalized, want["poses_normalized"]) <= SEQ_TOL, (sampler, steps, w)
        assert rel_err(got.global_joints, want["global_joints"]) <= SEQ_TOL, (sampler, steps, w)
    # w above 1 acts as 1; below 1 the unconditioned pass matters
    one = ref.reconstruct_reference(rnd.manifest, rnd.arrays, raw, steps=3, w=1.0, seed=3)
    assert np.array_equal(one["poses_normalized"],
                          ref.reconstruct_reference(rnd.manifest, rnd.arrays, raw, steps=3, w=2.0,
                                                    seed=3)["poses_normalized"])
    half = ref.reconstruct_reference(rnd.manifest, rnd.arrays, raw, steps=3, w=0.5, seed=3)
    assert rel_err(half["poses_normalized"], one["poses_normalized"]) > 1e-3


# ---------------------------------------------------------------- whole sequences

SMALL = "d24-L1-H3-W10-T9"


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Random:
    path = tmp_path_factory.mktemp("small") / "m.s2m.npz"
    return Random(random_bundle(path, model_config(**CONFIGS[SMALL]), seed=11, scale=SCALE, random_normalizer=True))


@pytest.mark.parametrize("F", [10, 11, 14, 15, 16, 19, 20, 24, 25, 31, 47])
def test_exactly_F_frames_equal_the_reference(small: Random, F: int) -> None:
    """W 10, hop 5: F - W multiples of the hop and not (the clip-end window inpaints its whole overlap)."""
    raw = raw_insole(small.manifest, F, seed=F)
    want = ref.reconstruct_reference(small.manifest, small.arrays, raw, steps=2, seed=F)
    got = reconstruct(small.model, raw, steps=2, seed=F, batch=2)
    assert len(got) == F and got.global_joints.shape == (F, 22, 3) == want["global_joints"].shape
    assert rel_err(got.poses_normalized, want["poses_normalized"]) <= SEQ_TOL
    assert rel_err(got.global_joints, want["global_joints"]) <= SEQ_TOL
    np.testing.assert_allclose(got.root, want["root"], atol=1e-5 * max(1.0, float(np.abs(want["root"]).max())))


@pytest.mark.parametrize("F,w,sampler", [(47, 1.0, "ddpm"), (33, 0.5, "ddim")])
def test_streaming_equals_offline_equals_the_reference(small: Random, F: int, w: float, sampler: str) -> None:
    raw = raw_insole(small.manifest, F, seed=4)
    want = ref.reconstruct_reference(small.manifest, small.arrays, raw, steps=4, sampler=sampler, w=w, seed=9)
    offline = reconstruct(small.model, raw, steps=4, sampler=sampler, w=w, seed=9, batch=3)
    rec = Reconstructor(small.model, steps=4, sampler=sampler, w=w, seed=9)
    parts, i = [], 0
    for n in [1, 9, 3, 2, 13, 4, 30]:
        parts.append(rec.push(raw[i:i + n]))
        i += n
        if i >= F:
            break
    parts.append(rec.flush())
    live = Motion.concat(parts)
    assert len(live) == len(offline) == F
    assert rel_err(live.poses_normalized, offline.poses_normalized) <= SEQ_TOL
    assert rel_err(live.poses_normalized, want["poses_normalized"]) <= SEQ_TOL
    assert rel_err(live.global_joints, want["global_joints"]) <= SEQ_TOL


# 3 x 44 token rows per window: enough that one window's rows are split between two cores
WIDE = dict(hidden_dim=32, num_layers=2, transformer_n_heads=2, transformer_d_ff=48, input_T=44, diffusion_T=6)
WIDE_FRAMES = 150  # windows at 0, 22, 44, 66, 88, then the clip end at 106 (26 frames inpainted)


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    path = random_bundle(tmp_path_factory.mktemp("wide") / "m.s2m.npz", model_config(**WIDE), seed=3, scale=SCALE,
                         random_normalizer=True)
    manifest, arrays = bundle.read(path)
    raw = raw_insole(manifest, WIDE_FRAMES, seed=8)
    want = {w: ref.reconstruct_reference(manifest, arrays, raw, steps=4, w=w, seed=2) for w in (1.0, 0.6)}
    return path, raw, want


@pytest.mark.parametrize("threads,parallel", [(1, None), (2, "threads"), (3, "threads"), (2, "processes"),
                                              (3, "processes")])
def test_every_execution_mode_equals_the_reference(wide, threads: int, parallel) -> None:
    """Serial, worker threads and worker processes: whole windows per core and token rows per
    core, conditioned and guided calls, chunks of every size."""
    if parallel == "processes" and not hasattr(os, "fork"):
        pytest.skip("worker processes need os.fork")
    path, raw, want = wide
    m = load_model(path, threads=threads, parallel=parallel)
    for batch, w in ((None, 1.0), (2, 1.0), (1, 0.6)):
        got = reconstruct(m, raw, steps=4, w=w, seed=2, batch=batch)
        assert len(got) == WIDE_FRAMES
        assert rel_err(got.poses_normalized, want[w]["poses_normalized"]) <= SEQ_TOL, (batch, w)
        assert rel_err(got.global_joints, want[w]["global_joints"]) <= SEQ_TOL, (batch, w)
    rec = Reconstructor(m, steps=4, seed=2)  # streaming: one window per call, rows split over the cores
    live = Motion.concat([rec.push(raw[:70]), rec.push(raw[70:]), rec.flush()])
    assert rel_err(live.poses_normalized, want[1.0]["poses_normalized"]) <= SEQ_TOL
