"""Train the small demo model shipped in the package (torch; `pip install -e .[parity]`).

    python -m weights_tools.train_demo --out /tmp/demo_model --minutes 30 --seed 2200

The authors' recipe (docs/authors-model.md §4), on synthetic clips (firmware_bridge.synthetic):
- denoiser + conditioning: x0 prediction, L1 loss, t ~ U{0..T} like the authors, the insole
  embeddings zeroed (c_mask = 0, positional table kept) for a random p_uncond = 0.2 of the windows;
- displacement predictor: MSE on the normalized root displacement + 0.001 x the MSE of its
  cumulative sum over the window (keeps the integrated trajectory honest);
- every window rotated by a random angle about the vertical axis: the root displacement, the 21
  root-relative joints and both world-frame accelerations turn together; angular rates are in the
  IMU frame and pressures, force and CoP in the insole frame, so they stay as they are;
- T = 1000 instead of the authors' 200 (a config value, not the recipe): the authors' beta range
  linspace(1e-4, 0.02, T) leaves alpha_bar_T = 0.13 at T = 200, so every training input still
  shows x0 while sampling starts from pure noise; at T = 1000 alpha_bar_T = 4e-5 (TRAINING.md);
- Adam at the authors' lr 1e-3 (peak; a short warm-up, then a cosine decay to 10 % over the run,
  ours, because a 30-minute run cannot afford the authors' 500 epochs), gradients clipped at the
  config's clip_grad_value; torch and batch sampling seeded by --seed; `--bf16` runs the matrix
  products in bfloat16 autocast (weights, optimiser and losses stay float32).

Training inputs are what a replay of the clip's recording gives: `training_clip` makes the clip
(standing 1.5-4 s first, as a wearer does while the insoles calibrate; in-shoe residual pressure
in half of them) and reads its device samples through the replay's own frame pipeline
(`synthetic.recorded_frames` -> firmware_bridge.frames.stream_frames: orientation filter,
calibration, 30 Hz resampling); the ground truth is turned into that pipeline's calibrated heading.

Seed split: training clip i is `make_clip(clip_seconds, synthetic.dataset_seed(seed, i))`, a
3-word seed that no plain integer seed below 2**32 equals; the demo and every held-out
measurement use plain integer seeds (s2m_embedded.demo), so they never see a training clip.
With `--generator mixed` (the default) clip i has `field=True` (gait, paces and insoles varied,
synthetic.make_clip) unless i % 4 == 3; `field` and `nominal` make every clip one way.

Fine-tuning: `--init-bundle BUNDLE` starts from a converted bundle's weights and keeps its
normalizer (the weights were trained in its units), so the data's own statistics are not used;
`--init DIR` continues an earlier run of the same data.

Output: the authors' model directory (copy_config.json, model_prior.pth, model.pth,
model_trans.pth, normalizer_default.pth), `train_log.jsonl` (the loss lines also printed on
stdout), `train_summary.json`, and the bundle converted by the
same code as `s2m-convert OUT -o BUNDLE` (default: s2m_embedded/data/demo.s2m.npz).
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, TextIO, Union

import numpy as np
import torch

from firmware_bridge import synthetic
from s2m_embedded.demo import DEFAULT_STEPS as DEMO_STEPS
from weights_tools.convert import convert
from weights_tools.errors import WeightsError
from weights_tools.random_model import model_config, save_normalizer
from weights_tools.torch_reference import (
    RefModels,
    authors_normalizer_id,
    build_networks,
    ddpm_tables,
    load_model_dir,
)

REPO = Path(__file__).resolve().parent.parent
DEFAULT_BUNDLE = REPO / "s2m_embedded" / "data" / "demo.s2m.npz"
PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)
ACC_COLUMNS = ((16, 19), (41, 44))  # world-frame acceleration of the left and right insole
P_UNCOND = 0.2
CUMSUM_WEIGHT = 0.001
WARMUP_STEPS = 100
FINAL_LR_FRACTION = 0.1
MIN_STD = 1e-6
SAVE_RESERVE_S = 30.0
PAUSE_S = 5.0
STAGE_SEED_STRIDE = 7919


@dataclass
class TrainingData:
    """All training clips cut to one length: insole [N, F, 50], poses [N, F, 66], joints [N, F, 22, 3]."""

    insole: np.ndarray
    poses: np.ndarray
    joints: np.ndarray


def training_clip(clip_seconds: float, seed: int, index: int, field: bool = True) -> synthetic.RecordedClip:
    """Training clip `index`: a person who first stands still (the insoles calibrate), with or
    without in-shoe residual pressure, read through the replay's own frame pipeline; `field`
    varies gait, paces and insoles as `make_clip(field=True)` does."""
    dataset = synthetic.dataset_seed(seed, index)
    rng = np.random.default_rng((*dataset, 1))
    stand = min(float(rng.uniform(1.5, 4.0)), 0.5 * clip_seconds)
    clip = synthetic.make_clip(clip_seconds, dataset, stand_first_s=stand,
                               residual_pressure=bool(rng.random() < 0.5), field=field)
    return synthetic.recorded_frames(clip)


def _training_clip(job: tuple) -> synthetic.RecordedClip:
    return training_clip(*job)


def make_training_data(n_clips: int, clip_seconds: float, seed: int, log: Optional[TextIO] = None,
                       jobs: int = 1, field: Union[bool, str] = "mixed") -> TrainingData:
    """n_clips synthetic clips from the training seeds (module docstring: seed split), `jobs` processes;
    field True / False for every clip, "mixed" for all but every fourth (3, 7, ...), which are nominal."""
    insole, poses, joints = [], [], []
    work = [(clip_seconds, seed, i, field is True or (field == "mixed" and i % 4 != 3)) for i in range(n_clips)]
    with multiprocessing.get_context("spawn").Pool(jobs) if jobs > 1 else _Serial() as pool:
        for i, clip in enumerate(pool.imap(_training_clip, work)):
            insole.append(clip.insole)
            poses.append(clip.poses66)
            joints.append(clip.joints)
            if log is not None and (i + 1) % 25 == 0:
                print(f"clips {i + 1}/{n_clips}", file=log, flush=True)
    return TrainingData(np.stack(insole), np.stack(poses), np.stack(joints))


class _Serial:
    def __enter__(self) -> _Serial:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def imap(self, fn, work):  # type: ignore[no-untyped-def]
        return map(fn, work)


def cached_training_data(args: argparse.Namespace, log: Optional[TextIO] = None) -> TrainingData:
    """make_training_data, or the arrays an earlier run saved with the same --data-cache, --seed,
    --clips, --clip-seconds and --generator, by the same generator version (a continued run then
    gets the same data, and the same normalizer, without making the clips again)."""
    key = {"seed": args.seed, "clips": args.clips, "clip_seconds": args.clip_seconds, "generator": args.generator,
           "generator_version": synthetic.GENERATOR_VERSION}
    path = Path(args.data_cache) if args.data_cache else None
    if path is not None and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if json.loads(str(z["key"])) == key:
                print(f"data: {path} (cached)", file=log or sys.stdout, flush=True)
                return TrainingData(z["insole"], z["poses"], z["joints"])
        raise WeightsError(f"{path}: cached for other data than --seed {args.seed} --clips {args.clips} "
                           f"--clip-seconds {args.clip_seconds} --generator {args.generator}; "
                           "pass another --data-cache")
    data = make_training_data(args.clips, args.clip_seconds, args.seed, log, args.data_jobs,
                              field={"field": True, "nominal": False, "mixed": "mixed"}[args.generator])
    if path is not None:
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, key=json.dumps(key), insole=data.insole, poses=data.poses, joints=data.joints)
        tmp.replace(path)
    return data


# ---------------------------------------------------------------------------------- normalizer


def _z_stats(x: np.ndarray) -> tuple:
    """[..., n] -> mean [n], std [n] (float64 reductions; a std below 1e-6 becomes 1, like the authors')."""
    flat = x.reshape(-1, x.shape[-1]).astype(np.float64)
    mean, std = flat.mean(0), flat.std(0)
    return mean, np.where(std < MIN_STD, 1.0, std)


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """[..., 22, 3] -> [..., 21] distance of every non-root joint to its parent (m)."""
    child = np.arange(1, 22)
    parent = np.asarray(PARENTS[1:])
    return np.linalg.norm(joints[..., child, :] - joints[..., parent, :], axis=-1)


def normalizer_stats(data: TrainingData) -> Dict[str, torch.Tensor]:
    """The authors' six normalizer arrays from the training data (distances: bone lengths, unused at inference)."""
    stats = {}
    for name, values in (("poses", data.poses), ("insoles", data.insole), ("distances", bone_lengths(data.joints))):
        mean, std = _z_stats(values)
        stats[f"{name}_mean"] = torch.tensor(mean, dtype=torch.float32)
        stats[f"{name}_std"] = torch.tensor(std, dtype=torch.float32)
    return stats


# ---------------------------------------------------------------------------------- batches


def rotate_about_vertical(poses: torch.Tensor, insole: torch.Tensor, angle: torch.Tensor) -> tuple:
    """Turn windows about +Y: poses [B, W, 66] (22 3-vectors), insole [B, W, 50] (its two accelerations)."""
    cos, sin = torch.cos(angle)[:, None, None], torch.sin(angle)[:, None, None]  # [B, 1, 1]

    def turn(v: torch.Tensor) -> torch.Tensor:  # [B, W, k, 3]
        x, y, z = v[..., 0], v[..., 1], v[..., 2]
        return torch.stack([cos * x + sin * z, y, cos * z - sin * x], -1)

    b, w, _ = poses.shape
    poses = turn(poses.reshape(b, w, 22, 3)).reshape(b, w, 66)
    insole = insole.clone()
    for lo, hi in ACC_COLUMNS:
        insole[..., lo:hi] = turn(insole[..., None, lo:hi])[..., 0, :]  # [B, W, 1, 3]
    return poses, insole


class BatchSampler:
    """Random windows of random clips, rotated, normalized: (c_norm [B, W, 50], pose_norm [B, W, 66])."""

    def __init__(self, data: TrainingData, stats: Dict[str, torch.Tensor], window: int, seed: int) -> None:
        self.insole = torch.from_numpy(data.insole)
        self.poses = torch.from_numpy(data.poses)
        self.window = window
        self.stats = stats
        self.rng = np.random.default_rng(seed)

    def __call__(self, batch: int) -> tuple:
        n, frames = self.insole.shape[:2]
        clip = torch.from_numpy(self.rng.integers(0, n, batch))
        start = self.rng.integers(0, frames - self.window + 1, batch)
        frame = torch.from_numpy(start[:, None] + np.arange(self.window))  # [B, W]
        insole = self.insole[clip[:, None], frame]  # [B, W, 50]
        poses = self.poses[clip[:, None], frame]  # [B, W, 66]
        angle = torch.from_numpy(self.rng.uniform(-math.pi, math.pi, batch)).float()
        poses, insole = rotate_about_vertical(poses, insole, angle)
        c_norm = (insole - self.stats["insoles_mean"]) / self.stats["insoles_std"]
        pose_norm = (poses - self.stats["poses_mean"]) / self.stats["poses_std"]
        return c_norm, pose_norm


# ---------------------------------------------------------------------------------- losses


def denoiser_loss(models: RefModels, alpha_bars: torch.Tensor, c_norm: torch.Tensor, x0: torch.Tensor,
                  generator: torch.Generator) -> torch.Tensor:
    """L1 on the predicted x0 of x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps, condition dropped at p_uncond."""
    b = x0.shape[0]
    t = torch.randint(0, models.dims.diffusion_T + 1, (b,), generator=generator)
    ab = alpha_bars[t][:, None, None]  # [B, 1, 1]
    noise = torch.randn(x0.shape, generator=generator)
    x_t = ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise
    keep = (torch.rand((b, 1, 1), generator=generator) >= P_UNCOND).float()  # c_mask per window
    cond_emb = models.control(c_norm, keep)  # [B, 8, W, d]
    x0_pred = models.prior(x_t, t, models.control.controls(cond_emb)).float()  # float32 loss under autocast
    return (x0_pred - x0).abs().mean()


def displacement_loss(models: RefModels, c_norm: torch.Tensor, disp: torch.Tensor) -> tuple:
    """(MSE + 0.001 x MSE of the cumulative sum over the window, plain MSE) on normalized displacement [B, W, 3]."""
    pred = models.trans(c_norm).float()  # the cumulative sum needs float32 under autocast
    mse = ((pred - disp) ** 2).mean()
    path = ((pred.cumsum(1) - disp.cumsum(1)) ** 2).mean()
    return mse + CUMSUM_WEIGHT * path, mse


def learning_rate(peak: float, step: int, progress: float) -> float:
    """Warm-up over WARMUP_STEPS, then cosine from peak to FINAL_LR_FRACTION x peak as progress goes 0 -> 1."""
    warm = min(1.0, (step + 1) / WARMUP_STEPS)
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return peak * warm * (FINAL_LR_FRACTION + (1.0 - FINAL_LR_FRACTION) * cosine)


# ---------------------------------------------------------------------------------- saving


def save_model_dir(models: RefModels, stats: Dict[str, torch.Tensor], out: Path) -> int:
    """The authors' layout: copy_config.json, three state dicts, normalizer_default.pth; returns the id."""
    out.mkdir(parents=True, exist_ok=True)
    norm_id = authors_normalizer_id(stats)
    (out / "copy_config.json").write_text(json.dumps(models.config, indent=1))
    for file_name, net in models.networks().items():
        net.normalizer_id.fill_(norm_id)
        torch.save(net.state_dict(), out / file_name)
    save_normalizer(out / f"normalizer_{models.config['normalizer']}.pth", stats, norm_id)
    return norm_id


def data_keys(clips: int, clip_seconds: float, seed: int, generator: str = "mixed") -> Dict[str, str]:
    """The config's data keys, naming the synthetic clips instead of the authors' UnderPressure files."""
    field = {"field": ", field=True", "mixed": ", field=i % 4 != 3"}.get(generator, "")
    train = (f"synthetic: {clips} clips x {clip_seconds} s, train_demo.training_clip(..., {seed}, i): "
             f"make_clip(..., dataset_seed({seed}, i){field}) read by the replay's frame pipeline")
    held_out = "synthetic, held out: plain integer seeds (s2m_embedded.demo)"
    return {"train_data": train, "prior_train_data": train, "val_data": held_out, "prior_val_data": held_out,
            "test_data": held_out, "prior_test_data": held_out}


def from_bundle(path: Path) -> tuple:
    """A converted bundle -> (RefModels with its weights, its normalizer stats, its training stage):
    fine-tuning starts from the shipped model and keeps the normalizer it was trained with."""
    from s2m_embedded import bundle
    from s2m_embedded.errors import S2MError

    try:
        manifest, arrays = bundle.read(path)
    except S2MError as exc:
        raise WeightsError(str(exc)) from None
    models = build_networks(dict(manifest["config"]))
    for name, net in (("model_prior", models.prior), ("model", models.control), ("model_trans", models.trans)):
        state = net.state_dict()
        for key in state:
            if key != "normalizer_id":
                state[key] = torch.from_numpy(np.array(arrays[name][key], np.float32))
        net.load_state_dict(state)
    stats = {k: torch.tensor(manifest["normalizer"][k], dtype=torch.float32) for k in
             ("poses_mean", "poses_std", "insoles_mean", "insoles_std", "distances_mean", "distances_std")}
    if authors_normalizer_id(stats) != int(manifest["normalizer_id"]):
        raise WeightsError(f"{path}: its normalizer statistics do not give its normalizer_id; re-convert the bundle")
    return models, stats, int(manifest["config"].get("train_stage", 0)) + 1


def continue_from(models: RefModels, init: Path, stats: Dict[str, torch.Tensor]) -> int:
    """Load the weights of an earlier run into `models`; returns this run's stage (the earlier one's + 1).

    The earlier run must have the same sizes and the same training data (same normalizer id)."""
    earlier = load_model_dir(init)
    if earlier.dims != models.dims:
        raise WeightsError(f"{init}: sizes {earlier.dims} differ from this run's {models.dims}; "
                           "pass the same --hidden-dim/--num-layers/... as the run it continues")
    if earlier.normalizer.id != authors_normalizer_id(stats):
        raise WeightsError(f"{init}: trained on other data (normalizer id {earlier.normalizer.id}); "
                           "pass the same --seed, --clips and --clip-seconds as that run")
    for mine, theirs in zip(models.networks().values(), earlier.networks().values()):
        mine.load_state_dict(theirs.state_dict())
    return int(earlier.config.get("train_stage", 0)) + 1


# ---------------------------------------------------------------------------------- training


def train(args: argparse.Namespace, log: TextIO) -> Dict[str, object]:
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # tiny Adam moments would otherwise run at subnormal speed
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_log.jsonl").write_text("")
    started = time.monotonic()
    data = cached_training_data(args, log)
    start_from = from_bundle(Path(args.init_bundle)) if args.init_bundle else None
    stats = start_from[1] if start_from else normalizer_stats(data)
    print(f"data: {args.clips} clips x {args.clip_seconds} s in {time.monotonic() - started:.0f} s",
          file=log, flush=True)

    config = model_config(hidden_dim=args.hidden_dim, num_layers=args.num_layers, transformer_n_heads=args.heads,
                          transformer_d_ff=args.d_ff, input_T=args.window, diffusion_T=args.diffusion_T,
                          name="s2m_demo")
    config.update(seed=args.seed, batch_size=args.batch, p_uncond=P_UNCOND, transformer_dropout=0.0,
                  **data_keys(args.clips, args.clip_seconds, args.seed, args.generator))
    models = build_networks(config)
    stage = 0
    if start_from is not None:
        earlier, _, stage = start_from
        if earlier.dims != models.dims:
            raise WeightsError(f"{args.init_bundle}: sizes {earlier.dims} differ from this run's {models.dims}; "
                               "pass the bundle's --hidden-dim/--num-layers/... and --diffusion-T")
        for mine, theirs in zip(models.networks().values(), earlier.networks().values()):
            mine.load_state_dict(theirs.state_dict())
        config.update(train_stage=stage, init_from=str(args.init_bundle))
        models.config.update(train_stage=stage, init_from=str(args.init_bundle))
    elif args.init:
        stage = continue_from(models, Path(args.init), stats)
        config.update(train_stage=stage, init_from=str(args.init))
        models.config.update(train_stage=stage, init_from=str(args.init))
    denoiser_params = list(models.prior.parameters()) + list(models.control.parameters())
    trans_params = list(models.trans.parameters())
    for net in models.networks().values():
        net.train().requires_grad_(True)
    opt_pose = torch.optim.Adam(denoiser_params, lr=args.lr)
    opt_trans = torch.optim.Adam(trans_params, lr=args.lr)
    alpha_bars = ddpm_tables(args.diffusion_T).alpha_bars
    # a continued run draws other windows and noise than the run it continues
    sample = BatchSampler(data, stats, args.window, args.seed + STAGE_SEED_STRIDE * stage)
    generator = torch.Generator().manual_seed(args.seed + 1 + STAGE_SEED_STRIDE * stage)
    clip_value = float(config["clip_grad_value"])

    train_start = time.monotonic()
    # --minutes bounds the whole run: data, optimisation, and a reserve for saving and converting.
    # Time the process spends stopped (SIGSTOP while something else is measured) does not count:
    # a step that took over PAUSE_S is counted as one typical step. --deadline (wall clock, Unix
    # time) ends the run whatever the budget says, and the lr schedule follows whichever is nearer.
    budget_s = max(1.0, args.minutes * 60.0 - SAVE_RESERVE_S - (train_start - started))
    deadline = args.deadline - SAVE_RESERVE_S if args.deadline else None
    wall_start = time.time()
    history: List[Dict[str, float]] = []
    running = np.zeros(3)
    step = 0
    elapsed = 0.0
    last = time.monotonic()
    while step < args.steps:
        now = time.monotonic()
        dt = now - last
        last = now
        elapsed += dt if dt < PAUSE_S else elapsed / max(step, 1)
        progress = elapsed / budget_s
        if deadline is not None:
            progress = max(progress, (time.time() - wall_start) / max(deadline - wall_start, 1.0))
        if progress >= 1.0:
            break
        lr = learning_rate(args.lr, step, max(step / args.steps, progress))
        for opt in (opt_pose, opt_trans):
            for group in opt.param_groups:
                group["lr"] = lr
        c_norm, pose_norm = sample(args.batch)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            loss_pose = denoiser_loss(models, alpha_bars, c_norm, pose_norm[..., 3:], generator)
        opt_pose.zero_grad(set_to_none=True)
        loss_pose.backward()
        torch.nn.utils.clip_grad_value_(denoiser_params, clip_value)
        opt_pose.step()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            loss_trans, mse = displacement_loss(models, c_norm, pose_norm[..., :3])
        opt_trans.zero_grad(set_to_none=True)
        loss_trans.backward()
        torch.nn.utils.clip_grad_value_(trans_params, clip_value)
        opt_trans.step()
        running += [loss_pose.item(), loss_trans.item(), mse.item()]
        step += 1
        if step % args.log_every == 0:
            mean = running / args.log_every
            running[:] = 0.0
            row = {"step": step, "minutes": round(elapsed / 60, 2), "lr": lr,
                   "l1_x0": round(mean[0], 5), "trans_loss": round(mean[1], 5), "trans_mse": round(mean[2], 5)}
            history.append(row)
            print(json.dumps(row), file=log, flush=True)
            with open(out / "train_log.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
        if step % args.save_every == 0:
            _save(models, stats, out)
    for net in models.networks().values():
        net.eval().requires_grad_(False)
    norm_id = _save(models, stats, out)
    summary = {"steps": step, "train_minutes": round((time.monotonic() - train_start) / 60, 2),
               "total_minutes": round((time.monotonic() - started) / 60, 2), "normalizer_id": norm_id,
               "final": history[-1] if history else None, "args": vars(args)}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def _save(models: RefModels, stats: Dict[str, torch.Tensor], out: Path) -> int:
    was_training = [net.training for net in models.networks().values()]
    norm_id = save_model_dir(models, stats, out)
    for net, mode in zip(models.networks().values(), was_training):
        net.train(mode)
    return norm_id


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m weights_tools.train_demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="model directory to write (the authors' layout)")
    p.add_argument("--bundle", default=str(DEFAULT_BUNDLE), help="converted bundle to write ('' for none)")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--init", help="continue from the weights of an earlier run's --out directory")
    start.add_argument("--init-bundle", help="fine-tune a converted bundle (its weights and its normalizer), "
                       "e.g. s2m_embedded/data/demo.s2m.npz")
    p.add_argument("--generator", choices=("mixed", "field", "nominal"), default="mixed",
                   help="training clips with make_clip(field=True) (gait, paces and insoles varied), nominal, "
                        "or mixed: field but every fourth clip nominal")
    p.add_argument("--minutes", type=float, default=30.0, help="wall-clock cap on the whole run")
    p.add_argument("--steps", type=int, default=100000, help="optimiser steps (the lr schedule spans "
                   "whichever of --steps and --minutes ends first)")
    p.add_argument("--deadline", type=float, default=0.0, help="Unix time by which the run ends (0: none)")
    p.add_argument("--data-jobs", type=int, default=1, help="processes making the training clips")
    p.add_argument("--data-cache", help=".npz keeping the training clips' arrays (made once, reused by a run "
                   "with the same --seed, --clips, --clip-seconds)")
    p.add_argument("--seed", type=int, default=2200)
    p.add_argument("--clips", type=int, default=160, help="training clips")
    p.add_argument("--clip-seconds", type=float, default=60.0)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--hidden-dim", type=int, default=128)
    p.add_argument("--num-layers", type=int, default=2)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--d-ff", type=int, default=256)
    p.add_argument("--window", type=int, default=100)
    p.add_argument("--diffusion-T", type=int, default=1000,
                   help="diffusion steps T (default 1000: with the authors' beta range, T = 200 leaves "
                        "sqrt(alpha_bar_T) = 0.37 of x0 in x_T; TRAINING.md)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (on a shared 2-core machine 1 ran 2-3x "
                   "faster than 2)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the matrix products (weights "
                   "and optimiser stay float32; about 1.3x faster on CPUs with AMX)")
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--save-every", type=int, default=500)
    return p.parse_args(argv)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    if args.clip_seconds * synthetic.MODEL_HZ < args.window:
        print(f"train_demo: error: --clip-seconds {args.clip_seconds} is shorter than one window of "
              f"{args.window} frames", file=sys.stderr)
        return 2
    log = sys.stdout
    try:
        summary = train(args, log)
        print(json.dumps({k: summary[k] for k in ("steps", "train_minutes", "final")}), file=log, flush=True)
        manifest = convert(args.out, args.bundle, default_steps=DEMO_STEPS) if args.bundle else None
    except WeightsError as e:
        print(f"train_demo: error: {e}", file=sys.stderr)
        return 2
    if manifest is not None:
        size = Path(args.bundle).stat().st_size
        print(f"wrote {args.bundle}: {sum(manifest['parameters'].values())} parameters, {size / 1e6:.2f} MB",
              file=log, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
