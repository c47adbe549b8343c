"""Window seams: each window's first emitted pose continues from the last one emitted before it.

Every window after the first inpaints its first W - h frames with the window before's chain, so
its own estimate of those frames is close to what was emitted for them, but not equal: the
network, seeing h more frames of insole input, puts the body a little elsewhere. Its emitted
frames are smooth among themselves and continue its own estimate, so the difference appears as
a step at the seam, once per window: on the demo model's held-out clips the leg joints' per-frame
acceleration is ~6x its usual size on the two frames around a seam (hop 50 and hop 6 alike).

`blend_seam` removes that step. With e the window's estimate of the frame before its emitted
ones (the network predicts that one row too, `SEAM_ROWS`) and p what was emitted there, the
offset d = p - e is added to the window's emitted rows, let go by smoothstep over `frames`
frames:

    out[i] = new[i] + d * (1 - s((i + 1) / frames)),  s(u) = 3u^2 - 2u^3 for u in [0, 1], 1 beyond

continued to i = -1 it gives e + d = p, the pose already emitted; the offset is gone after
`frames` frames. It works in the model's normalized pose space, which denormalizes per channel by
an affine map: the same blend in metres. Only the joints (the diffusion output) are blended: the
root's displacement comes from a separate network over the insoles alone, and blending it as well
moved the root path further from the truth on held-out clips (MRPE).

With a hop below `frames` the offset of one seam is still being let go at the next one; that
window's d is measured against what was emitted (the blended pose), so the offsets never add up.
Blending is causal (only what was already emitted is used) and adds no latency. Off (`frames`
0) the windows are the authors' exactly.
"""
from __future__ import annotations

import numpy as np

F32 = np.float32
SEAM_ROWS = 1  # rows before a window's emitted ones that the network also predicts when blending
# The command line's default: on the demo model's held-out clips (benchmarks/hop_latency.py --parts
# quality) it takes the legs' jitter at hop 50 from 1.36x to 1.25x the truth's (hop 6: 2.68x to
# 1.86x) for 0.04 cm of MPJPE_legs (hop 6: 0.17 cm).
DEFAULT_SEAM_BLEND = 4


def fade(n: int, frames: int) -> np.ndarray:
    """[n] the share of the seam's offset kept at each emitted row: 1 - smoothstep((i + 1) / frames)."""
    u = np.clip((np.arange(n, dtype=np.float64) + 1.0) / max(1, frames), 0.0, 1.0)
    return 1.0 - u * u * (3.0 - 2.0 * u)


def blend_seam(new: np.ndarray, estimate: np.ndarray, emitted: np.ndarray, frames: int) -> np.ndarray:
    """A window's emitted rows new [n, C] moved onto the pose emitted before them.

    estimate [C]: the window's own value of the frame before its first emitted row; emitted [C]:
    what was emitted for that frame. Returns float32 [n, C]; `frames` <= 0 returns new unchanged."""
    if frames <= 0 or not len(new):
        return new
    d = np.asarray(emitted, np.float64) - np.asarray(estimate, np.float64)
    out = np.asarray(new, np.float64) + fade(len(new), frames)[:, None] * d[None, :]
    return out.astype(F32)
