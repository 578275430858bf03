"""The typed config: defaults, presets, overrides and the errors they give."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import yaml

from pillar_od.config import (
    CONFIG_DIR,
    MODEL_PRESET_DIR,
    Config,
    ConfigError,
    ModelConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def test_defaults_are_the_papers_values():
    c = Config()
    assert c.model.grid.shape == (512, 512) and c.model.grid.x_range == (-75.2, 75.2)
    assert (c.model.cylindrical.azimuth_bins, c.model.cylindrical.z_bins) == (2560, 100)
    assert c.model.backbone.layers == (4, 6, 6) and c.model.backbone.channels == (128, 128, 256)
    assert c.model.backbone.strides == (2, 1, 2) and c.model.backbone.upsample_strides == (1, 1, 2)
    assert c.model.views == ("bev", "cyv") and c.model.interpolation == "bilinear"
    assert (c.loss.focal_alpha, c.loss.focal_gamma, c.loss.smooth_l1_sigma) == (0.25, 2.0, 3.0)
    assert (c.train.lr_start, c.train.lr_peak, c.train.lr_end, c.train.epochs) == (3e-4, 3e-3, 3e-6, 75)
    assert c.train.ema_decay == 0.999
    assert (c.decode.pre_nms_top_k, c.decode.max_boxes, c.decode.nms_iou_type) == (4096, 200, "3d")
    assert c.model.classes[0].size == (4.5, 2.0, 1.6) and c.model.classes[0].nms_iou == 0.7
    assert c.data.augment.rotation_max == pytest.approx(math.pi / 4) and c.data.augment.mirror_y_prob == 0.5


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_loads_and_round_trips(preset, tmp_path):
    config = load_config(preset)
    assert config.name == preset
    save_config(config, tmp_path / "config.yaml")
    assert config_from_dict(yaml.safe_load((tmp_path / "config.yaml").read_text())) == config


@pytest.mark.parametrize("preset", PRESETS)
def test_presets_hold_only_overrides_of_defaults(preset):
    """Every key a preset sets must exist (load would fail otherwise) and at least one
    must differ from the default: a preset is a list of overrides, not a copy."""
    data = yaml.safe_load((CONFIG_DIR / f"{preset}.yaml").read_text())
    defaults = config_to_dict(Config())
    resolved = config_to_dict(load_config(preset))

    def differs(section, base, path=""):
        # Recurse into config sections (dataclasses) only: a mapping-valued field such as
        # data.kitti.class_map is replaced whole by a preset, so it is compared whole.
        for key, value in section.items():
            field_value = getattr(base, key, None)
            if isinstance(value, dict) and dataclasses.is_dataclass(field_value) and "preset" not in value:
                yield from differs(value, field_value, f"{path}{key}.")
            else:
                yield f"{path}{key}"

    keys = list(differs(data, Config()))
    assert keys

    def lookup(d, dotted):
        for part in dotted.split("."):
            d = d[part]
        return d

    same = [k for k in keys if k != "name" and lookup(defaults, k) == lookup(resolved, k)]
    assert not same, f"{preset} repeats default values for {same}"


def test_overrides_change_only_the_named_keys():
    c = load_config(None, ["model.backbone.channels=[64, 64, 128]", "train.lr_peak=1e-3"])
    assert c.model.backbone.channels == (64, 64, 128)
    assert c.train.lr_peak == 1e-3  # PyYAML reads 1e-3 as a string; float fields accept it
    assert c.model.backbone.layers == Config().model.backbone.layers


def test_indexed_override_of_a_list_of_dataclasses():
    c = load_config(None, ["model.classes.0.nms_iou=0.5"])
    assert c.model.classes[0].nms_iou == 0.5 and c.model.classes[0].name == "vehicle"


def test_renaming_a_class_takes_that_class_defaults():
    c = load_config(None, ["model.classes.0.name=pedestrian"])
    assert c.model.classes[0].size == (0.6, 0.8, 1.8) and c.model.classes[0].nms_iou == 0.2


def test_synthetic_preset_key_starts_from_that_dataset_preset():
    c = load_config(None, ["data.synthetic={preset: waymo, val_frames: 7}"])
    assert c.data.synthetic.sensor.num_beams == 64 and c.data.synthetic.val_frames == 7


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.backbon.layers=[1, 1, 1]", "model.backbon: unknown key; did you mean 'backbone'?"),
        ("train.batch_size=1.5", "train.batch_size: expected an integer"),
        ("train.channels_last=1", "train.channels_last: expected true or false"),
        ("model.views=[bev, rv]", "model.views.1: must be one of"),
        ("model={views: [bev, xz], xz: {z_bins: 30}}", "the xz grid 30 x 512 must be divisible"),
        (
            "model.spherical.inclination_range_deg=[80, 190]",
            "model.spherical: inclination_range_deg must lie in [0, 180]",
        ),
        (
            "model.spherical.inclination_range_deg=[100, 80]",
            "model.spherical: inclination_range_deg must be (low, high)",
        ),
        (
            "model.backbone.upsample_kernel=2",
            "model.backbone: upsample_kernel must be 0 (the upsampling factor) or an odd",
        ),
        ("model.view_net.fuse_channels=-1", "model.view_net: fuse_channels must be >= 0"),
        ("model.view_net={strides: [1], second_stage_from_input: true}", "second_stage_from_input needs at least two"),
        ("model.bn_momentum=1.5", "model: bn_momentum must lie in [0, 1]"),
        ("model.init=xavier", "model.init: must be one of"),
        ("model.preset=wide", "model.preset: no model preset 'wide'; known model presets: micro, narrow"),
        ("model.backbone.strides=[1, 2]", "model.backbone: layers, channels, strides"),
        ("model.backbone.upsample_strides=[1, 1, 1]", "same output stride"),
        ("model.grid.shape=[130, 130]", "divisible"),
        ("model.grid.x_range=[5, -5]", "model.grid: x_range must be (low, high)"),
        ("model.classes.0.size=[4, -1, 1]", "model.classes.0: size[1] must be a positive number"),
        ("model.classes.3.nms_iou=0.5", "index 3 out of range"),
        ("train.ema_decay=1.0", "train: ema_decay must lie in [0, 1)"),
        ("train.compile_mode=fast", "train.compile_mode: must be one of"),
        ("train.compile_mode=reduce-overhead", "train: compile_mode 'reduce-overhead' applies to train.compile=true"),
        ("loss.focal_alpha=2", "loss: focal_alpha must lie in [0, 1]"),
        ("decode.max_boxes=null", "decode.max_boxes: must not be null"),
        ("data.synthetic.train_frames=-3", "data.synthetic"),
        ("data.synthetic={preset: mars}", "data.synthetic.preset"),
        ("train.steps", "expected KEY=VALUE"),
    ],
)
def test_bad_values_fail_at_load_with_the_key_path(override, message):
    with pytest.raises(ConfigError) as info:
        load_config(None, [override])
    assert message in str(info.value)


def test_unknown_key_in_a_yaml_preset_names_the_path(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("model:\n  head:\n    widht: 64\n")
    with pytest.raises(ConfigError, match=r"model\.head\.widht: unknown key; did you mean 'width'\?"):
        load_config(path)


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ConfigError, match="known presets: .*synthetic_tiny"):
        load_config("no_such_preset")


def test_missing_yaml_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Path(tmp_path / "missing.yaml"))


def test_overrides_are_validated_together():
    """Changing two interdependent keys one --set at a time must not fail in between."""
    c = load_config(None, ["model.backbone.strides=[1, 2, 2]", "model.backbone.upsample_strides=[1, 2, 4]"])
    assert c.model.output_stride == 1


def test_yaml_booleans_map_back_to_string_options():
    """YAML reads ``off`` as False; ``train.amp=off`` still means the option "off"."""
    from pillar_od.config import load_config

    assert load_config(None, ["train.amp=off"]).train.amp == "off"
    with pytest.raises(ConfigError, match="train.amp: must be one of"):
        load_config(None, ["train.amp=yes"])


MODEL_PRESETS = sorted(p.stem for p in MODEL_PRESET_DIR.glob("*.yaml"))


@pytest.mark.parametrize("preset", MODEL_PRESETS)
def test_model_presets_hold_only_model_overrides_of_defaults(preset):
    data = yaml.safe_load((MODEL_PRESET_DIR / f"{preset}.yaml").read_text())
    resolved = load_config(None, [f"model.preset={preset}"]).model
    assert data and resolved != ModelConfig()
    for key in data:
        default, got = getattr(ModelConfig(), key), getattr(resolved, key)
        assert got != default, f"models/{preset}.yaml repeats the default of {key}"


def test_model_preset_layers_on_the_current_model_and_saves_resolved(tmp_path):
    """--set model.preset=narrow on a preset keeps that preset's other model keys (its
    classes, grid, heading); later keys win over the model preset; the saved config is
    self-contained (no preset key)."""
    base = load_config("synthetic_tiny")
    c = load_config("waymo_vehicle", ["model.preset=narrow", "model.head.width=24"])
    assert c.model.classes[0].center_z == 0.9 and c.model.grid == Config().model.grid
    assert c.model.pointnet_channels == base.model.pointnet_channels == 32
    assert c.model.head.width == 24 and c.model.head.layers == 2
    assert c.model.cylindrical.z_range == Config().model.cylindrical.z_range
    save_config(c, tmp_path / "config.yaml")
    text = (tmp_path / "config.yaml").read_text()
    assert "preset: narrow" not in text
    assert config_from_dict(yaml.safe_load(text)) == c
