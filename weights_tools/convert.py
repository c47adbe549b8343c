"""`s2m-convert MODEL_DIR -o model.s2m.npz`: the authors' checkpoint directory -> one bundle.

Everything is checked before anything is written: the config, every network's keys and shapes
against it (all problems listed in one error), the normalizer id stored in every checkpoint,
and finiteness of every weight and normalizer value after the cast to float32 (a float64 1e300
becomes inf there), with every normalizer std positive. torch is not needed
(weights_tools.torch_zip reads the files).

Limits (checked before anything is allocated): `copy_config.json` is a regular file of at most
1 MiB, JSON nested at most 32 deep, its dimensions within `bundle.CONFIG_LIMITS` and at most
`bundle.MAX_PARAMETERS` parameters; each checkpoint within torch_zip's limits. A FIFO, device or
directory in place of any of these files is refused without blocking.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from s2m_embedded import bounded, bundle
from s2m_embedded.errors import S2MError
from s2m_embedded.scheduler import SAMPLERS

from . import torch_zip
from .errors import WeightsError

CONVERTER_VERSION = "1.0"
MAX_CONFIG_BYTES = 1 << 20


def file_sha256(path: Path) -> str:
    """The sha256 the manifest records for each source file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_config(model_dir: Path, check: bool = True) -> Dict[str, Any]:
    """MODEL_DIR/copy_config.json as a dict; with `check`, refused unless this runtime can run it."""
    path = model_dir / "copy_config.json"
    try:
        text = bounded.read_regular(path, MAX_CONFIG_BYTES, "copy_config.json", WeightsError)
    except FileNotFoundError:
        raise WeightsError(f"{path}: missing; MODEL_DIR must be the authors' model directory") from None
    except OSError as e:
        raise WeightsError(f"{path}: cannot read: {e.strerror}") from None
    config = bounded.json_loads(text, str(path), WeightsError)
    if not isinstance(config, dict):
        raise WeightsError(f"{path}: a JSON object of the authors' config keys expected")
    if not check:
        return config
    try:
        bundle.check_config(config, str(path))
    except S2MError as e:
        raise WeightsError(str(e)) from None
    return config


def _normalizer_id(sd: Dict[str, Any], where: Path) -> int:
    if "normalizer_id" not in sd:
        raise WeightsError(f"{where}: has no normalizer_id buffer; not a Step2Motion checkpoint")
    nid = np.asarray(sd["normalizer_id"])
    if nid.size != 1 or nid.dtype.kind not in "iu":
        raise WeightsError(f"{where}: normalizer_id is {nid.dtype}{list(nid.shape)}, one integer expected")
    return int(nid.reshape(()))


def _read_normalizer(path: Path) -> Dict[str, Any]:
    obj = torch_zip.load(path)
    if not isinstance(obj, torch_zip.Normalizer):
        raise WeightsError(f"{path}: not a Normalizer object (found {type(obj).__name__})")
    attrs = obj.attributes
    out: Dict[str, Any] = {}
    for name, n in bundle.NORMALIZER_FIELDS.items():
        v = attrs.get(name)
        if not isinstance(v, np.ndarray) or v.shape != (n,):
            raise WeightsError(f"{path}: normalizer {name} missing or not {n} values")
        if v.dtype.kind not in "fiu":
            raise WeightsError(f"{path}: normalizer {name} is {v.dtype}, numbers expected")
        with np.errstate(over="ignore", invalid="ignore"):  # overflow to inf is refused just below
            v32 = v.astype(np.float32)
        if not np.all(np.isfinite(v32)):
            raise WeightsError(f"{path}: normalizer {name} holds NaN or Inf (as float32)")
        if name.endswith("_std") and not np.all(v32 > 0):
            raise WeightsError(f"{path}: normalizer {name} holds a zero or negative std; it cannot normalize")
        out[name] = [float(x) for x in v32]
    if not isinstance(attrs.get("id"), int) or isinstance(attrs.get("id"), bool):
        raise WeightsError(f"{path}: normalizer has no integer id")
    out["id"] = attrs["id"]
    return out


def convert(model_dir: str | Path, output: str | Path, normalizer: str | Path | None = None,
            default_steps: Optional[int] = None, default_sampler: str = "ddpm") -> Dict[str, Any]:
    """Convert; returns the manifest written. Raises WeightsError with every problem found.

    `default_steps`/`default_sampler` go into the manifest's `defaults`: the sampling the runtime's
    commands use unless told otherwise (give the step count the model's quality was measured at)."""
    try:
        bundle.check_bundle_name(output, "-o")
    except S2MError as e:
        raise WeightsError(str(e)) from None
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise WeightsError(f"{model_dir}: not a directory; give the authors' model directory")
    config = read_config(model_dir)
    defaults = None
    if default_steps is not None:
        try:
            defaults = bundle.check_defaults({"steps": default_steps, "sampler": default_sampler},
                                             int(config["diffusion_T"]), "--default-steps")
        except S2MError as e:
            raise WeightsError(str(e)) from None
    if normalizer is None:
        name = config.get("normalizer", "default")
        normalizer = model_dir / f"normalizer_{name}.pth"
        if not normalizer.exists():
            raise WeightsError(
                f"{normalizer}: not found (config normalizer={name!r}); pass its path with --normalizer"
            )
    normalizer = Path(normalizer)
    norm = _read_normalizer(normalizer)

    expected = bundle.expected_shapes(config)
    arrays: Dict[str, Dict[str, np.ndarray]] = {}
    sources: Dict[str, Dict[str, Any]] = {}
    problems: List[str] = []
    for net in bundle.NETWORKS:
        path = model_dir / f"{net}.pth"
        if not path.exists():
            raise WeightsError(
                f"{path}: missing; a model directory holds model_prior.pth, model.pth, model_trans.pth"
            )
        sd = torch_zip.load(path)
        if not isinstance(sd, dict):
            raise WeightsError(f"{path}: not a state dict (found {type(sd).__name__})")
        nid = _normalizer_id(sd, path)
        if nid != norm["id"]:
            raise WeightsError(
                f"{path}: trained with normalizer id {nid}, but {normalizer} has id {norm['id']}; "
                "pass the model's own normalizer with --normalizer"
            )
        tensors = {k: v for k, v in sd.items() if k != "normalizer_id"}
        bad = [str(k)[:60] for k, v in tensors.items() if not isinstance(k, str) or not isinstance(v, np.ndarray)]
        if bad:
            raise WeightsError(f"{path}: entries that are not named tensors: {', '.join(bad[:5])}")
        problems += bundle.shape_problems(net, tensors, expected[net])
        with np.errstate(over="ignore", invalid="ignore"):
            arrays[net] = {k: v.astype(np.float32) for k, v in tensors.items()}
        for k, v in arrays[net].items():  # after the cast: a float64 1e300 is inf in float32
            if not np.all(np.isfinite(v)):
                problems.append(f"{net}: {k} holds NaN or Inf (as float32)")
        sources[path.name] = {"sha256": file_sha256(path), "bytes": path.stat().st_size}
    if problems:
        shown = "; ".join(problems[:12]) + (f"; and {len(problems) - 12} more" if len(problems) > 12 else "")
        raise WeightsError(f"{model_dir}: checkpoints do not match copy_config.json: {shown}")
    sources[normalizer.name] = {"sha256": file_sha256(normalizer), "bytes": normalizer.stat().st_size}
    sources["copy_config.json"] = {"sha256": file_sha256(model_dir / "copy_config.json")}
    manifest = {
        "config": config,
        "normalizer": norm,
        "normalizer_id": norm["id"],
        "sources": sources,
        "converter": f"s2m-convert {CONVERTER_VERSION}",
        "parameters": {net: int(sum(v.size for v in arrays[net].values())) for net in bundle.NETWORKS},
    }
    if defaults is not None:
        manifest["defaults"] = defaults
    bundle.write(output, manifest, arrays)
    return manifest


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="s2m-convert", description="Convert a Step2Motion checkpoint directory.")
    parser.add_argument("model_dir", help="the authors' model directory (copy_config.json and the .pth files)")
    parser.add_argument("-o", "--output", required=True, help="bundle to write, e.g. model.s2m.npz")
    parser.add_argument("--normalizer", help="normalizer .pth (default: MODEL_DIR/normalizer_<name>.pth)")
    parser.add_argument("--default-steps", type=int, metavar="N",
                        help="sampler steps the runtime uses unless --steps is given (recorded in the bundle; "
                        f"default: none recorded, the runtime then uses {bundle.FALLBACK_STEPS} or the whole "
                        "chain if shorter)")
    parser.add_argument("--default-sampler", choices=sorted(SAMPLERS), default="ddpm",
                        help="sampler recorded with --default-steps (default ddpm)")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    args = parser.parse_args(argv)
    if args.default_sampler != "ddpm" and args.default_steps is None:
        print("s2m-convert: error: --default-sampler needs --default-steps N", file=sys.stderr)
        return 2
    try:
        manifest = convert(args.model_dir, args.output, args.normalizer, args.default_steps, args.default_sampler)
    except (WeightsError, S2MError, OSError) as e:
        if args.debug:
            raise
        msg = str(e) if not isinstance(e, OSError) else f"{e.filename or ''}: {e.strerror or e}"
        print(f"s2m-convert: error: {msg}", file=sys.stderr)
        return 2
    total = sum(manifest["parameters"].values())
    rec = manifest.get("defaults")
    note = f", default {rec['steps']} {rec['sampler']} steps" if rec else ""
    print(f"wrote {args.output}: {total} parameters, normalizer id {manifest['normalizer_id']}{note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
