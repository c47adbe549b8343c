"""The authors' denoising step, from the project's own PyTorch reference, as an ONNX graph.

What a user would otherwise run on a board is ONNX Runtime executing the exported denoiser step.
The graph is one step of the authors' sequential loop on one window, as their loop computes it:

    emb    = Conditioning(c)                    # the insole window re-embedded (their forward does it every step)
    x0     = Denoiser(x, t, controls(emb))      # one noise level, conditioned (w = 1: no second pass)
    x_next = c1 * x0 + c2 * x + sigma * z       # the DDPM update (coefficients of the step fed in)

Inputs: x [1, W, 63], t [1] int64, c [1, W, 50] (normalized insoles), z [1, W, 63], coef [3]
(c1, c2, sigma). Outputs: x_next and x0, both [1, W, 63]. Inpainting (the first W/2 frames of x
written from the previous window before the step) is a copy the caller does, as in the authors'
loop. `--hoisted` exports the variant that takes the embeddings as an input (the one
step-invariant part lifted out of the step, as `weights_tools.torch_baseline`'s "hoisted").

The weights come from a bundle (`.s2m.npz`, whose arrays carry the checkpoints' own keys) or an
official-format model directory, loaded into `weights_tools.torch_reference`'s networks; nothing
is downloaded. Usage:

    python -m weights_tools.export_onnx MODEL.s2m.npz step.onnx
    python -m weights_tools.export_onnx --authors-random step.onnx     # random weights, d 256, W 100, T 200

Needs torch and onnx (pip install 's2m-embedded[onnx]'); the graph uses the TorchScript-based
exporter (dynamo=False), which needs no more packages than that.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from .errors import WeightsError

OPSET = 17
INPUTS = ("x", "t", "c", "z", "coef")
HOISTED_INPUTS = ("x", "t", "emb", "z", "coef")
OUTPUTS = ("x_next", "x0")


def load_reference(source: Union[str, Path]):
    """A bundle or an official model directory -> torch_reference.RefModels (strict: every
    parameter of the three networks comes from the source)."""
    from s2m_embedded import bundle
    from s2m_embedded.errors import S2MError

    source = Path(source)
    if not source.is_dir():
        try:  # before torch's import: a bad file is refused at once
            manifest, arrays = bundle.read(source)
        except S2MError as e:
            raise WeightsError(str(e)) from None
    import torch

    from . import torch_reference as ref

    if source.is_dir():
        return ref.load_model_dir(source)
    models = ref.build_networks(manifest["config"])
    files = {"model_prior": models.prior, "model": models.control, "model_trans": models.trans}
    for name, net in files.items():
        state = net.state_dict()
        given = arrays[name]
        # the bundle leaves out what carries no weights (the normalizer id, the unused scale)
        missing = [k for k in state if k not in given and not k.endswith(("normalizer_id", ".scale"))]
        if missing:
            raise WeightsError(f"{source}: network {name} lacks {missing[:4]}; the bundle is damaged")
        for k, v in given.items():
            if k in state:
                state[k] = torch.from_numpy(np.array(v, np.float32)).reshape(state[k].shape)
        net.load_state_dict(state, strict=True)
    return models


def step_module(models, hoisted: bool = False):
    """The authors' step as a torch Module: (x, t, c, z, coef) -> (x_next, x0)."""
    import torch
    from torch import nn

    class AuthorsStep(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.prior, self.control = models.prior, models.control

        def forward(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor, z: torch.Tensor,
                    coef: torch.Tensor):
            emb = c if hoisted else self.control(c)  # c is the embeddings [1, 8, W, d] when hoisted
            x0 = self.prior(x, t, self.control.controls(emb))
            return coef[0] * x0 + coef[1] * x + coef[2] * z, x0

    return AuthorsStep().eval()


def example_inputs(models, hoisted: bool = False):
    import torch

    W, d = models.dims.window, models.dims.d
    g = torch.Generator().manual_seed(0)
    c = torch.randn(1, 8, W, d, generator=g) if hoisted else torch.randn(1, W, 50, generator=g)
    return (torch.randn(1, W, 63, generator=g), torch.tensor([models.dims.diffusion_T // 2]), c,
            torch.randn(1, W, 63, generator=g), torch.tensor([0.5, 0.5, 0.1]))


def export(models, out: Union[str, Path], hoisted: bool = False) -> Path:
    """Write the step graph to `out` (weights inside the file) and return the path."""
    import torch

    out = Path(out)
    module = step_module(models, hoisted)
    tmp = out.with_name(out.name + ".part")  # a crash never leaves a file that looks complete
    fastpath = torch.backends.mha.get_fastpath_enabled()
    # MultiheadAttention's fused inference kernel has no ONNX form; its plain path has
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(module, example_inputs(models, hoisted), str(tmp), dynamo=False, opset_version=OPSET,
                              input_names=list(HOISTED_INPUTS if hoisted else INPUTS), output_names=list(OUTPUTS),
                              do_constant_folding=True)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    tmp.replace(out)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m weights_tools.export_onnx",
                                description="Export the authors' denoising step (insole embedding + denoiser + "
                                "DDPM update, one window) from the project's PyTorch reference to ONNX.")
    p.add_argument("source", nargs="?", help="bundle (.s2m.npz) or official model directory")
    p.add_argument("out", help="the .onnx file to write")
    p.add_argument("--authors-random", action="store_true",
                   help="random weights at the authors' config (d 256, W 100, T 200) instead of SOURCE")
    p.add_argument("--hoisted", action="store_true", help="the embeddings as an input: embed once per window")
    a = p.parse_args(argv)
    for name in ("torch", "onnx"):
        if importlib.util.find_spec(name) is None:
            print(f"export_onnx: {name} is not installed: pip install 's2m-embedded[onnx]'", file=sys.stderr)
            return 2
    try:
        if a.authors_random:
            from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle
            with tempfile.TemporaryDirectory() as tmp:
                models = load_reference(random_bundle(Path(tmp) / "authors.s2m.npz", AUTHORS_CONFIG))
        elif a.source:
            models = load_reference(a.source)
        else:
            raise WeightsError("give a bundle or model directory, or --authors-random")
        path = export(models, a.out, a.hoisted)
    except WeightsError as e:
        print(f"export_onnx: {e}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB): the authors' step, W {models.dims.window}, "
          f"d {models.dims.d}, T {models.dims.diffusion_T}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
