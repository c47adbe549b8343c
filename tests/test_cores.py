"""Cores chosen by measurement when nobody gave them, cached per machine; explicit choices win."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from s2m_embedded import cores
from s2m_embedded.kernels import available_cores

pytestmark = pytest.mark.skipif(available_cores() < 2, reason="one core: nothing to choose")


@pytest.fixture
def unchosen(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No S2M_THREADS, the cache in tmp_path; the bundle path."""
    monkeypatch.delenv("S2M_THREADS", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return Path(cores.__file__).parent / "data" / "demo.s2m.npz"


def test_the_faster_of_one_and_all_cores_is_kept_and_cached(unchosen: Path) -> None:
    from s2m_embedded.model import load_model

    m = load_model(unchosen)
    try:
        c = m.cores_choice
        assert c is not None and c["source"] == "measured" and c["one_ms"] > 0 and c["all_ms"] > 0
        faster = available_cores() if c["all_ms"] < c["one_ms"] else 1
        assert c["threads"] == faster == m.threads == m.execution.cores
        assert (m.parallel == "none") == (faster == 1)
    finally:
        del m
    cache = json.loads(cores.cache_path().read_text())
    (entry,) = cache["entries"].values()
    assert entry["threads"] == faster
    again = load_model(unchosen)
    assert again.cores_choice["source"] == "cached" and again.threads == faster


def test_a_damaged_cache_is_measured_again(unchosen: Path) -> None:
    from s2m_embedded.model import load_model

    path = cores.cache_path()
    path.parent.mkdir(parents=True)
    for junk in (b"\\x00\\xff not json", b'{"version": 1, "entries": {"x": 3}}', b"[]"):
        path.write_bytes(junk)
        m = load_model(unchosen)
        assert m.cores_choice["source"] == "measured"
        entries = json.loads(path.read_text())["entries"]  # replaced by a good one
        assert [e["threads"] for e in entries.values()] == [m.threads]


def test_threads_or_s2m_threads_skip_the_measurement(unchosen: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from s2m_embedded.model import load_model

    assert load_model(unchosen, threads=1).cores_choice is None
    monkeypatch.setenv("S2M_THREADS", "2")
    m = load_model(unchosen)
    assert m.cores_choice is None and m.threads == 2
    assert not cores.cache_path().exists()
