"""`s2m view` and `--view`: the HTTP server, its clip and its live feed from a real ring, and the
page in headless Chromium (skipped with a reason where chromium is not installed)."""
from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import pytest
from browser import chromium

from s2m_embedded.cli import main
from s2m_embedded.outputs import FLAG_CONTACT_SHIFT
from s2m_embedded.ring import PoseWriter
from s2m_embedded.sequence import Motion
from s2m_embedded.viewer.clip import PRESSURE_COLUMNS, load_clip
from s2m_embedded.viewer.server import LiveFeed, PressureTap, ViewerServer

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
needs_chromium = pytest.mark.skipif(chromium() is None, reason="chromium not installed: apt-get install chromium "
                                    "chromium-driver (.ci/run does it as root)")
SHOTS = Path(os.environ.get("S2M_VIEW_SHOTS", "")) if os.environ.get("S2M_VIEW_SHOTS") else None


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("viewdemo")
    r = subprocess.run([*CLI, "demo", "-o", str(out), "--seconds", "8", "--steps", "2"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return out / "demo.npz"


class Served:
    """`s2m view` or `s2m run/replay --view` as a subprocess; its URL read from stderr."""

    def __init__(self, args: List[str], marker: str = "open http") -> None:
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: List[str] = []
        self.url = ""
        ready = threading.Event()

        def read() -> None:
            for line in self.p.stderr:
                self.lines.append(line.rstrip("\n"))
                found = re.search(r"open (http://\S+)", line)
                if found and not self.url:
                    self.url = found.group(1)
                    ready.set()
            ready.set()

        self._t = threading.Thread(target=read, daemon=True)
        self._t.start()
        ready.wait(60)
        assert self.url, "\n".join(self.lines)

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.terminate()
        rc = self.p.wait(timeout=30)
        self._t.join(timeout=5)
        return rc


def get(url: str) -> Tuple[int, str, bytes]:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, r.headers["Content-Type"], r.read()


# ---- file mode: the server and its clip --------------------------------------------------------

def test_view_serves_one_self_contained_page_and_the_clip(demo: Path) -> None:
    served = Served([*CLI, "view", str(demo), "--listen", "127.0.0.1:0"])
    try:
        assert served.url.startswith("http://127.0.0.1:")
        status, kind, page = get(served.url)
        assert status == 200 and kind.startswith("text/html")
        text = page.decode()
        # nothing fetched from elsewhere: no external script, style, font or image
        assert not re.search(r"""(src|href)\s*=\s*["'](https?:)?//""", text) and "@import" not in text
        assert "<script src" not in text
        meta = json.loads(get(served.url + "meta.json")[2])
        assert meta["mode"] == "file" and len(meta["parents"]) == 22 and len(meta["cells"]["x"]) == 16
        doc = json.loads(get(served.url + "clip.json")[2])
        npz = np.load(demo)
        F = len(npz["global_joints"])
        assert doc["frames"] == F
        np.testing.assert_allclose(np.reshape(doc["joints"], (F, 22, 3)), npz["global_joints"], atol=6e-5)
        np.testing.assert_allclose(np.reshape(doc["truth"], (F, 22, 3)), npz["joints"], atol=6e-5)
        np.testing.assert_allclose(np.reshape(doc["pressure"], (F, 32)), npz["insole"][:, PRESSURE_COLUMNS],
                                   atol=6e-4)
        assert np.reshape(doc["contact"], (F, 4)).tolist() == npz["contact"].tolist()
        with pytest.raises(urllib.error.HTTPError):
            get(served.url + "events")  # no live feed in file mode
    finally:
        assert served.stop() == 0
    assert "Traceback" not in "\n".join(served.lines)


def test_view_of_a_jsonl_file_has_contact_from_the_lines(tmp_path: Path, demo: Path) -> None:
    npz = np.load(demo)
    lines = [json.dumps({"frame": i, "t": i / 30, "flags": int(f), "root": j[0].tolist(), "joints": j.tolist(),
                         "contact": c.tolist(), "lock": [0, 0]})
             for i, (j, f, c) in enumerate(zip(npz["global_joints"], npz["flags"], npz["contact"]))]
    path = tmp_path / "poses.jsonl"
    path.write_text("\n".join(lines) + "\n")
    clip = load_clip(path)
    assert clip["pressure"] is None and clip["truth"] is None
    assert clip["contact"].tolist() == npz["contact"].tolist()


def _npz(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)
    return path


def test_bad_files_are_one_line_exit_2(tmp_path: Path, capsys) -> None:
    nan = np.zeros((5, 22, 3), np.float32)
    nan[3, 2, 1] = np.nan
    cases = {
        "missing.npz": (None, "no such file"),
        "notes.txt": ("hello", "unknown pose file type"),
        "insole.npz": (lambda p: _npz(p, insole=np.zeros((5, 50))), "no 'global_joints'"),
        "nan.npz": (lambda p: _npz(p, global_joints=nan), "non-finite value at frame 3"),
        "shape.npz": (lambda p: _npz(p, global_joints=np.zeros((5, 21, 3))), "[frames, 22, 3]"),
        "bad.jsonl": ('{"joints": [1, 2]}\n', "22 finite"),
        "zip.npz": ("PK not really", "truncated or not"),
    }
    for name, (content, expected) in cases.items():
        path = tmp_path / name
        if callable(content):
            content(path)
        elif content is not None:
            path.write_text(content)
        assert main(["view", str(path), "--listen", "127.0.0.1:0"]) == 2, name
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1, (name, err)
    r = subprocess.run([*CLI, "view", "x.npz", "--listen", "localhost:http"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "--listen localhost:http" in r.stderr and "Traceback" not in r.stderr


# ---- live mode: the feed from a real ring ------------------------------------------------------

def _sse(url: str, stop_after: int, timeout: float = 20.0) -> List[Dict]:
    """The poses an event-stream client gets until `stop_after` poses or the end event."""
    got: List[Dict] = []
    with urllib.request.urlopen(url, timeout=timeout) as r:
        assert r.headers["Content-Type"] == "text/event-stream"
        event = None
        for raw in r:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                if event == "end":
                    return got
                got += json.loads(line[6:])["poses"]
                if len(got) >= stop_after:
                    return got
            elif not line:
                event = None
    return got


def test_live_feed_serves_every_browser_and_a_stalled_one_slows_nothing() -> None:
    name = f"s2m_test_view_{os.getpid()}"
    n = 3000
    tap = PressureTap()
    with PoseWriter(name, 8192, fps=30.0) as ring:
        feed = LiveFeed(name, tap=tap, poll_s=0.002, client_queue=1024)
        server = ViewerServer("127.0.0.1", 0, title="test", feed=feed).start()
        feed.start()
        base = f"http://127.0.0.1:{server.port}/"
        try:
            # a browser that connects and never reads: its socket buffers fill, its queue drops the oldest
            stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
            stalled.connect(("127.0.0.1", server.port))
            stalled.sendall(b"GET /events HTTP/1.0\r\n\r\n")
            results: Dict[str, List[Dict]] = {}
            readers = [threading.Thread(target=lambda k=k: results.__setitem__(k, _sse(base + "events", n)))
                       for k in ("a", "b")]
            for r in readers:
                r.start()
            deadline = time.monotonic() + 10
            while server.clients < 3 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert server.clients == 3
            rng = np.random.default_rng(1)
            write_s = []
            for start in range(0, n, 50):  # a window's poses at a time, as s2m run writes them
                j = rng.normal(size=(50, 22, 3)).astype(np.float32)
                insole = rng.uniform(0, 20, size=(50, 50)).astype(np.float32)
                flags = (np.arange(50, dtype=np.uint32) % 16) << np.uint32(FLAG_CONTACT_SHIFT)
                m = Motion(j, j[:, 0].copy(), np.zeros((50, 21, 3), np.float32), np.zeros((50, 66), np.float32),
                           start=start)
                tap.write(m, np.zeros(50), flags, insole)
                t0 = time.perf_counter()
                ring.write_many(j, j[:, 0], np.arange(start, start + 50) / 30.0, flags)
                write_s.append(time.perf_counter() - t0)
                time.sleep(0.02)  # 2500 poses/s: 80 x real time
                if start == 1500:
                    last_j, last_p, last_f = j[-1], insole[-1, PRESSURE_COLUMNS], flags[-1]
            stalled_dropped = max(q.dropped for q in list(feed.clients))
        finally:
            ring.close()  # the end of the stream for every browser
            for r in readers:
                r.join(timeout=30)
            stalled.close()
    try:
        # the writer never waited for a browser (the machine is shared: a median, and a loose maximum)
        assert np.median(write_s) < 0.002 and max(write_s) < 0.5, (np.median(write_s), max(write_s))
        assert stalled_dropped > 0  # the stalled browser lost its oldest poses, the others none
        for k in ("a", "b"):
            got = results[k]
            assert [g["seq"] for g in got] == list(range(n)), k  # every pose, in order
            pose = got[1549]
            np.testing.assert_allclose(np.reshape(pose["j"], (22, 3)), last_j, atol=6e-4)  # mm
            np.testing.assert_allclose(pose["p"], last_p, atol=6e-3)
            assert pose["c"] == [(int(last_f) >> (FLAG_CONTACT_SHIFT + i)) & 1 for i in range(4)]
        deadline = time.monotonic() + 10
        while server.clients and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.clients == 0 and feed.ended and not feed.is_alive()
    finally:
        server.close()
