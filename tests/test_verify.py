"""`s2m verify MODEL_DIR BUNDLE`, run as a real subprocess on real model directories.

A correct bundle passes (official fixture, random models of other sizes); a bundle whose numbers
differ fails and names the network; a bundle of other files fails the sha256 check; unusable
inputs are one line and exit 2, and so is a missing torch.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import pytest
from conftest import REPO, require_torch, shared_path

from weights_tools.convert import convert
from weights_tools.errors import WeightsError
from weights_tools.verify import sequence_frames

SMALL = dict(hidden_dim=64, num_layers=1, transformer_n_heads=2, transformer_d_ff=96, input_T=40, diffusion_T=30)
OTHER = dict(hidden_dim=96, num_layers=3, transformer_n_heads=3, transformer_d_ff=128, input_T=24, diffusion_T=50)
FAST = ("--steps", "4", "--windows", "2")  # the sequence part of failure tests: a few steps is enough
BLOCK_TORCH = "import sys; sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"


def s2m_verify(*args: object, extra_code: str = "") -> subprocess.CompletedProcess:
    """`s2m verify ARGS` in a fresh interpreter; one thread each for torch and the runtime (2 cores
    shared with other tests: torch's spinning workers make 2 threads 4x slower there)."""
    code = extra_code + "import sys; from s2m_embedded.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, "verify", *map(str, args), "--threads", "1"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)


def verify_json(*args: object) -> Dict[str, Any]:
    proc = s2m_verify(*args, "--json")
    assert proc.returncode in (0, 1), proc.stderr
    report = json.loads(proc.stdout)
    assert proc.returncode == (0 if report["passed"] else 1)
    return report


def failed_stages(report: Dict[str, Any]) -> List[str]:
    return [c["stage"] for c in report["checks"] if not c["passed"]]


def one_line_error(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Dict[str, Path]:
    """A random model directory of the SMALL sizes and its correct bundle."""
    require_torch()
    from weights_tools.random_model import make_model_dir

    root = tmp_path_factory.mktemp("small")
    model_dir = make_model_dir(root / "model", seed=3, **SMALL)
    convert(model_dir, root / "model.s2m.npz")
    return {"root": root, "dir": model_dir, "bundle": root / "model.s2m.npz"}


# --- correct bundles pass ----------------------------------------------------------------------


def test_official_fixture_passes_with_recording(official_dir: Path, tmp_path: Path) -> None:
    require_torch()
    convert(official_dir, tmp_path / "official.s2m.npz")
    recording = shared_path("recordings", "opengo_walk_fast.txt")
    proc = s2m_verify(official_dir, tmp_path / "official.s2m.npz", "--insole", recording, "--steps", "10")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].split()[:2] == ["stage", "input"]
    rows = [line for line in lines[2:-1]]
    assert all(line.endswith("PASS") for line in rows), proc.stdout
    # random and recording inputs for each network, and the sequence on the recording, in mm
    for network in ("model.pth conditioning", "model_trans.pth displacement", "model_prior.pth denoise uncond",
                    "model_prior.pth+model.pth denoise cond"):
        assert any(network in r and " random " in r for r in rows), network
        assert any(network in r and " recording " in r for r in rows), network
    assert any(r.startswith("sources sha256 (5 files)") for r in rows)
    sequence = [r for r in rows if r.startswith("sequence global joints, mm")]
    assert len(sequence) == 1 and "3 windows x 10 steps" in sequence[0] and "recording" in sequence[0]
    assert lines[-1].startswith("verify: PASS")


@pytest.mark.parametrize("sizes,steps", [(SMALL, None), (OTHER, 12)], ids=["d64-L1-H2-W40-T30", "d96-L3-H3-W24-T50"])
def test_random_models_of_other_sizes_pass(sizes: Dict[str, int], steps: Optional[int], tmp_path: Path) -> None:
    require_torch()
    from weights_tools.random_model import make_model_dir
    from weights_tools.torch_reference import load_normalizer

    model_dir = make_model_dir(tmp_path / "model", seed=11, **sizes)
    convert(model_dir, tmp_path / "m.s2m.npz")
    # an .npz recording with room for 3 windows and 7 frames more; --windows 0 checks every frame:
    # 3 windows from the start, and 3 windows ending at the last frame
    W = sizes["input_T"]
    rng = np.random.default_rng(5)
    norm = load_normalizer(model_dir / "normalizer_default.pth")
    insole = norm.insoles_mean.numpy() + norm.insoles_std.numpy() * rng.standard_normal((2 * W + 7, 50))
    np.savez(tmp_path / "walk.npz", insole=insole.astype(np.float32))
    step_args = () if steps is None else ("--steps", steps)
    report = verify_json(model_dir, tmp_path / "m.s2m.npz", "--insole", tmp_path / "walk.npz", "--windows", "0",
                         "--seed", "4", *step_args)
    assert report["passed"], failed_stages(report)
    assert report["steps"] == (steps or sizes["diffusion_T"])  # the model's own T by default
    F = 2 * W + 7
    head, tail = report["checks"][-2:]
    assert head["stage"] == (f"sequence global joints, mm ({2 * W} frames 0..{2 * W - 1} of {F}, 3 windows x "
                             f"{report['steps']} steps)")
    assert tail["stage"] == (f"sequence global joints, mm ({2 * W} frames 7..{F - 1} of {F}, 3 windows x "
                             f"{report['steps']} steps)")
    for sequence in (head, tail):
        assert sequence["tolerance"] == 0.1 and sequence["max_abs"] <= 0.1
    numeric = [c for c in report["checks"] if c["max_abs"] is not None and c["stage"] != "normalizer statistics"]
    assert len(numeric) == 2 * 10 + 2
    assert all(0 < c["max_abs"] <= c["tolerance"] == 5e-5 for c in numeric if "sequence" not in c["stage"])
    if steps is None:  # a tolerance tighter than float32 rounding fails: the errors are real measurements
        strict = verify_json(model_dir, tmp_path / "m.s2m.npz", *FAST, "--tol-network", "1e-9")
        assert "model_prior.pth denoise uncond t=1" in failed_stages(strict)


def test_sequence_frames_keep_the_authors_loop_aligned() -> None:
    assert sequence_frames(284, 100, 0) == 250  # F - W a multiple of W/2
    assert sequence_frames(284, 100, 3) == 200
    assert sequence_frames(100, 100, 3) == 100
    with pytest.raises(WeightsError, match="99 frames"):
        sequence_frames(99, 100, 3)


# --- bundles that compute something else fail, naming the network ---------------------------

# network file -> (a tensor to perturb, stages that must fail, stages that must still pass)
PERTURBED = {
    "model_prior.pth": ("decoder_layers.0.linear1.weight", ["model_prior.pth denoise uncond t=15"],
                        ["model.pth conditioning embeddings", "model_trans.pth displacement"]),
    "model.pth": ("condition_emb_limu.2.weight", ["model.pth conditioning embeddings",
                                                  "model_prior.pth+model.pth denoise cond t=30"],
                  ["model_prior.pth denoise uncond t=30", "model_trans.pth displacement"]),
    "model_trans.pth": ("encoder.layers.0.linear2.weight", ["model_trans.pth displacement"],
                        ["model.pth conditioning embeddings", "model_prior.pth denoise uncond t=1"]),
}


@pytest.mark.parametrize("network", list(PERTURBED))
def test_checkpoint_perturbed_by_1e_3_fails_and_names_the_network(network: str, small: Dict[str, Path],
                                                                 tmp_path: Path) -> None:
    torch = require_torch()
    tensor, must_fail, must_pass = PERTURBED[network]
    tampered = tmp_path / "tampered"
    shutil.copytree(small["dir"], tampered)
    state = torch.load(tampered / network, weights_only=True)
    # ±1e-3 per element: a uniform shift can vanish in a following LayerNorm (it does in model_trans)
    signs = torch.randint(0, 2, state[tensor].shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
    state[tensor] += 1e-3 * signs
    torch.save(state, tampered / network)
    convert(tampered, tmp_path / "tampered.s2m.npz")

    proc = s2m_verify(small["dir"], tmp_path / "tampered.s2m.npz", *FAST)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    rows = {line.split("  ")[0].strip(): line for line in proc.stdout.splitlines()}
    for stage in must_fail:
        assert rows[stage].endswith("FAIL"), proc.stdout
    for stage in must_pass:
        assert rows[stage].endswith("PASS"), proc.stdout
    # provenance: only the perturbed file differs from MODEL_DIR
    assert rows["sources sha256"].endswith("FAIL")
    detail = next(line for line in proc.stdout.splitlines() if line.startswith("FAIL sources sha256"))
    assert f"{network} differs" in detail
    assert [n for n in PERTURBED if f"{n} differs" in detail] == [network]
    verdict = proc.stdout.strip().splitlines()[-1]
    assert verdict.startswith("verify: FAIL"), verdict
    assert re.search(rf"\(suspect {re.escape(network)}; also failed: sources sha256", verdict), verdict


def test_bundle_tampered_after_conversion_fails_on_numbers_alone(small: Dict[str, Path], tmp_path: Path) -> None:
    """An array edited inside the bundle: the manifest's sha256 still matches, the numbers do not."""
    with np.load(small["bundle"], allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    key = "model/decoder_layers.0.cross_attn.proj_k"  # keys only: the embeddings stay right
    arrays[key] = (arrays[key] + np.float32(1e-3)).astype(np.float32)
    np.savez(tmp_path / "edited.s2m.npz", **arrays)

    report = verify_json(small["dir"], tmp_path / "edited.s2m.npz", *FAST)
    networks_failed = [s for s in failed_stages(report) if not s.startswith("sequence")]
    assert len(networks_failed) == 4, networks_failed  # the conditioned denoiser at every t, nothing else
    assert all(s.startswith("model_prior.pth+model.pth denoise cond") for s in networks_failed)
    by_stage = {c["stage"]: c for c in report["checks"]}
    assert by_stage["sources sha256 (5 files)"]["passed"]
    assert by_stage["model.pth conditioning embeddings"]["passed"]
    assert report["suspects"] == ["model.pth"]  # the uncond passes clear model_prior.pth


def test_bundle_of_another_directory_fails_the_sha256_check(small: Dict[str, Path], tmp_path: Path) -> None:
    require_torch()
    from weights_tools.random_model import make_model_dir

    other = make_model_dir(tmp_path / "other", seed=4, **SMALL)  # same sizes, other weights
    convert(other, tmp_path / "other.s2m.npz")
    proc = s2m_verify(small["dir"], tmp_path / "other.s2m.npz", *FAST)
    assert proc.returncode == 1, proc.stderr
    detail = next(line for line in proc.stdout.splitlines() if line.startswith("FAIL sources sha256"))
    assert "the bundle was converted from other files" in detail
    for name in ("model_prior.pth", "model.pth", "model_trans.pth", "normalizer_default.pth", "copy_config.json"):
        assert f"{name} differs" in detail, detail

    # another model's sizes: provenance and config fail, and no numbers are compared
    bigger = make_model_dir(tmp_path / "bigger", seed=3, **OTHER)
    convert(bigger, tmp_path / "bigger.s2m.npz")
    report = verify_json(small["dir"], tmp_path / "bigger.s2m.npz")
    assert failed_stages(report) == ["sources sha256", "config sizes"]
    assert len(report["checks"]) == 2
    assert "hidden_dim 96 (bundle) vs 64 (MODEL_DIR)" in report["checks"][1]["detail"]


# --- unusable inputs: one line, exit 2 ---------------------------------------------------------


def test_without_torch_one_line_says_how_to_install(small: Dict[str, Path]) -> None:
    proc = s2m_verify(small["dir"], small["bundle"], extra_code=BLOCK_TORCH)
    one_line_error(proc, "pip install 's2m-embedded[parity]'", "torch==2.13.0")
    assert proc.stdout == ""


def test_unusable_inputs_are_one_line_errors(small: Dict[str, Path], tmp_path: Path) -> None:
    one_line_error(s2m_verify(tmp_path / "nowhere", small["bundle"]), "nowhere", "not a directory")
    (tmp_path / "junk.s2m.npz").write_text("not a bundle")
    one_line_error(s2m_verify(small["dir"], tmp_path / "junk.s2m.npz"), "junk.s2m.npz")
    one_line_error(s2m_verify(small["dir"], small["bundle"], "--steps", "31"), "--steps 31", "30")
    np.savez(tmp_path / "walk.npz", frames=np.zeros((80, 50), np.float32))
    one_line_error(s2m_verify(small["dir"], small["bundle"], "--insole", tmp_path / "walk.npz"),
                   "walk.npz", "'insole'")
    np.savez(tmp_path / "short.npz", insole=np.zeros((39, 50), np.float32))
    one_line_error(s2m_verify(small["dir"], small["bundle"], "--insole", tmp_path / "short.npz"),
                   "39 frames", "40")


def test_nan_in_a_bundle_is_refused_at_load_naming_the_array(small: Dict[str, Path], tmp_path: Path) -> None:
    with np.load(small["bundle"], allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["model_trans/linear.bias"] = np.full(3, np.nan, np.float32)
    np.savez(tmp_path / "nan.s2m.npz", **arrays)
    proc = s2m_verify(small["dir"], tmp_path / "nan.s2m.npz", *FAST)
    one_line_error(proc, "nan.s2m.npz", "model_trans/linear.bias holds NaN or Inf")
