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
    assert 1 <= s["cores_used"] <= s["cores_available"] <= (os.cpu_count() or 1)
    text = info("--system")
    assert text.returncode == 0 and f"BLAS {b['vendor']} ({b['threading']})" in text.stdout
    assert f"cores available {s['cores_available']}" in text.stdout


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
