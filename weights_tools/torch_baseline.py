"""The PyTorch side of `s2m bench`: the reference networks run through the authors' sequential loop.

Two variants, same numbers: "authors" embeds the insole window inside every denoising step, as
the authors' forward pass does (their prior network calls the control network's embedding on
every call); "hoisted" embeds it once per window, the one step-invariant part our reference
can lift out without changing the authors' loop.

Run as `python -m weights_tools.torch_baseline --json ...` in its own process, so the NumPy
runtime's process never imports torch and its peak RSS is its own. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np


def measure(config: Dict[str, Any], steps_list: List[int], offline_steps: List[int], offline_s: float,
            threads: int, seed: int = 0, offline_first: bool = True) -> Dict[str, Any]:
    """offline_first: the authors' offline loop runs before everything else (else after it), so
    `s2m bench` can run it right next to its own offline run: this VM's speed drifts over minutes."""
    import torch

    from . import torch_reference as ref

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    models = ref.build_networks(config)
    W = int(config["input_T"])
    rng = np.random.default_rng(seed)
    stats = {
        "insoles_mean": torch.zeros(50), "insoles_std": torch.ones(50),
        "poses_mean": torch.zeros(66), "poses_std": torch.ones(66),
        "distances_mean": torch.zeros(21), "distances_std": torch.ones(21),
    }
    models.normalizer = ref.RefNormalizer(id=0, **stats)
    out: Dict[str, Any] = {"torch": torch.__version__, "threads": torch.get_num_threads()}
    c = rng.standard_normal((W, 50)).astype(np.float32)
    ref.sample_window(models, c, steps=2)  # warm-up
    frames = int(round(offline_s * 30))
    frames = W + ((frames - W) // (W // 2)) * (W // 2)  # the authors' loop emits F frames only on the hop grid
    raw = rng.standard_normal((frames, 50)).astype(np.float32)
    out.update({mode: {"live": {}, "offline": {}} for mode in ("authors", "hoisted")})

    def live(mode: str, per_step: bool) -> None:
        for steps in steps_list:
            t0 = time.perf_counter()
            ref.sample_window(models, c, steps=steps, seed=seed, condition_per_step=per_step)
            dt = time.perf_counter() - t0
            out[mode]["live"][str(steps)] = {"s_per_window": dt, "ms_per_step": dt / steps * 1e3}

    def offline(mode: str, per_step: bool) -> None:
        for steps in offline_steps:
            t0 = time.perf_counter()
            ref.reconstruct_sequence(models, raw, steps=steps, seed=seed, condition_per_step=per_step)
            dt = time.perf_counter() - t0
            out[mode]["offline"][str(steps)] = {"frames": frames, "seconds": dt, "motion_s_per_s": frames / 30.0 / dt}

    def rest() -> None:
        live("authors", True)
        live("hoisted", False)
        offline("hoisted", False)

    # "authors": the insole embedding inside every step, as the authors' forward pass computes it;
    # "hoisted": embedded once per window (the step-invariant part lifted out, same numbers).
    if offline_first:
        offline("authors", True)
        rest()
    else:
        rest()
        offline("authors", True)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m weights_tools.torch_baseline")
    p.add_argument("--config", required=True, help="JSON config (the authors' keys)")
    p.add_argument("--steps", default="200,50,20,10")
    p.add_argument("--offline-steps", default="200")
    p.add_argument("--offline-seconds", type=float, default=60.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--offline-last", action="store_true", help="run the authors' offline loop last")
    a = p.parse_args(argv)
    res = measure(json.loads(a.config), [int(s) for s in a.steps.split(",") if s],
                  [int(s) for s in a.offline_steps.split(",") if s], a.offline_seconds, a.threads,
                  offline_first=not a.offline_last)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
