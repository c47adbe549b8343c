"""`s2m batch`: a generated corpus with a damaged file, replayed locally, resumed, interrupted, on a Dask cluster."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import pytest

from firmware_bridge.synthetic import make_clip
from s2m_embedded.batch import BatchConfig, run_batch
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.session_file import SessionRecorder

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
TINY = model_config(hidden_dim=32, num_layers=1, transformer_n_heads=2, transformer_d_ff=64, diffusion_T=20)
OPTIONS = ["--steps", "2", "--quiet"]


def s2m(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def write_session(path: Path, seconds: float, seed: int) -> Path:
    """A synthetic walk as `s2m run --record` writes it (standing first, for the IMU calibration)."""
    clip = make_clip(segments=[("stand", 1.5), ("walk", seconds)], seed=seed)
    recorder = SessionRecorder(path, {"Port": "synthetic"})
    for sample in clip.samples():
        recorder.add(sample)
    recorder.close()
    return path


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> Dict[str, Path]:
    d = tmp_path_factory.mktemp("bundles")
    return {k: random_bundle(d / f"{k}.s2m.npz", TINY, seed=s, scale=0.2, random_normalizer=True)
            for k, s in (("a", 1), ("b", 2))}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("corpus")
    (d / "day2" / "lab").mkdir(parents=True)
    write_session(d / "walk0.txt", 3.0, 0)
    write_session(d / "day2" / "walk1.txt", 4.0, 1)
    write_session(d / "day2" / "lab" / "walk2.txt", 3.0, 2)
    good = (d / "walk0.txt").read_text(encoding="utf-8").splitlines(keepends=True)
    # damaged: the header of a session, then rows cut to pieces
    (d / "day2" / "damaged.txt").write_text("".join(good[:40]) + "".join(ln[: len(ln) // 3] + "\n"
                                                                         for ln in good[40:200]), encoding="utf-8")
    (d / "notes.md").write_text("not a recording\n", encoding="utf-8")
    return d


def summary(outdir: Path) -> Dict[str, dict]:
    doc = json.loads((outdir / "summary.json").read_text(encoding="utf-8"))
    return {Path(r["recording"]).name: r for r in doc["recordings"]}


def joints(path: Path) -> np.ndarray:
    with np.load(path) as z:
        return z["global_joints"]


def test_corpus_replayed_like_replay_damaged_reported_then_resumed(tmp_path, corpus, bundles):
    out = tmp_path / "out"
    done = s2m("batch", str(corpus), "-o", str(out), "--model", str(bundles["a"]), *OPTIONS)
    assert done.returncode == 1, done.stderr  # one recording failed, the others were written
    rows = summary(out)
    assert sorted(rows) == ["damaged.txt", "walk0.txt", "walk1.txt", "walk2.txt"]
    assert rows["damaged.txt"]["status"] == "failed" and "damaged.txt" in rows["damaged.txt"]["error"]
    for name, rel in (("walk0.txt", "walk0"), ("walk1.txt", "day2/walk1"), ("walk2.txt", "day2/lab/walk2")):
        r = rows[name]
        assert r["status"] == "ok", r
        assert r["frames"] >= 4 * 30 and r["duration_s"] == pytest.approx(r["frames"] / 30, abs=0.01)
        assert r["model_sha256"] and r["options"]["steps"] == 2
        assert r["skate_cm_s"] is not None and r["agreement_pct"] is not None
        assert r["insoles_distance_m"] > 1.0 and r["root_path_m"] is not None
        assert (out / f"{rel}.npz").is_file() and (out / f"{rel}.batch.json").is_file()
    assert not list(out.rglob("*.partial")) and not (out / "notes.npz").exists()
    csv_lines = (out / "summary.csv").read_text(encoding="utf-8").splitlines()
    assert csv_lines[0].startswith("recording,status,") and len(csv_lines) == 5
    assert "walk1.txt" in done.stdout and "damaged.txt" in done.stdout

    # the same numbers as `s2m replay` on the same file with the same options (single-threaded like a
    # batch worker: more threads sum in another order)
    single = tmp_path / "single.npz"
    rep = s2m("replay", str(corpus / "day2" / "walk1.txt"), "--model", str(bundles["a"]), "-o", str(single),
              "--threads", "1", *OPTIONS)
    assert rep.returncode == 0, rep.stderr
    np.testing.assert_array_equal(joints(single), joints(out / "day2" / "walk1.npz"))
    assert f"root path {rows['walk1.txt']['root_path_m']:.2f} m" in rep.stderr

    # a rerun skips what is done for this bundle and these options, retries the damaged one
    stamp = (out / "walk0.npz").stat().st_mtime_ns
    again = s2m("batch", str(corpus), "-o", str(out), "--model", str(bundles["a"]), *OPTIONS)
    assert again.returncode == 1 and "3 of 4 recordings already done" in again.stderr
    rows2 = summary(out)
    assert [rows2[n]["status"] for n in ("walk0.txt", "walk1.txt", "walk2.txt")] == ["skipped"] * 3
    assert rows2["walk1.txt"]["skate_cm_s"] == rows["walk1.txt"]["skate_cm_s"]
    assert (out / "walk0.npz").stat().st_mtime_ns == stamp
    # other options redo the work
    other = s2m("batch", str(corpus / "walk0.txt"), "-o", str(out), "--model", str(bundles["a"]), "--steps", "3",
                "--quiet")
    assert other.returncode == 0, other.stderr
    assert summary(out)["walk0.txt"]["status"] == "ok" and (out / "walk0.npz").stat().st_mtime_ns != stamp


def test_two_local_workers_give_the_same_outputs_and_compare_reports_differences(tmp_path, corpus, bundles):
    files = [str(corpus / "walk0.txt"), str(corpus / "day2" / "walk1.txt")]
    one, two = tmp_path / "one", tmp_path / "two"
    opts = {"steps": 2, "sampler": None, "w": None, "seed": None, "vertical_th": False, "contact": "on",
            "gain": None, "calibration": None, "skeleton": None}
    run_batch(files, BatchConfig(outdir=one, model=bundles["a"], options=opts, quiet=True))
    rows = run_batch(files, BatchConfig(outdir=two, model=bundles["a"], options=opts, jobs=2, quiet=True,
                                        compare=bundles["b"]))
    for name in ("walk0", "walk1"):
        np.testing.assert_array_equal(joints(one / f"{name}.npz"), joints(two / f"{name}.npz"))
    for r in rows:
        c = r["compare"]
        assert r["status"] == "ok" and c["joints_mean_cm"] > 0 and c["joints_max_cm"] >= c["joints_mean_cm"]
        assert c["compare_sha256"] != r["model_sha256"] and c["b_skate_cm_s"] is not None
    # a bundle against itself: no difference (the same noise on both)
    same = run_batch(files[:1], BatchConfig(outdir=tmp_path / "same", model=bundles["a"], options=opts,
                                            quiet=True, compare=bundles["a"]))
    assert same[0]["compare"]["joints_max_cm"] == 0.0 and same[0]["compare"]["skate_diff_cm_s"] == 0.0


def test_sigterm_mid_corpus_leaves_no_partial_outputs_and_a_summary(tmp_path, bundles):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    names: List[str] = []
    for i in range(6):
        write_session(corpus / f"w{i}.txt", 3.0, 10 + i)
        names.append(f"w{i}")
    out = tmp_path / "out"
    proc = subprocess.Popen([*CLI, "batch", str(corpus), "-o", str(out), "--model", str(bundles["a"]), "--steps", "2",
                             "--jobs", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not list(out.glob("*.batch.json")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    rows = summary(out)
    finished = {n for n in names if rows[f"{n}.txt"]["status"] == "ok"}
    assert finished and len(finished) < len(names)
    assert {rows[f"{n}.txt"]["status"] for n in set(names) - finished} == {"interrupted"}
    left = sorted(p.name for p in out.iterdir())
    expected = sorted(["summary.csv", "summary.json"] + [f"{n}.npz" for n in finished]
                      + [f"{n}.batch.json" for n in finished])
    assert left == expected  # no partial file, no output of an unfinished recording
    resumed = s2m("batch", str(corpus), "-o", str(out), "--model", str(bundles["a"]), "--steps", "2", "--quiet")
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(finished)} of 6 recordings already done" in resumed.stderr
    assert {r["status"] for r in summary(out).values()} <= {"ok", "skipped"}


def test_dask_local_cluster_same_outputs(tmp_path, corpus, bundles):
    distributed = pytest.importorskip("dask.distributed",
                                      reason="dask is missing: pip install -e .[cluster] (dask[distributed])")
    files = [str(corpus / "walk0.txt"), str(corpus / "day2" / "walk1.txt"), str(corpus / "day2" / "damaged.txt")]
    opts = {"steps": 2, "sampler": None, "w": None, "seed": None, "vertical_th": False, "contact": "on",
            "gain": None, "calibration": None, "skeleton": None}
    local = tmp_path / "local"
    run_batch(files[:2], BatchConfig(outdir=local, model=bundles["a"], options=opts, quiet=True))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        rows = run_batch(files, BatchConfig(outdir=tmp_path / "dask", model=bundles["a"], options=opts, quiet=True,
                                            scheduler=cluster.scheduler_address))
    by = {Path(r["recording"]).name: r for r in rows}
    assert by["damaged.txt"]["status"] == "failed" and by["walk0.txt"]["status"] == "ok"
    assert by["damaged.txt"]["error"].startswith(files[2])  # the user's path, not the worker's copy
    for name in ("walk0", "walk1"):
        np.testing.assert_array_equal(joints(local / f"{name}.npz"), joints(tmp_path / "dask" / f"{name}.npz"))
    assert by["walk1.txt"]["insoles_distance_m"] > 1.0
    assert not list((tmp_path / "dask").rglob("*.partial"))


def test_bad_arguments_one_line(tmp_path, bundles):
    for args, words in ((["nowhere", "-o", str(tmp_path / "o")], "no such recording"),
                        ([str(tmp_path), "-o", str(tmp_path / "o"), "--jobs", "0"], "--jobs"),
                        ([str(tmp_path), "-o", str(tmp_path / "o")], "no recordings found")):
        done = s2m("batch", *args, "--model", str(bundles["a"]))
        assert done.returncode == 2 and words in done.stderr and "Traceback" not in done.stderr
    assert os.path.isdir(tmp_path)
