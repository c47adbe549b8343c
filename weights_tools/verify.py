"""`s2m verify MODEL_DIR BUNDLE`: does a converted bundle compute what its PyTorch checkpoints compute?

Before trusting a board in the field, a user shows that the NumPy runtime, loaded from the
bundle, reproduces the PyTorch reference (weights_tools.torch_reference) loaded from the
authors' checkpoint directory. Checks, each one line of the table:

1. provenance: the sha256 of every source file the bundle's manifest lists (the three
   checkpoints, the normalizer, copy_config.json) against the files in MODEL_DIR, and the
   network sizes of both configs (different sizes leave nothing to compare numerically);
2. the normalizer statistics and id (they travel as JSON: they must come back bit for bit);
3. each network on the same inputs: random normalized windows (B > 1, several t, conditioned and
   unconditioned) and, with --insole, windows of a real recording;
4. a whole sequence through the authors' loop, both sides replaying the same noise draws,
   compared on the global joints in millimetres.

The sequence length is W + k·W/2 frames, so the authors' loop emits exactly F frames (it
appends extra, misaligned frames otherwise) and the runtime's frames line up with it. With
`--windows 0` every frame of the recording is checked: when its length is not on that grid, a
second sequence, the longest such span ending at the recording's last frame, is compared too,
so the two spans together cover the whole recording.

torch is imported only when the command runs: the CLI imports this module to add its arguments
on installs without the `parity` extra.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from s2m_embedded import bundle as bundle_format
from s2m_embedded import load_model
from s2m_embedded.kernels import check_threads
from s2m_embedded.model import Model
from s2m_embedded.noise import RecordedNoise
from s2m_embedded.sequence import reconstruct

from .convert import file_sha256, read_config
from .errors import WeightsError

F32 = np.float32
DEFAULT_TOL_NETWORK = 5e-5  # model units (normalized), absolute
DEFAULT_TOL_MM = 0.1  # global joints of the whole sequence, millimetres
DEFAULT_WINDOWS = 3  # windows of the sequence check (more cost time, not coverage)
RANDOM_BATCH = 3  # windows per random network check: B > 1 catches batch-mixing bugs
INSTALL_HINT = ("s2m verify needs PyTorch for the reference: pip install 's2m-embedded[parity]' "
                "(torch==2.13.0)")
CHECKPOINTS = ("model_prior.pth", "model.pth", "model_trans.pth")

PathLike = Union[str, Path]


@dataclass
class Check:
    """One line of the table. max_abs/mean_abs are None for checks that are not a difference."""

    stage: str  # what was compared, naming the checkpoint file(s) involved
    source: str  # which inputs: "random", "recording", or "-"
    max_abs: Optional[float]
    mean_abs: Optional[float]
    tolerance: Optional[float]
    passed: bool
    detail: str = ""  # why it failed, for checks without numbers
    files: Tuple[str, ...] = ()  # the checkpoint files whose networks this check runs

    @classmethod
    def compare(cls, stage: str, source: str, mine: np.ndarray, theirs: np.ndarray, tolerance: float,
                scale: float = 1.0, files: Tuple[str, ...] = ()) -> Check:
        """|mine - theirs| (times `scale`, e.g. 1000 for metres -> mm) against `tolerance`."""
        mine, theirs = np.asarray(mine, np.float64), np.asarray(theirs, np.float64)
        if mine.shape != theirs.shape:
            return cls(stage, source, None, None, tolerance, False,
                       f"shapes differ: runtime {list(mine.shape)}, reference {list(theirs.shape)}", files)
        err = np.abs(mine - theirs) * scale
        if not np.all(np.isfinite(err)):
            where = "runtime" if not np.all(np.isfinite(mine)) else "reference"
            return cls(stage, source, None, None, tolerance, False, f"the {where} output holds NaN or Inf", files)
        max_abs, mean_abs = float(err.max()), float(err.mean())
        return cls(stage, source, max_abs, mean_abs, tolerance, bool(max_abs <= tolerance), files=files)


@dataclass
class Report:
    model_dir: str
    bundle: str
    steps: int  # denoising steps of the sequence check
    checks: List[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> List[Check]:
        return [c for c in self.checks if not c.passed]

    def suspects(self) -> List[str]:
        """Checkpoint files whose networks compute something else, by elimination.

        A failing check of one network convicts it. A failing conditioned denoiser (model_prior's
        layers plus model.pth's cross-attention) with its unconditioned twin (same input, same t)
        passing convicts model.pth; with no verdict either way, both. The embeddings check clears
        nothing here: it does not run the cross-attention weights.
        """
        failed = self.failed
        guilty = {f for c in failed if len(c.files) == 1 for f in c.files}
        for c in failed:
            if len(c.files) > 1 and not guilty.intersection(c.files):
                cleared = {f for p in self.checks if p.passed and p.source == c.source and len(p.files) == 1
                           and _t_of(p.stage) == _t_of(c.stage) for f in p.files}
                guilty.update(set(c.files) - cleared or c.files)
        return [f for f in CHECKPOINTS if f in guilty]

    def to_json(self) -> Dict[str, Any]:
        return {"model_dir": self.model_dir, "bundle": self.bundle, "steps": self.steps,
                "passed": self.passed, "suspects": self.suspects(), "checks": [asdict(c) for c in self.checks]}


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def load_insole(path: PathLike) -> np.ndarray:
    """A recording -> raw insole frames [F, 50] float32 at 30 Hz.

    `.npz`: its `insole` array, already 30 Hz frames in dataset units; anything else is read
    as a Moticon OpenGo text export (acceleration turned to the world frame like the dataset's).
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: --insole file not found; give an OpenGo export or an .npz with 'insole'")
    if path.suffix == ".npz":
        from s2m_embedded import bounded

        arrays = bounded.read_npz(path, 1 << 30, ".npz of insole frames", WeightsError, dtypes="biufU")
        if "insole" not in arrays:
            raise WeightsError(f"{path}: no 'insole' array (has {', '.join(arrays) or 'none'}); "
                               "store the frames as insole=[F, 50]")
        frames = arrays["insole"]
    else:
        from firmware_bridge import read_opengo  # only here: the firmware bridge is not needed otherwise

        frames = read_opengo(path).world_frames(30.0)
    if frames.ndim != 2 or frames.shape[1] != 50 or frames.dtype.kind not in "fiu":
        raise WeightsError(f"{path}: insole frames are {frames.dtype}{list(frames.shape)}, "
                           "[F, 50] numbers expected")
    if not np.all(np.isfinite(frames)):
        raise WeightsError(f"{path}: insole frames hold NaN or Inf; fill the gaps first")
    return frames.astype(F32)


def sequence_frames(available: int, window: int, windows: int) -> int:
    """The longest W + k·(W/2) <= available with at most `windows` windows (0 = no limit)."""
    half = window // 2
    if available < window:
        raise WeightsError(f"the recording has {available} frames at 30 Hz; the model's window needs "
                           f"{window}: use a longer recording")
    k = (available - window) // half
    if windows > 0:
        k = min(k, windows - 1)
    return window + k * half


def random_insole(mean: np.ndarray, std: np.ndarray, frames: int, rng: np.random.Generator) -> np.ndarray:
    """Raw insole frames whose normalized values are ~N(0, 1): [F, 50]."""
    return (mean + std * rng.standard_normal((frames, 50))).astype(F32)


def recording_windows(c_norm: np.ndarray, window: int, count: int) -> np.ndarray:
    """Up to `count` half-overlapping windows from the start of a normalized recording: [B, W, 50]."""
    half = window // 2
    starts = list(range(0, len(c_norm) - window + 1, half))[:count]
    return np.stack([c_norm[s:s + window] for s in starts]).astype(F32)


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------


def source_check(manifest: Dict[str, Any], model_dir: Path, normalizer: Optional[Path]) -> Check:
    """The manifest's sha256 of each source file against the files the reference loads."""
    sources = manifest.get("sources")
    if not isinstance(sources, dict) or not sources:
        return Check("sources sha256", "-", None, None, None, False,
                     "the bundle's manifest lists no source files: convert it again with s2m-convert")
    problems = [f"{name} not listed in the bundle" for name in CHECKPOINTS if name not in sources]
    for name, entry in sources.items():
        on_disk = normalizer if normalizer is not None and name == normalizer.name else model_dir / name
        if not on_disk.is_file():
            problems.append(f"{name} not in {model_dir}")
            continue
        recorded = entry.get("sha256") if isinstance(entry, dict) else None
        actual = file_sha256(on_disk)
        if recorded != actual:
            problems.append(f"{name} differs (bundle {str(recorded)[:12]}, {on_disk} {actual[:12]})")
    if problems:
        return Check("sources sha256", "-", None, None, None, False,
                     "the bundle was converted from other files: " + "; ".join(problems))
    return Check(f"sources sha256 ({len(sources)} files)", "-", None, None, None, True)


def config_check(bundle_config: Dict[str, Any], dir_config: Dict[str, Any]) -> Check:
    """The sizes that shape the networks must agree, or no numbers can be compared."""
    differ = [f"{k} {bundle_config.get(k)!r} (bundle) vs {dir_config.get(k)!r} (MODEL_DIR)"
              for k in bundle_format.REQUIRED_CONFIG if bundle_config.get(k) != dir_config.get(k)]
    if differ:
        return Check("config sizes", "-", None, None, None, False,
                     "the bundle is of another model: " + "; ".join(differ))
    return Check("config sizes", "-", None, None, None, True)


def normalizer_check(model: Model, ref_normalizer: Any) -> Check:
    """Statistics as float32 must survive the manifest's JSON exactly, and the ids must agree."""
    names = ("poses_mean", "poses_std", "insoles_mean", "insoles_std")
    mine = np.concatenate([getattr(model.normalizer, n) for n in names])
    theirs = np.concatenate([getattr(ref_normalizer, n).numpy() for n in names])
    check = Check.compare("normalizer statistics", "-", mine, theirs, 0.0)
    if model.normalizer.id != ref_normalizer.id:
        check.passed = False
        check.detail = f"normalizer id {model.normalizer.id} (bundle) vs {ref_normalizer.id} (MODEL_DIR)"
    return check


def _timesteps(T: int, batch: int, rng: np.random.Generator) -> List[Union[int, np.ndarray]]:
    """Both ends of the chain, its middle, and one t per window (a batch of mixed levels)."""
    fixed: List[Union[int, np.ndarray]] = [int(t) for t in sorted({1, max(1, T // 2), T})]
    return fixed + [rng.integers(1, T + 1, size=batch)]


def _t_label(t: Union[int, np.ndarray]) -> str:
    return f"t={t}" if isinstance(t, int) else "t=" + ",".join(str(int(v)) for v in t)


def _t_of(stage: str) -> str:
    """The 't=...' word of a denoiser stage, '' for stages without one."""
    return next((w for w in stage.split() if w.startswith("t=")), "")


def network_checks(ref: Any, refm: Any, model: Model, c_norm: np.ndarray, source: str, tol: float,
                   rng: np.random.Generator) -> List[Check]:
    """Every network on the same normalized insole windows c_norm [B, W, 50] and random x_t."""
    B, W, _ = c_norm.shape
    T = model.diffusion_steps
    x_t = rng.standard_normal((B, W, 63)).astype(F32)
    cond = model.condition(c_norm)
    emb_ref = ref.condition(refm, c_norm)
    checks = [
        Check.compare("model.pth conditioning embeddings", source, cond.embeddings, emb_ref.numpy(), tol,
                      files=("model.pth",)),
        Check.compare("model_trans.pth displacement", source, model.displacement(c_norm),
                      ref.displacement(refm, c_norm).numpy(), tol, files=("model_trans.pth",)),
    ]
    for t in _timesteps(T, B, rng):
        label = _t_label(t)
        uncond_ref = ref.denoise(refm, x_t, t, None).numpy()
        checks.append(Check.compare(f"model_prior.pth denoise uncond {label}", source,
                                    model.denoise(x_t, t, None), uncond_ref, tol, files=("model_prior.pth",)))
        cond_ref = ref.denoise(refm, x_t, t, emb_ref).numpy()
        checks.append(Check.compare(f"model_prior.pth+model.pth denoise cond {label}", source,
                                    model.denoise(x_t, t, cond), cond_ref, tol,
                                    files=("model_prior.pth", "model.pth")))
    return checks


def sequence_check(ref: Any, refm: Any, model: Model, insole_raw: np.ndarray, steps: int, source: str,
                   tol_mm: float, rng: np.random.Generator, span: str = "") -> Check:
    """The authors' loop vs the runtime's on insole_raw [F, 50], both replaying the same draws
    (`span`: which frames of a longer recording these are, for the label)."""
    W = model.window
    windows = 1 + (len(insole_raw) - W) // (W // 2)
    draws = rng.standard_normal((windows * (steps + 1), W, 63)).astype(F32)  # authors' order
    reduced = None if steps == model.diffusion_steps else steps
    mine = reconstruct(model, insole_raw, steps=reduced, noise=RecordedNoise(draws, steps))
    theirs = ref.reconstruct_sequence(refm, insole_raw, steps=reduced, noise=draws)
    stage = f"sequence global joints, mm ({len(insole_raw)} frames{span}, {windows} windows x {steps} steps)"
    return Check.compare(stage, source, mine.global_joints, theirs.global_joints, tol_mm, scale=1000.0)


# --------------------------------------------------------------------------------------------
# The whole verification
# --------------------------------------------------------------------------------------------


def _import_reference(threads: Optional[int]) -> Any:
    try:
        import torch  # the reference needs it; say so before anything else
    except ImportError:
        raise WeightsError(INSTALL_HINT) from None
    if threads is not None:
        # On a busy machine torch's spinning worker threads can cost 4x; let the user choose.
        torch.set_num_threads(threads)
    from . import torch_reference

    return torch_reference


def verify(model_dir: PathLike, bundle: PathLike, *, insole: Optional[PathLike] = None,
           steps: Optional[int] = None, seed: int = 0, tol_network: float = DEFAULT_TOL_NETWORK,
           tol_mm: float = DEFAULT_TOL_MM, windows: int = DEFAULT_WINDOWS,
           normalizer: Optional[PathLike] = None, threads: Optional[int] = None) -> Report:
    """Run every check (module docstring). Raises WeightsError/S2MError for unusable inputs.

    threads: for both torch and the runtime (default: each its own default).
    """
    # Everything a user can get wrong is checked first, before the slow imports and loads.
    model_dir, bundle = Path(model_dir), Path(bundle)
    if not model_dir.is_dir():
        raise WeightsError(f"{model_dir}: not a directory; MODEL_DIR is the authors' checkpoint directory")
    dir_config = read_config(model_dir, check=False)
    model = load_model(bundle, threads=threads)
    W, T = model.window, model.diffusion_steps
    steps = T if steps is None else int(steps)
    if not 1 <= steps <= T:
        raise WeightsError(f"--steps {steps}: must be between 1 and the model's diffusion_T {T}")
    recording = tail = None
    if insole is not None:
        full = load_insole(insole)
        recording = full[:sequence_frames(len(full), W, windows)]
        if windows == 0 and len(recording) < len(full):
            tail = full[len(full) - len(recording):]  # the same length, ending at the last frame
    norm_path = Path(normalizer) if normalizer is not None else None
    ref = _import_reference(threads)

    report = Report(str(model_dir), str(bundle), steps)
    report.checks.append(source_check(model.manifest, model_dir, norm_path))
    report.checks.append(config_check(model.config, dir_config))
    if not report.checks[-1].passed:
        return report  # other sizes: the networks cannot even take the same inputs
    refm = ref.load_model_dir(model_dir, normalizer=norm_path)
    report.checks.append(normalizer_check(model, refm.normalizer))

    rng = np.random.default_rng(seed)
    c_random = rng.standard_normal((RANDOM_BATCH, W, 50)).astype(F32)
    report.checks += network_checks(ref, refm, model, c_random, "random", tol_network, rng)
    if recording is not None:
        # Both sides get the same normalized windows: these lines test the networks alone.
        c_rec = refm.normalizer.normalize_insole(recording).numpy()
        report.checks += network_checks(ref, refm, model, recording_windows(c_rec, W, RANDOM_BATCH),
                                        "recording", tol_network, rng)
        raw, source = recording, "recording"
    else:
        mean, std = refm.normalizer.insoles_mean.numpy(), refm.normalizer.insoles_std.numpy()
        raw, source = random_insole(mean, std, sequence_frames(10**9, W, max(1, windows)), rng), "random"
    if tail is None:
        report.checks.append(sequence_check(ref, refm, model, raw, steps, source, tol_mm, rng))
        return report
    F, L = len(full), len(tail)
    report.checks.append(sequence_check(ref, refm, model, raw, steps, source, tol_mm, rng,
                                        f" 0..{L - 1} of {F}"))
    report.checks.append(sequence_check(ref, refm, model, tail, steps, source, tol_mm, rng,
                                        f" {F - L}..{F - 1} of {F}"))
    return report


def _number(x: Optional[float]) -> str:
    return "-" if x is None else f"{x:.3g}"


def format_table(report: Report) -> str:
    """The report as a fixed-width table, failure details, and a one-line verdict."""
    rows: List[Tuple[str, ...]] = [("stage", "input", "max abs err", "mean abs err", "tolerance", "result")]
    for c in report.checks:
        rows.append((c.stage, c.source, _number(c.max_abs), _number(c.mean_abs), _number(c.tolerance),
                     "PASS" if c.passed else "FAIL"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for r in rows:
        cells = [r[0].ljust(widths[0]), r[1].ljust(widths[1])]
        cells += [v.rjust(w) for v, w in zip(r[2:5], widths[2:5])] + [r[5]]
        lines.append("  ".join(cells))
    lines.insert(1, "-" * len(lines[0]))
    lines += [f"FAIL {c.stage}: {c.detail}" for c in report.checks if c.detail]
    failed = report.failed
    if failed:
        others = [c.stage.split(" (")[0] for c in failed if not c.files]
        blame = [f"suspect {', '.join(report.suspects())}"] if report.suspects() else []
        blame += [f"also failed: {', '.join(others)}"] if others else []
        lines.append(f"verify: FAIL: {len(failed)} of {len(report.checks)} checks failed "
                     f"({'; '.join(blame)}); do not deploy {report.bundle}")
    else:
        lines.append(f"verify: PASS: all {len(report.checks)} checks within tolerance; "
                     f"{report.bundle} computes what {report.model_dir} computes")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The subcommand
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model_dir", metavar="MODEL_DIR",
                        help="the authors' directory: copy_config.json, model_prior.pth, model.pth, "
                             "model_trans.pth")
    parser.add_argument("bundle", metavar="BUNDLE", help="the .s2m.npz converted from it")
    parser.add_argument("--insole", metavar="FILE",
                        help="also compare on a real recording: OpenGo text export, "
                             "or .npz with insole=[F, 50]")
    parser.add_argument("--steps", type=int, metavar="N",
                        help="denoising steps of the sequence check (default: the model's diffusion_T; "
                             "fewer uses a respaced DDPM on both sides)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the random inputs and noise draws")
    parser.add_argument("--windows", type=int, default=DEFAULT_WINDOWS, metavar="N",
                        help=f"windows in the sequence check (default {DEFAULT_WINDOWS}; 0: every frame of "
                             "the recording given with --insole, in two spans when its length is off the "
                             "authors' W + k W/2 grid)")
    parser.add_argument("--normalizer", metavar="FILE",
                        help="normalizer .pth (default MODEL_DIR/normalizer_<config normalizer>.pth)")
    parser.add_argument("--tol-network", type=float, default=DEFAULT_TOL_NETWORK, metavar="X",
                        help=f"max abs error per network, model units (default {DEFAULT_TOL_NETWORK:g})")
    parser.add_argument("--tol-mm", type=float, default=DEFAULT_TOL_MM, metavar="Y",
                        help="max abs error of the sequence's global joints, mm "
                             f"(default {DEFAULT_TOL_MM:g})")
    parser.add_argument("--threads", type=int, metavar="N",
                        help="threads for torch and the runtime (default: theirs; 1 is faster on a busy machine)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    """0: every check passed; 1: something is out of tolerance; errors raise (the CLI exits 2)."""
    if args.windows < 0:
        raise WeightsError(f"--windows {args.windows}: must be 0 (whole recording) or more")
    if args.windows == 0 and args.insole is None:
        raise WeightsError("--windows 0 means the whole recording: give one with --insole")
    if args.threads is not None:
        check_threads(args.threads)
    for name in ("tol_network", "tol_mm"):
        if not getattr(args, name) >= 0:
            raise WeightsError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be a number >= 0")
    report = verify(args.model_dir, args.bundle, insole=args.insole, steps=args.steps, seed=args.seed,
                    tol_network=args.tol_network, tol_mm=args.tol_mm, windows=args.windows,
                    normalizer=args.normalizer, threads=args.threads)
    print(json.dumps(report.to_json(), indent=1) if args.json else format_table(report))
    return 0 if report.passed else 1


def main(argv: Optional[Sequence[str]] = None) -> int:
    """`python -m weights_tools.verify ...`, same as `s2m verify ...`."""
    from s2m_embedded.cli import main as cli_main

    return cli_main(["verify", *(argv or [])])


if __name__ == "__main__":
    raise SystemExit(main())
