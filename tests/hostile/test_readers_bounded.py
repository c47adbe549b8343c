"""Crafted checkpoints, configs and bundles: each refused with one line naming the file, in bounded
time, and the parser's address space never grows by more than 200 MB (a limit set in the child)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Tuple

import crafted
import pytest

GROWTH_MB = 200
RUNNER = Path(__file__).with_name("run_cases.py")


def run_under_limit(kind: str, cases: List[Tuple[str, Path]], tmp_path: Path) -> Dict:
    listing = tmp_path / f"{kind}-cases.json"
    listing.write_text(json.dumps([(n, str(p)) for n, p in cases]))
    proc = subprocess.run([sys.executable, str(RUNNER), kind, str(listing), str(GROWTH_MB)],
                          capture_output=True, text=True, cwd=crafted.REPO,
                          timeout=120 + 0.25 * len(cases),  # S2M_FUZZ_CASES may ask for thousands
                          env={**os.environ, "PYTHONPATH": str(crafted.REPO), "OPENBLAS_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def assert_all_refused(report: Dict) -> None:
    bad = [r for r in report["results"] if r["outcome"] != "refused"]
    assert not bad, "\n".join(f"{r['name']}: {r['outcome']} {r['message']}" for r in bad)
    for r in report["results"]:
        assert "\n" not in r["message"], r
        assert r["path"] in r["message"] or Path(r["path"]).parent.name in r["message"], r
        assert r["seconds"] < 10, r
    growth_mb = (report["hwm_after_kb"] - report["rss_before_kb"]) / 1024
    assert growth_mb <= GROWTH_MB, growth_mb


def test_crafted_checkpoints_are_refused_within_bounds(tmp_path: Path) -> None:
    cases = crafted.checkpoint_cases(tmp_path / "ckpt")
    assert len(cases) >= 40
    assert_all_refused(run_under_limit("checkpoint", cases, tmp_path))


def test_crafted_configs_are_refused_within_bounds(tmp_path: Path) -> None:
    cases = crafted.config_cases(tmp_path / "cfg")
    assert len(cases) >= 18
    assert_all_refused(run_under_limit("config", cases, tmp_path))


@pytest.fixture(scope="module")
def bundle_cases(tmp_path_factory) -> List[Tuple[str, Path]]:
    return crafted.bundle_cases(tmp_path_factory.mktemp("bundles"))


def test_crafted_bundles_are_refused_within_bounds(bundle_cases: List[Tuple[str, Path]], tmp_path: Path) -> None:
    cases = bundle_cases
    assert len(cases) >= 40
    assert_all_refused(run_under_limit("bundle", cases, tmp_path))


def test_crafted_npz_recordings_are_refused_within_bounds(bundle_cases: List[Tuple[str, Path]],
                                                          tmp_path: Path) -> None:
    """`s2m replay X.npz` reads its input with the same bounded reader: the crafted bundles (none
    has an 'insole' array, most are hostile zips) are all refused, a FIFO without blocking."""
    renamed = []
    for n, p in bundle_cases:
        q = tmp_path / p.name.replace(".s2m.npz", ".npz")
        os.symlink(p, q)  # followed on open, as a user's symlink would be
        renamed.append((n, q))
    assert_all_refused(run_under_limit("recording", renamed, tmp_path))


def test_the_generated_valid_inputs_are_accepted(tmp_path: Path) -> None:
    """The generators write real formats: their unmodified outputs load (else every refusal above
    could be for the wrong reason)."""
    ckpt = crafted.valid_checkpoint(tmp_path / "ok.pth")
    demo = crafted.write_npz(tmp_path / "ok.s2m.npz", crafted.demo_members())
    report = run_under_limit("checkpoint", [("valid", ckpt)], tmp_path)
    assert report["results"][0]["outcome"] == "accepted", report
    report = run_under_limit("bundle", [("valid", demo)], tmp_path)
    assert report["results"][0]["outcome"] == "accepted", report
    from weights_tools import torch_zip
    sd = torch_zip.load(ckpt)
    assert sd["layer.weight"].tolist() == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    assert sd["layer.bias"].tolist() == [8, 9, 10, 11] and int(sd["normalizer_id"].reshape(())) == 7


@pytest.mark.parametrize("tool", ["convert", "info"])
def test_cli_refuses_with_one_line_and_exit_2(tool: str, tmp_path: Path) -> None:
    if tool == "convert":
        cases = crafted.config_cases(tmp_path / "cfg")
        picked = [p for n, p in cases if n in ("num_layers_1e7", "fifo", "nested_100k", "symlink_dev_zero")]
        argvs = [[sys.executable, "-m", "weights_tools.convert", str(p), "-o", str(tmp_path / "o.s2m.npz")]
                 for p in picked]
    else:
        picked = [p for _, p in crafted.bundle_cases(tmp_path / "b", only=(
            "manifest_a_list", "missing_normalizer_id", "sources_no_sha", "plain_npy", "member_not_npy", "fifo",
            "member_method_99"))]
        argvs = [[sys.executable, "-m", "s2m_embedded.cli", "info", str(p)] for p in picked]
    for argv in argvs:
        proc = subprocess.run(argv, capture_output=True, text=True, cwd=crafted.REPO, timeout=60)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, (argv, proc.stderr)
        assert argv[-1] in lines[0] or argv[-3] in lines[0], lines[0]
        assert not (tmp_path / "o.s2m.npz").exists()
