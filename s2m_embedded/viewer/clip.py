"""A pose file (`.npz` or `.jsonl`, outputs.py) as the viewer page's clip: plain JSON numbers.

The page gets the reconstruction's joints, the ground truth's when the file has them (`s2m demo`'s
`joints`), the pose flags, the per-foot contact state (the contact stage's `contact`, else flag bits
3-6) and both insoles' 16 pressure cells when the file holds the insole frames (`insole` [F, 50]).
Every number is checked finite before it is sent: the page never has to cope with a NaN.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from firmware_bridge.features import PRESSURE, in_frame

from .. import bounded
from ..errors import S2MError
from ..outputs import FLAG_CONTACT_SHIFT

MAX_CLIP_BYTES = 1 << 30  # an hour of poses is ~60 MB as .npz; past this it is not a pose file
MAX_JSONL_LINES = 2_000_000
JOINTS = 22
# The 32 pressure columns of a 50-feature insole frame: left cells 1..16, then right cells 1..16.
PRESSURE_COLUMNS = np.r_[in_frame("L", PRESSURE), in_frame("R", PRESSURE)]
TRUTH_GAP_M = 1.0  # the ground truth is drawn this far to the side of the reconstruction


def contact_from_flags(flags: np.ndarray) -> np.ndarray:
    """[F, 4] uint8 L heel, L toe, R heel, R toe loaded, from the pose flags' bits 3-6."""
    f = np.asarray(flags, np.uint32)
    return np.stack([(f >> np.uint32(FLAG_CONTACT_SHIFT + i)) & np.uint32(1) for i in range(4)], -1).astype(np.uint8)


def _finite(path: Path, name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise S2MError(f"{path}: '{name}' holds {a.dtype} values, numbers expected")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a).reshape(len(a), -1).all(1))[0])
        raise S2MError(f"{path}: '{name}' has a non-finite value at frame {bad}; write the file again")
    return a


def _side_offset(joints: np.ndarray) -> List[float]:
    """Where the ground truth goes: TRUTH_GAP_M to the left of the overall direction of travel."""
    travel = joints[-1, 0] - joints[0, 0]
    d = np.array([travel[0], travel[2]], np.float64)
    if np.hypot(*d) < 0.5:
        return [TRUTH_GAP_M, 0.0, 0.0]
    d /= np.hypot(*d)
    return [round(float(d[1] * TRUTH_GAP_M), 4), 0.0, round(float(-d[0] * TRUTH_GAP_M), 4)]


def _load_npz(path: Path) -> Dict[str, Any]:
    data = bounded.read_npz(path, MAX_CLIP_BYTES, "pose file", dtypes="biufU")
    if "global_joints" not in data:
        raise S2MError(f"{path}: no 'global_joints' array; give a pose file written by s2m replay, run or demo "
                       f"(has: {', '.join(sorted(data)) or 'nothing'})")
    joints = _finite(path, "global_joints", data["global_joints"]).astype(np.float32)
    if joints.ndim != 3 or joints.shape[1:] != (JOINTS, 3) or len(joints) == 0:
        raise S2MError(f"{path}: 'global_joints' has shape {list(joints.shape)}, [frames, 22, 3] expected")
    F = len(joints)
    out: Dict[str, Any] = {"joints": joints}

    def optional(name: str, shape: tuple) -> Optional[np.ndarray]:
        if name not in data:
            return None
        a = _finite(path, name, data[name])
        if a.shape != shape:
            raise S2MError(f"{path}: '{name}' has shape {list(a.shape)}, {list(shape)} expected (one per pose)")
        return a

    out["truth"] = optional("joints", (F, JOINTS, 3))
    flags = optional("flags", (F,))
    out["flags"] = np.zeros(F, np.uint32) if flags is None else flags.astype(np.uint32)
    contact = optional("contact", (F, 4))
    out["contact"] = (contact != 0).astype(np.uint8) if contact is not None else None
    insole = optional("insole", (F, 50))
    out["pressure"] = None if insole is None else insole[:, PRESSURE_COLUMNS].astype(np.float32)
    fps = data.get("fps")
    out["fps"] = float(fps) if fps is not None and fps.shape == () and fps.dtype.kind in "iuf" else 30.0
    return out


def _load_jsonl(path: Path) -> Dict[str, Any]:
    joints: List[Any] = []
    flags: List[int] = []
    contact: List[Any] = []
    with bounded.open_regular(path, MAX_CLIP_BYTES, "pose file") as f:
        for number, raw in enumerate(f, 1):
            if number > MAX_JSONL_LINES:
                raise S2MError(f"{path}: more than {MAX_JSONL_LINES} lines; not a pose file this viewer plays")
            if not raw.strip():
                continue
            try:
                rec = json.loads(raw)
                j = np.asarray(rec["joints"], np.float64)
                fl = int(rec.get("flags", 0))
                c = rec.get("contact")
            except (ValueError, KeyError, TypeError, AttributeError, RecursionError) as e:
                raise S2MError(f"{path}:{number}: not a pose line ({type(e).__name__}: {str(e)[:80]}); "
                               "give a .jsonl written by s2m replay or run") from None
            if j.shape != (JOINTS, 3) or not np.isfinite(j).all():
                raise S2MError(f"{path}:{number}: 'joints' must be 22 finite [x, y, z] triples")
            joints.append(j)
            flags.append(fl & 0xFFFFFFFF)
            contact.append(c if isinstance(c, list) and len(c) == 4 else None)
    if not joints:
        raise S2MError(f"{path}: no poses in it; give a .jsonl written by s2m replay or run")
    staged = all(c is not None for c in contact)
    return {"joints": np.asarray(joints, np.float32), "truth": None, "flags": np.asarray(flags, np.uint32),
            "contact": (np.asarray(contact, np.float64) != 0).astype(np.uint8) if staged else None,
            "pressure": None, "fps": 30.0}


def load_clip(path: Path) -> Dict[str, Any]:
    """The page's clip of a pose file (module docstring), or S2MError naming what is wrong."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        clip = _load_npz(path)
    elif suffix == ".jsonl":
        clip = _load_jsonl(path)
    else:
        raise S2MError(f"{path}: unknown pose file type {path.suffix or '(no extension)'!r}; give a .npz or .jsonl "
                       "written by s2m replay, run or demo")
    if clip["contact"] is None and clip["flags"].any():
        bits = contact_from_flags(clip["flags"])
        clip["contact"] = bits if bits.any() else None
    if not (np.isfinite(clip["fps"]) and 1 <= clip["fps"] <= 1000):
        clip["fps"] = 30.0
    return clip


def clip_json(clip: Dict[str, Any], name: str) -> bytes:
    """The clip as the JSON document the page fetches from /clip.json."""
    joints = clip["joints"]
    doc: Dict[str, Any] = {
        "name": name, "fps": clip["fps"], "frames": len(joints),
        "joints": np.round(joints.astype(np.float64), 4).reshape(-1).tolist(),
        "flags": clip["flags"].astype(np.int64).tolist(),
        "truth": None, "truth_offset": None, "contact": None, "pressure": None,
    }
    if clip["truth"] is not None:
        doc["truth"] = np.round(clip["truth"].astype(np.float64), 4).reshape(-1).tolist()
        doc["truth_offset"] = _side_offset(joints)
    if clip["contact"] is not None:
        doc["contact"] = clip["contact"].astype(np.int64).reshape(-1).tolist()
    if clip["pressure"] is not None:
        doc["pressure"] = np.round(clip["pressure"].astype(np.float64), 3).reshape(-1).tolist()
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
