"""A device check that fits in a few minutes: the paper-size Stage-1 encoder and intent predictor
train for a fixed number of steps (bf16 where the device has it) and a paper-size memory is
encoded; steps/s, trajectories/s, peak memory and the loss, on whatever device there is.

    python benchmarks/bench_gpu.py                  # CUDA if present, else the CPU (fewer steps)
    python benchmarks/bench_gpu.py --device cpu --steps 3

Inputs are seeded synthetic trajectories and random scene tokens of the paper's shape (512
tokens of 1,024, V-JEPA 2 ViT-L on 4 frames): throughput does not depend on their values. The
comparison in the same run: the bf16 steps against the same steps in float32. Prints a table and
writes ``benchmarks/results/bench_gpu.json``.
"""

from __future__ import annotations

import argparse
import time

from _common import print_table, write_json  # the script folder is on sys.path

import trajmem  # noqa: E402
from trajmem import torch_runtime as rt  # noqa: E402


def _sync(torch, dev) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _peak(torch, dev) -> float:
    if dev.type == "cuda":
        return torch.cuda.max_memory_allocated(dev) / 1e9
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # KB -> GB (Linux)


def _train_steps(torch, dev, steps: int, precision: str, model, opt, forward_loss) -> dict:
    """``steps`` timed optimizer steps after one warm-up step; steps/s, loss, peak memory."""
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    losses = []
    t0 = time.perf_counter()
    for i in range(steps + 1):  # the first step warms up (allocations, kernels) and is not timed
        if i == 1:
            _sync(torch, dev)
            t0 = time.perf_counter()
        with rt.autocast(dev, precision):
            loss = forward_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    _sync(torch, dev)
    dt = time.perf_counter() - t0
    return {
        "steps_per_s": steps / dt,
        "loss_first": losses[0],
        "loss_last": losses[-1],
        "peak_GB": _peak(torch, dev),
    }


def stage1(torch, dev, steps: int, batch: int, precision: str) -> dict:
    from trajmem.encoders import TrajectoryEncoder, TrajectoryEncoderConfig
    from trajmem.encoders.transformer import reconstruction_loss

    enc = TrajectoryEncoder(TrajectoryEncoderConfig(), seed=42).to(dev)  # paper size: 1,024 x 4
    net = torch.nn.Sequential(enc.encoder, enc.decoder)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4, weight_decay=0.05)
    x = torch.as_tensor(trajmem.synth.generate(batch, seed=42).future[..., :2], device=dev)
    return _train_steps(
        torch, dev, steps, precision, net, opt, lambda: reconstruction_loss(net(x).float(), x)[0]
    )


def stage2(torch, dev, steps: int, batch: int, precision: str) -> dict:
    from trajmem_models.intent import IntentConfig, IntentPredictor
    from trajmem_models.losses import intent_loss

    cfg = IntentConfig()  # paper size: 24 x 1,024, 16 heads
    model = IntentPredictor.new(cfg, trajectory_fingerprint="bench", seed=42).model.to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5, weight_decay=0.05)
    g = torch.Generator().manual_seed(42)
    hist = torch.randn(batch, 4, 3, generator=g).to(dev)
    cmd = torch.randint(0, 4, (batch,), generator=g).to(dev)
    scene = torch.randn(batch, 512, cfg.scene_dim, generator=g).to(dev)
    target = torch.randn(batch, 8, cfg.latent_dim, generator=g).to(dev)
    return _train_steps(
        torch,
        dev,
        steps,
        precision,
        model,
        opt,
        lambda: intent_loss(model(hist, cmd, scene).float(), target)[0],
    )


def encode(torch, dev, n: int) -> dict:
    from trajmem.encoders import TrajectoryEncoder, TrajectoryEncoderConfig

    enc = TrajectoryEncoder(TrajectoryEncoderConfig(), seed=42).to(dev)
    traj = trajmem.synth.generate(n, seed=42).future
    enc.encode(traj[:256], batch_size=256)  # warm-up
    _sync(torch, dev)
    t0 = time.perf_counter()
    lat = enc.encode(traj, batch_size=1024)
    _sync(torch, dev)
    dt = time.perf_counter() - t0
    return {
        "traj_per_s": n / dt,
        "latent_shape": list(lat.shape[1:]),
        "build_110k_min": 110_335 / (n / dt) / 60,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--steps", type=int, default=None, help="timed steps (default: 20 on CUDA, 2 on the CPU)")
    ap.add_argument(
        "--encode", type=int, default=None, help="trajectories to encode (default 20,000 / 1,024)"
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import torch

    dev = rt.resolve_device(args.device)
    cuda = dev.type == "cuda"
    steps = args.steps or (20 if cuda else 1)
    n_enc = args.encode or (20_000 if cuda else 1_024)
    best = rt.precision_for(dev, "auto")
    name = torch.cuda.get_device_name(dev) if cuda else "cpu"
    print(f"device: {dev} ({name}); precision {best}; {steps} timed steps per row", flush=True)
    rows = []
    # the paper's batches (256; 8 per GPU); on a CPU the predictor's 8 would need > 20 GB: 2
    plan = [
        ("Stage-1 encoder (paper size)", stage1, 256),
        ("intent predictor (paper size)", stage2, 8 if cuda else 2),
    ]
    for what, fn, batch in plan:
        for precision in dict.fromkeys([best, "float32"]):
            r = fn(torch, dev, steps, batch, precision)
            rows.append({"model": what, "batch": batch, "precision": precision, **r})
            print(rows[-1], flush=True)
    for row in rows:
        ref = next(r for r in rows if r["model"] == row["model"] and r["precision"] == "float32")
        row["speedup_vs_float32"] = row["steps_per_s"] / ref["steps_per_s"]
    enc = encode(torch, dev, n_enc)
    cols = [
        "model",
        "batch",
        "precision",
        "steps_per_s",
        "speedup_vs_float32",
        "peak_GB",
        "loss_first",
        "loss_last",
    ]
    print_table(rows, cols)
    print_table(
        [{"encode": "paper-size Stage-1", "n": n_enc, **enc}], ["encode", "n", "traj_per_s", "build_110k_min"]
    )
    payload = {
        "device": str(dev),
        "device_name": name,
        "precision": best,
        "steps": steps,
        "train": rows,
        "encode": enc,
    }
    write_json("bench_gpu", payload, args.out)
    return payload


if __name__ == "__main__":
    main()
