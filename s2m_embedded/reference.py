"""Step2Motion in plain NumPy: the executable specification the fast runtime is tested against.

A few pure functions over a bundle's arrays (`bundle.read`), under the authors' checkpoint names:
`arrays["model_prior"]` the pose prior (the transformer denoiser), `arrays["model"]` the insole
conditioning, `arrays["model_trans"]` the displacement predictor. Nothing is folded, transposed
ahead or cached: every function reads the weights as the checkpoint stores them (Linear weights
[out, in]) and computes every row; softmax is natural-base, LayerNorm the plain two-pass one,
GELU the exact erf form. One thread, float32 like the runtime. Slow by design (a few tenths of a
second per denoising step at the authors' size): it is for reading and for tests, not for use.

Shapes: B windows, W frames per window, N = 3W pose tokens (left leg, right leg, body, W each),
d hidden size, H self-attention heads (`transformer_n_heads`), e = d / H, 8 cross-attention
heads (one per insole component), dk = d / 8, T diffusion steps, S sampling steps.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np

from .errors import S2MError
from .noise import SeededNoise

F32 = np.float32
Arrays = Dict[str, Dict[str, np.ndarray]]  # network -> {authors' key: array}, as bundle.read gives
LN_EPS = 1e-5  # torch.nn.LayerNorm's default, used by every norm of the three networks
CROSS_HEADS = 8
# The network's eight insole components: (checkpoint name, first feature, end feature) of the
# 50 features (25 per foot: 16 pressure cells, 3 acceleration, 3 angular rate, force, 2 CoP).
INSOLE_COMPONENTS = (
    ("lpressure_toes", 8, 16), ("lpressure_heel", 0, 8), ("limu", 16, 22), ("lothers", 22, 25),
    ("rpressure_toes", 33, 41), ("rpressure_heel", 25, 33), ("rimu", 41, 47), ("rothers", 47, 50),
)
IMU_FEATURES = [*range(16, 22), *range(41, 47)]  # both IMUs: the displacement predictor's input
# The 63 pose features (21 root-relative joints) as the denoiser's three token groups.
POSE_PARTS = (("left_leg", 0, 12), ("right_leg", 12, 24), ("body", 24, 63))
BETA_START, BETA_END = 1e-4, 0.02
VERTICAL_TH = 5.0  # normalized |d_y| below this is set to 0 with vertical_th (the authors' option)

_erf = np.vectorize(math.erf, otypes=[np.float64])


# ---- building blocks ---------------------------------------------------------------------
def gelu(x: np.ndarray) -> np.ndarray:  # [...] -> [...]
    """Exact GELU: x Phi(x) = x (1 + erf(x / sqrt 2)) / 2, erf in float64."""
    x64 = x.astype(np.float64)
    return (0.5 * x64 * (1.0 + _erf(x64 / math.sqrt(2.0)))).astype(F32)


def softmax(x: np.ndarray) -> np.ndarray:  # [..., n] -> [..., n]
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def layer_norm(x: np.ndarray, p: Dict[str, np.ndarray], name: str) -> np.ndarray:  # [..., d] -> [..., d]
    mean = x.mean(axis=-1, keepdims=True)
    var = ((x - mean) ** 2).mean(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + F32(LN_EPS)) * p[f"{name}.weight"] + p[f"{name}.bias"]


def linear(x: np.ndarray, p: Dict[str, np.ndarray], name: str) -> np.ndarray:  # [..., in] -> [..., out]
    """torch.nn.Linear: weight [out, in], bias [out] (where the checkpoint has one)."""
    y = x @ p[f"{name}.weight"].T
    bias = p.get(f"{name}.bias")
    return y if bias is None else y + bias


def attention(q: np.ndarray, k: np.ndarray, v: np.ndarray) -> np.ndarray:
    """softmax(q k^T / sqrt(e)) v.  [..., n_q, e], [..., n_k, e], [..., n_k, e] -> [..., n_q, e]"""
    return softmax(q @ k.swapaxes(-1, -2) / F32(math.sqrt(q.shape[-1]))) @ v


def self_attention(x: np.ndarray, p: Dict[str, np.ndarray], name: str, heads: int) -> np.ndarray:
    """torch.nn.MultiheadAttention with its packed q, k, v projection.  [B, n, d] -> [B, n, d]"""
    B, n, d = x.shape
    qkv = x @ p[f"{name}.in_proj_weight"].T + p[f"{name}.in_proj_bias"]  # [B, n, 3d]: q, k, v
    q, k, v = (a.reshape(B, n, heads, d // heads).transpose(0, 2, 1, 3) for a in np.split(qkv, 3, axis=-1))
    out = attention(q, k, v).transpose(0, 2, 1, 3).reshape(B, n, d)  # [B, H, n, e] -> heads side by side
    return linear(out, p, f"{name}.out_proj")


# ---- the insole conditioning (arrays["model"]) ------------------------------------------
def condition(arrays: Arrays, c_norm: np.ndarray) -> np.ndarray:  # [B, W, 50] -> [B, 8, W, d]
    """The eight insole embeddings C_i = MLP_i(component_i) + pe (the mask is 1 at inference)."""
    p = arrays["model"]
    W = c_norm.shape[1]
    pe = p["temporal_pe.positional_encoding"][:W]  # [W, d]
    embeddings = []
    for name, lo, hi in INSOLE_COMPONENTS:
        h = gelu(linear(c_norm[..., lo:hi], p, f"condition_emb_{name}.0"))  # [B, W, d]
        h = gelu(linear(h, p, f"condition_emb_{name}.2"))
        embeddings.append(linear(h, p, f"condition_emb_{name}.4") + pe)
    return np.stack(embeddings, axis=1)


def insole_control(arrays: Arrays, layer: int, h: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Cross-attention of the pose tokens to the insoles: head i sees component i only.
    [B, N, d], [B, 8, W, d] -> [B, N, d]"""
    p = arrays["model"]
    pre = f"decoder_layers.{layer}.cross_attn"
    y = layer_norm(h, p, f"decoder_layers.{layer}.norm")
    heads = []
    for i in range(CROSS_HEADS):
        q = y @ p[f"{pre}.proj_q"][i] + p[f"{pre}.bias_q"][0, i]  # [B, N, d] @ [d, dk] + [1, dk] -> [B, N, dk]
        k = C[:, i] @ p[f"{pre}.proj_k"][i] + p[f"{pre}.bias_k"][0, i]  # [B, W, dk]
        v = C[:, i] @ p[f"{pre}.proj_v"][i] + p[f"{pre}.bias_v"][0, i]  # [B, W, dk]
        heads.append(attention(q, k, v))  # [B, N, dk]
    return np.concatenate(heads, axis=-1) @ p[f"{pre}.output_proj.weight"].T  # no bias


# ---- the pose prior (arrays["model_prior"]) ---------------------------------------------
def denoise(arrays: Arrays, config: Dict[str, Any], x_t: np.ndarray, t: Union[int, np.ndarray],
            C: Optional[np.ndarray]) -> np.ndarray:
    """Predicted x0 from x_t at integer step t (one per window, or one for all); C None runs the
    network without conditioning (the cross-attention skipped, not zeroed).
    [B, W, 63], int or [B], [B, 8, W, d] or None -> [B, W, 63]"""
    p = arrays["model_prior"]
    B, W, _ = x_t.shape
    pe = p["temporal_pe.positional_encoding"]  # [max(W, T + 1), d]
    h = np.concatenate([linear(x_t[..., lo:hi], p, f"{name}_emb") + pe[:W] for name, lo, hi in POSE_PARTS],
                       axis=1)  # [B, N, d]
    t = np.broadcast_to(np.asarray(t, np.int64), (B,))
    t_emb = linear(gelu(linear(pe[t], p, "timestep_emb.0")), p, "timestep_emb.2")[:, None]  # [B, 1, d]
    for l in range(config["num_layers"]):
        pre = f"decoder_layers.{l}"
        h = h + self_attention(layer_norm(h, p, f"{pre}.norm1"), p, f"{pre}.self_attn", config["transformer_n_heads"])
        h = h + linear(t_emb, p, f"{pre}.linear_tmp")
        if C is not None:
            h = h + insole_control(arrays, l, h, C)
        h = h + linear(gelu(linear(layer_norm(h, p, f"{pre}.norm3"), p, f"{pre}.linear1")), p, f"{pre}.linear2")
    parts = np.split(h, 3, axis=1)  # [B, W, d] each: left leg, right leg, body tokens
    return np.concatenate([linear(part, p, f"out_proj_{name}") for part, (name, _, _) in zip(parts, POSE_PARTS)],
                          axis=-1)


def guided_x0(arrays: Arrays, config: Dict[str, Any], x_t: np.ndarray, t: int, C: np.ndarray,
              w: float) -> np.ndarray:
    """Guidance weight w: below 1, uncond + w (cond - uncond); from 1 on, the conditioned pass alone.
    [B, W, 63] -> [B, W, 63]"""
    cond = denoise(arrays, config, x_t, t, C)
    if w >= 1.0:
        return cond
    uncond = denoise(arrays, config, x_t, t, None)
    return uncond + F32(w) * (cond - uncond)


# ---- the displacement predictor (arrays["model_trans"]) ---------------------------------
def displacement(arrays: Arrays, config: Dict[str, Any], c_norm: np.ndarray) -> np.ndarray:
    """Normalized root displacement from both IMUs: one post-norm encoder layer (always one).
    [B, W, 50] -> [B, W, 3]"""
    p = arrays["model_trans"]
    pre = "encoder.layers.0"
    W = c_norm.shape[1]
    h = linear(gelu(linear(c_norm[..., IMU_FEATURES], p, "input_emb.0")), p, "input_emb.2")  # [B, W, d]
    h = h + p["temporal_pe.positional_encoding"][:W]
    h = layer_norm(h + self_attention(h, p, f"{pre}.self_attn", config["transformer_n_heads"]), p, f"{pre}.norm1")
    h = layer_norm(h + linear(gelu(linear(h, p, f"{pre}.linear1")), p, f"{pre}.linear2"), p, f"{pre}.norm2")
    return linear(h, p, "linear")


# ---- the samplers ------------------------------------------------------------------------
def sampling_timesteps(T: int, steps: int) -> np.ndarray:  # -> [S]
    """The network's t at each sampling step: T first, 1 last, evenly spaced (rounded half up)."""
    if not 1 <= steps <= T:
        raise S2MError(f"steps must be in 1..{T}, got {steps}")
    if steps == 1:
        return np.array([T])
    i = np.arange(steps)
    return T - np.floor(i * (T - 1) / (steps - 1) + 0.5).astype(np.int64)


def alpha_bar(T: int) -> np.ndarray:  # -> [T + 1]
    """abar_t = prod_{s <= t} (1 - beta_s), abar_0 = 1; betas and result float32 like the authors'."""
    betas = np.linspace(BETA_START, BETA_END, T).astype(F32)
    return np.concatenate([[1.0], np.cumprod((F32(1.0) - betas).astype(np.float64))]).astype(F32)


def ddpm_coefficients(T: int, timesteps: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(c1, c2, sigma) [S] of x_next = c1 x0 + c2 x + sigma z at each visited step, float32.

    The full chain uses the authors' betas; a respaced one the betas 1 - abar_t / abar_next that
    keep abar at the visited steps.
    """
    abar = alpha_bar(T)
    a_t = abar[timesteps]
    a_next = np.concatenate([abar[timesteps[1:]], [F32(1.0)]]).astype(F32)
    if len(timesteps) == T:
        beta = np.linspace(BETA_START, BETA_END, T).astype(F32)[timesteps - 1]
    else:
        beta = (F32(1.0) - a_t / a_next).astype(F32)
    c1 = beta * np.sqrt(a_next) / (F32(1.0) - a_t)
    c2 = np.sqrt(F32(1.0) - beta) * (F32(1.0) - a_next) / (F32(1.0) - a_t)
    sigma = np.sqrt(beta * (F32(1.0) - a_next) / (F32(1.0) - a_t))
    return c1.astype(F32), c2.astype(F32), sigma.astype(F32)


def sample_step(sampler: str, T: int, timesteps: np.ndarray, k: int, x0: np.ndarray, x: np.ndarray,
                z: np.ndarray) -> np.ndarray:
    """x at the next (lower) level from step k's prediction.  [B, W, 63] -> [B, W, 63]

    ddpm: ancestral, z ~ N(0, I) drawn at every step (sigma is 0 at t = 1). ddim: deterministic
    (eta 0), z ignored.
    """
    if sampler == "ddpm":
        c1, c2, sigma = (c[k] for c in ddpm_coefficients(T, timesteps))
        return c1 * x0 + c2 * x + sigma * z
    if sampler == "ddim":
        abar = alpha_bar(T)
        a_t = abar[timesteps[k]]
        a_next = abar[timesteps[k + 1]] if k + 1 < len(timesteps) else F32(1.0)
        eps = (x - np.sqrt(a_t) * x0) / np.sqrt(F32(1.0) - a_t)
        return np.sqrt(a_next) * x0 + np.sqrt(F32(1.0) - a_next) * eps
    raise S2MError(f"unknown sampler {sampler!r}; choose ddpm or ddim")


# ---- whole sequences ---------------------------------------------------------------------
def plan_windows(F: int, W: int, hop: Optional[int] = None) -> List[Tuple[int, int]]:
    """(first frame, inpainted frames) of each window covering F frames.

    Each window starts `hop` frames (default W/2, 1..W/2) after the one before and is inpainted on
    its first W - hop frames; the first is not inpainted. When a whole hop no longer fits, the last
    window is [F - W, F), inpainted on its whole overlap with the previous one.
    """
    hop = W // 2 if hop is None else hop
    if not 1 <= hop <= W // 2:
        raise S2MError(f"hop {hop} must be in 1..{W // 2}")
    if F < W:
        raise S2MError(f"insole sequence has {F} frames; the model needs at least one window of {W}")
    plans, end = [(0, 0)], W
    while end < F:
        if end + hop <= F:
            plans.append((end + hop - W, W - hop))
            end += hop
        else:
            plans.append((F - W, W - (F - end)))
            end = F
    return plans


Noise = Union[Callable[[int, int], np.ndarray], np.ndarray]


def reconstruct_reference(manifest: Dict[str, Any], arrays: Arrays, insole_raw: np.ndarray, *,
                          steps: Optional[int] = None, sampler: str = "ddpm", w: float = 1.0, seed: int = 0,
                          noise: Optional[Noise] = None, vertical_th: bool = False,
                          hop: Optional[int] = None) -> Dict[str, np.ndarray]:
    """A whole sequence, window after window: insole_raw [F, 50] dataset units -> exactly F poses.

    `manifest, arrays = bundle.read(path)`. Noise: `noise(window, k)` -> [W, 63] (k = 0 is the
    window's x_T, k = 1..S its steps' draws), or recorded draws [n, W, 63] in that order, window
    after window; by default `SeededNoise(seed)`, the runtime's. At every level, a window's
    first `overlap` frames are overwritten by the previous window's last `overlap` frames at
    that same level (after its own inpainting); a window contributes its frames overlap..W.
    Returns poses_normalized [F, 66] (displacement, joints), poses [F, 66] (metres), root
    [F, 3] (cumulative displacement from the origin) and global_joints [F, 22, 3] (joint 0 the root).
    """
    config = manifest["config"]
    norm = {k: np.asarray(v, F32) for k, v in manifest["normalizer"].items() if k != "id"}
    W, T = config["input_T"], config["diffusion_T"]
    timesteps = sampling_timesteps(T, steps or T)
    S = len(timesteps)
    if noise is None:
        noise = SeededNoise(seed, (W, 63))
    if isinstance(noise, np.ndarray):
        draws = noise

        def noise(window: int, k: int) -> np.ndarray:  # S + 1 draws per window, window after window
            return draws[window * (S + 1) + k]
    raw = np.asarray(insole_raw, F32)
    c_norm = ((raw - norm["insoles_mean"]) / norm["insoles_std"]).astype(F32)  # [F, 50]
    previous = np.empty((S, W, 63), F32)  # the previous window's x at each level, after inpainting
    out = []
    for i, (start, overlap) in enumerate(plan_windows(len(raw), W, hop)):
        c = c_norm[None, start: start + W]  # [1, W, 50]
        C = condition(arrays, c)  # once per window: it does not depend on t or x_t
        x = np.asarray(noise(i, 0), F32)[None].copy()  # x_T [1, W, 63]
        levels = np.empty((S, W, 63), F32)
        for k, t in enumerate(timesteps):
            if overlap:
                x[0, :overlap] = previous[k, W - overlap:]
            levels[k] = x[0]
            x0 = guided_x0(arrays, config, x, int(t), C, w)
            z = np.asarray(noise(i, k + 1), F32)[None]
            x = sample_step(sampler, T, timesteps, k, x0, x, z).astype(F32)
        previous = levels
        d = displacement(arrays, config, c)  # [1, W, 3]
        out.append(np.concatenate([d[0, overlap:], x[0, overlap:]], axis=-1))  # [W - overlap, 66]
    poses_normalized = np.concatenate(out).astype(F32)  # [F, 66]
    if vertical_th:
        poses_normalized[np.abs(poses_normalized[:, 1]) < VERTICAL_TH, 1] = 0.0
    poses = (poses_normalized * norm["poses_std"] + norm["poses_mean"]).astype(F32)
    root = np.cumsum(poses[:, :3].astype(np.float64), axis=0).astype(F32)  # [F, 3]
    relative = poses[:, 3:].reshape(-1, 21, 3)
    global_joints = np.concatenate([root[:, None], root[:, None] + relative], axis=1)  # [F, 22, 3]
    return {"poses_normalized": poses_normalized, "poses": poses, "root": root, "global_joints": global_joints}
