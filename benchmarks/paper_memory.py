"""A paper-scale memory of realistic keys, cached: 110,335 trajectories encoded by a trained
paper-width Stage-1 encoder (8 tokens × 1,024 = 8,192-dimensional keys, 3.6 GB).

    python benchmarks/paper_memory.py            # build (or reuse) everything below
    python benchmarks/paper_memory.py --train-seconds 1200 --retrain

Trajectories: the training logs of ../shared/data/real_windows.npz (split by log, seed 42) and
the 8,192-trajectory nuPlan vocabulary, their mirror images (y, heading → −y, −heading), and
:func:`trajmem.construct.augment` of all of them (speed scaling ×0.85 / ×1.15, lateral blends
of ±1.75 m, heading changes of ±0.05 rad, each kept only inside the comfort bounds); every
real and mirrored trajectory is kept and the augmented ones are subsampled (seed 42) to reach
110,335 rows. Queries: the held-out logs, never memory rows, as the oracle producer encodes
them after Gaussian noise of 0.10 m on every waypoint (seed 42).

The encoder is the paper's configuration, trained with :func:`train_autoencoder` for
``--train-seconds`` of wall time on this CPU (a paper-size run cannot converge here; the
checkpoint records its validation ADE). Everything lands in $TRAJMEM_CACHE: the checkpoint in
``encoders/stage1-paper``, the keys in ``bench/paper-memory-<fingerprint>/`` as ``.npy`` files
read back memory-mapped.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import trajmem
from trajmem.cache import cache_dir
from trajmem.construct import augment

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
N_MEMORY = 110_335
QUERY_NOISE_M = 0.10


@dataclass
class PaperMemory:
    keys: np.ndarray  # (N, 8192) float32 unit rows, memory-mapped
    trajectories: np.ndarray  # (N, 8, 3)
    query_keys: np.ndarray  # (Q, 8192) float32 unit rows
    query_future: np.ndarray  # (Q, 8, 3) the clean held-out futures
    fingerprint: str
    encoder_info: dict
    directory: Path


def trajectories(data: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(memory (110335, 8, 3), held-out futures (Q, 8, 3))``, deterministic."""
    w = trajmem.data.load_windows(data / "real_windows.npz")
    vocab = np.load(data / "vocab_nuplan_8192.npy", allow_pickle=False).astype(np.float32)
    tr, te = trajmem.data.split_by_log(w.log_keys, groups=w.source, seed=42)
    base = np.concatenate([w.future[tr], vocab])
    mirror = base.copy()
    mirror[..., 1:] *= -1
    real = np.concatenate([base, mirror])
    extra = augment(real).trajectories
    rng = np.random.default_rng(42)
    pick = np.sort(rng.choice(len(extra), size=N_MEMORY - len(real), replace=False))
    return np.concatenate([real, extra[pick]]).astype(np.float32), w.future[te]


def _encoder(data: Path, seconds: float, retrain: bool):
    from trajmem.encoders import TrainConfig, TrajectoryEncoder, TrajectoryEncoderConfig, train_autoencoder

    ckpt = cache_dir("encoders", "stage1-paper")
    if (ckpt / "model.safetensors").exists() and not retrain:
        enc = TrajectoryEncoder.load(ckpt)
        return enc, json.loads((ckpt / "config.json").read_text()).get("training", {})
    w = trajmem.data.load_windows(data / "real_windows.npz")
    vocab = np.load(data / "vocab_nuplan_8192.npy", allow_pickle=False).astype(np.float32)
    tr, te = trajmem.data.split_by_log(w.log_keys, groups=w.source, seed=42)
    base = np.concatenate([w.future[tr], vocab])
    mirror = base.copy()
    mirror[..., 1:] *= -1
    r = train_autoencoder(
        np.concatenate([base, mirror]),
        w.future[te],
        config=TrajectoryEncoderConfig(),
        train_config=TrainConfig(epochs=1000, lr=2e-4, max_seconds=seconds),
        progress=True,
    )
    info = r.summary()
    r.encoder.save(ckpt, extra={"training": info})
    return TrajectoryEncoder.load(ckpt), info


def load(data: Path = DATA, *, train_seconds: float = 900.0, retrain: bool = False) -> PaperMemory:
    """Build what is missing, then return the cached paper-scale memory (keys memory-mapped)."""
    enc, info = _encoder(data, train_seconds, retrain)
    out = cache_dir("bench", f"paper-memory-{enc.fingerprint.split(':')[-1][:16]}")
    files = {n: out / f"{n}.npy" for n in ("keys", "trajectories", "query_keys", "query_future")}
    if not all(f.exists() for f in files.values()):
        mem_traj, held = trajectories(data)
        rng = np.random.default_rng(42)
        noisy = held.copy()
        noisy[..., :2] += rng.normal(0.0, QUERY_NOISE_M, size=noisy[..., :2].shape).astype(np.float32)
        qk = enc.keys(noisy)
        keys = np.lib.format.open_memmap(
            out / "keys.tmp.npy", "w+", np.float32, (len(mem_traj), 8 * enc.latent_dim)
        )
        from tqdm.auto import tqdm

        step = 1024
        for s in tqdm(range(0, len(mem_traj), step), desc="encode memory", unit_scale=step):
            keys[s : s + step] = enc.keys(mem_traj[s : s + step])
        keys.flush()
        del keys
        np.save(out / "trajectories.npy", mem_traj)
        np.save(out / "query_keys.npy", qk)
        np.save(out / "query_future.npy", held)
        (out / "keys.tmp.npy").replace(files["keys"])  # written last: its presence means complete
    return PaperMemory(
        keys=np.load(files["keys"], mmap_mode="r"),
        trajectories=np.load(files["trajectories"]),
        query_keys=np.load(files["query_keys"]),
        query_future=np.load(files["query_future"]),
        fingerprint=enc.fingerprint,
        encoder_info=info,
        directory=out,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--train-seconds", type=float, default=900.0)
    ap.add_argument("--retrain", action="store_true")
    a = ap.parse_args()
    pm = load(Path(a.data), train_seconds=a.train_seconds, retrain=a.retrain)
    print(f"{pm.keys.shape} keys, {len(pm.query_keys)} queries in {pm.directory}")
    print(
        f"encoder {pm.fingerprint[:16]}: "
        + json.dumps({k: pm.encoder_info.get(k) for k in ("seconds", "steps", "best_val_ade")})
    )


if __name__ == "__main__":
    main()
