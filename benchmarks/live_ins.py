"""The live INS guide end to end: each shared OpenGo walk from `s2m simulate` (1x real time) over a pty
into `s2m run` with the bundled model and its defaults, `--contact ins` (the live guide) and
`--contact on` (the stage alone), the written .npz measured against the insoles' own gait report.

    python benchmarks/live_ins.py [--recordings DIR] [--speed 1] [--modes ins on]

Prints per walk and mode: frames, the root path against the insoles' walking distance, skate in
stance and contact agreement (s2m_embedded.contact), and the run's own summary lines (steps, latency).
Target (the contact stage's with the INS): the root path within 15 % of the insoles' distance.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from firmware_bridge.gait_report import analyse_recording
from firmware_bridge.opengo import read_opengo
from s2m_embedded import contact

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
WITHIN = 0.15


def live_run(walk: Path, mode: str, speed: float, out: Path) -> str:
    sim = subprocess.Popen([*CLI, "simulate", str(walk), "--speed", str(speed)], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True)
    try:
        device = sim.stdout.readline().strip() if sim.stdout else ""
        if not device.startswith("/dev/"):
            raise SystemExit(f"s2m simulate gave no device: {device!r}")
        run = subprocess.run([*CLI, "run", "--port", device, "--contact", mode, "--idle-exit", "2", "-o", str(out)],
                             capture_output=True, text=True, timeout=600)
    finally:
        sim.kill()
        sim.wait()
    if run.returncode != 0:
        raise SystemExit(f"s2m run failed: {run.stderr.strip().splitlines()[-1:]}")
    return run.stderr


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recordings", default=str(Path(__file__).resolve().parents[2] / "shared" / "recordings"))
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--modes", nargs="+", default=["ins", "on"], choices=contact.CONTACT_MODES)
    args = p.parse_args(argv)
    walks = sorted(w for w in Path(args.recordings).glob("*.txt") if not w.name.startswith("LICENSE"))
    if not walks:
        print(f"no OpenGo .txt walks in {args.recordings}")
        return 2
    ok = True
    with tempfile.TemporaryDirectory(prefix="s2m-live-ins-") as tmp:
        for walk in walks:
            distance = analyse_recording(read_opengo(walk)).walking_distance_m
            for mode in args.modes:
                out = Path(tmp) / f"{walk.stem}.{mode}.npz"
                log = live_run(walk, mode, args.speed, out)
                with np.load(out) as z:
                    j, insole = z["global_joints"].astype(np.float64), z["insole"]
                path = float(np.linalg.norm(np.diff(j[:, 0, [0, 2]], axis=0), axis=1).sum())
                off = path / distance - 1.0
                verdict = ""
                if mode == "ins":
                    verdict = f"  {'PASS' if abs(off) <= WITHIN else 'MISS'} (within {100 * WITHIN:.0f} %)"
                    ok &= abs(off) <= WITHIN
                print(f"{walk.name} --contact {mode}: {len(j)} frames, root path {path:.2f} m against the insoles' "
                      f"{distance:.2f} m ({100 * off:+.1f} %), skate {contact.skate(j, insole):.2f} cm/s, agreement "
                      f"{contact.contact_agreement(j, insole):.1f} %{verdict}")
                for line in log.splitlines():
                    if "stopped (" in line or "frame-to-pose latency" in line:
                        print(f"    {line.strip()}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
