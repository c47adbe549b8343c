"""`s2m demo`: reconstruct a held-out synthetic walk with the bundled demo model.

    s2m demo [-o DIR] [--steps N] [--seconds S] [--seed S] [--contact ins|on|off]

Needs nothing but this package: the walk and its insole readings are synthesised
(firmware_bridge.synthetic, seeds the demo model never trained on), reconstructed from the insole
readings alone, and compared with the synthetic ground truth. Writes DIR/demo.bvh (the
reconstruction), DIR/truth.bvh (the ground truth) and DIR/demo.npz (poses, insole input,
ground-truth `joints`, metrics); prints the paper's metrics. The contact stage (contact.py) plants
the feet the insoles say are down unless `--contact off` (by default, `ins`, its root guided by the
insoles' own INS on the walk's device-rate stream, contact_ins.py); the raw output's metrics and both skate /
contact agreement figures are printed next to the stage's.
"""
from __future__ import annotations

import argparse
import sys
from typing import TextIO

from .cli_args import add_seam_argument, check_seam_blend
from .contact import add_contact_argument, format_consistency
from .demo import DEFAULT_SECONDS, DEFAULT_SEED, DEFAULT_STEPS, DemoResult, run_demo, segment_summary
from .kernels import check_threads
from .metrics import format_metrics
from .seams import DEFAULT_SEAM_BLEND


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--out", default="s2m-demo", metavar="DIR",
                        help="directory for demo.bvh, truth.bvh and demo.npz (default: ./s2m-demo)")
    parser.add_argument("--steps", type=int, default=None, metavar="N",
                        help="respaced DDPM steps per window, 1..diffusion_T (default: the bundle's recommended "
                             f"steps, {DEFAULT_STEPS} for the demo model; diffusion_T, 1000 for it, is the full chain)")
    parser.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                        help=f"length of the synthetic walk (default {DEFAULT_SECONDS:g} s)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED,
                        help=f"held-out seed: the walker, the walk and the sampler noise (default {DEFAULT_SEED})")
    parser.add_argument("--model", metavar="BUNDLE", help="another .s2m.npz bundle (default: the bundled demo model)")
    parser.add_argument("--threads", type=int, default=None,
                        help="compute cores (default: $S2M_THREADS, else one or all, whichever is measured faster)")
    add_seam_argument(parser, recorded=False)
    add_contact_argument(parser)


def report(result: DemoResult, out: TextIO) -> None:
    clip, motion = result.clip, result.motion
    info = motion.info
    duration = len(clip.t) / clip.fps
    print(f"synthetic walk (held out): {duration:.1f} s, {len(clip.t)} frames, height {clip.height:.2f} m: "
          f"{segment_summary(clip)}", file=out)
    print(f"reconstructed from the insoles in {result.seconds_reconstructing:.1f} s "
          f"({duration / max(result.seconds_reconstructing, 1e-9):.1f}x real time): {info['windows']} windows, "
          f"{info['steps']} {info['sampler']} steps", file=out)
    print(f"metrics vs ground truth: {format_metrics(result.metrics)}", file=out)
    if result.raw_metrics is not None:
        c = result.consistency
        print(f"  without the contact stage: {format_metrics(result.raw_metrics)}", file=out)
        print(f"contact stage ({1000 * result.seconds_contact:.0f} ms): {format_consistency(c['stage'], c['raw'])}; "
              f"ground truth {c['truth']['skate']:.2f} cm/s, {c['truth']['agreement']:.1f} %", file=out)
    print(f"mean-pose baseline:      MPJPE {result.baseline['MPJPE']:.2f} cm · "
          f"MPJPE_legs {result.baseline['MPJPE_legs']:.2f} cm", file=out)
    share = 100.0 * result.root_error_m / max(result.travelled_m, 1e-9)
    print(f"root: travelled {result.travelled_m:.1f} m, final error {result.root_error_m:.2f} m ({share:.1f} %)",
          file=out)
    print("wrote " + ", ".join(str(p) for p in result.files), file=out)


def run(args: argparse.Namespace) -> int:
    if args.threads is not None:
        check_threads(args.threads)
    seam = DEFAULT_SEAM_BLEND if args.seam_blend is None else check_seam_blend(args.seam_blend)
    result = run_demo(args.out, steps=args.steps, seconds=args.seconds, seed=args.seed, model_path=args.model,
                      threads=args.threads, contact=args.contact, seam=seam)
    report(result, sys.stdout)
    return 0
