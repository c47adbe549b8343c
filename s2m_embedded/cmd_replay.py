"""`s2m replay RECORDING`: reconstruct a recorded session offline into BVH / NPZ / JSONL files.

    s2m replay walk.txt -o walk.bvh -o walk.npz [--steps 10] [--sampler ddim] [--ring poses]

RECORDING is one of
- a Moticon OpenGo text export: IMU-frame acceleration, turned into the world frame by the
  in-the-wild orientation filter (firmware_bridge.imu_frame, `--gain`), resampled to 30 Hz;
- a session recorded by `s2m run --record` (session_file.py; its `.partial` too): the same steps
  with the same settings, so the model sees exactly the frames the live session saw;
- an `.npz` with `insole` [F, 50] (model-ready: dataset units, world-frame acceleration) and
  optionally `joints` [F, 22, 3] ground truth (metres): the paper's metrics are then printed in cm
  (metrics.py). Our own output `.npz` files qualify (their `insole` is the model input).

Frames where an insole was silent are filled as `s2m run` does (session_file.GapFiller). The
output format follows each `-o` file's extension (outputs.py). Windows are reconstructed one at a
time by the streaming `Reconstructor` (the same numbers as `s2m run` on the same frames), which
lets a progress bar run on stderr; the summary (frames, duration, steps, speed) ends on stderr.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, TextIO

import numpy as np

from firmware_bridge.imu_frame import DEFAULT_GAIN
from firmware_bridge.opengo import Event, read_opengo

from . import __version__
from .errors import S2MError
from .kernels import check_threads
from .metrics import compute_metrics, format_metrics
from .model import Model, load_model
from .outputs import check_outputs, event_records, write_outputs
from .ring import PoseWriter
from .scheduler import SAMPLERS
from .sequence import FPS, Motion, Reconstructor, plan_windows
from .session_file import FORMAT_KEY, FrameTable, read_session, session_frames

DEFAULT_RING_CAPACITY = 1024  # 34 s of poses at 30 Hz


# ---- the model ---------------------------------------------------------------------------------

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


def check_sampling_args(args: argparse.Namespace, model: Model) -> None:
    """--steps and --w against the model (one-line errors before any work)."""
    T = model.diffusion_steps
    if args.steps is not None and not 1 <= args.steps <= T:
        raise S2MError(f"--steps {args.steps}: this model's chain has {T} steps; give 1..{T}")
    if not (math.isfinite(args.w) and args.w >= 0):
        raise S2MError(f"--w {args.w}: give a guidance weight >= 0 (1 = conditioned only)")


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by `s2m replay` and `s2m run`."""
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
    parser.add_argument("--threads", type=int, metavar="N", help="threads for the network (default: all cores)")
    parser.add_argument("-o", "--output", action="append", default=[], metavar="OUT",
                        help="output file, format by extension: .bvh, .npz or .jsonl (repeat for several)")
    parser.add_argument("--skeleton", metavar="BVH",
                        help="skeleton template for .bvh outputs (default: UnderPressure subject S1)")
    parser.add_argument("--ring", metavar="NAME", help="also publish the poses to this shared-memory ring")
    parser.add_argument("--ring-capacity", type=int, default=DEFAULT_RING_CAPACITY, metavar="N",
                        help=f"poses the ring holds (default {DEFAULT_RING_CAPACITY})")
    parser.add_argument("--gain", type=float, metavar="G",
                        help=f"orientation filter gain of the IMU frame, rad/s per rad (default {DEFAULT_GAIN}; "
                        "0 = pure gyro integration as in the paper; a --record file's own gain by default)")


def resolve_sampling(args: argparse.Namespace, model: Model, header: Optional[Dict[str, str]] = None) -> None:
    """Fill --sampler/--w/--seed/--steps left unset: from a session's header (so a replay repeats the
    live run), else the model bundle's recommended steps and sampler (bundle.recommended_sampling),
    guidance 1 and seed 0."""
    header = header or {}
    defaults = {"sampler": ("Sampler", str, model.default_sampler), "w": ("Guidance", float, 1.0),
                "seed": ("Seed", int, 0), "steps": ("Steps", int, model.default_steps)}
    for name, (key, kind, default) in defaults.items():
        if getattr(args, name) is not None:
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING",
                        help="OpenGo text export, `s2m run --record` file, or .npz with insole [F, 50]")
    add_model_arguments(parser)
    parser.add_argument("--pace", type=float, default=0.0, metavar="X",
                        help="publish poses at X times real time (for ring consumers; default 0 = at once)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


# ---- the input ---------------------------------------------------------------------------------

@dataclass
class ReplayInput:
    """What a recording gives the model: frames, and ground truth when the file has it."""

    frames: FrameTable
    kind: str  # "opengo", "session" or "npz"
    truth: Optional[np.ndarray] = None  # [F, 22, 3]
    gain: Optional[float] = None
    notes: List[str] = field(default_factory=list)
    header: Dict[str, str] = field(default_factory=dict)  # a session recording's header lines
    events: List[Event] = field(default_factory=list)  # an OpenGo export's marked events


def _is_session_file(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096).decode("utf-8", "replace")
    return any(line.startswith(f"# {FORMAT_KEY}:") for line in head.splitlines())


def _load_npz(path: Path) -> ReplayInput:
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as e:
        raise S2MError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
    if "insole" not in data:
        raise S2MError(f"{path}: no 'insole' array; an .npz input needs insole [F, 50] "
                       f"(has: {', '.join(sorted(data)) or 'nothing'})")
    insole = np.asarray(data["insole"], np.float32)
    if insole.ndim != 2 or insole.shape[1] != 50:
        raise S2MError(f"{path}: 'insole' has shape {list(insole.shape)}, [frames, 50] expected")
    F = len(insole)
    truth = None
    if "joints" in data:
        truth = np.asarray(data["joints"], np.float32)
        if truth.shape != (F, 22, 3):
            raise S2MError(f"{path}: 'joints' has shape {list(truth.shape)}, [{F}, 22, 3] expected "
                           "(one pose per insole frame)")
    t = np.asarray(data["t"], np.float64) if "t" in data and data["t"].shape == (F,) else np.arange(F) / FPS
    flags = np.asarray(data["flags"], np.uint32) if "flags" in data and data["flags"].shape == (F,) \
        else np.zeros(F, np.uint32)
    return ReplayInput(FrameTable(t, insole, flags), "npz", truth)


def load_input(path: Path, gain: Optional[float] = None) -> ReplayInput:
    """Read RECORDING (module docstring) into model frames."""
    if not path.is_file():
        raise S2MError(f"{path}: no such recording")
    if path.suffix.lower() == ".npz":
        return _load_npz(path)
    if _is_session_file(path):
        session = read_session(path)
        g = session.gain if gain is None else gain
        result = ReplayInput(session_frames(session.samples, g), "session", gain=g, header=session.meta)
        if not session.complete:
            result.notes.append("partial recording: the session did not end cleanly; replaying what was saved")
        return result
    g = DEFAULT_GAIN if gain is None else gain
    recording = read_opengo(path)
    # streamed: the file's rows pass through once, only the 30 Hz frames are kept
    return ReplayInput(session_frames(recording.samples(), g), "opengo", gain=g, events=recording.events)


# ---- progress ----------------------------------------------------------------------------------

class Progress:
    """A progress bar on a terminal (redrawn at most 10 times a second), else a line every 5 s."""

    def __init__(self, total: int, stream: TextIO, label: str, enabled: bool = True) -> None:
        self.total = max(1, total)
        self.stream = stream
        self.label = label
        self.enabled = enabled
        self.tty = enabled and hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.monotonic()
        self._last = 0.0 if self.tty else self.t0  # a log gets its first line after 5 s, not at once
        self._drawn = False

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        interval = 0.1 if self.tty else 5.0
        if now - self._last < interval and done < self.total:
            return
        self._last = now
        elapsed = now - self.t0
        eta = elapsed / done * (self.total - done) if done else float("nan")
        eta_text = f"ETA {eta:.0f} s" if math.isfinite(eta) else "ETA ?"
        if self.tty:
            width = 30
            filled = int(width * done / self.total)
            self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                              f"{done}/{self.total} windows {eta_text} ")
            self._drawn = True
        elif done < self.total:
            self.stream.write(f"{self.label}: {done}/{self.total} windows ({100 * done / self.total:.0f}%), "
                              f"{eta_text}\n")
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()


# ---- reconstruction ----------------------------------------------------------------------------

def reconstruct_windows(model: Model, insole: np.ndarray, *, steps: Optional[int], sampler: str, w: float,
                        seed: int, vertical_th: bool,
                        on_poses: Callable[[Motion, int], None]) -> Motion:
    """Reconstruct the whole sequence window by window; on_poses(new poses, windows done) after each."""
    W = model.window
    rec = Reconstructor(model, steps=steps, sampler=sampler, w=w, seed=seed, vertical_th=vertical_th)
    parts: List[Motion] = []
    windows = 0
    hop = W // 2
    # The first window needs W frames, each later one `hop` more: feed exactly that much per push.
    edges = list(range(W, len(insole), hop))
    start = 0
    for end in edges:
        part = rec.push(insole[start:end])
        start = end
        if len(part):
            windows += 1
            parts.append(part)
            on_poses(part, windows)
    rest = insole[start:]
    if len(rest):
        part = rec.push(rest)
        if len(part):
            windows += 1
            parts.append(part)
            on_poses(part, windows)
    part = rec.flush()
    if len(part):
        windows += 1
        parts.append(part)
        on_poses(part, windows)
    motion = Motion.concat(parts)
    motion.info = {"frames": len(motion), "windows": windows, "steps": rec.steps, "sampler": sampler, "w": w}
    return motion


def publish(ring: PoseWriter, part: Motion, frames: FrameTable, pace: float, t0: float) -> None:
    """Write poses to the ring: at once, or each when it is due at `pace` x real time from t0."""
    span = slice(part.start, part.start + len(part))
    if pace <= 0:
        ring.write_many(part.global_joints, part.root, frames.t_s[span], frames.flags[span])
        return
    for k in range(len(part)):
        f = part.start + k
        delay = t0 + f / (FPS * pace) - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        ring.write(part.global_joints[k], part.root[k], float(frames.t_s[f]), int(frames.flags[f]))


def _config(args: argparse.Namespace, model: Model, model_file: Path, data: ReplayInput,
            steps: int) -> Dict[str, Any]:
    return {
        "command": "s2m replay", "version": __version__, "source": str(args.recording), "source_kind": data.kind,
        "model": str(model_file), "model_name": model.config.get("name"), "normalizer_id": model.normalizer.id,
        "window": model.window, "diffusion_T": model.diffusion_steps, "steps": steps, "sampler": args.sampler,
        "w": args.w, "seed": args.seed, "vertical_th": bool(args.vertical_th), "gain": data.gain, "fps": FPS,
        "frames": len(data.frames), "dropped_leading_frames": data.frames.dropped,
        "held_frames": data.frames.held, "events": len(data.events),
    }


def run(args: argparse.Namespace) -> int:
    err = sys.stderr
    outputs = check_outputs(args.output)
    if args.threads is not None:
        check_threads(args.threads)
    if args.ring is not None and not 2 <= args.ring_capacity:
        raise S2MError(f"--ring-capacity {args.ring_capacity}: give at least 2")
    if args.skeleton is not None and not Path(args.skeleton).is_file():
        raise S2MError(f"--skeleton {args.skeleton}: no such BVH file")
    if args.gain is not None and not (math.isfinite(args.gain) and args.gain >= 0):
        raise S2MError(f"--gain {args.gain}: give a number >= 0")
    path = Path(args.recording)
    if not (math.isfinite(args.pace) and args.pace >= 0):
        raise S2MError(f"--pace {args.pace}: give a number >= 0 (times real time; 0 = as fast as possible)")
    data = load_input(path, args.gain)
    model_file = model_path(args.model, data.header.get("Model"))
    model = load_model(model_file, threads=args.threads)
    resolve_sampling(args, model, data.header)
    F, W = len(data.frames), model.window
    for note in data.notes:
        print(f"s2m replay: {path}: {note}", file=err)
    if F < W:
        raise S2MError(f"{path}: {F} frames ({F / FPS:.2f} s at 30 Hz) after dropping {data.frames.dropped} "
                       f"without both insoles; the model needs at least {W}: use a longer recording")
    if not outputs and args.ring is None:
        print("s2m replay: no -o or --ring given: reconstructing for the summary only", file=err)
    total_windows = len(plan_windows(F, W))
    progress = Progress(total_windows, err, "s2m replay", enabled=not args.quiet)
    ring = PoseWriter(args.ring, args.ring_capacity, fps=FPS) if args.ring else None
    frames = data.frames

    t0 = time.monotonic()

    def on_poses(part: Motion, done: int) -> None:
        if ring is not None:
            publish(ring, part, frames, args.pace, t0)
        progress.update(done)

    try:
        motion = reconstruct_windows(model, frames.features, steps=args.steps, sampler=args.sampler, w=args.w,
                                     seed=args.seed, vertical_th=args.vertical_th, on_poses=on_poses)
    finally:
        progress.close()
        if ring is not None:
            ring.close()
    wall = time.monotonic() - t0
    steps = int(motion.info["steps"])
    metrics = compute_metrics(motion.global_joints, data.truth, FPS) if data.truth is not None else None
    events = event_records(data.events, frames.t_s, FPS) if data.events else None
    written = write_outputs(outputs, motion, config=_config(args, model, model_file, data, steps),
                            insole=frames.features, flags=frames.flags, t=frames.t_s,
                            skeleton=args.skeleton, metrics=metrics, events=events)
    duration = F / FPS
    print(f"s2m replay: {path.name}: {F} frames ({duration:.2f} s at 30 Hz), {motion.info['windows']} windows "
          f"x {steps} steps ({args.sampler}, w {args.w:g}) in {wall:.2f} s = {duration / max(wall, 1e-9):.1f}x "
          f"real time", file=err)
    if frames.dropped or frames.held:
        print(f"s2m replay: input: {frames.dropped} leading frames without both insoles dropped, "
              f"{frames.held} frames with a silent insole held", file=err)
    if written:
        print(f"s2m replay: wrote {', '.join(str(p) for p in written)}", file=err)
    if ring is not None:
        print(f"s2m replay: published {len(motion)} poses to ring {ring.name!r} (now closed)", file=err)
    if metrics is not None:
        print(f"s2m replay: vs ground truth: {format_metrics(metrics)}", file=err)
        print(json.dumps({"metrics": metrics}), file=sys.stdout)
    return 0
