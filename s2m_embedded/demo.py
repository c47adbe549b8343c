"""The embedded default: the bundled demo model and a held-out synthetic walk to run it on.

`data/demo.s2m.npz` is a small Step2Motion model (d = 128, 2 layers, T = 1000) trained on
synthetic clips by `weights_tools/train_demo.py` (see weights_tools/TRAINING.md). Its training
clips come from 3-word seeds (`firmware_bridge.synthetic.dataset_seed`); everything here uses
plain integer seeds below 2**32, which never produce a training clip, so the demo and the
quality figures are measured on motion the model has never seen.

`run_demo` makes the walk, reconstructs it from its insole readings alone, and scores the
reconstruction against the synthetic ground truth with the paper's metrics (metrics.py), next to
the mean-pose baseline (the training set's mean pose, which the normalizer stores, in every frame).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from firmware_bridge import synthetic
from firmware_bridge.gait_report import series_from_samples

from .atomic import atomic_file
from .bvh import write_bvh
from .contact import apply_contact, consistency
from .contact_ins import InsTrack, track_from_series
from .errors import S2MError
from .floor import FloorPlacement
from .metrics import compute_metrics, mpjpe, mpjpe_legs
from .model import Model, load_model
from .outputs import npz_arrays
from .seams import DEFAULT_SEAM_BLEND
from .sequence import Motion, reconstruct

DEMO_BUNDLE = "demo.s2m.npz"
# The steps the README's quality table was measured at (as accurate as 200, TRAINING.md, and 10x
# faster); train_demo records them as the demo bundle's `defaults`, which the commands then use.
DEFAULT_STEPS = 20
DEFAULT_SECONDS = 30.0
DEFAULT_SEED = 1
SEED_LIMIT = 2**32  # larger integers could spell a training seed's words (synthetic.dataset_seed)
# The demo walk, as fractions of its duration: walking, a turn, walking on, a short stop.
DEMO_PLAN: Tuple[Tuple[str, float], ...] = (("walk", 0.4), ("turn", 0.25), ("walk", 0.25), ("stop", 0.1))
FILES = ("demo.bvh", "truth.bvh", "demo.npz")

PathLike = Union[str, Path]


def default_model_path() -> Path:
    """The bundled demo model (package data); it may be absent from a source tree not yet trained."""
    return Path(__file__).resolve().parent / "data" / DEMO_BUNDLE


def load_default_model(threads: Optional[int] = None) -> Model:
    path = default_model_path()
    if not path.is_file():
        raise S2MError(f"{path}: the bundled demo model is missing; reinstall s2m-embedded or pass a bundle")
    return load_model(path, threads=threads)


def check_seed(seed: int) -> int:
    """A held-out seed: a plain integer in 0 .. 2**32 - 1."""
    if not 0 <= int(seed) < SEED_LIMIT:
        raise S2MError(f"seed {seed}: use an integer from 0 to {SEED_LIMIT - 1} "
                       "(larger ones could repeat a training clip)")
    return int(seed)


def demo_segments(seconds: float) -> List[Tuple[str, float]]:
    """DEMO_PLAN stretched over `seconds`: (kind, duration_s) pairs."""
    return [(kind, fraction * seconds) for kind, fraction in DEMO_PLAN]


def held_out_clip(seconds: float, seed: int, segments: Optional[Sequence[Tuple[str, float]]] = None,
                  window: int = 100, field: bool = False, stand_first_s: float = 0.0) -> synthetic.SyntheticClip:
    """A synthetic recording the model never trained on: `segments`, or a random schedule when None
    (`field` and `stand_first_s` as in `synthetic.make_clip`)."""
    seed = check_seed(seed)
    if not seconds * synthetic.MODEL_HZ >= window:
        raise S2MError(f"--seconds {seconds}: the model needs at least {window} frames "
                       f"({window / synthetic.MODEL_HZ:.1f} s at {synthetic.MODEL_HZ} Hz)")
    return synthetic.make_clip(seconds, seed, segments=segments, field=field,
                               stand_first_s=stand_first_s if segments is None else 0.0)


def mean_pose_baseline(model: Model, truth: np.ndarray) -> np.ndarray:
    """The training set's mean pose (the normalizer's pose mean) in every frame, on the true root.

    truth [F, 22, 3] -> [F, 22, 3]; only root-relative metrics are meaningful for it."""
    relative = model.normalizer.poses_mean[3:].reshape(1, 21, 3)  # [1, 21, 3] metres
    root = truth[:, :1]  # [F, 1, 3]
    return np.concatenate([root, root + relative], axis=1)


def path_length(joints: np.ndarray) -> float:
    """Horizontal distance the root travels (m).  joints [F, 22, 3]."""
    step = np.diff(joints[:, 0, [0, 2]].astype(np.float64), axis=0)
    return float(np.linalg.norm(step, axis=-1).sum())


def final_root_error(pred: np.ndarray, truth: np.ndarray) -> float:
    """Horizontal distance (m) between the last roots, both trajectories starting at their frame 0."""
    p = pred[-1, 0, [0, 2]] - pred[0, 0, [0, 2]]
    g = truth[-1, 0, [0, 2]] - truth[0, 0, [0, 2]]
    return float(np.linalg.norm(p.astype(np.float64) - g))


@dataclass
class DemoResult:
    clip: synthetic.SyntheticClip
    motion: Motion
    metrics: Dict[str, float]  # the paper's four, cm and cm/s
    baseline: Dict[str, float]  # mean-pose baseline: MPJPE, MPJPE_legs (cm)
    travelled_m: float
    root_error_m: float  # at the last frame
    seconds_reconstructing: float
    files: List[Path] = field(default_factory=list)
    # with the contact stage: the network's raw output's metrics, the stage's time, and the skate /
    # contact agreement of "raw", "stage" and the ground truth ("truth")
    raw_metrics: Optional[Dict[str, float]] = None
    seconds_contact: float = 0.0
    consistency: Dict[str, Dict[str, float]] = field(default_factory=dict)
    ins: Optional[InsTrack] = None  # the INS guide of the contact stage, when it ran with one


def evaluate(model: Model, clip: synthetic.SyntheticClip, *, steps: Optional[int] = None, seed: int = 0,
             sampler: Optional[str] = None, contact: Union[bool, str] = False, seam: int = 0) -> DemoResult:
    """Reconstruct `clip` from its insole readings and score it against its ground truth (steps and
    sampler: the bundle's recommended ones unless given). With `contact` (True or "on"; "ins": its
    root guided by the insoles' INS on the clip's sample stream, contact_ins.py) the contact stage
    plants the feet (contact.apply_contact) and the raw output is scored too. `seam`: frames over
    which window seams are blended (seams.py; 0, the network's windows as they are)."""
    mode = ("on" if contact else "off") if isinstance(contact, bool) else contact
    steps = model.default_steps if steps is None else steps
    sampler = model.default_sampler if sampler is None else sampler
    if not 1 <= steps <= model.diffusion_steps:  # the sequence loop reads 0 / None as the full chain
        raise S2MError(f"--steps {steps}: use 1..{model.diffusion_steps} respaced steps "
                       f"({model.diffusion_steps} is the authors' full chain)")
    started = time.perf_counter()
    motion = reconstruct(model, clip.insole, steps=steps, sampler=sampler, seed=seed, seam=seam)
    took = time.perf_counter() - started
    truth = clip.joints
    base = mean_pose_baseline(model, truth)
    raw_metrics, staged_s, checks = None, 0.0, {}
    ins: Optional[InsTrack] = None
    if mode != "off":
        raw = motion
        started = time.perf_counter()
        if mode == "ins":
            try:
                ins = track_from_series(series_from_samples(clip.samples()), clip.t, clip.insole)
            except S2MError:
                ins = None  # no INS track: the stage as "on"
        motion = apply_contact(raw, clip.insole, ins=ins)
        staged_s = time.perf_counter() - started
        motion.info = {**raw.info, "contact": "on" if ins is None else "ins"}
        raw_metrics = compute_metrics(raw.global_joints, truth, clip.fps)
        checks = {"raw": consistency(raw.global_joints, clip.insole), "stage": consistency(motion.global_joints,
                                                                                        clip.insole),
                  "truth": consistency(truth, clip.insole)}
    motion = FloorPlacement().place(motion)  # the outputs' frame (floor.py), the ground truth's frame
    return DemoResult(
        clip=clip, motion=motion, metrics=compute_metrics(motion.global_joints, truth, clip.fps),
        baseline={"MPJPE": mpjpe(base, truth), "MPJPE_legs": mpjpe_legs(base, truth)},
        travelled_m=path_length(truth), root_error_m=final_root_error(motion.global_joints, truth),
        seconds_reconstructing=took, raw_metrics=raw_metrics, seconds_contact=staged_s, consistency=checks,
        ins=ins,
    )


def write_files(result: DemoResult, out_dir: PathLike, model: Model) -> List[Path]:
    """demo.bvh (reconstruction), truth.bvh (synthetic ground truth), demo.npz (outputs.py layout +
    `joints`, the ground truth, so `s2m replay DIR/demo.npz` scores it again)."""
    out = check_out_dir(out_dir)
    out.mkdir(exist_ok=True)
    motion, clip = result.motion, result.clip
    paths = [out / name for name in FILES]
    write_bvh(paths[0], motion.global_joints, fps=motion.fps, floor_median=True)
    write_bvh(paths[1], clip.joints, fps=clip.fps)
    config = {"model": str(model.path), "source": "s2m demo (synthetic, held out)", **motion.info}
    guide = {} if result.ins is None else result.ins.guide_arrays()
    arrays = npz_arrays(motion, config=config, insole=clip.insole, metrics=result.metrics, extra=guide)
    arrays["joints"] = np.asarray(clip.joints, np.float32)
    with atomic_file(paths[2], "wb") as f:
        np.savez(f, **arrays)
    result.files = paths
    return paths


def check_out_dir(out_dir: PathLike) -> Path:
    """The demo's folder: made if missing, but inside a folder that exists, as `s2m replay -o` wants
    its files' folder to exist (outputs.check_outputs); a typo never makes a tree of folders."""
    out = Path(out_dir)
    parent = out.parent if str(out.parent) else Path(".")
    if out.exists() and not out.is_dir():
        raise S2MError(f"-o {out}: is a file; give a folder for {', '.join(FILES)}")
    if not parent.is_dir():
        raise S2MError(f"-o {out}: folder {parent} does not exist; create it first")
    return out


def segment_summary(clip: synthetic.SyntheticClip) -> str:
    """'walk 12.0 s, turn 7.5 s, ...' in order of appearance."""
    parts: List[str] = []
    labels = clip.segments
    start = 0
    for f in range(1, len(labels) + 1):
        if f == len(labels) or labels[f] != labels[start]:
            parts.append(f"{labels[start]} {(f - start) / clip.fps:.1f} s")
            start = f
    return ", ".join(parts)


def run_demo(out_dir: PathLike = "s2m-demo", *, steps: Optional[int] = None, seconds: float = DEFAULT_SECONDS,
             seed: int = DEFAULT_SEED, model_path: Optional[PathLike] = None,
             threads: Optional[int] = None, contact: Union[bool, str] = True,
             seam: int = DEFAULT_SEAM_BLEND) -> DemoResult:
    """The whole demo: held-out walk -> reconstruction (-> contact stage) -> files in out_dir -> metrics."""
    check_out_dir(out_dir)  # before the work, not after it
    model = load_model(model_path, threads=threads) if model_path else load_default_model(threads)
    clip = held_out_clip(seconds, seed, demo_segments(seconds), window=model.window)
    result = evaluate(model, clip, steps=steps, seed=seed, contact=contact, seam=seam)
    write_files(result, out_dir, model)
    return result
