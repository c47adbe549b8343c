"""The bundled model on real OpenGo walks: consistency figures that need no ground truth.

    python benchmarks/real_walks.py [--model BUNDLE] [--baseline BUNDLE] [--recordings DIR]
                                    [--steps 20] [--seeds 0 1] [--json out.json]

Each export is replayed as `s2m replay` reads it (`load_input`: the replay's frame pipeline), then
reconstructed with --steps respaced DDPM steps per seed, as the network gives it ("raw") and after
the contact stage without the insoles' INS ("stage", what `--contact on` and a live `s2m run`
give) and with it ("stage+ins", the default `s2m replay` output of an export: the root and the
swinging feet from the insoles' own INS). Targets are judged on both: "stage+ins" is what a user
replaying an export gets, "stage" what the network's own legs give (live, an .npz). Per recording
(means over the seeds):
- swing / stance foot speed: median horizontal ankle speed (cm/s) over the frames where the foot's
  force is below / above 15 % of its 95th percentile (stance = `contact.stance_mask`), walking only
  (within 1 s of a stance start or end of either foot);
- contact agreement (`contact.contact_agreement`, %);
- foot height drift: per foot, the median sole height (lower of ankle and toe joint less their
  clearance) over the stance frames of the last 3 s of walking minus that of the first 3 s; the
  larger of the two feet (cm);
- root path: the root's horizontal path, smoothed over 1 s, against the distance the insoles' own
  gait report measures (`s2m gait`), and the reconstructed speed (root path / the report's walking
  time) against the report's;
- pace ranking: recordings whose header tag or name says slow / normal / fast, ordered by the
  reconstructed speed.
With --baseline, the same figures for a second bundle, alternating per recording.
Targets (normal pace): swing speed >= 150 cm/s, agreement >= 75 %, drift <= 5 cm, root path within
15 % of the insoles' distance; slow < normal < fast.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from firmware_bridge.gait_report import analyse  # noqa: E402
from s2m_embedded import contact  # noqa: E402
from s2m_embedded.contact_ins import ins_track  # noqa: E402
from s2m_embedded.demo import default_model_path  # noqa: E402
from s2m_embedded.inputs import load_input  # noqa: E402
from s2m_embedded.insole_gait import load_series  # noqa: E402
from s2m_embedded.model import Model, load_model  # noqa: E402
from s2m_embedded.seams import DEFAULT_SEAM_BLEND  # noqa: E402
from s2m_embedded.sequence import reconstruct  # noqa: E402

FPS = 30.0
PACES = ("slow", "normal", "fast")
SWING_TARGET, AGREE_TARGET, DRIFT_TARGET, PATH_TOLERANCE = 150.0, 75.0, 5.0, 0.15


def walking_frames(stance: np.ndarray, around: int = 30) -> np.ndarray:
    """[F] bool: within `around` frames of a stance start or end of either foot."""
    edges = np.flatnonzero(np.any(stance[1:] != stance[:-1], axis=1)) + 1
    out = np.zeros(len(stance), bool)
    for e in edges:
        out[max(0, e - around): e + around + 1] = True
    return out


def foot_figures(joints: np.ndarray, insole: np.ndarray) -> Dict[str, float]:
    j = np.asarray(joints, np.float64)
    stance = contact.stance_mask(insole)
    walk = walking_frames(stance)
    rel = j[:, 1:] - j[:, :1]
    ankle_clear, toe_clear = contact.clearances(contact.leg_scale(rel))
    swing, still, drift = [], [], []
    walk_idx = np.flatnonzero(walk)
    for k, (_, _, a, t) in enumerate(contact.LEGS):
        v = np.linalg.norm(np.diff(j[:, a, [0, 2]], axis=0), axis=-1) * FPS
        v = np.concatenate([v[:1], v])
        swing.append(v[walk & ~stance[:, k]])
        still.append(v[walk & stance[:, k]])
        sole = np.minimum(j[:, a, 1] - ankle_clear, j[:, t, 1] - toe_clear)
        if len(walk_idx):
            first = walk & stance[:, k] & (np.arange(len(j)) < walk_idx[0] + 3 * FPS)
            last = walk & stance[:, k] & (np.arange(len(j)) > walk_idx[-1] - 3 * FPS)
            if first.any() and last.any():
                drift.append(abs(float(np.median(sole[last]) - np.median(sole[first]))))
    sw, st = np.concatenate(swing), np.concatenate(still)
    return {"swing_cm_s": float(np.median(sw) * 100) if len(sw) else float("nan"),
            "stance_cm_s": float(np.median(st) * 100) if len(st) else float("nan"),
            "agreement": contact.contact_agreement(j, insole),
            "drift_cm": float(max(drift) * 100) if drift else float("nan")}


def root_path(joints: np.ndarray) -> float:
    xz = np.asarray(joints[:, 0, [0, 2]], np.float64)
    k = int(FPS)
    if len(xz) > k:
        kernel = np.ones(k) / k
        xz = np.stack([np.convolve(xz[:, i], kernel, mode="valid") for i in range(2)], -1)
    return float(np.linalg.norm(np.diff(xz, axis=0), axis=1).sum())


def pace_of(path: Path) -> Optional[str]:
    with open(path, "rb") as f:
        head = f.read(4096).decode("utf-8", "replace").lower()
    for line in head.splitlines():
        if line.startswith("# tag:"):
            tag = line.split(":", 1)[1].strip()
            if tag in PACES:
                return tag
    name = path.stem.lower()
    return next((p for p in PACES if p in name), None)


def recording_row(models: Dict[str, Model], path: Path, steps: int, seeds: Sequence[int],
                  seam: int = DEFAULT_SEAM_BLEND) -> Dict[str, object]:
    data = load_input(path)
    insole = data.frames.features
    report = analyse(load_series(path))
    ins = ins_track(report, data.frames.t_s, insole)
    row: Dict[str, object] = {"file": path.name, "pace": pace_of(path), "seconds": len(insole) / FPS,
                              "insoles_m": report.walking_distance_m, "walking_s": report.walking_time_s,
                              "insoles_speed": report.mean_speed_m_s}
    for label, model in models.items():
        per: Dict[str, List[Dict[str, float]]] = {"raw": [], "stage": [], "stage+ins": []}
        for seed in seeds:
            raw = reconstruct(model, insole, steps=steps, seed=seed, seam=seam)
            staged = contact.apply_contact(raw, insole)
            fused = contact.apply_contact(raw, insole, ins=ins)
            for name, m in (("raw", raw), ("stage", staged), ("stage+ins", fused)):
                fig = foot_figures(m.global_joints, insole)
                fig["path_m"] = root_path(m.global_joints)
                per[name].append(fig)
        for name, figs in per.items():
            mean = {k: float(np.mean([f[k] for f in figs])) for k in figs[0]}
            walked = report.walking_distance_m
            mean["path_ratio"] = mean["path_m"] / walked if walked else float("nan")
            mean["speed"] = mean["path_m"] / report.walking_time_s if report.walking_time_s else float("nan")
            row[f"{label}/{name}"] = mean
    return row


def summarize(rows: List[Dict[str, object]], labels: Sequence[str]) -> List[str]:
    lines = ["| recording | model | output | swing cm/s | stance cm/s | agreement % | drift cm | root path m "
             "| insoles m | ratio | speed m/s (insoles) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        for label in labels:
            for name in ("raw", "stage", "stage+ins"):
                f = row[f"{label}/{name}"]
                assert isinstance(f, dict)
                lines.append(f"| {row['file']} | {label} | {name} | {f['swing_cm_s']:.0f} | {f['stance_cm_s']:.1f} | "
                             f"{f['agreement']:.1f} | {f['drift_cm']:.1f} | {f['path_m']:.2f} | "
                             f"{row['insoles_m']:.2f} | {f['path_ratio']:.2f} | {f['speed']:.2f} "
                             f"({row['insoles_speed']:.2f}) |")
    for label in labels:
        for output in ("stage+ins", "stage"):
            for row in rows:
                if row["pace"] != "normal":
                    continue
                f = row[f"{label}/{output}"]
                assert isinstance(f, dict)
                checks = [("swing speed >= 150 cm/s", f["swing_cm_s"] >= SWING_TARGET),
                          ("agreement >= 75 %", f["agreement"] >= AGREE_TARGET),
                          ("drift <= 5 cm", f["drift_cm"] <= DRIFT_TARGET),
                          ("root path within 15 %", abs(f["path_ratio"] - 1.0) <= PATH_TOLERANCE)]
                verdicts = ", ".join(f"{n}: {'PASS' if ok else 'MISS'}" for n, ok in checks)
                lines.append(f"{label} {output} on {row['file']}: {verdicts}")
            paced = sorted((PACES.index(str(r["pace"])), r) for r in rows if r["pace"] in PACES)
            if len(paced) >= 2:
                speeds = [r[f"{label}/{output}"]["speed"] for _, r in paced]  # type: ignore[index]
                ordered = all(a < b for a, b in zip(speeds, speeds[1:]))
                names = " < ".join(f"{r['pace']} {s:.2f} m/s" for (_, r), s in zip(paced, speeds))
                lines.append(f"{label} {output} pace ranking: {names}: {'PASS' if ordered else 'MISS'}")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(default_model_path()))
    p.add_argument("--baseline", help="a second bundle measured beside --model")
    p.add_argument("--recordings", default=str(REPO.parent / "shared" / "recordings"))
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--threads", type=int)
    p.add_argument("--seam-blend", type=int, default=DEFAULT_SEAM_BLEND, metavar="FRAMES",
                   help=f"window seams blended as the command line does (default {DEFAULT_SEAM_BLEND}; 0: off)")
    p.add_argument("--json")
    args = p.parse_args(argv)
    files = [f for f in sorted(Path(args.recordings).glob("*.txt")) if not f.name.startswith("LICENSE")]
    if not files:
        print(f"real_walks: no OpenGo exports (*.txt) in {args.recordings}: pass --recordings DIR", file=sys.stderr)
        return 2
    models = {"model": load_model(args.model, threads=args.threads)}
    if args.baseline:
        models["baseline"] = load_model(args.baseline, threads=args.threads)
    rows = [recording_row(models, f, args.steps, args.seeds, args.seam_blend) for f in files]
    lines = summarize(rows, list(models))
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "summary": lines}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
