"""The scene scorer and the feasibility gate (what each reads and predicts: the package
docstring, :mod:`trajmem_models.scorer`), and their safetensors + JSON checkpoints."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from trajmem.errors import ConfigError, ShapeError
from trajmem.storage import atomic

from .geometry import GEOMETRY_FEATURES, GeometryContext

HEADS = ("nc", "dac", "ttc", "c", "ep")


@dataclass
class SelectionContext:
    """What the scorer and gate see besides the candidates: ``speed (B,)`` m/s, ``command
    (B,)`` int, ``scene (B, N, D)`` scene tokens (torch); ``safety``: the live agents for a
    :class:`~trajmem_models.safety.SafetyFilter` gate (a ``SafetyContext``), if one is used;
    ``geometry``: for a scorer with ``ScorerConfig(geometry=True)``, a
    :class:`~.geometry.GeometryContext` (the features computed for whatever candidates are
    scored) or the features themselves, ``(B, K, len(GEOMETRY_FEATURES))``."""

    speed: Any
    command: Any
    scene: Any
    safety: Any = None
    geometry: Any = None


#: ``"decoder"``: ``depth`` blocks of candidate self-attention + cross-attention to the scene
#: (``heads`` heads each), one linear head per metric. ``"single-head"``: one cross-attention of
#: a single head from each candidate to the scene tokens (no attention across candidates: each
#: is scored on its own, as a trajectory-level scorer), a feed-forward block, and a separate
#: two-layer MLP head per metric — our reading of the single-head layout the Auto-JEPA paper
#: takes from CLOVER (arXiv 2605.15120), whose layout details were not available to us.
SCORER_LAYOUTS = ("decoder", "single-head")


@dataclass(frozen=True)
class ScorerConfig:
    scene_dim: int = 128
    width: int = 128
    depth: int = 2
    heads: int = 4
    dropout: float = 0.1
    horizon: int = 8
    layout: str = "decoder"
    #: the candidate's retrieval cosine as an input (the retrieval prior; GTRS, Hydra-MDP)
    prior: bool = False
    #: an imitation logit (Hydra-MDP, GTRS): trained towards ``softmax(−L2 / σ)`` over the set,
    #: the L2 distance of each candidate to the logged future (:func:`~.losses.scorer_loss`)
    imitation: bool = False
    #: per-candidate geometry against the agents' forecasts and the drivable area as an input
    #: (:mod:`.geometry`; beyond the paper)
    geometry: bool = False

    @property
    def outputs(self) -> tuple[str, ...]:
        """The logits in order: NC, DAC, TTC, C, EP, [``"imitation"``,] ``"pdms"`` (the aggregate,
        always last)."""
        return (*HEADS, *(("imitation",) if self.imitation else ()), "pdms")

    def __post_init__(self) -> None:
        if self.layout not in SCORER_LAYOUTS:
            raise ConfigError(f"scorer layout must be one of {SCORER_LAYOUTS}, got {self.layout!r}")
        for name in ("scene_dim", "width", "depth", "heads", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"scorer {name} must be a positive integer, got {v!r}")
        if self.layout == "decoder" and self.width % self.heads:
            raise ConfigError(f"scorer width {self.width} must be divisible by heads {self.heads}")


def _candidate_inputs(traj: torch.Tensor) -> torch.Tensor:
    """``(B, K, 8, 3)`` → ``(B, K, 32)``: x/64, y/64, cos and sin of the heading."""
    xy = traj[..., :2] / 64.0
    h = traj[..., 2:3]
    return torch.cat([xy, torch.cos(h), torch.sin(h)], -1).flatten(2)


class _PerMetricHeads(nn.Module):
    """One two-layer MLP per output: ``(..., width)`` → ``(..., n)``."""

    def __init__(self, width: int, n: int) -> None:
        super().__init__()
        self.mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, 1)) for _ in range(n)
        )

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return torch.cat([m(f) for m in self.mlps], dim=-1)


def kinematic_features(traj: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """The gate's 7 features ``(B, K, 7)``: ego speed, first two candidate speeds, signed and
    absolute initial speed mismatch, two finite-difference accelerations (SI units / 10)."""
    p = torch.cat([torch.zeros_like(traj[..., :1, :2]), traj[..., :2, :2]], dim=-2)
    v = torch.linalg.vector_norm(p[..., 1:, :] - p[..., :-1, :], dim=-1) / 0.5  # (B, K, 2)
    ego = speed[:, None].expand_as(v[..., 0])
    mism = v[..., 0] - ego
    feats = [ego, v[..., 0], v[..., 1], mism, mism.abs(), mism / 0.5, (v[..., 1] - v[..., 0]) / 0.5]
    return torch.stack(feats, -1) / 10.0


class SceneScorer(nn.Module):
    """``score(candidates, context)`` → ``(B, K)`` predicted PDMS (a ``trajmem.Reranker``)."""

    def __init__(self, cfg: ScorerConfig = ScorerConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        n_in = 4 * cfg.horizon + int(cfg.prior) + (len(GEOMETRY_FEATURES) if cfg.geometry else 0)
        self.cand = nn.Sequential(nn.Linear(n_in, w), nn.GELU(), nn.Linear(w, w))
        self.ego_adapter = nn.Sequential(nn.Linear(1 + 4, w), nn.GELU(), nn.Linear(w, w))
        self.scene_in = nn.Sequential(nn.LayerNorm(cfg.scene_dim), nn.Linear(cfg.scene_dim, w))
        self.norm = nn.LayerNorm(w)
        self.heads: nn.Module
        if cfg.layout == "decoder":
            layer = nn.TransformerDecoderLayer(
                w, cfg.heads, 4 * w, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
            )
            self.blocks = nn.TransformerDecoder(layer, cfg.depth)
            self.heads = nn.Linear(w, len(cfg.outputs))
        else:
            self.q_norm = nn.LayerNorm(w)
            self.cross = nn.MultiheadAttention(w, 1, dropout=cfg.dropout, batch_first=True)
            self.ff = nn.Sequential(
                nn.LayerNorm(w), nn.Linear(w, 4 * w), nn.GELU(), nn.Dropout(cfg.dropout), nn.Linear(4 * w, w)
            )
            self.heads = _PerMetricHeads(w, len(cfg.outputs))

    def features(
        self, traj: torch.Tensor, ctx: SelectionContext, prior: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Candidate features ``(B, K, width)`` after the attention blocks; ``prior (B, K)``:
        the candidates' retrieval cosines (required when ``cfg.prior``, else ignored)."""
        dev = traj.device
        speed = torch.as_tensor(ctx.speed, dtype=torch.float32, device=dev)
        command = torch.as_tensor(ctx.command, device=dev).long()
        if traj.dim() != 4 or traj.shape[-2:] != (self.cfg.horizon, 3):
            raise ShapeError(f"candidates must be (B, K, {self.cfg.horizon}, 3), got {tuple(traj.shape)}")
        if speed.shape != (len(traj),) or not torch.isfinite(speed).all():
            raise ConfigError(
                f"context speed must be (B,) = ({len(traj)},) finite m/s, got {tuple(speed.shape)}"
            )
        if command.shape != (len(traj),) or (command < 0).any() or (command > 3).any():
            raise ConfigError(f"context command must be (B,) ints in 0..3, got {command.tolist()}")
        cmd = F.one_hot(command, 4).float()
        ego = self.ego_adapter(torch.cat([speed[:, None] / 10.0, cmd], -1))
        inp = _candidate_inputs(traj)
        if self.cfg.prior:
            if prior is None or tuple(prior.shape) != tuple(traj.shape[:2]):
                got = None if prior is None else tuple(prior.shape)
                raise ShapeError(
                    "this scorer reads the retrieval prior: need (B, K) = "
                    f"{tuple(traj.shape[:2])} cosines, got {got}"
                )
            inp = torch.cat([inp, torch.as_tensor(prior, dtype=inp.dtype, device=dev)[..., None]], -1)
        if self.cfg.geometry:
            inp = torch.cat([inp, self._geometry(traj, ctx).to(device=dev, dtype=inp.dtype)], -1)
        x = self.cand(inp) + ego[:, None]
        mem = self.scene_in(torch.as_tensor(ctx.scene, device=dev).float())
        if self.cfg.layout == "decoder":
            return self.norm(self.blocks(x, mem))
        q = self.q_norm(x)
        x = x + self.cross(q, mem, mem, need_weights=False)[0]
        return self.norm(x + self.ff(x))

    @staticmethod
    def _geometry(traj: torch.Tensor, ctx: SelectionContext) -> torch.Tensor:
        g = ctx.geometry
        want = (*traj.shape[:2], len(GEOMETRY_FEATURES))
        if isinstance(g, GeometryContext):
            return torch.from_numpy(g.features(traj.detach().cpu().numpy()))
        if g is None or tuple(g.shape) != want:
            got = None if g is None else tuple(g.shape)
            raise ShapeError(
                "this scorer reads the candidates' geometry: need a GeometryContext or "
                f"{want} features in context.geometry, got {got}"
            )
        return torch.as_tensor(g)

    def forward(
        self, traj: torch.Tensor, ctx: SelectionContext, prior: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits (B, K, n), features (B, K, width))``; logits of ``cfg.outputs`` (NC, DAC, TTC,
        C, EP, [imitation,] aggregate)."""
        f = self.features(traj, ctx, prior)
        return self.heads(f), f

    def prior_of(self, candidates: Any, device: Any) -> torch.Tensor | None:
        """The retrieval cosines ``(B, K)`` of a search result when this scorer reads them."""
        if not self.cfg.prior:
            return None
        return torch.as_tensor(np.asarray(candidates.scores), dtype=torch.float32, device=device)

    @torch.no_grad()
    def metric_probabilities(self, candidates: Any, context: SelectionContext) -> dict[str, np.ndarray]:
        """Per-metric probabilities ``{name: (B, K)}`` of NC, DAC, TTC, C, EP and ``"pdms"``
        (the aggregate) — the inputs of :func:`trajmem.gating.fuse_scores` — and, with
        ``cfg.imitation``, ``"imitation"``: the softmax of the imitation logits over the set (its
        log differs from the logit by one constant per set, so a choice made on it does not
        depend on the other candidates)."""
        self.eval()
        dev = next(self.parameters()).device
        traj = torch.as_tensor(np.asarray(candidates.trajectories), dtype=torch.float32, device=dev)
        logits = self(traj, context, self.prior_of(candidates, dev))[0]
        p = torch.sigmoid(logits)
        out = {}
        for i, name in enumerate(self.cfg.outputs):
            v = torch.softmax(logits[..., i].double(), dim=-1) if name == "imitation" else p[..., i]
            out[name] = v.cpu().numpy().astype(np.float64)
        return out

    @torch.no_grad()
    def score(self, candidates: Any, context: SelectionContext) -> np.ndarray:
        self.eval()
        dev = next(self.parameters()).device
        traj = torch.as_tensor(np.asarray(candidates.trajectories), dtype=torch.float32, device=dev)
        logits, _ = self(traj, context, self.prior_of(candidates, dev))
        return torch.sigmoid(logits[..., -1]).cpu().numpy().astype(np.float64)


class FeasibilityGate(nn.Module):
    """``failure_probability(candidates, context)`` → ``(B, K)`` (a ``trajmem.Gate``), on the
    frozen features of a trained scorer. ``across_candidates`` (the paper's): self-attention
    across the candidate set; ``False``: a per-candidate MLP, so a candidate's probability does
    not depend on the other candidates (nor on K)."""

    def __init__(
        self,
        scorer: SceneScorer,
        hidden: int = 256,
        heads: int = 4,
        dropout: float = 0.1,
        across_candidates: bool = True,
    ) -> None:
        super().__init__()
        self.scorer = scorer
        self.across_candidates = bool(across_candidates)
        for p in self.scorer.parameters():
            p.requires_grad_(False)
        self.inp = nn.Linear(scorer.cfg.width + 7, hidden)
        layer = nn.TransformerEncoderLayer(
            hidden, heads, 2 * hidden, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.attn: nn.Module
        if self.across_candidates:
            self.attn = nn.TransformerEncoder(layer, 1, enable_nested_tensor=False)
        else:
            self.attn = nn.Sequential(nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, hidden), nn.GELU())
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, 1))

    def forward(
        self, traj: torch.Tensor, ctx: SelectionContext, prior: torch.Tensor | None = None
    ) -> torch.Tensor:
        self.scorer.eval()
        with torch.no_grad():
            f = self.scorer.features(traj, ctx, prior)
        kin = kinematic_features(traj, torch.as_tensor(ctx.speed, dtype=torch.float32, device=traj.device))
        return self.out(self.attn(self.inp(torch.cat([f, kin], -1))))[..., 0]  # logits (B, K)

    @torch.no_grad()
    def failure_probability(self, candidates: Any, context: SelectionContext) -> np.ndarray:
        self.eval()
        dev = next(self.parameters()).device
        traj = torch.as_tensor(np.asarray(candidates.trajectories), dtype=torch.float32, device=dev)
        prior = self.scorer.prior_of(candidates, dev)
        return torch.sigmoid(self(traj, context, prior)).cpu().numpy().astype(np.float64)


def save_module(module: nn.Module, directory: str | Path, meta: dict[str, Any]) -> Path:
    """safetensors weights + JSON config (no pickle)."""
    from safetensors.torch import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    weights = {k: v.contiguous() for k, v in module.state_dict().items()}
    atomic.write_file(d / "model.safetensors", lambda p: save_file(weights, str(p)))
    atomic.write_text(d / "config.json", json.dumps(meta, indent=1, default=str))
    return d


def load_scorer(directory: str | Path) -> SceneScorer:
    from safetensors.torch import load_file

    d = Path(directory)
    if not (d / "config.json").exists():
        raise ConfigError(f"{str(d)!r} is not a scorer checkpoint")
    meta = json.loads((d / "config.json").read_text())
    model = SceneScorer(ScorerConfig(**meta["config"]))
    model.load_state_dict(load_file(str(d / "model.safetensors")))
    return model


def load_gate(directory: str | Path, scorer: SceneScorer) -> FeasibilityGate:
    """A gate saved by :func:`save_module` on top of ``scorer`` (its frozen features)."""
    from safetensors.torch import load_file

    d = Path(directory)
    if not (d / "config.json").exists() or not (d / "model.safetensors").exists():
        raise ConfigError(f"{str(d)!r} is not a gate checkpoint (config.json + model.safetensors)")
    meta = json.loads((d / "config.json").read_text())
    gate = FeasibilityGate(
        scorer,
        hidden=int(meta.get("hidden", 256)),
        across_candidates=bool(meta.get("across_candidates", True)),
    )
    gate.load_state_dict(load_file(str(d / "model.safetensors")))
    return gate
