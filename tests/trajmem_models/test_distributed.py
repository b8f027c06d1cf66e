"""Training ready for many processes and devices, checked on the CPU: two gloo processes give
the gradients of one process with their global batch, Stage-2 training resumes exactly, and
every training entry point takes one step with ``device="cpu"``."""

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs the models extra")

import trajmem  # noqa: E402
from trajmem import torch_runtime as rt  # noqa: E402
from trajmem_models.intent import IntentConfig, IntentPredictor  # noqa: E402
from trajmem_models.losses import intent_loss  # noqa: E402
from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent  # noqa: E402

CFG = IntentConfig.small(width=16, depth=1, heads=2, scene_dim=8, latent_dim=12, use_images=False)
B = 8


def _batch():
    g = torch.Generator().manual_seed(42)
    hist = torch.randn(B, 4, 3, generator=g)
    cmd = torch.randint(0, 4, (B,), generator=g)
    target = torch.randn(B, 8, 12, generator=g)
    return hist, cmd, target


def _grads(model, rows):
    hist, cmd, target = _batch()
    model.eval()  # no dropout: the two runs must see one function
    net = rt.wrap_ddp(model, "cpu")
    out = net(hist[rows], cmd[rows], None)
    intent_loss(out, target[rows])[0].backward()
    return {k: p.grad.detach().clone() for k, p in model.named_parameters() if p.grad is not None}


def _ddp_worker(rank, init, out):
    from safetensors.torch import save_file

    torch.distributed.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=2)
    assert rt.current_world() == rt.World(rank, 2)
    model = IntentPredictor.new(CFG, trajectory_fingerprint="fp", seed=42).model
    save_file(_grads(model, slice(4 * rank, 4 * rank + 4)), f"{out}/{rank}.safetensors")
    torch.distributed.destroy_process_group()


def test_two_gloo_processes_give_the_gradients_of_one_with_their_global_batch(tmp_path):
    import torch.multiprocessing as mp
    from safetensors.torch import load_file

    mp.spawn(_ddp_worker, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    one = _grads(IntentPredictor.new(CFG, trajectory_fingerprint="fp", seed=42).model, slice(None))
    for rank in (0, 1):
        got = load_file(str(tmp_path / f"{rank}.safetensors"))
        assert got.keys() == one.keys()
        for k in one:  # DDP averages the two halves' gradients: the global batch's, to rounding
            scale = float(one[k].abs().max())
            torch.testing.assert_close(got[k], one[k], rtol=1e-4, atol=1e-6 * scale)


class _Enc:
    """A frozen stand-in trajectory encoder (latents (N, 8, 12)), fingerprinted."""

    fingerprint = "sha256:" + "e" * 64
    latent_dim = 12

    def encode(self, traj):
        t = np.asarray(traj, np.float32)
        return np.repeat(t[..., :3], 4, axis=-1)


def _samples():
    s = trajmem.synth.generate(64, seed=42)
    return IntentSamples(
        ids=[str(i) for i in range(64)], history=s.history, command=s.command.argmax(1), future=s.future
    )


def test_stage_2_resumed_from_its_epoch_state_reproduces_the_longer_run(tmp_path):
    samples, tr, va = _samples(), np.arange(48), np.arange(48, 64)
    kw = dict(trajectory_encoder=_Enc(), config=CFG, progress=False)
    tc2 = IntentTrainConfig(lr=1e-3, epochs=2, batch_size=8, amp="off")
    whole = train_intent(samples, tr, va, train_config=tc2, run_dir=tmp_path / "a", **kw)
    assert whole.steps == 12  # 48 rows, 8 per step, 2 epochs
    first = train_intent(
        samples,
        tr,
        va,
        train_config=IntentTrainConfig(lr=1e-3, epochs=1, batch_size=8, amp="off"),
        run_dir=tmp_path / "b",
        **kw,
    )
    assert first.steps == 6 and rt.latest_state(tmp_path / "b").name == "epoch-0000"
    torch.manual_seed(7)  # the resumed run restores the RNG states it needs
    again = train_intent(samples, tr, va, train_config=tc2, run_dir=tmp_path / "b", resume=True, **kw)
    for a, b in zip(whole.predictor.model.state_dict().values(), again.predictor.model.state_dict().values()):
        assert torch.equal(a, b)
    assert [x["total"] for x in whole.losses] == [x["total"] for x in again.losses]


def test_stage_2_ctrl_c_mid_epoch_resumes_exactly(tmp_path, monkeypatch, ctrl_c_reaches_the_process):
    """Ctrl-C during an epoch: the state of that step is kept and --resume continues inside the
    epoch, reproducing the uninterrupted run bit for bit."""
    import signal

    samples, tr, va = _samples(), np.arange(48), np.arange(48, 64)
    kw = dict(trajectory_encoder=_Enc(), config=CFG, progress=False)
    tc2 = IntentTrainConfig(lr=1e-3, epochs=2, batch_size=8, amp="off")
    whole = train_intent(samples, tr, va, train_config=tc2, run_dir=tmp_path / "a", **kw)
    real = rt.epoch_batches

    def ctrl_c(n, batch_size, *, epoch, **k):
        for i, rows in enumerate(real(n, batch_size, epoch=epoch, **k)):
            if epoch == 1 and i == 2:
                signal.raise_signal(signal.SIGINT)
            yield rows

    monkeypatch.setattr(rt, "epoch_batches", ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        train_intent(samples, tr, va, train_config=tc2, run_dir=tmp_path / "b", **kw)
    assert rt.latest_state(tmp_path / "b").name == "epoch-0001-interrupted"
    monkeypatch.setattr(rt, "epoch_batches", real)
    again = train_intent(samples, tr, va, train_config=tc2, run_dir=tmp_path / "b", resume=True, **kw)
    for a, b in zip(whole.predictor.model.state_dict().values(), again.predictor.model.state_dict().values()):
        assert torch.equal(a, b)
    assert [x["total"] for x in whole.losses] == [x["total"] for x in again.losses]
    assert rt.latest_state(tmp_path / "b").name == "epoch-0001"


def test_every_training_entry_point_takes_a_step_on_the_cpu(tmp_path):
    from trajmem.encoders import TrajectoryEncoderConfig
    from trajmem.encoders.training import TrainConfig, train_autoencoder
    from trajmem_models.feature_cache import AugmentConfig, FeatureCache, build_feature_cache
    from trajmem_models.scorer import (
        ScorerConfig,
        SelectionData,
        SelectionTrainConfig,
        train_gate,
        train_scorer,
    )

    s = trajmem.synth.generate(40, seed=42)
    tiny = TrajectoryEncoderConfig.small(width=16, heads=2, depth=1, decoder_depth=1)
    r = train_autoencoder(
        s.future,
        s.future[:8],
        config=tiny,
        device="cpu",
        progress=False,
        train_config=TrainConfig(epochs=1, batch_size=16, max_steps=1),
    )
    assert r.steps == 1
    r2 = train_intent(
        _samples(),
        np.arange(32),
        np.arange(32, 40),
        trajectory_encoder=_Enc(),
        config=CFG,
        train_config=IntentTrainConfig(steps=1),
        device="cpu",
        progress=False,
    )
    assert r2.steps == 1 and r2.predictor.extra["training"]["device"] == "cpu"
    k = 5
    labels = {f: torch.rand(6, k) for f in ("nc", "dac", "ttc", "c", "ep", "pdms")}
    data = SelectionData(
        torch.randn(6, k, 8, 3),
        labels,
        torch.rand(6) * 10,
        torch.zeros(6, dtype=torch.long),
        torch.randn(6, 3, 8),
    )
    one = SelectionTrainConfig(steps=1, batch_size=4)
    scorer, info = train_scorer(
        data,
        data,
        cfg=ScorerConfig(scene_dim=8, width=16, depth=1, heads=2),
        tc=one,
        device="cpu",
        progress=False,
    )
    _, g = train_gate(scorer, data, data, tc=one, device="cpu", progress=False)
    assert info["steps"] == g["steps"] == 1

    class Backbone:
        identity, fingerprint = {"class": "b"}, "sha256:" + "b" * 64

        def tokens(self, views):
            return views.flatten(2).mean(-1, keepdim=True).expand(-1, -1, 4)[:, :2]

    path = build_feature_cache(
        tmp_path / "c.h5",
        Backbone(),
        ["a", "b"],
        lambda i: torch.rand(4, 3, 8, 8),
        augment=AugmentConfig(n_augmented=1),
        device="cpu",
        progress=False,
    )
    assert FeatureCache(path).n_views == 2


def _torchrun_worker(rank, port, out):
    """What torchrun gives each process: RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT."""
    import os

    from safetensors.torch import save_file

    os.environ.update(
        RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    r = train_intent(
        _samples(), np.arange(48), np.arange(48, 64), trajectory_encoder=_Enc(), config=CFG,
        train_config=IntentTrainConfig(lr=1e-3, epochs=1, batch_size=4, amp="off"), device="cpu",
        run_dir=f"{out}/run", progress=False,
    )  # fmt: skip
    assert rt.current_world() == rt.World(rank, 2) and r.steps == 6  # 48 rows: 24 per process, 4 each
    save_file(
        {k: v.contiguous() for k, v in r.predictor.model.state_dict().items()}, f"{out}/{rank}.safetensors"
    )
    torch.distributed.destroy_process_group()


def test_stage_2_under_a_torchrun_environment_keeps_the_replicas_equal(tmp_path):
    import socket

    import torch.multiprocessing as mp
    from safetensors.torch import load_file

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_torchrun_worker, args=(port, str(tmp_path)), nprocs=2, join=True)
    a, b = (load_file(str(tmp_path / f"{r}.safetensors")) for r in (0, 1))
    assert all(torch.equal(a[k], b[k]) for k in a)  # DDP: one model on both processes
    assert rt.latest_state(tmp_path / "run").name == "epoch-0000"  # written by rank 0
