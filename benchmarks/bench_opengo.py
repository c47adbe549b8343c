"""OpenGo reader at scale: peak RSS and time of read_opengo (+ a pass over every row) and of the
replay input (samples -> 30 Hz model frames) on generated exports of growing size.

    python benchmarks/bench_opengo.py [--sizes-mb 10,100,1000] [--stage read|samples|frames] [--dir DIR]

Each figure comes from a fresh process (so peak RSS is that stage's own); the exports are the shared
recording opengo_walk_normal.txt tiled with continued times. Ratios are against the smallest size,
so a linear reader shows time ratio = size ratio and an RSS ratio near 1.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

from opengo_files import tile_export  # noqa: E402

PROBES = {
    "read": "n = sum(len(b.t_s) for b in rec.blocks())",
    "samples": "n = sum(1 for _ in rec.samples())",
    "frames": "from firmware_bridge.frames import stream_frames\nn = len(stream_frames(rec.samples()))",
}


def measure(path: Path, stage: str) -> tuple:
    code = ("import resource, sys, time\nfrom firmware_bridge import read_opengo\nt0 = time.perf_counter()\n"
            "rec = read_opengo(sys.argv[1])\n" + PROBES[stage] + "\n"
            "print(n, time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, cwd=REPO)
    if out.returncode != 0:
        raise SystemExit(out.stderr)
    n, seconds, kib = out.stdout.split()
    return int(n), float(seconds), int(kib) / 1024


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes-mb", default="10,100", help="export sizes in MB, comma separated")
    parser.add_argument("--stage", choices=sorted(PROBES), default="read")
    parser.add_argument("--dir", help="folder for the generated exports (default: a temporary one)")
    args = parser.parse_args()
    source = REPO.parent / "shared" / "recordings" / "opengo_walk_normal.txt"
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        base = None
        print(f"stage {args.stage}: size MB, rows, seconds, peak RSS MB, time ratio, RSS ratio")
        for size in [float(s) for s in args.sizes_mb.split(",")]:
            path = Path(tmp) / f"export_{size:g}MB.txt"
            t0 = time.perf_counter()
            rows, _ = tile_export(source, path, int(size * 2**20))
            made = time.perf_counter() - t0
            n, seconds, rss = measure(path, args.stage)
            base = base or (seconds, rss)
            print(f"{size:8g} MB  {rows:9d} rows  {seconds:8.2f} s  {rss:7.1f} MB  x{seconds / base[0]:6.2f}  "
                  f"x{rss / base[1]:5.2f}   (written in {made:.1f} s, {n} items)", flush=True)
            path.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
