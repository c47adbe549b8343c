"""Worker processes (s2m_embedded/parallel/processes.py): real forks, real pipes, real signals."""
from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from test_bench import SMALL

from s2m_embedded import S2MError, load_model
from s2m_embedded.random_bundle import random_bundle

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="worker processes need os.fork")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "State:\tZ" not in f.read()  # a zombie has ended
    except FileNotFoundError:
        return False


def _gone(pid: int, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.02)
    return False


# 3 x 64 token rows per window: enough rows that a single window is split between processes
WIDE = dict(SMALL, input_T=64, num_layers=2)


@pytest.fixture(scope="module")
def small_path(tmp_path_factory):
    return random_bundle(tmp_path_factory.mktemp("w") / "m.s2m.npz", WIDE)


def _inputs(model, B: int = 1, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((B, model.window, 63)).astype(np.float32)
    c = rng.standard_normal((B, model.window, 50)).astype(np.float32)
    return x, model.condition(c)


def test_a_live_window_split_over_processes_equals_one_process(small_path):
    one = load_model(small_path, threads=1)
    two = load_model(small_path, threads=2, parallel="processes")
    x, cond = _inputs(one)
    for keep_from in (0, one.window // 2):
        jobs = two.execution.workers.jobs
        ref = one.denoise(x, 7, cond, keep_from=keep_from)
        got = two.denoise(x, 7, cond, keep_from=keep_from)  # B = 1: token rows split, a meeting per layer
        assert two.execution.workers.jobs == jobs + 1
        assert np.abs(got - ref).max() < 1e-5
        assert np.abs(got[:, keep_from:]).min() > 0


def test_workers_end_with_the_model(small_path):
    model = load_model(small_path, threads=3, parallel="processes")
    pids = [c.pid for c in model.execution.workers.children]
    assert len(pids) == 2 and all(_alive(p) for p in pids)
    del model
    gc.collect()
    assert all(_gone(p) for p in pids)


def test_a_killed_worker_is_reported_and_the_call_still_succeeds(small_path):
    one = load_model(small_path, threads=1)
    model = load_model(small_path, threads=2, parallel="processes")
    x, cond = _inputs(one)
    pid = model.execution.workers.children[0].pid
    os.kill(pid, signal.SIGKILL)  # what the kernel's OOM killer does
    assert _gone(pid)
    with pytest.warns(RuntimeWarning, match=f"worker process {pid} ended unexpectedly; the model continues"):
        got = model.denoise(x, 5, cond)  # redone in this process: nothing of the broken call is kept
    assert np.abs(got - one.denoise(x, 5, cond)).max() < 1e-5
    assert model.execution.workers.children == []
    assert np.abs(model.denoise(x, 4, cond) - one.denoise(x, 4, cond)).max() < 1e-5  # and so on, silently


def test_workers_hold_none_of_the_parents_files(small_path):
    """A serial port or pipe the parent opened before loading must close when the parent closes it."""
    r, w = os.pipe()
    model = load_model(small_path, threads=2, parallel="processes")
    os.close(w)
    os.set_blocking(r, False)
    assert os.read(r, 1) == b""  # EOF: no worker kept the write end open
    os.close(r)
    assert _alive(model.execution.workers.children[0].pid)


def test_workers_exit_when_the_parent_dies(small_path, tmp_path):
    code = (
        "import os, sys\n"
        "from s2m_embedded import load_model\n"
        f"m = load_model({str(small_path)!r}, threads=2, parallel='processes')\n"
        "print(m.execution.workers.children[0].pid, flush=True)\n"
        "os.kill(os.getpid(), 9)\n"  # no cleanup of any kind
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    pid = int(proc.stdout.split()[0])
    assert _gone(pid)  # it read EOF on its pipe and left


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_are_left_to_the_parent(small_path, sig):
    """A terminal's Ctrl-C and a service manager's SIGTERM signal the whole process group; workers
    ignore them (the parent flushes and ends them), so the signal straight to a worker leaves it serving."""
    model = load_model(small_path, threads=2, parallel="processes")
    pid = model.execution.workers.children[0].pid
    os.kill(pid, sig)
    time.sleep(0.2)
    assert _alive(pid)
    x, cond = _inputs(model)
    jobs = model.execution.workers.jobs
    assert np.abs(model.denoise(x, 3, cond) - load_model(small_path, threads=1).denoise(x, 3, cond)).max() < 1e-5
    assert model.execution.workers.jobs == jobs + 1


def test_an_unknown_parallel_mode_is_refused(small_path):
    with pytest.raises(S2MError, match="parallel mode 'gpu' unknown; use one of processes, threads"):
        load_model(small_path, threads=2, parallel="gpu")


def test_calls_split_by_whole_windows_only_when_that_is_equal_work():
    from s2m_embedded.parallel import Share, plan

    windows = plan(6, 300, 6, 50, 2)  # six conditioned windows on two cores: three each, no meetings
    assert [(s.window_slice, s.row_slice(300), s.by_rows) for s in windows] == [
        (slice(0, 3), slice(0, 300), False), (slice(3, 6), slice(0, 300), False)]
    live = plan(1, 300, 1, 50, 2)  # one live window: token rows of it, a meeting per layer
    assert [(s.window_slice, s.row_slice(300), s.by_rows) for s in live] == [
        (slice(0, 1), slice(0, 150), True), (slice(0, 1), slice(150, 300), True)]
    wanted = np.arange(150)
    assert np.array_equal(np.concatenate([s.part_of(wanted) for s in live]), wanted)
    assert all(s.by_rows for s in plan(2, 300, 1, 0, 2))  # a guided pair: its conditioned half costs more
    assert len(plan(1, 60, 1, 0, 4)) == 1  # too few rows to share
    for s in windows + live:
        assert Share.unpack(s.pack()) == s  # what a worker process receives is what was planned
