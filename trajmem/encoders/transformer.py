"""The paper's Stage-1 trajectory encoder (and its training decoder), in torch.

Reads x, y of ``(N, 8, 3)`` poses, divides them by 64, adds a Fourier encoding with 8 bands,
lifts to the model width, adds learned temporal position embeddings and runs pre-norm
Transformer blocks: eight temporally aligned tokens ``(N, 8, width)``. The decoder (self-
attention blocks of the same width) predicts per-step waypoint increments that are summed into
the trajectory; it is used for training and then discarded. Sizes come from
:class:`TrajectoryEncoderConfig` (the paper's by default; :meth:`TrajectoryEncoderConfig.small`
for CPUs). Weights are saved as safetensors beside a JSON config; no pickle.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._progress import bar_disable
from ..errors import ConfigError, StorageError
from ..keys import check_normalization, normalize
from ..storage import atomic
from ..trajectory import as_trajectories
from .base import CHANNELS, fingerprint_of

IMPLEMENTATION_VERSION = 1
#: The decoder's head predicts increments in units of 2 m (about one 0.5 s step at 4 m/s). With
#: Adam, a step moves the head's output by roughly lr·Σ|h| units: in units of 64 m (the
#: coordinate scale) that is a metre of noise per step and the reconstruction stalls near 1 m.
INCREMENT_UNIT = 2.0


def _torch():
    from .._optional import require

    # install the CPU build first (pip install torch==2.13.0 here), then trajmem[torch]
    return require("torch", "torch", "TrajectoryEncoder")


@dataclass(frozen=True)
class TrajectoryEncoderConfig:
    """Sizes and conventions of the encoder (defaults: the paper's)."""

    horizon: int = 8
    channels: tuple[str, ...] = ("x", "y")
    scale: float = 1.0 / 64.0
    n_bands: int = 8
    width: int = 1024
    depth: int = 4
    heads: int = 16
    mlp_ratio: float = 4.0
    dropout: float = 0.1
    decoder_depth: int = 4
    normalization: str = "flat"

    def __post_init__(self) -> None:
        for name in ("horizon", "n_bands", "width", "depth", "heads", "decoder_depth"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        if self.width % self.heads:
            raise ConfigError(f"width {self.width} must be divisible by heads {self.heads}")
        if not (0.0 <= self.dropout < 1.0):
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ConfigError(f"scale must be a positive finite number, got {self.scale!r}")
        if not self.channels or any(c not in CHANNELS[:2] for c in self.channels):
            raise ConfigError(f"channels must be drawn from ('x', 'y'), got {self.channels!r}")
        check_normalization(self.normalization)
        object.__setattr__(self, "channels", tuple(self.channels))

    @staticmethod
    def small(**overrides: Any) -> TrajectoryEncoderConfig:
        """A CPU-sized variant: width 128, 4 heads, 2 + 2 blocks."""
        base: dict[str, Any] = dict(width=128, depth=2, heads=4, decoder_depth=2)
        base.update(overrides)
        return TrajectoryEncoderConfig(**base)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> TrajectoryEncoderConfig:
        known = {f for f in TrajectoryEncoderConfig.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown TrajectoryEncoderConfig field(s) {sorted(unknown)}")
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return TrajectoryEncoderConfig(**d)

    @property
    def in_features(self) -> int:
        c = len(self.channels)
        return c + 2 * self.n_bands * c


def _modules(cfg: TrajectoryEncoderConfig):
    torch = _torch()
    nn = torch.nn

    def blocks(depth: int) -> Any:
        layer = nn.TransformerEncoderLayer(
            d_model=cfg.width,
            nhead=cfg.heads,
            dim_feedforward=int(cfg.width * cfg.mlp_ratio),
            dropout=cfg.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        return nn.TransformerEncoder(layer, num_layers=depth, enable_nested_tensor=False)

    class Encoder(nn.Module):  # type: ignore[name-defined]  # torch is imported on use
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer(
                "freqs", math.pi * 2.0 ** torch.arange(cfg.n_bands, dtype=torch.float32), persistent=False
            )
            self.lift = nn.Linear(cfg.in_features, cfg.width)
            self.pos = nn.Parameter(torch.zeros(cfg.horizon, cfg.width))
            nn.init.normal_(self.pos, std=0.02)
            self.blocks = blocks(cfg.depth)
            self.norm = nn.LayerNorm(cfg.width)

        def features(self, xy: Any) -> Any:
            s = xy * cfg.scale  # (N, T, C)
            arg = s[..., None] * self.freqs  # (N, T, C, B)
            four = torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1).flatten(-2)
            return torch.cat([s, four], dim=-1)

        def forward(self, xy: Any) -> Any:
            h = self.lift(self.features(xy)) + self.pos
            return self.norm(self.blocks(h))

    class Decoder(nn.Module):  # type: ignore[name-defined]
        def __init__(self) -> None:
            super().__init__()
            self.pos = nn.Parameter(torch.zeros(cfg.horizon, cfg.width))
            nn.init.normal_(self.pos, std=0.02)
            self.blocks = blocks(cfg.decoder_depth)
            self.norm = nn.LayerNorm(cfg.width)
            self.head = nn.Linear(cfg.width, len(cfg.channels))
            nn.init.zeros_(self.head.weight)  # start at the standstill, not at ±64 m per step
            nn.init.zeros_(self.head.bias)

        def forward(self, z: Any) -> Any:
            h = self.norm(self.blocks(z + self.pos))
            # the head and the running sum in float32 even under bf16 autocast: bf16 carries 8
            # bits, i.e. 0.25 m at 50 m, far coarser than the reconstruction error sought
            with torch.autocast(device_type=h.device.type, enabled=False):
                inc = self.head(h.float()) * INCREMENT_UNIT  # per-step increments, metres
                return torch.cumsum(inc, dim=1)

    return Encoder(), Decoder()


def reconstruction_loss(
    pred: Any, target: Any, weights: tuple[float, float, float, float] = (1.0, 2.0, 0.5, 0.2)
) -> tuple[Any, dict[str, Any]]:
    """``L_xy + 2·L_end + 0.5·L_vel + 0.2·L_acc`` for ``(N, T, 2)`` tensors in metres.

    Every term is a mean Euclidean distance (metres, not squared; ``sqrt(d² + 1e-6)`` for a
    finite gradient at zero): of the waypoints, of the final waypoint, of the first
    differences (the origin prepended, so the first step counts) and of the second differences.
    Returns ``(total, {"xy", "end", "vel", "acc"})``.
    """
    torch = _torch()

    def dist(a):
        return torch.sqrt((a * a).sum(-1) + 1e-6).mean()

    zero = torch.zeros_like(pred[:, :1])
    pv = torch.diff(torch.cat([zero, pred], 1), dim=1)
    tv = torch.diff(torch.cat([zero, target], 1), dim=1)
    terms = {
        "xy": dist(pred - target),
        "end": dist(pred[:, -1] - target[:, -1]),
        "vel": dist(pv - tv),
        "acc": dist(torch.diff(pv, dim=1) - torch.diff(tv, dim=1)),
    }
    w = dict(zip(("xy", "end", "vel", "acc"), weights))
    total = sum(w[k] * v for k, v in terms.items())
    return total, terms


class TrajectoryEncoder:
    """The learned encoder as a trajmem :class:`~trajmem.encoders.Encoder`.

    ``TrajectoryEncoder(TrajectoryEncoderConfig.small(), seed=42)`` builds it with seeded
    random weights; :func:`trajmem.encoders.train_autoencoder` trains it; :meth:`load` reads a
    checkpoint. ``encode`` runs in eval mode without gradients, in float32, batched;
    ``fingerprint`` covers the configuration and every encoder weight (not the decoder's).
    """

    def __init__(
        self, config: TrajectoryEncoderConfig | None = None, *, seed: int = 42, device: str = "cpu"
    ) -> None:
        torch = _torch()
        config = TrajectoryEncoderConfig() if config is None else config
        if not isinstance(config, TrajectoryEncoderConfig):
            raise ConfigError(f"config must be a TrajectoryEncoderConfig, got {type(config).__name__}")
        try:
            torch.device(device)
        except Exception:
            raise ConfigError(f"unknown torch device {device!r}") from None
        self.cfg = config
        self.seed = int(seed)
        self.device = device
        self.checkpoint: str | None = None
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.encoder, self.decoder = _modules(config)
        self.encoder.to(device)
        self.decoder.to(device)
        self._fingerprint: str | None = None

    def __repr__(self) -> str:
        c = self.cfg
        return (
            f"TrajectoryEncoder(width={c.width}, depth={c.depth}, heads={c.heads}, "
            f"normalization={c.normalization!r}, checkpoint={self.checkpoint!r})"
        )

    # -- the Encoder protocol -----------------------------------------------------------------
    @property
    def normalization(self) -> str:
        return self.cfg.normalization

    @property
    def latent_dim(self) -> int:
        return self.cfg.width

    def _identity(self) -> dict[str, Any]:
        return {
            "class": "trajmem.encoders.TrajectoryEncoder",
            "version": IMPLEMENTATION_VERSION,
            **self.cfg.to_json(),
        }

    def config(self) -> dict[str, Any]:
        """The configuration (and, once saved or loaded, where the checkpoint lives)."""
        d = self._identity()
        if self.checkpoint:
            d["checkpoint"] = self.checkpoint  # where it lives: not part of the fingerprint
        return d

    @property
    def fingerprint(self) -> str:
        if self._fingerprint is None:
            self._fingerprint = fingerprint_of(self._identity(), self.encoder_weights())
        return self._fingerprint

    def to(self, device: object) -> TrajectoryEncoder:
        """Move the encoder and decoder to ``device`` (``"cpu"``, ``"cuda[:n]"``, ``"auto"``);
        ``encode`` then runs there. Returns ``self``."""
        from ..torch_runtime import resolve_device

        dev = resolve_device(device)
        self.encoder.to(dev)
        self.decoder.to(dev)
        self.device = str(dev)
        return self

    def invalidate_fingerprint(self) -> None:
        """Call after changing weights in place (training does)."""
        self._fingerprint = None

    def encoder_weights(self) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().numpy() for k, v in self.encoder.state_dict().items()}

    def _xy(self, trajectories: object) -> np.ndarray:
        traj = as_trajectories(trajectories, horizon=self.cfg.horizon)
        idx = [CHANNELS.index(c) for c in self.cfg.channels]
        return np.ascontiguousarray(traj[..., idx])

    def encode(
        self,
        trajectories: object,
        *,
        batch_size: int = 4096,
        progress: bool = False,
        device: object | None = None,
    ) -> np.ndarray:
        """Latents ``(N, T, width)`` float32 of ``(N, T, 3|2)`` trajectories (metres), on the
        encoder's device (``device=`` moves it there first, :meth:`to`)."""
        if device is not None:
            self.to(device)
        return self._run(self._xy(trajectories), batch_size, progress, decode=False)

    def reconstruct(self, trajectories: object, *, batch_size: int = 4096) -> np.ndarray:
        """Decoder output ``(N, T, 2)`` in metres (eval mode)."""
        return self._run(self._xy(trajectories), batch_size, False, decode=True)

    def _run(self, xy: np.ndarray, batch_size: int, progress: bool, decode: bool) -> np.ndarray:
        torch = _torch()
        from tqdm.auto import tqdm

        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")
        width = xy.shape[-1] if decode else self.cfg.width
        out = np.empty((len(xy), self.cfg.horizon, width), np.float32)
        modes = self.encoder.training, self.decoder.training
        self.encoder.eval()
        self.decoder.eval()
        try:
            with torch.inference_mode():
                for s in tqdm(
                    range(0, len(xy), batch_size), desc="encoding", disable=bar_disable(progress), leave=False
                ):
                    x = torch.from_numpy(xy[s : s + batch_size]).to(self.device)
                    z = self.encoder(x)
                    y = self.decoder(z) if decode else z
                    out[s : s + len(x)] = y.float().cpu().numpy()
        finally:
            self.encoder.train(modes[0])
            self.decoder.train(modes[1])
        return out

    def keys(self, trajectories: object, **kw: Any) -> np.ndarray:
        lat = self.encode(trajectories, **kw)
        return normalize(lat, self.normalization, lat.shape[1:])

    # -- checkpoints --------------------------------------------------------------------------
    def save(self, directory: str | Path, *, extra: dict[str, Any] | None = None) -> Path:
        """Write ``model.safetensors`` (encoder and decoder weights) and ``config.json``."""
        from safetensors.numpy import save_file

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {f"encoder.{k}": np.ascontiguousarray(v) for k, v in self.encoder_weights().items()}
        tensors.update(
            {f"decoder.{k}": v.detach().cpu().numpy() for k, v in self.decoder.state_dict().items()}
        )
        atomic.write_file(directory / "model.safetensors", lambda p: save_file(tensors, str(p)))
        meta = {
            "class": "trajmem.encoders.TrajectoryEncoder",
            "version": IMPLEMENTATION_VERSION,
            "config": self.cfg.to_json(),
            "fingerprint": self.fingerprint,
            **(extra or {}),
        }
        atomic.write_text(directory / "config.json", json.dumps(meta, indent=2))
        self.checkpoint = str(directory.resolve())
        return directory

    @classmethod
    def from_weights(
        cls, config: TrajectoryEncoderConfig, weights: dict[str, np.ndarray], *, device: str = "cpu"
    ) -> TrajectoryEncoder:
        """An encoder from its config and encoder weights (as :meth:`encoder_weights` gives
        them): how a learned encoder travels to distributed workers. The decoder stays at its
        initialisation; it plays no part in encoding or in the fingerprint."""
        torch = _torch()
        enc = cls(config, device=device)
        try:
            enc.encoder.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in weights.items()})
        except Exception as exc:
            raise ConfigError(f"the weights do not fit the config ({exc})") from None
        enc.invalidate_fingerprint()
        return enc

    @classmethod
    def load(cls, directory: str | Path, *, device: str = "cpu") -> TrajectoryEncoder:
        """Load a checkpoint written by :meth:`save`; the stored fingerprint must match."""
        torch = _torch()
        from safetensors.numpy import load_file

        directory = Path(directory)
        cfg_path, w_path = directory / "config.json", directory / "model.safetensors"
        if not cfg_path.exists() or not w_path.exists():
            raise StorageError(
                f"{str(directory)!r} is not an encoder checkpoint (config.json and "
                "model.safetensors expected)"
            )
        try:
            meta = json.loads(cfg_path.read_text())
            config = TrajectoryEncoderConfig.from_json(meta["config"])
            tensors = load_file(str(w_path))
        except (ConfigError, StorageError):
            raise
        except Exception as exc:
            raise StorageError(f"cannot read the checkpoint in {str(directory)!r}: {exc}") from None
        if meta.get("version") != IMPLEMENTATION_VERSION:
            raise StorageError(
                f"{str(directory)!r} holds implementation version {meta.get('version')!r}, "
                f"this trajmem has {IMPLEMENTATION_VERSION}"
            )
        enc = cls(config, device=device)
        try:
            enc.encoder.load_state_dict(
                {k[8:]: torch.from_numpy(v) for k, v in tensors.items() if k.startswith("encoder.")}
            )
            enc.decoder.load_state_dict(
                {k[8:]: torch.from_numpy(v) for k, v in tensors.items() if k.startswith("decoder.")}
            )
        except Exception as exc:
            raise StorageError(f"{str(directory)!r}: weights do not fit the config ({exc})") from None
        enc.invalidate_fingerprint()
        if meta.get("fingerprint") and meta["fingerprint"] != enc.fingerprint:
            raise StorageError(
                f"{str(directory)!r}: the weights do not match the recorded fingerprint (corrupted "
                "or edited checkpoint)"
            )
        enc.checkpoint = str(directory.resolve())
        return enc
