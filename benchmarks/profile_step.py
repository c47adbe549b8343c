"""Where one denoising step's time goes, at the authors' config (d 256, W 100, T 200), one thread.

Times each stage of a denoiser layer (model.denoiser_layer) in isolation on the same shapes (B = 1 live window), so the
note on a missed target can say where the time goes. Run: python benchmarks/profile_step.py
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from s2m_embedded import blas
from s2m_embedded.kernels import attend, gelu, standardize_folded
from s2m_embedded.model import load_model
from s2m_embedded.random_bundle import AUTHORS_CONFIG, random_bundle


def best_ms(f, n: int = 100) -> float:
    f()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        best = min(best, (time.perf_counter() - t0) / n * 1e3)
    return best


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        m = load_model(random_bundle(Path(tmp) / "b.s2m.npz", AUTHORS_CONFIG), threads=1)
    rng = np.random.default_rng(0)
    L = m.denoiser.layers[0]
    A = L.self_attn
    N, d, H = 300, 256, A.heads
    e = d // H
    x = rng.standard_normal((1, 100, 63)).astype(np.float32)
    c = rng.standard_normal((1, 100, 50)).astype(np.float32)
    cond = m.condition(c)
    h = rng.standard_normal((1, N, d)).astype(np.float32)
    y = standardize_folded(h).reshape(N, d + 2).copy()  # folded form: the centring and the bias ride in the products
    qkv = y @ A.qkv
    q, k, v = (qkv * np.float32(0.3)).reshape(1, N, 3, H, e).transpose(2, 0, 3, 1, 4)  # strided views, as in the model
    o = attend(q, k, v)
    u = y @ L.ffn_in
    qc = (y @ L.control_q).reshape(1, N, 8, d // 8).transpose(0, 2, 1, 3)
    with blas.single_threaded():
        stages = {
            "LayerNorm (x3)": 3 * best_ms(lambda: standardize_folded(h)),
            "self-attn in_proj [300x258]@[258x768]": best_ms(lambda: y @ A.qkv),
            "self-attn softmax(QK^T)V, 4 heads": best_ms(lambda: attend(q, k, v)),
            "self-attn out_proj": best_ms(lambda: o @ A.out),
            "cross-attn Q proj": best_ms(lambda: y @ L.control_q),
            "cross-attn softmax(QK^T)V, 8 heads": best_ms(lambda: attend(qc, cond.keys[0], cond.values[0])),
            "cross-attn out proj": best_ms(lambda: o @ L.control_out),
            "FFN linear1 [300x258]@[258x512]": best_ms(lambda: y @ L.ffn_in),
            "FFN exact GELU [300x512]": best_ms(lambda: gelu(u.copy())),
            "FFN linear2": best_ms(lambda: u @ L.ffn_out.w),
        }
        total_layer = sum(stages.values())
        step = best_ms(lambda: m.denoise(x, 50, cond), 30)
    print("one layer, one thread (ms):")
    for k_, v_ in stages.items():
        print(f"  {k_:<42} {v_:6.3f}  {v_ / total_layer:5.1%}")
    print(f"  {'sum per layer':<42} {total_layer:6.3f}")
    print(f"whole step (2 layers + embeddings), one thread: {step:.2f} ms")


if __name__ == "__main__":
    main()
