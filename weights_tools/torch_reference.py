"""An independent PyTorch reference of Step2Motion, key-compatible with the authors' checkpoints.

Written from the facts in docs/authors-model.md (not from the authors' code). It is the yardstick the NumPy
runtime is checked against (`s2m verify`, the parity tests), so it favours plainness over speed.

Three networks, each an `nn.Module` whose `state_dict()` has exactly the authors' keys, shapes,
dtypes and order (docs/authors-model.md §2):

- `Denoiser`               <-> `model_prior.pth`  (x_t, t, optional insole conditioning -> x0)
- `Conditioning`           <-> `model.pth`        (insole embeddings + per-layer cross-attention)
- `DisplacementPredictor`  <-> `model_trans.pth`  (both IMUs -> normalized root displacement)

On top: the authors' DDPM tables (float32, §4), a respaced DDPM and DDIM (eta = 0) for reduced
step counts, and the authors' whole-sequence loop (§5) with its quirks.

Conventions: the network functions (`condition`, `denoise`, `displacement`) take tensors or
NumPy arrays and return float32 tensors; the sampling functions (`sample_window`,
`reconstruct_sequence`) return NumPy arrays. Importing this module imports torch; importing
`weights_tools` does not.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from weights_tools.errors import WeightsError

# Pose layout (docs/authors-model.md §1): x is the 63-vector of root-relative joints 1..21.
LEFT_LEG = slice(0, 12)
RIGHT_LEG = slice(12, 24)
BODY = slice(24, 63)
POSE_DIM = 63
INSOLE_DIM = 50
OUTPUT_DIM = 66

# The eight insole components, in the network's fixed order: (name, first column, end column).
INSOLE_COMPONENTS = (
    ("lpressure_toes", 8, 16),
    ("lpressure_heel", 0, 8),
    ("limu", 16, 22),
    ("lothers", 22, 25),
    ("rpressure_toes", 33, 41),
    ("rpressure_heel", 25, 33),
    ("rimu", 41, 47),
    ("rothers", 47, 50),
)
# Both IMUs (acceleration + angular rate), the displacement predictor's only input.
IMU_COLUMNS = tuple(range(16, 22)) + tuple(range(41, 47))
CROSS_ATTENTION_HEADS = 8  # one head per insole component, whatever transformer_n_heads says
LAYER_NORM_EPS = 1e-5

ArrayLike = Union[np.ndarray, torch.Tensor]
# A noise source: None (seeded torch.Generator), recorded draws [N, W, 63] consumed in order,
# or a callable (window, k) -> [W, 63] with k = 0 for x_T and k = 1..S for the steps.
NoiseLike = Union[None, np.ndarray, torch.Tensor, Callable[[int, int], ArrayLike]]


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelDims:
    """The sizes that shape the three networks, read from the authors' config keys."""

    d: int  # hidden_dim
    layers: int  # num_layers (denoiser and conditioning; the displacement predictor has 1)
    heads: int  # transformer_n_heads (self-attention only)
    d_ff: int  # transformer_d_ff
    window: int  # input_T (W)
    diffusion_T: int  # diffusion_T (T)

    @property
    def dk(self) -> int:
        return self.d // CROSS_ATTENTION_HEADS

    @classmethod
    def from_config(cls, config: Dict[str, object], where: str = "config") -> ModelDims:
        keys = ("hidden_dim", "num_layers", "transformer_n_heads", "transformer_d_ff", "input_T",
                "diffusion_T")
        missing = [k for k in keys if k not in config]
        if missing:
            raise WeightsError(f"{where}: missing config keys {missing}; copy_config.json needs them all")
        values = {}
        for k in keys:
            v = config[k]
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise WeightsError(f"{where}: config key {k!r} = {v!r} must be a positive integer")
            values[k] = v
        dims = cls(d=values["hidden_dim"], layers=values["num_layers"],
                   heads=values["transformer_n_heads"], d_ff=values["transformer_d_ff"],
                   window=values["input_T"], diffusion_T=values["diffusion_T"])
        if dims.d % CROSS_ATTENTION_HEADS or dims.d % dims.heads:
            raise WeightsError(f"{where}: hidden_dim {dims.d} must be divisible by 8 and by "
                               f"transformer_n_heads {dims.heads}")
        if dims.d % 2:
            raise WeightsError(f"{where}: hidden_dim {dims.d} must be even (sinusoidal table)")
        for key, expected in (("input_dim", INSOLE_DIM), ("output_dim", OUTPUT_DIM)):
            if key in config and config[key] != expected:
                raise WeightsError(f"{where}: config key {key!r} = {config[key]!r}, "
                                   f"this model needs {expected}")
        if config.get("prediction_mode", "x0") != "x0":
            raise WeightsError(f"{where}: prediction_mode {config['prediction_mode']!r} is not supported; "
                               "only 'x0' models exist")
        return dims


def sinusoid_table(positions: int, d: int) -> torch.Tensor:
    """pe[p, 2k] = sin(p * 10000^(-2k/d)), pe[p, 2k+1] = cos(...)  -> [positions, d] float32."""
    p = torch.arange(positions, dtype=torch.float32)[:, None]  # [P, 1]
    two_k = torch.arange(0, d, 2, dtype=torch.float32)  # [d/2]
    freq = torch.exp(two_k * (-math.log(10000.0) / d))
    table = torch.zeros(positions, d, dtype=torch.float32)
    table[:, 0::2] = torch.sin(p * freq)
    table[:, 1::2] = torch.cos(p * freq)
    return table


# --------------------------------------------------------------------------------------------
# Building blocks (their attribute names are the checkpoint keys)
# --------------------------------------------------------------------------------------------


class TemporalPE(nn.Module):
    """Holds the stored sinusoidal table; the checkpoint's copy replaces the computed one."""

    def __init__(self, positions: int, d: int) -> None:
        super().__init__()
        self.register_buffer("positional_encoding", sinusoid_table(positions, d))


def _mlp(d_in: int, d: int, linears: int) -> nn.Sequential:
    """Linear (-> GELU -> Linear)*: keys .0, .2, .4 (GELU has no parameters)."""
    parts: List[nn.Module] = [nn.Linear(d_in, d)]
    for _ in range(linears - 1):
        parts += [nn.GELU(), nn.Linear(d, d)]
    return nn.Sequential(*parts)


def _self_attention(d: int, heads: int) -> nn.MultiheadAttention:
    return nn.MultiheadAttention(d, heads, dropout=0.0, batch_first=True)


class DenoiserLayer(nn.Module):
    """Pre-norm self-attention, timestep injection, optional insole control, pre-norm FFN."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.self_attn = _self_attention(dims.d, dims.heads)
        self.linear1 = nn.Linear(dims.d, dims.d_ff)
        self.linear2 = nn.Linear(dims.d_ff, dims.d)
        self.linear_tmp = nn.Linear(dims.d, dims.d)
        self.norm1 = nn.LayerNorm(dims.d, eps=LAYER_NORM_EPS)
        self.norm3 = nn.LayerNorm(dims.d, eps=LAYER_NORM_EPS)

    def forward(self, h: torch.Tensor, t_emb: torch.Tensor,
                control: Optional[Callable[[torch.Tensor], torch.Tensor]]) -> torch.Tensor:
        y = self.norm1(h)
        h = h + self.self_attn(y, y, y, need_weights=False)[0]  # [B, 3W, d]
        h = h + self.linear_tmp(t_emb)  # [B, 1, d] broadcast over the tokens
        if control is not None:
            h = h + control(h)  # sees the state after the timestep injection
        return h + self.linear2(nn.functional.gelu(self.linear1(self.norm3(h))))


class Denoiser(nn.Module):
    """`model_prior.pth`: predicts x0 [B, W, 63] from x_t, t and optional insole conditioning."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.dims = dims
        self.register_buffer("normalizer_id", torch.tensor(0, dtype=torch.int64))
        self.left_leg_emb = nn.Linear(LEFT_LEG.stop - LEFT_LEG.start, dims.d)
        self.right_leg_emb = nn.Linear(RIGHT_LEG.stop - RIGHT_LEG.start, dims.d)
        self.body_emb = nn.Linear(BODY.stop - BODY.start, dims.d)
        self.timestep_emb = _mlp(dims.d, dims.d, linears=2)
        # One table serves both the W frame positions and the timesteps 0..T.
        self.temporal_pe = TemporalPE(max(dims.window, dims.diffusion_T + 1), dims.d)
        self.decoder_layers = nn.ModuleList(DenoiserLayer(dims) for _ in range(dims.layers))
        self.out_proj_left_leg = nn.Linear(dims.d, LEFT_LEG.stop - LEFT_LEG.start)
        self.out_proj_right_leg = nn.Linear(dims.d, RIGHT_LEG.stop - RIGHT_LEG.start)
        self.out_proj_body = nn.Linear(dims.d, BODY.stop - BODY.start)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor,
                controls: Optional[Sequence[Callable[[torch.Tensor], torch.Tensor]]] = None) -> torch.Tensor:
        w = x_t.shape[1]
        pe = self.temporal_pe.positional_encoding
        # Three token groups (left leg, right leg, body), each with the frame positions.
        tokens = torch.cat([
            self.left_leg_emb(x_t[..., LEFT_LEG]) + pe[:w],
            self.right_leg_emb(x_t[..., RIGHT_LEG]) + pe[:w],
            self.body_emb(x_t[..., BODY]) + pe[:w],
        ], dim=1)  # [B, W, 63] -> [B, 3W, d]
        t_emb = self.timestep_emb(pe[t]).unsqueeze(1)  # [B] -> [B, 1, d]
        h = tokens
        for layer_index, layer in enumerate(self.decoder_layers):
            control = None if controls is None else controls[layer_index]
            h = layer(h, t_emb, control)
        left, right, body = h[:, :w], h[:, w:2 * w], h[:, 2 * w:]
        return torch.cat([self.out_proj_left_leg(left), self.out_proj_right_leg(right),
                          self.out_proj_body(body)], dim=-1)  # [B, 3W, d] -> [B, W, 63]


class ComponentCrossAttention(nn.Module):
    """8-head cross-attention in which head i attends only to insole component i."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        heads, d, dk = CROSS_ATTENTION_HEADS, dims.d, dims.dk
        self.proj_q = nn.Parameter(torch.randn(heads, d, dk) / math.sqrt(d))
        self.bias_q = nn.Parameter(torch.zeros(1, heads, 1, dk))
        self.proj_k = nn.Parameter(torch.randn(heads, d, dk) / math.sqrt(d))
        self.bias_k = nn.Parameter(torch.zeros(1, heads, 1, dk))
        self.proj_v = nn.Parameter(torch.randn(heads, d, dk) / math.sqrt(d))
        self.bias_v = nn.Parameter(torch.zeros(1, heads, 1, dk))
        # Stored by the authors but never used by their forward pass; kept for the keys.
        self.register_buffer("scale", torch.tensor(math.sqrt(dk), dtype=torch.float64))
        self.output_proj = nn.Linear(d, d, bias=False)
        self.dk = dk

    def keys_values(self, cond_emb: torch.Tensor) -> tuple:
        """Step-invariant part: [B, 8, W, d] -> K, V [B, 8, W, dk]."""
        k = torch.einsum("bhwd,hdk->bhwk", cond_emb, self.proj_k) + self.bias_k
        v = torch.einsum("bhwd,hdk->bhwk", cond_emb, self.proj_v) + self.bias_v
        return k, v

    def forward(self, y: torch.Tensor, cond_emb: torch.Tensor) -> torch.Tensor:
        k, v = self.keys_values(cond_emb)
        q = torch.einsum("bnd,hdk->bhnk", y, self.proj_q) + self.bias_q  # [B, N, d] -> [B, 8, N, dk]
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.dk), dim=-1)  # [B, 8, N, W]
        heads = weights @ v  # [B, 8, N, dk]
        b, h, n, dk = heads.shape
        return self.output_proj(heads.transpose(1, 2).reshape(b, n, h * dk))  # -> [B, N, d]


class ControlLayer(nn.Module):
    """Control_l(h) = cross_attn(norm(h), C): what the denoiser's layer l adds when conditioned."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.cross_attn = ComponentCrossAttention(dims)
        self.norm = nn.LayerNorm(dims.d, eps=LAYER_NORM_EPS)

    def forward(self, h: torch.Tensor, cond_emb: torch.Tensor) -> torch.Tensor:
        return self.cross_attn(self.norm(h), cond_emb)


class Conditioning(nn.Module):
    """`model.pth`: the eight insole-component embeddings and the per-layer cross-attention."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.dims = dims
        self.register_buffer("normalizer_id", torch.tensor(0, dtype=torch.int64))
        self.temporal_pe = TemporalPE(dims.window, dims.d)
        for name, start, stop in INSOLE_COMPONENTS:
            self.add_module(f"condition_emb_{name}", _mlp(stop - start, dims.d, linears=3))
        self.decoder_layers = nn.ModuleList(ControlLayer(dims) for _ in range(dims.layers))

    def forward(self, c_norm: torch.Tensor, c_mask: float = 1.0) -> torch.Tensor:
        w = c_norm.shape[1]
        pe = self.temporal_pe.positional_encoding[:w]
        # c_mask = 0 is the training-time "unconditioned" embedding (pe kept); inference uses 1.
        parts = [getattr(self, f"condition_emb_{name}")(c_norm[..., start:stop]) * c_mask + pe
                 for name, start, stop in INSOLE_COMPONENTS]
        return torch.stack(parts, dim=1)  # [B, W, 50] -> [B, 8, W, d]

    def controls(self, cond_emb: torch.Tensor) -> List[Callable[[torch.Tensor], torch.Tensor]]:
        """One callable per denoiser layer, bound to this window's embeddings."""
        return [_bind(layer, cond_emb) for layer in self.decoder_layers]


def _bind(layer: ControlLayer, cond_emb: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda h: layer(h, cond_emb)


class EncoderLayer(nn.Module):
    """Post-norm transformer encoder layer with GELU; keys as nn.TransformerEncoderLayer's."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.self_attn = _self_attention(dims.d, dims.heads)
        self.linear1 = nn.Linear(dims.d, dims.d_ff)
        self.linear2 = nn.Linear(dims.d_ff, dims.d)
        self.norm1 = nn.LayerNorm(dims.d, eps=LAYER_NORM_EPS)
        self.norm2 = nn.LayerNorm(dims.d, eps=LAYER_NORM_EPS)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        h = self.norm1(h + self.self_attn(h, h, h, need_weights=False)[0])
        return self.norm2(h + self.linear2(nn.functional.gelu(self.linear1(h))))


class Encoder(nn.Module):
    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.layers = nn.ModuleList([EncoderLayer(dims)])  # always one, whatever num_layers says


class DisplacementPredictor(nn.Module):
    """`model_trans.pth`: both IMUs of a normalized insole window -> normalized root displacement."""

    def __init__(self, dims: ModelDims) -> None:
        super().__init__()
        self.dims = dims
        self.register_buffer("normalizer_id", torch.tensor(0, dtype=torch.int64))
        self.temporal_pe = TemporalPE(dims.window, dims.d)
        self.input_emb = _mlp(len(IMU_COLUMNS), dims.d, linears=2)
        self.encoder = Encoder(dims)
        self.linear = nn.Linear(dims.d, 3)

    def forward(self, c_norm: torch.Tensor) -> torch.Tensor:
        w = c_norm.shape[1]
        h = self.input_emb(c_norm[..., list(IMU_COLUMNS)]) + self.temporal_pe.positional_encoding[:w]
        for layer in self.encoder.layers:
            h = layer(h)  # [B, W, d]
        return self.linear(h)  # [B, W, d] -> [B, W, 3]


# --------------------------------------------------------------------------------------------
# Normalizer and the model directory
# --------------------------------------------------------------------------------------------


class Normalizer:
    """Stand-in for the authors' `__main__.Normalizer`: the unpickler fills its `__dict__`."""


NORMALIZER_FIELDS = {"poses_mean": 66, "poses_std": 66, "insoles_mean": 50, "insoles_std": 50,
                     "distances_mean": 21, "distances_std": 21}


@dataclass
class RefNormalizer:
    """z-score statistics (float32 tensors) and the id every checkpoint must carry."""

    poses_mean: torch.Tensor
    poses_std: torch.Tensor
    insoles_mean: torch.Tensor
    insoles_std: torch.Tensor
    distances_mean: torch.Tensor
    distances_std: torch.Tensor
    id: int

    def normalize_insole(self, insole: ArrayLike) -> torch.Tensor:
        return (_tensor(insole) - self.insoles_mean) / self.insoles_std

    def denormalize_poses(self, poses_norm: ArrayLike) -> torch.Tensor:
        return _tensor(poses_norm) * self.poses_std + self.poses_mean


def authors_normalizer_id(stats: Dict[str, torch.Tensor]) -> int:
    """The authors' id: Python hash() of the sum of the six means (docs/authors-model.md §1).

    Each mean is a float32 torch reduction turned into a Python float, and the six are summed as
    Python floats in this order; this reproduces the official fixture's id exactly (summing the
    float32 tensors first does not).
    """
    order = ("poses_mean", "poses_std", "distances_mean", "distances_std", "insoles_mean", "insoles_std")
    return hash(sum(float(stats[name].to(torch.float32).mean()) for name in order))


def load_normalizer(path: Union[str, Path]) -> RefNormalizer:
    """Read `normalizer_<name>.pth` without running code from it (restricted torch unpickler)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: normalizer file not found; pass the model's normalizer_<name>.pth")
    try:
        # weights_only=True keeps the unpickler restricted; the stand-in answers to the
        # authors' class path, so nothing else in the file may name a callable.
        with torch.serialization.safe_globals([(Normalizer, "__main__.Normalizer")]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types; the user needs one line
        raise WeightsError(f"{path}: cannot read normalizer ({_first_line(exc)})") from None
    if not isinstance(obj, Normalizer):
        raise WeightsError(f"{path}: holds a {type(obj).__name__}, expected the authors' Normalizer object")
    attributes = vars(obj)
    stats = {}
    for name, size in NORMALIZER_FIELDS.items():
        value = attributes.get(name)
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != (size,):
            raise WeightsError(f"{path}: normalizer field {name!r} must be a tensor of shape [{size}], "
                               f"got {getattr(value, 'shape', type(value).__name__)}")
        stats[name] = value.to(torch.float32)
    norm_id = attributes.get("id")
    if not isinstance(norm_id, int):
        raise WeightsError(f"{path}: normalizer field 'id' must be an int, got {type(norm_id).__name__}")
    return RefNormalizer(id=norm_id, **stats)


@dataclass
class RefModels:
    """The three networks of one model directory, its config and (when known) its normalizer."""

    config: Dict[str, object]
    dims: ModelDims
    prior: Denoiser
    control: Conditioning
    trans: DisplacementPredictor
    normalizer: Optional[RefNormalizer] = None
    directory: Optional[Path] = None

    def networks(self) -> Dict[str, nn.Module]:
        """Checkpoint file name -> network."""
        return {"model_prior.pth": self.prior, "model.pth": self.control, "model_trans.pth": self.trans}


def build_networks(config: Dict[str, object]) -> RefModels:
    """config dict (the authors' keys) -> freshly initialised networks in eval mode."""
    dims = ModelDims.from_config(config)
    models = RefModels(config=dict(config), dims=dims, prior=Denoiser(dims), control=Conditioning(dims),
                       trans=DisplacementPredictor(dims))
    for net in models.networks().values():
        net.eval().requires_grad_(False)
    return models


def load_model_dir(path: Union[str, Path], *, normalizer: Union[str, Path, None] = None,
                   check_normalizer: bool = True) -> RefModels:
    """An official-format model directory -> RefModels (strict keys and shapes).

    The normalizer is `normalizer` when given, else MODEL_DIR/normalizer_<config["normalizer"]>.pth.
    """
    directory = Path(path)
    config_path = directory / "copy_config.json"
    if not config_path.is_file():
        raise WeightsError(f"{config_path}: not found; a model directory holds copy_config.json and "
                           "the three .pth files")
    try:
        config = json.loads(config_path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise WeightsError(f"{config_path}: not valid JSON ({_first_line(exc)})") from None
    if not isinstance(config, dict):
        raise WeightsError(f"{config_path}: must hold a JSON object of the authors' config keys")
    dims = ModelDims.from_config(config, where=str(config_path))
    models = build_networks(config)
    models.dims, models.directory = dims, directory
    for file_name, net in models.networks().items():
        _load_state_dict(net, directory / file_name)
    if normalizer is None:
        normalizer = directory / f"normalizer_{config.get('normalizer', 'default')}.pth"
    models.normalizer = load_normalizer(normalizer)
    if check_normalizer:
        for file_name, net in models.networks().items():
            if int(net.normalizer_id) != models.normalizer.id:
                raise WeightsError(f"{directory / file_name}: normalizer_id {int(net.normalizer_id)} != "
                                   f"id {models.normalizer.id} of {normalizer}; "
                                   "use the model's own normalizer")
    return models


def _load_state_dict(net: nn.Module, path: Path) -> None:
    if not path.is_file():
        raise WeightsError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types; the user needs one line
        raise WeightsError(f"{path}: cannot read checkpoint ({_first_line(exc)})") from None
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: holds a {type(state).__name__}, expected a state dict")
    expected = net.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in expected.items()
                  if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or mismatched:
        raise WeightsError(f"{path}: does not match copy_config.json: missing {missing}, "
                           f"unexpected {unexpected}, mismatched shapes {mismatched}")
    net.load_state_dict(state, strict=True)


def _first_line(exc: BaseException) -> str:
    """One line of a torch error; for a refused pickle, the line naming the global."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    refused = [line for line in lines if "GLOBAL" in line]
    if refused:
        # e.g. "Unsupported global: GLOBAL eval was not an allowed global by default." -> its first sentence
        return "refused: " + refused[0].split("WeightsUnpickler error: ")[-1].split(". ")[0]
    return f"{type(exc).__name__}: {lines[0] if lines else ''}"


def _tensor(x: ArrayLike) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=torch.float32)


# --------------------------------------------------------------------------------------------
# The three network calls
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def condition(models: RefModels, c_norm: ArrayLike) -> torch.Tensor:
    """Normalized insole window [B, W, 50] -> control embeddings C [B, 8, W, d]."""
    return models.control(_tensor(c_norm))


@torch.no_grad()
def denoise(models: RefModels, x_t: ArrayLike, t: Union[int, ArrayLike],
            cond_emb: Optional[ArrayLike]) -> torch.Tensor:
    """x_t [B, W, 63], t (int or [B] in 1..T), C [B, 8, W, d] or None -> predicted x0 [B, W, 63].

    cond_emb=None is the unconditioned network: the cross-attention is skipped, not zeroed.
    """
    x = _tensor(x_t)
    steps = torch.as_tensor(t, dtype=torch.long).reshape(-1).expand(x.shape[0])
    if int(steps.min()) < 0 or int(steps.max()) > models.dims.diffusion_T:
        raise WeightsError(f"denoise: timestep {steps.tolist()} outside 0..{models.dims.diffusion_T}")
    controls = None if cond_emb is None else models.control.controls(_tensor(cond_emb))
    return models.prior(x, steps, controls)


@torch.no_grad()
def displacement(models: RefModels, c_norm: ArrayLike) -> torch.Tensor:
    """Normalized insole window [B, W, 50] -> normalized root displacement [B, W, 3]."""
    return models.trans(_tensor(c_norm))


# --------------------------------------------------------------------------------------------
# Diffusion schedules
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DDPMTables:
    """The authors' float32 tables, indexed by t = 0..T (index 0 unused by the sampler)."""

    betas: torch.Tensor
    alphas: torch.Tensor
    alpha_bars: torch.Tensor
    c1: torch.Tensor  # coefficient of x0_pred
    c2: torch.Tensor  # coefficient of x_t
    sigma: torch.Tensor  # noise scale; sigma[1] = 0


def ddpm_tables(diffusion_T: int) -> DDPMTables:
    """β = linspace(1e-4, 0.02, T) with 0 prepended, everything in float32 like the authors."""
    f32 = torch.float32
    betas = torch.cat([torch.zeros(1, dtype=f32), torch.linspace(1e-4, 0.02, diffusion_T, dtype=f32)])
    alphas = 1.0 - betas
    alpha_bars = torch.cumprod(alphas, dim=0)  # ᾱ_0 = 1
    alpha_bars_prev = torch.cat([torch.ones(1, dtype=f32), alpha_bars[:-1]])  # index t holds ᾱ_{t-1}
    one_minus = 1.0 - alpha_bars
    c1 = betas * torch.sqrt(alpha_bars_prev) / one_minus
    c2 = torch.sqrt(alphas) * (1.0 - alpha_bars_prev) / one_minus
    sigma = torch.sqrt(betas * (1.0 - alpha_bars_prev) / one_minus)
    # t = 0 is 0/0; the sampler never reaches it, but keep the tables finite.
    for table in (c1, c2, sigma):
        table[0] = 0.0
    return DDPMTables(betas=betas, alphas=alphas, alpha_bars=alpha_bars, c1=c1, c2=c2, sigma=sigma)


def respaced_timesteps(diffusion_T: int, steps: int) -> List[int]:
    """The S timesteps a reduced-step sampler visits, descending from T to 1.

    tau_i = T - floor(i * (T - 1) / (S - 1) + 1/2) for i = 0..S-1, in exact integer arithmetic
    (the offset from T rounds half up); S = 1 gives [T]. Always starts at T and ends at 1, strictly
    decreasing; S = T gives T, T-1, ..., 1 (the authors' full chain).
    Example T=200, S=10: [200, 178, 156, 134, 112, 89, 67, 45, 23, 1].
    """
    if not 1 <= steps <= diffusion_T:
        raise WeightsError(f"steps={steps} must be between 1 and diffusion_T={diffusion_T}")
    if steps == 1:
        return [diffusion_T]
    span, gaps = diffusion_T - 1, steps - 1
    return [diffusion_T - (2 * i * span + gaps) // (2 * gaps) for i in range(steps)]


class DDPMScheduler:
    """The authors' x0-prediction DDPM, or its respacing over a subset of timesteps.

    Respacing keeps ᾱ at the visited steps and recomputes β'_i = 1 - ᾱ[tau_i] / ᾱ[tau_{i+1}]
    (ᾱ after the last step is ᾱ_0 = 1); the network is still called with the original tau_i.
    The full chain (S = T) uses the authors' tables unchanged, so it reproduces their samples.
    """

    def __init__(self, diffusion_T: int, steps: Optional[int] = None) -> None:
        self.tables = ddpm_tables(diffusion_T)
        self.timesteps = respaced_timesteps(diffusion_T, steps or diffusion_T)
        self.draws_noise = True
        self._coefficients = self._build()

    def _build(self) -> Dict[int, tuple]:
        tab = self.tables
        if self.timesteps == list(range(len(tab.betas) - 1, 0, -1)):
            return {t: (tab.c1[t], tab.c2[t], tab.sigma[t]) for t in self.timesteps}
        coefficients = {}
        following = self.timesteps[1:] + [0]
        for t, t_next in zip(self.timesteps, following):
            ab_t, ab_prev = tab.alpha_bars[t], tab.alpha_bars[t_next]
            beta = 1.0 - ab_t / ab_prev
            c1 = beta * torch.sqrt(ab_prev) / (1.0 - ab_t)
            c2 = torch.sqrt(1.0 - beta) * (1.0 - ab_prev) / (1.0 - ab_t)
            sigma = torch.sqrt(beta * (1.0 - ab_prev) / (1.0 - ab_t))
            coefficients[t] = (c1, c2, sigma)
        return coefficients

    def step(self, x0_pred: torch.Tensor, t: int, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        c1, c2, sigma = self._coefficients[t]
        return c1 * x0_pred + c2 * x + sigma * z


class DDIMScheduler:
    """Deterministic DDIM (eta = 0) over `respaced_timesteps`; z is accepted and ignored.

    x_prev = sqrt(ᾱ_prev) x0 + sqrt(1 - ᾱ_prev) eps, eps = (x - sqrt(ᾱ_t) x0) / sqrt(1 - ᾱ_t),
    with ᾱ_prev = ᾱ at the next visited step (1 after the last one, so the result is x0).
    """

    def __init__(self, diffusion_T: int, steps: Optional[int] = None) -> None:
        self.tables = ddpm_tables(diffusion_T)
        self.timesteps = respaced_timesteps(diffusion_T, steps or diffusion_T)
        self.draws_noise = False
        self._next = dict(zip(self.timesteps, self.timesteps[1:] + [0]))

    def step(self, x0_pred: torch.Tensor, t: int, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        ab_t = self.tables.alpha_bars[t]
        ab_prev = self.tables.alpha_bars[self._next[t]]
        eps = (x - torch.sqrt(ab_t) * x0_pred) / torch.sqrt(1.0 - ab_t)
        return torch.sqrt(ab_prev) * x0_pred + torch.sqrt(1.0 - ab_prev) * eps


def make_scheduler(diffusion_T: int, steps: Optional[int] = None,
                   sampler: str = "ddpm") -> Union[DDPMScheduler, DDIMScheduler]:
    if sampler == "ddpm":
        return DDPMScheduler(diffusion_T, steps)
    if sampler == "ddim":
        return DDIMScheduler(diffusion_T, steps)
    raise WeightsError(f"sampler {sampler!r} is unknown; use 'ddpm' or 'ddim'")


# --------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------


class NoiseStream:
    """Noise draws in the authors' order: per window, x_T (k = 0), then one per step (k = 1..S).

    Every sampler consumes S + 1 draws per window (DDIM discards its S), so window j's x_T is
    always draw j * (S + 1) of a recorded array.
    """

    def __init__(self, noise: NoiseLike, seed: int, window: int) -> None:
        self.window = window
        self.count = 0
        self._generator: Optional[torch.Generator] = None
        self._recorded: Optional[torch.Tensor] = None
        self._callable: Optional[Callable[[int, int], ArrayLike]] = None
        if noise is None:
            self._generator = torch.Generator().manual_seed(seed)
        elif callable(noise):
            self._callable = noise
        else:
            recorded = _tensor(noise)
            if recorded.ndim != 3 or tuple(recorded.shape[1:]) != (window, POSE_DIM):
                raise WeightsError(f"recorded noise has shape {tuple(recorded.shape)}, "
                                   f"expected [N, {window}, {POSE_DIM}]")
            self._recorded = recorded

    def draw(self, window_index: int, k: int) -> torch.Tensor:
        """-> [1, W, 63] float32."""
        shape = (1, self.window, POSE_DIM)
        if self._generator is not None:
            z = torch.randn(shape, generator=self._generator, dtype=torch.float32)
        elif self._callable is not None:
            z = _tensor(self._callable(window_index, k)).reshape(shape).clone()
        else:
            assert self._recorded is not None
            if self.count >= self._recorded.shape[0]:
                raise WeightsError(f"recorded noise exhausted after {self.count} draws; "
                                   "the run needs windows * (steps + 1) draws")
            z = self._recorded[self.count].reshape(shape).clone()  # inpainting writes into x_T
        self.count += 1
        return z


# --------------------------------------------------------------------------------------------
# Sampling: one window, and the authors' whole-sequence loop
# --------------------------------------------------------------------------------------------


def _guided_x0(models: RefModels, x: torch.Tensor, t: int, controls: List[Callable],
               w: float) -> torch.Tensor:
    steps = torch.full((x.shape[0],), t, dtype=torch.long)
    x0_cond = models.prior(x, steps, controls)
    if w >= 1.0:  # the authors skip the unconditioned pass, so w > 1 acts as 1
        return x0_cond
    x0_uncond = models.prior(x, steps, None)
    return x0_uncond + w * (x0_cond - x0_uncond)


@torch.no_grad()
def _denoise_window(models: RefModels, c_window: torch.Tensor, scheduler: Union[DDPMScheduler, DDIMScheduler],
                    noise: NoiseStream, window_index: int, w: float,
                    prev: Optional[Dict[int, torch.Tensor]], condition_per_step: bool = False) -> torch.Tensor:
    """One window [1, W, 50] -> x0 sample [1, W, 63].

    prev maps t -> the previous window's second half at that noise level: it is written into
    this window's first half before each step (inpainting), then replaced by this window's.
    condition_per_step: embed the insole window inside every step, as the authors' forward pass
    does (same numbers, their cost); otherwise once per window.
    """
    half = models.dims.window // 2
    controls = models.control.controls(models.control(c_window))
    x = noise.draw(window_index, 0)
    for k, t in enumerate(scheduler.timesteps, start=1):
        if condition_per_step and k > 1:
            controls = models.control.controls(models.control(c_window))
        if prev is not None and t in prev:
            x[:, :half] = prev[t]
        if prev is not None:
            prev[t] = x[:, half:].clone()
        x0_pred = _guided_x0(models, x, t, controls, w)
        x = scheduler.step(x0_pred, t, x, noise.draw(window_index, k))
    return x


def _window_batch(c_norm: ArrayLike) -> torch.Tensor:
    c = _tensor(c_norm)
    return c.unsqueeze(0) if c.ndim == 2 else c


def sample_window(models: RefModels, c_norm: ArrayLike, *, steps: Optional[int] = None, sampler: str = "ddpm",
                  w: float = 1.0, noise: NoiseLike = None, seed: int = 0,
                  condition_per_step: bool = False) -> np.ndarray:
    """ONE window (no inpainting): normalized insole [W, 50] or [1, W, 50] -> x0 sample [W, 63].

    Uses draws k = 0..S of window 0 (x_T, then one per step). For speed baselines and for
    comparing reduced-step schedulers.
    """
    c = _window_batch(c_norm)
    if tuple(c.shape) != (1, models.dims.window, INSOLE_DIM):
        raise WeightsError(f"sample_window: insole window shape {tuple(c.shape)}, "
                           f"expected [1, {models.dims.window}, {INSOLE_DIM}]")
    scheduler = make_scheduler(models.dims.diffusion_T, steps, sampler)
    stream = NoiseStream(noise, seed, models.dims.window)
    return _denoise_window(models, c, scheduler, stream, 0, w, None, condition_per_step)[0].numpy()


def window_starts(frames: int, window: int) -> List[int]:
    """The authors' window starts: 0, half, 2·half, ... while s < F - half; a window that would
    pass the clip end is shifted to F - W."""
    half = window // 2
    starts, s = [], 0
    while s < frames - half:
        starts.append(min(s, frames - window))
        s += half
    return starts


@dataclass
class RefSequence:
    """The authors' output: F_out = W + half·(windows - 1) rows, which exceeds F when (F - W) is not
    a multiple of half (the shifted last window still appends half frames)."""

    pred_normalized: np.ndarray  # [F_out, 66]
    pred_denormalized: np.ndarray  # [F_out, 66]
    global_joints: np.ndarray  # [F_out, 22, 3], metres; joint 0 is the root
    starts: List[int]
    noise_draws: int


def global_joints_from_poses(poses: torch.Tensor) -> torch.Tensor:
    """Denormalized poses [F, 66] -> global joints [F, 22, 3]: root = cumsum of displacements."""
    root = torch.cumsum(poses[:, 0:3], dim=0)  # [F, 3]
    relative = poses[:, 3:].reshape(-1, 21, 3)  # [F, 21, 3]
    return torch.cat([root[:, None], root[:, None] + relative], dim=1)


@torch.no_grad()
def reconstruct_sequence(models: RefModels, insole_raw: ArrayLike, *, steps: Optional[int] = None,
                         sampler: str = "ddpm", w: float = 1.0, noise: NoiseLike = None, seed: int = 0,
                         vertical_th: bool = False, condition_per_step: bool = False) -> RefSequence:
    """The authors' test loop (docs/authors-model.md §5), quirks included, on raw insole data [F, 50].

    noise: None (torch.Generator seeded with `seed`), recorded draws [N, W, 63] consumed in order,
    or a callable (window, k) -> [W, 63].
    """
    if models.normalizer is None:
        raise WeightsError("reconstruct_sequence: these models have no normalizer; load them with "
                           "load_model_dir or set models.normalizer")
    raw = _tensor(insole_raw)
    window = models.dims.window
    if raw.ndim != 2 or raw.shape[1] != INSOLE_DIM:
        raise WeightsError(f"insole data has shape {tuple(raw.shape)}, expected [F, {INSOLE_DIM}]")
    if raw.shape[0] < window:
        raise WeightsError(f"insole data has {raw.shape[0]} frames; the authors' loop needs "
                           f"at least W={window}")
    if window % 2:
        raise WeightsError(f"input_T={window} is odd; the authors' half-window inpainting needs an even W")
    half = window // 2
    c_norm = models.normalizer.normalize_insole(raw)  # [F, 50]
    scheduler = make_scheduler(models.dims.diffusion_T, steps, sampler)
    stream = NoiseStream(noise, seed, window)
    prev: Dict[int, torch.Tensor] = {}
    pieces = []
    starts = window_starts(raw.shape[0], window)
    for index, start in enumerate(starts):
        c_window = c_norm[start:start + window].unsqueeze(0)  # [1, W, 50]
        poses = _denoise_window(models, c_window, scheduler, stream, index, w, prev, condition_per_step)[0]  # [W, 63]
        disp = models.trans(c_window)[0]  # [W, 3]
        pred = torch.cat([disp, poses], dim=-1)  # [W, 66]
        pieces.append(pred if index == 0 else pred[half:])
    pred_norm = torch.cat(pieces, dim=0)
    if vertical_th:
        vertical = pred_norm[:, 1]
        pred_norm[:, 1] = torch.where(vertical.abs() < 5.0, torch.zeros_like(vertical), vertical)
    pred_denorm = models.normalizer.denormalize_poses(pred_norm)
    return RefSequence(pred_normalized=pred_norm.numpy(), pred_denormalized=pred_denorm.numpy(),
                       global_joints=global_joints_from_poses(pred_denorm).numpy(), starts=starts,
                       noise_draws=stream.count)
