"""The Auto-JEPA retrieval planner as a NAVSIM agent (``navsim.agents.abstract_agent.AbstractAgent``).

``forward`` runs the paper's pipeline on a batch of NAVSIM features: the four ``cam_f0`` frames
through the frozen V-JEPA 2 backbone, the intent predictor (history, command, scene tokens) →
a latent ``(8, D)`` in the Stage-1 trajectory encoder's space → exact top-K search of the
trajectory memory → scene scorer and feasibility gate → gated argmax (:func:`trajmem.select`) →
``{"trajectory": (B, 8, 3)}`` in NAVSIM's rear-axle frame, with the predicted ``latent``.

Training inside NAVSIM (``run_training.py agent=auto_jepa_agent``): ``compute_loss`` is the
paper's intent loss (0.1·SmoothL1 + 2·(1 − cos) + InfoNCE τ 0.07) between the predicted latent
and the frozen encoder's latent of the target trajectory; ``get_optimizers`` trains the
predictor only (AdamW, the paper's Stage-2 lr 1e-5 and weight decay 0.05). The backbone, the
trajectory encoder and the memory stay frozen.

Checkpoints are trajmem's own (safetensors + JSON, no pickle): the V-JEPA 2 backbone (a local
Hugging Face directory or checkpoint name), the Stage-1 encoder directory, the intent-predictor
directory, the memory file, and optionally scorer and gate directories. ``initialize()`` loads
them and checks that they belong together: the memory and the predictor live in the encoder's
space (fingerprints), the predictor was trained on this backbone's tokens, the scorer reads
tokens of the backbone's width. Build the memory from navtrain only
(:func:`trajmem.data.from_navsim_scenes`), never from the split you evaluate on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from navsim.agents.abstract_agent import AbstractAgent
from navsim.common.dataclasses import AgentInput, SensorConfig
from navsim.common.dataclasses import Scene as NavsimScene
from navsim.planning.training.abstract_feature_target_builder import (
    AbstractFeatureBuilder,
    AbstractTargetBuilder,
)
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

import trajmem
from trajmem.errors import ConfigError, FingerprintMismatchError, ShapeError

from ..backbones import VJEPA2Backbone, preprocess_frames
from ..intent import IntentPredictor
from ..losses import intent_loss
from ..planner import RetrievalPlanner
from ..scorer import SelectionContext

HISTORY_FRAMES = (0, 1, 2, 3)  # NAVSIM's four history frames, t−1.5 … t


@dataclass(frozen=True)
class AgentCheckpoints:
    """Where the parts of the agent live. ``backbone``: a local V-JEPA 2 directory or a checkpoint
    name in the local Hugging Face cache (e.g. ``facebook/vjepa2-vitl-fpc64-256``)."""

    backbone: str
    encoder: str
    predictor: str
    memory: str
    scorer: str | None = None
    gate: str | None = None


class AutoJEPAFeatureBuilder(AbstractFeatureBuilder):
    """NAVSIM ``AgentInput`` → ``camera (4, 3, S, S)`` preprocessed ``cam_f0`` frames (oldest
    first), ``history (4, 3)`` ego poses in the current rear-axle frame, ``command ()`` int,
    ``speed ()`` m/s, ``velocity (2,)``, ``acceleration (2,)`` (ego frame)."""

    def __init__(self, crop_size: int = 256) -> None:
        self.crop_size = int(crop_size)

    def get_unique_name(self) -> str:
        return "auto_jepa_features"

    def compute_features(self, agent_input: AgentInput) -> dict[str, torch.Tensor]:
        if len(agent_input.ego_statuses) != 4 or len(agent_input.cameras) != 4:
            raise ShapeError(
                f"AutoJEPAAgent needs NAVSIM's 4 history frames, got {len(agent_input.ego_statuses)} ego "
                f"statuses and {len(agent_input.cameras)} camera sets"
            )
        images = []
        for i, cams in enumerate(agent_input.cameras):
            img = cams.cam_f0.image
            if img is None:
                raise ConfigError(
                    f"history frame {i} has no cam_f0 image: the sensor config must load cam_f0"
                )
            images.append(np.asarray(img))
        frames = np.stack(images)[None]  # (1, 4, H, W, 3)
        history = np.stack([np.asarray(s.ego_pose, np.float32) for s in agent_input.ego_statuses])
        now = agent_input.ego_statuses[-1]
        command = np.asarray(now.driving_command).reshape(-1)
        if command.shape != (4,):
            raise ShapeError(f"driving_command must be NAVSIM's one-hot of 4, got {command.tolist()}")
        velocity = np.asarray(now.ego_velocity, np.float32).reshape(2)
        return {
            "camera": preprocess_frames(frames, crop_size=self.crop_size)[0],
            "history": torch.as_tensor(history),
            "command": torch.tensor(int(np.argmax(command))),
            "speed": torch.tensor(float(np.hypot(*velocity)), dtype=torch.float32),
            "velocity": torch.as_tensor(velocity),
            "acceleration": torch.as_tensor(np.asarray(now.ego_acceleration, np.float32).reshape(2)),
        }


class TrajectoryTargetBuilder(AbstractTargetBuilder):
    """NAVSIM ``Scene`` → ``trajectory (8, 3)``: the logged future in the rear-axle frame."""

    def __init__(self, trajectory_sampling: TrajectorySampling) -> None:
        self._sampling = trajectory_sampling

    def get_unique_name(self) -> str:
        return "trajectory_target"

    def compute_targets(self, scene: NavsimScene) -> dict[str, torch.Tensor]:
        fut = scene.get_future_trajectory(num_trajectory_frames=self._sampling.num_poses)
        return {"trajectory": torch.as_tensor(np.asarray(fut.poses, np.float32))}


class _FixedQuery:
    """A QueryProducer that hands the planner a query made beforehand."""

    def __init__(self, query: trajmem.Query) -> None:
        self.query = query

    def produce(self, batch: Any) -> trajmem.Query:
        return self.query


class AutoJEPAAgent(AbstractAgent):
    """The retrieval planner in NAVSIM (see the module text). Either give ``checkpoints`` (loaded
    by :meth:`initialize`, as NAVSIM's scripts call it) or the parts themselves
    (:meth:`from_parts`)."""

    def __init__(
        self,
        checkpoints: AgentCheckpoints | dict[str, Any] | None = None,
        *,
        k: int = 300,
        tau: float = 0.2,
        lr: float = 1e-5,
        weight_decay: float = 0.05,
        trajectory_sampling: TrajectorySampling | None = None,
    ) -> None:
        super().__init__(trajectory_sampling or TrajectorySampling(time_horizon=4, interval_length=0.5))
        if isinstance(checkpoints, dict):
            checkpoints = AgentCheckpoints(**checkpoints)
        if self._trajectory_sampling.num_poses != 8 or self._trajectory_sampling.interval_length != 0.5:
            raise ConfigError(
                "AutoJEPAAgent plans 8 poses at 0.5 s (the memory's trajectories), got "
                f"{self._trajectory_sampling.num_poses} at {self._trajectory_sampling.interval_length} s"
            )
        self.checkpoints = checkpoints
        self.k, self.tau, self.lr, self.weight_decay = int(k), float(tau), float(lr), float(weight_decay)
        self.parts: dict[str, Any] | None = None
        self.predictor_model: torch.nn.Module | None = None
        self.backbone_model: torch.nn.Module | None = None

    # -- building -----------------------------------------------------------------------------
    @classmethod
    def from_parts(
        cls,
        *,
        backbone: Any,
        encoder: Any,
        predictor: IntentPredictor,
        memory: trajmem.TrajectoryMemory,
        scorer: Any = None,
        gate: Any = None,
        **kw: Any,
    ) -> AutoJEPAAgent:
        agent = cls(None, **kw)
        agent._bind(backbone, encoder, predictor, memory, scorer, gate)
        return agent

    def _bind(self, backbone, encoder, predictor, memory, scorer, gate) -> None:
        fp = encoder.fingerprint
        if memory.fingerprint != fp:
            raise FingerprintMismatchError(
                f"the memory was built by encoder {memory.fingerprint}, the agent's encoder is {fp}: "
                "rebuild the memory with this encoder"
            )
        predictor.check_space(fp)
        if (
            predictor.backbone_fingerprint is not None
            and predictor.backbone_fingerprint != backbone.fingerprint
        ):
            raise FingerprintMismatchError(
                f"the intent predictor was trained on backbone {predictor.backbone_fingerprint}, "
                f"not on {backbone.fingerprint}"
            )
        if predictor.config.use_images and predictor.config.scene_dim != backbone.token_dim:
            raise ConfigError(
                f"the predictor reads {predictor.config.scene_dim}-d scene tokens, the backbone gives "
                f"{backbone.token_dim}-d"
            )
        for name, part in (("scorer", scorer), ("gate", gate)):
            dim = getattr(getattr(part, "cfg", None), "scene_dim", None)
            if dim is not None and dim != backbone.token_dim:
                raise ConfigError(
                    f"the {name} reads {dim}-d scene tokens, the backbone gives {backbone.token_dim}-d"
                )
        self.parts = {
            "backbone": backbone,
            "encoder": encoder,
            "predictor": predictor,
            "memory": memory,
            "scorer": scorer,
            "gate": gate,
        }
        self._planner(None)  # checks k, tau, scorer and gate once, here
        # registered submodules, so Lightning moves them to its device; the backbone stays frozen
        self.predictor_model = predictor.model
        self.backbone_model = backbone.model

    def train(self, mode: bool = True) -> AutoJEPAAgent:
        """As ``nn.Module.train``, but the frozen backbone always stays in eval mode."""
        super().train(mode)
        if self.backbone_model is not None:
            self.backbone_model.eval()
        return self

    # -- AbstractAgent ------------------------------------------------------------------------
    def name(self) -> str:
        return self.__class__.__name__

    def get_sensor_config(self) -> SensorConfig:
        """``cam_f0`` at the four history frames, nothing else."""
        cfg = {f: False for f in SensorConfig.__dataclass_fields__}
        cfg["cam_f0"] = list(HISTORY_FRAMES)  # type: ignore[assignment]
        return SensorConfig(**cfg)

    def initialize(self) -> None:
        """Load every part from :attr:`checkpoints` and check that they belong together."""
        if self.parts is not None:
            return
        c = self.checkpoints
        if c is None:
            raise ConfigError("AutoJEPAAgent needs checkpoints= (or build it with from_parts)")
        from trajmem.encoders import TrajectoryEncoder

        from ..scorer import load_gate, load_scorer

        paths = {}
        for name in ("encoder", "predictor", "memory", "scorer", "gate"):
            p = getattr(c, name)
            paths[name] = None if p is None else Path(p).expanduser()
            if p is not None and not paths[name].exists():  # type: ignore[union-attr]
                raise ConfigError(f"the agent's {name} checkpoint {str(p)!r} does not exist")
        if c.gate is not None and c.scorer is None:
            raise ConfigError("the gate reads the scorer's candidate features: give scorer= with gate=")
        local = Path(c.backbone).expanduser()
        backbone = VJEPA2Backbone.from_pretrained(str(local) if local.exists() else c.backbone)
        encoder = TrajectoryEncoder.load(paths["encoder"])
        predictor = IntentPredictor.load(paths["predictor"], trajectory_fingerprint=encoder.fingerprint)  # type: ignore[arg-type]
        memory = trajmem.TrajectoryMemory.load(paths["memory"])  # type: ignore[arg-type]
        scorer = load_scorer(paths["scorer"]) if paths["scorer"] else None
        gate = load_gate(paths["gate"], scorer) if paths["gate"] else None  # type: ignore[arg-type]
        self._bind(backbone, encoder, predictor, memory, scorer, gate)

    def get_feature_builders(self) -> list[AbstractFeatureBuilder]:
        crop = self.parts["backbone"].crop_size if self.parts else 256
        return [AutoJEPAFeatureBuilder(crop)]

    def get_target_builders(self) -> list[AbstractTargetBuilder]:
        return [TrajectoryTargetBuilder(self._trajectory_sampling)]

    def _ready(self) -> dict[str, Any]:
        if self.parts is None:
            raise ConfigError("call initialize() first (NAVSIM's scripts do)")
        return self.parts

    def _planner(self, query: trajmem.Query | None) -> RetrievalPlanner:
        """A planner for one batch's query (made per call: nothing shared between calls)."""
        p = self._ready()
        return RetrievalPlanner(
            _FixedQuery(query), p["memory"], k=min(self.k, len(p["memory"])), scorer=p["scorer"],  # type: ignore[arg-type]
            gate=p["gate"], tau=self.tau, exclude_column=None,
        )  # fmt: skip

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``latent (B, 8, D)`` always; ``trajectory (B, 8, 3)`` (and the chosen candidate's
        memory ``id``) outside training, through search → score → gate → select."""
        parts = self._ready()
        predictor = parts["predictor"]
        selecting = not self.training and (parts["scorer"] is not None or parts["gate"] is not None)
        scene = None
        if predictor.config.use_images or selecting:  # the scorer and gate read the tokens too
            with torch.no_grad():
                scene = parts["backbone"].tokens(features["camera"].float())
        latent = predictor.model(
            features["history"].float(),
            features["command"].long(),
            scene if predictor.config.use_images else None,
        )
        out = {"latent": latent}
        if self.training:
            return out
        query = trajmem.Query(latent.detach().float().cpu().numpy(), parts["encoder"].fingerprint)
        context = None
        if selecting:
            context = SelectionContext(
                speed=features["speed"].float().cpu().numpy(),
                command=features["command"].long().cpu().numpy(),
                scene=scene.cpu(),  # type: ignore[union-attr]
            )
        plan = self._planner(query).plan(None, context)
        out["trajectory"] = torch.as_tensor(np.asarray(plan.trajectory, np.float32))
        out["memory_id"] = torch.as_tensor(plan.id)
        return out

    def compute_loss(
        self,
        features: dict[str, torch.Tensor],
        targets: dict[str, torch.Tensor],
        predictions: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """The intent loss between the predicted latent and the frozen encoder's latent of the
        target trajectory (InfoNCE across the batch)."""
        parts = self._ready()
        target = torch.as_tensor(parts["encoder"].encode(targets["trajectory"].detach().cpu().numpy()))
        pred = predictions["latent"]
        loss, _ = intent_loss(pred.float(), target.to(pred.device))
        return loss

    def get_optimizers(self) -> torch.optim.Optimizer:
        """AdamW on the intent predictor only (the paper's Stage-2: lr 1e-5, weight decay 0.05)."""
        model = self._ready()["predictor"].model
        return torch.optim.AdamW(model.parameters(), lr=self.lr, weight_decay=self.weight_decay)
