"""Bundles of random weights at any size, without torch: for `s2m bench` and for tests.

`random_bundle(path, config)` writes a valid `.s2m.npz` (bundle.write, validated by bundle.read
like a converted one) whose every tensor is drawn from N(0, scale^2) and whose LayerNorm gains
are 1 + N(0, scale^2). The default scale (0.05) is the bench's: speed does not depend on the
values. Tests that compare two implementations want values that make every part of the network
matter (peaked attention, conditioning that moves the output): a scale of 0.2-0.3 gives that at
small sizes, and `random_normalizer=True` draws means and standard deviations too, so that
denormalization is exercised.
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


def _normalizer(seed: int, random: bool) -> Dict[str, Any]:
    if not random:
        return {"id": 0, **{k: ([0.0] * n if "mean" in k else [1.0] * n) for k, n in bundle.NORMALIZER_FIELDS.items()}}
    rng = np.random.default_rng([seed, 1])
    out: Dict[str, Any] = {"id": 0}
    for k, n in bundle.NORMALIZER_FIELDS.items():
        v = rng.standard_normal(n) if "mean" in k else rng.uniform(0.5, 2.0, n)
        out[k] = [float(np.float32(a)) for a in v]
    return out


def random_bundle(path: str | Path, config: Dict[str, Any] = AUTHORS_CONFIG, seed: int = 0, scale: float = 0.05,
                  random_normalizer: bool = False) -> Path:
    """Write a bundle of random weights to `path` and return the path.

    The normalizer is the identity (means 0, standard deviations 1) unless `random_normalizer`.
    """
    path = Path(path)
    norm = _normalizer(seed, random_normalizer)
    manifest = {"config": dict(config), "normalizer": norm, "normalizer_id": norm["id"], "sources": {}}
    bundle.write(path, manifest, random_arrays(config, seed, scale))
    return path
