"""trajmem_models: the V-JEPA 2 backbone, feature cache, intent predictor, its loss, training,
checkpoints, the distributed gather and the occlusion analysis."""

import json
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="trajmem_models needs torch")
pytest.importorskip("transformers", reason="the V-JEPA 2 backbone needs transformers")

import torch.nn.functional as F  # noqa: E402
from transformers import VJEPA2Config  # noqa: E402

import trajmem  # noqa: E402
from tests.conftest import DATA_DIR  # noqa: E402
from trajmem.encoders import TrajectoryEncoder, TrajectoryEncoderConfig  # noqa: E402
from trajmem.errors import ConfigError, FingerprintMismatchError  # noqa: E402
from trajmem_models import backbones  # noqa: E402
from trajmem_models.backbones import RandomBackboneWarning, VJEPA2Backbone, preprocess_frames  # noqa: E402
from trajmem_models.feature_cache import (  # noqa: E402
    AugmentConfig,
    FeatureCache,
    apply_view,
    build_feature_cache,
    view_masks,
)
from trajmem_models.intent import IntentBatch, IntentConfig, IntentPredictor  # noqa: E402
from trajmem_models.losses import info_nce, intent_loss  # noqa: E402
from trajmem_models.occlusion import occlusion_analysis  # noqa: E402
from trajmem_models.training import IntentSamples, IntentTrainConfig, train_intent  # noqa: E402

CROP = 32


def tiny_config() -> VJEPA2Config:
    return VJEPA2Config(
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        crop_size=CROP,
        patch_size=16,
        pred_hidden_size=16,
        pred_num_hidden_layers=1,
        pred_num_attention_heads=2,
        frames_per_clip=4,
    )


@pytest.fixture(scope="module")
def backbone():
    return VJEPA2Backbone.from_config(tiny_config())


@pytest.fixture(scope="module")
def kitti():
    if not (DATA_DIR / "kitti_frames" / "index.npz").exists():
        pytest.skip(f"real camera frames not found at {DATA_DIR / 'kitti_frames'}")
    from trajmem_models.kitti import load_kitti_frames

    return load_kitti_frames(DATA_DIR / "kitti_frames")


@pytest.fixture(scope="module")
def traj_encoder():
    return TrajectoryEncoder(
        TrajectoryEncoderConfig.small(width=32, depth=1, heads=2, decoder_depth=1), seed=3
    )


@pytest.fixture(scope="module")
def cache(tmp_path_factory, backbone, kitti):
    px = preprocess_frames(kitti.frames, crop_size=CROP)
    path = tmp_path_factory.mktemp("features") / "kitti.h5"
    build_feature_cache(path, backbone, kitti.ids, lambda i: px[i], progress=False)
    return FeatureCache(path, backbone_fingerprint=backbone.fingerprint)


def test_preprocessing_matches_the_published_defaults():
    frames = np.full((1, 4, 40, 120), 255, np.uint8)  # wide grayscale frames
    px = preprocess_frames(frames, crop_size=CROP)
    assert px.shape == (1, 4, 3, CROP, CROP)
    mean, std = np.array(backbones.IMAGENET_MEAN), np.array(backbones.IMAGENET_STD)
    np.testing.assert_allclose(px[0, 0, :, 5, 5].numpy(), (1 - mean) / std, rtol=1e-5)
    with pytest.raises(trajmem.errors.ShapeError):
        preprocess_frames(np.zeros((4, 40, 120)))
    # the paper's plain resize keeps the whole frame: a bright right half stays half the image
    half = np.zeros((1, 4, 40, 120), np.uint8)
    half[..., 60:] = 255
    whole = preprocess_frames(half, crop_size=CROP, mode="resize")
    lit = whole[0, 0, 0] > 0
    assert abs(float(lit.float().mean()) - 0.5) < 0.05
    cropped = preprocess_frames(half, crop_size=CROP)  # the centre crop sees the middle only
    assert whole.shape == cropped.shape
    with pytest.raises(ConfigError, match="mode must be"):
        preprocess_frames(half, mode="stretch")


def test_local_weights_random_fallback_and_unknown_names(tmp_path, monkeypatch):
    bb = VJEPA2Backbone.from_config(tiny_config())
    bb.model.save_pretrained(tmp_path / "w")
    local = VJEPA2Backbone.from_pretrained(str(tmp_path / "w"))
    assert local.pretrained and local.identity["pretrained"] is True
    px = preprocess_frames(
        np.random.default_rng(42).integers(0, 255, (2, 4, 40, 60), dtype=np.uint8), crop_size=CROP
    )
    torch.testing.assert_close(local.tokens(px), bb.tokens(px))
    assert local.tokens(px).shape == (2, bb.n_tokens(4), 32)
    monkeypatch.setitem(
        backbones.VJEPA2_SIZES,
        "facebook/vjepa2-tiny-test",
        {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2, "crop_size": CROP},
    )
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # Hugging Face's own switch; and no download in tests
    empty = {"cache_dir": str(tmp_path / "empty"), "local_files_only": True}
    with pytest.raises(ConfigError, match=r"HF_HUB_OFFLINE is set.*random_init=True"):
        VJEPA2Backbone.from_pretrained("facebook/vjepa2-tiny-test", **empty)  # never a silent random one
    with pytest.warns(RandomBackboneWarning, match="RANDOMLY INITIALISED"):
        rnd = VJEPA2Backbone.from_pretrained("facebook/vjepa2-tiny-test", random_init=True, **empty)
    assert rnd.pretrained is False and rnd.identity["pretrained"] is False
    with pytest.raises(ConfigError, match="known names"):
        VJEPA2Backbone.from_pretrained("someone/not-a-vjepa", random_init=True, **empty)


def test_view_masks_and_their_semantics():
    keep, erase = view_masks(4, AugmentConfig(n_augmented=200), np.random.default_rng(42))
    assert keep[0].all() and (erase[0] == -1).all()  # view 0 is the clean view
    masked = (~keep[1:]).sum(1)
    assert masked.max() <= 3 and masked.min() == 0
    erased = erase[1:, 0, 0] >= 0
    assert 0.2 < np.mean(masked > 0) < 0.4 and 0.1 < np.mean(erased) < 0.3
    # the paper's random erasing: each frame of an erased view has a box of its own
    assert ((erase[1:][erased] >= 0).all(-1)).all()
    assert all(len({tuple(b) for b in view}) == 4 for view in erase[1:][erased])
    px = torch.ones(4, 3, CROP, CROP)
    k = np.array([True, False, True, True])
    out = apply_view(px, k, np.array([-1.0, -1, -1, -1]))
    assert (out[1] == 0).all() and (out[[0, 2, 3]] == 1).all()


def test_masked_history_poses_do_not_reach_the_prediction(traj_encoder):
    pred = IntentPredictor.new(
        IntentConfig.small(width=32, depth=1, heads=2, use_images=False, latent_dim=32, dropout=0.0),
        trajectory_fingerprint=traj_encoder.fingerprint,
    )
    h = np.random.default_rng(42).normal(size=(2, 4, 3)).astype(np.float32)
    h2 = h.copy()
    h2[:, 1] += 5.0
    keep = np.array([[True, False, True, True]] * 2)
    a = pred.predict(IntentBatch(history=h, command=np.array([0, 2]), history_keep=keep))
    b = pred.predict(IntentBatch(history=h2, command=np.array([0, 2]), history_keep=keep))
    torch.testing.assert_close(a, b)
    c = pred.predict(IntentBatch(history=h2, command=np.array([0, 2])))
    assert not torch.allclose(a, c)


def test_loss_terms_on_known_inputs():
    g = torch.Generator().manual_seed(42)
    t = torch.randn(8, 8, 16, generator=g)
    total, parts = intent_loss(t.clone(), t)
    assert parts["smooth_l1"] == 0 and abs(parts["cos"]) < 1e-6
    shuffled = t[torch.randperm(8, generator=g)]
    assert info_nce(t, t) < info_nce(shuffled, t)
    # two identical (standstill) targets are not negatives of each other
    dup = t.clone()
    dup[1] = dup[0]
    p = dup + 0.01 * torch.randn(dup.shape, generator=g)
    pf, tf = F.normalize(p.flatten(1), dim=1), F.normalize(dup.flatten(1), dim=1)
    logits = pf @ tf.T / 0.07
    logits[0, 1] = logits[1, 0] = -float("inf")
    expect = F.cross_entropy(logits, torch.arange(8))
    torch.testing.assert_close(info_nce(p, dup), expect)
    with pytest.raises(trajmem.errors.ShapeError):
        intent_loss(t[:, :4], t)


def _gather_worker(rank, path, out):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{path}", rank=rank, world_size=2)
    g = torch.Generator().manual_seed(42)
    pred, target = torch.randn(8, 8, 16, generator=g), torch.randn(8, 8, 16, generator=g)
    loss = info_nce(pred[4 * rank : 4 * rank + 4], target[4 * rank : 4 * rank + 4])
    torch.save({"loss": loss.detach()}, f"{out}/{rank}.pt")  # plain tensors in a test file
    dist.destroy_process_group()


def test_two_process_gloo_gather_contrasts_against_the_global_batch(tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_gather_worker, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    g = torch.Generator().manual_seed(42)
    pred, target = torch.randn(8, 8, 16, generator=g), torch.randn(8, 8, 16, generator=g)
    pf, tf = F.normalize(pred.flatten(1), dim=1), F.normalize(target.flatten(1), dim=1)
    per_row = F.cross_entropy(pf @ tf.T / 0.07, torch.arange(8), reduction="none")
    for rank in (0, 1):
        got = torch.load(tmp_path / f"{rank}.pt", weights_only=True)["loss"]
        torch.testing.assert_close(got, per_row[4 * rank : 4 * rank + 4].mean())


def test_training_on_real_frames_lowers_the_loss_and_checkpoints_round_trip(
    kitti, cache, traj_encoder, tmp_path
):
    samples = IntentSamples(ids=kitti.ids, history=kitti.history, command=kitti.command, future=kitti.future)
    tr, va = np.where(kitti.sequence == "06")[0], np.where(kitti.sequence == "01")[0]
    cfg = IntentConfig.small(width=32, depth=1, heads=2, scene_dim=32, latent_dim=traj_encoder.latent_dim)
    tc = IntentTrainConfig(lr=2e-3, steps=25, batch_size=16, eval_every=5, amp="off")
    pred0 = IntentPredictor.new(cfg, trajectory_fingerprint=traj_encoder.fingerprint)
    targets = torch.as_tensor(traj_encoder.encode(kitti.future[tr]))

    def train_loss(p):
        scene, _ = cache.get(cache.rows([kitti.ids[i] for i in tr]), np.zeros(len(tr), np.int64))
        p.model.eval()
        with torch.no_grad():
            out = p.model(torch.as_tensor(kitti.history[tr]), torch.as_tensor(kitti.command[tr]), scene)
        return intent_loss(out, targets)[0].item()

    before = train_loss(pred0)
    r = train_intent(
        samples,
        tr,
        va,
        trajectory_encoder=traj_encoder,
        cache=cache,
        config=cfg,
        train_config=tc,
        progress=False,
    )
    assert train_loss(r.predictor) < before
    assert r.best_val_cos >= r.initial_val_cos
    # the predictor is a query producer in the encoder's space
    scene, keep = cache.get(cache.rows([kitti.ids[i] for i in va[:3]]), np.zeros(3, np.int64))
    batch = IntentBatch(history=kitti.history[va[:3]], command=kitti.command[va[:3]], scene=scene)
    q = r.predictor.produce(batch)
    assert isinstance(r.predictor, trajmem.QueryProducer)
    assert q.latents.shape == (3, 8, traj_encoder.latent_dim) and q.fingerprint == traj_encoder.fingerprint
    mem = trajmem.TrajectoryMemory.build(kitti.future[tr], traj_encoder, progress=False)
    assert mem.search(q, 5).ids.shape == (3, 5)
    # checkpoint round trip, no pickle, backbone provenance recorded
    d = r.predictor.save(tmp_path / "ckpt")
    meta = json.loads((d / "config.json").read_text())
    assert meta["backbone_pretrained"] is False and meta["trajectory_fingerprint"] == traj_encoder.fingerprint
    assert sorted(os.listdir(d)) == ["config.json", "model.safetensors"]
    back = IntentPredictor.load(d, trajectory_fingerprint=traj_encoder.fingerprint)
    np.testing.assert_array_equal(back.produce(batch).latents, q.latents)
    # another trajectory encoder is refused: loading, training, searching
    other = TrajectoryEncoder(
        TrajectoryEncoderConfig.small(width=32, depth=1, heads=2, decoder_depth=1), seed=4
    )
    with pytest.raises(FingerprintMismatchError, match="retrain"):
        IntentPredictor.load(d, trajectory_fingerprint=other.fingerprint)
    with pytest.raises(FingerprintMismatchError):
        train_intent(
            samples, tr, va, trajectory_encoder=other, cache=cache, init=back, train_config=tc, progress=False
        )
    other_mem = trajmem.TrajectoryMemory.build(kitti.future[tr], other, progress=False)
    with pytest.raises(FingerprintMismatchError):
        other_mem.search(q, 5)


def test_feature_cache_is_bound_to_its_backbone(cache, kitti):
    assert (len(cache), cache.n_views) == (len(kitti.ids), 5) and cache.pretrained is False
    _, keep = cache.get(np.arange(len(cache)), np.zeros(len(cache), np.int64))
    assert keep.all()  # the clean view
    with pytest.raises(FingerprintMismatchError, match="rebuild the cache"):
        FeatureCache(cache.path, backbone_fingerprint="sha256:" + "0" * 64)
    with pytest.raises(ConfigError, match="not in the feature cache"):
        cache.rows(["nope"])


class RegionBackbone:
    """A constructed backbone whose tokens see only the top-left 8×8 pixels of every frame."""

    token_dim = 4
    identity = {"class": "RegionBackbone", "pretrained": False}
    fingerprint = "sha256:region"

    def tokens(self, px):
        region = px[:, :, :, :8, :8].mean(dim=(2, 3, 4))  # (B, F)
        return torch.stack([region, region**2, -region, region * 0 + 1], dim=-1)  # (B, F, 4)


def test_occlusion_analysis_on_a_constructed_case():
    pred = IntentPredictor.new(
        IntentConfig.small(width=16, depth=1, heads=2, scene_dim=4, latent_dim=8, dropout=0.0),
        trajectory_fingerprint="sha256:t",
    )
    rng = np.random.default_rng(0)
    px = torch.as_tensor(rng.normal(1.0, 0.1, size=(6, 4, 3, 32, 32)).astype(np.float32))
    masks = np.zeros((6, 4, 32, 32), bool)
    masks[:, :, :8, :8] = True  # the "agent": exactly what the backbone looks at
    hist = np.zeros((6, 4, 3), np.float32)
    rep = occlusion_analysis(pred, RegionBackbone(), px, masks, hist, np.ones(6, np.int64), seed=42)
    assert rep.mean_given > 0 and (rep.delta_given > 0).all()
    # a random equal-area mask overlaps the region less, so it moves the intent less
    assert rep.mean_random < rep.mean_given and rep.ratio > 1 and rep.share_given_larger >= 0.8
    with pytest.raises(trajmem.errors.ShapeError):
        occlusion_analysis(pred, RegionBackbone(), px, masks[:, :2], hist, np.ones(6, np.int64))
    # the random masks: drawn independently per sample and frame, each of the given area
    from trajmem_models.occlusion import random_like

    given = np.zeros((3, 4, 32, 32), bool)
    given[:, :, 2:9, 3:12] = True
    given[1, 2] = False
    rand = random_like(given, np.random.default_rng(42))
    np.testing.assert_array_equal(rand.sum((2, 3)), given.sum((2, 3)))
    assert len({rand[b, f].tobytes() for b in range(3) for f in range(4) if given[b, f].any()}) == 11


def test_occlusion_measures_the_final_selection_after_scorer_and_gate():
    """With a gate that rejects every candidate but the worst-ranked, the selection is not the
    top-1 retrieval: the report follows what the planner would drive."""
    pred = IntentPredictor.new(
        IntentConfig.small(width=16, depth=1, heads=2, scene_dim=4, latent_dim=8, dropout=0.0),
        trajectory_fingerprint="sha256:t",
    )
    rng = np.random.default_rng(0)
    px = torch.as_tensor(rng.normal(1.0, 0.1, size=(3, 4, 3, 32, 32)).astype(np.float32))
    masks = np.zeros((3, 4, 32, 32), bool)
    masks[:, :, :8, :8] = True
    traj = trajmem.synth.generate(50, seed=1).future
    keys = np.random.default_rng(2).normal(size=(50, 8, 8))
    mem = trajmem.TrajectoryMemory.from_keys(keys, traj, fingerprint="sha256:t")

    class LastOnly:
        def failure_probability(self, candidates, context):
            p = np.ones(candidates.ids.shape)
            p[:, -1] = 0.0
            return p

    args = (pred, RegionBackbone(), px, masks, np.zeros((3, 4, 3), np.float32), np.ones(3, np.int64))
    plain = occlusion_analysis(*args, memory=mem)
    gated = occlusion_analysis(*args, memory=mem, gate=LastOnly(), k=10)
    np.testing.assert_array_equal(plain.selected_change_m, plain.top1_change_m)  # no gate: the top-1
    np.testing.assert_array_equal(gated.top1_change_m, plain.top1_change_m)
    assert gated.selected_change_m.shape == (3,) and gated.selected_changed.dtype == bool
    # what the gate leaves: the 10th candidate of the clean and of the masked frames
    bb, hist, cmd = RegionBackbone(), args[4], args[5]
    blanked = px.clone()
    blanked[torch.as_tensor(masks)[:, :, None].expand_as(blanked)] = 0.0
    z = [
        pred.predict(IntentBatch(history=hist, command=cmd, scene=bb.tokens(x))).numpy()
        for x in (px, blanked)
    ]
    r0, rg = (mem.search(zz, 10, fingerprint="sha256:t") for zz in z)
    expect = trajmem.trajectory.ade(r0.trajectories[:, -1], rg.trajectories[:, -1])
    np.testing.assert_allclose(gated.selected_change_m, expect)
