"""`s2m info --system`: the BLAS NumPy loaded and the cores, as a subprocess, on whatever BLAS this is."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import REPO

S2M = [sys.executable, "-m", "s2m_embedded.cli"]


def info(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*S2M, "info", *args], capture_output=True, text=True, cwd=REPO, timeout=60)


def test_system_names_the_blas_library_this_numpy_maps() -> None:
    proc = info("--system", "--json")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    b = s["blas"]
    assert b["vendor"] in ("openblas", "blis", "mkl", "reference", "unknown")
    if b["vendor"] != "unknown":
        assert os.path.isfile(b["library"]), b
    if b["vendor"] == "reference":  # the one-line warning names the fix
        assert b["threading"] == "single-threaded" and "libopenblas0-pthread" in s["warning"]
    else:
        assert s["warning"] is None
    assert b["controllable"] == (b["threads"] is not None)
    assert s["workers_possible"] == (b["controllable"] or b["threading"] == "single-threaded")
    assert 1 <= s["cores_available"] <= (os.cpu_count() or 1)
    assert s["cores_used"] == int(os.environ["S2M_THREADS"])  # conftest sets it
    text = info("--system")
    assert text.returncode == 0 and f"BLAS {b['vendor']} ({b['threading']})" in text.stdout
    assert f"cores available {s['cores_available']}" in text.stdout


def test_system_without_s2m_threads_shows_the_measured_choice(tmp_path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "S2M_THREADS"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    demo = [*S2M, "demo", "--seconds", "4", "--steps", "2", "-o", str(tmp_path / "d")]
    assert subprocess.run(demo, capture_output=True, text=True, cwd=REPO, timeout=300, env=env).returncode == 0
    proc = subprocess.run([*S2M, "info", "--system", "--json"], capture_output=True, text=True, cwd=REPO,
                          timeout=60, env=env)
    s = json.loads(proc.stdout)
    assert s["cores_used"] is None and s["cores_cache"].startswith(str(tmp_path))
    (choice,) = s["cores_measured"].values()
    assert choice["threads"] in (1, s["cores_available"]) and choice["one_ms"] > 0


def test_system_cores_follow_s2m_threads() -> None:
    env = {**os.environ, "S2M_THREADS": "1"}
    proc = subprocess.run([*S2M, "info", "--system", "--json"], capture_output=True, text=True, cwd=REPO,
                          timeout=60, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["cores_used"] == 1


def test_info_without_bundle_or_system_is_one_line() -> None:
    proc = info()
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--system" in proc.stderr and "Traceback" not in proc.stderr
