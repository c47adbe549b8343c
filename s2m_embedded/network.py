"""A session's network outputs: the live browser view (`--view [HOST]:PORT`) and the network sinks
(`--publish udp://|osc://|lsl`), for `s2m run` and `s2m replay`.

The view reads the session's ring like any other consumer (viewer/server.py); a session given
`--view` without `--ring` gets a ring of its own, named `s2m-view-PID`. The sinks take the poses
through the pose-sink interface (netsinks.py). `NetworkOutputs.before_ring` goes before the ring in
the session's sinks (the pressure tap must hold a frame before the ring reader looks for it),
`after_ring` after it and the files.
"""
from __future__ import annotations

import argparse
import os
import time
from typing import Callable, List, Optional

from .errors import S2MError
from .netsinks import PacedSink, make_sink, parse_publish
from .sequence import FPS
from .viewer.server import LiveFeed, PressureTap, ViewerServer, parse_address

DRAIN_S = 1.5  # at the end, browsers get this long to take the last poses


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--view", metavar="[HOST]:PORT",
                        help="serve the live poses to web browsers on this address (:8080 = this machine "
                        "only, 0.0.0.0:8080 = the network); reads the --ring (one is made if none is given)")
    parser.add_argument("--publish", action="append", default=[], metavar="SPEC",
                        help="also send the poses to udp://HOST:PORT (JSON per pose, as s2m tail), "
                        "osc://HOST:PORT (OSC messages) or lsl[:NAME] (Lab Streaming Layer, needs pylsl); repeatable")


def check_args(args: argparse.Namespace) -> None:
    if args.view is not None:
        parse_address(args.view, "--view")
    for spec in args.publish:
        parse_publish(spec)


def wanted(args: argparse.Namespace) -> bool:
    return args.view is not None or bool(args.publish)


def ring_name(args: argparse.Namespace) -> Optional[str]:
    """The ring the session writes: --ring, or one of its own for --view."""
    if args.ring:
        return args.ring
    return f"s2m-view-{os.getpid()}" if args.view is not None else None


class NetworkOutputs:
    def __init__(self, args: argparse.Namespace, *, pace: float, report: Callable[[str], None]) -> None:
        self.report = report
        self.tap = PressureTap() if args.view is not None else None
        self.net: List[PacedSink] = []
        try:
            for spec in args.publish:
                self.net.append(make_sink(spec, fps=FPS, pace=pace, report=report))
        except BaseException:
            for sink in self.net:
                sink.abort()
            raise
        self.view_address = parse_address(args.view, "--view") if args.view is not None else None
        self.feed: Optional[LiveFeed] = None
        self.server: Optional[ViewerServer] = None

    @property
    def before_ring(self) -> list:
        """The sinks that must have a frame before the ring does (the view's pressure tap)."""
        return [self.tap] if self.tap is not None else []

    @property
    def after_ring(self) -> list:
        """The network sinks: they close (sending what they hold) after the ring and files."""
        return list(self.net)

    def start_view(self, ring: str, title: str) -> None:
        """Start the ring reader and the HTTP server (after the ring was created); says the URL."""
        if self.view_address is None:
            return
        self.feed = LiveFeed(ring, tap=self.tap)
        host, port = self.view_address
        try:
            self.server = ViewerServer(host, port, title=title, feed=self.feed, fps=FPS).start()
        except S2MError:
            self.feed = None
            raise
        self.feed.start()
        self.report(f"view: open {self.server.url} in a browser")

    def status(self) -> str:
        parts = [sink.status() for sink in self.net]
        if self.server is not None and self.feed is not None:
            parts.insert(0, f"view {self.server.clients} browser{'s' * (self.server.clients != 1)}")
        return " · ".join(parts)

    def close(self) -> None:
        """After the sinks were closed (the ring too): browsers get the stream's end, the sinks' counts
        are reported."""
        if self.server is not None:
            deadline = time.monotonic() + DRAIN_S
            while self.feed is not None and self.feed.is_alive() and time.monotonic() < deadline:
                time.sleep(0.05)
            while self.server.clients and time.monotonic() < deadline:
                time.sleep(0.05)
            self.server.close()
            self.server = None
        for sink in self.net:
            self.report(sink.summary())

    def abort(self) -> None:
        for sink in self.net:
            sink.abort()
        if self.feed is not None:
            self.feed.stop.set()
        if self.server is not None:
            self.server.close()
            self.server = None
