"""Contact stage quality: the bundled demo model with and without the stage (s2m_embedded.contact).

    python benchmarks/contact_quality.py [--model BUNDLE] [--clips 4] [--seconds 30] [--steps 20]
                                         [--recordings DIR] [--rounds 3] [--json results.json]

1. Held-out synthetic clips (the `s2m demo` walk, seed 1, then random schedules from --first-seed;
   plain integer seeds the training never used): the model's raw output, the offline stage, the live
   stage (50-frame chunks, reference forces from what it has seen) and the stage on device-rate
   (100 Hz) loads, and the offline stage whose root the insoles' own INS guides (`--contact ins`,
   contact_ins.py, on the clip's device stream), against the ground truth: skate in stance (median
   horizontal ankle speed over the
   frames whose foot force exceeds 15 % of its 95th percentile), contact agreement (stance frames whose
   foot is low and slow), MPJPE, MPJPE_legs, MPJVE_legs, MRPE, the worst per-frame foot jump within 3
   frames of a stance transition (and the ground truth's), the largest bone-length change, the root's
   error at the last frame.
2. The stage's time against the 20-step reconstruction of the same clip, interleaved (rounds, medians).
3. The shared real OpenGo walks (--recordings, replayed as `s2m replay` reads them): skate, contact
   agreement, root path length and net displacement, raw, with the stage and with the INS-guided
   stage, the root path against the insoles' own walking distance (firmware_bridge.gait_report).
Prints each figure against the targets: skate <= 2 cm/s synthetic, <= 3 cm/s real; MPJPE_legs at most
0.3 cm worse; MRPE lower; no transition jump above the ground truth's largest; bone lengths within
1e-5 m; the stage <= 5 % of the reconstruction's time; with the INS: MRPE and final root error lower
than the stage's alone, the real walks' root path within 15 % of the insoles' distance.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from firmware_bridge.gait_report import analyse, series_from_samples
from s2m_embedded import contact
from s2m_embedded.contact_ins import ins_track, track_from_series
from s2m_embedded.demo import default_model_path, demo_segments, final_root_error, held_out_clip
from s2m_embedded.inputs import load_input
from s2m_embedded.insole_gait import load_series
from s2m_embedded.metrics import compute_metrics
from s2m_embedded.model import Model, load_model
from s2m_embedded.seams import DEFAULT_SEAM_BLEND
from s2m_embedded.sequence import Motion, reconstruct

SKATE_SYNTH_CM_S = 2.0
SKATE_REAL_CM_S = 3.0
LEGS_SLACK_CM = 0.3
BONE_M = 1e-5
TIME_SHARE = 0.05
INS_DISTANCE = 0.15
CHUNK = 50  # frames per live chunk: the Reconstructor's hop at the authors' window


def live(motion: Motion, insole: np.ndarray) -> Motion:
    stage = contact.ContactStage()
    parts = []
    for s in range(0, len(motion), CHUNK):
        sl = slice(s, min(s + CHUNK, len(motion)))
        chunk = Motion(motion.global_joints[sl], motion.root[sl], motion.relative_joints[sl],
                       motion.poses_normalized[sl], start=s)
        parts.append(stage.process(chunk, insole[sl]))
    return Motion.concat(parts)


def consistency(joints: np.ndarray, insole: np.ndarray) -> Dict[str, float]:
    return {"skate": contact.skate(joints, insole), "agreement": contact.contact_agreement(joints, insole),
            "jump": contact.transition_jump(joints, insole)}


def path_figures(joints: np.ndarray) -> Dict[str, float]:
    xz = np.asarray(joints[:, 0, [0, 2]], np.float64)
    return {"path_m": float(np.linalg.norm(np.diff(xz, axis=0), axis=1).sum()),
            "net_m": float(np.linalg.norm(xz[-1] - xz[0]))}


def clip_row(model: Model, seed: int, seconds: float, steps: int, rounds: int, demo_walk: bool,
             seam: int = DEFAULT_SEAM_BLEND) -> Dict[str, object]:
    clip = held_out_clip(seconds, seed, demo_segments(seconds) if demo_walk else None, window=model.window)
    truth = clip.joints
    recon_s: List[float] = []
    stage_s: List[float] = []
    raw = out = None
    for _ in range(rounds):  # interleaved: the machine's load hits both alike
        t0 = time.perf_counter()
        raw = reconstruct(model, clip.insole, steps=steps, seed=seed, seam=seam)
        recon_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        out = contact.apply_contact(raw, clip.insole)
        stage_s.append(time.perf_counter() - t0)
    assert raw is not None and out is not None
    loads = contact.device_rate_loads(clip.insole_100, clip.frame_to_sample, clip.device_hz / clip.fps)
    t0 = time.perf_counter()
    track = track_from_series(series_from_samples(clip.samples()), clip.t, clip.insole)
    fused = contact.apply_contact(raw, clip.insole, ins=track)
    ins_s = time.perf_counter() - t0
    variants = {"raw": raw, "stage": out, "live": live(raw, clip.insole),
                "device": contact.apply_contact(raw, clip.insole, loads=loads), "ins": fused}
    row: Dict[str, object] = {"seed": seed, "walk": "demo" if demo_walk else "random",
                              "recon_s": float(np.median(recon_s)), "stage_s": float(np.median(stage_s)),
                              "ins_s": ins_s, "ins_coverage": track.coverage,
                              "truth": consistency(truth, clip.insole)}
    for name, m in variants.items():
        fig = consistency(m.global_joints, clip.insole)
        fig.update(compute_metrics(m.global_joints, truth, clip.fps))
        fig["bone_m"] = contact.bone_length_error(raw.global_joints, m.global_joints)
        fig["final_m"] = final_root_error(m.global_joints, truth)
        row[name] = fig
    return row


def real_row(model: Model, path: Path, steps: int, seam: int = DEFAULT_SEAM_BLEND) -> Dict[str, object]:
    data = load_input(path)
    insole = data.frames.features
    raw = reconstruct(model, insole, steps=steps, seed=0, seam=seam)
    report = analyse(load_series(path))  # the insoles' own gait report: distance and INS tracks
    track = ins_track(report, data.frames.t_s, insole)
    row: Dict[str, object] = {"file": path.name, "frames": len(insole), "seconds": len(insole) / 30.0,
                              "insoles_m": float(report.walking_distance_m), "ins_coverage": track.coverage,
                              "ins_strides": f"{track.strides - track.rejected}/{track.strides}"}
    for name, m in (("raw", raw), ("stage", contact.apply_contact(raw, insole)), ("live", live(raw, insole)),
                    ("ins", contact.apply_contact(raw, insole, ins=track))):
        fig = consistency(m.global_joints, insole)
        fig.update(path_figures(m.global_joints))
        fig["bone_m"] = contact.bone_length_error(raw.global_joints, m.global_joints)
        row[name] = fig
    return row


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def fmt(fig: Dict[str, float], keys: Sequence[str]) -> str:
    return " ".join(f"{k} {fig[k]:.2f}" for k in keys)


def summarize(clips: List[Dict[str, object]], reals: List[Dict[str, object]]) -> List[str]:
    lines = []
    keys = ("skate", "agreement", "jump", "MPJPE", "MPJPE_legs", "MPJVE_legs", "MRPE")
    for name in ("raw", "stage", "live", "device", "ins"):
        mean = {k: float(np.mean([c[name][k] for c in clips])) for k in keys + ("final_m",)}  # type: ignore[index]
        lines.append(f"synthetic mean, {name:6s}: " + fmt(mean, keys + ("final_m",)))
    truth_jump = [c["truth"]["jump"] for c in clips]  # type: ignore[index]
    lines.append(f"synthetic mean, truth : skate {np.mean([c['truth']['skate'] for c in clips]):.2f} "  # type: ignore[index]
                 f"agreement {np.mean([c['truth']['agreement'] for c in clips]):.2f} "  # type: ignore[index]
                 f"jump {np.mean(truth_jump):.2f}")
    for r in reals:
        lines.append(f"real {r['file']} ({r['seconds']:.1f} s): " + " | ".join(
            f"{name} " + fmt(r[name], ("skate", "agreement", "jump", "path_m", "net_m"))  # type: ignore[arg-type]
            for name in ("raw", "stage", "live", "ins")) + f" | insoles {r['insoles_m']:.2f} m")
    worst_skate = max(c["stage"]["skate"] for c in clips)  # type: ignore[index]
    lines.append(f"{verdict(worst_skate <= SKATE_SYNTH_CM_S)} skate in stance, synthetic: worst clip "
                 f"{worst_skate:.2f} cm/s with the stage (raw mean "
                 f"{np.mean([c['raw']['skate'] for c in clips]):.2f}; target <= {SKATE_SYNTH_CM_S})")  # type: ignore[index]
    if reals:
        worst_real = max(r["stage"]["skate"] for r in reals)  # type: ignore[index]
        raw_real = ", ".join(f"{r['raw']['skate']:.2f}" for r in reals)  # type: ignore[index]
        lines.append(f"{verdict(worst_real <= SKATE_REAL_CM_S)} skate in stance, real walks: worst "
                     f"{worst_real:.2f} cm/s (raw {raw_real}; target <= {SKATE_REAL_CM_S})")
    legs = float(np.mean([c["stage"]["MPJPE_legs"] - c["raw"]["MPJPE_legs"] for c in clips]))  # type: ignore[index]
    lines.append(f"{verdict(legs <= LEGS_SLACK_CM)} MPJPE_legs {legs:+.2f} cm with the stage "
                 f"(target <= +{LEGS_SLACK_CM})")
    mrpe_raw = float(np.mean([c["raw"]["MRPE"] for c in clips]))  # type: ignore[index]
    mrpe = float(np.mean([c["stage"]["MRPE"] for c in clips]))  # type: ignore[index]
    lines.append(f"{verdict(mrpe < mrpe_raw)} MRPE {mrpe:.2f} cm with the stage, {mrpe_raw:.2f} raw (target lower)")
    over = [(c["seed"], c["stage"]["jump"], c["truth"]["jump"]) for c in clips  # type: ignore[index]
            if c["stage"]["jump"] > max(truth_jump)]  # type: ignore[index]
    raw_over = sum(1 for c in clips if c["raw"]["jump"] > max(truth_jump))  # type: ignore[index]
    lines.append(f"{verdict(not over)} transition jumps: worst {max(c['stage']['jump'] for c in clips):.2f} cm "  # type: ignore[index]
                 f"with the stage, {max(c['raw']['jump'] for c in clips):.2f} raw, ground truth's largest "  # type: ignore[index]
                 f"{max(truth_jump):.2f}; clips above it: {len(over)} with the stage, {raw_over} raw")
    bone = max(max(c[n]["bone_m"] for n in ("stage", "live", "device")) for c in clips)  # type: ignore[index]
    lines.append(f"{verdict(bone <= BONE_M)} bone lengths: largest change {bone:.2e} m (target <= {BONE_M:g})")
    ins_mrpe = float(np.mean([c["ins"]["MRPE"] for c in clips]))  # type: ignore[index]
    lines.append(f"{verdict(ins_mrpe < mrpe)} MRPE {ins_mrpe:.2f} cm with the INS-guided stage, {mrpe:.2f} with the "
                 f"stage alone, {mrpe_raw:.2f} raw (target lower than the stage's)")
    fin = {n: float(np.mean([c[n]["final_m"] for c in clips])) for n in ("raw", "stage", "ins")}  # type: ignore[index]
    lines.append(f"{verdict(fin['ins'] < fin['stage'])} final root error {fin['ins']:.3f} m with the INS, "
                 f"{fin['stage']:.3f} stage alone, {fin['raw']:.3f} raw (target lower than the stage's)")
    legs_ins = float(np.mean([c["ins"]["MPJPE_legs"] - c["raw"]["MPJPE_legs"] for c in clips]))  # type: ignore[index]
    over_ins = sum(1 for c in clips if c["ins"]["jump"] > max(truth_jump))  # type: ignore[index]
    lines.append(f"{verdict(legs_ins <= LEGS_SLACK_CM)} MPJPE_legs {legs_ins:+.2f} cm with the INS-guided stage; "
                 f"transition jumps: worst {max(c['ins']['jump'] for c in clips):.2f} cm, "  # type: ignore[index]
                 f"clips above the ground truth's largest: {over_ins}")
    for r in reals:
        ratio = r["ins"]["path_m"] / r["insoles_m"]  # type: ignore[index,operator]
        lines.append(f"{verdict(abs(ratio - 1) <= INS_DISTANCE)} {r['file']}: root path {r['ins']['path_m']:.2f} m "  # type: ignore[index]
                     f"with the INS ({100 * (ratio - 1):+.1f} %), {r['stage']['path_m']:.2f} m stage alone, "  # type: ignore[index]
                     f"insoles {r['insoles_m']:.2f} m (target within {100 * INS_DISTANCE:.0f} %); skate "
                     f"{r['ins']['skate']:.2f} cm/s (target <= {SKATE_REAL_CM_S}), strides trusted {r['ins_strides']}")  # type: ignore[index]
    ins_share = float(np.median([c["ins_s"] / c["recon_s"] for c in clips]))
    lines.append(f"INS guide + stage: median {1000 * float(np.median([c['ins_s'] for c in clips])):.0f} ms per clip = "
                 f"{100 * ins_share:.1f} % of a reconstruction (one pass, not interleaved)")
    share = float(np.median([c["stage_s"] / c["recon_s"] for c in clips]))
    stage_ms = 1000 * float(np.median([c["stage_s"] for c in clips]))
    lines.append(f"{verdict(share <= TIME_SHARE)} stage time: median {stage_ms:.0f} ms per clip = "
                 f"{100 * share:.1f} % of a reconstruction "
                 f"({np.median([c['recon_s'] for c in clips]):.2f} s; target <= {100 * TIME_SHARE:.0f} %)")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(default_model_path()), help="bundle (default: the bundled demo model)")
    p.add_argument("--clips", type=int, default=4, help="synthetic clips: the demo walk, then random ones")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--first-seed", type=int, default=1000)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--rounds", type=int, default=2, help="interleaved timing rounds per clip")
    p.add_argument("--recordings", default=str(Path(__file__).resolve().parents[2] / "shared" / "recordings"),
                   help="folder of OpenGo .txt walks (default ../shared/recordings)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--seam-blend", type=int, default=DEFAULT_SEAM_BLEND, metavar="FRAMES",
                   help=f"the network's output as the command line makes it (default {DEFAULT_SEAM_BLEND}; 0: the "
                   "authors' windows, seams.py)")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args(argv)
    model = load_model(args.model, threads=args.threads)
    started = time.perf_counter()
    clips = []
    seeds = [1] + list(range(args.first_seed, args.first_seed + max(0, args.clips - 1)))
    for i, seed in enumerate(seeds[: max(1, args.clips)]):
        row = clip_row(model, seed, args.seconds, args.steps, max(1, args.rounds), demo_walk=(i == 0),
                       seam=args.seam_blend)
        clips.append(row)
        print(f"  seed {seed} ({row['walk']}): raw {fmt(row['raw'], ('skate', 'MPJPE_legs', 'MRPE', 'jump'))} | "
              f"stage {fmt(row['stage'], ('skate', 'MPJPE_legs', 'MRPE', 'jump'))} | "
              f"ins {fmt(row['ins'], ('skate', 'MPJPE_legs', 'MRPE', 'jump', 'final_m'))} | truth jump "
              f"{row['truth']['jump']:.2f} | {1000 * row['stage_s']:.0f} ms vs {row['recon_s']:.2f} s", flush=True)
    reals = []
    folder = Path(args.recordings)
    for path in sorted(folder.glob("*.txt")) if folder.is_dir() else []:
        if path.name.startswith("LICENSE"):
            continue
        reals.append(real_row(model, path, args.steps, args.seam_blend))
        print(f"  {path.name}: raw {fmt(reals[-1]['raw'], ('skate', 'path_m'))} | stage "
              f"{fmt(reals[-1]['stage'], ('skate', 'path_m'))} | ins {fmt(reals[-1]['ins'], ('skate', 'path_m'))} | "
              f"insoles {reals[-1]['insoles_m']:.2f} m", flush=True)
    if not reals:
        print(f"  (no real walks: {folder} has no OpenGo .txt files)")
    lines = summarize(clips, reals)
    print("\n".join(lines))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"clips": clips, "real": reals, "summary": lines,
                       "wall_s": time.perf_counter() - started}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
