"""The viewer's HTTP server (standard library only) and its live feed from a pose ring.

    GET /            the page (page.html: plain JavaScript and a 2D canvas, nothing fetched elsewhere)
    GET /meta.json   skeleton parents, the insole cell map, mode ("file" or "live"), title
    GET /clip.json   file mode: the whole clip (clip.py)
    GET /events      live mode: Server-Sent Events, one event per batch of new poses:
                     {"poses": [{"seq", "t", "flags", "j": [66], "c": [4] or null, "p": [32] or null}],
                      "dropped": poses this browser missed, "lost": poses the ring reader missed}

Live poses come from the session's shared-memory ring through one `PoseReader` in a thread of its
own (`LiveFeed`), like any other consumer of the ring: the session's writer never waits for it.
Each browser has a bounded queue; when a browser is slower than the poses come, its oldest poses
are dropped and counted, and the others and the session go on. The insoles' pressure is not in
the ring's records: `PressureTap` (a pose sink placed before the ring's) keeps the last frames'
32 cells by frame index, which equals the ring's seq for a ring the session writes from frame 0.
"""
from __future__ import annotations

import collections
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Deque, Dict, List, Optional, Set, Tuple

import numpy as np

from firmware_bridge.synthetic.clips import CELL_X, CELL_Y

from ..errors import S2MError
from ..ring import PoseReader, WriterGone
from ..sequence import Motion
from ..skeleton import JOINT_NAMES, PARENTS
from .clip import PRESSURE_COLUMNS, contact_from_flags

PAGE = Path(__file__).with_name("page.html")
CLIENT_QUEUE = 256  # poses a browser may fall behind (8.5 s at 30 Hz) before its oldest are dropped
HEARTBEAT_S = 10.0  # an idle event stream gets a comment this often (proxies, dead-peer detection)
SEND_BUFFER = 64 << 10  # bytes, about 80 poses
WRITE_TIMEOUT_S = 10.0  # a browser that takes no data for this long is disconnected
TAP_FRAMES = 4096  # frames of pressure the tap keeps for the ring reader
# The insole drawn under each foot: length, width, and its centre ahead of the ankle (metres).
INSOLE = {"length_m": 0.26, "width_m": 0.10, "centre_m": 0.07}
END = None  # queued after the last pose: the stream is over
JOINT_DECIMALS = 3  # millimetres: what a browser can show
EOF_CHECK_POLLS = 8  # idle polls between looks at the ring's closed flag


def parse_address(text: str, option: str) -> Tuple[str, int]:
    """'HOST:PORT', ':PORT' (localhost) or '[v6]:PORT' -> (host, port); S2MError naming `option`."""
    host, sep, port = str(text).rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 0 <= number <= 65535:
        raise S2MError(f"{option} {text}: give HOST:PORT or :PORT with a port 0..65535 (e.g. :8080)")
    return host, number


class ClientQueue:
    """One browser's poses: bounded, the oldest dropped (and counted) when it is full."""

    def __init__(self, size: int = CLIENT_QUEUE) -> None:
        self._items: Deque[Any] = collections.deque()
        self._size = size
        self._cond = threading.Condition()
        self.dropped = 0

    def put_many(self, items: List[Any]) -> None:
        with self._cond:
            for item in items:
                if len(self._items) >= self._size and item is not END:
                    self._items.popleft()
                    self.dropped += 1
                self._items.append(item)
            self._cond.notify()

    def take(self, timeout: float) -> List[Any]:
        """Everything queued (waits up to `timeout` for something); [] on timeout."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            items = list(self._items)
            self._items.clear()
            return items


class PressureTap:
    """A pose sink that keeps each frame's 32 pressure cells for the viewer (write() is a copy)."""

    def __init__(self, frames: int = TAP_FRAMES) -> None:
        self._cells: Dict[int, List[float]] = {}
        self._order: Deque[int] = collections.deque()
        self._frames = frames
        self._lock = threading.Lock()

    def write(self, poses: Motion, t: np.ndarray, flags: np.ndarray, insole: np.ndarray) -> None:
        cells = np.round(np.asarray(insole, np.float64)[:, PRESSURE_COLUMNS], 2)
        cells = np.where(np.isfinite(cells), cells, 0.0).tolist()
        with self._lock:
            for k, row in enumerate(cells):
                self._cells[poses.start + k] = row
                self._order.append(poses.start + k)
            while len(self._order) > self._frames:
                self._cells.pop(self._order.popleft(), None)

    def get(self, frame: int) -> Optional[List[float]]:
        with self._lock:
            return self._cells.get(frame)

    def flush(self) -> None:
        pass

    def close(self) -> List[Path]:
        return []

    def abort(self) -> None:
        pass


class LiveFeed(threading.Thread):
    """Reads the ring as one more consumer and hands each new pose to every browser's queue."""

    def __init__(self, ring: str, *, tap: Optional[PressureTap] = None, wait_s: float = 30.0,
                 poll_s: float = 1 / 30, client_queue: int = CLIENT_QUEUE) -> None:
        super().__init__(name="s2m-view-feed", daemon=True)
        self.ring, self.tap, self.wait_s, self.poll_s = ring, tap, wait_s, poll_s
        self.client_queue = client_queue
        self.clients: Set[ClientQueue] = set()
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.ended = False
        self.lost = 0
        self.poses = 0
        self.error: Optional[str] = None

    def subscribe(self) -> ClientQueue:
        q = ClientQueue(self.client_queue)
        with self.lock:
            if self.ended:
                q.put_many([END])
            self.clients.add(q)
        return q

    def unsubscribe(self, q: ClientQueue) -> None:
        with self.lock:
            self.clients.discard(q)

    def _broadcast(self, items: List[Any]) -> None:
        with self.lock:
            clients = list(self.clients)
        for q in clients:
            q.put_many(items)

    def run(self) -> None:
        try:
            with PoseReader(self.ring, start="oldest", wait=self.wait_s) as reader:
                idle = 0
                while not self.stop.is_set():
                    if reader.written <= reader.position:  # the cheap look first: most polls find nothing
                        idle += 1
                        if idle % EOF_CHECK_POLLS == 0:  # looked at a few times a second
                            if reader.eof:
                                break
                            if not reader.closed and not reader.writer_alive():
                                raise WriterGone(reader)  # no more poses will come: the page says so
                        self.stop.wait(self.poll_s)
                        continue
                    idle = 0
                    batch = reader.read_batch(512)
                    self.lost = reader.lost
                    if len(batch.seq):
                        self._broadcast(self._poses(batch))
                        self.poses += len(batch.seq)
        except S2MError as e:
            self.error = str(e)
        finally:
            with self.lock:
                self.ended = True
            self._broadcast([END])

    def _poses(self, batch: Any) -> List[str]:
        """Each pose as its JSON text, encoded once for every browser."""
        joints = np.round(batch.joints.astype(np.float64), JOINT_DECIMALS).reshape(len(batch.seq), 66).tolist()
        contact = contact_from_flags(batch.flags).tolist()
        staged = bool((batch.flags >> np.uint32(3)).any())
        out = []
        for k, (seq, t, flags) in enumerate(zip(batch.seq.tolist(), batch.t.tolist(), batch.flags.tolist())):
            out.append(json.dumps({"seq": seq, "t": round(t, 4), "flags": flags, "j": joints[k],
                                   "c": contact[k] if staged else None,
                                   "p": self.tap.get(seq) if self.tap is not None else None},
                                  separators=(",", ":"), allow_nan=False))
        return out


class ViewerServer:
    """Serves the page and a clip (`clip_doc`, file mode) or a `LiveFeed` (live mode)."""

    def __init__(self, host: str, port: int, *, title: str, clip_doc: Optional[bytes] = None,
                 feed: Optional[LiveFeed] = None, fps: float = 30.0) -> None:
        self.feed = feed
        self.clip_doc = clip_doc
        self.page = PAGE.read_bytes()
        self.meta = json.dumps({
            "mode": "file" if clip_doc is not None else "live", "title": title, "fps": fps,
            "parents": list(PARENTS), "names": list(JOINT_NAMES), "insole": INSOLE,
            "cells": {"x": [float(v) for v in CELL_X], "y": [float(v) for v in CELL_Y]},
        }).encode("utf-8")
        self.clients = 0  # browsers connected to the event stream now
        self.served = 0  # event-stream connections so far
        handler = _handler_for(self)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        server_class = type("_Server", (ThreadingHTTPServer,), {"address_family": family, "daemon_threads": True})
        try:
            self.httpd = server_class((host, port), handler)
        except OSError as e:
            raise S2MError(f"cannot listen on {host}:{port} ({e.strerror or e}); choose another port or address") \
                from None
        self.host, self.port = self.httpd.server_address[:2]
        self._thread: Optional[threading.Thread] = None
        self.closing = threading.Event()

    @property
    def url(self) -> str:
        host = self.host
        if host in ("0.0.0.0", "::"):
            host = socket.gethostname()
        elif ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    def start(self) -> ViewerServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="s2m-view-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self.closing.set()
        self.httpd.shutdown()
        self.httpd.server_close()


def _handler_for(viewer: ViewerServer) -> type:
    class Handler(BaseHTTPRequestHandler):
        server_version = "s2m-view"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
            pass  # a request log on stderr would bury the session's status line

        def _send(self, body: bytes, kind: str, status: int = 200) -> None:
            self.send_response(status)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def do_HEAD(self) -> None:
            self.do_GET()

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path in ("/", "/index.html"):
                    self._send(viewer.page, "text/html; charset=utf-8")
                elif path == "/meta.json":
                    self._send(viewer.meta, "application/json")
                elif path == "/clip.json" and viewer.clip_doc is not None:
                    self._send(viewer.clip_doc, "application/json")
                elif path == "/events" and viewer.feed is not None:
                    self._events(viewer.feed)
                elif path == "/favicon.ico":
                    self._send(b"", "image/x-icon", 204)
                else:
                    self._send(b"not found\n", "text/plain", 404)
            except (BrokenPipeError, ConnectionResetError, socket.timeout, TimeoutError):
                pass  # the browser went away

        def _events(self, feed: LiveFeed) -> None:
            self.connection.settimeout(WRITE_TIMEOUT_S)
            # A small send buffer: a slow browser's backlog stays in its bounded queue, where the oldest
            # poses are dropped, instead of seconds of stale poses in the kernel.
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            q = feed.subscribe()
            viewer.clients += 1
            viewer.served += 1
            try:
                self.wfile.write(b"retry: 2000\n\n")
                self.wfile.flush()
                last = time.monotonic()
                while not viewer.closing.is_set():
                    items = q.take(timeout=0.5)
                    poses = [i for i in items if i is not END]
                    if poses:
                        data = f'{{"poses":[{",".join(poses)}],"dropped":{q.dropped},"lost":{feed.lost}}}'
                        self.wfile.write(b"data: " + data.encode("utf-8") + b"\n\n")
                        last = time.monotonic()
                    if END in items:
                        self.wfile.write(b"event: end\ndata: {}\n\n")
                        self.wfile.flush()
                        return
                    if time.monotonic() - last > HEARTBEAT_S:
                        self.wfile.write(b": idle\n\n")
                        last = time.monotonic()
                    self.wfile.flush()
            finally:
                feed.unsubscribe(q)
                viewer.clients -= 1

    return Handler
