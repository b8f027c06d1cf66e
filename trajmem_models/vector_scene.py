"""A vector scene encoder: agents and map around the ego as tokens, for data sets with boxes
instead of images. It implements the scene-token backbone protocol, so the scorer, the gate and
the intent predictor can all use it (trained with them; it is a small learned module).

Per scene time, in the ego frame: the ``max_agents`` nearest observed agents within ``radius``
m (x, y, cos h, sin h, vx, vy, length, width, type one-hot of 5, and their displacement over
the last 1 s), and the ``max_lanes`` nearest lane centre lines, each resampled to 10 points
(x, y) plus its direction and whether it has a lane polygon. Absent slots are zero with a valid
flag of 0. Coordinates are divided by ``radius``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import torch
from torch import nn

from trajmem.encoders.base import fingerprint_of
from trajmem.errors import ConfigError

from .scene.scene import Scene

TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST", "TRAFFIC_CONE", "TRAFFIC_BARRIER")
AGENT_FEATURES = 8 + len(TYPES) + 2 + 1
LANE_POINTS = 10
LANE_FEATURES = 2 * LANE_POINTS + 2 + 1


@dataclass(frozen=True)
class VectorSceneConfig:
    width: int = 128
    max_agents: int = 32
    max_lanes: int = 48
    radius: float = 50.0


def featurize(
    scene: Scene, t: int, cfg: VectorSceneConfig = VectorSceneConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """``(agents (max_agents, AGENT_FEATURES), lanes (max_lanes, LANE_FEATURES))`` float32."""
    r = cfg.radius
    ego = scene.ego[t]
    h0 = ego[2]
    c, s = np.cos(h0), np.sin(h0)
    ag = scene.agents[:, t]
    ok = np.isfinite(ag[:, 0])
    rel = scene.to_ego(t, np.nan_to_num(ag[:, :2]))
    dist = np.hypot(rel[:, 0], rel[:, 1])
    ok &= dist < r
    order = np.argsort(np.where(ok, dist, np.inf))[: cfg.max_agents]
    order = order[ok[order]]
    agents = np.zeros((cfg.max_agents, AGENT_FEATURES), np.float32)
    for j, a in enumerate(order):
        vx, vy = ag[a, 3], ag[a, 4]
        past = scene.agents[a, max(0, t - 10), :2]
        disp = scene.to_ego(t, ag[a, :2]) - scene.to_ego(t, past) if np.isfinite(past).all() else np.zeros(2)
        onehot = [float(scene.agent_type[a] == ty) for ty in TYPES]
        agents[j] = [
            rel[a, 0] / r,
            rel[a, 1] / r,
            np.cos(ag[a, 2] - h0),
            np.sin(ag[a, 2] - h0),
            (c * vx + s * vy) / 10,
            (-s * vx + c * vy) / 10,
            ag[a, 5] / 5,
            ag[a, 6] / 5,
            *onehot,
            disp[0] / 10,
            disp[1] / 10,
            1.0,
        ]
    lanes = np.zeros((cfg.max_lanes, LANE_FEATURES), np.float32)
    lines = scene.lane_lines
    if len(lines):
        d = shapely.distance(lines, shapely.points(ego[:2]))
        pick = [i for i in np.argsort(d)[: cfg.max_lanes] if d[i] < r]
        has_poly = [len(p) >= 3 for p in scene.lane_polygons]
        for j, i in enumerate(pick):
            ln = lines[i]
            pts = shapely.get_coordinates(
                shapely.line_interpolate_point(ln, np.linspace(0, 1, LANE_POINTS), normalized=True)
            )
            e = scene.to_ego(t, pts) / r
            direction = e[-1] - e[0]
            norm = np.linalg.norm(direction) or 1.0
            lanes[j] = [*e.ravel(), *(direction / norm), float(has_poly[i] if i < len(has_poly) else 0)]
            lanes[j, -1] = 1.0 if lanes[j, -1] else 0.5  # valid (0.5: no polygon in the source)
    return agents, lanes


class VectorSceneEncoder(nn.Module):
    """``tokens((agents (B, A, Fa), lanes (B, L, Fl)))`` → ``(B, A + L, width)``."""

    def __init__(self, cfg: VectorSceneConfig = VectorSceneConfig(), *, seed: int = 42) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.cfg = cfg
        w = cfg.width
        self.agent_mlp = nn.Sequential(nn.Linear(AGENT_FEATURES, w), nn.GELU(), nn.Linear(w, w))
        self.lane_mlp = nn.Sequential(nn.Linear(LANE_FEATURES, w), nn.GELU(), nn.Linear(w, w))
        self.type_emb = nn.Parameter(torch.randn(2, w) * 0.02)
        self.token_dim = w

    @property
    def identity(self) -> dict[str, Any]:
        return {"class": "VectorSceneEncoder", "config": asdict(self.cfg), "pretrained": False}

    @property
    def fingerprint(self) -> str:
        weights = {k: v.detach().float().numpy() for k, v in self.state_dict().items()}
        return fingerprint_of(json.loads(json.dumps(self.identity)), weights)

    def featurize(self, scene: Scene, times) -> tuple[torch.Tensor, torch.Tensor]:
        feats = [featurize(scene, int(t), self.cfg) for t in times]
        return torch.as_tensor(np.stack([f[0] for f in feats])), torch.as_tensor(
            np.stack([f[1] for f in feats])
        )

    def forward(self, agents: torch.Tensor, lanes: torch.Tensor) -> torch.Tensor:
        a = self.agent_mlp(agents) * agents[..., -1:].clamp(max=1.0) + self.type_emb[0]
        m = self.lane_mlp(lanes) * (lanes[..., -1:] > 0) + self.type_emb[1]
        return torch.cat([a, m], dim=1)

    def tokens(self, inputs: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        return self(*inputs)

    def save(self, directory: str | Path) -> Path:
        """``model.safetensors`` + ``config.json`` (no pickle), each written atomically
        (:func:`trajmem_models.scorer.save_module`)."""
        from .scorer.models import save_module

        meta = {
            "format": "trajmem-vector-scene-encoder",
            "config": asdict(self.cfg),
            "fingerprint": self.fingerprint,
        }
        return save_module(self, directory, meta)

    @classmethod
    def load(cls, directory: str | Path) -> VectorSceneEncoder:
        """An encoder written by :meth:`save`; refuses anything else by name."""
        from safetensors.torch import load_file

        d = Path(directory)
        if not (d / "config.json").exists() or not (d / "model.safetensors").exists():
            raise ConfigError(
                f"{str(d)!r} is not a vector scene encoder checkpoint (config.json + model.safetensors)"
            )
        meta = json.loads((d / "config.json").read_text())
        if meta.get("format") != "trajmem-vector-scene-encoder":
            raise ConfigError(f"{str(d)!r}: not a vector scene encoder checkpoint ({meta.get('format')!r})")
        enc = cls(VectorSceneConfig(**meta["config"]))
        enc.load_state_dict(load_file(str(d / "model.safetensors")))
        return enc
