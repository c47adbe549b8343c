"""The embedded default: the bundled demo model, `s2m demo`, and the training script's recipe."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, require_torch

from firmware_bridge import synthetic
from s2m_embedded import demo
from s2m_embedded.bvh import read_bvh
from s2m_embedded.errors import S2MError
from s2m_embedded.metrics import METRIC_NAMES
from s2m_embedded.model import load_model

MAX_BUNDLE_BYTES = 8 * 1024 * 1024


def _torch_free_env(tmp_path: Path) -> dict:
    """A user with nothing of their own: empty HOME, and `import torch` failing like on a board."""
    blocker = tmp_path / "no_torch"
    (blocker / "torch").mkdir(parents=True)
    (blocker / "torch" / "__init__.py").write_text("raise ImportError('torch is not installed on this board')\n")
    env = dict(os.environ)
    env.update(HOME=str(tmp_path / "home"), PYTHONPATH=str(blocker))
    (tmp_path / "home").mkdir()
    return env


def _s2m(args: list, cwd: Path, env: dict, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


# ---------------------------------------------------------------------------------- the bundle


def test_bundle_is_shipped_small_and_loads():
    path = demo.default_model_path()
    assert path.is_file(), f"{path} missing: train it with weights_tools/train_demo.py (TRAINING.md)"
    assert path.stat().st_size <= MAX_BUNDLE_BYTES
    model = load_model(path)
    cfg = model.config
    assert (cfg["hidden_dim"], cfg["num_layers"], cfg["input_T"], cfg["diffusion_T"]) == (128, 2, 100, 1000)
    assert model.manifest["normalizer_id"] == model.normalizer.id
    # Trained, not random: the insole conditioning moves the prediction well away from the unconditioned one.
    clip = synthetic.make_clip(4.0, 7)
    c = model.normalizer.normalize_insole(clip.insole[:100])[None]
    x = np.random.default_rng(0).standard_normal((1, 100, 63)).astype(np.float32)
    cond, uncond = model.denoise(x, 150, model.condition(c)), model.denoise(x, 150, None)
    assert np.abs(cond - uncond).mean() > 0.05


def test_bundle_is_in_package_data():
    """pyproject ships s2m_embedded/data/*, and git must not ignore the bundle."""
    rel = demo.default_model_path().relative_to(REPO)
    ignored = subprocess.run(["git", "check-ignore", "-q", str(rel)], cwd=REPO)
    assert ignored.returncode == 1, f"{rel} is git-ignored: it would not reach a fresh clone"
    assert 's2m_embedded = ["data/*"' in (REPO / "pyproject.toml").read_text()


# ---------------------------------------------------------------------------------- s2m demo


def test_s2m_demo_on_a_fresh_machine_without_torch(tmp_path):
    env = _torch_free_env(tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    proc = _s2m(["demo", "--seconds", "12", "--seed", "3"], work, env)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for name in METRIC_NAMES:
        assert name in out
    printed = {k: float(v) for k, v in
               (part.split()[:2] for part in out.split("metrics vs ground truth: ")[1].splitlines()[0].split(" · "))}
    folder = work / "s2m-demo"
    for name in demo.FILES:
        assert (folder / name).is_file(), out
    with np.load(folder / "demo.npz", allow_pickle=False) as npz:
        pred, truth = npz["global_joints"], npz["joints"]
        metrics = json.loads(str(npz["metrics"]))
        assert npz["insole"].shape == (360, 50)
    assert pred.shape == truth.shape == (360, 22, 3)
    for k in METRIC_NAMES:
        assert printed[k] == pytest.approx(metrics[k], abs=0.006)  # printed with 2 decimals
    # The BVH shows the walk: as many frames, and the hips cover most of the true path.
    skeleton, joints = read_bvh(folder / "demo.bvh")
    assert joints.shape == (360, 22, 3)
    travelled = demo.path_length(joints)
    assert 0.6 * demo.path_length(truth) < travelled < 1.4 * demo.path_length(truth)


@pytest.mark.parametrize("args, words", [
    (["--seed", "-1"], "seed -1"),
    (["--seconds", "2"], "--seconds 2"),
    (["--steps", "0"], "steps"),
])
def test_s2m_demo_refuses_bad_arguments_in_one_line(tmp_path, args, words):
    proc = _s2m(["demo", "-o", str(tmp_path / "out"), *args], tmp_path, dict(os.environ), timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr
    assert not (tmp_path / "out" / "demo.bvh").exists()


def test_demo_modules_do_not_import_torch():
    code = "import sys, s2m_embedded.cmd_demo, s2m_embedded.demo; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


# ---------------------------------------------------------------------------------- quality


def test_quick_quality_on_a_held_out_clip():
    """Loose bounds on a short clip; the real figures come from benchmarks/demo_quality.py."""
    model = demo.load_default_model()
    clip = demo.held_out_clip(10.0, 11, demo.demo_segments(10.0))
    r = demo.evaluate(model, clip, steps=10, seed=11)
    assert r.metrics["MPJPE_legs"] < 8.0  # about 4 cm measured
    assert r.metrics["MPJPE_legs"] < 0.6 * r.baseline["MPJPE_legs"]
    assert r.root_error_m < 0.15 * r.travelled_m


def test_held_out_seeds_are_plain_integers_below_2_32():
    assert demo.check_seed(0) == 0 and demo.check_seed(2**32 - 1) == 2**32 - 1
    for bad in (-1, 2**32):
        with pytest.raises(S2MError, match="seed"):
            demo.check_seed(bad)
    # A training clip's seed is a 3-word sequence: it never reproduces an integer-seeded clip.
    train = synthetic.make_clip(4.0, synthetic.dataset_seed(0, 0))
    held = synthetic.make_clip(4.0, 0)
    assert not np.allclose(train.poses66, held.poses66)


# ---------------------------------------------------------------------------------- training recipe


def test_rotation_turns_poses_and_accelerations_together():
    torch = require_torch()
    from weights_tools.train_demo import rotate_about_vertical

    clip = synthetic.make_clip(4.0, 5)
    poses = torch.from_numpy(clip.poses66[None, :100].copy())
    insole = torch.from_numpy(clip.insole[None, :100].copy())
    angle = torch.tensor([0.7])
    p_rot, c_rot = rotate_about_vertical(poses, insole, angle)
    # lengths, heights and everything in the IMU or insole frame stay; horizontal vectors turn by 0.7 rad
    vec, vec_rot = poses.reshape(1, 100, 22, 3), p_rot.reshape(1, 100, 22, 3)
    assert torch.allclose(vec.norm(dim=-1), vec_rot.norm(dim=-1), atol=1e-6)
    assert torch.equal(vec[..., 1], vec_rot[..., 1])
    heading = torch.atan2(vec[..., 0], vec[..., 2])
    heading_rot = torch.atan2(vec_rot[..., 0], vec_rot[..., 2])
    moved = vec[..., [0, 2]].norm(dim=-1) > 0.05
    turned = torch.remainder(heading_rot - heading + np.pi, 2 * np.pi) - np.pi
    assert torch.allclose(turned[moved], torch.tensor(0.7), atol=1e-4)
    for lo, hi in ((16, 19), (41, 44)):
        assert not torch.allclose(c_rot[..., lo:hi], insole[..., lo:hi])
        assert torch.allclose(c_rot[..., lo:hi].norm(dim=-1), insole[..., lo:hi].norm(dim=-1), atol=1e-6)
    untouched = [i for i in range(50) if not (16 <= i < 19 or 41 <= i < 44)]
    assert torch.equal(c_rot[..., untouched], insole[..., untouched])
    # turning back restores the window
    back, _ = rotate_about_vertical(p_rot, c_rot, -angle)
    assert torch.allclose(back, poses, atol=1e-6)


def test_train_demo_writes_the_authors_layout_and_a_bundle(tmp_path):
    require_torch()
    from weights_tools.torch_reference import load_model_dir

    out, bundle = tmp_path / "model", tmp_path / "tiny.s2m.npz"
    cmd = [sys.executable, "-m", "weights_tools.train_demo", "--out", str(out), "--bundle", str(bundle),
           "--clips", "2", "--clip-seconds", "4", "--steps", "3", "--batch", "2", "--hidden-dim", "16",
           "--d-ff", "32", "--window", "20", "--diffusion-T", "20", "--log-every", "1", "--seed", "9"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in ("copy_config.json", "model_prior.pth", "model.pth", "model_trans.pth", "normalizer_default.pth"):
        assert (out / name).is_file()
    ref = load_model_dir(out)  # strict keys and shapes, normalizer id == every checkpoint's
    assert ref.config["p_uncond"] == 0.2 and ref.dims.d == 16
    # the normalizer is the z-score of the training clips (seed split: dataset_seed(seed, i)), read
    # through the replay's own frame pipeline
    from weights_tools.train_demo import training_clip
    clips = [training_clip(4.0, 9, i) for i in range(2)]
    poses = np.concatenate([c.poses66 for c in clips])
    insole = np.concatenate([c.insole for c in clips])
    np.testing.assert_allclose(ref.normalizer.insoles_mean.numpy(), insole.mean(0), atol=1e-4, rtol=1e-5)
    std = poses.std(0)
    np.testing.assert_allclose(ref.normalizer.poses_mean.numpy(), poses.mean(0), atol=1e-5)
    np.testing.assert_allclose(ref.normalizer.poses_std.numpy(), np.where(std < 1e-6, 1.0, std), rtol=1e-4,
                               atol=1e-6)
    losses = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith('{"step"')]
    assert [row["step"] for row in losses] == [1, 2, 3]
    model = load_model(bundle)
    assert model.normalizer.id == ref.normalizer.id and model.window == 20


def test_train_demo_fine_tunes_a_bundle_keeping_its_weights_and_normalizer(tmp_path):
    require_torch()
    from s2m_embedded import bundle as bundle_format
    from s2m_embedded.random_bundle import model_config, random_bundle

    config = model_config(hidden_dim=16, transformer_d_ff=32, input_T=20, diffusion_T=20)
    start = random_bundle(tmp_path / "start.s2m.npz", config, seed=3, random_normalizer=True)
    # a random bundle's id is not the authors' hash of its statistics: give it the real one
    from weights_tools.torch_reference import authors_normalizer_id
    manifest, arrays = bundle_format.read(start)
    import torch
    stats = {k: torch.tensor(v, dtype=torch.float32) for k, v in manifest["normalizer"].items() if k != "id"}
    manifest["normalizer"]["id"] = manifest["normalizer_id"] = authors_normalizer_id(stats)
    bundle_format.write(start, {k: v for k, v in manifest.items() if k not in ("format", "version")}, arrays)

    out, tuned = tmp_path / "model", tmp_path / "tuned.s2m.npz"
    cmd = [sys.executable, "-m", "weights_tools.train_demo", "--out", str(out), "--bundle", str(tuned),
           "--init-bundle", str(start), "--clips", "2", "--clip-seconds", "4", "--steps", "2", "--batch", "2",
           "--hidden-dim", "16", "--d-ff", "32", "--window", "20", "--diffusion-T", "20", "--lr", "1e-12"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    after_manifest, after = bundle_format.read(tuned)
    assert after_manifest["normalizer_id"] == manifest["normalizer_id"]
    assert after_manifest["normalizer"]["insoles_std"] == pytest.approx(manifest["normalizer"]["insoles_std"])
    assert after_manifest["config"]["train_stage"] == 1
    # at lr 1e-12 two Adam steps move nothing visible: every weight came through the round trip
    for net in arrays:
        assert set(after[net]) == set(arrays[net])
        for key, value in arrays[net].items():
            np.testing.assert_allclose(after[net][key], value, atol=1e-9, err_msg=f"{net}/{key}")
    # another size is refused in one line
    bad = cmd[:]
    bad[bad.index("--hidden-dim") + 1] = "32"
    proc = subprocess.run(bad, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "differ from this run's" in proc.stderr and "Traceback" not in proc.stderr


def test_training_data_mixes_field_and_nominal_clips():
    require_torch()
    from weights_tools.train_demo import make_training_data, training_clip

    data = make_training_data(4, 4.0, 9)  # "mixed": clip i is a field clip unless i % 4 == 3
    for i in range(4):
        field = training_clip(4.0, 9, i, field=True)
        nominal = training_clip(4.0, 9, i, field=False)
        expected = nominal if i == 3 else field
        assert np.array_equal(data.insole[i], expected.insole), i
        assert not np.array_equal(field.insole, nominal.insole)


def test_train_demo_refuses_two_starting_points():
    require_torch()
    cmd = [sys.executable, "-m", "weights_tools.train_demo", "--out", "x", "--init", "a", "--init-bundle", "b"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "not allowed with" in proc.stderr
