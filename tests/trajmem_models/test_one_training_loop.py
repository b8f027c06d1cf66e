"""Every training stage (the Stage-1 encoder, the intent predictor, the scorer, the gate) goes
through the one loop, trajmem.training.fit: their training states have one schema."""

from __future__ import annotations

import numpy as np
import pytest

import trajmem

torch = pytest.importorskip("torch", reason="trajmem_models needs torch")
pytest.importorskip("shapely")

from trajmem import torch_runtime as rt  # noqa: E402
from trajmem.encoders import TrajectoryEncoderConfig  # noqa: E402
from trajmem.encoders.training import TrainConfig, train_autoencoder  # noqa: E402
from trajmem_models.intent import IntentConfig  # noqa: E402
from trajmem_models.scorer import (  # noqa: E402
    ScorerConfig,
    SelectionData,
    SelectionTrainConfig,
    train_gate,
    train_scorer,
)
from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent  # noqa: E402


def test_every_stage_writes_a_state_of_one_schema(tmp_path):
    """The Stage-1 encoder, the intent predictor, the scorer and the gate go through the same
    loop: their training states hold the same fields (no ``best`` here, ``best_state`` there)."""
    pytest.importorskip("shapely")

    s = trajmem.synth.generate(40, seed=42)
    tiny = TrajectoryEncoderConfig.small(width=16, heads=2, depth=1, decoder_depth=1)
    train_autoencoder(s.future, s.future[:8], config=tiny, run_dir=tmp_path / "encoder", progress=False,
                      train_config=TrainConfig(epochs=1, batch_size=16, max_steps=1, amp="off"))  # fmt: skip

    class Enc:
        fingerprint, latent_dim = "sha256:" + "e" * 64, 12

        def encode(self, traj):
            return np.repeat(np.asarray(traj, np.float32)[..., :3], 4, axis=-1)

    cfg = IntentConfig.small(width=16, depth=1, heads=2, scene_dim=8, latent_dim=12, use_images=False)
    samples = IntentSamples([str(i) for i in range(40)], s.history, s.command.argmax(1), s.future)
    train_intent(samples, np.arange(32), np.arange(32, 40), trajectory_encoder=Enc(), config=cfg,
                 train_config=IntentTrainConfig(steps=1, amp="off"), run_dir=tmp_path / "intent",
                 progress=False)  # fmt: skip
    gen = torch.Generator().manual_seed(42)
    labels = {f: torch.rand(6, 5, generator=gen) for f in ("nc", "dac", "ttc", "c", "ep", "pdms")}
    data = SelectionData(torch.randn(6, 5, 8, 3, generator=gen), labels, torch.rand(6, generator=gen) * 10,
                         torch.zeros(6, dtype=torch.long), torch.randn(6, 3, 8, generator=gen))  # fmt: skip
    one = SelectionTrainConfig(steps=1, batch_size=4, set_size=(2, 4))
    scorer, _ = train_scorer(data, data, cfg=ScorerConfig(scene_dim=8, width=16, depth=1, heads=2), tc=one,
                             run_dir=tmp_path / "scorer", progress=False)  # fmt: skip
    train_gate(scorer, data, data, tc=one, run_dir=tmp_path / "gate", progress=False)
    fields = {}
    for name in ("encoder", "intent", "scorer", "gate"):
        state = rt.load_state(rt.latest_state(tmp_path / name), restore_rng=False)
        fields[name] = set(state)
        assert state["stage"] == f"train-{name}" and state["precision"] == "float32"
    assert len({frozenset(f) for f in fields.values()}) == 1, fields
    assert {"model", "optimizer", "best_state", "best", "history", "train_config"} <= fields["gate"]
