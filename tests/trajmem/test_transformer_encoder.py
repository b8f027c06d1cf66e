"""The paper's Stage-1 trajectory encoder: shapes, decoder, losses, training, checkpoints."""

import numpy as np
import pytest

import trajmem
from trajmem.errors import ConfigError, ShapeError, StorageError

torch = pytest.importorskip("torch", reason="torch (the 'torch' extra) is not installed")
pytest.importorskip("safetensors", reason="safetensors is not installed")

from trajmem.encoders import (  # noqa: E402
    TrainConfig,
    TrajectoryEncoder,
    TrajectoryEncoderConfig,
    reconstruction_loss,
    train_autoencoder,
)
from trajmem.encoders.transformer import INCREMENT_UNIT  # noqa: E402

TINY = TrajectoryEncoderConfig.small(width=32, heads=4, depth=1, decoder_depth=1)


def test_paper_sizes_by_default():
    c = TrajectoryEncoderConfig()
    assert (c.width, c.depth, c.heads, c.mlp_ratio, c.dropout, c.n_bands, c.scale) == (
        1024,
        4,
        16,
        4.0,
        0.1,
        8,
        1 / 64,
    )
    assert c.decoder_depth == 4 and c.channels == ("x", "y")


def test_shapes_dtypes_and_protocol(synth_set):
    enc = TrajectoryEncoder(TINY)
    lat = enc.encode(synth_set.future[:50])
    assert lat.shape == (50, 8, 32) and lat.dtype == np.float32
    assert isinstance(enc, trajmem.encoders.Encoder)
    keys = enc.keys(np.zeros((3, 8, 3)))  # standstill: finite unit keys
    np.testing.assert_allclose(np.linalg.norm(keys, axis=1), 1.0, atol=1e-6)
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:200], enc, progress=False)
    res = mem.search(trajmem.Query(enc.encode(synth_set.future[:4]), enc.fingerprint), 5)
    assert res.ids.shape == (4, 5)
    assert mem.encoder_config["class"] == "trajmem.encoders.TrajectoryEncoder"


def test_encoding_is_deterministic_and_eval_mode(synth_set):
    enc = TrajectoryEncoder(TINY)
    enc.encoder.train()  # dropout would make two passes differ
    a = enc.encode(synth_set.future[:64])
    b = enc.encode(synth_set.future[:64])
    np.testing.assert_array_equal(a, b)
    assert enc.encoder.training  # restored


def test_decoder_sums_increments():
    enc = TrajectoryEncoder(TINY)
    with torch.no_grad():
        enc.decoder.head.weight.zero_()
        enc.decoder.head.bias.copy_(torch.tensor([1.0, 0.5]) / INCREMENT_UNIT)  # +1 m, +0.5 m a step
    out = enc.reconstruct(np.zeros((2, 8, 3)))
    expect = np.stack([np.arange(1, 9) * 1.0, np.arange(1, 9) * 0.5], -1)
    np.testing.assert_allclose(out[0], expect, atol=1e-5)


def test_loss_terms_on_hand_made_cases():
    t = torch.zeros(1, 8, 2)
    t[0, :, 0] = torch.arange(1, 9, dtype=torch.float32)  # 1 m a step forward
    total, terms = reconstruction_loss(t.clone(), t)
    assert all(float(v) < 2e-3 for v in terms.values())  # sqrt(1e-6) floor only
    shifted = t.clone()
    shifted[..., 1] += 2.0  # 2 m to the left everywhere
    total, terms = reconstruction_loss(shifted, t)
    assert abs(float(terms["xy"]) - 2.0) < 1e-3 and abs(float(terms["end"]) - 2.0) < 1e-3
    assert abs(float(terms["vel"]) - 2.0 / 8) < 1e-2  # only the first step differs (by 2 m)
    # second differences of the velocities: only the first one differs (by 2 m), mean over 7
    assert abs(float(terms["acc"]) - 2.0 / 7) < 1e-2
    expect = terms["xy"] + 2.0 * terms["end"] + 0.5 * terms["vel"] + 0.2 * terms["acc"]
    assert abs(float(total) - float(expect)) < 1e-6
    end_only = t.clone()
    end_only[0, -1, 0] += 1.0
    _, terms = reconstruction_loss(end_only, t)
    assert abs(float(terms["end"]) - 1.0) < 1e-3 and abs(float(terms["xy"]) - 1.0 / 8) < 1e-3


def test_short_training_on_real_windows_lowers_validation_ade(windows, tmp_path):
    tr, te = trajmem.data.split_by_log(windows.log_keys, groups=windows.source)
    cfg = TrajectoryEncoderConfig.small(width=64, heads=4, depth=1, decoder_depth=1)
    r = train_autoencoder(
        windows.future[tr],
        windows.future[te][::4],
        config=cfg,
        train_config=TrainConfig(epochs=6, batch_size=64, lr=2e-3, amp="off"),
        checkpoint_dir=tmp_path / "ckpt",
        progress=False,
    )
    assert r.best_val_ade < 0.3 * r.untrained_val_ade, (r.untrained_val_ade, r.history)
    assert r.history[-1]["val_ade"] < r.history[0]["val_ade"]
    back = TrajectoryEncoder.load(tmp_path / "ckpt")
    np.testing.assert_array_equal(back.encode(windows.future[:32]), r.encoder.encode(windows.future[:32]))
    assert back.fingerprint == r.encoder.fingerprint
    assert back.config()["checkpoint"] == str((tmp_path / "ckpt").resolve())


def test_checkpoint_round_trip_and_fingerprint(tmp_path, synth_set):
    enc = TrajectoryEncoder(TINY, seed=3)
    fp = enc.fingerprint
    assert TrajectoryEncoder(TINY, seed=3).fingerprint == fp  # same weights, same fingerprint
    assert TrajectoryEncoder(TINY, seed=4).fingerprint != fp
    enc.save(tmp_path / "c")
    back = TrajectoryEncoder.load(tmp_path / "c")
    np.testing.assert_array_equal(back.encode(synth_set.future[:20]), enc.encode(synth_set.future[:20]))
    assert back.fingerprint == fp
    with torch.no_grad():  # one weight, one ulp
        w = back.encoder.lift.weight
        w[0, 0] = torch.nextafter(w[0, 0], torch.tensor(10.0))
    back.invalidate_fingerprint()
    assert back.fingerprint != fp
    # a memory built by the old weights refuses queries of the changed encoder
    mem = trajmem.TrajectoryMemory.build(synth_set.future[:100], enc, progress=False)
    with pytest.raises(trajmem.errors.FingerprintMismatchError):
        mem.search(trajmem.Query(back.encode(synth_set.future[:1]), back.fingerprint), 3)
    # the memory file records where the checkpoint lives
    mem.save(tmp_path / "m.h5")
    assert trajmem.TrajectoryMemory.inspect(tmp_path / "m.h5").encoder_checkpoint == str(
        (tmp_path / "c").resolve()
    )


def test_edited_checkpoint_is_refused(tmp_path):
    from safetensors.numpy import load_file, save_file

    enc = TrajectoryEncoder(TINY)
    enc.save(tmp_path / "c")
    t = load_file(str(tmp_path / "c" / "model.safetensors"))
    t["encoder.lift.bias"] = t["encoder.lift.bias"] + 1.0
    save_file(t, str(tmp_path / "c" / "model.safetensors"))
    with pytest.raises(StorageError, match="fingerprint"):
        TrajectoryEncoder.load(tmp_path / "c")
    with pytest.raises(StorageError, match="not an encoder checkpoint"):
        TrajectoryEncoder.load(tmp_path / "nothing")


def test_bad_inputs():
    with pytest.raises(ConfigError, match="divisible"):
        TrajectoryEncoderConfig(width=30, heads=4)
    with pytest.raises(ConfigError, match="channels"):
        TrajectoryEncoderConfig(channels=("heading",))
    with pytest.raises(ConfigError, match="dropout"):
        TrajectoryEncoderConfig(dropout=1.5)
    with pytest.raises(ConfigError, match="epochs"):
        TrainConfig(epochs=0)
    enc = TrajectoryEncoder(TINY)
    with pytest.raises(ShapeError, match="T = 8"):
        enc.encode(np.zeros((2, 6, 3)))
    with pytest.raises(trajmem.errors.NonFiniteError):
        enc.encode(np.full((2, 8, 3), np.nan))
    with pytest.raises(ConfigError, match="batch_size"):
        enc.encode(np.zeros((2, 8, 3)), batch_size=0)
    with pytest.raises(ConfigError, match="device"):
        TrajectoryEncoder(TINY, device="tpu:9")
