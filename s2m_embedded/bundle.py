"""The `.s2m.npz` model bundle: the one file format between the converter and the runtime.

A bundle is a NumPy `.npz` (a zip of `.npy` arrays, loadable with `allow_pickle=False`):

- `__manifest__`: uint8 array holding UTF-8 JSON:
  `{"format": "s2m-bundle", "version": 1, "config": {...authors' copy_config.json...},
    "normalizer": {"id": int, "poses_mean": [66], "poses_std": [66], "insoles_mean": [50],
                   "insoles_std": [50], "distances_mean": [21], "distances_std": [21]},
    "normalizer_id": int, "sources": {"model_prior.pth": {"sha256": ..., "bytes": ...}, ...},
    "converter": "s2m-convert <version>", "parameters": {"model_prior": n, ...},
    "defaults": {"steps": int, "sampler": "ddpm" | "ddim"}}`
  `defaults` (optional) is the sampling the bundle's author recommends: what `s2m replay`, `run`,
  `demo` and `bench` use unless `--steps` / `--sampler` is given. A bundle without it gets
  `fallback_steps(T)`: 20 respaced steps, or the whole chain when it is shorter.
- one float32 array per checkpoint tensor, named `<network>/<authors' key>`, network being the
  checkpoint's file stem (`model_prior`, `model`, `model_trans`). The `normalizer_id` buffers
  live in the manifest, not as arrays.

`expected_shapes(config)` is the single statement of which tensors each network has; the
converter checks checkpoints against it and the runtime checks bundles against it.

Limits, checked before anything is allocated (far above the authors' model: d 256, 2 layers, W 100,
T 200, 3.6 M parameters): each config dimension at most `CONFIG_LIMITS`, at most `MAX_PARAMETERS`
(2^28) parameters in all; a bundle file at most `MAX_BUNDLE_BYTES` (2 GiB), its manifest JSON at
most 1 MiB and 32 levels deep; each member's `.npy` header must agree with the member's size, and
arrays may not add up to more than 16 times the file (see bounded.py). Every array and normalizer
value must be finite, every normalizer std positive.
"""
from __future__ import annotations

import json
import math
import re
import zipfile
from io import BytesIO
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np

from firmware_bridge.features import CONDITION_COMPONENTS, FEATURES

from . import bounded
from .atomic import atomic_file
from .errors import S2MError
from .scheduler import SAMPLERS

FORMAT_NAME = "s2m-bundle"
FORMAT_VERSION = 1
MANIFEST_KEY = "__manifest__"
NETWORKS = ("model_prior", "model", "model_trans")
CROSS_HEADS = len(CONDITION_COMPONENTS)  # the cross-attention has one head per insole component
NORMALIZER_FIELDS = {
    "poses_mean": 66, "poses_std": 66, "insoles_mean": FEATURES, "insoles_std": FEATURES,
    "distances_mean": 21, "distances_std": 21,
}
REQUIRED_CONFIG = (
    "input_dim", "input_T", "output_dim", "hidden_dim", "num_layers", "transformer_n_heads",
    "transformer_d_ff", "diffusion_T",
)
# Largest value of each config dimension this runtime accepts; no real model comes near.
CONFIG_LIMITS = {
    "input_T": 4096, "hidden_dim": 4096, "num_layers": 64, "transformer_n_heads": 256,
    "transformer_d_ff": 32768, "diffusion_T": 100_000,
}
MAX_PARAMETERS = 1 << 28
MAX_BUNDLE_BYTES = 2 << 30

BUNDLE_SUFFIX = ".npz"  # bundles are named NAME.s2m.npz; .npz is what numpy can open
FALLBACK_STEPS = 20  # respaced DDPM steps for a bundle that recommends none

Shape = Tuple[int, ...]


def check_bundle_name(path: str | Path, what: str = "bundle") -> Path:
    """Refuse a bundle name that is not .npz (e.g. `-o a.bvh`), before anything is read or written."""
    path = Path(path)
    if path.suffix.lower() != BUNDLE_SUFFIX:
        raise S2MError(f"{what} {path}: a model bundle is named NAME.s2m.npz, not "
                       f"{path.suffix or '(no extension)'!r}; give a .s2m.npz file")
    return path


def fallback_steps(diffusion_T: int) -> int:
    """The step count for a bundle without `defaults`: FALLBACK_STEPS, or the whole chain if shorter."""
    return min(FALLBACK_STEPS, int(diffusion_T))


def check_defaults(defaults: Any, diffusion_T: int, where: str) -> Dict[str, Any]:
    """A manifest's `defaults` as {"steps", "sampler"}, or S2MError naming what is wrong."""
    if not isinstance(defaults, dict):
        raise S2MError(f"{where}: manifest defaults must be an object with steps and sampler")
    steps = defaults.get("steps")
    if not isinstance(steps, int) or isinstance(steps, bool) or not 1 <= steps <= diffusion_T:
        raise S2MError(f"{where}: default steps {steps!r}: give 1..{diffusion_T} (the model's diffusion_T)")
    sampler = defaults.get("sampler", "ddpm")
    if sampler not in SAMPLERS:
        raise S2MError(f"{where}: default sampler {sampler!r}: choose one of {', '.join(sorted(SAMPLERS))}")
    return {"steps": steps, "sampler": sampler}


def recommended_sampling(manifest: Dict[str, Any]) -> Tuple[int, str, bool]:
    """(steps, sampler, from the bundle): the manifest's `defaults`, else the fallback."""
    T = int(manifest["config"]["diffusion_T"])
    if "defaults" in manifest:
        d = check_defaults(manifest["defaults"], T, "bundle")
        return d["steps"], d["sampler"], True
    return fallback_steps(T), "ddpm", False


def check_config(config: Dict[str, Any], where: str) -> None:
    """Refuse a config this runtime cannot run, naming the key."""
    missing = [k for k in REQUIRED_CONFIG if k not in config]
    if missing:
        raise S2MError(f"{where}: config lacks {', '.join(missing)}; is this a Step2Motion copy_config.json?")
    for k in REQUIRED_CONFIG:
        if not isinstance(config[k], int) or isinstance(config[k], bool) or config[k] <= 0:
            raise S2MError(f"{where}: config {k} = {config[k]!r:.40}, a positive integer expected")
        if k in CONFIG_LIMITS and config[k] > CONFIG_LIMITS[k]:
            raise S2MError(f"{where}: config {k} = {config[k]}, more than any real model "
                           f"(at most {CONFIG_LIMITS[k]} accepted)")
    if (config["input_dim"], config["output_dim"]) != (FEATURES, 66):
        got = f"{config['input_dim']}/{config['output_dim']}"
        raise S2MError(f"{where}: input_dim/output_dim are {got}, {FEATURES}/66 expected")
    d, heads, W = config["hidden_dim"], config["transformer_n_heads"], config["input_T"]
    if d % heads or d % CROSS_HEADS:
        raise S2MError(f"{where}: hidden_dim {d} must divide by transformer_n_heads {heads} and by {CROSS_HEADS}")
    if W % 2:
        raise S2MError(f"{where}: input_T {W} must be even (windows overlap by half)")
    if config.get("prediction_mode", "x0") != "x0":
        raise S2MError(f"{where}: prediction_mode {config['prediction_mode']!r:.40}: only 'x0' models are supported")
    if config.get("model_type", "transformer") != "transformer":
        raise S2MError(f"{where}: model_type {config['model_type']!r:.40}: only 'transformer' models are supported")
    n = parameter_count(config)
    if n > MAX_PARAMETERS:
        raise S2MError(f"{where}: this config means {n} parameters, more than any real model "
                       f"(at most {MAX_PARAMETERS} accepted)")


def parameter_count(config: Dict[str, Any]) -> int:
    """Parameters the config's three networks hold (the config's dimensions must be within CONFIG_LIMITS)."""
    return sum(math.prod(s) for shapes in expected_shapes(config).values() for s in shapes.values())


def _linear(prefix: str, n_in: int, n_out: int, bias: bool = True) -> Dict[str, Shape]:
    out = {f"{prefix}.weight": (n_out, n_in)}
    if bias:
        out[f"{prefix}.bias"] = (n_out,)
    return out


def _norm(prefix: str, d: int) -> Dict[str, Shape]:
    return {f"{prefix}.weight": (d,), f"{prefix}.bias": (d,)}


def _self_attention(prefix: str, d: int) -> Dict[str, Shape]:
    return {
        f"{prefix}.in_proj_weight": (3 * d, d),
        f"{prefix}.in_proj_bias": (3 * d,),
        **_linear(f"{prefix}.out_proj", d, d),
    }


def expected_shapes(config: Dict[str, Any]) -> Dict[str, Dict[str, Shape]]:
    """network -> {authors' key: shape} for every tensor but `normalizer_id` (docs/authors-model.md §2)."""
    d, dff, L = config["hidden_dim"], config["transformer_d_ff"], config["num_layers"]
    W, T = config["input_T"], config["diffusion_T"]
    dk = d // CROSS_HEADS

    prior: Dict[str, Shape] = {
        **_linear("left_leg_emb", 12, d), **_linear("right_leg_emb", 12, d), **_linear("body_emb", 39, d),
        **_linear("timestep_emb.0", d, d), **_linear("timestep_emb.2", d, d),
        "temporal_pe.positional_encoding": (max(W, T + 1), d),
    }
    for l in range(L):
        p = f"decoder_layers.{l}"
        prior.update(_self_attention(f"{p}.self_attn", d))
        prior.update({**_linear(f"{p}.linear1", d, dff), **_linear(f"{p}.linear2", dff, d)})
        prior.update({**_linear(f"{p}.linear_tmp", d, d), **_norm(f"{p}.norm1", d), **_norm(f"{p}.norm3", d)})
    prior.update({**_linear("out_proj_left_leg", d, 12), **_linear("out_proj_right_leg", d, 12)})
    prior.update(_linear("out_proj_body", d, 39))

    cond: Dict[str, Shape] = {"temporal_pe.positional_encoding": (W, d)}
    for name, part in CONDITION_COMPONENTS:
        n_in = part.stop - part.start
        p = f"condition_emb_{name}"
        cond.update({**_linear(f"{p}.0", n_in, d), **_linear(f"{p}.2", d, d), **_linear(f"{p}.4", d, d)})
    for l in range(L):
        p = f"decoder_layers.{l}.cross_attn"
        for x in "qkv":
            cond[f"{p}.proj_{x}"] = (CROSS_HEADS, d, dk)
            cond[f"{p}.bias_{x}"] = (1, CROSS_HEADS, 1, dk)
        cond[f"{p}.scale"] = (1,)
        cond[f"{p}.output_proj.weight"] = (d, d)
        cond.update(_norm(f"decoder_layers.{l}.norm", d))

    trans: Dict[str, Shape] = {
        "temporal_pe.positional_encoding": (W, d),
        **_linear("input_emb.0", 12, d), **_linear("input_emb.2", d, d),
        **_self_attention("encoder.layers.0.self_attn", d),
        **_linear("encoder.layers.0.linear1", d, dff), **_linear("encoder.layers.0.linear2", dff, d),
        **_norm("encoder.layers.0.norm1", d), **_norm("encoder.layers.0.norm2", d),
        **_linear("linear", d, 3),
    }
    return {"model_prior": prior, "model": cond, "model_trans": trans}


def shape_problems(network: str, arrays: Dict[str, np.ndarray], expected: Dict[str, Shape]) -> List[str]:
    """Missing, unexpected and mismatched keys of one network, as short phrases."""
    problems = [f"{network}: missing {k} {list(s)}" for k, s in expected.items() if k not in arrays]
    problems += [f"{network}: unexpected {k}" for k in arrays if k not in expected]
    problems += [
        f"{network}: {k} is {list(arrays[k].shape)}, {list(s)} expected"
        for k, s in expected.items()
        if k in arrays and tuple(arrays[k].shape) != tuple(s)
    ]
    return problems


def write(path: str | Path, manifest: Dict[str, Any], arrays: Dict[str, Dict[str, np.ndarray]]) -> None:
    """Write a bundle atomically: a crash never leaves a file that looks complete."""
    path = check_bundle_name(path)
    if "defaults" in manifest:
        check_defaults(manifest["defaults"], int(manifest["config"]["diffusion_T"]), str(path))
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **manifest}
    flat = {f"{net}/{k}": np.ascontiguousarray(v, np.float32) for net, a in arrays.items() for k, v in a.items()}
    flat[MANIFEST_KEY] = np.frombuffer(json.dumps(manifest, sort_keys=True).encode(), np.uint8)
    with atomic_file(path, "wb", what="bundle") as f:
        np.savez(f, **flat)


def _check_manifest(manifest: Any, path: Path) -> Dict[str, Any]:
    """The manifest's fields the runtime and `s2m info` use, each checked for type and range."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        got = manifest.get("format") if isinstance(manifest, dict) else f"a JSON {type(manifest).__name__}"
        raise S2MError(f"{path}: not an s2m bundle (manifest format {got!r:.40}); convert it with s2m-convert")
    if manifest.get("version") != FORMAT_VERSION:
        raise S2MError(
            f"{path}: bundle format version {manifest.get('version')!r:.20}, this runtime reads {FORMAT_VERSION}; "
            "convert the checkpoints again with this s2m-convert"
        )
    config = manifest.get("config")
    if not isinstance(config, dict):
        raise S2MError(f"{path}: manifest has no config")
    check_config(config, str(path))
    nid = manifest.get("normalizer_id")
    if not isinstance(nid, int) or isinstance(nid, bool):
        raise S2MError(f"{path}: manifest has no integer normalizer_id; the bundle is damaged, convert it again")
    norm = manifest.get("normalizer")
    if not isinstance(norm, dict):
        raise S2MError(f"{path}: manifest has no normalizer")
    if not isinstance(norm.get("id"), int) or isinstance(norm.get("id"), bool):
        raise S2MError(f"{path}: manifest normalizer has no integer id")
    for k, n in NORMALIZER_FIELDS.items():
        v = norm.get(k)
        if not (isinstance(v, list) and len(v) == n
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise S2MError(f"{path}: manifest normalizer {k} must be a list of {n} numbers")
        with np.errstate(over="ignore", invalid="ignore"):  # overflow to inf is refused just below
            a = np.asarray(v, np.float64).astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise S2MError(f"{path}: manifest normalizer {k} holds NaN or Inf (or a value float32 cannot hold)")
        if k.endswith("_std") and not np.all(a > 0):
            raise S2MError(f"{path}: manifest normalizer {k} holds a zero or negative std; it cannot normalize")
    sources = manifest.get("sources", {})
    if not isinstance(sources, dict) or not all(
        isinstance(name, str) and isinstance(src, dict) and isinstance(src.get("sha256"), str)
        and re.fullmatch(r"[0-9a-f]{64}", src["sha256"])
        and (src.get("bytes") is None or (isinstance(src["bytes"], int) and src["bytes"] >= 0))
        for name, src in sources.items()
    ):
        raise S2MError(f"{path}: manifest sources malformed ({{file: {{sha256, bytes}}}} expected)")
    if not isinstance(manifest.get("converter", ""), str):
        raise S2MError(f"{path}: manifest converter is not a string")
    return manifest


def read(path: str | Path) -> Tuple[Dict[str, Any], Dict[str, Dict[str, np.ndarray]]]:
    """Read and validate a bundle: (manifest, network -> {key: float32 array}), every array finite."""
    path = check_bundle_name(path)
    try:
        flat = bounded.read_npz(path, MAX_BUNDLE_BYTES, what="s2m bundle")
    except FileNotFoundError:
        raise S2MError(f"{path}: no such bundle") from None
    except PermissionError:
        raise S2MError(f"{path}: not readable (permission denied)") from None
    if MANIFEST_KEY not in flat:
        raise S2MError(f"{path}: not an s2m bundle (no manifest); convert checkpoints with s2m-convert")
    raw = flat.pop(MANIFEST_KEY)
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise S2MError(f"{path}: manifest is {raw.dtype}{list(raw.shape)}, uint8 JSON bytes expected")
    manifest = _check_manifest(bounded.json_loads(raw.tobytes(), f"{path}: manifest"), path)
    config = manifest["config"]
    arrays: Dict[str, Dict[str, np.ndarray]] = {net: {} for net in NETWORKS}
    for k, v in flat.items():
        net, _, key = k.partition("/")
        if net not in arrays or v.dtype != np.float32:
            raise S2MError(f"{path}: unexpected array {k[:80]} ({v.dtype}); the bundle is damaged")
        arrays[net][key] = v
    expected = expected_shapes(config)
    problems = [p for net in NETWORKS for p in shape_problems(net, arrays[net], expected[net])]
    if problems:
        raise S2MError(f"{path}: bundle does not match its config: " + "; ".join(problems[:6]))
    if "defaults" in manifest:
        check_defaults(manifest["defaults"], int(config["diffusion_T"]), str(path))
    for net in NETWORKS:
        for key, v in arrays[net].items():
            if not np.isfinite(v).all():
                raise S2MError(f"{path}: {net}/{key} holds NaN or Inf; the model would output garbage")
    return manifest, arrays


def rewrite_manifest(path: str | Path, changes: Dict[str, Any]) -> Dict[str, Any]:
    """Update manifest keys of an existing bundle in place (atomically), copying every array member
    of the zip byte for byte: the weights, and so every reconstruction, stay exactly as they were."""
    path = check_bundle_name(path)
    manifest, _ = read(path)  # validates the bundle as it is
    manifest = {**manifest, **changes}
    if "defaults" in manifest:
        check_defaults(manifest["defaults"], int(manifest["config"]["diffusion_T"]), str(path))
    buf = BytesIO()
    np.save(buf, np.frombuffer(json.dumps(manifest, sort_keys=True).encode(), np.uint8), allow_pickle=False)
    with zipfile.ZipFile(path) as zin, atomic_file(path, "wb", what="bundle") as f:
        with zipfile.ZipFile(f, "w") as zout:
            for info in zin.infolist():
                if info.filename == MANIFEST_KEY + ".npy":
                    zout.writestr(info, buf.getvalue())
                else:
                    zout.writestr(info, zin.read(info))
    return manifest
