"""The streaming feature cache: bounded memory on a file larger than 1 GB, the same tokens as an
in-memory reader, DataLoader workers, shards, bfloat16 storage, and the backbone binding."""

import os
from pathlib import Path

import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the feature cache needs the models extra")

from trajmem.errors import ConfigError  # noqa: E402
from trajmem_models.feature_cache import (  # noqa: E402
    AugmentConfig,
    FeatureCache,
    FeatureDataset,
    build_feature_cache,
)


class CheapBackbone:
    """Deterministic tokens ``(V, n, D)`` that depend on the view's pixels (no model run)."""

    identity = {"class": "cheap", "pretrained": False}
    fingerprint = "sha256:" + "c" * 64

    def __init__(self, n: int, d: int) -> None:
        self.n, self.d = n, d
        self.base = torch.linspace(-1, 1, n * d).reshape(n, d)

    def tokens(self, views: torch.Tensor) -> torch.Tensor:
        level = views.flatten(1).mean(1)  # (V,)
        return self.base[None] * (1 + level[:, None, None]) + level[:, None, None]


def _pixels(i: int) -> torch.Tensor:
    return torch.full((4, 3, 8, 8), float(i % 97) / 97)


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="resident memory is read from /proc")
def test_a_cache_larger_than_a_gigabyte_streams_in_bounded_memory(tmp_path):
    n, tokens, dim = 400, 256, 1024  # 400 samples x 5 views x 256 x 1024 float16 = 1.05 GB
    bb = CheapBackbone(tokens, dim)
    path = build_feature_cache(tmp_path / "big.h5", bb, [f"s{i}" for i in range(n)], _pixels, progress=False)
    size = path.stat().st_size
    assert size >= 1e9
    before = _rss()
    cache = FeatureCache(path, backbone_fingerprint=bb.fingerprint)
    rows = np.random.default_rng(42).choice(n, 48, replace=False)
    views = np.arange(48) % cache.n_views
    tok, keep = cache.get(rows, views)
    grown = _rss() - before
    assert grown < 0.1 * size, f"reading 48 samples grew the process by {grown / 1e6:.0f} MB"
    assert tok.shape == (48, tokens, dim) and tok.dtype == torch.float32 and keep.shape == (48, 4)
    with h5py.File(path, "r") as f:  # what an in-memory reader holds for those rows
        want = np.stack([f["tokens"][r, v] for r, v in zip(rows, views)]).astype(np.float32)
        assert f.attrs["token_dtype"] == "float16"
    np.testing.assert_array_equal(tok.numpy(), want)


def test_dataloader_workers_shards_and_bfloat16_return_the_same_tokens(tmp_path):
    ids = [f"s{i}" for i in range(23)]
    bb = CheapBackbone(6, 8)
    aug = AugmentConfig(n_augmented=2)
    one = FeatureCache(
        build_feature_cache(tmp_path / "one.h5", bb, ids, _pixels, augment=aug, progress=False)
    )
    shards = FeatureCache(
        build_feature_cache(tmp_path / "sh", bb, ids, _pixels, augment=aug, shard_size=10, progress=False)
    )
    assert sorted(p.name for p in (tmp_path / "sh").iterdir()) == [
        "index.json", "shard-00000.h5", "shard-00001.h5", "shard-00002.h5",
    ]  # fmt: skip
    rows, views = np.arange(23)[::-1].copy(), np.arange(23) % 3
    a, ka = one.get(rows, views)
    b, kb = shards.get(shards.rows([ids[r] for r in rows]), views)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert torch.equal(ka, kb)
    loader = torch.utils.data.DataLoader(FeatureDataset(one, rows, views), batch_size=5, num_workers=2)
    got = torch.cat([t for t, _ in loader])
    torch.testing.assert_close(got, a, rtol=0, atol=0)
    bf = FeatureCache(
        build_feature_cache(
            tmp_path / "bf.h5", bb, ids, _pixels, augment=aug, dtype="bfloat16", progress=False
        )
    )
    assert bf.token_dtype == "bfloat16"
    exact = bb.tokens(_pixels(int(rows[0]))[None])  # the clean view of the first row
    c, _ = bf.get(rows[:1], np.zeros(1, np.int64))
    torch.testing.assert_close(c[0], exact[0].to(torch.bfloat16).float(), rtol=0, atol=0)
    with pytest.raises(ConfigError, match="dtype must be"):
        build_feature_cache(tmp_path / "x.h5", bb, ids, _pixels, dtype="int8", progress=False)
    with pytest.raises(ConfigError, match="views must be in"):
        one.get(np.array([0]), np.array([7]))
    with pytest.raises(ConfigError, match="without a feature-cache index"):
        FeatureCache(tmp_path)
