"""A resumed training refuses a state it cannot continue exactly: other training settings (named,
unless resume_with_changes), another model width (a CheckpointError naming both shapes); the
command line validates numeric options and prints strict JSON."""

from __future__ import annotations

import json

import pytest

import trajmem
from trajmem.cli import main
from trajmem.errors import CheckpointError

torch = pytest.importorskip("torch", reason="training needs the torch extra")

from trajmem.encoders import TrajectoryEncoderConfig  # noqa: E402
from trajmem.encoders.training import TrainConfig, train_autoencoder  # noqa: E402

TINY = TrajectoryEncoderConfig.small(width=16, heads=2, depth=1, decoder_depth=1)


def _data():
    s = trajmem.synth.generate(160, seed=42)
    return s.future[:128], s.future[128:]


def test_resume_with_changed_settings_is_refused_naming_them(tmp_path):
    tr, va = _data()
    tc = TrainConfig(epochs=1, batch_size=32, lr=2e-3, amp="off")
    train_autoencoder(tr, va, config=TINY, train_config=tc, run_dir=tmp_path, progress=False)
    more = TrainConfig(epochs=2, batch_size=64, lr=2e-3, amp="off")
    with pytest.raises(CheckpointError, match=r"batch_size: 32 then, 64 now.*epochs: 1 then, 2 now"):
        train_autoencoder(
            tr, va, config=TINY, train_config=more, run_dir=tmp_path, resume=True, progress=False
        )
    r = train_autoencoder(tr, va, config=TINY, train_config=more, run_dir=tmp_path, resume=True,
                          resume_with_changes=True, progress=False)  # fmt: skip
    assert r.steps > 0
    same_but_budget = TrainConfig(epochs=1, batch_size=32, lr=2e-3, amp="off", max_seconds=100.0)
    train_autoencoder(
        tr, va, config=TINY, train_config=same_but_budget, run_dir=tmp_path / "b", progress=False
    )
    train_autoencoder(tr, va, config=TINY, train_config=same_but_budget, run_dir=tmp_path / "b", resume=True,
                      progress=False)  # fmt: skip  # a wall-clock budget may change


def test_resume_over_a_state_of_another_width_names_both_shapes(tmp_path):
    tr, va = _data()
    tc = TrainConfig(epochs=1, batch_size=32, lr=2e-3, amp="off")
    train_autoencoder(tr, va, config=TINY, train_config=tc, run_dir=tmp_path, progress=False)
    wide = TrajectoryEncoderConfig.small(width=32, heads=2, depth=1, decoder_depth=1)
    with pytest.raises(CheckpointError, match=r"has shape \(.*16.*\) in the saved state but \(.*32.*\)"):
        train_autoencoder(tr, va, config=wide, train_config=tc, run_dir=tmp_path, resume=True, progress=False)


def test_train_encoder_validates_its_numbers_and_prints_strict_json(tmp_path, capsys):
    path = tmp_path / "w.npz"
    trajmem.data.save_windows(path, trajmem.synth.generate(300, seed=42).windows())
    for bad in (["--max-steps", "0"], ["--lr", "nan"], ["--batch-size", "-3"], ["--dropout", "1.5"]):
        rc = main(["train-encoder", "--data", str(path), "--out", str(tmp_path / "o"), "--json", *bad])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and bad[0] in err[0], (bad, err)
    args = ["train-encoder", "--data", str(path), "--out", str(tmp_path / "o"), "--max-steps", "1",
            "--epochs", "1", "--batch-size", "64", "--quiet", "--json"]  # fmt: skip
    assert main(args) == 0
    json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
