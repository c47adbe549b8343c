"""Torch-free conversion of official-format model directories, and refusal of bad ones."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, require_torch

from weights_tools import torch_zip
from weights_tools.errors import WeightsError

S2M = [sys.executable, "-m", "s2m_embedded.cli"]  # the `s2m` command, whatever PATH holds

BLOCK_TORCH = "import sys; sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"


def run_convert(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "weights_tools.convert", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=120)


def assert_refused(proc: subprocess.CompletedProcess, *words: str) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line, got: {proc.stderr}"
    assert "Traceback" not in proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_fixture_converts_without_torch_and_matches_golden(official_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.s2m.npz"
    script = BLOCK_TORCH + textwrap.dedent(f"""
        import json, numpy as np
        import s2m_embedded, weights_tools, firmware_bridge
        from weights_tools.convert import main
        assert main([{str(official_dir)!r}, "-o", {str(out)!r}]) == 0
        from s2m_embedded import load_model
        m = load_model({str(out)!r})
        g = np.load({str(official_dir / "golden.npz")!r})
        cond = m.condition(g["step_c_norm"])
        err = {{"control_embeddings": float(np.abs(cond.embeddings - g["control_embeddings"]).max()),
               "trans_out": float(np.abs(m.displacement(g["step_c_norm"]) - g["trans_out"]).max())}}
        for t in (1, 100, 200):
            err[f"t{{t}}_cond"] = float(np.abs(m.denoise(g["step_x_t"], t, cond) - g[f"step_t{{t}}_cond"]).max())
            err[f"t{{t}}_uncond"] = float(np.abs(m.denoise(g["step_x_t"], t, None) - g[f"step_t{{t}}_uncond"]).max())
        import sys
        assert "torch" not in [k for k, v in sys.modules.items() if v is not None]
        print(json.dumps(err))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    errors = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(errors) == 8
    for key, e in errors.items():
        assert e <= 5e-5, (key, e)
    with np.load(out, allow_pickle=False) as npz:  # the bundle needs no pickle
        manifest = json.loads(bytes(npz["__manifest__"]))
    assert manifest["format"] == "s2m-bundle" and manifest["version"] == 1
    assert manifest["normalizer_id"] == 978802043294580788
    assert set(manifest["sources"]) >= {"model_prior.pth", "model.pth", "model_trans.pth", "normalizer_default.pth"}


def test_info_prints_config_counts_and_hash(official_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.s2m.npz"
    assert run_convert(official_dir, "-o", out).returncode == 0
    proc = subprocess.run([*S2M, "info", str(out), "--json"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["parameters"] == {"model_prior": 1401919, "model": 1619970, "model_trans": 622595}
    assert info["normalizer_id"] == 978802043294580788
    assert info["config"]["hidden_dim"] == 256 and info["bytes"] == out.stat().st_size
    import hashlib
    assert info["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()


# ---- bad input -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require_torch()
    from weights_tools.random_model import make_model_dir
    return make_model_dir(tmp_path_factory.mktemp("small"), hidden_dim=32, num_layers=1, transformer_n_heads=2,
                          transformer_d_ff=48, input_T=20, diffusion_T=10, seed=3)


def _copy_dir(src: Path, dst: Path) -> Path:
    import shutil
    shutil.copytree(src, dst)
    return dst


def _edit_checkpoint(path: Path, edit) -> None:
    torch = require_torch()
    sd = torch.load(path, weights_only=True)
    edit(sd, torch)
    torch.save(sd, path)


@pytest.mark.parametrize("via", ["os.system", "eval", "exec"])
def test_malicious_pickle_is_refused_and_never_runs(small_dir: Path, tmp_path: Path, via: str) -> None:
    from weights_tools.random_model import write_malicious_checkpoint
    d = _copy_dir(small_dir, tmp_path / "evil")
    marker = tmp_path / "pwned"
    write_malicious_checkpoint(d / "model_prior.pth", f"touch {marker}", via=via)
    proc = run_convert(d, "-o", tmp_path / "out.s2m.npz")
    expected = {"os.system": "posix.system", "eval": "builtins.eval", "exec": "builtins.exec"}[via]
    assert_refused(proc, "refused", expected, "model_prior.pth")
    assert not marker.exists()
    assert not (tmp_path / "out.s2m.npz").exists()


def test_other_globals_are_refused(tmp_path: Path) -> None:
    torch = require_torch()

    class Payload:  # any class of the saver's, even harmless-looking, is refused
        pass

    import __main__
    __main__.Payload = Payload
    Payload.__module__, Payload.__qualname__ = "__main__", "Payload"
    torch.save({"x": torch.zeros(2), "obj": Payload()}, tmp_path / "a.pth")
    with pytest.raises(WeightsError, match="__main__.Payload"):
        torch_zip.load(tmp_path / "a.pth")
    torch.save({"x": subprocess.Popen}, tmp_path / "b.pth", pickle_protocol=2)
    with pytest.raises(WeightsError, match="subprocess.Popen"):
        torch_zip.load(tmp_path / "b.pth")


def test_reader_matches_torch_for_strided_and_typed_tensors(tmp_path: Path) -> None:
    torch = require_torch()
    base = torch.arange(60, dtype=torch.float64).reshape(6, 10)
    sd = {"view": base[1:5, 2:9:3], "t": base.t(), "i64": torch.tensor([1, -2, 3]), "f16": torch.ones(3).half(),
          "scalar": torch.tensor(7.5), "bool": torch.tensor([True, False]), "i8": torch.tensor([-3], dtype=torch.int8)}
    torch.save(sd, tmp_path / "s.pth")
    got = torch_zip.load(tmp_path / "s.pth")
    for k, v in sd.items():
        np.testing.assert_array_equal(got[k], v.numpy(), err_msg=k)
        assert got[k].dtype == v.numpy().dtype, k


def test_truncated_zip(small_dir: Path, tmp_path: Path) -> None:
    d = _copy_dir(small_dir, tmp_path / "trunc")
    data = (d / "model.pth").read_bytes()
    (d / "model.pth").write_bytes(data[: len(data) // 2])
    line = assert_refused(run_convert(d, "-o", tmp_path / "o.s2m.npz"), "model.pth")
    assert "truncated" in line or "corrupt" in line


def test_legacy_format_is_unsupported(small_dir: Path, tmp_path: Path) -> None:
    torch = require_torch()
    d = _copy_dir(small_dir, tmp_path / "legacy")
    sd = torch.load(d / "model_trans.pth", weights_only=True)
    torch.save(sd, d / "model_trans.pth", _use_new_zipfile_serialization=False)
    assert_refused(run_convert(d, "-o", tmp_path / "o.s2m.npz"), "unsupported", "re-save it with a current torch")


def test_shape_and_key_problems_are_listed_together(small_dir: Path, tmp_path: Path) -> None:
    d = _copy_dir(small_dir, tmp_path / "shape")

    def edit(sd, torch):
        sd["left_leg_emb.weight"] = torch.zeros(32, 11)  # wrong shape
        del sd["out_proj_body.bias"]  # missing key
        sd["extra.weight"] = torch.zeros(1)  # unexpected key

    _edit_checkpoint(d / "model_prior.pth", edit)
    line = assert_refused(run_convert(d, "-o", tmp_path / "o.s2m.npz"))
    assert "left_leg_emb.weight is [32, 11], [32, 12] expected" in line
    assert "missing out_proj_body.bias" in line and "unexpected extra.weight" in line


def test_nan_weight(small_dir: Path, tmp_path: Path) -> None:
    d = _copy_dir(small_dir, tmp_path / "nan")

    def edit(sd, torch):
        sd["input_emb.2.weight"][3, 4] = float("nan")

    _edit_checkpoint(d / "model_trans.pth", edit)
    assert_refused(run_convert(d, "-o", tmp_path / "o.s2m.npz"), "model_trans: input_emb.2.weight holds NaN")


def test_normalizer_of_another_model(small_dir: Path, tmp_path: Path) -> None:
    require_torch()
    from weights_tools.random_model import make_normalizer_file
    other = make_normalizer_file(tmp_path / "normalizer_other.pth", id=12345)
    line = assert_refused(run_convert(small_dir, "-o", tmp_path / "o.s2m.npz", "--normalizer", other),
                          "normalizer id", "12345")
    assert "--normalizer" in line


def test_missing_file_and_not_a_checkpoint(small_dir: Path, tmp_path: Path) -> None:
    d = _copy_dir(small_dir, tmp_path / "missing")
    (d / "model.pth").unlink()
    assert_refused(run_convert(d, "-o", tmp_path / "o.s2m.npz"), "model.pth", "missing")
    (d / "model.pth").write_text("hello")
    assert_refused(run_convert(d, "-o", tmp_path / "o.s2m.npz"), "not a PyTorch checkpoint")


def test_runtime_refuses_truncated_or_foreign_bundles(official_dir: Path, tmp_path: Path) -> None:
    from s2m_embedded import S2MError, load_model
    out = tmp_path / "x.s2m.npz"
    assert run_convert(official_dir, "-o", out).returncode == 0
    data = out.read_bytes()
    (tmp_path / "cut.s2m.npz").write_bytes(data[: len(data) // 3])
    with pytest.raises(S2MError, match="truncated or not an s2m bundle"):
        load_model(tmp_path / "cut.s2m.npz")
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    with pytest.raises(S2MError, match="not an s2m bundle"):
        load_model(tmp_path / "foreign.npz")
    with zipfile.ZipFile(out) as z, zipfile.ZipFile(tmp_path / "v2.s2m.npz", "w") as w:
        for name in z.namelist():
            blob = z.read(name)
            if name == "__manifest__.npy":
                arr = np.load(__import__("io").BytesIO(blob))
                man = json.loads(bytes(arr))
                man["version"] = 99
                buf = __import__("io").BytesIO()
                np.save(buf, np.frombuffer(json.dumps(man).encode(), np.uint8))
                blob = buf.getvalue()
            w.writestr(name, blob)
    with pytest.raises(S2MError, match="format version 99"):
        load_model(tmp_path / "v2.s2m.npz")
    proc = subprocess.run([*S2M, "info", str(tmp_path / "cut.s2m.npz")], capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
