"""Labels on disk: one HDF5 file with the candidates' memory ids and every sub-score, and the
provenance that makes them reproducible (memory fingerprint and keys digest, K, producer,
evaluator version). Written to a temporary sibling and renamed into place."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from trajmem.errors import ConfigError
from trajmem.storage import atomic

from .pdm import FIELDS

FORMAT = "trajmem-labels"
VERSION = 1


@dataclass
class LabelSet:
    """``scene (B,)`` names, ``t (B,)`` time indices, ``ids (B, K)`` memory ids, ``rank (B, K)``,
    ``candidates (B, K, 8, 3)``, sub-scores ``(B, K)`` per field, ``human`` sub-scores ``(B,)``
    per field, and ``provenance``."""

    scene: np.ndarray
    t: np.ndarray
    ids: np.ndarray
    candidates: np.ndarray
    scores: dict[str, np.ndarray]
    human: dict[str, np.ndarray]
    provenance: dict[str, Any]

    def save(self, path: str | Path) -> Path:
        path = Path(path)

        def write(tmp: Path) -> None:
            with h5py.File(tmp, "w") as f:
                f.create_dataset("scene", data=np.array(self.scene, dtype=h5py.string_dtype()))
                f.create_dataset("t", data=self.t)
                f.create_dataset("ids", data=self.ids)
                f.create_dataset("candidates", data=self.candidates, compression="gzip")
                for k, v in self.scores.items():
                    f.create_dataset(f"scores/{k}", data=v)
                for k, v in self.human.items():
                    f.create_dataset(f"human/{k}", data=v)
                f.attrs["format"] = FORMAT
                f.attrs["version"] = VERSION
                f.attrs["provenance"] = json.dumps(self.provenance, sort_keys=True)

        atomic.write_file(path, write)
        return path

    @staticmethod
    def load(path: str | Path) -> LabelSet:
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"no label file at {str(path)!r}")
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                raise ConfigError(f"{str(path)!r} is not a trajmem label file")
            return LabelSet(
                scene=np.array([s.decode() if isinstance(s, bytes) else s for s in f["scene"][()]]),
                t=f["t"][()],
                ids=f["ids"][()],
                candidates=f["candidates"][()],
                scores={k: f[f"scores/{k}"][()] for k in FIELDS if f"scores/{k}" in f},
                human={k: f[f"human/{k}"][()] for k in FIELDS if f"human/{k}" in f},
                provenance=json.loads(f.attrs["provenance"]),
            )
