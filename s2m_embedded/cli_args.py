"""Command-line options shared by `s2m replay` and `s2m run`, and their checks.

Each check raises S2MError with one line naming the option and what to give instead, before any
work is done.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any, Dict, List, Optional

from firmware_bridge.imu_frame import DEFAULT_CALIBRATION_S, DEFAULT_GAIN
from firmware_bridge.resample import MAX_CLOCK_GAP_S

from .contact import add_contact_argument
from .errors import S2MError
from .kernels import check_threads
from .model import Model
from .outputs import check_outputs
from .scheduler import SAMPLERS
from .seams import DEFAULT_SEAM_BLEND
from .sequence import MAX_SEAM

DEFAULT_RING_CAPACITY = 1024  # 34 s of poses at 30 Hz


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """The model and its sampler."""
    parser.add_argument("--model", metavar="BUNDLE", help="model bundle (.s2m.npz from s2m-convert); "
                        "default: the bundled demo model")
    parser.add_argument("--steps", type=int, metavar="N",
                        help="sampler steps per window, 1..diffusion_T (default: the steps the bundle recommends, "
                        "`s2m info` shows them: 20 for the demo model; a --record file's own steps)")
    parser.add_argument("--sampler", choices=sorted(SAMPLERS),
                        help="ddpm (the authors', ancestral) or ddim (deterministic); default: the bundle's, ddpm")
    parser.add_argument("--w", type=float, metavar="W",
                        help="guidance weight (default 1; below 1 also runs the unconditioned pass)")
    parser.add_argument("--seed", type=int, help="noise seed (default 0)")
    parser.add_argument("--vertical-th", action="store_true",
                        help="zero small vertical root displacements (the authors' vertical_th option)")
    parser.add_argument("--threads", type=int, metavar="N",
                        help="cores for the network (default: $S2M_THREADS, else one or all, whichever is measured "
                             "faster)")
    parser.add_argument("--hop", type=int, metavar="H",
                        help="frames between windows, 1..W/2: each window inpaints its first W - H frames from the "
                        "one before and emits its last H (default W/2 = 50, the authors'; a --record file's own "
                        "hop). Smaller: poses sooner after their insole frames, W/H windows of work per W frames")
    add_seam_argument(parser)
    add_contact_argument(parser)


def add_seam_argument(parser: argparse.ArgumentParser, recorded: bool = True) -> None:
    own = "; a --record file's own" if recorded else ""
    parser.add_argument("--seam-blend", type=int, metavar="FRAMES",
                        help="each window's first poses continue from the last pose emitted before them, the "
                        f"difference let go over FRAMES frames (default {DEFAULT_SEAM_BLEND}{own}; "
                        "0: the windows as the network makes them, the authors' output)")


def check_seam_blend(frames: int) -> int:
    if not 0 <= frames <= MAX_SEAM:
        raise S2MError(f"--seam-blend {frames}: give 0 (off: the authors' windows) to {MAX_SEAM} frames")
    return frames


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the poses go: files and a shared-memory ring."""
    parser.add_argument("-o", "--output", action="append", default=[], metavar="OUT",
                        help="output file, format by extension: .bvh, .npz or .jsonl (repeat for several)")
    parser.add_argument("--skeleton", metavar="BVH",
                        help="skeleton template for .bvh outputs (default: UnderPressure subject S1)")
    parser.add_argument("--ring", metavar="NAME", help="also publish the poses to this shared-memory ring")
    parser.add_argument("--ring-capacity", type=int, default=DEFAULT_RING_CAPACITY, metavar="N",
                        help=f"poses the ring holds (default {DEFAULT_RING_CAPACITY})")


def add_gain_argument(parser: argparse.ArgumentParser) -> None:
    """The orientation filter that turns IMU-frame acceleration into the world frame."""
    parser.add_argument("--gain", type=float, metavar="G",
                        help=f"orientation filter gain of the IMU frame, rad/s per rad (default {DEFAULT_GAIN}; "
                        "0 = pure gyro integration as in the paper; a --record file's own gain by default)")
    parser.add_argument("--calibration", type=float, metavar="SECONDS",
                        help=f"the insoles' IMU calibration: the first SECONDS of each insole are taken as standing "
                        f"still to find which way is up (default {DEFAULT_CALIBRATION_S:g}; a --record file's own; "
                        "0 for a recording that starts in motion: the insoles are taken as lying flat). Those frames "
                        "get poses too, once the calibration is known")
    parser.add_argument("--max-gap", type=float, metavar="SECONDS",
                        help=f"a clock jump or silence of both insoles longer than this ends the frames there and "
                        f"they go on after it, the first pose flagged (bit 9), nothing made in between (default "
                        f"{MAX_CLOCK_GAP_S:g}; a --record file's own)")


def model_path(arg: Optional[str], recorded: Optional[str] = None) -> Path:
    """--model; else the model a session was recorded with, if it is still there; else the bundled
    demo model (s2m_embedded.demo, when the install has one)."""
    if arg:
        return Path(arg)
    if recorded and Path(recorded).is_file():
        return Path(recorded)
    try:
        from .demo import default_model_path  # type: ignore[import-not-found]
    except ImportError:
        default_model_path = None
    path = Path(default_model_path()) if default_model_path is not None else None
    if path is None or not path.is_file():
        raise S2MError("no --model given and no bundled demo model: pass --model BUNDLE "
                       "(a .s2m.npz written by s2m-convert)")
    return path


def resolve_sampling(args: argparse.Namespace, model: Model, header: Optional[Dict[str, str]] = None) -> None:
    """Fill --sampler/--w/--seed/--steps/--hop/--seam-blend left unset: from a session's header (so a
    replay repeats the live run), else the model bundle's recommended steps and sampler
    (bundle.recommended_sampling), guidance 1, seed 0, hop W/2 and the default seam blend (0 for a
    session recorded without the key: its windows were not blended); then check them against the model."""
    header = header or {}
    seam_default = 0 if "Steps" in header and "Seam-blend" not in header else DEFAULT_SEAM_BLEND
    defaults = {"sampler": ("Sampler", str, model.default_sampler), "w": ("Guidance", float, 1.0),
                "seed": ("Seed", int, 0), "steps": ("Steps", int, model.default_steps),
                "hop": ("Hop", int, model.window // 2), "seam_blend": ("Seam-blend", int, seam_default)}
    for name, (key, kind, default) in defaults.items():
        if getattr(args, name, None) is not None:
            continue
        value: Any = default
        if key in header:
            try:
                value = kind(header[key])
            except ValueError:
                raise S2MError(f"session header '{key}: {header[key]}' is not a valid {name}") from None
        setattr(args, name, value)
    if args.sampler not in SAMPLERS:
        raise S2MError(f"sampler {args.sampler!r}: choose one of {', '.join(sorted(SAMPLERS))}")
    check_sampling_args(args, model)


def check_sampling_args(args: argparse.Namespace, model: Model) -> None:
    """--steps, --hop, --seam-blend and --w against the model."""
    T = model.diffusion_steps
    if args.steps is not None and not 1 <= args.steps <= T:
        raise S2MError(f"--steps {args.steps}: this model's chain has {T} steps; give 1..{T}")
    W = model.window
    hop = getattr(args, "hop", None)
    if hop is not None and not 1 <= hop <= W // 2:
        raise S2MError(f"--hop {hop}: this model's window is {W} frames; give 1..{W // 2} (frames between windows)")
    if getattr(args, "seam_blend", None) is not None:
        check_seam_blend(args.seam_blend)
    if not (math.isfinite(args.w) and args.w >= 0):
        raise S2MError(f"--w {args.w}: give a guidance weight >= 0 (1 = conditioned only)")


def check_threads_arg(args: argparse.Namespace) -> None:
    if args.threads is not None:
        check_threads(args.threads)


def check_output_args(args: argparse.Namespace) -> List[Path]:
    """-o, --ring-capacity and --skeleton; returns the output paths."""
    outputs = check_outputs(args.output)
    if args.ring is not None and args.ring_capacity < 2:
        raise S2MError(f"--ring-capacity {args.ring_capacity}: give at least 2")
    if args.skeleton is not None and not Path(args.skeleton).is_file():
        raise S2MError(f"--skeleton {args.skeleton}: no such BVH file")
    return outputs


def check_gain(args: argparse.Namespace) -> None:
    """--gain and --calibration (the IMU frame's settings)."""
    if args.gain is not None and not (math.isfinite(args.gain) and args.gain >= 0):
        raise S2MError(f"--gain {args.gain}: give a number >= 0")
    max_gap = getattr(args, "max_gap", None)
    if max_gap is not None and not (math.isfinite(max_gap) and 0 < max_gap <= 3600):
        raise S2MError(f"--max-gap {max_gap}: give the seconds without samples that end a segment, over 0 and at "
                       f"most 3600 (default {MAX_CLOCK_GAP_S:g})")
    calibration = getattr(args, "calibration", None)
    if calibration is not None and not (math.isfinite(calibration) and 0 <= calibration <= 60):
        raise S2MError(f"--calibration {calibration}: give the seconds of standing still at the start, 0..60 "
                       "(0: the recording starts in motion)")
