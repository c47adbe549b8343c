"""Quality of the bundled demo model on held-out synthetic clips.

    python benchmarks/demo_quality.py [--model BUNDLE] [--clips 8] [--seconds 30] [--steps 20 200]
                                      [--walks 3] [--walk-seconds 60] [--clips-kind nominal|field]
                                      [--inputs true|replay] [--json results.json]

Measures, with plain integer seeds the training never used (s2m_embedded.demo):
1. the paper's metrics on `--clips` random-schedule clips (walk, turn, jog, side steps, stops,
   standing; seeds first_seed, first_seed + 1, ...) at each `--steps`, next to the mean-pose
   baseline (the training set's mean pose in every frame, on the true root);
2. the root error after `--walk-seconds` of walking (seeds walk_seed, ...), as a share of the
   distance travelled; the displacement predictor does not depend on the sampler, so one step
   count is enough for it.
Prints each figure against its target (MPJPE_legs <= 8 cm and >= 40 % below the baseline; root
error <= 10 % of the distance; 20 steps within 1 cm MPJPE of 200).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Dict, List, NamedTuple, Optional, Sequence

import numpy as np

from firmware_bridge.synthetic import SyntheticClip, as_recorded
from s2m_embedded.demo import default_model_path, evaluate, held_out_clip
from s2m_embedded.metrics import METRIC_NAMES
from s2m_embedded.model import Model, load_model

LEGS_TARGET_CM = 8.0
BASELINE_REDUCTION = 0.40
ROOT_SHARE_TARGET = 0.10
STEPS_GAP_CM = 1.0


class HeldOut(NamedTuple):
    """Held-out clips as --clips-kind and --inputs ask: nominal or with the field variations; the
    insoles' true frame, or read as a replay reads the recording (standing 2 s first while the
    insoles calibrate, the ground truth in the insoles' calibrated heading)."""

    kind: str = "nominal"
    inputs: str = "true"

    def clip(self, seconds: float, seed: int, window: int, segments: Optional[list] = None) -> SyntheticClip:
        field = self.kind == "field"
        if self.inputs == "true":
            return held_out_clip(seconds, seed, segments, window=window, field=field)
        if segments is not None:
            segments = [("stand", 2.0), *[(k, d - 2.0 if i == 0 else d) for i, (k, d) in enumerate(segments)]]
        return as_recorded(held_out_clip(seconds, seed, segments, window=window, field=field, stand_first_s=2.0))


NOMINAL = HeldOut()


def clip_metrics(model: Model, seeds: Sequence[int], seconds: float, steps: int,
                 held: HeldOut = NOMINAL, seam: int = 0) -> Dict[str, object]:
    """Mean of each metric over the clips, and the per-clip rows."""
    rows = []
    for seed in seeds:
        clip = held.clip(seconds, seed, model.window)
        r = evaluate(model, clip, steps=steps, seed=seed, seam=seam)
        rows.append({"seed": seed, **r.metrics, "baseline_MPJPE": r.baseline["MPJPE"],
                     "baseline_MPJPE_legs": r.baseline["MPJPE_legs"], "seconds": r.seconds_reconstructing})
        print(f"  steps {steps:3d} seed {seed}: " + " ".join(f"{k} {r.metrics[k]:.2f}" for k in METRIC_NAMES)
              + f"  (baseline legs {r.baseline['MPJPE_legs']:.2f}; {r.seconds_reconstructing:.1f} s)", flush=True)
    mean = {k: float(np.mean([row[k] for row in rows])) for k in rows[0] if k != "seed"}
    return {"mean": mean, "clips": rows}


def walk_drift(model: Model, seeds: Sequence[int], seconds: float, steps: int,
               held: HeldOut = NOMINAL, seam: int = 0) -> Dict[str, object]:
    rows = []
    for seed in seeds:
        clip = held.clip(seconds, seed, model.window, [("walk", seconds)])
        r = evaluate(model, clip, steps=steps, seed=seed, seam=seam)
        share = r.root_error_m / r.travelled_m
        rows.append({"seed": seed, "travelled_m": r.travelled_m, "error_m": r.root_error_m, "share": share,
                     "MRPE_cm": r.metrics["MRPE"]})
        print(f"  walk seed {seed}: travelled {r.travelled_m:.1f} m, final root error {r.root_error_m:.2f} m "
              f"({100 * share:.1f} %)", flush=True)
    return {"mean_share": float(np.mean([r["share"] for r in rows])),
            "max_share": float(np.max([r["share"] for r in rows])), "walks": rows}


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def summarize(results: Dict[str, object], steps: Sequence[int]) -> List[str]:
    lines = []
    by_steps = results["clips"]
    for s in steps:
        m = by_steps[str(s)]["mean"]
        lines.append(f"steps {s:3d}: " + " · ".join(f"{k} {m[k]:.2f}" for k in METRIC_NAMES)
                     + f" | mean-pose baseline MPJPE {m['baseline_MPJPE']:.2f},"
                     + f" MPJPE_legs {m['baseline_MPJPE_legs']:.2f}"
                     + f" | {m['seconds']:.1f} s per clip")
    first = by_steps[str(steps[0])]["mean"]
    legs, base = first["MPJPE_legs"], first["baseline_MPJPE_legs"]
    reduction = 1.0 - legs / base
    lines.append(f"{verdict(legs <= LEGS_TARGET_CM)} MPJPE_legs {legs:.2f} cm (target <= {LEGS_TARGET_CM} cm, "
                 f"{steps[0]} steps)")
    lines.append(f"{verdict(reduction >= BASELINE_REDUCTION)} {100 * reduction:.0f} % below the mean-pose baseline "
                 f"{base:.2f} cm (target >= {100 * BASELINE_REDUCTION:.0f} %)")
    walk = results["walk"]
    lines.append(f"{verdict(walk['max_share'] <= ROOT_SHARE_TARGET)} root error after the walks: mean "
                 f"{100 * walk['mean_share']:.1f} %, worst {100 * walk['max_share']:.1f} % of the distance "
                 f"(target <= {100 * ROOT_SHARE_TARGET:.0f} %)")
    if "20" in by_steps and "200" in by_steps:
        gap = by_steps["20"]["mean"]["MPJPE"] - by_steps["200"]["mean"]["MPJPE"]
        lines.append(f"{verdict(abs(gap) <= STEPS_GAP_CM)} MPJPE 20 steps - 200 steps = {gap:+.2f} cm "
                     f"(target within {STEPS_GAP_CM} cm)")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(default_model_path()), help="bundle (default: the bundled demo model)")
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--first-seed", type=int, default=1000)
    p.add_argument("--steps", type=int, nargs="+", default=[20, 200])
    p.add_argument("--walks", type=int, default=3)
    p.add_argument("--walk-seconds", type=float, default=60.0)
    p.add_argument("--walk-seed", type=int, default=2000)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--clips-kind", choices=("nominal", "field"), default="nominal",
                   help="held-out clips as the demo makes them or with make_clip(field=True)'s variations")
    p.add_argument("--inputs", choices=("true", "replay"), default="true",
                   help="the insoles' true world frame (as s2m demo) or read as a replay reads the recording")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--seam-blend", type=int, default=0, metavar="FRAMES",
                   help="window seams blended over FRAMES frames (default 0: the model's windows as the authors' "
                   "loop joins them; the command line blends over 4, seams.py)")
    args = p.parse_args(argv)
    held = HeldOut(args.clips_kind, args.inputs)
    model = load_model(args.model, threads=args.threads)
    started = time.perf_counter()
    seeds = list(range(args.first_seed, args.first_seed + args.clips))
    results: Dict[str, object] = {"model": args.model, "clips": {}, "seconds": args.seconds,
                                  "clips_kind": args.clips_kind, "inputs": args.inputs}
    for s in args.steps:
        results["clips"][str(s)] = clip_metrics(model, seeds, args.seconds, s, held, args.seam_blend)  # type: ignore[index]
    walk_seeds = list(range(args.walk_seed, args.walk_seed + args.walks))
    results["walk"] = walk_drift(model, walk_seeds, args.walk_seconds, args.steps[0], held, args.seam_blend)
    lines = summarize(results, args.steps)
    results["summary"] = lines
    results["wall_s"] = time.perf_counter() - started
    print("\n".join(lines))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
