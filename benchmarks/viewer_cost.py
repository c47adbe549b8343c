"""What the browser view and two network sinks cost a live session, in CPU.

    python benchmarks/viewer_cost.py [--seconds 12] [--steps N] [--rounds 3] [--input FILE.npz]

The session: `s2m replay` of a synthetic walk (the `s2m demo` clip, or --input: an .npz with insole
[F, 50]) at real time (`--pace 1`, 30 poses a second) into a ring, as a subprocess. Plain, and with
`--view 127.0.0.1:0 --publish udp://... --publish osc://...` and one browser-like Server-Sent Events
client reading every pose (plus two UDP listeners here draining the datagrams). The CPU each session
process used (user + system, from wait4) is compared, alternating plain and viewed rounds; medians
are printed with the extra CPU as a share of the plain session's (target <= 5 %), and as
milliseconds of CPU per second of poses. The machine may be shared: run it when it is quiet, and
compare only figures from one run.
"""
from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
TARGET = 0.05


def make_input(folder: Path, seconds: float) -> Path:
    r = subprocess.run([*CLI, "demo", "-o", str(folder), "--seconds", str(seconds), "--steps", "2"],
                       capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"viewer_cost: s2m demo failed: {r.stderr.strip()}")
    return folder / "demo.npz"


class Drain(threading.Thread):
    """Receives UDP datagrams until stopped; counts them."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.count = 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                self.sock.recv(65536)
                self.count += 1
            except socket.timeout:
                pass
        self.sock.close()


def sse_client(url: str, counts: Dict[str, int]) -> None:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            for raw in r:
                if raw.startswith(b"data: "):
                    counts["events"] += 1
                    counts["poses"] += raw.count(b'"seq"')
                elif raw.startswith(b"event: end"):
                    return
    except OSError:
        pass


def session(recording: Path, steps: int, viewed: bool) -> Dict[str, float]:
    ring = f"s2m_viewer_cost_{os.getpid()}_{int(viewed)}"
    args = [*CLI, "replay", str(recording), "--pace", "1", "--ring", ring, "--quiet"]
    if steps:
        args += ["--steps", str(steps)]
    drains: List[Drain] = []
    if viewed:
        drains = [Drain(), Drain()]
        for d in drains:
            d.start()
        args += ["--view", "127.0.0.1:0", "--publish", f"udp://127.0.0.1:{drains[0].port}",
                 "--publish", f"osc://127.0.0.1:{drains[1].port}"]
    t0 = time.monotonic()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    counts = {"events": 0, "poses": 0}
    client: Optional[threading.Thread] = None
    lines: List[str] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        lines.append(line)
        found = re.search(r"open (http://\S+)", line)
        if found and client is None:
            client = threading.Thread(target=sse_client, args=(found.group(1) + "events", counts), daemon=True)
            client.start()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.monotonic() - t0
    if proc.returncode:
        sys.exit("viewer_cost: the session failed:\n" + "".join(lines[-5:]))
    if client is not None:
        client.join(timeout=10)
    for d in drains:
        d.stop.set()
        d.join()
    poses = int(np.load(recording)["insole"].shape[0])
    return {"cpu": usage.ru_utime + usage.ru_stime, "wall": wall, "poses": poses, "sse": counts["poses"],
            "udp": drains[0].count if drains else 0, "osc": drains[1].count if drains else 0}


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=12.0, help="length of the synthetic walk (default 12)")
    parser.add_argument("--steps", type=int, default=0,
                        help="sampler steps per window (default: the bundle's, as s2m run uses them)")
    parser.add_argument("--rounds", type=int, default=3, help="plain/viewed pairs, alternating (default 3)")
    parser.add_argument("--input", help="an .npz with insole [F, 50] instead of the synthetic walk")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        recording = Path(args.input) if args.input else make_input(Path(tmp), args.seconds)
        plain: List[Dict[str, float]] = []
        viewed: List[Dict[str, float]] = []
        for k in range(args.rounds):
            order = (False, True) if k % 2 == 0 else (True, False)
            for v in order:
                r = session(recording, args.steps, v)
                (viewed if v else plain).append(r)
                print(f"round {k + 1} {'viewed' if v else 'plain '}: CPU {r['cpu']:.2f} s in {r['wall']:.1f} s wall"
                      + (f"; browser got {r['sse']}/{r['poses']} poses, udp {r['udp']}, osc {r['osc']} datagrams"
                         if v else ""), flush=True)
    cpu_plain = float(np.median([r["cpu"] for r in plain]))
    cpu_viewed = float(np.median([r["cpu"] for r in viewed]))
    stream_s = plain[0]["poses"] / 30.0
    # each round's pair ran back to back: the median of the pairs' differences resists a machine
    # whose load drifts between rounds better than the difference of the medians
    pairs = [v["cpu"] - p["cpu"] for p, v in zip(plain, viewed)]
    extra = float(np.median(pairs))
    share = extra / cpu_plain
    print(f"median CPU: plain {cpu_plain:.2f} s, viewed {cpu_viewed:.2f} s ({stream_s:.1f} s of poses at 30 Hz); "
          f"per-round differences {', '.join(f'{d:+.2f}' for d in pairs)} s")
    print(f"extra (median of the rounds' differences): {extra:+.2f} s = {100 * share:+.1f} % of the plain session "
          f"({1000 * extra / stream_s:+.1f} ms of CPU per second of poses); target <= {100 * TARGET:.0f} %: "
          f"{'met' if share <= TARGET else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
