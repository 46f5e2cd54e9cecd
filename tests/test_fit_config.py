"""The fitter's settings (quadtk.fit.config): groups, files, earlier flat names, checks."""

import json
import tomllib
import warnings
from dataclasses import replace
from pathlib import Path

import pytest

from quadtk import ParamRanges
from quadtk.fit import FIT_RANGES, FitConfig, FitLossConfig, FitOptimConfig, FitPruneSplitConfig


def test_defaults_and_groups():
    cfg = FitConfig()
    assert cfg.ranges == FIT_RANGES == ParamRanges(scale_min=0.1, scale_max=12.0, eps_min=0.1, eps_max=2.0)
    assert cfg.optim == FitOptimConfig() and cfg.optim.iters == 200 and cfg.optim.lr.means == 0.05
    assert cfg.loss == FitLossConfig() and cfg.loss.kind == "fit" and cfg.loss.class_weights == "balanced"
    assert cfg.prune_split == FitPruneSplitConfig() and cfg.prune_split.every == 50
    # dicts are read into the groups; a ranges dict is completed from the fitter's ranges
    cfg = FitConfig(optim={"iters": 5, "lr": {"means": 0.01}}, ranges={"scale_max": 4.0})
    assert cfg.optim.iters == 5 and cfg.optim.lr.means == 0.01 and cfg.optim.lr.scales == 0.02
    assert cfg.ranges == replace(FIT_RANGES, scale_max=4.0) and cfg.ranges.scale_min == 0.1
    assert FitConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.updated({"optim.iters": 7, "ranges.scale_min": 0.2, "seed": 3}) == replace(
        cfg, optim=replace(cfg.optim, iters=7), ranges=replace(cfg.ranges, scale_min=0.2), seed=3)


def test_config_files(tmp_path):
    p = tmp_path / "fit.toml"
    p.write_text("[fit]\nprimitives = 64\nshape = 'gaussian'\n[fit.optim]\niters = 30\n[fit.optim.lr]\nmeans = 0.02\n"
                 "[fit.loss]\nkind = 'head'\n[fit.prune_split]\nevery = 10\n[fit.ranges]\nscale_max = 6.0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new layout warns about nothing
        cfg = FitConfig.from_file(p)
    assert cfg.primitives == 64 and cfg.shape == "gaussian" and cfg.optim.lr.means == 0.02
    assert cfg.optim.iters == 30 and cfg.loss.kind == "head" and cfg.prune_split.every == 10
    assert cfg.ranges.scale_max == 6.0 and cfg.ranges.scale_min == 0.1
    j = tmp_path / "fit.json"
    j.write_text(json.dumps(cfg.to_dict()))
    assert FitConfig.from_file(j) == cfg
    (tmp_path / "bad.json").write_text('{"primitive": 3}')
    with pytest.raises(ValueError, match="unknown fit setting"):
        FitConfig.from_file(tmp_path / "bad.json")
    (tmp_path / "bad2.json").write_text('{"optim": {"iter": 3, "lr": {"mean": 1}}}')
    with pytest.raises(ValueError, match=r"unknown fit setting\(s\): optim.iter, optim.lr.mean$"):
        FitConfig.from_file(tmp_path / "bad2.json")


def test_the_usage_guides_example_states_the_defaults():
    text = (Path(__file__).resolve().parents[1] / "docs" / "usage.md").read_text()
    example = text.split("```toml\n", 1)[1].split("```", 1)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert FitConfig.from_dict(tomllib.loads(example)["fit"]) == FitConfig()


def test_earlier_flat_names_are_read_with_a_warning_naming_the_new_key(tmp_path):
    p = tmp_path / "old.toml"
    p.write_text("[fit]\nprimitives = 64\niters = 30\nloss = 'head'\ndensify_every = 10\nscale_max = 6.0\n"
                 "sharpness = 2.0\n[fit.lr]\nmeans = 0.02\n")
    with pytest.warns(FutureWarning) as got:
        cfg = FitConfig.from_file(p)
    messages = sorted(str(w.message) for w in got)
    assert messages == sorted([
        "fit setting 'iters' is now 'optim.iters'", "fit setting 'loss' is now 'loss.kind'",
        "fit setting 'densify_every' is now 'prune_split.every'", "fit setting 'scale_max' is now 'ranges.scale_max'",
        "fit setting 'sharpness' is now 'loss.sharpness'", "fit setting 'lr' is now 'optim.lr'",
    ])
    assert cfg == FitConfig(primitives=64, optim={"iters": 30, "lr": {"means": 0.02}},
                            loss={"kind": "head", "sharpness": 2.0}, prune_split={"every": 10},
                            ranges={"scale_max": 6.0})
    with pytest.raises(ValueError, match="'iters' given twice"):
        FitConfig.from_dict({"iters": 3, "optim": {"iters": 4}})


@pytest.mark.parametrize("settings, message", [
    ({"shape": "blob"}, "shape must be one of"),
    ({"primitives": 0}, "primitives must be a whole number >= 1"),
    ({"optim": {"iters": -1}}, "iters must be >= 0"),
    ({"optim": {"adam_eps": 0.0}}, "adam_eps must be positive"),
    ({"loss": {"kind": "l2"}}, "loss must be one of"),
    ({"loss": {"class_weights": "heavy"}}, "class_weights must be one of"),
    ({"loss": {"sharpness": 0.5}}, "sharpness must be >= 1"),
    ({"prune_split": {"fraction": 0.6}}, r"prune_split.fraction must be in \[0, 0.5\)"),
    ({"ranges": {"scale_min": 20.0}}, "scale range"),
    ({"ranges": {"eps_max": 5.0}}, "eps range"),
    ({"eval_every": 0}, "eval_every must be at least 1"),
    ({"device": "tpu"}, "device must be cpu or cuda"),
])
def test_bad_settings_are_one_line_errors(settings, message):
    with pytest.raises(ValueError, match=message) as e:
        FitConfig.from_dict(settings)
    assert "\n" not in str(e.value)
