"""Headless Chromium driven through the DevTools protocol over a pipe (standard library only).

`Browser.open(url)` starts Debian's `chromium` with `--remote-debugging-pipe` (commands on fd 3,
replies on fd 4, JSON texts ended by NUL), opens the page in a new tab and returns a `Tab` whose
`evaluate()` runs JavaScript in it and whose `screenshot()` returns a PNG. `decode_png` reads the
PNG back to RGB pixels with zlib, so the tests need no imaging library.
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import struct
import subprocess
import tempfile
import threading
import time
import zlib
from typing import Any, Dict, Optional

import numpy as np

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--remote-debugging-pipe", "--window-size=1000,650", "--hide-scrollbars"]


def chromium() -> Optional[str]:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One Chromium process; a start whose pipe closes before it answers is retried (a fresh profile)."""

    STARTS = 3

    def __init__(self) -> None:
        exe = chromium()
        if exe is None:
            raise RuntimeError("chromium not installed")
        for attempt in range(1, self.STARTS + 1):
            self._start(exe)
            try:
                self.send("Browser.getVersion", timeout=30)
                return
            except (RuntimeError, TimeoutError) as e:
                log = self._log_tail()
                self.close()
                if attempt == self.STARTS:
                    raise RuntimeError(f"chromium did not start in {self.STARTS} tries: {e}; log: {log}") from e

    def _start(self, exe: str) -> None:
        self.profile = tempfile.mkdtemp(prefix="s2m-chromium-")
        self._log = open(os.path.join(self.profile, "stderr.log"), "wb")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def wire() -> None:  # in the child: the pipes as fds 3 and 4, as --remote-debugging-pipe expects
            # Via two fds above both pipe ends and above 4: a pipe end may already be 3 or 4 (and dup2
            # onto itself keeps CLOEXEC), and a staging fd must never be the other pipe end, which
            # dup2 would silently replace (Chromium then holds no write end and the pipe closes).
            high = max(to_child_r, from_child_w, 4) + 1
            os.dup2(to_child_r, high)
            os.dup2(from_child_w, high + 1)
            os.dup2(high, 3)
            os.dup2(high + 1, 4)

        # Nothing else of this process is inherited (close_fds runs after preexec_fn and keeps fds 3
        # and 4): a test process holds many fds by then, and Chromium gives some fd numbers meanings
        # of its own.
        self.proc = subprocess.Popen([exe, *FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._log, preexec_fn=wire, close_fds=True, pass_fds=(3, 4))
        os.close(to_child_r)
        os.close(from_child_w)
        self._next_id = 0
        self._replies: Dict[int, Dict[str, Any]] = {}
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _log_tail(self) -> str:
        try:
            with open(os.path.join(self.profile, "stderr.log"), "rb") as f:
                return f.read()[-600:].decode(errors="replace").strip() or "(empty)"
        except OSError:
            return "(none)"

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_child, 1 << 20)
            except OSError:
                chunk = b""
            if not chunk:
                with self._cond:
                    self._replies[-1] = {"error": f"browser closed the pipe (exit {self.proc.poll()}); "
                                                  f"its log ends: {self._log_tail()}"}
                    self._cond.notify_all()
                return
            buf += chunk
            while b"\0" in buf:
                text, buf = buf.split(b"\0", 1)
                msg = json.loads(text)
                if "id" in msg:
                    with self._cond:
                        self._replies[msg["id"]] = msg
                        self._cond.notify_all()

    def send(self, method: str, params: Optional[Dict[str, Any]] = None, session: Optional[str] = None,
             timeout: float = 20.0) -> Dict[str, Any]:
        with self._cond:
            self._next_id += 1
            mid = self._next_id
        msg: Dict[str, Any] = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        with self._cond:
            while mid not in self._replies and -1 not in self._replies:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no reply to {method} in {timeout} s")
                self._cond.wait(left)
            reply = self._replies.pop(mid, None) or self._replies[-1]
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply["result"]

    def open(self, url: str) -> Tab:
        target = self.send("Target.createTarget", {"url": url})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        return Tab(self, session)

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_child, self._from_child):
            try:
                os.close(fd)
            except OSError:
                pass
        self._log.close()
        shutil.rmtree(self.profile, ignore_errors=True)


class Tab:
    def __init__(self, browser: Browser, session: str) -> None:
        self.browser, self.session = browser, session

    def evaluate(self, expression: str) -> Any:
        r = self.browser.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                   "awaitPromise": True}, self.session)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails'].get('text')}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 15.0) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            try:
                value = self.evaluate(expression)
            except RuntimeError:
                value = None
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(f"{expression} stayed false for {timeout} s")
            time.sleep(0.1)

    def screenshot(self) -> bytes:
        r = self.browser.send("Page.captureScreenshot", {"format": "png", "optimizeForSpeed": True}, self.session)
        return base64.b64decode(r["data"])


def decode_png(data: bytes) -> np.ndarray:
    """[H, W, 3] uint8 of an 8-bit RGB or RGBA PNG (as Chromium writes them)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, header = 8, [], None
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        pos += 12 + length
    assert header is not None
    width, height, depth, colour = header[:4]
    assert depth == 8 and colour in (2, 6), f"PNG colour type {colour} depth {depth}"
    channels = 3 if colour == 2 else 4
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(height, 1 + width * channels)
    out = np.zeros((height, width * channels), np.int32)
    stride = channels
    prev = np.zeros(width * channels, np.int32)
    for y in range(height):
        kind, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if kind == 0:
            row = line
        elif kind == 1:  # sub: a running sum per channel
            row = np.cumsum(line.reshape(width, channels), 0).reshape(-1) & 255
        elif kind == 2:
            row = (line + prev) & 255
        else:  # 3 average, 4 paeth: sequential in x
            row = np.zeros_like(line)
            for x in range(len(line)):
                a = row[x - stride] if x >= stride else 0
                b = prev[x]
                c = prev[x - stride] if x >= stride else 0
                if kind == 1:
                    p = a
                elif kind == 3:
                    p = (a + b) >> 1
                else:
                    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                    p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                row[x] = (line[x] + p) & 255
        out[y] = row
        prev = row
    return out.reshape(height, width, channels)[:, :, :3].astype(np.uint8)


def colour_counts(rgb: np.ndarray) -> Dict[str, int]:
    """Pixels in the page's colours (the same thresholds as its s2mMeasure)."""
    r, g, b = (rgb[..., i].astype(np.int32) for i in range(3))
    rec = (b > 200) & (g > 170) & (r < 120)
    truth = ~rec & (b > 200) & (r > 150) & (g < 150)
    contact = ~rec & ~truth & (g > 200) & (r < 120) & (b < 170)
    heat = ~rec & ~truth & ~contact & (r > 150) & (b < 120) & (g < r)
    return {"rec": int(rec.sum()), "truth": int(truth.sum()), "contact": int(contact.sum()), "heat": int(heat.sum())}
