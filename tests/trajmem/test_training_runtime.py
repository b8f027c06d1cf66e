"""Training that resumes exactly, devices and precision, and the training-state files."""

import json

import numpy as np
import pytest

import trajmem

torch = pytest.importorskip("torch", reason="training needs the torch extra")

from trajmem import torch_runtime as rt  # noqa: E402
from trajmem.encoders import TrajectoryEncoder, TrajectoryEncoderConfig  # noqa: E402
from trajmem.encoders.training import TrainConfig, train_autoencoder  # noqa: E402
from trajmem.errors import ConfigError  # noqa: E402

TINY = TrajectoryEncoderConfig.small(width=16, heads=2, depth=1, decoder_depth=1)


class Interrupted(Exception):
    pass


def _data():
    s = trajmem.synth.generate(240, seed=42)
    return s.future[:200], s.future[200:]


def test_an_interrupted_training_resumed_reproduces_the_uninterrupted_run(tmp_path):
    tr, va = _data()
    tc = TrainConfig(epochs=3, batch_size=32, lr=2e-3, amp="off")
    whole = train_autoencoder(tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "a", progress=False)

    def stop_after_first(record):
        if record["epoch"] == 0:
            raise Interrupted

    with pytest.raises(Interrupted):
        train_autoencoder(
            tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "b", on_epoch_end=stop_after_first,
            progress=False,
        )  # fmt: skip
    assert rt.latest_state(tmp_path / "b").name == "epoch-0000"
    torch.manual_seed(1234)  # the resumed run restores every RNG state from the checkpoint
    again = train_autoencoder(
        tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "b", resume=True, progress=False
    )
    for a, b in zip(whole.encoder.encoder.state_dict().values(), again.encoder.encoder.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(whole.encoder.decoder.state_dict().values(), again.encoder.decoder.state_dict().values()):
        assert torch.equal(a, b)
    assert [h["val_ade"] for h in whole.history] == [h["val_ade"] for h in again.history]
    assert whole.encoder.fingerprint == again.encoder.fingerprint and again.steps == whole.steps
    with pytest.raises(ConfigError, match="no training state"):
        train_autoencoder(tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "c", resume=True)


def test_ctrl_c_mid_epoch_keeps_a_state_that_resumes_exactly(
    tmp_path, monkeypatch, capsys, ctrl_c_reaches_the_process
):
    """A first Ctrl-C is deferred to the end of the step: the state of that very step is saved
    (``epoch-NNNN-interrupted``) before KeyboardInterrupt; --resume continues inside the epoch
    and reproduces the uninterrupted run bit for bit; the finished epoch supersedes the state."""
    import signal

    tr, va = _data()
    tc = TrainConfig(epochs=2, batch_size=32, lr=2e-3, amp="off")
    whole = train_autoencoder(tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "a", progress=False)
    real = rt.epoch_batches

    def ctrl_c_in_epoch_1(n, batch_size, *, epoch, **kw):
        for i, rows in enumerate(real(n, batch_size, epoch=epoch, **kw)):
            if epoch == 1 and i == 3:
                signal.raise_signal(signal.SIGINT)  # the user presses Ctrl-C during batch 3
            yield rows

    monkeypatch.setattr(rt, "epoch_batches", ctrl_c_in_epoch_1)
    with pytest.raises(KeyboardInterrupt):
        train_autoencoder(tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "b", progress=True)
    assert "its state is saved in" in capsys.readouterr().err
    assert rt.latest_state(tmp_path / "b").name == "epoch-0001-interrupted"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back
    monkeypatch.setattr(rt, "epoch_batches", real)
    torch.manual_seed(99)
    again = train_autoencoder(
        tr, va, config=TINY, train_config=tc, run_dir=tmp_path / "b", resume=True, progress=False
    )
    for a, b in zip(whole.encoder.encoder.state_dict().values(), again.encoder.encoder.state_dict().values()):
        assert torch.equal(a, b)
    assert [h["val_ade"] for h in whole.history] == [h["val_ade"] for h in again.history]
    assert [h["train_loss"] for h in whole.history] == [h["train_loss"] for h in again.history]
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["epoch-0000", "epoch-0001"]


def test_a_bf16_trained_checkpoint_loads_and_predicts_in_float32(tmp_path):
    tr, va = _data()
    r = train_autoencoder(
        tr, va, config=TINY, train_config=TrainConfig(epochs=1, batch_size=64, amp="bf16"),
        device="cpu", checkpoint_dir=tmp_path / "ckpt", progress=False,
    )  # fmt: skip
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert meta["training"]["precision"] == "bf16" and meta["training"]["device"] == "cpu"
    back = TrajectoryEncoder.load(tmp_path / "ckpt")
    assert all(p.dtype == torch.float32 for p in back.encoder.parameters())
    lat = back.encode(va, device="cpu")
    assert lat.dtype == np.float32 and np.isfinite(lat).all()
    np.testing.assert_array_equal(lat, r.encoder.encode(va))
    assert back.fingerprint == r.encoder.fingerprint


def test_devices_and_precision_are_named_and_checked():
    assert str(rt.resolve_device("cpu")) == "cpu"
    assert rt.resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="unknown device"):
        rt.resolve_device("gpu0")
    with pytest.raises(ConfigError, match="not supported"):
        rt.resolve_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA"):
            rt.resolve_device("cuda")
    assert rt.precision_for("cpu", "off") == "float32" and rt.precision_for("cpu", "bf16") == "bf16"
    assert rt.precision_for("cpu", "auto") == ("bf16" if rt.bf16_supported("cpu") else "float32")
    with pytest.raises(ConfigError, match="amp must be"):
        rt.precision_for("cpu", "fp8")


def test_epoch_batches_split_one_permutation_among_processes():
    one = np.concatenate(list(rt.epoch_batches(103, 10, epoch=3, seed=42)))
    assert sorted(one) == list(range(103))
    again = np.concatenate(list(rt.epoch_batches(103, 10, epoch=3, seed=42)))
    np.testing.assert_array_equal(one, again)  # (seed, epoch) decide the order
    other = np.concatenate(list(rt.epoch_batches(103, 10, epoch=4, seed=42)))
    assert not np.array_equal(one, other)
    parts = [
        np.concatenate(list(rt.epoch_batches(103, 10, epoch=3, seed=42, world=rt.World(r, 2))))
        for r in (0, 1)
    ]
    assert set(parts[0]) | set(parts[1]) == set(range(103)) and len(parts[0]) == len(parts[1]) == 52
    assert rt.steps_per_epoch(103, 10, rt.World(0, 2)) == 6


def test_training_states_round_trip_and_refuse_damage(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.ones(4, 3)).sum().backward()
    opt.step()
    rt.save_state(tmp_path / "s", {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": 7})
    st = rt.load_state(tmp_path / "s")
    fresh = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters(), lr=5.0)
    fresh.load_state_dict(st["optimizer"])
    assert fresh.param_groups[0]["lr"] == 1e-3 and st["step"] == 7
    assert torch.equal(st["model"]["weight"], model.state_dict()["weight"])
    assert not any(p.suffix == ".pkl" for p in (tmp_path / "s").iterdir())  # no pickle
    blob = bytearray((tmp_path / "s" / "state.safetensors").read_bytes())
    blob[-1] ^= 0xFF
    (tmp_path / "s" / "state.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ConfigError, match="damaged"):
        rt.load_state(tmp_path / "s")
    with pytest.raises(ConfigError, match="cannot hold"):
        rt.save_state(tmp_path / "t", {"x": object()})
