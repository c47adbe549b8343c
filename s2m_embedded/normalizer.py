"""The authors' z-score normalizer (docs/authors-model.md §1): insole features and poses in and out of model units."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict

import numpy as np

F32 = np.float32


@dataclass(frozen=True)
class Normalizer:
    id: int
    poses_mean: np.ndarray  # [66]
    poses_std: np.ndarray  # [66]
    insoles_mean: np.ndarray  # [50]
    insoles_std: np.ndarray  # [50]

    @classmethod
    def from_manifest(cls, m: Dict[str, Any]) -> Normalizer:
        arr = {k: np.asarray(m[k], F32) for k in ("poses_mean", "poses_std", "insoles_mean", "insoles_std")}
        return cls(id=int(m["id"]), **arr)

    def normalize_insole(self, raw: np.ndarray) -> np.ndarray:
        """[..., 50] dataset units -> model units."""
        return ((np.asarray(raw, F32) - self.insoles_mean) / self.insoles_std).astype(F32)

    def denormalize_poses(self, x: np.ndarray) -> np.ndarray:
        """[..., 66] model units -> metres (root displacement, then 21 root-relative joints)."""
        return (np.asarray(x, F32) * self.poses_std + self.poses_mean).astype(F32)
