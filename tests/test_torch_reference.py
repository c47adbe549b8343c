"""The PyTorch reference against the authors' golden outputs, and the random model directories."""
from __future__ import annotations

import json
import pickletools
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import require_torch, shared_path

from weights_tools.errors import WeightsError

try:
    import torch

    from weights_tools import random_model as rm
    from weights_tools import torch_reference as ref
except ImportError:  # without torch, require_torch() skips each test (fails under S2M_REQUIRE_TORCH=1)
    torch = rm = ref = None

@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread() -> object:
    # Skips (or fails under S2M_REQUIRE_TORCH=1) every test here when torch is missing.
    # torch's spinning worker threads collapse when the 2 cores are shared with other test runs
    # (measured 78 ms per denoising step with 2 threads against 14 ms with 1); 1 thread keeps
    # the 200-step golden sequence at seconds whatever runs beside it.
    torch_module = require_torch()
    before = torch_module.get_num_threads()
    torch_module.set_num_threads(1)
    yield
    torch_module.set_num_threads(before)


SMALL = dict(hidden_dim=32, num_layers=2, transformer_n_heads=2, transformer_d_ff=48, input_T=20,
             diffusion_T=12)


@pytest.fixture(scope="module")
def official() -> ref.RefModels:
    return ref.load_model_dir(shared_path("fixtures", "official"))


@pytest.fixture(scope="module")
def golden() -> dict:
    with np.load(shared_path("fixtures", "official", "golden.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return rm.make_model_dir(tmp_path_factory.mktemp("small") / "model", seed=5, **SMALL)


def max_err(a: object, b: np.ndarray) -> float:
    a = a.numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a.astype(np.float64) - b).max())


def pickle_globals(path: Path) -> list:
    with zipfile.ZipFile(path) as z:
        data = z.read(next(n for n in z.namelist() if n.endswith("/data.pkl")))
    return [arg for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"]


# ---------------------------------------------------------------- golden (authors' outputs)


def test_golden_inputs_are_the_first_window(official: ref.RefModels, golden: dict) -> None:
    w = official.dims.window
    c_norm = official.normalizer.normalize_insole(golden["insole_raw"][:w])
    assert max_err(c_norm, golden["step_c_norm"][0]) == 0.0
    assert golden["noise"].shape[0] == 4 * (official.dims.diffusion_T + 1)


def test_condition_and_displacement_match_golden(official: ref.RefModels, golden: dict) -> None:
    assert max_err(ref.condition(official, golden["step_c_norm"]), golden["control_embeddings"]) < 1e-5
    assert max_err(ref.displacement(official, golden["step_c_norm"]), golden["trans_out"]) < 1e-5


@pytest.mark.parametrize("t", [1, 100, 200])
def test_denoiser_matches_golden(official: ref.RefModels, golden: dict, t: int) -> None:
    cond_emb = ref.condition(official, golden["step_c_norm"])
    cond = ref.denoise(official, golden["step_x_t"], t, cond_emb)
    uncond = ref.denoise(official, golden["step_x_t"], torch.tensor([t]), None)
    assert max_err(cond, golden[f"step_t{t}_cond"]) < 1e-5
    assert max_err(uncond, golden[f"step_t{t}_uncond"]) < 1e-5
    # The insoles must matter, or the comparison above would not test the cross-attention.
    assert max_err(cond, golden[f"step_t{t}_uncond"]) > 0.1


def test_sequence_matches_golden(official: ref.RefModels, golden: dict) -> None:
    seq = ref.reconstruct_sequence(official, golden["insole_raw"], noise=golden["noise"], w=1.0)
    assert seq.starts == [0, 50, 100, 150]
    assert seq.noise_draws == golden["noise"].shape[0]
    assert max_err(seq.pred_normalized, golden["pred_normalized"]) < 2e-4
    assert max_err(seq.pred_denormalized, golden["pred_denormalized"]) < 1e-4
    assert max_err(seq.global_joints, golden["global_joints"]) < 1e-4


def test_sample_window_is_the_first_window_of_the_sequence(official: ref.RefModels, golden: dict) -> None:
    steps = official.dims.diffusion_T
    poses = ref.sample_window(official, golden["step_c_norm"][0], noise=golden["noise"][:steps + 1])
    assert max_err(poses, golden["pred_normalized"][:100, 3:]) < 2e-4


def test_state_dict_layout_is_the_authors(official: ref.RefModels) -> None:
    fresh = ref.build_networks(official.config)
    for file_name, net in fresh.networks().items():
        theirs = torch.load(shared_path("fixtures", "official", file_name), weights_only=True)
        ours = net.state_dict()
        assert list(ours) == list(theirs), file_name
        for key, value in theirs.items():
            assert (tuple(ours[key].shape), ours[key].dtype) == (tuple(value.shape), value.dtype), key


def test_normalizer_id_rule_reproduces_the_official_id(official: ref.RefModels) -> None:
    stats = {name: getattr(official.normalizer, name) for name in ref.NORMALIZER_FIELDS}
    assert ref.authors_normalizer_id(stats) == official.normalizer.id == int(official.prior.normalizer_id)


# ---------------------------------------------------------------- random model directories


@pytest.mark.parametrize("dims", [
    dict(hidden_dim=64, num_layers=1, transformer_n_heads=4, transformer_d_ff=128, input_T=32,
         diffusion_T=50),
    dict(hidden_dim=48, num_layers=3, transformer_n_heads=3, transformer_d_ff=40, input_T=10,
         diffusion_T=7),
    SMALL,
])
def test_make_model_dir_round_trip(tmp_path: Path, dims: dict) -> None:
    directory = rm.make_model_dir(tmp_path / "m", seed=11, **dims)
    config = json.loads((directory / "copy_config.json").read_text())
    official_keys = json.loads(shared_path("fixtures", "official", "copy_config.json").read_text())
    assert list(config) == list(official_keys)
    loaded = ref.load_model_dir(directory)
    expected = rm.random_models(config, seed=11)
    for file_name, net in loaded.networks().items():
        saved = expected.networks()[file_name].state_dict()
        for key, value in net.state_dict().items():
            if key != "normalizer_id":
                assert torch.equal(value, saved[key]), key
        assert int(net.normalizer_id) == loaded.normalizer.id
    # Biases and LayerNorm weights are off their init, so a runtime that drops one is caught.
    assert loaded.prior.decoder_layers[0].self_attn.in_proj_bias.abs().min() > 0
    assert not torch.allclose(loaded.control.decoder_layers[0].norm.weight, torch.ones(dims["hidden_dim"]))
    w = dims["input_T"]
    c = torch.randn(2, w, 50)
    cond_emb = ref.condition(loaded, c)
    assert cond_emb.shape == (2, 8, w, dims["hidden_dim"])
    x0 = ref.denoise(loaded, torch.randn(2, w, 63), torch.tensor([1, dims["diffusion_T"]]), cond_emb)
    assert x0.shape == (2, w, 63) and torch.isfinite(x0).all()
    assert ref.displacement(loaded, c).shape == (2, w, 3)


def test_normalizer_file_has_the_official_layout(tmp_path: Path) -> None:
    official_file = shared_path("fixtures", "official", "normalizer_default.pth")
    ours = rm.make_normalizer_file(tmp_path / "normalizer_default.pth", id=1234, seed=2)
    assert sorted(set(pickle_globals(ours))) == sorted(set(pickle_globals(official_file)))
    with zipfile.ZipFile(ours) as z:
        assert z.namelist()[0] == "normalizer/data.pkl"
    theirs = vars(_raw_normalizer(official_file))
    mine = vars(_raw_normalizer(ours))
    assert list(mine) == list(theirs)
    for name, value in theirs.items():
        assert type(mine[name]) is type(value), name
        if isinstance(value, torch.Tensor):
            assert (mine[name].shape, mine[name].dtype) == (value.shape, value.dtype), name
    assert mine["id"] == 1234
    loaded = ref.load_normalizer(ours)
    assert 0.1 <= float(loaded.poses_std[3:].min()) and float(loaded.poses_std[3:].max()) <= 0.3


def _raw_normalizer(path: Path) -> object:
    with torch.serialization.safe_globals([(ref.Normalizer, "__main__.Normalizer")]):
        return torch.load(path, weights_only=True)


def test_wrong_normalizer_and_wrong_shapes_are_refused(tmp_path: Path, small_dir: Path) -> None:
    other = rm.make_normalizer_file(tmp_path / "other.pth", seed=99)
    with pytest.raises(WeightsError, match="normalizer_id"):
        ref.load_model_dir(small_dir, normalizer=other)
    bigger = rm.make_model_dir(tmp_path / "bigger", seed=5, **{**SMALL, "hidden_dim": 40})
    (bigger / "copy_config.json").write_text((small_dir / "copy_config.json").read_text())
    with pytest.raises(WeightsError, match="mismatched shapes") as info:
        ref.load_model_dir(bigger)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("via", ["os.system", "eval", "exec"])
def test_malicious_checkpoint_is_live_and_refused(tmp_path: Path, small_dir: Path, via: str) -> None:
    marker = tmp_path / "pwned"
    bad = rm.write_malicious_checkpoint(tmp_path / "model_prior.pth", f"touch {marker}", via=via)
    # The reference never runs it ...
    victim = tmp_path / "victim"
    victim.mkdir()
    for name in ("copy_config.json", "model.pth", "model_trans.pth", "normalizer_default.pth"):
        (victim / name).write_bytes((small_dir / name).read_bytes())
    (victim / "model_prior.pth").write_bytes(bad.read_bytes())
    with pytest.raises(WeightsError, match="model_prior.pth") as info:
        ref.load_model_dir(victim)
    assert via.split(".")[-1] in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists()
    # ... yet it is a real attack: a plain unpickler runs the command.
    torch.load(bad, weights_only=False)
    assert marker.exists()


# ---------------------------------------------------------------- schedules and the sequence loop


def test_respaced_timesteps_rule() -> None:
    assert ref.respaced_timesteps(200, 10) == [200, 178, 156, 134, 112, 89, 67, 45, 23, 1]
    assert ref.respaced_timesteps(200, 200) == list(range(200, 0, -1))
    assert ref.respaced_timesteps(200, 1) == [200]
    for steps in (2, 7, 20, 50, 199):
        taus = ref.respaced_timesteps(200, steps)
        assert len(taus) == steps and taus[0] == 200 and taus[-1] == 1
        assert all(a > b for a, b in zip(taus, taus[1:]))
    with pytest.raises(WeightsError):
        ref.respaced_timesteps(200, 201)


def test_ddpm_tables_are_float32_like_the_authors() -> None:
    tables = ref.ddpm_tables(200)
    assert tables.c1.dtype == torch.float32 and tables.sigma[1] == 0.0
    # The float32 build is what the fixture needs: c1[1] is visibly below 1.
    assert 0.9998 < float(tables.c1[1]) < 0.99990


@pytest.mark.parametrize("steps", [200, 50, 10, 3])
def test_respaced_ddpm_posterior_is_consistent(steps: int) -> None:
    # With x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps, one posterior step must land on the marginal
    # at the next visited step: mean sqrt(ab_s) x0, variance 1 - ab_s.
    sched = ref.DDPMScheduler(200, steps)
    ab = sched.tables.alpha_bars.double()
    for t, s in zip(sched.timesteps, sched.timesteps[1:] + [0]):
        c1, c2, sigma = (float(v) for v in sched._coefficients[t])
        # 2.5e-4: the authors' float32 tables miss the identity by 1.7e-4 at t = 1 (docs/authors-model.md §4).
        assert abs(c1 + c2 * float(ab[t]) ** 0.5 - float(ab[s]) ** 0.5) < 2.5e-4
        assert abs(sigma ** 2 + c2 ** 2 * (1 - float(ab[t])) - (1 - float(ab[s]))) < 2e-5


def test_ddim_step_follows_the_noise_direction() -> None:
    sched = ref.DDIMScheduler(200, 10)
    ab = sched.tables.alpha_bars
    x0, eps = torch.randn(1, 4, 63), torch.randn(1, 4, 63)
    for t, s in zip(sched.timesteps, sched.timesteps[1:] + [0]):
        x_t = ab[t].sqrt() * x0 + (1 - ab[t]).sqrt() * eps
        expected = ab[s].sqrt() * x0 + (1 - ab[s]).sqrt() * eps
        assert torch.allclose(sched.step(x0, t, x_t, torch.randn(1, 4, 63)), expected, atol=1e-4)


def test_window_starts_and_the_longer_output(small_dir: Path) -> None:
    models = ref.load_model_dir(small_dir)
    w, half = 20, 10
    assert ref.window_starts(20, w) == [0]
    assert ref.window_starts(50, w) == [0, 10, 20, 30]
    assert ref.window_starts(47, w) == [0, 10, 20, 27]  # last window shifted to F - W
    insole = np.abs(np.random.default_rng(0).normal(2.0, 1.0, (47, 50))).astype(np.float32)
    seq = ref.reconstruct_sequence(models, insole, seed=3, steps=4)
    assert seq.pred_normalized.shape == (w + 3 * half, 66)  # 50 rows for 47 frames: the quirk
    assert seq.global_joints.shape == (50, 22, 3)
    assert seq.noise_draws == 4 * (4 + 1)
    np.testing.assert_allclose(seq.global_joints[:, 0], np.cumsum(seq.pred_denormalized[:, :3], axis=0),
                               atol=1e-5)
    flat = ref.reconstruct_sequence(models, insole, seed=3, steps=4, vertical_th=True).pred_normalized
    small = np.abs(seq.pred_normalized[:, 1]) < 5.0
    assert small.any()
    np.testing.assert_array_equal(flat[:, 1], np.where(small, 0.0, seq.pred_normalized[:, 1]))
    np.testing.assert_array_equal(np.delete(flat, 1, axis=1), np.delete(seq.pred_normalized, 1, axis=1))
    with pytest.raises(WeightsError, match="frames"):
        ref.reconstruct_sequence(models, insole[:19])


def test_noise_sources_and_guidance(small_dir: Path) -> None:
    models = ref.load_model_dir(small_dir)
    insole = np.abs(np.random.default_rng(1).normal(2.0, 1.0, (35, 50))).astype(np.float32)
    runs = {}
    for w in (1.0, 1.7, 0.4):
        runs[w] = ref.reconstruct_sequence(models, insole, seed=7, w=w).pred_normalized
    # The same draws, recorded: a seeded generator's stream in the authors' shapes and order.
    generator = torch.Generator().manual_seed(7)
    draws = torch.cat([torch.randn((1, 20, 63), generator=generator) for _ in range(3 * 13)]).numpy()
    recorded = ref.reconstruct_sequence(models, insole, noise=draws, w=1.0)
    assert recorded.starts == [0, 10, 15] and recorded.noise_draws == 39
    np.testing.assert_array_equal(recorded.pred_normalized, runs[1.0])
    np.testing.assert_array_equal(runs[1.7], runs[1.0])  # w > 1 acts as 1
    assert np.abs(runs[0.4] - runs[1.0]).max() > 1e-3
    by_call = ref.reconstruct_sequence(models, insole, noise=lambda j, k: draws[j * 13 + k], w=0.4)
    np.testing.assert_array_equal(by_call.pred_normalized, runs[0.4])
    with pytest.raises(WeightsError, match="exhausted"):
        ref.reconstruct_sequence(models, insole, noise=draws[:20])


def test_reduced_step_samplers_run_and_differ(small_dir: Path) -> None:
    models = ref.load_model_dir(small_dir)
    c = np.random.default_rng(2).normal(0.0, 1.0, (20, 50)).astype(np.float32)
    full = ref.sample_window(models, c, seed=1)
    full_by_count = ref.sample_window(models, c, seed=1, steps=12)
    np.testing.assert_array_equal(full, full_by_count)
    ddpm4 = ref.sample_window(models, c, seed=1, steps=4)
    ddim4 = ref.sample_window(models, c, seed=1, steps=4, sampler="ddim")
    x_T = torch.randn((1, 20, 63), generator=torch.Generator().manual_seed(1))[0]
    ddim4_other_noise = ref.sample_window(models, c, steps=4, sampler="ddim",
                                          noise=lambda j, k: np.full((20, 63), 9.0) if k else x_T)
    np.testing.assert_array_equal(ddim4, ddim4_other_noise)  # DDIM uses only x_T
    assert np.abs(ddpm4 - ddim4).max() > 1e-3
    assert np.isfinite(ddpm4).all() and ddpm4.shape == (20, 63)
