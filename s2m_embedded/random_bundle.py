"""Bundles of random weights at any size, without torch: for `s2m bench` and for tests.

`random_bundle(path, config)` writes a valid `.s2m.npz` (bundle.write, validated by bundle.read
like a converted one) whose every tensor is drawn from N(0, scale^2) and whose LayerNorm gains
are 1 + N(0, scale^2). The default scale (0.05) is the bench's: speed does not depend on the
values. Tests that compare two implementations want values that make every part of the network
matter (peaked attention, conditioning that moves the output): a scale of 0.2-0.3 gives that at
small sizes, and `random_normalizer=True` draws plausible means and standard deviations too,
so that normalization and denormalization are exercised.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict

import numpy as np

from . import bundle

AUTHORS_CONFIG: Dict[str, Any] = {
    "input_dim": 50, "input_T": 100, "output_dim": 66, "hidden_dim": 256, "num_layers": 2,
    "transformer_n_heads": 4, "transformer_d_ff": 512, "diffusion_T": 200, "prediction_mode": "x0",
    "p_uncond": 0.2, "model_type": "transformer", "normalizer": "default",
}


def model_config(**sizes: int) -> Dict[str, Any]:
    """The authors' config with some sizes replaced (hidden_dim, num_layers, transformer_n_heads,
    transformer_d_ff, input_T, diffusion_T), checked like a bundle's."""
    unknown = set(sizes) - set(bundle.REQUIRED_CONFIG)
    if unknown:
        raise TypeError(f"model_config: unknown sizes {sorted(unknown)}")
    config = {**AUTHORS_CONFIG, **sizes}
    bundle.check_config(config, "model_config")
    return config


def random_arrays(config: Dict[str, Any], seed: int = 0, scale: float = 0.05) -> Dict[str, Dict[str, np.ndarray]]:
    """network -> {authors' key: float32 array} of the shapes `config` asks for."""
    rng = np.random.default_rng(seed)
    arrays = {net: {k: (rng.standard_normal(s) * scale).astype(np.float32) for k, s in shapes.items()}
              for net, shapes in bundle.expected_shapes(config).items()}
    for net in arrays:
        for k in arrays[net]:
            if ".norm" in k and k.endswith("weight"):
                arrays[net][k] += 1.0
    return arrays


def _plausible_normalizer(seed: int) -> Dict[str, Any]:
    """z-score statistics of the real ones' kind: pose displacement std 0.01-0.05 m and joint
    std 0.1-0.3 m; insole statistics per feature kind (pressure N/cm^2, acceleration g, angular
    rate deg/s, force N, centre of pressure)."""
    rng = np.random.default_rng([seed, 1])

    def insole(mean: bool) -> np.ndarray:
        if mean:
            parts = [rng.uniform(0.5, 4.0, 16), rng.normal(0.0, 0.05, 3), rng.normal(0.0, 3.0, 3),
                     rng.uniform(380, 460, 1), rng.normal(0.0, 0.05, 2)]
        else:
            parts = [rng.uniform(1.0, 5.5, 16), rng.uniform(0.9, 1.2, 3), rng.uniform(80, 200, 3),
                     rng.uniform(380, 420, 1), rng.uniform(0.06, 0.18, 2)]
        return np.concatenate(parts)

    stats = {
        "poses_mean": np.concatenate([rng.normal(0.0, 1e-3, 3), rng.normal(0.0, 0.3, 63)]),
        "poses_std": np.concatenate([rng.uniform(0.01, 0.05, 3), rng.uniform(0.1, 0.3, 63)]),
        "insoles_mean": np.concatenate([insole(True), insole(True)]),
        "insoles_std": np.concatenate([insole(False), insole(False)]),
        "distances_mean": rng.uniform(0.06, 0.42, 21),
        "distances_std": rng.uniform(0.004, 0.03, 21),
    }
    return {"id": 0, **{k: [float(np.float32(a)) for a in v] for k, v in stats.items()}}


def random_bundle(path: str | Path, config: Dict[str, Any] = AUTHORS_CONFIG, seed: int = 0, scale: float = 0.05,
                  random_normalizer: bool = False) -> Path:
    """Write a bundle of random weights to `path` and return the path.

    The normalizer is the identity (means 0, standard deviations 1) unless `random_normalizer`,
    which draws plausible statistics (poses in metres, insole features in their units).
    """
    path = Path(path)
    if random_normalizer:
        norm = _plausible_normalizer(seed)
    else:
        norm = {"id": 0, **{k: [0.0 if "mean" in k else 1.0] * n for k, n in bundle.NORMALIZER_FIELDS.items()}}
    manifest = {"config": dict(config), "normalizer": norm, "normalizer_id": norm["id"], "sources": {}}
    bundle.write(path, manifest, random_arrays(config, seed, scale))
    return path
