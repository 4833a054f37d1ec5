"""Configuration: YAML with inherit_from, overrides, validation with suggestions, save/load round trip."""
import dataclasses

import pytest

from plgslam.config import (REMOVED, ConfigError, SLAMConfig, load_config, merge, parse_overrides, preset_names,
                            save_config, to_dict)


def test_defaults_are_frozen_dataclasses():
    cfg = load_config()
    assert cfg == SLAMConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3


def test_yaml_inherit_from_overrides_parent(tmp_path):
    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "base.yaml").write_text(
        "tracking:\n  iters: 7\n  pixels: 300\nmapping:\n  every: 2\nseed: 5\n")
    (tmp_path / "child.yaml").write_text(
        "inherit_from: base/base.yaml\ntracking:\n  iters: 9\nfield:\n  geo_voxels: [0.3, 0.1]\n")
    cfg = load_config(tmp_path / "child.yaml")
    assert cfg.tracking.iters == 9            # child wins
    assert cfg.tracking.pixels == 300         # sibling key of the parent kept (deep merge)
    assert cfg.mapping.every == 2 and cfg.seed == 5
    assert cfg.field.geo_voxels == (0.3, 0.1) and isinstance(cfg.field.geo_voxels, tuple)
    assert cfg.mapping.iters == SLAMConfig().mapping.iters   # untouched default


def test_yaml_then_overrides_take_precedence(tmp_path):
    (tmp_path / "c.yaml").write_text("tracking:\n  iters: 9\n")
    cfg = load_config(tmp_path / "c.yaml", ["tracking.iters=3"])
    assert cfg.tracking.iters == 3


def test_inherit_cycle_is_an_error(tmp_path):
    (tmp_path / "a.yaml").write_text("inherit_from: b.yaml\nseed: 1\n")
    (tmp_path / "b.yaml").write_text("inherit_from: a.yaml\nseed: 2\n")
    with pytest.raises(ConfigError, match="inherits from itself"):
        load_config(tmp_path / "a.yaml")


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("tracking: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping at the top level"):
        load_config(tmp_path / "list.yaml")


def test_presets_load_by_name_and_a_file_of_that_name_wins(tmp_path, monkeypatch):
    assert {"accurate", "real_depth"} <= set(preset_names())
    assert load_config("accurate").mapping.every == 1 and load_config("accurate").mapping.keyframe_every == 2
    real = load_config("real_depth", ["seed=3"])
    assert real.tracking.iters == 40 and not real.tracking.use_sdf_losses and real.seed == 3
    monkeypatch.chdir(tmp_path)
    (tmp_path / "accurate").write_text("seed: 7\n")           # a file in the working directory comes first
    assert load_config("accurate").seed == 7 and load_config("accurate").mapping.every == SLAMConfig().mapping.every
    with pytest.raises(ConfigError, match=r"config file acurate does not exist \(or name a preset: accurate, "):
        load_config("acurate")


@pytest.mark.parametrize("override, suggestion", [
    ("tracking.iter=5", "tracking.iter' (did you mean 'iters'"),
    ("maping.iters=5", "did you mean 'mapping'"),
    ("submaps.hysterisis=0.1", "did you mean 'hysteresis'"),
])
def test_unknown_key_suggests_closest(override, suggestion):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert "unknown config key" in str(e.value) and suggestion in str(e.value)


@pytest.mark.parametrize("key", sorted(REMOVED))
def test_a_removed_key_says_it_was_removed(key):
    with pytest.raises(ConfigError, match=rf"unknown config key '{key}': that option was removed"):
        load_config(None, [f"{key}=1"])


def test_unknown_key_in_yaml(tmp_path):
    (tmp_path / "c.yaml").write_text("render:\n  n_stratifed: 8\n")
    with pytest.raises(ConfigError, match=r"render\.n_stratifed.*did you mean 'n_stratified'"):
        load_config(tmp_path / "c.yaml")


@pytest.mark.parametrize("override, msg", [
    ("tracking.iters=2.5", "must be an integer"),
    ("tracking.iters=abc", "must be a number"),
    ("tracking.iters=true", "must be a number"),          # bool is not an int here
    ("submaps.enabled=1", "must be true or false"),
    ("submaps.enabled=yess", "must be true or false"),
    ("field.geo_voxels=0.2", "must be a list"),
    ("backend=3", "must be a string"),
    ("tracking=5", "must be a mapping"),
    ("tracking.iters=", "must be a number"),               # empty value -> None
    ("tracking.odometry_noise_floor=[0.001,0]", "must be two numbers > 0"),
])
def test_wrong_types_rejected(override, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config(None, [override])


def test_numbers_are_coerced_to_the_field_type():
    cfg = load_config(None, ["tracking.lr_rot=1", "tracking.iters=4.0"])
    assert cfg.tracking.lr_rot == 1.0 and isinstance(cfg.tracking.lr_rot, float)
    assert cfg.tracking.iters == 4 and isinstance(cfg.tracking.iters, int)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


def test_parse_overrides_nested_and_yaml_values():
    out = parse_overrides(["mapping.iters=20", "backend=torch", "field.geo_voxels=[0.3, 0.1]",
                           "submaps.enabled=false", " tracking.lr_rot = 0.5", "mapping.every=3"])
    assert out == {"mapping": {"iters": 20, "every": 3}, "backend": "torch",
                   "field": {"geo_voxels": [0.3, 0.1]}, "submaps": {"enabled": False},
                   "tracking": {"lr_rot": 0.5}}
    assert parse_overrides([]) == {} and parse_overrides(None) == {}


def test_parse_overrides_value_may_contain_equals():
    assert parse_overrides(["backend=a=b"]) == {"backend": "a=b"}


def test_parse_overrides_needs_equals():
    with pytest.raises(ConfigError, match="key=value"):
        parse_overrides(["mapping.iters"])


def test_parse_overrides_conflicting_keys_is_a_config_error():
    with pytest.raises(ConfigError):
        parse_overrides(["mapping=3", "mapping.iters=5"])


def test_exponent_notation_override_is_a_number():
    assert load_config(None, ["mapping.lr_pose=1e-3"]).mapping.lr_pose == pytest.approx(1e-3)


def test_overrides_as_dict_and_base():
    base = load_config(None, ["seed=7"])
    cfg = load_config(None, {"tracking": {"iters": 2}}, base=base)
    assert cfg.seed == 7 and cfg.tracking.iters == 2
    assert base.tracking.iters == SLAMConfig().tracking.iters      # base not mutated


def test_merge_validates_nested():
    with pytest.raises(ConfigError, match=r"mesh\.voxl"):
        merge(SLAMConfig(), {"mesh": {"voxl": 0.1}})


def test_save_load_round_trip(tmp_path):
    cfg = load_config(None, ["tracking.iters=3", "mapping.lr_pose=0.0005", "field.geo_voxels=[0.3, 0.15]",
                             "submaps.enabled=false", "backend=torch", "device=cpu", "seed=11",
                             "global_ba.reprojection=0.0"])
    p = tmp_path / "cfg.yaml"
    save_config(cfg, p)
    back = load_config(p)
    assert back == cfg
    assert to_dict(back) == to_dict(cfg)
    assert back != SLAMConfig()


def test_to_dict_is_plain():
    d = to_dict(SLAMConfig())
    assert isinstance(d["field"], dict) and isinstance(d["field"]["geo_voxels"], list)
    assert set(d) == {f.name for f in dataclasses.fields(SLAMConfig)}


def test_unseen_weight_out_of_range_is_refused():
    with pytest.raises(ConfigError, match="submaps.unseen_weight must be in"):
        load_config(None, ["submaps.unseen_weight=0"])


@pytest.mark.parametrize("setting, message", [
    ("mapping.every=0", "mapping.every must be > 0"),                 # a ZeroDivisionError mid-run before
    ("mapping.keyframe_every=-2", "mapping.keyframe_every must be > 0"),
    ("mesh.voxel=0", "mesh.voxel must be > 0"),                       # failed after all the tracking before
    ("field.geo_voxels=[0.24, 0]", "field.geo_voxels must be > 0"),
    ("submaps.size=inf", "submaps.size must be > 0 and finite"),
    ("render.near=-0.1", "render.near must be >= 0"),
    ("loss.depth=nan", "loss.depth must be >= 0 and finite"),
    ("global_ba.every_keyframes=0", "global_ba.every_keyframes must be > 0"),
    ("tracking.min_valid_fraction=1.5", "tracking.min_valid_fraction must be in [0, 1]"),
    ("mapping_queue=0", "mapping_queue must be >= 1"),
])
def test_numbers_out_of_range_are_refused_when_the_config_is_made(setting, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")) as e:
        load_config(None, [setting])
    assert "\n" not in str(e.value)


def test_numbers_at_the_edge_of_their_range_are_accepted():
    cfg = load_config(None, ["render.near=0", "loss.smooth=0", "seed=-3", "tracking.min_valid_fraction=1",
                             "global_ba.final_rounds=0"])
    assert cfg.render.near == 0 and cfg.seed == -3
