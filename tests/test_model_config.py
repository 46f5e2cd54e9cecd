"""Model settings: presets, JSON/TOML round trips, overrides and clear errors."""

import warnings

import pytest

from quadtk import GridSpec
from quadtk.io.settings import ConfigError
from quadtk.model import PRESETS, ModelConfig, from_overrides, preset
from quadtk.train import TrainConfig
from tests.test_model_quadricformer import micro


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_presets_round_trip_through_files(name, suffix, tmp_path):
    cfg = preset(name)
    path = cfg.save(tmp_path / f"model{suffix}")
    assert ModelConfig.from_file(path) == cfg
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_paper_presets():
    for p in (1600, 6400, 12800):
        cfg = preset(f"nuscenes-{p}")
        assert cfg.anchors.num == p and cfg.image_size == (864, 1600) and cfg.backbone.depth == 101
        assert cfg.backbone.dcn_stages == (3, 4) and cfg.neck.channels == 128 and cfg.neck.levels == 4
        assert cfg.blocks == 4 and cfg.prune_split.extra_blocks == 2 and cfg.grid == GridSpec.surroundocc()
    assert preset("nuscenes-12800").ranges.scale_max == 2.5


def test_overrides_on_a_preset_and_a_file_with_a_preset_key(tmp_path):
    cfg = from_overrides({"preset": "tiny", "shape": "gaussian", "anchors": {"num": 32}})
    assert cfg.shape == "gaussian" and cfg.anchors.num == 32 and cfg.backbone.depth == 18
    f = tmp_path / "m.toml"
    f.write_text('[model]\npreset = "tiny"\ndim = 32\n[model.attention]\ngroups = 2\n')
    got = ModelConfig.from_file(f)
    assert got.dim == 32 and got.attention.groups == 2 and got.anchors.num == preset("tiny").anchors.num


@pytest.mark.parametrize("data,match", [
    ({"anchors": {"nmu": 3}}, "unknown setting anchors.nmu"),
    ({"shape": "cube"}, "shape must be one of"),
    ({"dim": 30, "attention": {"groups": 4}}, "divisible"),
    ({"preset": "huge"}, "unknown preset"),
    ({"grid": {"origin": [0, 0]}}, "^grid: "),
    ({"refine": {"position_bound": [1, 1]}}, "refine.position_bound must be 3 positive numbers"),
    ({"head": {"class_weights": "median"}}, "head.class_weights must be one of"),
    ({"head": {"empty_weight": 0}}, "head.empty_weight must be a positive number"),
    ({"head": {"empty_weight": float("nan")}}, "head.empty_weight must be a positive number"),
    ({"ray_head": {"offset_weight": -1}}, "ray_head.offset_weight must be >= 0"),
    ({"ray_head": {"render": -1}}, "ray_head.render must be >= 0"),
    ({"ray_head": {"render_step": 0}}, "ray_head.render_step must be positive"),
    ({"ray_head": {"enabled": True, "occupancy": -1}}, "ray_head.occupancy must be a finite number >= 0"),
    ({"ray_head": {"enabled": True, "occupancy": float("nan")}}, "ray_head.occupancy must be a finite number >= 0"),
])
def test_bad_settings_name_the_problem(data, match):
    with pytest.raises(ValueError, match=match):
        from_overrides(data)


def test_bad_file_is_one_clear_line(tmp_path):
    f = tmp_path / "m.json"
    f.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        ModelConfig.from_file(f)
    with pytest.raises(ConfigError, match="cannot read"):
        ModelConfig.from_file(tmp_path / "missing.toml")


def test_the_earlier_name_of_the_loss_kind_is_read_with_a_warning(tmp_path):
    """``head.loss`` (earlier versions) is ``head.loss_kind`` now: read from files, overrides and
    stored run settings with one warning each; both names at once are an error."""
    f = tmp_path / "old.toml"
    f.write_text('[model]\npreset = "tiny"\n[model.head]\nloss = "fit"\n')
    with pytest.warns(FutureWarning) as got:
        cfg = ModelConfig.from_file(f)
    assert [str(w.message) for w in got] == ["model setting 'head.loss' is now 'head.loss_kind'"]
    assert cfg.head.loss_kind == "fit" and cfg.anchors.num == preset("tiny").anchors.num
    old_run = preset("tiny").to_dict()
    old_run["head"]["loss"] = old_run["head"].pop("loss_kind")
    with pytest.warns(FutureWarning, match="head.loss"):
        assert ModelConfig.from_dict(old_run) == preset("tiny")
    with pytest.warns(FutureWarning, match="head.loss"):
        assert TrainConfig.from_dict({"model": {"head": {"loss": "fit"}}}).model.head.loss_kind == "fit"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert from_overrides({"preset": "tiny", "head": {"loss_kind": "fit"}}).head.loss_kind == "fit"
    with pytest.raises(ConfigError, match="'head.loss' given twice"):
        from_overrides({"head": {"loss": "fit", "loss_kind": "head"}})
    with pytest.raises(ValueError, match="head.loss_kind must be one of"):
        from_overrides({"head": {"loss_kind": "l2"}})


def _earlier_layout(d: dict) -> dict:
    """Model settings as earlier versions wrote them: the grid, the ranges and the position bound
    in ``head``, the loss kind as ``head.loss``."""
    d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    d["head"]["grid"], d["head"]["ranges"] = d.pop("grid"), d.pop("ranges")
    d["head"]["position_bound"] = d.pop("refine")["position_bound"]
    d["head"]["loss"] = d["head"].pop("loss_kind")
    return d


def test_the_grid_ranges_and_position_bound_of_earlier_versions_are_read_under_their_new_names(tmp_path):
    """``head.grid``, ``head.ranges`` and ``head.position_bound`` are ``grid``, ``ranges`` and
    ``refine.position_bound`` now: files, stored run settings and overrides of earlier versions
    read as the same settings, with one warning each; both names at once are an error."""
    cfg = preset("nuscenes-12800").replace(grid=GridSpec((-40.0, -40.0, -1.0), 0.4, (200, 200, 16)))
    old = _earlier_layout(cfg.to_dict())
    with pytest.warns(FutureWarning) as got:
        assert ModelConfig.from_dict(old) == cfg
    assert sorted(str(w.message) for w in got) == [
        "model setting 'head.grid' is now 'grid'", "model setting 'head.loss' is now 'head.loss_kind'",
        "model setting 'head.position_bound' is now 'refine.position_bound'",
        "model setting 'head.ranges' is now 'ranges'"]
    f = tmp_path / "occ3d.toml"
    f.write_text('[train.model]\npreset = "tiny"\n[train.model.head.grid]\norigin = [-40, -40, -1]\n'
                 'voxel_size = [0.4, 0.4, 0.4]\nshape = [200, 200, 16]\n[train.model.head]\nposition_bound = [2, 2, 0.5]\n')
    with pytest.warns(FutureWarning) as warned:
        got = TrainConfig.from_file(f).model
    assert sorted(str(w.message).split("'")[1] for w in warned) == ["head.grid", "head.position_bound"]
    assert got.grid == cfg.grid and got.refine.position_bound == (2, 2, 0.5) and got.ranges == preset("tiny").ranges
    with pytest.raises(ConfigError, match="'head.grid' given twice"):
        from_overrides({"grid": cfg.grid.to_dict(), "head": {"grid": cfg.grid.to_dict()}})


def test_removed_options_are_dropped_when_off_and_refused_when_on():
    old = micro().to_dict()
    old["head"] |= {"chamfer": 0.0, "chamfer_points": 2048}
    old["anchors"] |= {"placed_inset": 0.0, "placed_thickness": 0.0}
    assert ModelConfig.from_dict(old) == micro()  # a checkpoint's settings from before the removal
    for table, key, value in (("head", "chamfer", 1.0), ("anchors", "placed_thickness", 0.3), ("anchors", "init", "prior")):
        bad = micro().to_dict()
        bad[table] = {**bad[table], key: value}
        with pytest.raises(ValueError, match=rf"^model setting {table}.{key} = {value!r} was removed \("):
            ModelConfig.from_dict(bad)
