"""The viewer page in a real browser: headless Chromium through the DevTools protocol (browser.py).

A demo file: the skeleton and the ground truth are drawn (pixels of a screenshot), frames advance,
and the contact and pressure shown are the file's at each frame. A live simulated session
(`s2m simulate` -> `s2m run --view --publish udp:// --publish osc://`): the page shows the poses the
session wrote, with the insoles' pressure and contact of those frames, while `s2m tail` reads the
same ring and the network sinks are received by sockets here. Skipped where chromium is missing.
Screenshots go to $S2M_VIEW_SHOTS when it names a folder.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import pytest
from browser import Browser, chromium, colour_counts, decode_png
from conftest import shared_path
from test_viewer import CLI, Served, demo  # noqa: F401 - the demo fixture

from s2m_embedded import osc
from s2m_embedded.viewer.clip import PRESSURE_COLUMNS

pytestmark = pytest.mark.skipif(chromium() is None, reason="chromium not installed: apt-get install chromium "
                                "chromium-driver (.ci/run does it as root)")
STATE = ("JSON.stringify({frame: s2mState.frame, seq: s2mState.seq, contact: s2mState.contact, "
         "pressure: s2mState.pressure, shown: s2mState.shown, received: s2mState.received, "
         "bones: s2mState.drawnBones, truth: s2mState.drawnTruthBones, cells: s2mState.drawnCells, "
         "ended: s2mState.ended, error: s2mState.error})")


def keep(png: bytes, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    path.write_bytes(png)
    if os.environ.get("S2M_VIEW_SHOTS"):
        shutil.copy(path, Path(os.environ["S2M_VIEW_SHOTS"]) / name)
    return path


def state(tab) -> Dict:
    return json.loads(tab.evaluate(STATE))


def test_demo_file_in_chromium(demo: Path, tmp_path: Path) -> None:  # noqa: F811
    npz = np.load(demo)
    contact, pressure = npz["contact"], npz["insole"][:, PRESSURE_COLUMNS]
    served = Served([*CLI, "view", str(demo), "--listen", "127.0.0.1:0"])
    browser = Browser()
    try:
        tab = browser.open(served.url)
        tab.wait_for("window.s2mState && s2mState.mode === 'file' && s2mState.draws > 3", 30)
        first = state(tab)
        assert first["error"] is None and first["bones"] == 21 and first["truth"] == 21
        time.sleep(1.0)
        assert state(tab)["frame"] != first["frame"]  # playing
        tab.evaluate("s2mPlay(false)")
        # the frames with the most and the fewest loaded contact groups
        busy, idle = int(np.argmax(contact.sum(1))), int(np.argmin(contact.sum(1)))
        assert contact[busy].sum() > contact[idle].sum()
        counts = {}
        for i in (busy, idle, len(contact) // 2):
            assert tab.evaluate(f"s2mSeek({i})") == i
            s = state(tab)
            assert s["frame"] == i and s["contact"] == contact[i].tolist()
            np.testing.assert_allclose(s["pressure"], pressure[i], atol=1e-4)
            assert s["cells"] == int((pressure[i] > 0).sum())  # a heat cell drawn for each loaded cell
            counts[i] = tab.evaluate("s2mMeasure()")
            png = tab.screenshot()
            shot = colour_counts(decode_png(png))
            assert shot["rec"] > 300 and shot["truth"] > 300, shot  # both skeletons drawn
            assert shot["heat"] > 10 * s["cells"], shot
            keep(png, tmp_path, f"view_file_{i}.png")
        assert counts[busy]["contact"] > counts[idle]["contact"], counts
    finally:
        browser.close()
        assert served.stop() == 0


def _collect_udp(sock: socket.socket, out: List[bytes], stop: threading.Event) -> None:
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            out.append(sock.recv(65536))
        except socket.timeout:
            continue


def test_live_session_in_chromium_with_network_sinks(tmp_path: Path) -> None:
    walk = shared_path("recordings", "opengo_walk_normal.txt")
    name = f"s2m_test_live_view_{os.getpid()}"
    udp, oscs = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s in (udp, oscs):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)  # a catch-up burst must not overflow it
        s.bind(("127.0.0.1", 0))
    got: Dict[str, List[bytes]] = {"udp": [], "osc": []}
    stop = threading.Event()
    listeners = [threading.Thread(target=_collect_udp, args=(s, got[k], stop), daemon=True)
                 for k, s in (("udp", udp), ("osc", oscs))]
    for t in listeners:
        t.start()
    sim = subprocess.Popen([*CLI, "simulate", str(walk), "--speed", "1", "--loop"], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True)
    device = sim.stdout.readline().strip()
    assert device.startswith("/dev/"), device
    out = tmp_path / "live.npz"
    tail = None
    browser = None
    served = None
    try:
        served = Served([*CLI, "run", "--port", device, "--steps", "2", "--ring", name, "--view", "127.0.0.1:0",
                         "--publish", f"udp://127.0.0.1:{udp.getsockname()[1]}",
                         "--publish", f"osc://127.0.0.1:{oscs.getsockname()[1]}", "-o", str(out),
                         "--duration", "14"])
        tail = subprocess.Popen([*CLI, "tail", name, "--from-start", "--wait", "30"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        browser = Browser()
        tab = browser.open(served.url)
        tab.wait_for("window.s2mState && s2mState.shown > 0", 40)
        samples = []
        for _ in range(16):
            samples.append(state(tab))
            time.sleep(0.25)
        png = tab.screenshot()
        keep(png, tmp_path, "view_live.png")
        shot = colour_counts(decode_png(png))
        assert shot["rec"] > 300, shot
        assert served.p.wait(timeout=60) == 0, "\n".join(served.lines)
        tail_out, tail_err = tail.communicate(timeout=30)
        assert tab.wait_for("s2mState.ended", 10)
    finally:
        stop.set()
        if browser is not None:
            browser.close()
        for p in (sim, tail):
            if p is not None and p.poll() is None:
                p.kill()
        if served is not None:
            served.stop()
    text = "\n".join(served.lines)
    assert "Traceback" not in text
    npz = np.load(out)
    F = len(npz["global_joints"])
    # the page showed the session's poses with their frames' pressure and contact
    seqs = [s["seq"] for s in samples]
    assert seqs == sorted(seqs) and len(set(seqs)) > 8 and samples[-1]["shown"] > samples[0]["shown"]
    for s in samples:
        i = s["seq"]
        np.testing.assert_allclose(s["pressure"], npz["insole"][i, PRESSURE_COLUMNS], atol=6e-3)
        assert s["contact"] == npz["contact"][i].tolist()
        assert s["bones"] == 21
    assert len({tuple(s["contact"]) for s in samples}) > 1  # contact changes with the data
    assert len({round(sum(s["pressure"][:16]), 1) for s in samples}) > 1  # so does the pressure
    # the other ring consumer got every pose; the sinks too, as the status line says
    assert len(tail_out.splitlines()) == F, tail_err
    for t in listeners:
        t.join(timeout=5)
    assert len(got["udp"]) == F and [json.loads(d)["seq"] for d in got["udp"]] == list(range(F))
    messages = [osc.parse(d) for d in got["osc"]]
    joints = np.array([a for addr, a in messages if addr == "/s2m/joints"], np.float32)
    np.testing.assert_array_equal(joints, npz["global_joints"].reshape(F, 66))
    status = [line for line in served.lines if "windows/s" in line and "udp://" in line]
    assert status and "osc://127.0.0.1" in status[-1] and "lost 0" in status[-1], text
    assert f"sent {F} poses, lost 0" in text
