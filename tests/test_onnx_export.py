"""The authors' step exported to ONNX (weights_tools/export_onnx.py) against the NumPy runtime's step.

A bundle of random weights at a small config, exported from the project's PyTorch reference,
run by ONNX Runtime, and compared with the NumPy model's condition + denoise and the DDPM update.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, _missing, require_torch

from s2m_embedded.model import load_model
from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle

SMALL = dict(AUTHORS_CONFIG, hidden_dim=64, num_layers=2, transformer_n_heads=2, transformer_d_ff=96,
             input_T=40, diffusion_T=30)
RTOL = 1e-5  # largest difference over the largest value


def _require_ort():
    require_torch()
    for name in ("onnx", "onnxruntime"):
        try:
            __import__(name)
        except ImportError:
            _missing(f"{name} is not installed: pip install -e .[onnx] (S2M_REQUIRE_TORCH=1 makes this a failure)")
    import onnxruntime
    return onnxruntime


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    ort = _require_ort()
    from weights_tools import export_onnx
    root = tmp_path_factory.mktemp("onnx")
    path = random_bundle(root / "small.s2m.npz", SMALL, seed=3, random_normalizer=True)
    refm = export_onnx.load_reference(path)
    graphs = {h: export_onnx.export(refm, root / f"step{'-hoisted' if h else ''}.onnx", hoisted=h) for h in (0, 1)}
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sessions = {h: ort.InferenceSession(str(g), so, providers=["CPUExecutionProvider"]) for h, g in graphs.items()}
    return load_model(path, threads=1), sessions, graphs


def _rel(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.abs(got - want).max() / np.abs(want).max())


@pytest.mark.parametrize("t", [1, 17, 30])
def test_step_matches_numpy(exported, t) -> None:
    m, sessions, _ = exported
    rng = np.random.default_rng(t)
    W = m.window
    x, z = (rng.standard_normal((1, W, 63)).astype(np.float32) for _ in range(2))
    c = rng.standard_normal((1, W, 50)).astype(np.float32)
    coef = np.array([0.3, 0.65, 0.05], np.float32)
    cond = m.condition(c)
    want_x0 = m.denoise(x, t, cond)
    want_next = coef[0] * want_x0 + coef[1] * x + coef[2] * z
    x_next, x0 = sessions[0].run(None, {"x": x, "t": np.array([t]), "c": c, "z": z, "coef": coef})
    assert x0.shape == (1, W, 63)
    assert _rel(x0, want_x0) <= RTOL
    assert _rel(x_next, want_next) <= RTOL
    # the hoisted graph takes the embeddings the NumPy conditioner computed
    h_next, h_x0 = sessions[1].run(None, {"x": x, "t": np.array([t]), "emb": cond.embeddings, "z": z, "coef": coef})
    assert _rel(h_x0, want_x0) <= RTOL
    assert _rel(h_next, want_next) <= RTOL


def test_step_depends_on_insoles_and_t(exported) -> None:
    """A graph that ignored the insoles or the noise level (constants folded wrongly) fails here."""
    m, sessions, _ = exported
    rng = np.random.default_rng(0)
    W = m.window
    x, z = (rng.standard_normal((1, W, 63)).astype(np.float32) for _ in range(2))
    c = rng.standard_normal((1, W, 50)).astype(np.float32)
    coef = np.array([1.0, 0.0, 0.0], np.float32)
    run = sessions[0].run
    base = run(None, {"x": x, "t": np.array([5]), "c": c, "z": z, "coef": coef})[1]
    other_t = run(None, {"x": x, "t": np.array([25]), "c": c, "z": z, "coef": coef})[1]
    other_c = run(None, {"x": x, "t": np.array([5]), "c": 3 * c + 2, "z": z, "coef": coef})[1]
    assert np.abs(base - other_t).max() > 1e-3
    assert np.abs(base - other_c).max() > 1e-3


def test_cli_bad_source(tmp_path) -> None:
    _require_ort()
    out = tmp_path / "x.onnx"
    bad = tmp_path / "broken.s2m.npz"
    bad.write_bytes(b"not a bundle")
    proc = subprocess.run([sys.executable, "-m", "weights_tools.export_onnx", str(bad), str(out)],
                          capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob("*.part"))
