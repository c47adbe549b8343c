"""`s2m bench` end to end, small: every figure the issue asks for is printed and written."""
import json
import subprocess
import sys

from conftest import require_torch

from s2m_embedded.random_bundle import random_bundle

SMALL = {"input_dim": 50, "input_T": 20, "output_dim": 66, "hidden_dim": 32, "num_layers": 1,
         "transformer_n_heads": 2, "transformer_d_ff": 64, "diffusion_T": 10, "prediction_mode": "x0",
         "p_uncond": 0.2, "model_type": "transformer", "normalizer": "default"}


def _bench(tmp_path, *extra):
    model = random_bundle(tmp_path / "small.s2m.npz", SMALL)
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "bench", "--model", str(model),
                           "--steps", "10,2", "--offline-seconds", "3", "--offline-steps", "2",
                           "--torch-offline-steps", "2", "--json", str(out), *extra],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout, json.loads(out.read_text())


def test_bench_prints_live_offline_and_memory(tmp_path):
    text, res = _bench(tmp_path, "--no-torch")
    for steps in ("10", "2"):
        live = res["live"][steps]
        assert 0 < live["ms_per_step"] <= live["median_ms_per_step"]
        assert abs(live["rtf"] - live["s_per_window"] / (10 / 30)) < 1e-9  # hop = W/2 frames at 30 Hz
    off = res["offline"]["2"]
    assert off["frames"] == 90 and off["motion_s_per_s"] > 0  # 3 s at 30 Hz, on the hop grid (20 + 7 * 10)
    assert res["peak_rss_mb"] > 10
    assert "real-time factor" in text and "peak RSS" in text and "torch" not in res


def test_bench_runs_the_torch_reference_side_by_side(tmp_path):
    require_torch()
    text, res = _bench(tmp_path)
    for mode in ("authors", "hoisted"):
        tb = res["torch"][mode]
        assert set(tb["live"]) == {"10", "2"} and set(tb["offline"]) == {"2"}
        r = res["ratios"][mode]
        assert abs(r["live"]["10"] - tb["live"]["10"]["ms_per_step"] / res["live"]["10"]["ms_per_step"]) < 1e-9
        assert abs(r["offline"]["2"] - res["offline"]["2"]["motion_s_per_s"]
                   / tb["offline"]["2"]["motion_s_per_s"]) < 1e-9
    assert "as the authors' forward" in text and "x faster" in text


def test_bench_rounds_take_each_sides_best(tmp_path):
    require_torch()
    text, res = _bench(tmp_path, "--rounds", "2")
    assert len(res["rounds"]) == 2 and "round 2 of 2" in text
    for steps in ("10", "2"):
        per_round = [rd["live"][steps]["ms_per_step"] for rd in res["rounds"]]
        assert res["live"][steps]["ms_per_step"] == min(per_round)
        torch_rounds = [rd["torch"]["authors"]["live"][steps]["ms_per_step"] for rd in res["rounds"]]
        assert res["torch"]["authors"]["live"][steps]["ms_per_step"] == min(torch_rounds)
    assert res["offline"]["2"]["seconds"] == min(rd["offline"]["2"]["seconds"] for rd in res["rounds"])
    assert "each side's best of its rounds" in text
    # the compared offline runs are side by side in each round, in alternating order
    for rd, ratio in zip(res["rounds"], res["offline_ratio_per_round"]):
        assert ratio["2"] == rd["torch"]["authors"]["offline"]["2"]["seconds"] / rd["offline"]["2"]["seconds"]
    first, second = text.split("round 2 of 2")
    assert first.index("  offline    2 steps") < first.index("torch, authors' loop, offline")
    assert second.index("torch, authors' loop, offline") < second.index("  offline    2 steps")
    assert second.index("  offline    2 steps") < second.index("  live      10 steps")
    assert "each round's runs side by side" in text


def test_bench_refuses_zero_rounds(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "bench", "--rounds", "0", "--no-torch"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--rounds 0: give at least 1" in proc.stderr
    assert "Traceback" not in proc.stderr


def _onnx_step(tmp_path):
    """The small model's authors' step exported to ONNX, or skip (torch, onnx, onnxruntime)."""
    require_torch()
    from conftest import _missing
    for name in ("onnx", "onnxruntime"):
        try:
            __import__(name)
        except ImportError:
            _missing(f"{name} is not installed: pip install -e .[onnx] (S2M_REQUIRE_TORCH=1 makes this a failure)")
    from weights_tools import export_onnx
    model = random_bundle(tmp_path / "small.s2m.npz", SMALL)
    return export_onnx.export(export_onnx.load_reference(model), tmp_path / "small.onnx")


def test_bench_runs_onnx_runtime_in_alternating_rounds(tmp_path):
    graph = _onnx_step(tmp_path)
    text, res = _bench(tmp_path, "--no-torch", "--onnx", str(graph), "--rounds", "2")
    onnx, summary = res["onnx"], res["summary"]
    assert onnx["threads"] == res["threads"] and "torch" not in res
    for steps in ("10", "2"):
        ours, theirs = summary["numpy"]["live"][steps], onnx["live"][steps]
        assert ours["n"] == theirs["n"] == 2 * max(3, 600 // int(steps))  # every window of both rounds
        assert ours["best"] <= ours["median"] <= ours["p90"] and theirs["best"] <= theirs["median"] <= theirs["p90"]
        r = onnx["ratios"]["live"][steps]
        assert abs(r["median"] - ours["median"] / theirs["median"]) < 1e-9
        assert abs(r["p90"] - ours["p90"] / theirs["p90"]) < 1e-9
    assert set(onnx["one_core"]) == {"10"} and set(summary["numpy"]["one_core"]) == {"10"}
    per_round = onnx["ratios"]["offline_per_round"]["2"]
    for rd, ratio in zip(res["rounds"], per_round):
        assert ratio == rd["onnx_offline"]["2"] / rd["offline"]["2"]["seconds"]
    assert len(per_round) == 2
    # alternating: numpy's live window first in round 1, ONNX Runtime's in round 2
    first, second = text.split("round 2 of 2")
    assert first.index("  live      10 steps") < first.index("ONNX Runtime live   10 steps")
    assert second.index("ONNX Runtime live   10 steps") < second.index("  live      10 steps")
    assert first.index("numpy, one core") < first.index("ONNX Runtime, one thread")
    assert second.index("ONNX Runtime, one thread") < second.index("numpy, one core")
    assert "median and 90th percentile" in text and "(targets 0.65x, 0.75x)" in text


def test_bench_refuses_a_file_that_is_no_onnx_step(tmp_path):
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        from conftest import _missing
        _missing("onnxruntime is not installed: pip install -e .[onnx] (S2M_REQUIRE_TORCH=1 makes this a failure)")
    bad = tmp_path / "step.onnx"
    bad.write_bytes(b"\x08\x07garbage")
    model = random_bundle(tmp_path / "small.s2m.npz", SMALL)
    proc = subprocess.run([sys.executable, "-m", "s2m_embedded.cli", "bench", "--model", str(model), "--no-torch",
                           "--onnx", str(bad), "--steps", "2"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--onnx" in proc.stderr and "Traceback" not in proc.stderr
