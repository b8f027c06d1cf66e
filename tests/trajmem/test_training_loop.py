"""The one training loop (trajmem.training.fit): a resume inside an epoch is exact even for a
loss that draws from its batch's generator, a first Ctrl-C saves the step it reached, the kept
state is the best (or the last), a non-finite loss is an error that names the step."""

from __future__ import annotations

import signal

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="training needs the torch extra")

from trajmem import torch_runtime as rt  # noqa: E402
from trajmem.errors import CheckpointError, ConfigError  # noqa: E402
from trajmem.training import Stage, TrainRun, fit  # noqa: E402

X = np.random.default_rng(42).normal(size=(48, 6)).astype(np.float32)
Y = (X @ np.arange(1, 7, dtype=np.float32))[:, None]


def _stage(run: TrainRun, *, keep: str = "best", scale: float = 1.0, eval_every: int | None = None) -> Stage:
    torch.manual_seed(42)
    model = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.Dropout(0.2), torch.nn.Linear(8, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    x, y = torch.from_numpy(X), torch.from_numpy(Y)

    def loss(b):
        keep_cols = torch.as_tensor(b.rng.random(6) > 0.3)  # drawn from the batch's own generator
        with b.autocast():
            out = b.net(x[b.rows] * keep_cols * scale)
        value = torch.nn.functional.mse_loss(out.float(), y[b.rows])
        return value, {"mse": float(value.detach())}

    def evaluate():
        model.eval()
        with torch.no_grad():
            return {"val_mse": float(torch.nn.functional.mse_loss(model(x[:16]), y[:16]))}

    return Stage(
        name="train-toy", module=model, optimizer=opt, loss=loss, evaluate=evaluate, metric="val_mse",
        higher_is_better=False, n_train=48, batch_size=8, steps=18, seed=42, clip=1.0,
        settings={"lr": 1e-2, "batch_size": 8}, keep=keep, eval_every=eval_every, record_steps=True,
    )  # fmt: skip


def _weights(stage: Stage) -> list:
    return [v.clone() for v in stage.module.state_dict().values()]


def test_a_ctrl_c_inside_an_epoch_resumes_bit_for_bit_with_per_batch_draws(
    tmp_path, monkeypatch, ctrl_c_reaches_the_process
):
    run = TrainRun.start("cpu", seed=42)
    whole_stage = _stage(run)
    whole = fit(whole_stage, run, run_dir=tmp_path / "a", progress=False)
    real = rt.epoch_batches

    def ctrl_c(n, batch_size, *, epoch, **kw):
        for i, rows in enumerate(real(n, batch_size, epoch=epoch, **kw)):
            if epoch == 1 and i == 2:
                signal.raise_signal(signal.SIGINT)  # the user presses Ctrl-C during batch 2
            yield rows

    monkeypatch.setattr(rt, "epoch_batches", ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        fit(_stage(TrainRun.start("cpu", seed=42)), run, run_dir=tmp_path / "b", progress=False)
    assert rt.latest_state(tmp_path / "b").name == "epoch-0001-interrupted"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    monkeypatch.setattr(rt, "epoch_batches", real)
    torch.manual_seed(1234)  # whatever the process did meanwhile: the state restores the generators
    again_stage = _stage(TrainRun.start("cpu", seed=7))
    again = fit(again_stage, run, run_dir=tmp_path / "b", resume=True, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(_weights(whole_stage), _weights(again_stage)))
    assert again.step_losses == whole.step_losses and again.history == [
        {**h, "seconds": g["seconds"]} for h, g in zip(whole.history, again.history)
    ]
    assert (again.best, again.best_step, again.steps) == (whole.best, whole.best_step, whole.steps)
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["epoch-0000", "epoch-0001", "epoch-0002"]


def test_the_kept_state_is_the_best_validation_or_the_last(tmp_path):
    run = TrainRun.start("cpu", seed=42)
    best = _stage(run, eval_every=1)
    r = fit(best, run, progress=False)
    assert r.best == min(r.initial, *(h["val_mse"] for h in r.history))
    assert best.evaluate()["val_mse"] == pytest.approx(r.best)
    last = _stage(run, keep="last", eval_every=1)
    r = fit(last, run, progress=False)
    assert last.evaluate()["val_mse"] == pytest.approx(r.history[-1]["val_mse"])
    assert [h["steps"] for h in r.history] == list(range(1, 19))


def test_a_non_finite_loss_is_an_error_naming_the_step():
    run = TrainRun.start("cpu", seed=42)
    with pytest.raises(ConfigError, match=r"train-toy: the loss is (nan|inf) at step 1 \(epoch 0\)"):
        fit(_stage(run, scale=float("nan")), run, progress=False)
    with pytest.raises(ConfigError, match="keep must be"):
        _stage(run, keep="first")


def test_a_resume_over_a_state_of_another_loop_or_stage_is_refused_by_name(tmp_path):
    run = TrainRun.start("cpu", seed=42)
    fit(_stage(run), run, run_dir=tmp_path / "a", progress=False)
    other = _stage(run)
    other.name = "train-other"
    with pytest.raises(CheckpointError, match="is one of 'train-toy', not of 'train-other'"):
        fit(other, run, run_dir=tmp_path / "a", resume=True, progress=False)
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.AdamW(model.parameters())
    old = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": 3, "epoch": 0, "best": None}
    rt.save_state(tmp_path / "old" / "epoch-0000", {**old, "train_config": {"lr": 1e-2, "batch_size": 8}})
    with pytest.raises(CheckpointError, match="not written by this training loop.*best_state"):
        fit(_stage(run), run, run_dir=tmp_path / "old", resume=True, progress=False)


def test_a_process_started_with_ctrl_c_ignored_keeps_ignoring_it(tmp_path):
    """Under ``nohup`` or as a shell's background job SIGINT is ignored: training does not take
    it over (a SIGINT changes nothing) and leaves it ignored."""
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with rt.DeferredInterrupt() as ctl:
            signal.raise_signal(signal.SIGINT)
            assert not ctl.requested
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
