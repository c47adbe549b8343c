"""Step2Motion's three networks in float32 NumPy (docs/authors-model.md §3), loaded from an `.s2m.npz` bundle.

Parameters are kept under the authors' checkpoint names (`model_prior/decoder_layers.0.linear1.weight`
...). At load time each network is *prepared* once: weights transposed to [in, out], LayerNorm
gammas and betas folded into the linear layer that follows the norm (and the norm's centring:
the linear's column sums ride in its product, kernels.standardize_folded_), the attention scale
and log2(e) folded into the query projection (softmax in base 2), the timestep path
(`timestep_emb` then every layer's `linear_tmp`) tabulated for all T steps. The forward pass
below then only does matrix products and a few in-place elementwise kernels (kernels.py).

Shapes: B windows, W frames per window, N = 3W pose tokens, d hidden size, H self-attention
heads, 8 cross-attention heads (one per insole component), dk = d / 8.
"""
from __future__ import annotations

import os
import threading
import warnings
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from firmware_bridge.features import CONDITION_COMPONENTS, IMU_FEATURES

from . import blas, bundle
from .allocator import keep_freed_memory
from .crew import Crew, Rendezvous
from .errors import S2MError
from .kernels import (
    FOLDED_COLS,
    LOG2E,
    default_threads,
    dot_bound,
    gelu_,
    softmax2_rows_,
    standardize_,
    standardize_folded_,
)
from .normalizer import Normalizer
from .workers import Arena, WorkerProcesses

F32 = np.float32
POSE_PARTS = ((0, 12, "left_leg"), (12, 24, "right_leg"), (24, 63, "body"))
# Windows per core in one call shared with worker processes: three give each process's matrix
# products 900 rows at the authors' size and a sequence a third fewer calls (60 s offline at 50
# steps, eight interleaved rounds: 9.18-10.28 s against 9.32-11.53 s with two; with the older,
# slower elementwise kernels two had been best). Larger calls run in groups.
WINDOWS_PER_CORE = 3
PARALLEL_MODES = ("processes", "threads")


def _parallel_mode(requested: Optional[str]) -> str:
    """How a step uses several cores: `requested`, else $S2M_PARALLEL, else processes where
    the OS can fork (Linux, macOS), threads elsewhere."""
    mode = requested or os.environ.get("S2M_PARALLEL") or ("processes" if hasattr(os, "fork") else "threads")
    if mode not in PARALLEL_MODES:
        raise S2MError(f"parallel mode {mode!r} unknown; use one of {', '.join(PARALLEL_MODES)}")
    if mode == "processes" and not hasattr(os, "fork"):
        raise S2MError("parallel mode 'processes' needs os.fork (Linux, macOS); use 'threads'")
    return mode


@dataclass
class Condition:
    """Everything about one batch of insole windows that does not change across diffusion steps."""

    embeddings: np.ndarray  # [B, 8, W, d]: the eight insole embeddings C_i
    keys: Tuple[np.ndarray, ...]  # per layer [B, 8, W, dk]
    values: Tuple[np.ndarray, ...]  # per layer [B, 8, W, dk]

    @property
    def batch(self) -> int:
        return self.embeddings.shape[0]

    def take(self, rows: np.ndarray) -> Condition:
        """The condition of a subset (or repetition) of the windows."""
        return Condition(self.embeddings[rows], tuple(k[rows] for k in self.keys),
                         tuple(v[rows] for v in self.values))


def _lin(p: Dict[str, np.ndarray], name: str) -> Tuple[np.ndarray, np.ndarray]:
    """(W^T [in, out], b [out]) of an authors' Linear; zero bias where it has none."""
    w = p[f"{name}.weight"]
    b = p.get(f"{name}.bias", np.zeros(w.shape[0], F32))
    return np.ascontiguousarray(w.T), b.astype(F32)


def _fold_norm(p: Dict[str, np.ndarray], norm: str, w_t: np.ndarray, b: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Linear(LayerNorm(x)) = Linear'(standardize(x)): gamma scales W's input rows, beta moves into b."""
    g, beta = p[f"{norm}.weight"], p[f"{norm}.bias"]
    return np.ascontiguousarray(g[:, None] * w_t, F32), (b + beta @ w_t).astype(F32)


_workspace = threading.local()


def _scratch(shape: Tuple[int, ...], tag: str, ones_column: bool = False) -> np.ndarray:
    """A per-thread float32 buffer reused across steps: fresh large arrays cost page faults.

    ones_column: its last column is 1 (set once, never written by the callers): a matrix
    product of it with weights that carry the bias as their last row adds the bias for free.
    """
    bufs = _workspace.__dict__.setdefault("bufs", {})
    buf = bufs.get((tag, shape))
    if buf is None:
        buf = bufs[(tag, shape)] = np.empty(shape, F32)
        if ones_column:
            buf[..., -1] = 1.0
    return buf


GELU_ROWS = 128  # rows per pass: GELU's four [rows, d_ff] buffers then stay in the core's L2


def _gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU in place, in blocks of rows.  [rows, n] -> [rows, n]"""
    if x.ndim != 2 or len(x) <= 2 * GELU_ROWS:
        s = _scratch((3,) + x.shape, "gelu")
        return gelu_(x, s[0], s[1], s[2])
    s = _scratch((3, GELU_ROWS, x.shape[1]), "gelu")
    for i in range(0, len(x), GELU_ROWS):
        n = min(GELU_ROWS, len(x) - i)
        gelu_(x[i: i + n], s[0, :n], s[1, :n], s[2, :n])
    return x


def _folded(w_t: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[in, out] weights and [out] bias of a linear after a LayerNorm -> [in + 2, out]: W, the
    column sums 1^T W (which centre the input: kernels.standardize_folded_), and b."""
    w64 = w_t.astype(np.float64)
    return np.ascontiguousarray(np.vstack([w_t, w64.sum(axis=0)[None], b[None]]), F32)


def _standardize_folded(x: np.ndarray) -> np.ndarray:
    """LayerNorm without affine, in folded form for the next linear (`_folded` weights).  [..., d] -> [..., d + 2]

    The result lives in a per-thread buffer: every caller consumes it at once (a matmul).
    """
    out = _scratch(x.shape[:-1] + (x.shape[-1] + FOLDED_COLS,), "norm+2", ones_column=True)
    return standardize_folded_(x, out)


def _standardize(x: np.ndarray) -> np.ndarray:
    """LayerNorm without affine (folded into the next linear).  [..., d] -> [..., d]

    The result lives in a per-thread buffer: every caller consumes it at once (a matmul).
    """
    return standardize_(x, _scratch(x.shape, "norm"))


def _attend(q: np.ndarray, k: np.ndarray, v: np.ndarray) -> np.ndarray:
    """softmax(q k^T) v per head, q in log2 units (scale and log2(e) already in it), heads
    concatenated per token.

    q [b, h, Nq, e], k, v [b, h, Nk, e] -> [b Nq, h e]. q, k, v may be strided views of a
    packed projection (BLAS reads them in place); the heads' outputs are written straight into
    token-major rows, so no transposed copy is made on either side.
    """
    b, h, nq, e = q.shape
    out = np.empty((b, nq, h, e), F32)
    for i in range(b):  # one window's weights at a time stay in the core's cache (2-8 % faster)
        s = np.matmul(q[i], k[i].swapaxes(-1, -2))  # [h, Nq, Nk]
        sums = softmax2_rows_(s, dot_bound(q[i], k[i]))  # [h, Nq, 1]
        np.matmul(s, v[i], out=out[i].transpose(1, 0, 2))  # [h, Nq, e] view of the rows
        # normalise the small [Nq, e] product rather than the [Nq, Nk] weights, token-major
        # (contiguous rows: half the time of the same product on the head-major view)
        out[i] *= np.reciprocal(sums).transpose(1, 0, 2)  # [Nq, h, e] *= [Nq, h, 1]
    return out.reshape(b * nq, h * e)


def _mha(p: Dict[str, Any], x: np.ndarray) -> np.ndarray:
    """torch MultiheadAttention (packed in_proj) on standardized x, without out_proj's bias.  [b, N, d] -> [b, N, d]"""
    b, N, d = x.shape
    H = p["heads"]
    qkv = x.reshape(b * N, d) @ p["in_w"] + p["in_b"]  # [b N, 3d]
    q, k, v = qkv.reshape(b, N, 3, H, d // H).transpose(2, 0, 3, 1, 4)  # [b, H, N, e] views
    return (_attend(q, k, v) @ p["out_w"]).reshape(b, N, d)


def _prepare_mha(p: Dict[str, np.ndarray], prefix: str, norm: Optional[str], heads: int) -> Dict[str, Any]:
    in_w = np.ascontiguousarray(p[f"{prefix}.in_proj_weight"].T)  # [d, 3d]: q, k, v columns
    in_b = p[f"{prefix}.in_proj_bias"].copy()
    if norm is not None:
        in_w, in_b = _fold_norm(p, norm, in_w, in_b)
    d = in_w.shape[0]
    scale = F32(LOG2E / np.sqrt(d // heads))  # softmax runs in base 2 (kernels.py)
    in_w[:, :d] *= scale
    in_b[:d] *= scale
    out_w, out_b = _lin(p, f"{prefix}.out_proj")
    return {"heads": heads, "in_w": in_w, "in_b": in_b, "in_wb": _folded(in_w, in_b),
            "out_w": out_w, "out_b": out_b}


def _prepare_prior(p: Dict[str, np.ndarray], cond: Dict[str, np.ndarray], cfg: Dict[str, Any]) -> Dict[str, Any]:
    d, L, W, T = cfg["hidden_dim"], cfg["num_layers"], cfg["input_T"], cfg["diffusion_T"]
    pe = p["temporal_pe.positional_encoding"]
    embed = []
    for lo, hi, name in POSE_PARTS:
        w_t, b = _lin(p, f"{name}_emb")
        embed.append((lo, hi, w_t, (b + pe[:W]).astype(F32)))  # bias and positions added together
    # Timestep path for every t in 0..T: timestep_emb.2(GELU(timestep_emb.0(pe[t]))).
    w0, b0 = _lin(p, "timestep_emb.0")
    w2, b2 = _lin(p, "timestep_emb.2")
    h = pe[: T + 1] @ w0 + b0
    t_emb = _gelu(np.ascontiguousarray(h, F32)) @ w2 + b2  # [T+1, d]
    layers = []
    for l in range(L):
        pre = f"decoder_layers.{l}"
        attn = _prepare_mha(p, f"{pre}.self_attn", f"{pre}.norm1", cfg["transformer_n_heads"])
        tmp_w, tmp_b = _lin(p, f"{pre}.linear_tmp")
        # out_proj bias + linear_tmp(t_emb[t]): one [d] vector per t added after self-attention
        step_bias = (t_emb @ tmp_w + tmp_b + attn["out_b"]).astype(F32)  # [T+1, d]
        w1, b1 = _fold_norm(p, f"{pre}.norm3", *_lin(p, f"{pre}.linear1"))
        w2l, b2l = _lin(p, f"{pre}.linear2")
        ca = f"{pre}.cross_attn"
        dk = d // bundle.CROSS_HEADS
        # proj_q [8, d, dk] -> one [d, 8 dk] matrix; columns of head i are i*dk..(i+1)*dk
        q_w = np.ascontiguousarray(cond[f"{ca}.proj_q"].transpose(1, 0, 2).reshape(d, d))
        q_b = cond[f"{ca}.bias_q"].reshape(d)
        q_w, q_b = _fold_norm(cond, f"{pre}.norm", q_w, q_b)
        q_w *= F32(LOG2E / np.sqrt(dk))  # base-2 softmax, as in _prepare_mha
        q_b *= F32(LOG2E / np.sqrt(dk))
        layers.append({
            "attn": attn, "step_bias": step_bias, "w1b": _folded(w1, b1), "w2": w2l, "b2": b2l,
            "q_wb": _folded(q_w, q_b), "o_w": np.ascontiguousarray(cond[f"{ca}.output_proj.weight"].T),
        })
    out = [(lo, hi, *_lin(p, f"out_proj_{name}")) for lo, hi, name in POSE_PARTS]
    return {"embed": embed, "layers": layers, "out": out, "W": W, "T": T, "d": d}


def _prepare_cond(p: Dict[str, np.ndarray], cfg: Dict[str, Any]) -> Dict[str, Any]:
    d = cfg["hidden_dim"]
    mlps = []
    for name, sl in CONDITION_COMPONENTS:
        mlps.append((sl, [_lin(p, f"condition_emb_{name}.{i}") for i in (0, 2, 4)]))
    kv = []
    for l in range(cfg["num_layers"]):
        ca = f"decoder_layers.{l}.cross_attn"
        kv.append((p[f"{ca}.proj_k"], p[f"{ca}.bias_k"], p[f"{ca}.proj_v"], p[f"{ca}.bias_v"]))
    return {"mlps": mlps, "pe": p["temporal_pe.positional_encoding"], "kv": kv, "d": d}


def _prepare_trans(p: Dict[str, np.ndarray], cfg: Dict[str, Any]) -> Dict[str, Any]:
    pre = "encoder.layers.0"
    attn = _prepare_mha(p, f"{pre}.self_attn", None, cfg["transformer_n_heads"])
    return {
        "emb0": _lin(p, "input_emb.0"), "emb2": _lin(p, "input_emb.2"),
        "pe": p["temporal_pe.positional_encoding"], "attn": attn,
        "w1": _lin(p, f"{pre}.linear1"), "w2": _lin(p, f"{pre}.linear2"),
        "norm1": (p[f"{pre}.norm1.weight"], p[f"{pre}.norm1.bias"]),
        "norm2": (p[f"{pre}.norm2.weight"], p[f"{pre}.norm2.bias"]),
        "out": _lin(p, "linear"),
    }


def _wanted_rows(N: int, keep_from: int) -> np.ndarray:
    """Token rows (3 parts of W frames each) of frames keep_from.. of every part."""
    W = N // 3
    return np.concatenate([np.arange(p * W + keep_from, (p + 1) * W) for p in range(3)])


class Model:
    """A loaded Step2Motion model. Thread-compatible: calls may run concurrently on one Model."""

    def __init__(self, manifest: Dict[str, Any], arrays: Dict[str, Dict[str, np.ndarray]],
                 threads: Optional[int] = None, path: Optional[Path] = None, parallel: Optional[str] = None) -> None:
        self.manifest = manifest
        self.config: Dict[str, Any] = manifest["config"]
        self.normalizer = Normalizer.from_manifest(manifest["normalizer"])
        self.params = arrays  # the authors' names, float32, untouched
        self.path = path
        self.threads = max(1, threads if threads is not None else default_threads())
        keep_freed_memory()  # the step's temporaries are reused, not page-faulted in again
        self._prior = _prepare_prior(arrays["model_prior"], arrays["model"], self.config)
        self._cond = _prepare_cond(arrays["model"], self.config)
        self._trans = _prepare_trans(arrays["model_trans"], self.config)
        self.parallel = _parallel_mode(parallel) if self.threads > 1 and blas.controllable() else "none"
        # windows per network call that use every core best (reconstruct's default chunk)
        self.call_windows = WINDOWS_PER_CORE * self.threads if self.parallel == "processes" else 2
        # Each step is split over `threads` cores; BLAS runs single-threaded inside each share
        # (blas.py). Processes by default (workers.py: threads lose 15-20 % to the GIL), forked
        # now that the prepared weights exist, so the children inherit them.
        self._crew: Optional[Crew] = None
        self._pool: Optional[WorkerProcesses] = None
        if self.parallel == "threads":
            self._crew = Crew(self.threads)
            weakref.finalize(self, self._crew.close)  # its threads end with the model
        elif self.parallel == "processes":
            self._shared = self._arena()  # before forking: the children use it as it is
            self._arena_cond: Any = None  # (condition, first window, windows) now in the arena
            self._pool = WorkerProcesses(self.threads - 1, self._shared, self._share)
            weakref.finalize(self, self._pool.close)  # so do its processes

    def _arena(self) -> Arena:
        """Shared memory for `call_windows` windows: token rows, keys and values, the condition."""
        P = self._prior
        L, W, d, H = len(P["layers"]), P["W"], P["d"], P["layers"][0]["attn"]["heads"]
        N, Bc, dk = 3 * W, self.call_windows, d // bundle.CROSS_HEADS
        return Arena({"x": (Bc, W, 63), "out": (Bc, W, 63),
                      "h": (Bc, N, d), "kv": (L, 2, Bc, H, N, d // H), "y": (Bc, N, d + FOLDED_COLS),
                      "cond_k": (L, Bc, bundle.CROSS_HEADS, W, dk), "cond_v": (L, Bc, bundle.CROSS_HEADS, W, dk)},
                     {"t": (Bc,)})

    @property
    def workers(self) -> Optional[WorkerProcesses]:
        """The worker processes sharing each step (None unless parallel == "processes")."""
        return self._pool

    @property
    def crew(self) -> Optional[Crew]:
        """This model's worker threads (None with one thread): callers that parallelise whole
        calls themselves run them here, with `denoise(..., threads=1)` inside."""
        return self._crew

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
        return {net: int(sum(v.size for v in a.values())) for net, a in self.params.items()}

    # ---- conditioning: once per window --------------------------------------------------
    def condition(self, c_norm: np.ndarray) -> Condition:
        """Insole embeddings and cross-attention keys/values.  c_norm [B, W, 50] normalized."""
        with blas.single_threaded():  # a pool of BLAS threads collapses on a busy board
            return self._condition(self._check_insole(c_norm))

    def _condition(self, c: np.ndarray) -> Condition:
        P = self._cond
        B, W, _ = c.shape
        emb = np.empty((B, 8, W, P["d"]), F32)
        for i, (sl, ((w0, b0), (w2, b2), (w4, b4))) in enumerate(P["mlps"]):
            h = _gelu(c[:, :, sl] @ w0 + b0)  # [B, W, n_i] -> [B, W, d]
            h = _gelu(h @ w2 + b2)
            emb[:, i] = h @ w4 + b4 + P["pe"][:W]  # c_mask = 1 at inference
        keys, values = [], []
        for proj_k, bias_k, proj_v, bias_v in P["kv"]:
            keys.append(np.matmul(emb, proj_k[None]) + bias_k)  # [B, 8, W, d] @ [1, 8, d, dk] -> [B, 8, W, dk]
            values.append(np.matmul(emb, proj_v[None]) + bias_v)
        return Condition(emb, tuple(keys), tuple(values))

    # ---- the denoiser: once per diffusion step ------------------------------------------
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
        P = self._prior
        if x.ndim != 3 or x.shape[1:] != (P["W"], 63):
            raise S2MError(f"denoise: x_t has shape {x.shape}, [B, {P['W']}, 63] expected")
        B, W, _ = x.shape
        tt = np.broadcast_to(np.asarray(t, np.int64), (B,))
        if tt.min() < 1 or tt.max() > P["T"]:
            raise S2MError(f"denoise: t must be in 1..{P['T']}, got {t}")
        n_cond = 0 if cond is None else B - uncond_rows
        if not 0 <= keep_from < W:
            raise S2MError(f"denoise: keep_from {keep_from} must be in 0..{W - 1}")
        if cond is not None and cond.batch != n_cond:
            raise S2MError(f"denoise: condition has batch {cond.batch}, x_t rows to condition {n_cond}")
        pool_was_whole = self._pool is not None and self._pool.broken is None
        # BLAS one thread per call throughout, the small products too (embeddings, output heads):
        # OpenBLAS hands those to its pool, whose thread then spins on the other core for its
        # timeout, taking it from the share running there (its spinning was 2-5 % of a one-process
        # step profile's samples).
        with blas.single_threaded():
            try:
                return self._denoise(x, tt, cond, n_cond, keep_from, threads)
            except S2MError:
                if not (pool_was_whole and self._pool.broken is not None):  # type: ignore[union-attr]
                    raise
            # A worker process died during the call (the OOM killer, a stray signal): nothing of the
            # call is kept; it runs again in this process, as every later call will.
            warnings.warn(f"{self._pool.broken}; the model continues in this process only",  # type: ignore[union-attr]
                          RuntimeWarning, stacklevel=2)
            return self._denoise(x, tt, cond, n_cond, keep_from, 1)

    def _denoise(self, x: np.ndarray, tt: np.ndarray, cond: Optional[Condition], n_cond: int, keep_from: int,
                 threads: Optional[int]) -> np.ndarray:
        P = self._prior
        B, W, _ = x.shape
        d = P["d"]
        # A call that fits the shared arena is built there: the workers read it in place.
        in_arena = (self._pool is not None and B <= self.call_windows and self._cores(B, threads) > 1
                    and self._pool.acquire())
        try:
            n = self._cores(B, threads)
            if in_arena and B % n == 0 and n_cond in (0, B):  # whole windows per process, inputs to outputs
                A = self._shared
                A["x"][:B] = x
                with blas.single_threaded():
                    self._run_in_processes(A["h"][:B], tt, cond, n_cond, 0, keep_from, n, True, whole=True)
                out = np.zeros((B, W, 63), F32)
                out[:, keep_from:] = A["out"][:B, keep_from:]
                return out
            h = self._shared["h"][:B].reshape(B, 3, W, d) if in_arena else np.empty((B, 3, W, d), F32)
            for i, (lo, hi, w_t, bias_pe) in enumerate(P["embed"]):
                np.matmul(x[:, :, lo:hi], w_t, out=h[:, i])  # [B, W, k] -> [B, W, d]
                h[:, i] += bias_pe
            h = h.reshape(B, 3 * W, d)
            if in_arena:
                with blas.single_threaded():
                    self._run_in_processes(h, tt, cond, n_cond, 0, keep_from, n, True)
            else:
                self._run_parts(h, tt, cond, n_cond, keep_from, threads)
            h = h.reshape(B, 3, W, d)
            out = np.zeros((B, W, 63), F32)
            f = keep_from
            for i, (lo, hi, w_t, b) in enumerate(P["out"]):
                np.matmul(h[:, i, f:], w_t, out=out[:, f:, lo:hi])
                out[:, f:, lo:hi] += b
        finally:
            if in_arena:
                self._pool.release()  # type: ignore[union-attr]
        return out

    def _cores(self, B: int, threads: Optional[int]) -> int:
        """Cores a call of B windows is split over: no more than `threads`, and >= 64 token rows each."""
        if self.parallel == "none":
            return 1
        return min(threads or self.threads, self.threads, max(B, 3 * self._prior["W"] // 64))

    def _run_parts(self, h: np.ndarray, tt: np.ndarray, cond: Optional[Condition], n_cond: int,
                   keep_from: int = 0, threads: Optional[int] = None) -> None:
        """The transformer layers on h [B, N, d] in place, split over this model's cores
        (worker processes, or threads with parallel="threads").

        When the windows divide evenly into equal work, each core takes whole windows (no
        synchronisation at all). Otherwise (a live window, B = 1, or a guided pair whose
        conditioned half costs more) each core takes a block of token rows of every window:
        everything but self-attention is row-local, so they meet once per layer, when every
        row's keys and values exist. When the worker processes are busy with another thread's
        call, this one runs in the calling thread alone.
        """
        B, N, d = h.shape
        n = self._cores(B, threads)
        if n > 1 and self._pool is not None:
            if self._pool.acquire():  # not busy with another thread's call
                try:
                    with blas.single_threaded():
                        G = self.call_windows
                        for g in range(0, B, G):
                            self._run_in_processes(h[g: g + G], tt[g: g + G],
                                                   cond, n_cond, g, keep_from, n)
                finally:
                    self._pool.release()
                return
            n = 1
        if n == 1 or self._crew is None:
            with blas.single_threaded():  # one thread means one core, BLAS included
                self._layers(h, tt, cond, n_cond, slice(0, B), slice(0, N), None, None,
                             _wanted_rows(N, keep_from), None)
            return
        wanted = _wanted_rows(N, keep_from)  # token rows the last layer must compute
        if B % n == 0 and n_cond in (0, B):  # equal shares of equal work: whole windows per thread
            parts = [(i, slice(B * i // n, B * (i + 1) // n), slice(0, N), wanted) for i in range(n)]
            meet, kv = None, None
        else:
            parts = [(i, slice(0, B), slice(N * i // n, N * (i + 1) // n),
                      wanted[len(wanted) * i // n: len(wanted) * (i + 1) // n]) for i in range(n)]
            meet = Rendezvous(n)
            L, H = len(self._prior["layers"]), self._prior["layers"][0]["attn"]["heads"]
            # per layer, so no thread overwrites keys in use; plus the last layer's normalized rows
            kv = (np.empty((L, 2, B, H, N, d // H), F32), np.empty((B, N, d + FOLDED_COLS), F32))

        def work(part: Tuple[int, slice, slice, np.ndarray]) -> None:
            i, bs, rs, share = part
            try:
                self._layers(h, tt, cond, n_cond, bs, rs, None if meet is None else (meet, i), kv, wanted, share)
            except BaseException:
                if meet is not None:
                    meet.abort()  # never leave the other threads waiting
                raise

        with blas.single_threaded():
            self._crew.run(work, parts)  # type: ignore[union-attr]

    def _run_in_processes(self, h: np.ndarray, tt: np.ndarray, cond: Optional[Condition], n_cond: int, g: int,
                          keep_from: int, n: int, in_arena: bool = False, whole: bool = False) -> None:
        """Windows g.. of a call (at most `call_windows`, h [b, N, d] in place) split over this
        process and n - 1 workers: whole windows each when that is equal work, else token rows.
        in_arena: h is the arena's own buffer (no copies in and out). whole: each process also
        embeds its windows' inputs (arena "x") and computes their outputs (arena "out")."""
        A = self._shared
        B, N, _ = h.shape
        c = max(0, min(n_cond - g, B))  # windows of this group that are conditioned
        if not in_arena:
            A["h"][:B] = h
        A["t"][:B] = tt
        held = self._arena_cond
        if c and not (held is not None and held[0] is cond and held[1:] == (g, c)):
            self._arena_cond = (cond, g, c)  # a sampler passes one condition to all its steps
            for l in range(len(self._prior["layers"])):
                A["cond_k"][l, :c] = cond.keys[l][g: g + c]  # type: ignore[union-attr]
                A["cond_v"][l, :c] = cond.values[l][g: g + c]  # type: ignore[union-attr]
        n = min(n, max(B, N // 64))
        n_wanted = len(_wanted_rows(N, keep_from))
        if B % n == 0 and c in (0, B):  # equal shares of equal work: no meetings
            jobs = [(B, c, keep_from, slice(B * i // n, B * (i + 1) // n), slice(0, N), (0, n_wanted), False, whole)
                    for i in range(n)]
        else:
            assert not whole
            jobs = [(B, c, keep_from, slice(0, B), slice(N * i // n, N * (i + 1) // n),
                     (n_wanted * i // n, n_wanted * (i + 1) // n), True, False) for i in range(n)]
        if n == 1:  # too few rows to share (a last group of one small window)
            self._share(jobs[0], None)
        else:
            self._pool.run(jobs[1:], lambda meet: self._share(jobs[0], meet))  # type: ignore[union-attr]
        if not in_arena:
            h[:] = A["h"][:B]

    def _share(self, job: Tuple[int, int, int, slice, slice, Tuple[int, int], bool, bool], meet: Any) -> None:
        """One process's share of a call, all of it in the shared arena (parent and workers alike)."""
        A = self._shared
        B, c, keep_from, bs, rs, (s0, s1), meets, whole = job
        P = self._prior
        W, d = P["W"], P["d"]
        if whole:  # this share's windows from inputs: embeddings (the parent's serial work otherwise)
            x, h = A["x"][bs], A["h"][bs].reshape(-1, 3, W, d)
            for i, (lo, hi, w_t, bias_pe) in enumerate(P["embed"]):
                np.matmul(x[:, :, lo:hi], w_t, out=h[:, i])
                h[:, i] += bias_pe
        cond = None
        if c:
            L = len(self._prior["layers"])
            cond = Condition(np.empty((c, 0), F32), tuple(A["cond_k"][l, :c] for l in range(L)),
                             tuple(A["cond_v"][l, :c] for l in range(L)))
        N = A["h"].shape[1]
        wanted = _wanted_rows(N, keep_from)
        shared = (A["kv"][:, :, :B], A["y"][:B]) if meets else None
        self._layers(A["h"][:B], A["t"][:B], cond, c, bs, rs, None if meet is None else (meet, 0),
                     shared, wanted, wanted[s0:s1])
        if whole:  # ... and outputs, frames keep_from.. (the caller zeroes the others)
            h, out, f = A["h"][bs].reshape(-1, 3, W, d), A["out"][bs], keep_from
            for i, (lo, hi, w_t, b) in enumerate(P["out"]):
                np.matmul(h[:, i, f:], w_t, out=out[:, f:, lo:hi])
                out[:, f:, lo:hi] += b

    def _layers(self, h: np.ndarray, tt: np.ndarray, cond: Optional[Condition], n_cond: int, bs: slice,
                rs: slice, meet: Optional[Tuple[Rendezvous, int]], shared: Optional[Tuple[np.ndarray, np.ndarray]],
                wanted: np.ndarray, share: Optional[np.ndarray]) -> None:
        """Rows `rs` of windows `bs` of h [B, N, d] through every layer, in place.

        With `shared` (threads split the rows of the same windows), keys and values go to the
        shared buffers and the threads meet before attending. The last layer computes only the
        `wanted` rows (this thread's `share` of them when rows are split).
        """
        own = h[bs, rs]  # [b, n, d] view: this thread's rows
        b, n, d = own.shape
        c_end = max(0, min(bs.stop, n_cond) - bs.start)  # own windows [0, c_end) are conditioned
        c_part = None if c_end == 0 else cond.take(slice(bs.start, bs.start + c_end))  # type: ignore[union-attr]
        layers = self._prior["layers"]
        for l, layer in enumerate(layers):
            attn = layer["attn"]
            H = attn["heads"]
            e = d // H
            partial = l == len(layers) - 1 and len(wanted) < h.shape[1]
            y = _standardize_folded(own).reshape(b * n, d + FOLDED_COLS)
            if not partial:
                qkv = y @ attn["in_wb"]  # [b n, d + 2] -> [b n, 3d], centring and bias included
            else:  # keys and values of every row, queries later for the wanted rows only
                qkv = y @ attn["in_wb"][:, d:]  # [b n, 2d]
            qkv = qkv.reshape(b, n, -1, H, e).transpose(2, 0, 3, 1, 4)  # [3 or 2, b, H, n, e] view
            kv_at = 1 if not partial else 0
            if shared is None:  # this thread has every row of its windows
                k, v = qkv[kv_at], qkv[kv_at + 1]
            else:
                kv, ybuf = shared
                kv[l, :, bs, :, rs] = qkv[kv_at:]
                if partial:
                    ybuf[bs, rs] = y.reshape(b, n, d + FOLDED_COLS)
                meet[0].wait(meet[1])  # type: ignore[index]  # all rows' keys and values are in
                k, v = kv[l, 0, bs], kv[l, 1, bs]
            if not partial:
                self._row_block(own, qkv[0], k, v, layer, l, tt[bs], c_end, c_part)
                continue
            rows = wanted if shared is None else share  # type: ignore[assignment]
            ys = (y.reshape(b, n, d + FOLDED_COLS) if shared is None else shared[1][bs])[:, rows]  # [b, r, d + 2]
            q = ys.reshape(-1, d + FOLDED_COLS) @ attn["in_wb"][:, :d]
            q = q.reshape(b, len(rows), H, e).transpose(0, 2, 1, 3)
            block = h[bs][:, rows] if shared is not None else own[:, rows]  # a copy: fancy index
            self._row_block(block, q, k, v, layer, l, tt[bs], c_end, c_part)
            if shared is not None:
                h[bs, rows] = block
            else:
                own[:, rows] = block

    def _row_block(self, rows: np.ndarray, q: np.ndarray, k: np.ndarray, v: np.ndarray, layer: Dict[str, Any],
                   l: int, tt: np.ndarray, c_end: int, c_part: Optional[Condition]) -> None:
        """One layer on a block of token rows [b, r, d] in place, from their queries q [b, H, r, e]
        and every row's keys and values: self-attention, timestep, insole control, FFN."""
        b, r, d = rows.shape
        attn = layer["attn"]
        rows += (_attend(q, k, v) @ attn["out_w"]).reshape(b, r, d)
        rows += layer["step_bias"][tt][:, None, :]  # out_proj bias + linear_tmp(t_emb)
        if c_part is not None:
            rows[:c_end] += self._control(layer, l, rows[:c_end], c_part)
        u = _standardize_folded(rows).reshape(b * r, d + FOLDED_COLS) @ layer["w1b"]  # [b r, d + 2] -> [b r, d_ff]
        rows += (_gelu(u) @ layer["w2"]).reshape(b, r, d)
        rows += layer["b2"]

    def _control(self, layer: Dict[str, Any], l: int, h: np.ndarray, cond: Condition) -> np.ndarray:
        """Cross-attention to the insole embeddings; head i sees component i only.  [b, n, d] -> [b, n, d]"""
        b, n, d = h.shape
        dk = d // bundle.CROSS_HEADS
        q = _standardize_folded(h).reshape(b * n, d + FOLDED_COLS) @ layer["q_wb"]
        q = q.reshape(b, n, bundle.CROSS_HEADS, dk).transpose(0, 2, 1, 3)  # [b, 8, n, dk] view
        return (_attend(q, cond.keys[l], cond.values[l]) @ layer["o_w"]).reshape(b, n, d)

    # ---- the displacement predictor: once per window ------------------------------------
    def displacement(self, c_norm: np.ndarray) -> np.ndarray:
        """Normalized root displacement [B, W, 3] from c_norm [B, W, 50] (post-norm encoder layer)."""
        with blas.single_threaded():
            return self._displacement(self._check_insole(c_norm))

    def _displacement(self, c: np.ndarray) -> np.ndarray:
        P = self._trans
        B, W, _ = c.shape
        (w0, b0), (w2, b2) = P["emb0"], P["emb2"]
        h = _gelu(c[:, :, IMU_FEATURES] @ w0 + b0) @ w2 + b2 + P["pe"][:W]  # [B, W, d]
        h = h + _mha(P["attn"], h) + P["attn"]["out_b"]
        h = _standardize(h) * P["norm1"][0] + P["norm1"][1]
        (w1, b1), (w2f, b2f) = P["w1"], P["w2"]
        h = h + _gelu(h @ w1 + b1) @ w2f + b2f
        h = _standardize(h) * P["norm2"][0] + P["norm2"][1]
        w, b = P["out"]
        return (h @ w + b).astype(F32)

    def _check_insole(self, c_norm: np.ndarray) -> np.ndarray:
        c = np.asarray(c_norm, F32)
        W = self.window
        if c.ndim != 3 or c.shape[1:] != (W, 50):
            raise S2MError(f"insole window has shape {c.shape}, [B, {W}, 50] expected")
        return c


def load_model(path: str | Path, threads: Optional[int] = None, parallel: Optional[str] = None) -> Model:
    """Load an `.s2m.npz` bundle written by s2m-convert (validated: format, version, shapes).

    threads: cores each step uses (default: $S2M_THREADS, else all this process may use).
    parallel: "processes" (default where os.fork exists) or "threads" (see workers.py).
    """
    manifest, arrays = bundle.read(path)
    return Model(manifest, arrays, threads=threads, path=Path(path), parallel=parallel)
