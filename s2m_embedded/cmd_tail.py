"""`s2m tail RING`: print the poses of a shared-memory ring as JSON lines, one pose a line.

Each line is {"seq": int, "t": seconds, "flags": int, "root": [x, y, z], "joints": [[x, y, z] x 22]}
(metres). By default it shows the poses written from now on and exits 0 when the writer closes
the ring. Poses the writer overwrote before tail read them are reported on stderr; their seqs
are missing from stdout. A writer that is gone without closing the ring (its process ended, or
neither a pose nor its heartbeat came for ring.WRITER_SILENT_S = 5 s: RING_FORMAT.md, "Writer
liveness") ends tail with exit status 2 and one line, whatever the header's `writer_pid` says.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import List, TextIO

import numpy as np

from .errors import S2MError
from .ring import PoseBatch, PoseReader, WriterGone

# A writer that has not written for this long is checked for being alive, every this often (a
# crashed writer never sets the closed flag, and tail would otherwise wait forever).
_STALL_CHECK_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "ring", metavar="RING", help="ring name, as given to s2m run --ring (leading '/' optional)"
    )
    parser.add_argument(
        "--from-start",
        action="store_true",
        help="begin with the oldest pose still in the ring, not the next new one",
    )
    parser.add_argument(
        "-n", "--count", type=int, default=None, metavar="N", help="exit 0 after printing N poses"
    )
    parser.add_argument(
        "--follow",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep printing until the writer closes the ring (default); --no-follow prints the poses "
        "now in the ring, oldest first, and exits",
    )
    parser.add_argument(
        "--wait", type=float, default=0.0, metavar="SECONDS", help="wait up to SECONDS for the ring to appear"
    )
    parser.add_argument(
        "--decimals",
        type=int,
        default=5,
        metavar="D",
        help="round coordinates to D decimals (default 5: 10 µm)",
    )
    parser.add_argument(
        "--poll", type=float, default=0.005, metavar="SECONDS", help="sleep between polls of an idle ring"
    )


def format_lines(batch: PoseBatch, decimals: int) -> List[str]:
    """One JSON line per pose of `batch`."""
    # float32 -> float64 first, so rounding prints 0.12346 and not 0.12345999479293823
    joints = np.round(batch.joints.astype(np.float64), decimals).tolist()  # [n, 22, 3]
    root = np.round(batch.root.astype(np.float64), decimals).tolist()  # [n, 3]
    return [
        json.dumps({"seq": s, "t": t, "flags": f, "root": r, "joints": j}, separators=(",", ":"))
        for s, t, f, r, j in zip(batch.seq.tolist(), batch.t.tolist(), batch.flags.tolist(), root, joints)
    ]


def _check_args(args: argparse.Namespace) -> None:
    if args.count is not None and args.count < 1:
        raise S2MError(f"--count {args.count}: give a positive number of poses")
    if not 0 <= args.decimals <= 9:
        raise S2MError(f"--decimals {args.decimals}: give 0..9")
    if args.wait < 0 or args.poll <= 0:
        raise S2MError("--wait must be >= 0 and --poll > 0 seconds")


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    start = "oldest" if (args.from_start or not args.follow) else "newest"
    with PoseReader(args.ring, start=start, wait=args.wait) as reader:
        try:
            return _tail(reader, args, sys.stdout)
        except BrokenPipeError:
            # `s2m tail poses | head`: the consumer left, which is not an error of ours.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0


def _tail(reader: PoseReader, args: argparse.Namespace, out: TextIO) -> int:
    printed = 0
    last_progress = time.monotonic()
    stop_at = reader.written if not args.follow else None  # --no-follow: what is there now
    while True:
        want = None if args.count is None else args.count - printed
        if stop_at is not None:
            want = max(0, stop_at - reader.position) if want is None else min(want, stop_at - reader.position)
        batch = reader.read_batch(want)
        if batch.lost:
            print(
                f"s2m tail: lost {batch.lost} poses the writer overwrote before they were read "
                f"(first missing seq {batch.gaps[0][0]})",
                file=sys.stderr,
            )
        if len(batch.seq):
            out.write("".join(line + "\n" for line in format_lines(batch, args.decimals)))
            out.flush()
            printed += len(batch.seq)
            last_progress = time.monotonic()
        if args.count is not None and printed >= args.count:
            return 0
        if stop_at is not None and reader.position >= stop_at:
            return 0
        if reader.eof:
            return 0
        if len(batch.seq) == 0 and batch.lost == 0:
            if stop_at is not None and time.monotonic() - last_progress > _STALL_CHECK_S:
                # --no-follow and the header counts records that do not come: what is there was printed
                print(f"s2m tail: {stop_at - reader.position} poses the header counts never appeared; "
                      "stopping", file=sys.stderr)
                return 0
            if time.monotonic() - last_progress > _STALL_CHECK_S:
                if not reader.closed and not reader.writer_alive():
                    raise WriterGone(reader)
                last_progress = time.monotonic()
            time.sleep(args.poll)
