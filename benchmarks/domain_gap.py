"""Synthetic insoles against real ones, feature by feature: how far the training data is from what
a real OpenGo recording gives the model.

    python benchmarks/domain_gap.py [--recordings DIR] [--clips 6] [--seconds 40]
                                    [--generator nominal|field|both] [--json out.json]

Both sides go through the same code: device samples (a real export's `Recording.samples()`, a
synthetic clip's `samples()`) -> the replay's frame pipeline (`stream_frames`: orientation filter,
calibration, 30 Hz) for the model's 50 features, and the same samples -> `samples_to_world`
(device rate) -> the gait event detector for stances. Only walking counts: times within 0.7 s of a
full stance (heel strike to toe-off) of either foot. The synthetic sets are 2 s of standing then a
walk at a random walking speed and turn (plain integer seeds from --first-seed, which training never
uses): nominal clips as the demo makes them, field clips (`make_clip(field=True)`: gait, paces and
insoles varied) as training makes them, or both side by side (--generator).

Tables:
1. The 25 features of a foot (both feet pooled; acceleration is world frame, so its X and Z
   depend on the walking direction): 5th, 50th and 95th percentile real and synthetic, and the
   ratio of their 5-95 spreads (synthetic / real).
2. Per-stance vertical force, normalised to the standing load W (both feet's mean total force):
   first peak, mid-stance valley, second peak, their times (% of stance), stance time; heel-to-toe
   progression: centre of pressure along the insole at 10 / 50 / 90 % of stance.
3. Device-rate world-frame acceleration and angular rate per axis, standard deviation in stance and
   in swing; heel-strike shock (largest vertical acceleration within 60 ms of initial contact).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from firmware_bridge import synthetic  # noqa: E402
from firmware_bridge.features import ACC, COP, FEATURES_PER_SIDE, FORCE, GYRO, SIDES  # noqa: E402
from firmware_bridge.frames import stream_frames  # noqa: E402
from firmware_bridge.gait_events import GaitEvents, detect_events  # noqa: E402
from firmware_bridge.imu_frame import samples_to_world  # noqa: E402
from firmware_bridge.opengo import read_opengo  # noqa: E402
from firmware_bridge.samples import Sample  # noqa: E402

AROUND_S = 0.7
NAMES = ([f"pressure {i + 1}" for i in range(16)] + ["acc X (world)", "acc Y (world, up)", "acc Z (world)"]
         + ["gyro X (along)", "gyro Y (across)", "gyro Z (up)", "force", "CoP x (along)", "CoP y (across)"])


class Source:
    """One recording's device-rate world-frame samples, 30 Hz frames, events and walking masks."""

    def __init__(self, name: str, samples: List[Sample]) -> None:
        self.name = name
        table = stream_frames(iter(samples))
        self.frames_t, self.frames = table.t_s, table.features.astype(np.float64)
        rows: Dict[str, list] = {s: [] for s in SIDES}
        for s in samples_to_world(iter(samples)):
            rows[s.side].append((s.t_us * 1e-6, s.features()))
        self.t = {s: np.array([r[0] for r in rows[s]]) for s in SIDES}
        self.x = {s: np.array([r[1] for r in rows[s]], np.float64) for s in SIDES}
        self.events: GaitEvents = detect_events({s: (self.t[s], self.x[s][:, FORCE]) for s in SIDES})

    def full_stances(self, side: str) -> List[tuple]:
        foot = self.events.feet[side]
        ok = foot.start_is_ic & foot.end_is_to
        return list(zip(foot.start_s[ok], foot.end_s[ok]))

    def walking(self, t: np.ndarray) -> np.ndarray:
        out = np.zeros(len(t), bool)
        for side in SIDES:
            for a, b in self.full_stances(side):
                out |= (t >= a - AROUND_S) & (t <= b + AROUND_S)
        return out


def real_sources(folder: Path) -> List[Source]:
    return [Source(p.stem, list(read_opengo(p).samples())) for p in sorted(folder.glob("*.txt"))
            if not p.name.startswith("LICENSE")]


def synthetic_sources(n: int, seconds: float, first_seed: int, field: bool = False) -> List[Source]:
    out = []
    for k in range(n):
        clip = synthetic.make_clip(seconds, first_seed + k, segments=[("stand", 2.0), ("walk", seconds - 2.0)],
                                   field=field)
        out.append(Source(f"synthetic {first_seed + k}", list(clip.samples())))
    return out


def pooled_features(sources: Iterable[Source]) -> np.ndarray:
    """[n, 25] walking frames of both feet."""
    rows = []
    for src in sources:
        walk = src.walking(src.frames_t)
        for side in SIDES:
            o = 0 if side == "L" else FEATURES_PER_SIDE
            rows.append(src.frames[walk, o: o + FEATURES_PER_SIDE])
    return np.concatenate(rows)


def feature_table(real: np.ndarray, syn: np.ndarray) -> List[dict]:
    out = []
    for k, name in enumerate(NAMES):
        r = np.percentile(real[:, k], [5, 50, 95])
        s = np.percentile(syn[:, k], [5, 50, 95])
        spread = (s[2] - s[0]) / (r[2] - r[0]) if r[2] > r[0] else float("nan")
        out.append({"feature": name, "real": r.tolist(), "synthetic": s.tolist(), "spread_ratio": float(spread)})
    return out


def stance_figures(sources: Iterable[Source]) -> Dict[str, float]:
    curves, cops, times = [], [], []
    grid = np.linspace(0.0, 1.0, 51)
    for src in sources:
        load = src.events.standing_load_n
        for side in SIDES:
            t, x = src.t[side], src.x[side]
            for a, b in src.full_stances(side):
                if not 0.3 < b - a < 1.5:
                    continue
                u = grid * (b - a) + a
                curves.append(np.interp(u, t, x[:, FORCE]) / load)
                cops.append(np.interp(a + np.array([0.1, 0.5, 0.9]) * (b - a), t, x[:, COP.start]))
                times.append(b - a)
    c = np.median(np.stack(curves), axis=0)
    first = int(np.argmax(c[:26]))
    second = 25 + int(np.argmax(c[25:]))
    valley = first + int(np.argmin(c[first: second + 1]))
    cop = np.median(np.stack(cops), axis=0)
    return {"stances": len(curves), "first_peak_W": float(c[first]), "first_peak_pct": float(grid[first] * 100),
            "valley_W": float(c[valley]), "second_peak_W": float(c[second]),
            "second_peak_pct": float(grid[second] * 100), "stance_s": float(np.median(times)),
            "cop_10": float(cop[0]), "cop_50": float(cop[1]), "cop_90": float(cop[2])}


def imu_figures(sources: Iterable[Source]) -> Dict[str, List[float]]:
    acc = {"stance": [], "swing": []}
    gyro = {"stance": [], "swing": []}
    shocks = []
    for src in sources:
        for side in SIDES:
            t, x = src.t[side], src.x[side]
            walk = src.walking(t)
            stance = src.events.feet[side].in_stance(t)
            for name, mask in (("stance", walk & stance), ("swing", walk & ~stance)):
                acc[name].append(x[mask, ACC])
                gyro[name].append(x[mask, GYRO])
            for a, _ in src.full_stances(side):
                near = (t >= a - 0.02) & (t <= a + 0.06)
                if near.any():
                    shocks.append(float(np.max(x[near, ACC.start + 1])))
    out: Dict[str, List[float]] = {}
    for name in ("stance", "swing"):
        out[f"acc_std_{name}"] = np.concatenate(acc[name]).std(0).tolist()
        out[f"gyro_std_{name}"] = np.concatenate(gyro[name]).std(0).tolist()
    out["shock_g"] = [float(np.median(shocks)), float(np.percentile(shocks, 90))]
    return out


def _f(v: float, digits: int = 2) -> str:
    return f"{v:.{digits}f}"


def report(real: List[Source], sets: Dict[str, List[Source]]) -> dict:
    rf = pooled_features(real)
    sf = {name: pooled_features(syn) for name, syn in sets.items()}
    names = list(sets)
    print(f"walking frames: real {len(rf) // 2} ({', '.join(s.name for s in real)}), "
          + ", ".join(f"{name} {len(sf[name]) // 2} ({len(sets[name])} clips)" for name in names) + "\n")
    tables = {name: feature_table(rf, sf[name]) for name in names}
    print("| feature (walking, both feet) | real p5 / p50 / p95 | "
          + " | ".join(f"{name}: p5 / p50 / p95 (spread)" for name in names) + " |")
    print("|---|---|" + "---|" * len(names))
    for k, row in enumerate(tables[names[0]]):
        cells = [f"{' / '.join(_f(v) for v in tables[n][k]['synthetic'])} ({_f(tables[n][k]['spread_ratio'])})"
                 for n in names]
        print(f"| {row['feature']} | {' / '.join(_f(v) for v in row['real'])} | " + " | ".join(cells) + " |")
    st_r = stance_figures(real)
    st_s = {name: stance_figures(sets[name]) for name in names}
    print("\n| per stance (median) | real | " + " | ".join(names) + " |\n|---|---|" + "---|" * len(names))
    for key in ("stances", "stance_s", "first_peak_W", "first_peak_pct", "valley_W", "second_peak_W",
                "second_peak_pct", "cop_10", "cop_50", "cop_90"):
        print(f"| {key} | {_f(st_r[key])} | " + " | ".join(_f(st_s[n][key]) for n in names) + " |")
    im_r = imu_figures(real)
    im_s = {name: imu_figures(sets[name]) for name in names}
    print("\n| device rate: acceleration world frame (X / Y up / Z), angular rate insole frame (along / across / "
          "up), shock median / p90 | real | " + " | ".join(names) + " |\n|---|---|"
          + "---|" * len(names))
    for key in ("acc_std_stance", "acc_std_swing", "gyro_std_stance", "gyro_std_swing", "shock_g"):
        digits = 2 if key.startswith("acc") or key == "shock_g" else 0
        print(f"| {key} | {' / '.join(_f(v, digits) for v in im_r[key])} | "
              + " | ".join(' / '.join(_f(v, digits) for v in im_s[n][key]) for n in names) + " |")
    return {"features": tables, "stance": {"real": st_r, **st_s}, "imu": {"real": im_r, **im_s}}


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--recordings", default=str(REPO.parent / "shared" / "recordings"))
    p.add_argument("--clips", type=int, default=6)
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--first-seed", type=int, default=3000)
    p.add_argument("--generator", choices=("nominal", "field", "both"), default="both",
                   help="synthetic clips as the demo makes them (nominal), as training makes them "
                        "(make_clip(field=True)), or both side by side")
    p.add_argument("--json")
    args = p.parse_args(argv)
    folder = Path(args.recordings)
    real = real_sources(folder)
    if not real:
        print(f"domain_gap: no OpenGo exports (*.txt) in {folder}: pass --recordings DIR", file=sys.stderr)
        return 2
    sets = {}
    if args.generator in ("nominal", "both"):
        sets["nominal"] = synthetic_sources(args.clips, args.seconds, args.first_seed)
    if args.generator in ("field", "both"):
        sets["field"] = synthetic_sources(args.clips, args.seconds, args.first_seed, field=True)
    result = report(real, sets)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
