"""`s2m view FILE.npz|FILE.jsonl`: play a pose file in a browser.

    s2m view s2m-demo/demo.npz [--listen HOST:PORT]

Serves one self-contained page (viewer/) on 127.0.0.1:8080 unless `--listen` names another
address (`0.0.0.0:8080` for the other machines of the network; port 0 picks a free one) and prints
the URL to open. Runs until Ctrl-C or SIGTERM (exit 0). For live poses see `--view` on `s2m run`
and `s2m replay`.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from .errors import S2MError
from .viewer.clip import clip_json, load_clip
from .viewer.server import ViewerServer, parse_address

DEFAULT_LISTEN = "127.0.0.1:8080"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="pose file from s2m replay, run or demo (.npz or .jsonl)")
    parser.add_argument("--listen", default=DEFAULT_LISTEN, metavar="HOST:PORT",
                        help=f"address to serve on (default {DEFAULT_LISTEN}: this machine only; "
                        "0.0.0.0:PORT for the network)")


def run(args: argparse.Namespace) -> int:
    host, port = parse_address(args.listen, "--listen")
    path = Path(args.file)
    if not path.exists():
        raise S2MError(f"{path}: no such file; give a .npz or .jsonl written by s2m replay, run or demo")
    clip = load_clip(path)
    server = ViewerServer(host, port, title=path.name, clip_doc=clip_json(clip, path.name), fps=clip["fps"])
    done = threading.Event()
    previous = {s: signal.signal(s, lambda *_: done.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.start()
        print(f"s2m view: {path.name}: {len(clip['joints'])} poses"
              + (", ground truth" if clip["truth"] is not None else "")
              + (", insole pressure" if clip["pressure"] is not None else "")
              + (", contact" if clip["contact"] is not None else "")
              + f"; open {server.url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        while not done.wait(0.5):
            pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        server.close()
    return 0
