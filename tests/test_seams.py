"""Window seams blended onto the pose emitted before them (seams.py): the kernel against its float64
definition, offline against streaming, the authors' output untouched when off, and the demo model's
seam steps on a held-out clip."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from s2m_embedded import bundle
from s2m_embedded.cli_args import resolve_sampling
from s2m_embedded.demo import default_model_path, held_out_clip
from s2m_embedded.errors import S2MError
from s2m_embedded.metrics import compute_metrics
from s2m_embedded.model import load_model
from s2m_embedded.random_bundle import model_config, random_bundle
from s2m_embedded.seams import DEFAULT_SEAM_BLEND, blend_seam, fade
from s2m_embedded.sequence import Motion, Reconstructor, reconstruct

CLI = [sys.executable, "-m", "s2m_embedded.cli"]
F32 = np.float32


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    config = model_config(hidden_dim=24, num_layers=1, transformer_n_heads=3, transformer_d_ff=40, input_T=12,
                          diffusion_T=9)
    path = random_bundle(tmp_path_factory.mktemp("seams") / "m.s2m.npz", config, seed=7, scale=0.2,
                         random_normalizer=True)
    manifest, _ = bundle.read(path)
    n = manifest["normalizer"]
    raw = (np.asarray(n["insoles_mean"]) + np.asarray(n["insoles_std"])
           * np.random.default_rng(3).standard_normal((53, 50))).astype(F32)
    return path, load_model(path, threads=1), raw


def test_fade_and_blend_follow_their_definition() -> None:
    for frames in (1, 2, 4, 7):
        u = np.minimum((np.arange(12) + 1.0) / frames, 1.0)
        np.testing.assert_allclose(fade(12, frames), 1 - (3 * u ** 2 - 2 * u ** 3), atol=1e-15)
        assert np.all(fade(12, frames)[frames - 1:] == 0.0) and np.all(np.diff(fade(12, frames)) <= 0)
    rng = np.random.default_rng(0)
    new, est, emitted = rng.standard_normal((6, 5)), rng.standard_normal(5), rng.standard_normal(5)
    got = blend_seam(new.astype(F32), est.astype(F32), emitted.astype(F32), 4)
    want = new + fade(6, 4)[:, None] * (emitted - est)[None]
    assert got.dtype == F32
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_array_equal(got[3:], new[3:].astype(F32))  # the offset is gone after 4 frames
    assert blend_seam(new, est, emitted, 0) is new


def test_off_is_the_authors_output_and_on_leaves_the_root_alone(small) -> None:
    _, model, raw = small
    plain = reconstruct(model, raw, steps=3, seed=2, hop=4)
    off = reconstruct(model, raw, steps=3, seed=2, hop=4, seam=0)
    np.testing.assert_array_equal(off.global_joints, plain.global_joints)
    on = reconstruct(model, raw, steps=3, seed=2, hop=4, seam=3)
    assert on.info["seam"] == 3 and off.info["seam"] == 0
    np.testing.assert_array_equal(on.root, plain.root)  # the displacement channels are not blended
    np.testing.assert_array_equal(on.global_joints[:12], plain.global_joints[:12])  # the first window
    assert np.abs(on.relative_joints[12:] - plain.relative_joints[12:]).max() > 1e-4
    with pytest.raises(S2MError, match="seam"):
        reconstruct(model, raw, steps=3, seam=-1)


@pytest.mark.parametrize("hop", [1, 3, 6])
def test_streaming_equals_offline_with_seams(small, hop: int) -> None:
    _, model, raw = small
    offline = reconstruct(model, raw, steps=3, seed=4, hop=hop, seam=4, batch=3)
    rec = Reconstructor(model, steps=3, seed=4, hop=hop, seam=4)
    parts, i = [], 0
    for n in [5, 9, 1, 2, 13, 4, 30]:
        parts.append(rec.push(raw[i:i + n]))
        i += n
        if i >= len(raw):
            break
    parts.append(rec.flush())
    live = Motion.concat(parts)
    np.testing.assert_allclose(live.global_joints, offline.global_joints, atol=2e-5)


def _seam_accel(joints: np.ndarray, seams: list) -> tuple:
    """Mean per-frame acceleration (cm/frame^2) of the leg joints on the two frames around each seam,
    and elsewhere."""
    p = joints[:, 1:9].astype(np.float64)
    a = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=-1).mean(-1) * 100  # centred at frames 1..F-2
    at = np.zeros(len(a), bool)
    for s in seams:
        at[[s - 2, s - 1]] = True  # second differences centred at s - 1 and s
    return float(a[at].mean()), float(a[~at].mean())


def test_the_demo_model_seams_lose_their_step() -> None:
    model = load_model(default_model_path())
    clip = held_out_clip(12.0, 3000, window=model.window)
    seams = list(range(model.window, len(clip.insole) - 1, model.window // 2))
    raw = reconstruct(model, clip.insole, steps=10, seed=3000)
    blended = reconstruct(model, clip.insole, steps=10, seed=3000, seam=DEFAULT_SEAM_BLEND)
    at_raw, away = _seam_accel(raw.global_joints, seams)
    at_blend, _ = _seam_accel(blended.global_joints, seams)
    truth_at, truth_away = _seam_accel(clip.joints, seams)
    assert at_raw > 3 * away  # the network's windows step at their seams ...
    assert at_blend < 0.5 * at_raw  # ... and much less once blended
    legs = [compute_metrics(m.global_joints, clip.joints)["MPJPE_legs"] for m in (raw, blended)]
    assert legs[1] - legs[0] < 0.2, legs
    print(f"seam acceleration {at_raw:.2f} -> {at_blend:.2f} cm/frame^2 (elsewhere {away:.2f}; truth "
          f"{truth_at:.2f} / {truth_away:.2f}); MPJPE_legs {legs[0]:.2f} -> {legs[1]:.2f} cm")


def test_replay_blends_by_default_and_records_it(small, tmp_path: Path) -> None:
    path, model, raw = small
    src = tmp_path / "clip.npz"
    np.savez(src, insole=raw)
    for given, frames in ((None, DEFAULT_SEAM_BLEND), (0, 0), (2, 2)):
        out = tmp_path / f"out_{frames}.npz"
        args = [] if given is None else ["--seam-blend", str(given)]
        done = subprocess.run([*CLI, "replay", str(src), "--model", str(path), "--steps", "2", "--hop", "3",
                               "--contact", "off", "--quiet", "-o", str(out), *args],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        got = np.load(out)
        assert json.loads(str(got["config"]))["seam_blend"] == frames
        want = reconstruct(model, raw, steps=2, hop=3, seam=frames)
        shift = got["global_joints"] - want.global_joints  # the outputs stand on the floor: one vertical offset
        np.testing.assert_allclose(shift, np.broadcast_to(shift[0, 0], shift.shape), atol=1e-5)
    bad = subprocess.run([*CLI, "replay", str(src), "--model", str(path), "--seam-blend", "51", "--quiet"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--seam-blend 51" in bad.stderr and "Traceback" not in bad.stderr


def test_a_session_recorded_without_the_key_replays_unblended(small) -> None:
    _, model, _ = small

    def resolved(header: dict) -> int:
        import argparse

        ns = argparse.Namespace(sampler=None, w=None, seed=None, steps=None, hop=None, seam_blend=None)
        resolve_sampling(ns, model, header)
        return ns.seam_blend

    assert resolved({}) == DEFAULT_SEAM_BLEND  # a plain recording
    assert resolved({"Steps": "4", "Hop": "6"}) == 0  # a session from before seams were blended
    assert resolved({"Steps": "4", "Seam-blend": "3"}) == 3


def test_seams_restart_with_a_segment(small) -> None:
    _, model, raw = small
    cut = 29
    offline = reconstruct(model, raw, steps=3, seed=4, hop=3, seam=4, segments=[cut])
    for a, b in ((0, cut), (cut, len(raw))):  # each segment is what its frames give alone
        alone = reconstruct(model, raw[a:b], steps=3, seed=4, hop=3, seam=4)
        np.testing.assert_allclose(offline.relative_joints[a:b], alone.relative_joints, atol=2e-5)
    rec = Reconstructor(model, steps=3, seed=4, hop=3, seam=4)
    parts = [rec.push(raw[:cut]), rec.new_segment(), rec.push(raw[cut:]), rec.flush()]
    live = Motion.concat([p for p in parts if len(p)])
    np.testing.assert_allclose(live.relative_joints, offline.relative_joints, atol=2e-5)
