"""Top-down frames of recorded scenes: what they show, where, and that the image path runs on
them end to end (render → feature cache → intent predictor)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajmem.errors import ConfigError
from trajmem_models.labels import save_scene
from trajmem_models.sim import simulate_scene
from trajmem_models.topdown import (
    AGENT_COLORS,
    DRIVABLE,
    EGO,
    FRAME_OFFSETS,
    TopDownConfig,
    camera_samples,
    render_topdown,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def scene():
    return simulate_scene("highway", 3, duration_s=8.0)


def _mask(img: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return (img == np.array(colour, np.uint8)).all(-1)


def test_the_ego_is_drawn_where_the_view_puts_it_heading_up(scene):
    cfg = TopDownConfig(size=128, meters=64.0, ego_row=0.75)
    img = render_topdown(scene, 40, cfg)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    rows, cols = np.nonzero(_mask(img, EGO))
    per_m = cfg.size / cfg.meters
    # the box centre lies rear_axle_to_center ahead of the rear axle (the view's origin)
    from trajmem_models.scene.vehicle import PACIFICA

    centre_row = cfg.size * cfg.ego_row - PACIFICA.rear_axle_to_center * per_m
    assert abs(rows.mean() - centre_row) < 1.0 and abs(cols.mean() - cfg.size / 2) < 1.0
    length, width = scene.ego[40, 5:7]
    assert np.ptp(rows) > np.ptp(cols)  # heading up: the box is longer than wide on the screen
    assert abs((np.ptp(rows) + 1) - length * per_m) <= 2 and abs((np.ptp(cols) + 1) - width * per_m) <= 2
    assert _mask(img, DRIVABLE).mean() > 0.05  # the road around it


def test_other_vehicles_appear_at_their_positions_in_the_ego_frame(scene):
    cfg = TopDownConfig(size=256, meters=100.0, ego_row=0.5)
    t = 40
    img = render_topdown(scene, t, cfg)
    vehicles = _mask(img, AGENT_COLORS["VEHICLE"])
    per_m = cfg.size / cfg.meters
    seen = 0
    for state in scene.agents[:, t]:
        if not np.isfinite(state).all():
            continue
        x, y = scene.to_ego(t, state[None, :2])[0]
        col, row = cfg.size / 2 - y * per_m, cfg.size * cfg.ego_row - x * per_m
        if 3 <= col < cfg.size - 3 and 3 <= row < cfg.size - 3:
            assert vehicles[int(row), int(col)], (x, y)
            seen += 1
    assert seen >= 1


def test_the_same_scene_and_time_give_the_same_pixels_and_time_moves_the_view(scene):
    a, b = render_topdown(scene, 30), render_topdown(scene, 30)
    assert np.array_equal(a, b)
    assert not np.array_equal(render_topdown(scene, 30), render_topdown(scene, 45))
    again = simulate_scene("highway", 3, duration_s=8.0)
    assert np.array_equal(render_topdown(again, 30), a)


def test_bad_settings_and_times_are_named(scene):
    bad = (({"size": 4}, "size"), ({"meters": float("nan")}, "meters"), ({"ego_row": 1.5}, "ego_row"))
    for kw, name in bad:
        with pytest.raises(ConfigError, match=name):
            TopDownConfig(**kw)
    with pytest.raises(ConfigError, match="time index must be in 0..80, got 81"):
        render_topdown(scene, 81)
    with pytest.raises(ConfigError, match="stride"):
        camera_samples([scene], stride=0)
    with pytest.raises(ConfigError, match="no scenes"):
        camera_samples([])


def test_camera_samples_hold_each_frame_in_its_own_ego_frame_and_the_scene_windows(scene):
    cfg = TopDownConfig(size=32, meters=64.0)
    s, images, keys = camera_samples([scene], stride=10, cfg=cfg, progress=False)
    times = scene.eligible_times()[::10]
    assert len(s.ids) == len(times) and s.frames.shape == (len(times), 4, 32, 32, 3)
    assert s.ids[0] == f"{scene.name}_t{times[0]:04d}" and set(s.sequence) == {"train"}  # seed 3
    for i, t in enumerate(times):
        for j, off in enumerate(FRAME_OFFSETS):
            assert np.array_equal(s.frames[i, j], render_topdown(scene, int(t) - off, cfg))
        h, f, v = scene.window(int(t))
        assert np.array_equal(s.history[i], h) and np.array_equal(s.future[i], f)
        assert s.speed[i] == np.float32(v)
    assert len(keys) == len(images) == len(set(keys))  # overlapping samples share their frames


def test_render_features_and_train_intent_run_end_to_end_from_the_command_line(tmp_path, scene):
    pytest.importorskip("torch", reason="training needs the torch extra (pip install 'trajmem[models]')")
    """``trajmem-models render`` writes a camera-samples directory that ``features`` (a small
    real ``VJEPA2Model``, saved locally) and ``train-intent`` read as they read KITTI's."""
    from transformers import VJEPA2Config

    from trajmem.encoders import TrajectoryEncoder, TrajectoryEncoderConfig
    from trajmem_models.backbones import VJEPA2Backbone
    from trajmem_models.cli import main
    from trajmem_models.feature_cache import FeatureCache
    from trajmem_models.intent import IntentPredictor
    from trajmem_models.kitti import load_kitti_frames

    scenes = tmp_path / "scenes"
    save_scene(scene, scenes / f"scene-{scene.name}.npz")
    test_scene = simulate_scene("merge", 8, duration_s=7.0)  # seed 8: the held-out split
    save_scene(test_scene, scenes / f"scene-{test_scene.name}.npz")
    frames = tmp_path / "frames"
    assert main(["render", "--scenes", str(scenes), "--out", str(frames), "--stride", "10", "--size", "32",
                 "--json"]) == 0  # fmt: skip
    loaded = load_kitti_frames(frames)
    direct, _, _ = camera_samples([scene, test_scene], stride=10, cfg=TopDownConfig(size=32), progress=False)
    by_id = {i: k for k, i in enumerate(direct.ids)}
    order = [by_id[i] for i in loaded.ids]
    assert np.array_equal(loaded.frames, direct.frames[order])  # PNG is lossless: the same pixels
    np.testing.assert_allclose(loaded.history, direct.history[order], atol=1e-5)
    assert np.array_equal(loaded.future, direct.future[order])
    assert sorted(set(loaded.sequence)) == ["test", "train"]
    cfg = VJEPA2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, crop_size=32,
                       patch_size=16, pred_hidden_size=16, pred_num_hidden_layers=1,
                       pred_num_attention_heads=2, frames_per_clip=4)  # fmt: skip
    VJEPA2Backbone.from_config(cfg).model.save_pretrained(tmp_path / "vjepa2")
    feats = tmp_path / "feats.h5"
    assert main(["features", "--frames", str(frames), "--backbone", str(tmp_path / "vjepa2"),
                 "--views", "1", "--out", str(feats), "--quiet"]) == 0  # fmt: skip
    assert len(FeatureCache(feats)) == len(loaded.ids)
    small = TrajectoryEncoderConfig.small(width=32, depth=1, heads=2, decoder_depth=1)
    enc = TrajectoryEncoder(small, seed=3)
    enc.save(tmp_path / "stage1")
    out = tmp_path / "intent"
    assert main(["train-intent", "--frames", str(frames), "--features", str(feats), "--encoder",
                 str(tmp_path / "stage1"), "--out", str(out), "--train-seq", "train", "--steps", "2",
                 "--batch-size", "2", "--json"]) == 0  # fmt: skip
    pred = IntentPredictor.load(out)
    meta = json.loads((out / "config.json").read_text())
    assert pred.config.use_images and meta["backbone_fingerprint"] == FeatureCache(feats).backbone_fingerprint
