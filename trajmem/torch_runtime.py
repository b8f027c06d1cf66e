"""What every training loop shares (torch extra): the device and its precision, the process
group under ``torchrun``, epoch batches through a ``DistributedSampler``, and training
checkpoints that resume exactly.

- **Device.** :func:`resolve_device` takes ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``
  (CUDA where there is one; under ``torchrun`` each process its ``LOCAL_RANK``'s GPU).
- **Precision.** :func:`precision_for` gives ``"bf16"`` where the device computes in bfloat16
  (CUDA with bf16, CPUs with AVX-512-BF16 or AMX) and ``"float32"`` otherwise; ``amp="off"``
  forces float32, ``amp="bf16"`` asks for bf16 (refused where unsupported). :func:`autocast`
  is the matching context. Checkpoints record the precision they were trained with; weights are
  always stored in float32, so a bf16-trained model loads and predicts in float32.
- **Processes.** :func:`init_distributed` joins the group ``torchrun`` describes (``RANK``,
  ``WORLD_SIZE``, ``LOCAL_RANK``): NCCL on CUDA, gloo on the CPU; without ``torchrun`` it is one
  process. Rank 0 logs, shows progress and writes checkpoints (:attr:`World.main`).
- **Batches.** :func:`epoch_batches`: this process's batches of one epoch, from a
  ``torch.utils.data.DistributedSampler`` seeded once and told its epoch (``set_epoch``), so the
  order depends on (seed, epoch) alone — the property exact resumption rests on. ``batch_size``
  is the per-process batch (the paper's per-GPU batch); the global batch is ``world × batch``.
- **Checkpoints.** :func:`save_state` / :func:`load_state`: model and optimizer tensors in
  safetensors, everything else (optimizer structure, epoch, step, scheduler state, the Python,
  numpy and torch RNG states, the config) in JSON; no pickle. Written atomically, one per epoch.
"""

from __future__ import annotations

import json
import os
import random
from collections.abc import Iterator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._optional import require
from .errors import CheckpointError, ConfigError
from .storage import atomic

PRECISIONS = ("bf16", "float32")
STATE_FORMAT = "trajmem-train-state"
STATE_VERSION = 1


def _torch() -> Any:
    # install the CPU build first (pip install torch==2.13.0 here), then trajmem[torch]
    return require("torch", "torch", "training")


# -- devices and precision ---------------------------------------------------------------------
def resolve_device(device: object = "cpu") -> Any:
    """A ``torch.device`` for ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"auto"``, or a
    ``torch.device``), refused by name where it does not exist here."""
    torch = _torch()
    if device == "auto":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"unknown device {device!r}: use 'cpu', 'cuda[:n]' or 'auto' ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} was asked for but torch sees no CUDA device here")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device {device!r} is not supported: use 'cpu', 'cuda[:n]' or 'auto'")
    return dev


def bf16_supported(device: object) -> bool:
    """Whether ``device`` computes in bfloat16 natively (CUDA with bf16; AVX-512-BF16 or AMX)."""
    torch = _torch()
    dev = resolve_device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # pragma: no cover - older torch
        return False


def precision_for(device: object, amp: str = "auto") -> str:
    """``"bf16"`` or ``"float32"`` for training on ``device`` (``amp``: auto, bf16 or off)."""
    if amp not in ("auto", "bf16", "off"):
        raise ConfigError(f"amp must be 'auto', 'bf16' or 'off', got {amp!r}")
    if amp == "off":
        return "float32"
    if amp == "bf16":
        return "bf16"  # asked for: autocast emulates where the hardware lacks it (slowly)
    return "bf16" if bf16_supported(device) else "float32"


def autocast(device: object, precision: str) -> AbstractContextManager[Any]:
    """The autocast context of ``precision`` on ``device`` (a no-op for float32)."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "float32":
        return nullcontext()
    torch = _torch()
    return torch.autocast(device_type=resolve_device(device).type, dtype=torch.bfloat16)


# -- processes --------------------------------------------------------------------------------
@dataclass(frozen=True)
class World:
    """This process's place: ``rank`` of ``size`` processes (1 without ``torchrun``)."""

    rank: int = 0
    size: int = 1

    @property
    def main(self) -> bool:
        """Rank 0: the process that logs, shows progress and writes checkpoints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def init_distributed(device: object = "cpu") -> World:
    """Join the process group ``torchrun`` set up (NCCL for CUDA devices, gloo otherwise), or
    return the single-process world. Safe to call when the group is already up."""
    torch = _torch()
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return World(dist.get_rank(), dist.get_world_size())
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return World()
    backend = "nccl" if resolve_device(device).type == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    return World(dist.get_rank(), dist.get_world_size())


def current_world() -> World:
    """The world of an already initialised process group (or one process)."""
    torch = _torch()
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return World(dist.get_rank(), dist.get_world_size())
    return World()


def all_reduce_mean(value: float, device: object = "cpu") -> float:
    """The mean of ``value`` over every process (``value`` itself in one process)."""
    world = current_world()
    if not world.distributed:
        return float(value)
    torch = _torch()
    t = torch.tensor([float(value)], dtype=torch.float64, device=resolve_device(device))
    torch.distributed.all_reduce(t)
    return float(t.item()) / world.size


def wrap_ddp(model: Any, device: object, *, find_unused_parameters: bool = True) -> Any:
    """``model`` in ``DistributedDataParallel`` when there are several processes, else itself.

    ``find_unused_parameters`` stays on by default: a model with parameters a configuration
    leaves unused (an image branch without images) would otherwise never complete the gradient
    bucket those share with used ones, and its gradients would silently not be averaged."""
    world = current_world()
    if not world.distributed:
        return model
    torch = _torch()
    dev = resolve_device(device)
    ids = [dev.index] if dev.type == "cuda" and dev.index is not None else None
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=ids, find_unused_parameters=find_unused_parameters
    )


# -- batches ----------------------------------------------------------------------------------
def epoch_batches(
    n: int, batch_size: int, *, epoch: int, seed: int, world: World | None = None, drop_last: bool = False
) -> Iterator[np.ndarray]:
    """This process's batches (row numbers ``(≤ batch_size,)`` int64) of epoch ``epoch`` over
    ``n`` rows: a ``DistributedSampler`` (shuffled with ``seed``, ``set_epoch(epoch)``) splits a
    permutation that depends on ``(seed, epoch)`` alone among the processes."""
    torch = _torch()
    from torch.utils.data import DistributedSampler

    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")
    world = world or current_world()
    rows_of: Any = range(n)  # a sized sequence is all the sampler reads
    sampler: Any = DistributedSampler(
        rows_of, num_replicas=world.size, rank=world.rank, shuffle=True, seed=seed, drop_last=drop_last
    )
    sampler.set_epoch(epoch)
    rows = torch.as_tensor(list(sampler), dtype=torch.int64).numpy()
    for s in range(0, len(rows), batch_size):
        part = rows[s : s + batch_size]
        if drop_last and len(part) < batch_size:
            return
        yield part


def steps_per_epoch(n: int, batch_size: int, world: World | None = None) -> int:
    """Optimizer steps in one epoch of ``n`` rows at ``batch_size`` per process."""
    world = world or current_world()
    per_rank = -(-n // world.size)
    return max(1, -(-per_rank // batch_size))


# -- RNG states -------------------------------------------------------------------------------
class Pace:
    """What a training run says about its length on stderr (rank 0, when ``enabled``): the plan
    up front (steps, epochs), the expected duration once the first ``after`` steps are timed,
    and, on Ctrl-C, where its last epoch checkpoint lies. Never decides anything."""

    def __init__(
        self,
        desc: str,
        total: int,
        *,
        done: int = 0,
        epochs: int | None = None,
        states: Path | None = None,
        enabled: bool = True,
        after: int = 5,
    ) -> None:
        import sys
        import time

        self.desc, self.total, self.done, self.states = desc, int(total), int(done), states
        self.enabled, self.after, self._seen, self._t0 = enabled, int(after), 0, time.perf_counter()
        self._out = sys.stderr
        if enabled:
            where = f"; a checkpoint every epoch in {states}" if states is not None else ""
            of = f" in {epochs} epochs" if epochs else ""
            print(f"{desc}: {self.total - self.done:,} steps to go{of}{where}", file=self._out, flush=True)

    def step(self) -> None:
        """Call after every optimizer step."""
        import time

        self._seen += 1
        if self.enabled and self._seen == self.after:
            per = (time.perf_counter() - self._t0) / self._seen
            left = per * (self.total - self.done - self._seen)
            print(
                f"{self.desc}: about {_duration(left)} to go ({per:.3g} s/step over the first {self._seen})",
                file=self._out,
                flush=True,
            )

    def interrupted(self, step: int) -> None:
        """Say, on Ctrl-C, what was kept and how to go on."""
        if not self.enabled:
            return
        last = None if self.states is None else latest_state(self.states)
        if last is not None and last.name.endswith(INTERRUPTED):
            kept = f"its state is saved in {last} (--resume continues exactly from there)"
        elif last is not None:
            kept = f"the last checkpoint is {last} (--resume redoes the unfinished epoch)"
        else:
            kept = "nothing was kept"

        print(f"{self.desc}: interrupted at step {step:,}; {kept}", file=self._out, flush=True)


class DeferredInterrupt:
    """Ctrl-C deferred to the next step boundary (``with DeferredInterrupt(on) as ctl``): a
    first SIGINT sets ``ctl.requested`` and the loop saves a state of where it is before it
    raises :class:`KeyboardInterrupt`; a second one interrupts at once. Only in the main thread
    of a single process (``enabled``); otherwise Ctrl-C behaves as usual. A process started with
    SIGINT ignored (``nohup``, a shell's background job) keeps ignoring it."""

    def __init__(self, enabled: bool = True) -> None:
        import threading

        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested = False
        self._old: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def install(self) -> DeferredInterrupt:
        """Take over SIGINT (where enabled)."""
        if self.enabled:
            import signal

            if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
                return self  # whoever started the process chose that Ctrl-C does not reach it
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def restore(self) -> None:
        """Give SIGINT back to whoever had it."""
        if self.enabled and self._old is not None:
            import signal

            signal.signal(signal.SIGINT, self._old)
            self._old = None

    def __enter__(self) -> DeferredInterrupt:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()


INTERRUPTED = "-interrupted"


def interrupted_name(epoch: int) -> str:
    """The state of an epoch interrupted part-way: it sorts after the last finished epoch
    (``epoch-NNNN`` of the one before) and is removed once its epoch finishes."""
    return f"epoch-{epoch:04d}{INTERRUPTED}"


def drop_interrupted(run_dir: str | Path) -> None:
    """Remove the part-way states under ``run_dir`` (a finished epoch supersedes them)."""
    import shutil

    for p in Path(run_dir).glob(f"epoch-*{INTERRUPTED}"):
        shutil.rmtree(p, ignore_errors=True)


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def seed_everything(seed: int) -> None:
    """Seed Python, numpy's legacy global RNG and torch (CPU and every CUDA device)."""
    torch = _torch()
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - seeds code that still reads the legacy global RNG
    torch.manual_seed(seed)


def rng_state() -> tuple[dict[str, Any], dict[str, Any]]:
    """``(json part, tensors)`` of the Python, numpy and torch RNG states."""
    torch = _torch()
    py = random.getstate()
    tensors = {"rng/torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda{i}"] = s
    return {"python": [py[0], list(py[1]), py[2]], "numpy": _np_state()}, tensors


def _np_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002
    return {"name": name, "keys": np.asarray(keys).tolist(), "pos": int(pos), "has_gauss": int(has_gauss),
            "gauss": float(gauss)}  # fmt: skip


def set_rng_state(meta: dict[str, Any], tensors: dict[str, Any]) -> None:
    torch = _torch()
    v, state, gauss = meta["python"]
    random.setstate((v, tuple(state), gauss))
    n = meta["numpy"]
    np.random.set_state(  # noqa: NPY002
        (n["name"], np.asarray(n["keys"], np.uint32), n["pos"], n["has_gauss"], n["gauss"])
    )
    torch.set_rng_state(tensors["rng/torch"])
    if torch.cuda.is_available():
        cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng/cuda")]
        if cuda:
            torch.cuda.set_rng_state_all(cuda)


# -- checkpoints ------------------------------------------------------------------------------
def _split(obj: Any, prefix: str, tensors: dict[str, Any]) -> Any:
    """``obj`` with every tensor replaced by ``{"__tensor__": key}`` (stored in ``tensors``)."""
    torch = _torch()
    if isinstance(obj, torch.Tensor):
        key = f"{prefix}"
        tensors[key] = obj.detach().to("cpu").contiguous()
        return {"__tensor__": key}
    if isinstance(obj, dict):
        return {"__dict__": [[_split(k, f"{prefix}/k{i}", tensors), _split(v, f"{prefix}/{i}", tensors)]
                             for i, (k, v) in enumerate(obj.items())]}  # fmt: skip
    if isinstance(obj, (list, tuple)):
        kind = "__list__" if isinstance(obj, list) else "__tuple__"
        return {kind: [_split(v, f"{prefix}/{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ConfigError(f"a training state cannot hold {type(obj).__name__} ({obj!r:.60})")


def _join(obj: Any, tensors: dict[str, Any], device: Any) -> Any:
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]].to(device)
        if "__dict__" in obj:
            return {_join(k, tensors, device): _join(v, tensors, device) for k, v in obj["__dict__"]}
        if "__list__" in obj:
            return [_join(v, tensors, device) for v in obj["__list__"]]
        if "__tuple__" in obj:
            return tuple(_join(v, tensors, device) for v in obj["__tuple__"])
    return obj


def save_state(directory: str | Path, state: dict[str, Any]) -> Path:
    """Write a training state (models' and optimizers' state dicts, counters, configs; see the
    module docstring) to ``directory`` as ``state.safetensors`` + ``state.json``, atomically
    per file (the JSON, written last, names the tensors file's digest)."""
    from safetensors.torch import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, Any] = {}
    meta = _split(state, "s", tensors)
    rng_meta, rng_tensors = rng_state()
    tensors.update(rng_tensors)
    atomic.write_file(d / "state.safetensors", lambda p: save_file(tensors, str(p)))
    import hashlib

    digest = hashlib.sha256((d / "state.safetensors").read_bytes()).hexdigest()
    doc = {"format": STATE_FORMAT, "version": STATE_VERSION, "state": meta, "rng": rng_meta, "sha256": digest}
    atomic.write_text(d / "state.json", json.dumps(doc))
    return d


def load_state(directory: str | Path, *, device: object = "cpu", restore_rng: bool = True) -> dict[str, Any]:
    """The training state saved by :func:`save_state` (tensors on ``device``); restores the
    Python, numpy and torch RNG states unless ``restore_rng=False``."""
    import hashlib

    from safetensors.torch import load_file

    d = Path(directory)
    if not (d / "state.json").exists():
        raise ConfigError(f"no training state in {str(d)!r} (state.json missing)")
    try:
        doc = json.loads((d / "state.json").read_text())
    except ValueError as exc:
        raise ConfigError(f"{str(d / 'state.json')!r} is not valid JSON ({exc})") from None
    if doc.get("format") != STATE_FORMAT or doc.get("version") != STATE_VERSION:
        raise ConfigError(f"{str(d)!r} is not a trajmem training state of version {STATE_VERSION}")
    blob = (d / "state.safetensors").read_bytes()
    if hashlib.sha256(blob).hexdigest() != doc["sha256"]:
        raise ConfigError(f"{str(d)!r}: state.safetensors does not match its state.json (damaged)")
    tensors = load_file(str(d / "state.safetensors"))
    if restore_rng:
        set_rng_state(doc["rng"], tensors)
    return _join(doc["state"], tensors, resolve_device(device))


#: training settings a resumed run may change freely (a wall-clock budget changes no step)
RESUME_FREE_SETTINGS = ("max_seconds",)


def resume_point(
    run_dir: str | Path | None,
    *,
    device: object = "cpu",
    train_config: dict[str, Any] | None = None,
    allow_changes: bool = False,
    free: tuple[str, ...] = RESUME_FREE_SETTINGS,
) -> tuple[dict[str, Any], int, int]:
    """The newest training state under ``run_dir`` and where to go on: ``(state, epoch to
    start, batches of that epoch already done)`` — after a finished epoch the next one from its
    start, after a Ctrl-C state the same epoch from the batch it reached. Restores the RNG
    states; :class:`ConfigError` where there is none. With ``train_config`` (this run's
    settings) a state saved with other settings is refused naming the fields that differ (an
    exact resume needs the same ones), unless ``allow_changes``; the settings in ``free`` may
    change (a loop whose steps do not depend on its length lets it be extended)."""
    last = None if run_dir is None else latest_state(run_dir)
    if last is None:
        raise ConfigError(f"resume=True, but {str(run_dir)!r} holds no training state to resume from")
    st = load_state(last, device=device)
    saved = st.get("train_config")
    if train_config is not None and saved is not None and not allow_changes:
        now = json.loads(json.dumps(train_config, default=str))
        was = json.loads(json.dumps(saved, default=str))
        diff = sorted(k for k in set(now) | set(was) if k not in free and now.get(k) != was.get(k))
        if diff:
            shown = ", ".join(f"{k}: {was.get(k)!r} then, {now.get(k)!r} now" for k in diff)
            raise CheckpointError(
                f"the training state in {str(last)!r} was saved with other settings ({shown}): resume "
                "with the same ones, or pass resume_with_changes (--resume-with-changes) to go on anyway"
            )
    if "batch" in st:  # saved part-way through its epoch: continue inside it
        return st, int(st["epoch"]), int(st["batch"])
    return st, int(st["epoch"]) + 1, 0


def load_module_state(module: Any, state: dict[str, Any], what: str) -> None:
    """``module.load_state_dict(state)``, or a :class:`CheckpointError` naming the first tensor
    whose shape differs (a state of another model width) or the keys that do not match."""
    own = module.state_dict()
    for k, v in state.items():
        if k in own and tuple(own[k].shape) != tuple(v.shape):
            raise CheckpointError(
                f"{what}: {k} has shape {tuple(v.shape)} in the saved state but {tuple(own[k].shape)} "
                "in this model (another model size or width)"
            )
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:
        raise CheckpointError(f"{what} does not fit this model: {' '.join(str(exc).split())[:400]}") from None


def latest_state(run_dir: str | Path) -> Path | None:
    """The newest epoch checkpoint ``epoch-NNNN`` under ``run_dir`` (``None``: none yet)."""
    d = Path(run_dir)
    found = sorted(p for p in d.glob("epoch-*") if (p / "state.json").exists()) if d.is_dir() else []
    return found[-1] if found else None
