"""Official-format model directories with random weights, for parity and refusal tests.

`make_model_dir` writes what the authors' training leaves behind (copy_config.json, the three
torch.save'd state dicts, the `__main__.Normalizer` pickle) at any size, so the runtime can be
checked on dimensions that are not in shared/. `write_malicious_checkpoint` writes a torch zip
whose pickle runs a command when loaded naively, for the readers' refusal tests.
"""
from __future__ import annotations

import builtins
import collections
import json
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterator, Mapping, Optional, Union

import numpy as np
import torch
from torch import nn

from weights_tools.errors import WeightsError
from weights_tools.torch_reference import (
    NORMALIZER_FIELDS,
    RefModels,
    authors_normalizer_id,
    build_networks,
)

# The keys (and order) of the authors' copy_config.json; values are the official model's
# except the sizes, which make_model_dir sets.
_CONFIG_TEMPLATE: Dict[str, object] = {
    "seed": 2200, "name": "random_model", "model_type": "transformer", "normalizer": "default",
    "prior_train_data": "data/UnderPressure/underpressure_train.pt",
    "prior_val_data": "data/UnderPressure/underpressure_val.pt",
    "prior_test_data": "data/UnderPressure/underpressure_test.pt",
    "train_data": "data/UnderPressure/underpressure_train.pt",
    "val_data": "data/UnderPressure/underpressure_val.pt",
    "test_data": "data/UnderPressure/underpressure_test.pt",
    "models_dir": "models", "epochs_pose": 500, "epochs_trans": 200, "batch_size": 256,
    "lr_prior": 0.001, "lr": 0.001, "clip_grad_value": 100.0, "input_dim": 50, "input_T": 100,
    "input_stride": 1, "output_dim": 66, "hidden_dim": 256, "num_layers": 2, "diffusion_T": 200,
    "diffusion_val_T": 10, "prediction_mode": "x0", "p_uncond": 0.2, "transformer_n_heads": 4,
    "transformer_d_ff": 512, "transformer_dropout": 0.1, "model_dir": "models/random_model",
}
PERTURB_STD = 0.05  # like the official fixture: biases and norms visibly away from their init


def model_config(*, hidden_dim: int = 256, num_layers: int = 2, transformer_n_heads: int = 4,
                 transformer_d_ff: int = 512, input_T: int = 100, diffusion_T: int = 200,
                 name: str = "random_model") -> Dict[str, object]:
    """A copy_config.json dict with the authors' keys and the given sizes."""
    config = dict(_CONFIG_TEMPLATE)
    config.update(hidden_dim=hidden_dim, num_layers=num_layers, transformer_n_heads=transformer_n_heads,
                  transformer_d_ff=transformer_d_ff, input_T=input_T, diffusion_T=diffusion_T,
                  name=name, model_dir=f"models/{name}")
    return config


def random_models(config: Mapping[str, object], *, seed: int = 0, perturb: bool = True) -> RefModels:
    """Networks with torch's default init drawn from `seed` (global RNG left untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        models = build_networks(dict(config))
        if perturb:
            _perturb(models, torch.Generator().manual_seed(seed + 1))
    return models


def _perturb(models: RefModels, generator: torch.Generator) -> None:
    """Move every bias and LayerNorm weight off its init (0 or 1), so a runtime that drops one fails."""
    with torch.no_grad():
        for net in models.networks().values():
            layer_norm_weights = {id(m.weight) for m in net.modules() if isinstance(m, nn.LayerNorm)}
            for name, param in net.named_parameters():
                leaf = name.rsplit(".", 1)[-1]
                if leaf.endswith("bias") or leaf.startswith("bias_") or id(param) in layer_norm_weights:
                    param.add_(PERTURB_STD * torch.randn(param.shape, generator=generator))


def random_normalizer_stats(seed: int = 0) -> Dict[str, torch.Tensor]:
    """Plausible z-score statistics: pose std 0.1-0.3 m, insole stats shaped like the real ones."""
    rng = np.random.default_rng(seed)

    def one_insole(mean_or_std: str) -> np.ndarray:
        # 16 pressure cells (N/cm²), 3 accelerations (g), 3 angular rates (deg/s), force (N), CoP x/y.
        if mean_or_std == "mean":
            parts = [rng.uniform(0.5, 4.0, 16), rng.normal(0.0, 0.05, 3), rng.normal(0.0, 3.0, 3),
                     rng.uniform(380, 460, 1), rng.normal(0.0, 0.05, 2)]
        else:
            parts = [rng.uniform(1.0, 5.5, 16), rng.uniform(0.9, 1.2, 3), rng.uniform(80, 200, 3),
                     rng.uniform(380, 420, 1), rng.uniform(0.06, 0.18, 2)]
        return np.concatenate(parts)

    stats = {
        "poses_mean": np.concatenate([rng.normal(0.0, 1e-4, 3), rng.normal(0.0, 0.3, 63)]),
        "poses_std": np.concatenate([rng.uniform(0.01, 0.05, 3), rng.uniform(0.1, 0.3, 63)]),
        "distances_mean": rng.uniform(0.06, 0.42, 21),
        "distances_std": rng.uniform(0.004, 0.03, 21),
        "insoles_mean": np.concatenate([one_insole("mean"), one_insole("mean")]),
        "insoles_std": np.concatenate([one_insole("std"), one_insole("std")]),
    }
    out = {name: torch.tensor(stats[name], dtype=torch.float32) for name in NORMALIZER_FIELDS}
    for name, size in NORMALIZER_FIELDS.items():
        assert out[name].shape == (size,), name
    return out


@contextmanager
def _class_in_main(name: str) -> Iterator[type]:
    """A fresh class that pickles as `__main__.<name>`, like the authors' training script's."""
    main = sys.modules["__main__"]
    missing = object()
    previous = getattr(main, name, missing)
    cls = type(name, (), {"__module__": "__main__"})
    setattr(main, name, cls)
    try:
        yield cls
    finally:
        if previous is missing:
            delattr(main, name)
        else:
            setattr(main, name, previous)


def save_normalizer(path: Union[str, Path], stats: Mapping[str, torch.Tensor], norm_id: int) -> Path:
    """torch.save a `__main__.Normalizer` with the fixture's attribute names, order and types."""
    path = Path(path)
    with _class_in_main("Normalizer") as cls:
        obj = cls()
        for name in ("poses_mean", "poses_std", "distances_mean", "distances_std", "insoles_mean",
                     "insoles_std"):
            setattr(obj, name, stats[name].to(torch.float32).contiguous().clone())
        obj.id = int(norm_id)
        # torch names the zip's top folder after the file; the authors' reads "normalizer".
        with tempfile.TemporaryDirectory(dir=path.parent) as scratch:
            staged = Path(scratch) / "normalizer.pth"
            torch.save(obj, staged)
            os.replace(staged, path)
    return path


def make_normalizer_file(path: Union[str, Path], id: Optional[int] = None, *, seed: int = 0) -> Path:  # noqa: A002
    """A plausible normalizer file; `id` defaults to the authors' hash of its statistics."""
    stats = random_normalizer_stats(seed)
    return save_normalizer(path, stats, authors_normalizer_id(stats) if id is None else id)


def make_model_dir(path: Union[str, Path], *, hidden_dim: int = 256, num_layers: int = 2,
                   transformer_n_heads: int = 4, transformer_d_ff: int = 512, input_T: int = 100,
                   diffusion_T: int = 200, seed: int = 0, normalizer_id: Optional[int] = None,
                   perturb: bool = True) -> Path:
    """Write an official-format model directory with random weights; returns its path.

    normalizer_id=None stores the authors' hash of the random statistics (so directories of
    different seeds have different ids); an int is stored in the normalizer and all checkpoints.
    """
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    config = model_config(hidden_dim=hidden_dim, num_layers=num_layers,
                          transformer_n_heads=transformer_n_heads, transformer_d_ff=transformer_d_ff,
                          input_T=input_T, diffusion_T=diffusion_T, name=f"random_model_{seed}")
    config["seed"] = seed
    models = random_models(config, seed=seed, perturb=perturb)
    stats = random_normalizer_stats(seed)
    norm_id = authors_normalizer_id(stats) if normalizer_id is None else int(normalizer_id)
    (directory / "copy_config.json").write_text(json.dumps(config))
    for file_name, net in models.networks().items():
        net.normalizer_id.fill_(norm_id)
        torch.save(net.state_dict(), directory / file_name)
    save_normalizer(directory / f"normalizer_{config['normalizer']}.pth", stats, norm_id)
    return directory


class _Call:
    """Pickles as a call of `func(*args)`: what a malicious checkpoint smuggles in."""

    def __init__(self, func: object, *args: object) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> tuple:
        return (self.func, self.args)


def write_malicious_checkpoint(path: Union[str, Path], command: str, *, via: str = "os.system",
                               state_dict: Optional[Mapping[str, torch.Tensor]] = None) -> Path:
    """A valid torch zip whose pickle runs the shell `command` when loaded with plain pickle.

    via: "os.system" (pickles as the global posix.system), "eval" (builtins.eval of an
    os.system expression) or "exec" (builtins.exec of an import-and-call statement). The payload
    is the value of the first key ("normalizer_id") so it runs before anything else is read;
    `state_dict` supplies the other entries (default: one small tensor).
    """
    payloads = {
        "os.system": lambda: _Call(os.system, command),
        "eval": lambda: _Call(builtins.eval, f"__import__('os').system({command!r})"),
        "exec": lambda: _Call(builtins.exec, f"import os; os.system({command!r})"),
    }
    if via not in payloads:
        raise WeightsError(f"write_malicious_checkpoint: via={via!r} is unknown; "
                           f"use one of {sorted(payloads)}")
    entries: collections.OrderedDict[str, object] = collections.OrderedDict()
    entries["normalizer_id"] = payloads[via]()
    rest = state_dict if state_dict is not None else {"weight": torch.zeros(2, 2)}
    for key, value in rest.items():
        if key != "normalizer_id":
            entries[key] = value
    path = Path(path)
    torch.save(entries, path)
    return path
