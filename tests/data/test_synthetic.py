"""The synthetic LiDAR dataset: determinism, labels, point statistics, occlusion, splits,
cache, configuration and the multi-worker DataLoader."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
import yaml

import pillar_ext
from pillar_od.configtools import ConfigError, apply_overrides, to_dict
from pillar_od.data.frame import LEVEL_1, LEVEL_2, TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_VEHICLE, collate
from pillar_od.data.synthetic import (
    SceneBuilder,
    SceneConfig,
    SensorConfig,
    SyntheticConfig,
    SyntheticDataset,
    frame_from_scan,
    frame_rng,
    generate_frame,
    generate_scene,
    objects,
    ray_pattern,
    raycast,
    scan_scene,
)
from pillar_od.data.synthetic import cache as cache_module
from pillar_od.data.synthetic.ground import GroundSurface
from pillar_od.data.synthetic.portable_math import sincos, sincos_scalar
from pillar_od.data.synthetic.primitives import BOX

TINY = SyntheticConfig.preset("tiny", train_frames=8, val_frames=4)
WAYMO = SyntheticConfig.preset("waymo", train_frames=4, val_frames=2)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: these tests move small tensors, and on a small shared machine
    intra-op threads only add synchronisation delays."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def frame_digest(frame, with_counts: bool = True) -> str:
    """A hash of a frame's arrays (points, boxes, labels, ids and optionally point counts)."""
    h = hashlib.sha256()
    names = ["points", "boxes", "labels", "object_ids"] + (["num_points", "difficulty"] if with_counts else [])
    for name in names:
        h.update(getattr(frame, name).numpy().tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def waymo_scene_and_scan():
    rng = frame_rng(WAYMO.seed, "train", 1)
    scene = generate_scene(WAYMO.scene, rng)
    scan = scan_scene(scene, WAYMO.sensor, rng)
    return scene, scan


@pytest.fixture(scope="module")
def tiny_frames():
    return [generate_frame(TINY, "train", i) for i in range(4)]


# Determinism


def test_same_frame_is_bitwise_identical_and_indices_splits_seeds_differ():
    a, b = generate_frame(TINY, "train", 3), generate_frame(TINY, "train", 3)
    for name in ("points", "boxes", "labels", "num_points", "difficulty", "object_ids"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.frame_id == b.frame_id
    others = [
        generate_frame(TINY, "train", 4),
        generate_frame(TINY, "val", 3),
        generate_frame(dataclasses.replace(TINY, seed=1), "train", 3),
    ]
    for other in others:
        assert frame_digest(other) != frame_digest(a)
        assert other.points.shape != a.points.shape or not torch.equal(other.points, a.points)


@pytest.mark.slow
def test_generation_is_identical_in_a_fresh_process_with_other_thread_counts():
    code = (
        "import hashlib, torch\n"
        "torch.set_num_threads(2)\n"
        "from pillar_od.data.synthetic import SyntheticConfig, generate_frame\n"
        "f = generate_frame(SyntheticConfig.preset('tiny', train_frames=8), 'train', 5)\n"
        "h = hashlib.sha256()\n"
        "for n in ('points', 'boxes', 'labels', 'object_ids', 'num_points', 'difficulty'):\n"
        "    h.update(getattr(f, n).numpy().tobytes())\n"
        "print(h.hexdigest())\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "2", "PYTHONHASHSEED": "123"}
    out = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == frame_digest(generate_frame(TINY, "train", 5))


# A fingerprint of one frame, recorded when the generator last changed (GENERATOR_VERSION). It
# checks that a frame is the same on every machine: the generator uses only correctly rounded
# arithmetic and numpy's stable PCG64 streams. If the generator is changed on purpose, bump
# GENERATOR_VERSION and record the new value; a failure without such a change means frames
# differ between machines, which breaks the dataset's promise.
GOLDEN_TINY_TRAIN_0 = "bfa685d3c9104752d7db5ff55302b74480432cbac87718bb012be8b8abbb594c"


def test_frame_matches_the_recorded_fingerprint():
    frame = generate_frame(TINY, "train", 0)
    assert frame_digest(frame, with_counts=False) == GOLDEN_TINY_TRAIN_0


def test_portable_sincos_is_accurate_and_the_scalar_version_is_bitwise_equal():
    x = np.concatenate([np.linspace(-40.0, 40.0, 4001), np.arange(-16, 17) * (math.pi / 4), [0.0, -0.0, 1e-300]])
    s, c = sincos(x)
    assert np.max(np.abs(s - np.sin(x))) < 4e-16
    assert np.max(np.abs(c - np.cos(x))) < 4e-16
    assert all(sincos_scalar(v) == (s[i], c[i]) for i, v in enumerate(x))
    with pytest.raises(ValueError, match="finite"):
        sincos(np.array([np.nan]))


# Labels


def test_num_points_equals_a_recount_with_points_in_boxes(tiny_frames, waymo_scene_and_scan):
    scene, scan = waymo_scene_and_scan
    waymo = frame_from_scan(scene, scan, "w")
    for frame in tiny_frames + [waymo]:
        owner = pillar_ext.points_in_boxes(frame.points, frame.boxes)
        recount = torch.bincount(owner[owner >= 0], minlength=frame.boxes.shape[0])
        assert torch.equal(frame.num_points, recount)
        assert frame.num_points.sum() > 0
        expected = torch.where(frame.num_points <= 5, LEVEL_2, LEVEL_1)
        assert torch.equal(frame.difficulty, expected)


def test_labels_have_waymo_types_realistic_sizes_unique_ids_and_no_overlaps(tiny_frames):
    ids = set()
    for frame in tiny_frames:
        labels, boxes = frame.labels, frame.boxes
        assert set(labels.tolist()) <= {TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST}
        assert frame.boxes.dtype == torch.float32 and frame.labels.dtype == torch.int64
        kinds = frame.meta["kinds"]
        assert len(kinds) == boxes.shape[0]
        for kind, box, label in zip(kinds, boxes.tolist(), labels.tolist()):
            l, w, h = box[3:6]
            if kind in objects.VEHICLE_SIZES:
                assert label == TYPE_VEHICLE
                limits = objects.VEHICLE_SIZES[kind]
                for value, (_, _, lo, hi) in zip((l, w, h), limits):
                    assert lo - 1e-4 <= value <= hi + 1e-4, (kind, box)
            elif kind == "pedestrian":
                assert label == TYPE_PEDESTRIAN and 0.5 <= l <= 1.0 and 0.6 <= w <= 0.9 and 1.5 <= h <= 1.95
            else:
                assert kind == "cyclist" and label == TYPE_CYCLIST
                assert 1.6 <= l <= 2.0 and 0.6 <= w <= 0.8 and 1.55 <= h <= 1.9
        # No two labelled objects intersect (bird's-eye IoU 0, so none in 3D either).
        iou = pillar_ext.box_iou_bev(boxes, boxes)
        off_diagonal = iou[~torch.eye(boxes.shape[0], dtype=torch.bool)]
        assert off_diagonal.numel() == 0 or off_diagonal.max() == 0
        new = set(frame.object_ids.tolist())
        assert len(new) == boxes.shape[0] and not (new & ids)
        ids |= new


def test_label_boxes_contain_their_parts_and_stand_on_the_ground():
    rng = frame_rng(TINY.seed, "train", 2)
    scene = generate_scene(TINY.scene, rng)
    prims = scene.primitives
    corners = prims.corners()
    owned = np.nonzero(prims.owner >= 0)[0]
    assert set(prims.owner[owned]) == set(range(scene.boxes.shape[0]))
    for p in owned:
        box = scene.boxes[prims.owner[p]]
        c, s = math.cos(box[6]), math.sin(box[6])
        d = corners[p] - box[:3]
        u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        assert np.all(np.abs(u) <= box[3] / 2 + 1e-6) and np.all(np.abs(v) <= box[4] / 2 + 1e-6)
        # Legs may dip a few millimetres below the box bottom where a stride lifts the foot
        # corner's box edge; nothing pokes through the top.
        assert np.all(np.abs(d[:, 2]) <= box[5] / 2 + 5e-3)
    bottoms = scene.boxes[:, 2] - scene.boxes[:, 5] / 2
    ground = scene.ground.height(scene.boxes[:, 0], scene.boxes[:, 1])
    np.testing.assert_allclose(bottoms, ground, atol=1e-9)


def test_objects_with_no_points_stay_labelled():
    builder = SceneBuilder()
    builder.add_vehicle(10.0, 0.0)
    builder.add_vehicle(200.0, 0.0)  # beyond the range
    scene = builder.build()
    frame = frame_from_scan(scene, scan_scene(scene, TINY.sensor, np.random.default_rng(0)), "x")
    assert frame.boxes.shape[0] == 2
    assert frame.num_points[0] > 50 and frame.num_points[1] == 0
    assert frame.difficulty[1] == LEVEL_2


# Point statistics


def test_waymo_like_frame_statistics(waymo_scene_and_scan):
    scene, scan = waymo_scene_and_scan
    pts = scan.points
    assert 100_000 <= pts.shape[0] <= 200_000
    assert pts.dtype == np.float32 and pts.shape[1] == 5 and np.all(np.isfinite(pts))
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1)) and np.all((pts[:, 4] >= 0) & (pts[:, 4] <= 1.5))
    rng_xy = np.hypot(pts[:, 0], pts[:, 1])
    assert rng_xy.max() <= WAYMO.sensor.max_range + 0.1
    # Density (points per square metre) falls with range.
    edges = [7.0, 15.0, 25.0, 40.0, 75.0]
    density = [((rng_xy >= a) & (rng_xy < b)).sum() / (math.pi * (b * b - a * a)) for a, b in zip(edges, edges[1:])]
    assert all(d0 > 1.5 * d1 for d0, d1 in zip(density, density[1:])), density
    # No point inside a solid part, shrunk by the largest range noise (plus 1 cm).
    sensor = WAYMO.sensor
    shrink = sensor.range_noise_std * sensor.range_noise_clip + 0.01
    assert not np.any(scene.primitives.contains(pts, shrink=shrink))
    # Ground returns lie on the ground surface (within the range noise).
    ground = scan.primitive == raycast.GROUND
    assert 0.3 < ground.mean() < 0.95
    dz = pts[ground, 2] - scene.ground.height(pts[ground, 0], pts[ground, 1])
    assert np.max(np.abs(dz)) < sensor.range_noise_std * sensor.range_noise_clip + 1e-3
    assert 1e-3 < np.std(dz) < sensor.range_noise_std
    # Returns of labelled objects fall inside their own label boxes (noise may push a few out).
    on_object = scan.owner >= 0
    owner = pillar_ext.points_in_boxes(
        torch.from_numpy(pts[on_object]), torch.from_numpy(scene.boxes.astype(np.float32))
    )
    assert (owner.numpy() == scan.owner[on_object]).mean() > 0.99
    # Something other than labelled objects returns points too (distractors).
    assert np.sum((scan.primitive >= 0) & (scan.owner < 0)) > 1000


def test_tiny_preset_frames_are_small_and_hold_enough_objects(tiny_frames):
    for frame in tiny_frames:
        assert 10_000 <= frame.points.shape[0] <= 30_000
        assert frame.points[:, :2].abs().max() <= TINY.sensor.max_range + 0.1
    seen = [int(((f.labels == TYPE_VEHICLE) & (f.num_points > 0)).sum()) for f in tiny_frames]
    assert min(seen) >= 5 and np.mean(seen) >= 8, seen


def test_ray_caster_matches_a_brute_force_nearest_hit():
    sensor = dataclasses.replace(SensorConfig.tiny(), azimuth_steps=256)
    pattern = ray_pattern(sensor)
    scene = generate_scene(TINY.scene, frame_rng(0, "train", 6))
    hits = raycast.cast(scene, pattern, sensor.min_range, sensor.max_range, np.random.default_rng(0))
    prims = scene.primitives
    best = np.full(pattern.num_rays, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p in np.nonzero(prims.shape == BOX)[0]:
            local_o = prims.rotation[p].T @ (pattern.origin - prims.center[p])
            local_d = pattern.directions @ prims.rotation[p]
            t1 = (-prims.half_size[p] - local_o) / local_d
            t2 = (prims.half_size[p] - local_o) / local_d
            near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
            best = np.where((near <= far) & (near > 0) & (near < best), near, best)
    is_box_hit = (hits.primitive >= 0) & (prims.shape[np.maximum(hits.primitive, 0)] == BOX)
    np.testing.assert_allclose(hits.distance[is_box_hit], best[hits.ray[is_box_hit]], atol=1e-4)
    # Every ray whose nearest solid hit is in range and before the ground hits that box (or
    # foliage in front of it).
    d = pattern.directions
    t_ground, _, _ = scene.ground.intersect(pattern.origin, d[:, 0], d[:, 1], d[:, 2], sensor.max_range)
    expected = np.nonzero((best < t_ground) & (best >= sensor.min_range) & (best <= sensor.max_range))[0]
    got = set(hits.ray[hits.primitive >= 0].tolist())
    assert expected.size > 500 and set(expected.tolist()) <= got


# Occlusion


def test_a_vehicle_behind_another_gets_far_fewer_points():
    sensor = SensorConfig.waymo()

    def count(vehicles):
        builder = SceneBuilder()
        for x in vehicles:
            builder.add_vehicle(x, 0.0, heading=0.0, kind="car")
        scene = builder.build()
        frame = frame_from_scan(scene, scan_scene(scene, sensor, np.random.default_rng(1)), "occlusion")
        return frame.num_points.tolist()

    (alone,) = count([20.0])
    near, behind = count([12.0, 20.0])
    assert alone > 200
    assert near > alone  # the near car is closer, so it gets more points
    assert behind < 0.25 * alone


def test_hand_made_scene_with_ground_slope_and_every_object_kind():
    ground = GroundSurface(slope=(0.02, -0.01))
    builder = SceneBuilder(ground=ground)
    for k, kind in enumerate(objects.VEHICLE_KINDS):
        builder.add_vehicle(8.0 + 16.0 * k, 6.0, heading=0.3 * k, kind=kind)
    builder.add_pedestrian(6.0, -4.0, heading=1.0, gait=0.8, rng=np.random.default_rng(0))
    builder.add_cyclist(10.0, -5.0, heading=-0.5)
    builder.add_wall(0.0, 12.0, 0.0, 20.0, 2.0)
    builder.add_tree(-8.0, -8.0, rng=np.random.default_rng(1))
    builder.add_pole(-6.0, 6.0, 7.0, arm_heading=0.0, sign=True)
    builder.add_building(-25.0, 0.0, math.pi / 2, 20.0, 10.0, 12.0, rng=np.random.default_rng(2))
    builder.add_bush(5.0, 10.0, 0.0, 3.0, rng=np.random.default_rng(3))
    builder.add_clutter("bin", 4.0, -3.0, 0.0, (0.6, 0.6, 1.0))
    scene = builder.build()
    frame = frame_from_scan(scene, scan_scene(scene, SensorConfig.waymo(), np.random.default_rng(2)), "hand")
    assert frame.labels.tolist() == [1, 1, 1, 1, 2, 4]
    assert bool(torch.all(frame.num_points > 20)), frame.num_points
    np.testing.assert_allclose(
        frame.boxes[:, 2] - frame.boxes[:, 5] / 2, ground.height(frame.boxes[:, 0], frame.boxes[:, 1]), atol=1e-5
    )


def test_foliage_is_sparse_and_lets_rays_through():
    sensor = SensorConfig.waymo()

    def count(with_tree):
        builder = SceneBuilder()
        builder.add_vehicle(20.0, 0.0)
        if with_tree:
            builder.add_bush(14.0, 0.0, math.pi / 2, 3.0, rng=np.random.default_rng(4))
        scene = builder.build()
        return int(frame_from_scan(scene, scan_scene(scene, sensor, np.random.default_rng(1)), "x").num_points[0])

    alone, behind_bush = count(False), count(True)
    assert 0 < behind_bush < alone


# Splits, dataset, cache


def test_splits_have_their_sizes_and_val_differs_from_train():
    train, val = SyntheticDataset(TINY, "train"), SyntheticDataset(TINY, "val")
    assert len(train) == 8 and len(val) == 4
    assert val[0].frame_id != train[0].frame_id
    assert frame_digest(val[0]) != frame_digest(train[0])
    assert torch.equal(train[-1].points, train[7].points)
    with pytest.raises(IndexError):
        train[8]
    with pytest.raises(ValueError, match="split"):
        SyntheticDataset(TINY, "test")
    with pytest.raises(IndexError):
        generate_frame(TINY, "val", 4)


def test_cache_round_trip_is_exact_and_used(tmp_path, monkeypatch):
    config = dataclasses.replace(TINY, cache_dir=str(tmp_path))
    first = SyntheticDataset(config, "train")[1]
    files = list(tmp_path.rglob("*.npz"))
    assert len(files) == 1 and not list(tmp_path.rglob("*.tmp"))

    def fail(*args, **kwargs):
        raise AssertionError("the cache was not used")

    monkeypatch.setattr("pillar_od.data.synthetic.dataset.generate_frame", fail)
    again = SyntheticDataset(config, "train")[1]
    assert frame_digest(again) == frame_digest(first)
    assert again.frame_id == first.frame_id and again.meta == first.meta


def test_corrupt_cache_file_is_regenerated_with_a_warning(tmp_path):
    config = dataclasses.replace(TINY, cache_dir=str(tmp_path))
    reference = SyntheticDataset(config, "train")[2]
    (path,) = tmp_path.rglob("*.npz")
    path.write_bytes(b"not a zip file")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        frame = SyntheticDataset(config, "train")[2]
    assert frame_digest(frame) == frame_digest(reference)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert frame_digest(SyntheticDataset(config, "train")[2]) == frame_digest(reference)


def test_cache_key_changes_with_every_field_that_changes_frames():
    base = SyntheticConfig.preset("tiny")
    keys = {base.cache_key()}
    variants = []
    for part in ("sensor", "scene"):
        obj = getattr(base, part)
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if isinstance(value, str):
                new = value + "x"
            elif isinstance(value, tuple):  # (min, max) ranges and weights: raise the last one
                new = value[:-1] + (value[-1] + 1 if isinstance(value[-1], int) else value[-1] * 1.01,)
            elif isinstance(value, int):
                new = value + 1
            else:
                new = value * 0.99 if value else 0.01
            variants.append(
                (part, f.name, dataclasses.replace(base, **{part: dataclasses.replace(obj, **{f.name: new})}))
            )
    variants.append(("", "seed", dataclasses.replace(base, seed=5)))
    for part, name, config in variants:
        key = config.cache_key()
        assert key not in keys, f"{part}.{name} does not change the cache key"
        keys.add(key)
    # Split sizes and the cache folder do not change frames, so not the key either.
    assert dataclasses.replace(base, train_frames=3, cache_dir="/x").cache_key() == base.cache_key()
    assert cache_module.FrameCache("/c", "a").folder != cache_module.FrameCache("/c", "b").folder


def test_a_cache_folder_under_the_home_directory_is_expanded(tmp_path, monkeypatch):
    """``cache_dir="~/.cache/pillar-od"`` (the docs' example) is the user's cache, not a
    folder named "~" below the working directory."""
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    folder = cache_module.FrameCache("~/.cache/pillar-od", "a").folder
    assert folder.parent == tmp_path / ".cache" / "pillar-od"
    config = dataclasses.replace(TINY, cache_dir="~/.cache/pillar-od")
    SyntheticDataset(config, "train")[0]
    assert any((tmp_path / ".cache" / "pillar-od").glob("synthetic-*/train_*.npz"))
    assert not (tmp_path / "~").exists()


def test_multi_worker_dataloader_yields_the_same_frames():
    dataset = SyntheticDataset(dataclasses.replace(TINY, train_frames=4), "train")
    loader = torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=2, collate_fn=collate)
    batches = list(loader)
    assert [b.batch_size for b in batches] == [2, 2]
    frames = [f for b in batches for f in b.frames]
    for i, frame in enumerate(frames):
        assert frame_digest(frame) == frame_digest(generate_frame(TINY, "train", i))
    assert batches[0].points.shape[0] == batches[0].point_batch.shape[0]
    assert batches[0].point_batch.max() == 1


# Configuration


def test_config_validation_names_the_field():
    def build(overrides):
        return apply_overrides(SyntheticConfig(), overrides)

    with pytest.raises(ConfigError, match=r"^sensor: num_beams must be an integer in \[1, 512\], got 0"):
        build({"sensor": {"num_beams": 0}})
    with pytest.raises(ConfigError, match="sensor: elevation_min_deg"):
        build({"sensor": {"elevation_min_deg": 5.0, "elevation_max_deg": 2.0}})
    with pytest.raises(ConfigError, match="scene: busyness"):
        build({"scene": {"busyness": [2.0, 1.0]}})
    with pytest.raises(ConfigError, match="scene: vehicle_mix"):
        build({"scene": {"vehicle_mix": [0.0, 0.0, 0.0, 0.0]}})
    with pytest.raises(ConfigError, match="train_frames must be an integer"):
        build({"train_frames": -1})
    with pytest.raises(ConfigError, match="sensor.preset: unknown sensor preset 'lidar9'"):
        build({"sensor": "lidar9"})
    with pytest.raises(ConfigError, match="unknown synthetic preset"):
        build({"preset": "nuscenes"})
    with pytest.raises(ValueError, match="unknown synthetic preset"):
        SyntheticConfig.preset("nuscenes")


def test_a_config_built_in_code_is_validated_by_the_dataset():
    with pytest.raises(ConfigError, match="SyntheticConfig: train_frames"):
        SyntheticDataset(SyntheticConfig(train_frames=-1))
    with pytest.raises(ConfigError, match="SyntheticConfig: sensor: num_beams"):
        SyntheticDataset(SyntheticConfig(sensor=SensorConfig(num_beams=0)))
    with pytest.raises(ConfigError, match="SyntheticConfig: sensor must be a SensorConfig"):
        SyntheticDataset(SyntheticConfig(sensor="waymo"))


def test_config_round_trips_through_plain_data_and_rejects_unknown_keys():
    config = apply_overrides(
        SyntheticConfig(),
        {"preset": "tiny", "seed": 3, "sensor": {"azimuth_steps": 512}, "scene": {"busyness": [0.5, 1.0]}},
    )
    assert config.seed == 3 and config.sensor.azimuth_steps == 512 and config.scene.busyness == (0.5, 1.0)
    assert config.sensor.num_beams == SensorConfig.tiny().num_beams
    assert apply_overrides(SyntheticConfig(), to_dict(config)) == config
    assert yaml.safe_load(yaml.safe_dump(to_dict(config))) == to_dict(config)
    assert apply_overrides(SyntheticConfig(), {"sensor": "kitti"}).sensor == SensorConfig.kitti()
    assert apply_overrides(SyntheticConfig(), {"scene": "urban"}).scene == SceneConfig.urban()
    assert apply_overrides(
        SyntheticConfig(), {"sensor": {"preset": "kitti", "num_beams": 32}}
    ).sensor == dataclasses.replace(SensorConfig.kitti(), num_beams=32)
    with pytest.raises(ConfigError, match="frames: unknown key"):
        apply_overrides(SyntheticConfig(), {"frames": 3})
    with pytest.raises(ConfigError, match="sensor.beams: unknown key; did you mean 'num_beams'"):
        apply_overrides(SyntheticConfig(), {"sensor": {"beams": 3}})
    assert SyntheticConfig() == SyntheticConfig.preset("tiny")


def test_presets_match_the_sensors_they_imitate():
    waymo, kitti = SensorConfig.waymo(), SensorConfig.kitti()
    assert (waymo.num_beams, waymo.elevation_max_deg, waymo.elevation_min_deg) == (64, 2.4, -17.6)
    assert waymo.azimuth_steps == 2650 and waymo.max_range == 75.0 and waymo.mount_height == 2.0
    assert (kitti.num_beams, kitti.elevation_max_deg, kitti.elevation_min_deg) == (64, 2.0, -24.8)
    assert kitti.mount_height == 1.73 and kitti.max_range == 120.0
    assert math.isclose(360.0 / kitti.azimuth_steps, 0.08)
    pattern = ray_pattern(waymo)
    assert pattern.num_rays == 64 * 2650
    np.testing.assert_allclose(np.linalg.norm(pattern.directions, axis=1), 1.0, atol=1e-12)
    assert math.isclose(math.degrees(pattern.elevation[0]), 2.4) and math.isclose(
        math.degrees(pattern.elevation[-1]), -17.6
    )


@pytest.mark.slow
def test_kitti_like_frame_is_plausible():
    config = SyntheticConfig.preset("kitti", train_frames=1)
    frame = generate_frame(config, "train", 0)
    assert 100_000 <= frame.points.shape[0] <= 300_000
    assert frame.points[:, :2].norm(dim=1).max() <= 120.1
    assert int((frame.num_points > 0).sum()) >= 5


def test_an_empty_scene_gives_ground_only_and_no_labels():
    scene = SceneBuilder().build()
    frame = frame_from_scan(scene, scan_scene(scene, TINY.sensor, np.random.default_rng(0)), "empty")
    assert frame.boxes.shape == (0, 7) and frame.num_points.shape == (0,)
    assert 5_000 < frame.points.shape[0] < 30_000
    np.testing.assert_allclose(frame.points[:, 2].numpy(), 0.0, atol=0.07)
    batch = collate([frame, generate_frame(TINY, "train", 0)])
    assert batch.box_batch.min() == 1 and batch.batch_size == 2
