"""Finite or refused: a model whose weights are finite but whose outputs overflow stops at the first
bad window with one line naming it, and leaves no output file; nothing non-finite is converted."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import crafted
import numpy as np

from s2m_embedded import bundle


def overflowing_bundle(path: Path, key: str = "model_trans/linear.weight", value: float = 3e38) -> Path:
    """The demo bundle with one weight set to a huge but finite float32 (load accepts it)."""
    manifest, arrays = bundle.read(crafted.DEMO_BUNDLE)
    net, _, name = key.partition("/")
    arrays[net][name] = np.full_like(arrays[net][name], value)
    core = {k: v for k, v in manifest.items() if k not in ("format", "version")}
    bundle.write(path, core, arrays)
    return path


def s2m(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "s2m_embedded.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=crafted.REPO, timeout=120)


def test_replay_stops_on_the_first_non_finite_window_and_writes_nothing(tmp_path: Path) -> None:
    insole = tmp_path / "walk.npz"
    rng = np.random.default_rng(0)
    np.savez(insole, insole=(rng.random((160, 50)) * 2).astype(np.float32))
    outs = [tmp_path / "o.npz", tmp_path / "o.jsonl", tmp_path / "o.bvh"]
    for key in ("model_trans/linear.weight", "model_prior/out_proj_body.weight"):
        model = overflowing_bundle(tmp_path / "over.s2m.npz", key)
        proc = s2m("replay", insole, "--model", model, "--steps", "2", "--quiet",
                   *[a for o in outs for a in ("-o", o)])
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert "window 0 (frames 0-" in lines[0] and "NaN or Inf" in lines[0], lines[0]
        assert "Warning" not in proc.stderr
        assert not [p for p in tmp_path.iterdir() if p.name.startswith("o.")], list(tmp_path.iterdir())


def test_load_model_refuses_a_non_finite_weight_and_a_zero_std(tmp_path: Path) -> None:
    names = ("nan_weight", "normalizer_std_zero", "normalizer_mean_1e300")
    cases = crafted.bundle_cases(tmp_path / "b", only=names)
    assert len(cases) == 3
    for _, case in cases:
        proc = s2m("info", case)
        assert proc.returncode == 2 and case.name in proc.stderr, proc.stderr
        assert "NaN or Inf" in proc.stderr or "zero or negative std" in proc.stderr, proc.stderr


def test_jsonl_lines_are_strict_json(tmp_path: Path) -> None:
    from s2m_embedded.outputs import jsonl_lines

    joints = np.zeros((2, 22, 3), np.float32)
    joints[1, 3, 0] = np.nan
    try:
        jsonl_lines(joints, np.zeros((2, 3), np.float32), np.zeros(2, np.uint32), np.zeros(2))
    except ValueError:
        pass
    else:
        raise AssertionError("a NaN joint was written as JSON")
    line = jsonl_lines(joints[:1], np.zeros((1, 3), np.float32), np.zeros(1, np.uint32), np.zeros(1))[0]
    def refuse(constant: str) -> None:
        raise AssertionError(f"JSON line holds {constant}")
    json.loads(line, parse_constant=refuse)
