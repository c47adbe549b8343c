"""The ONNX Runtime side of `s2m bench`: the authors' exported step in their sequential loop.

What a user would run instead of this runtime on a board is ONNX Runtime executing the denoiser
step exported from PyTorch. The graph (weights_tools/export_onnx.py, from the project's own
PyTorch reference and the bench's bundle, so both sides run the same weights) is one step of the
authors' loop on one window: the insole window embedded, the denoiser at one noise level, the
DDPM update. Around it, as in their loop: the first half of each window inpainted from the
previous window's second half at the same level, and a fresh noise draw per step.

onnxruntime is an optional extra (`pip install 's2m-embedded[onnx]'`), imported only here; the
export needs torch and runs in a subprocess, so the bench's process never imports torch.
"""
from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from .errors import S2MError
from .scheduler import make_scheduler

F32 = np.float32


def available() -> Optional[str]:
    """None when ONNX Runtime can run here, else what to install."""
    if importlib.util.find_spec("onnxruntime") is None:
        return "onnxruntime not installed: no ONNX Runtime baseline; pip install 's2m-embedded[onnx]'"
    return None


def export(bundle: Path, out: Path) -> Path:
    """The authors' step of `bundle` as an ONNX graph at `out`, exported in a subprocess (torch, onnx)."""
    proc = subprocess.run([sys.executable, "-m", "weights_tools.export_onnx", str(bundle), str(out)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise S2MError(f"exporting the ONNX step failed: {last}")
    return out


class OrtStep:
    """An ONNX Runtime session of the exported step with `threads` intra-op threads (the
    session's defaults otherwise: what a user gets)."""

    def __init__(self, path: Path, threads: int, window: int, diffusion_T: int) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        self.threads, self.window, self.T = threads, window, diffusion_T
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.version = ort.__version__
        names = [i.name for i in self.session.get_inputs()]
        if names != ["x", "t", "c", "z", "coef"]:
            raise S2MError(f"{path}: inputs {names}, the exported step's (x, t, c, z, coef) expected; "
                           "export it with python -m weights_tools.export_onnx")
        shape = self.session.get_inputs()[0].shape
        if list(shape) != [1, window, 63]:
            raise S2MError(f"{path}: x has shape {shape}, this model's windows are [1, {window}, 63]")

    def window_chain(self, steps: int, c: np.ndarray, prev: Optional[List[np.ndarray]],
                     rng: np.random.Generator) -> Tuple[np.ndarray, List[np.ndarray]]:
        """One window [1, W, 50] through `steps` steps, its first half inpainted from `prev` (the
        previous window's second half at every level, or None); -> (x0, this window's halves)."""
        sched = make_scheduler("ddpm", self.T, steps)
        half = self.window // 2
        x = rng.standard_normal((1, self.window, 63), dtype=F32)
        mine: List[np.ndarray] = []
        run = self.session.run
        for k, t in enumerate(sched.timesteps):
            if prev is not None:
                x[:, :half] = prev[k]
            mine.append(x[:, half:].copy())
            z = rng.standard_normal((1, self.window, 63), dtype=F32)
            coef = np.array(sched.coefficients(int(t)), F32)
            x = run(None, {"x": x, "t": np.array([int(t)], np.int64), "c": c, "z": z, "coef": coef})[0]
        return x, mine


def time_windows(step: OrtStep, steps: int, c: np.ndarray, repeats: int) -> List[float]:
    """Seconds of each of `repeats` steady-state live windows (inpainted from the one before)."""
    rng = np.random.default_rng(0)
    _, prev = step.window_chain(steps, c, None, rng)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, prev = step.window_chain(steps, c, prev, rng)
        times.append(time.perf_counter() - t0)
    return times


def sequential(step: OrtStep, c_norm: np.ndarray, steps: int) -> float:
    """Seconds for the authors' sequential loop over a normalized sequence [F, 50]: windows W/2
    apart, each inpainted from the one before. (The displacement network, once per window, is
    not in the graph: a few ms per window of 200 steps, left out in ONNX Runtime's favour.)"""
    W, half = step.window, step.window // 2
    starts: Sequence[int] = range(0, len(c_norm) - half, half)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    prev = None
    for s in starts:
        s = min(s, len(c_norm) - W)
        _, prev = step.window_chain(steps, c_norm[None, s: s + W], prev, rng)
    return time.perf_counter() - t0
