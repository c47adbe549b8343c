"""Step2Motion's three networks in float32 NumPy (docs/authors-model.md §3), loaded from an `.s2m.npz` bundle.

- the insole conditioning (`model.pth`): eight MLPs embed the eight insole components, and every
  denoiser layer projects them to its cross-attention keys and values (once per window);
- the denoiser (`model_prior.pth`): pose tokens through L layers of self-attention, step
  embedding, insole control (cross-attention, head i to component i) and a feed-forward block,
  each a residual with a LayerNorm before it (once per diffusion step);
- the displacement predictor (`model_trans.pth`): one post-norm encoder layer over both IMUs.

The weights are prepared once at load (bottom of the file), so that the forward pass is matrix
products and a few in-place kernels (kernels.py): weights transposed to [in, out]; each
LayerNorm's gamma and beta folded into the linear after it, and its centring too (the linear's
column sums ride in its product: kernels.standardize_folded_); the attention scale and the
softmax base's log(e) folded into the queries' weights (kernels.fast_exp2); the step path (`timestep_emb`, then
every layer's `linear_tmp`) tabulated for all T steps. How a call is split over cores is
parallel/'s business: the denoiser below computes one share of a call, a block of token rows.

Shapes: B windows, W frames per window, N = 3W pose tokens (three body parts of W frames), d
hidden size, H self-attention heads of e = d / H, 8 cross-attention heads of dk = d / 8.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

from firmware_bridge.features import CONDITION_COMPONENTS, IMU_FEATURES

from . import blas, bundle, cores
from .allocator import keep_freed_memory
from .errors import S2MError
from .kernels import (
    EXP_UNIT,
    FOLDED_COLS,
    attend,
    default_threads,
    folded_weights,
    gelu,
    standardize,
    standardize_folded,
)
from .normalizer import Normalizer
from .parallel import Call, CallShape, Execution, Share, parallel_mode

F32 = np.float32
POSE_PARTS = ((0, 12, "left_leg"), (12, 24, "right_leg"), (24, 63, "body"))  # pose columns of each token part


# ---- prepared weights ------------------------------------------------------------------------
@dataclass(frozen=True)
class Linear:
    """x @ w + b."""

    w: np.ndarray  # [in, out] (or a stack of them)
    b: np.ndarray  # [out], broadcast

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x @ self.w + self.b


@dataclass(frozen=True)
class PosePart:
    """The linear between one body part's pose columns lo:hi and its W token rows."""

    lo: int
    hi: int
    linear: Linear  # in: [hi - lo, d], bias [W, d] (bias + positional encoding); out: [d, hi - lo]


@dataclass(frozen=True)
class SelfAttention:
    """A denoiser layer's self-attention, after its LayerNorm (norm1)."""

    heads: int
    qkv: np.ndarray  # [d + 2, 3d]: folded norm1 + in_proj (q, k, v columns); q scaled by EXP_UNIT / sqrt(e)
    out: np.ndarray  # [d, d] out_proj (its bias is in DenoiserLayer.step)


@dataclass(frozen=True)
class DenoiserLayer:
    self_attn: SelfAttention
    step: np.ndarray  # [T + 1, d]: linear_tmp(step embedding of t) + out_proj's bias, for every t
    control_q: np.ndarray  # [d + 2, d]: folded norm + the 8 heads' proj_q side by side, scaled as q
    control_out: np.ndarray  # [d, d] output_proj
    ffn_in: np.ndarray  # [d + 2, d_ff]: folded norm3 + linear1
    ffn_out: Linear  # linear2 [d_ff, d]


@dataclass(frozen=True)
class Denoiser:
    embed: Tuple[PosePart, ...]  # pose columns -> token rows, one per body part
    layers: Tuple[DenoiserLayer, ...]
    out: Tuple[PosePart, ...]  # token rows -> pose columns
    window: int  # W
    steps: int  # T
    width: int  # d


@dataclass(frozen=True)
class InsoleMLP:
    features: slice  # of the 50 insole features
    layers: Tuple[Linear, Linear, Linear]  # GELU after the first two


@dataclass(frozen=True)
class Conditioner:
    mlps: Tuple[InsoleMLP, ...]  # one per insole component, in the cross-attention heads' order
    positions: np.ndarray  # [>= W, d] temporal positional encoding
    keys: Tuple[Linear, ...]  # per denoiser layer: [8, d, dk] per component, bias [1, 8, 1, dk]
    values: Tuple[Linear, ...]


@dataclass(frozen=True)
class LayerNorm:
    gamma: np.ndarray
    beta: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return standardize(x) * self.gamma + self.beta


@dataclass(frozen=True)
class DisplacementNet:
    embed: Tuple[Linear, Linear]  # GELU between
    positions: np.ndarray  # [>= W, d]
    heads: int
    qkv: Linear  # [d, 3d], q columns scaled by EXP_UNIT / sqrt(e)
    attn_out: Linear
    norm1: LayerNorm
    ffn: Tuple[Linear, Linear]  # GELU between
    norm2: LayerNorm
    out: Linear  # [d, 3]


@dataclass
class Condition:
    """Everything about one batch of insole windows that does not change across diffusion steps."""

    embeddings: np.ndarray  # [B, 8, W, d]: the eight insole embeddings C_i
    keys: Tuple[np.ndarray, ...]  # per layer [B, 8, W, dk]
    values: Tuple[np.ndarray, ...]  # per layer [B, 8, W, dk]

    @property
    def batch(self) -> int:
        return self.embeddings.shape[0]


# ---- the denoiser: one share of a call -------------------------------------------------------
def heads(x: np.ndarray, parts: int, h: int) -> np.ndarray:
    """[b, n, parts h e] rows -> [parts, b, h, n, e] head-major views."""
    b, n, _ = x.shape
    return x.reshape(b, n, parts, h, -1).transpose(2, 0, 3, 1, 4)


def denoiser_layer(layer: DenoiserLayer, rows: np.ndarray, q: np.ndarray, k: np.ndarray, v: np.ndarray,
                   t: np.ndarray, control: Optional[Tuple[int, np.ndarray, np.ndarray]]) -> None:
    """One denoiser layer on a block of token rows [b, r, d], in place, from their queries
    q [b, H, r, e] and every row's keys and values (the LayerNorm before self-attention is in
    the projection that made them). control: (c, keys, values) for the first c windows."""
    b, r, d = rows.shape
    rows += (attend(q, k, v) @ layer.self_attn.out).reshape(b, r, d)  # self-attention
    rows += layer.step[t][:, None, :]  # step embedding (with out_proj's bias)
    if control is not None:  # insole control: cross-attention, head i to insole component i
        c, keys, values = control
        y = standardize_folded(rows[:c]).reshape(c * r, d + FOLDED_COLS)
        qc = heads((y @ layer.control_q).reshape(c, r, d), 1, bundle.CROSS_HEADS)[0]
        rows[:c] += (attend(qc, keys, values) @ layer.control_out).reshape(c, r, d)
    y = standardize_folded(rows).reshape(b * r, d + FOLDED_COLS)  # feed-forward
    rows += (gelu(y @ layer.ffn_in) @ layer.ffn_out.w).reshape(b, r, d)
    rows += layer.ffn_out.b


def last_layer_rows(N: int, keep_from: int) -> np.ndarray:
    """Token rows whose prediction is wanted: frames keep_from.. of each of the 3 parts."""
    W = N // 3
    return np.concatenate([np.arange(p * W + keep_from, (p + 1) * W) for p in range(3)])


def embed_rows(net: Denoiser, x: np.ndarray, rows: slice, h: np.ndarray) -> None:
    """Token rows `rows` of windows x [b, W, 63] into h [b, len(rows), d]."""
    W = net.window
    for p, part in enumerate(net.embed):
        lo, hi = max(rows.start, p * W), min(rows.stop, (p + 1) * W)
        if lo < hi:
            dst = h[:, lo - rows.start: hi - rows.start]
            np.matmul(x[:, lo - p * W: hi - p * W, part.lo: part.hi], part.linear.w, out=dst)
            dst += part.linear.b[lo - p * W: hi - p * W]


def output_rows(net: Denoiser, h: np.ndarray, rows: np.ndarray, out: np.ndarray) -> None:
    """The pose columns of token rows `rows` (sorted; contiguous within each part) of h [b, N, d]
    into their frames of out [b, W, 63]."""
    W = net.window
    for p, part in enumerate(net.out):
        mine = rows[(rows >= p * W) & (rows < (p + 1) * W)]
        if len(mine):
            r0, r1 = int(mine[0]), int(mine[-1]) + 1
            dst = out[:, r0 - p * W: r1 - p * W, part.lo: part.hi]
            np.matmul(h[:, r0:r1], part.linear.w, out=dst)
            dst += part.linear.b


def denoise_share(net: Denoiser, call: Call, share: Share, meet: Optional[Callable[[], None]]) -> None:
    """One share of a denoiser call (parallel/execution.py): token rows `share.row_slice` of
    windows `share.window_slice`, from inputs call.x to outputs call.out, through every layer.

    Shares by rows meet once per layer (`meet()`), when every row's keys and values are in
    call.kv. The last layer computes only the wanted rows (this share's part of them), but
    from every row's keys and values.
    """
    W, d, L = net.window, net.width, len(net.layers)
    N = 3 * W
    bs, rs = share.window_slice, share.row_slice(N)
    wanted = last_layer_rows(N, share.keep_from)
    last_rows = share.part_of(wanted)
    own = call.h[bs, rs]  # [b, n, d] view: this share's rows
    b, n, _ = own.shape
    embed_rows(net, call.x[bs], rs, own)
    t = call.t[bs]
    c = max(0, min(bs.stop, share.conditioned) - bs.start)  # own windows [0, c) are conditioned
    for l, layer in enumerate(net.layers):
        H = layer.self_attn.heads
        last = l == L - 1 and len(wanted) < N  # the last layer's queries: wanted rows only
        y = standardize_folded(own)  # [b, n, d + 2]
        qkv = y.reshape(b * n, d + FOLDED_COLS) @ (layer.self_attn.qkv[:, d:] if last else layer.self_attn.qkv)
        qkv = heads(qkv.reshape(b, n, -1), 2 if last else 3, H)  # [(q,) k, v] of [b, H, n, e]
        q, (k, v) = (None, qkv) if last else (qkv[0], qkv[1:])
        if share.by_rows:  # every share's keys and values in call.kv, then meet
            call.kv[l, :, bs, :, rs] = qkv[-2:]  # type: ignore[index]
            if last:
                call.y[bs, rs] = y  # type: ignore[index]
            meet()  # type: ignore[misc]
            k, v = call.kv[l, 0, bs], call.kv[l, 1, bs]  # type: ignore[index]
        control = None
        if c:
            start = bs.start
            control = (c, call.cond_keys[l][start: start + c], call.cond_values[l][start: start + c])
        if not last:
            denoiser_layer(layer, own, q, k, v, t, control)
            continue
        ys = (call.y[bs] if share.by_rows else y)[:, last_rows]  # type: ignore[index]  # a copy
        q = heads((ys.reshape(-1, d + FOLDED_COLS) @ layer.self_attn.qkv[:, :d]).reshape(b, -1, d), 1, H)[0]
        block = call.h[bs][:, last_rows]  # a copy: fancy index
        denoiser_layer(layer, block, q, k, v, t, control)
        call.h[bs, last_rows] = block
    output_rows(net, call.h[bs], last_rows, call.out[bs])


# ---- the other two networks: once per window -------------------------------------------------
def condition(net: Conditioner, c: np.ndarray) -> Condition:
    """Insole embeddings and every layer's cross-attention keys and values.  c [B, W, 50]"""
    B, W, _ = c.shape
    emb = np.empty((B, len(net.mlps), W, net.positions.shape[1]), F32)
    for i, mlp in enumerate(net.mlps):
        l0, l2, l4 = mlp.layers
        h = gelu(l0(c[:, :, mlp.features]))  # [B, W, n_i] -> [B, W, d]
        emb[:, i] = l4(gelu(l2(h))) + net.positions[:W]  # c_mask = 1 at inference
    # [B, 8, W, d] @ [8, d, dk] -> [B, 8, W, dk]
    return Condition(emb, tuple(k(emb) for k in net.keys), tuple(v(emb) for v in net.values))


def displacement(net: DisplacementNet, c: np.ndarray) -> np.ndarray:
    """Normalized root displacement [B, W, 3] of c [B, W, 50]: a post-norm encoder layer."""
    B, W, _ = c.shape
    e0, e2 = net.embed
    h = e2(gelu(e0(c[:, :, IMU_FEATURES]))) + net.positions[:W]  # [B, W, d]
    d = h.shape[-1]
    q, k, v = heads(net.qkv(h.reshape(B * W, d)).reshape(B, W, 3 * d), 3, net.heads)
    h = net.norm1(h + (attend(q, k, v) @ net.attn_out.w).reshape(B, W, d) + net.attn_out.b)
    f0, f2 = net.ffn
    h = net.norm2(h + gelu(f0(h)) @ f2.w + f2.b)
    return net.out(h).astype(F32)


class Model:
    """A loaded Step2Motion model. Thread-compatible: calls may run concurrently on one Model."""

    def __init__(self, manifest: Dict[str, Any], arrays: Dict[str, Dict[str, np.ndarray]],
                 threads: Optional[int] = None, path: Optional[Path] = None, parallel: Optional[str] = None,
                 adaptive: Optional[bool] = None) -> None:
        self.manifest = manifest
        self.config: Dict[str, Any] = manifest["config"]
        self.normalizer = Normalizer.from_manifest(manifest["normalizer"])
        self.path = path
        self._counts = {net: int(sum(v.size for v in a.values())) for net, a in arrays.items()}
        chosen = threads is not None or bool(os.environ.get("S2M_THREADS"))
        self.threads = max(1, threads if threads is not None else default_threads())
        keep_freed_memory()  # the step's temporaries are reused, not page-faulted in again
        self.denoiser = prepare_denoiser(arrays["model_prior"], arrays["model"], self.config)
        self.conditioner = prepare_conditioner(arrays["model"], self.config)
        self.displacer = prepare_displacement(arrays["model_trans"], self.config)
        # Each call is split over `threads` cores (parallel/), BLAS single-threaded inside each
        # share (blas.py); worker processes fork now that the prepared weights exist, so they
        # inherit them. A BLAS whose threads cannot be controlled and that may run several would
        # oversubscribe the cores: one core then, unless `parallel` was asked for.
        mode = parallel_mode(parallel)  # an unknown mode is refused whatever the BLAS
        shared = self.threads > 1 and (parallel is not None or blas.oversubscription_safe())
        self.parallel = mode if shared else "none"
        net = self.denoiser
        self._shape = CallShape(layers=len(net.layers), window=net.window, tokens=3 * net.window, width=net.width,
                                heads=net.layers[0].self_attn.heads, cross_heads=bundle.CROSS_HEADS)
        # Calls that do not name their cores run on all of them or on one, whichever is faster at
        # the time (parallel/execution.py's CoreChooser): by default when nobody chose the cores.
        env = os.environ.get("S2M_ADAPTIVE")
        self.adaptive = adaptive if adaptive is not None else (env == "1" if env in ("0", "1") else not chosen)
        self.execution = Execution(_DenoiseWork(net), self._shape, self.threads, self.parallel, self.adaptive)
        # Nobody chose the cores: one or all, whichever runs a live step faster here (cores.py).
        self.cores_choice: Optional[Dict[str, Any]] = None
        if not chosen and self.execution.cores > 1:
            self.cores_choice = self._choose_cores()

    def _choose_cores(self) -> Dict[str, Any]:
        net, n = self.denoiser, self.execution.cores
        W = net.window
        rng = np.random.default_rng(0)
        cond = self.condition(rng.standard_normal((1, W, 50)).astype(F32))
        x = rng.standard_normal((2, W, 63)).astype(F32)

        def live_step(cores_used: int) -> None:  # the guided sampler's call for a live window
            self.denoise(x, max(1, net.steps // 2), cond, uncond_rows=1, keep_from=W // 2, threads=cores_used)

        key = cores.machine_key(n, f"W{W} d{net.width} layers{len(net.layers)} {self.parallel}")
        choice = cores.choose(key, live_step, n)
        if choice["threads"] == 1:
            for pool in (self.execution.workers, self.execution.crew):
                if pool is not None:
                    pool.close()
            self.threads, self.parallel = 1, "none"
            self.execution = Execution(_DenoiseWork(net), self._shape, 1, "none")
        return choice

    @property
    def call_windows(self) -> int:
        """Windows per denoiser call that use every core best (a sequence's default chunk)."""
        return self.execution.call_windows

    @property
    def window(self) -> int:
        return int(self.config["input_T"])

    @property
    def diffusion_steps(self) -> int:
        return int(self.config["diffusion_T"])

    @property
    def default_steps(self) -> int:
        """The sampler steps the bundle recommends (its manifest's `defaults`, else bundle.fallback_steps)."""
        return bundle.recommended_sampling(self.manifest)[0]

    @property
    def default_sampler(self) -> str:
        return bundle.recommended_sampling(self.manifest)[1]

    def parameter_counts(self) -> Dict[str, int]:
        return dict(self._counts)

    def condition(self, c_norm: np.ndarray) -> Condition:
        """Insole embeddings and cross-attention keys/values.  c_norm [B, W, 50] normalized."""
        with blas.single_threaded():  # a pool of BLAS threads collapses on a busy board
            return condition(self.conditioner, self._check_insole(c_norm))

    def displacement(self, c_norm: np.ndarray) -> np.ndarray:
        """Normalized root displacement [B, W, 3] from c_norm [B, W, 50]."""
        with blas.single_threaded():
            return displacement(self.displacer, self._check_insole(c_norm))

    def denoise(self, x_t: np.ndarray, t: int | np.ndarray, cond: Optional[Condition],
                uncond_rows: int = 0, keep_from: int = 0, threads: Optional[int] = None) -> np.ndarray:
        """Predicted x0 [B, W, 63] from x_t [B, W, 63] at integer step(s) t in 1..T.

        cond=None runs the unconditioned network (no cross-attention at all). With
        `uncond_rows` = U > 0, the last U rows of x_t run unconditioned and the first B - U with
        `cond` (of batch B - U): the guided sampler's two passes as one batched call.
        `keep_from` = f > 0: only frames f.. of the prediction are wanted (the sampler overwrites
        the inpainted ones before they are used); every frame still feeds the attention, but
        the last layer and the output heads skip the other frames' rows, which come back 0.
        `threads` = 1 runs the whole call in the calling thread (the caller parallelises).
        """
        x = np.asarray(x_t, F32)
        W, T = self.denoiser.window, self.denoiser.steps
        if x.ndim != 3 or x.shape[1:] != (W, 63):
            raise S2MError(f"denoise: x_t has shape {x.shape}, [B, {W}, 63] expected")
        B = len(x)
        tt = np.broadcast_to(np.asarray(t, np.int64), (B,))
        if tt.min() < 1 or tt.max() > T:
            raise S2MError(f"denoise: t must be in 1..{T}, got {t}")
        n_cond = 0 if cond is None else B - uncond_rows
        if not 0 <= keep_from < W:
            raise S2MError(f"denoise: keep_from {keep_from} must be in 0..{W - 1}")
        if cond is not None and cond.batch != n_cond:
            raise S2MError(f"denoise: condition has batch {cond.batch}, x_t rows to condition {n_cond}")
        keys, values = (cond.keys, cond.values) if cond is not None else ((), ())
        # BLAS one thread per call throughout, the small products too (embeddings, output heads):
        # OpenBLAS hands those to its pool, whose thread then spins on the other core for its
        # timeout, taking it from the share running there (its spinning was 2-5 % of a one-process
        # step profile's samples).
        with blas.single_threaded():
            return self.execution.call(x, tt, keys, values, n_cond, keep_from, threads)

    def _check_insole(self, c_norm: np.ndarray) -> np.ndarray:
        c = np.asarray(c_norm, F32)
        W = self.window
        if c.ndim != 3 or c.shape[1:] != (W, 50):
            raise S2MError(f"insole window has shape {c.shape}, [B, {W}, 50] expected")
        return c


@dataclass(frozen=True)
class _DenoiseWork:
    """denoise_share bound to a model's denoiser: what parallel/ runs for each share."""

    net: Denoiser

    def __call__(self, call: Call, share: Share, meet: Optional[Callable[[], None]]) -> None:
        denoise_share(self.net, call, share, meet)


def load_model(path: str | Path, threads: Optional[int] = None, parallel: Optional[str] = None,
               adaptive: Optional[bool] = None) -> Model:
    """Load an `.s2m.npz` bundle written by s2m-convert (validated: format, version, shapes).

    threads: cores each step uses (default: $S2M_THREADS, else one or all this process may use,
    whichever runs a live step faster: measured once, cached, see cores.py).
    parallel: "processes" (default where os.fork exists) or "threads" (see parallel/); always honoured,
    also with a BLAS whose threads cannot be controlled (blas.py).
    adaptive: each call on all of `threads` cores or on one, whichever the latest calls of its kind
    ran faster with (parallel/execution.py's CoreChooser); default $S2M_ADAPTIVE (1 or 0), else on
    when nobody chose `threads`.
    """
    manifest, arrays = bundle.read(path)
    return Model(manifest, arrays, threads=threads, path=Path(path), parallel=parallel, adaptive=adaptive)


# ---- preparation: the checkpoints' tensors, by their names, into the forms above -------------
Params = Dict[str, np.ndarray]


def _lin(p: Params, name: str) -> Linear:
    """An authors' Linear as [in, out] weights; zero bias where it has none."""
    w = p[f"{name}.weight"]
    b = p.get(f"{name}.bias", np.zeros(w.shape[0], F32))
    return Linear(np.ascontiguousarray(w.T), b.astype(F32))


def _fold_norm(p: Params, norm: str, w_t: np.ndarray, b: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Linear(LayerNorm(x)) = Linear'(standardize(x)): gamma scales W's input rows, beta moves into b."""
    g, beta = p[f"{norm}.weight"], p[f"{norm}.bias"]
    return np.ascontiguousarray(g[:, None] * w_t, F32), (b + beta @ w_t).astype(F32)


def _in_proj(p: Params, prefix: str, heads: int, norm: Optional[str] = None) -> Tuple[np.ndarray, np.ndarray]:
    """torch MultiheadAttention's packed in_proj as [d, 3d] (q, k, v columns), after the LayerNorm
    `norm` folded in, with softmax's 1 / sqrt(e) and the base's EXP_UNIT (kernels.fast_exp2) in q's columns."""
    w = np.ascontiguousarray(p[f"{prefix}.in_proj_weight"].T)
    b = p[f"{prefix}.in_proj_bias"].copy()
    if norm is not None:
        w, b = _fold_norm(p, norm, w, b)
    d = w.shape[0]
    scale = F32(EXP_UNIT / np.sqrt(d // heads))
    w[:, :d] *= scale
    b[:d] *= scale
    return w, b


def prepare_denoiser(p: Params, cond: Params, cfg: Dict[str, Any]) -> Denoiser:
    d, L, W, T, H = cfg["hidden_dim"], cfg["num_layers"], cfg["input_T"], cfg["diffusion_T"], cfg["transformer_n_heads"]
    pe = p["temporal_pe.positional_encoding"]
    embed = []
    for lo, hi, name in POSE_PARTS:
        lin = _lin(p, f"{name}_emb")
        embed.append(PosePart(lo, hi, Linear(lin.w, (lin.b + pe[:W]).astype(F32))))  # bias and positions together
    # the step embedding of every t in 0..T: timestep_emb.2(GELU(timestep_emb.0(pe[t])))
    t_emb = _lin(p, "timestep_emb.2")(gelu(np.ascontiguousarray(_lin(p, "timestep_emb.0")(pe[: T + 1]), F32)))
    layers = []
    dk = d // bundle.CROSS_HEADS
    for l in range(L):
        pre, ca = f"decoder_layers.{l}", f"decoder_layers.{l}.cross_attn"
        qkv_w, qkv_b = _in_proj(p, f"{pre}.self_attn", H, norm=f"{pre}.norm1")
        attn_out = _lin(p, f"{pre}.self_attn.out_proj")
        # proj_q [8, d, dk] -> one [d, 8 dk] matrix; columns of head i are i*dk..(i+1)*dk
        q_w = np.ascontiguousarray(cond[f"{ca}.proj_q"].transpose(1, 0, 2).reshape(d, d))
        q_w, q_b = _fold_norm(cond, f"{pre}.norm", q_w, cond[f"{ca}.bias_q"].reshape(d))
        q_w *= F32(EXP_UNIT / np.sqrt(dk))  # the softmax's base, as in _in_proj
        q_b *= F32(EXP_UNIT / np.sqrt(dk))
        linear1 = _lin(p, f"{pre}.linear1")
        layers.append(DenoiserLayer(
            self_attn=SelfAttention(H, folded_weights(qkv_w, qkv_b), attn_out.w),
            step=(_lin(p, f"{pre}.linear_tmp")(t_emb) + attn_out.b).astype(F32),  # [T + 1, d]
            control_q=folded_weights(q_w, q_b),
            control_out=np.ascontiguousarray(cond[f"{ca}.output_proj.weight"].T),
            ffn_in=folded_weights(*_fold_norm(p, f"{pre}.norm3", linear1.w, linear1.b)),
            ffn_out=_lin(p, f"{pre}.linear2"),
        ))
    out = tuple(PosePart(lo, hi, _lin(p, f"out_proj_{name}")) for lo, hi, name in POSE_PARTS)
    return Denoiser(tuple(embed), tuple(layers), out, W, T, d)


def prepare_conditioner(p: Params, cfg: Dict[str, Any]) -> Conditioner:
    mlps = tuple(InsoleMLP(sl, tuple(_lin(p, f"condition_emb_{name}.{i}") for i in (0, 2, 4)))  # type: ignore[arg-type]
                 for name, sl in CONDITION_COMPONENTS)
    ca = [f"decoder_layers.{l}.cross_attn" for l in range(cfg["num_layers"])]
    return Conditioner(mlps, p["temporal_pe.positional_encoding"],
                       tuple(Linear(p[f"{a}.proj_k"], p[f"{a}.bias_k"]) for a in ca),
                       tuple(Linear(p[f"{a}.proj_v"], p[f"{a}.bias_v"]) for a in ca))


def prepare_displacement(p: Params, cfg: Dict[str, Any]) -> DisplacementNet:
    pre, H = "encoder.layers.0", cfg["transformer_n_heads"]
    return DisplacementNet(
        embed=(_lin(p, "input_emb.0"), _lin(p, "input_emb.2")), positions=p["temporal_pe.positional_encoding"],
        heads=H, qkv=Linear(*_in_proj(p, f"{pre}.self_attn", H)), attn_out=_lin(p, f"{pre}.self_attn.out_proj"),
        norm1=LayerNorm(p[f"{pre}.norm1.weight"], p[f"{pre}.norm1.bias"]),
        ffn=(_lin(p, f"{pre}.linear1"), _lin(p, f"{pre}.linear2")),
        norm2=LayerNorm(p[f"{pre}.norm2.weight"], p[f"{pre}.norm2.bias"]), out=_lin(p, "linear"),
    )
