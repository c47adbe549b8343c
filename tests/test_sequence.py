"""The sampler and whole-sequence reconstruction."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import require_torch

from s2m_embedded import S2MError, load_model
from s2m_embedded.noise import RecordedNoise, SeededNoise
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.scheduler import DDIM, DDPM, alpha_bar_table, linspace_f32, respaced_timesteps
from s2m_embedded.sequence import Motion, Reconstructor, plan_windows, reconstruct
from weights_tools.convert import convert


@pytest.fixture(scope="module")
def official(tmp_path_factory, official_dir: Path):
    out = tmp_path_factory.mktemp("official") / "m.s2m.npz"
    convert(official_dir, out)
    return load_model(out), np.load(official_dir / "golden.npz")


@pytest.fixture(scope="module")
def official_dir() -> Path:  # module-scoped twin of conftest's fixture
    from conftest import shared_path
    return shared_path("fixtures", "official")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small random model (W 20, T 12) for frame-count and streaming tests (no torch needed)."""
    config = model_config(hidden_dim=32, num_layers=1, transformer_n_heads=2, transformer_d_ff=48, input_T=20,
                          diffusion_T=12)
    path = random_bundle(tmp_path_factory.mktemp("small") / "m.s2m.npz", config, seed=5, scale=0.1,
                         random_normalizer=True)
    return load_model(path)


def _raw(model, frames: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = model.normalizer
    return (n.insoles_mean + n.insoles_std * rng.standard_normal((frames, 50))).astype(np.float32)


def test_golden_sequence_with_recorded_noise(official) -> None:
    m, g = official
    motion = reconstruct(m, g["insole_raw"], noise=RecordedNoise(g["noise"], 200))
    assert len(motion) == 250 and motion.fps == 30.0
    assert np.abs(motion.poses_normalized - g["pred_normalized"]).max() <= 2e-4
    assert np.abs(motion.global_joints - g["global_joints"]).max() <= 1e-4
    assert motion.relative_joints.shape == (250, 21, 3) and motion.root.shape == (250, 3)
    np.testing.assert_allclose(motion.global_joints[:, 0], motion.root)


def test_tables_are_the_authors_float32_ones() -> None:
    torch = require_torch()
    T = 200
    np.testing.assert_array_equal(linspace_f32(1e-4, 0.02, T), torch.linspace(1e-4, 0.02, T).numpy())
    betas = torch.cat([torch.zeros(1), torch.linspace(1e-4, 0.02, T)])
    np.testing.assert_array_equal(alpha_bar_table(T), torch.cumprod(1 - betas, 0).numpy())
    c1, _, sigma = DDPM(T).coefficients(1)
    assert abs(float(c1) - 0.99983) < 1e-5 and sigma == 0  # the float32 quirk of docs/authors-model.md §4


def test_respaced_schedules() -> None:
    assert list(respaced_timesteps(200, 10)) == [200, 178, 156, 134, 112, 89, 67, 45, 23, 1]
    assert list(respaced_timesteps(200, 200)) == list(range(200, 0, -1))
    full, sub = DDPM(200), DDPM(200, 20)
    assert len(sub.timesteps) == 20
    # respaced betas reproduce alpha-bar at the visited steps
    abar = alpha_bar_table(200)
    ts = list(sub.timesteps) + [0]
    for k in range(20):
        c1, c2, s = sub.coefficients(ts[k])
        a_t, a_p = abar[ts[k]], abar[ts[k + 1]]
        beta = 1 - a_t / a_p
        assert np.isclose(c1, beta * np.sqrt(a_p) / (1 - a_t), rtol=1e-5)
    assert full.coefficients(int(sub.timesteps[1])) != sub.coefficients(int(sub.timesteps[1]))
    x0 = np.ones((1, 4, 63), np.float32)
    # DDIM is deterministic and lands on x0 at the last step
    assert np.allclose(DDIM(200, 5).step(x0, 1, np.zeros_like(x0), np.full_like(x0, 9.0)), x0)
    with pytest.raises(S2MError, match="steps must be in 1..200"):
        respaced_timesteps(200, 0)


@pytest.mark.parametrize("F", [20, 21, 29, 30, 31, 39, 40, 47, 63, 100, 113])
def test_exactly_F_frames(small, F: int) -> None:
    motion = reconstruct(small, _raw(small, F), seed=1, steps=3, batch=2)
    assert len(motion) == F and motion.global_joints.shape == (F, 22, 3)
    plans = plan_windows(F, 20)
    assert plans[-1].start + 20 == F  # the last window ends at the clip end
    assert sum(20 - p.emit_from for p in plans) == F


def test_clip_end_window_is_aligned(small) -> None:
    """Frames before the clip-end window do not change when the clip grows by less than a hop,
    and the clip-end window's frames follow its own inpainted overlap (no misaligned tail)."""
    raw = _raw(small, 47)
    a = reconstruct(small, raw[:40], seed=2, steps=4)
    b = reconstruct(small, raw, seed=2, steps=4)
    np.testing.assert_allclose(b.poses_normalized[:40], a.poses_normalized, atol=1e-5)
    assert not np.allclose(b.poses_normalized[40:], 0)


def test_too_short_is_a_clear_error(small) -> None:
    with pytest.raises(S2MError, match="19 frames; the model needs at least one window of 20"):
        reconstruct(small, _raw(small, 19))
    bad = _raw(small, 30)
    bad[7, 3] = np.nan
    with pytest.raises(S2MError, match="frame 7 feature 3 is not finite"):
        reconstruct(small, bad)


@pytest.mark.parametrize("F,w,sampler", [(47, 1.0, "ddpm"), (80, 0.5, "ddpm"), (63, 1.0, "ddim")])
def test_streaming_equals_offline(small, F: int, w: float, sampler: str) -> None:
    raw = _raw(small, F, 4)
    offline = reconstruct(small, raw, seed=9, w=w, sampler=sampler, steps=6, batch=3)
    rec = Reconstructor(small, seed=9, w=w, sampler=sampler, steps=6)
    parts, i = [], 0
    for n in [1, 7, 13, 2, 30, 5, 40]:
        parts.append(rec.push(raw[i:i + n]))
        i += n
        if i >= F:
            break
    parts.append(rec.flush())
    live = Motion.concat(parts)
    assert len(live) == F
    np.testing.assert_allclose(live.global_joints, offline.global_joints, atol=1e-5)
    starts = [p.start for p in parts if len(p)]
    assert starts == sorted(starts) and starts[0] == 0


def test_seed_determinism_and_noise_injection(small) -> None:
    raw = _raw(small, 50)
    a = reconstruct(small, raw, seed=3, steps=5)
    b = reconstruct(small, raw, seed=3, steps=5)
    c = reconstruct(small, raw, seed=4, steps=5)
    np.testing.assert_array_equal(a.global_joints, b.global_joints)
    assert np.abs(a.global_joints - c.global_joints).max() > 1e-4
    # an injected source with the seeded source's draws reproduces the run exactly
    src = SeededNoise(3, (20, 63))
    calls = []

    def recorder(window: int, k: int) -> np.ndarray:
        calls.append((window, k))
        return src(window, k)

    d = reconstruct(small, raw, steps=5, noise=recorder, batch=1)
    np.testing.assert_allclose(d.global_joints, a.global_joints, atol=1e-6)
    assert [k for wdw, k in calls if wdw == 0] == list(range(6))  # x_T then S draws, in order


def test_guidance_below_one_changes_the_result(small) -> None:
    raw = _raw(small, 20)
    a = reconstruct(small, raw, seed=1, steps=4, w=1.0)
    b = reconstruct(small, raw, seed=1, steps=4, w=0.3)
    c = reconstruct(small, raw, seed=1, steps=4, w=1.7)  # w > 1 acts as 1 (authors' semantics)
    assert np.abs(a.poses_normalized - b.poses_normalized).max() > 1e-3
    np.testing.assert_array_equal(a.poses_normalized, c.poses_normalized)


def test_vertical_threshold(small) -> None:
    raw = _raw(small, 20)
    a = reconstruct(small, raw, seed=1, steps=3, vertical_th=True)
    b = reconstruct(small, raw, seed=1, steps=3)
    small_dy = np.abs(b.poses_normalized[:, 1]) < 5
    assert small_dy.any()
    assert np.all(a.poses_normalized[small_dy, 1] == 0)


def test_chunk_pipeline_across_threads_equals_one_thread(small) -> None:
    """Offline chunks run in several threads, each one step behind the chunk before it: the
    poses are those of the one-thread run, for any chunk size and thread count."""
    one = load_model(small.path, threads=1)
    raw = _raw(small, 113, seed=4)  # 10 windows, the last one shifted to the clip end
    ref = reconstruct(one, raw, seed=3)
    for threads, batch in ((2, 2), (3, 1), (2, 3)):
        many = load_model(small.path, threads=threads, parallel="threads")
        assert many.execution.crew is not None and many.execution.chains == threads
        got = reconstruct(many, raw, seed=3, batch=batch)
        assert np.abs(got.poses_normalized - ref.poses_normalized).max() < 1e-5, (threads, batch)
        assert np.abs(got.global_joints - ref.global_joints).max() < 1e-5


def test_windows_split_over_processes_equal_one_process(small) -> None:
    """The default on Linux: each step's windows (or token rows) shared with forked workers."""
    one = load_model(small.path, threads=1)
    raw = _raw(small, 113, seed=4)
    ref = reconstruct(one, raw, seed=3)
    for threads, batch in ((2, 2), (3, 1), (2, 3), (2, 5), (2, 7)):  # 7: more windows than the shared arena holds
        many = load_model(small.path, threads=threads, parallel="processes")
        assert many.execution.workers is not None and len(many.execution.workers.children) == threads - 1
        assert batch != 7 or batch > many.call_windows
        got = reconstruct(many, raw, seed=3, batch=batch)
        assert np.abs(got.poses_normalized - ref.poses_normalized).max() < 1e-5, (threads, batch)
        guided = reconstruct(many, raw, seed=3, batch=batch, w=0.5)  # conditioned + unconditioned rows
        assert np.abs(guided.poses_normalized - reconstruct(one, raw, seed=3, w=0.5).poses_normalized).max() < 1e-5


@pytest.mark.parametrize("parallel", ["threads", "processes"])
def test_a_failing_chain_raises_and_does_not_hang(small, parallel) -> None:
    many = load_model(small.path, threads=2, parallel=parallel)
    seeded = SeededNoise(0, (small.window, 63))

    def noise(window: int, k: int) -> np.ndarray:
        if window == 3 and k == 5:
            raise S2MError("noise source ran dry at window 3")
        return seeded(window, k)

    with pytest.raises(S2MError, match="ran dry at window 3"):
        reconstruct(many, _raw(small, 113), noise=noise, batch=1)
    assert reconstruct(many, _raw(small, 113), batch=1).global_joints.shape == (113, 22, 3)  # still usable
