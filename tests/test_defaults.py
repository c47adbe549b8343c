"""The sampling a bundle recommends, bundle names, thread counts: what a new user's commands do by default."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, require_torch

from s2m_embedded import S2MError, bundle, load_model
from s2m_embedded.demo import DEFAULT_STEPS, default_model_path
from s2m_embedded.kernels import available_cores
from s2m_embedded.random_bundle import random_bundle

TINY = {"input_dim": 50, "input_T": 20, "output_dim": 66, "hidden_dim": 32, "num_layers": 1,
        "transformer_n_heads": 2, "transformer_d_ff": 48, "diffusion_T": 40, "prediction_mode": "x0",
        "p_uncond": 0.2, "model_type": "transformer", "normalizer": "default"}


def s2m(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO)


def one_line_refusal(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random bundle (numpy only) without `defaults`, T = 40."""
    return random_bundle(tmp_path_factory.mktemp("defaults") / "tiny.s2m.npz", TINY)


@pytest.fixture(scope="module")
def walk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 s of model-ready insole frames (the tiny model's normalizer is mean 0, std 1)."""
    path = tmp_path_factory.mktemp("walk") / "walk.npz"
    np.savez(path, insole=np.random.default_rng(5).standard_normal((90, 50)).astype(np.float32))
    return path


def test_demo_bundle_recommends_the_steps_its_quality_table_used() -> None:
    manifest, _ = bundle.read(default_model_path())
    assert manifest["defaults"] == {"steps": DEFAULT_STEPS, "sampler": "ddpm"}
    assert DEFAULT_STEPS == 20
    proc = s2m("info", default_model_path(), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["defaults"] == {"steps": 20, "sampler": "ddpm", "recorded_in_bundle": True}
    assert "default steps  20 ddpm (recorded in the bundle" in s2m("info", default_model_path()).stdout


def test_bundle_without_defaults_falls_back_to_20_or_the_whole_chain(tiny: Path, tmp_path: Path) -> None:
    manifest, _ = bundle.read(tiny)
    assert "defaults" not in manifest
    assert bundle.recommended_sampling(manifest) == (20, "ddpm", False)
    short = random_bundle(tmp_path / "short.s2m.npz", {**TINY, "diffusion_T": 8})
    assert load_model(short, threads=1).default_steps == 8  # a chain shorter than 20: all of it
    assert "none recorded" in s2m("info", tiny).stdout


def test_rewrite_manifest_keeps_every_array_byte_for_byte(tiny: Path, tmp_path: Path) -> None:
    path = tmp_path / "copy.s2m.npz"
    path.write_bytes(tiny.read_bytes())
    bundle.rewrite_manifest(path, {"defaults": {"steps": 7, "sampler": "ddim"}})
    with zipfile.ZipFile(tiny) as a, zipfile.ZipFile(path) as b:
        names = [n for n in a.namelist() if not n.startswith(bundle.MANIFEST_KEY)]
        assert sorted(names) == sorted(n for n in b.namelist() if not n.startswith(bundle.MANIFEST_KEY))
        assert all(a.read(n) == b.read(n) for n in names)
    model = load_model(path, threads=1)
    assert (model.default_steps, model.default_sampler) == (7, "ddim")
    with pytest.raises(S2MError, match="default steps 41: give 1..40"):
        bundle.rewrite_manifest(path, {"defaults": {"steps": 41, "sampler": "ddpm"}})
    with pytest.raises(S2MError, match="default sampler 'euler'"):
        bundle.rewrite_manifest(path, {"defaults": {"steps": 4, "sampler": "euler"}})
    assert load_model(path, threads=1).default_steps == 7  # a refused rewrite leaves the file as it was


def test_replay_uses_the_bundle_default_unless_steps_is_given(tiny: Path, walk: Path, tmp_path: Path) -> None:
    path = tmp_path / "rec.s2m.npz"
    path.write_bytes(tiny.read_bytes())
    bundle.rewrite_manifest(path, {"defaults": {"steps": 3, "sampler": "ddim"}})
    out = tmp_path / "o.npz"
    proc = s2m("replay", walk, "--model", path, "--threads", "1", "--quiet", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert "x 3 steps (ddim" in proc.stderr, proc.stderr
    with np.load(out) as npz:
        config = json.loads(str(npz["config"]))
    assert (config["steps"], config["sampler"]) == (3, "ddim")
    proc = s2m("replay", walk, "--model", path, "--threads", "1", "--quiet", "--steps", "5", "--sampler", "ddpm")
    assert proc.returncode == 0 and "x 5 steps (ddpm" in proc.stderr, proc.stderr
    # no defaults recorded: 20 (the tiny chain has 40)
    proc = s2m("replay", walk, "--model", tiny, "--threads", "1", "--quiet")
    assert proc.returncode == 0 and "x 20 steps (ddpm" in proc.stderr, proc.stderr


def test_demo_and_bench_take_the_bundle_default(tiny: Path, tmp_path: Path) -> None:
    path = tmp_path / "rec.s2m.npz"
    path.write_bytes(tiny.read_bytes())
    bundle.rewrite_manifest(path, {"defaults": {"steps": 2, "sampler": "ddpm"}})
    proc = s2m("demo", "--model", path, "--seconds", "2", "-o", tmp_path / "demo", "--threads", "1")
    assert proc.returncode == 0, proc.stderr
    assert "2 ddpm steps" in proc.stdout, proc.stdout
    proc = s2m("bench", "--model", path, "--no-torch", "--offline-seconds", "2", "--threads", "1")
    assert proc.returncode == 0, proc.stderr
    assert "live       2 steps" in proc.stdout and "offline    2 steps" in proc.stdout, proc.stdout
    assert "200 steps" not in proc.stdout


def test_bench_help_shows_its_defaults() -> None:
    text = " ".join(s2m("bench", "--help").stdout.split())
    for words in ("default: 200,50,20,10", "default 60", "default 200", "default: all cores", "default 1"):
        assert words in text, (words, text)


def test_convert_records_defaults_and_checks_names(tmp_path: Path) -> None:
    require_torch()  # the converter needs no torch, but the model directory is written with it
    from weights_tools.random_model import make_model_dir

    d = make_model_dir(tmp_path / "m", hidden_dim=32, num_layers=1, transformer_n_heads=2, transformer_d_ff=48,
                       input_T=20, diffusion_T=10, seed=1)
    convert = [sys.executable, "-m", "weights_tools.convert", str(d)]
    run = lambda *a: subprocess.run([*convert, *map(str, a)], capture_output=True, text=True, cwd=REPO,  # noqa: E731
                                    timeout=120)
    out = tmp_path / "m.s2m.npz"
    proc = run("-o", out, "--default-steps", "4", "--default-sampler", "ddim")
    assert proc.returncode == 0 and "default 4 ddim steps" in proc.stdout, proc.stderr
    assert bundle.read(out)[0]["defaults"] == {"steps": 4, "sampler": "ddim"}
    one_line_refusal(run("-o", tmp_path / "m2.s2m.npz", "--default-steps", "11"), "default steps 11", "1..10")
    assert not (tmp_path / "m2.s2m.npz").exists()
    one_line_refusal(run("-o", tmp_path / "a.bvh"), "a.bvh", ".s2m.npz")
    assert not (tmp_path / "a.bvh").exists()
    one_line_refusal(run("-o", tmp_path / "m3.s2m.npz", "--default-sampler", "ddim"), "--default-steps")


def test_bundle_names_are_checked_by_extension(tiny: Path, walk: Path, tmp_path: Path) -> None:
    disguised = tmp_path / "a.bvh"
    disguised.write_bytes(tiny.read_bytes())  # a real bundle, misnamed: still refused by its name
    one_line_refusal(s2m("info", disguised), "a.bvh", ".s2m.npz")
    one_line_refusal(s2m("replay", walk, "--model", disguised), "a.bvh", ".s2m.npz")
    with pytest.raises(S2MError, match="s2m.npz"):
        bundle.write(tmp_path / "model.bvh", bundle.read(tiny)[0], bundle.read(tiny)[1])
    one_line_refusal(s2m("replay", walk, "--model", tiny, "-o", tmp_path / "out.txt"), "out.txt", ".bvh")


@pytest.mark.parametrize("threads", ["0", "-1", str(available_cores() + 1), "64"])
def test_threads_outside_the_cores_available_are_refused(tiny: Path, walk: Path, tmp_path: Path,
                                                         threads: str) -> None:
    if threads == "64" and available_cores() >= 64:
        pytest.skip("this machine has 64 cores")
    cores = str(available_cores())
    one_line_refusal(s2m("replay", walk, "--model", tiny, "--threads", threads), f"--threads {threads}", cores)
    one_line_refusal(s2m("demo", "--threads", threads, "-o", tmp_path / "d"), f"--threads {threads}")
    assert not (tmp_path / "d").exists()
    one_line_refusal(s2m("bench", "--no-torch", "--threads", threads), f"--threads {threads}")
    one_line_refusal(s2m("run", "--port", "socket://127.0.0.1:9", "--threads", threads), f"--threads {threads}")
    env_proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "replay", str(walk), "--model", str(tiny)],
                              capture_output=True, text=True, timeout=120, env={**os.environ, "S2M_THREADS": threads})
    one_line_refusal(env_proc, f"S2M_THREADS {threads}")


def test_demo_and_replay_treat_a_missing_folder_alike(tiny: Path, walk: Path, tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such"
    one_line_refusal(s2m("demo", "-o", missing / "dir"), f"folder {missing} does not exist; create it first")
    one_line_refusal(s2m("replay", walk, "--model", tiny, "-o", missing / "a.npz"),
                     f"folder {missing} does not exist; create it first")
    assert not (tmp_path / "no").exists()
    (tmp_path / "file").write_text("x")
    one_line_refusal(s2m("demo", "-o", tmp_path / "file"), "is a file")
