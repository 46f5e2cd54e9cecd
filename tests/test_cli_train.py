"""The settings of ``quadtk train`` and ``quadtk eval`` (cli/train.py, cli/eval.py): which layer wins
(defaults, preset, settings file, options), numeric options given as 0 or negative, and
``--print-config``. Nothing here trains: the settings are read back through ``--print-config``."""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
import typing

import pytest
from typer.testing import CliRunner

from quadtk import GridSpec
from quadtk.model import preset
from quadtk.train import DataConfig, TrainConfig
from tests.test_model_quadricformer import micro


def _quadtk(*args):
    from quadtk_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def _one_error_line(res) -> str:
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    return lines[0]


def _printed(*args) -> dict:
    """The settings ``quadtk train ... --print-config`` prints (it must exit 0)."""
    res = _quadtk("train", *args, "--print-config")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


# ---------------------------------------------------------------------------------------
# which layer wins
# ---------------------------------------------------------------------------------------

#: What each layer sets: the preset (--preset), the settings file, the options on the command line.
LAYERS = {
    "preset": (["--preset", "nuscenes-1600"], {"model.anchors.num": 1600, "model.backbone.depth": 101,
                                                "model.image_size": [864, 1600]}),
    "file": (None, {"model.anchors.num": 300, "steps": 7, "optim.lr": 1e-3, "val_every": 3, "data.workers": 2}),
    "options": (["-p", "50", "--steps", "9", "--workers", "0"], {"model.anchors.num": 50, "steps": 9,
                                                                 "data.workers": 0}),
}
FILE = '[train]\nsteps = 7\nval_every = 3\n[train.model.anchors]\nnum = 300\n[train.optim]\nlr = 1e-3\n' \
       '[train.data]\nworkers = 2\n'


@pytest.mark.parametrize("layers", [c for n in range(4) for c in itertools.combinations(LAYERS, n)],
                         ids=lambda c: "+".join(c) or "defaults")
def test_each_setting_comes_from_the_highest_layer_that_sets_it(layers, tmp_path):
    """Every combination of preset, file and options: options over the file, the file over the
    preset, the preset over the defaults — key by key, so a layer changes only what it names."""
    (tmp_path / "my.toml").write_text(FILE)
    args = []
    for name in layers:
        args += LAYERS[name][0] or ["--config", tmp_path / "my.toml"]
    got = _printed(*args)
    base = preset("nuscenes-1600" if "preset" in layers else "tiny")
    expected = TrainConfig(model=base).to_dict()
    for name in ("preset", "file", "options"):  # lowest first, each over the one before
        if name in layers:
            for path, value in LAYERS[name][1].items():
                *parents, key = path.split(".")
                table = expected
                for part in parents:
                    table = table[part]
                table[key] = value
    assert got == expected
    # what the defaults and the preset do not decide stays the preset's (the file's model table
    # does not bring the defaults of every other model setting with it)
    assert got["model"]["neck"] == base.to_dict()["neck"]


def test_a_preset_named_in_the_file_is_overridden_by_the_command_line(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text('[train.model]\npreset = "nuscenes-6400"\nblocks = 3\n')
    got = _printed("--config", f)
    assert got["model"]["anchors"]["num"] == 6400 and got["model"]["blocks"] == 3
    got = _printed("--config", f, "--preset", "nuscenes-1600")
    assert got["model"] == preset("nuscenes-1600").replace(blocks=3).to_dict()


def test_the_run_folder_is_named_after_the_preset_that_applies(tmp_path, monkeypatch):
    from quadtk_cli.train import build_config

    f = tmp_path / "my.toml"
    f.write_text('[train.model]\npreset = "nuscenes-6400"\n')
    assert build_config(f)[1] == "nuscenes-6400"
    assert build_config(f, preset="nuscenes-1600")[1] == "nuscenes-1600"
    assert build_config(None)[1] == "tiny"
    monkeypatch.chdir(tmp_path)  # the default run folder is relative: out/train/<preset>
    res = _quadtk("train", "--config", f, "--data", tmp_path / "missing.pkl")
    assert res.exit_code == 1 and "not found" in _one_error_line(res)
    assert "run out/train/nuscenes-6400; settings:" in " ".join(res.stdout.split())


def test_a_file_without_a_preset_overrides_the_tiny_preset_only_where_it_says():
    """The settings' own reading: a ``model`` table without a preset changes the default preset
    (tiny), not the full-size ModelConfig defaults."""
    cfg = TrainConfig.from_dict({"model": {"anchors": {"num": 32}}})
    tiny = preset("tiny")
    assert cfg.model == tiny.replace(anchors=dataclasses.replace(tiny.anchors, num=32))
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()
    nus = TrainConfig(model=preset("nuscenes-1600"))
    assert TrainConfig.from_dict(nus.to_dict()) == nus  # a saved run's settings read back unchanged


def test_help_says_which_wins_and_states_the_defaults():
    from quadtk_cli.train import HELP, train_command

    assert "options given here win over the --config file, the file over the model preset" in HELP
    cfg = TrainConfig()
    hints = typing.get_type_hints(train_command, include_extras=True)
    helps = {name: a.__metadata__[0].help for name, a in hints.items() if hasattr(a, "__metadata__")}
    assert "wins over the file's" in helps["preset"] and "under the options given here" in helps["config"]
    defaults = {"steps": cfg.steps, "batch_size": cfg.batch_size, "accumulate": cfg.optim.accumulate,
                "lr": cfg.optim.lr, "workers": cfg.data.workers, "seed": cfg.seed, "val_every": cfg.val_every,
                "ckpt_every": cfg.ckpt_every}
    for name, value in defaults.items():
        m = re.search(r"default ([0-9.e-]+)", helps[name])
        assert m and float(m.group(1)) == float(value), (name, helps[name])
    for name in ("val_every", "ckpt_every", "threads"):
        assert "0 = " in helps[name], helps[name]


# ---------------------------------------------------------------------------------------
# numeric options: 0 is a value, bad values are one line with exit code 2
# ---------------------------------------------------------------------------------------


def test_zero_given_on_the_command_line_wins_over_the_file(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text("[train]\nseed = 5\nval_every = 3\nckpt_every = 4\n[train.data]\nworkers = 2\n")
    got = _printed("--config", f, "--seed", "0", "--val-every", "0", "--ckpt-every", "0", "--workers", "0")
    assert (got["seed"], got["val_every"], got["ckpt_every"], got["data"]["workers"]) == (0, 0, 0, 0)


def test_zero_primitives_means_the_anchor_files_count_and_is_refused_otherwise(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text('[train.model.anchors]\ninit = "file"\nfile = "fit/primitives.safetensors"\nnum = 200\n')
    assert _printed("--config", f, "-p", "0")["model"]["anchors"]["num"] == 0
    res = _quadtk("train", "-p", "0", "--print-config")
    assert res.exit_code == 2 and "anchors.num must be >= 1, got 0" in _one_error_line(res)


@pytest.mark.parametrize("args,needle", [
    (["--primitives", "-3"], "anchors.num must be >= 1"),
    (["--steps", "0"], "steps must be >= 1"),
    (["--steps", "-1"], "steps must be >= 1"),
    (["--batch-size", "0"], "batch_size must be >= 1"),
    (["--accumulate", "0"], "optim.accumulate must be >= 1"),
    (["--lr", "0"], "lr > 0"),
    (["--lr", "-1e-3"], "lr > 0"),
    (["--workers", "-1"], "data.workers"),
    (["--seed", "-1"], "seed must be >= 0"),
    (["--val-every", "-1"], "val_every"),
    (["--ckpt-every", "-2"], "ckpt_every"),
    (["--threads", "-1"], "threads must be >= 0"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--device", "gpu"], "device must be one of"),
])
def test_bad_numbers_are_one_line_and_exit_2_before_any_work(args, needle, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = _quadtk("train", *args, "--out", tmp_path / "run", "--quiet")
    assert res.exit_code == 2 and needle in _one_error_line(res), res.output
    assert sorted(tmp_path.iterdir()) == []  # no run folder, no synthetic data


# ---------------------------------------------------------------------------------------
# --print-config
# ---------------------------------------------------------------------------------------


def test_print_config_does_no_work_and_reads_back_as_a_settings_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = _quadtk("train", "--preset", "nuscenes-1600", "--shape", "gaussian", "--lr", "2e-4", "--print-config")
    assert res.exit_code == 0 and res.stderr == "", res.output
    printed = json.loads(res.stdout)  # the whole of stdout is the JSON
    cfg = TrainConfig.from_dict(printed)
    assert cfg.model == preset("nuscenes-1600").replace(shape="gaussian") and cfg.optim.lr == 2e-4
    assert sorted(tmp_path.iterdir()) == []  # no out/, no data/synth
    (tmp_path / "printed.json").write_text(res.stdout)
    assert _printed("--config", tmp_path / "printed.json") == printed


# ---------------------------------------------------------------------------------------
# quadtk eval: the checkpoint's run settings, the options over them
# ---------------------------------------------------------------------------------------

GRID = GridSpec((-12.0, -12.0, -5.0), 0.5, (48, 48, 16))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A checkpoint of an untrained micro network whose run reads 3 training and 2 validation
    frames and validates on the first one only (``data.val_frames = 1``)."""
    import torch

    from quadtk.data import SynthConfig, generate_dataset
    from quadtk.model import QuadricFormer
    from quadtk.train.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("eval_data")
    generate_dataset(root, SynthConfig(scenes=3, seed=0, split="train", resolution=(48, 84), grid=GRID))
    generate_dataset(root, SynthConfig(scenes=2, seed=1, split="val", resolution=(48, 84), grid=GRID))
    cfg = TrainConfig(model=micro(grid=GRID.to_dict()), data=DataConfig(train=str(root), val_frames=1),
                      device="cpu")
    torch.manual_seed(0)
    model = QuadricFormer(cfg.model, pretrained=False)
    path = save_checkpoint(root / "run" / "checkpoints" / "last.pt", {
        "step": 3, "config": cfg.to_dict(), "model": model.state_dict(), "optimizer": {}, "scheduler": {},
        "rng": {}, "epoch": 0, "position": 0})
    return path, root


@pytest.mark.parametrize("args,split,frames", [
    ([], "val", 2),                                  # the run's validation split, every frame
    (["--split", "train"], "train", 3),              # the run's other split
    (["--frames", "1"], "val", 1),                   # an option over the default
    (["--data", "{root}/synth_infos_val.pkl", "--split", "train"], "val", 2),  # --data over --split
    (["--split", "train", "--frames", "2"], "train", 2),
])
def test_eval_options_win_over_the_runs_settings(checkpoint, args, split, frames, tmp_path):
    path, root = checkpoint
    out = tmp_path / "report.json"
    res = _quadtk("eval", path, *[a.format(root=root) for a in args], "--out", out, "--device", "cpu", "--quiet")
    assert res.exit_code == 0, res.output
    report = json.loads(out.read_text())
    assert report["data"] == str(root / f"synth_infos_{split}.pkl") and report["frames"] == frames
    assert report["device"] == "cpu" and report["step"] == 3


@pytest.mark.parametrize("args,needle", [
    (["--frames", "-1"], "--frames must be >= 0"),
    (["--split", "test"], "--split must be one of val, train, shift"),
    (["--threads", "-1"], "threads must be >= 0"),
    (["--device", "gpu"], "device must be"),
])
def test_eval_bad_options_are_one_line_and_exit_2(checkpoint, args, needle, tmp_path):
    path, _ = checkpoint
    res = _quadtk("eval", path, *args, "--out", tmp_path / "r.json", "--quiet")
    assert res.exit_code == 2 and needle in _one_error_line(res)
    assert not (tmp_path / "r.json").exists()


def test_eval_controls_score_mean_colour_and_other_frames_images(checkpoint, tmp_path):
    path, _ = checkpoint
    out = tmp_path / "report.json"
    res = _quadtk("eval", path, "--controls", "--no-visible", "--out", out, "--device", "cpu", "--quiet")
    assert res.exit_code == 0, res.output
    report = json.loads(out.read_text())
    for key in ("mean_colour_images", "other_frame_images"):
        assert 0 <= report[key]["iou"] <= 1 and 0 <= report[key]["miou"] <= 1 and len(report[key]["per_class_iou"]) == 16
    assert "with the next frame's images: IoU" in res.output


def test_eval_of_the_shift_split_needs_a_synthetic_run(checkpoint, tmp_path):
    path, _ = checkpoint  # this run names its training data
    res = _quadtk("eval", path, "--split", "shift", "--out", tmp_path / "r.json", "--quiet")
    assert res.exit_code == 1 and "layout-shift split is synthetic" in _one_error_line(res)
    assert not (tmp_path / "r.json").exists()


def test_eval_help_says_which_wins():
    from quadtk_cli.eval import HELP

    assert "the options given here win over them" in " ".join(HELP.split())


@pytest.mark.parametrize("table, key, value", [
    ("head", "chamfer", 1.0), ("anchors", "placed_inset", 0.5), ("anchors", "placed_thickness", 0.25),
    ("anchors", "init", "prior"),
])
def test_a_removed_option_in_a_settings_file_is_one_line(table, key, value, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "old.toml"
    f.write_text(f"[train.model.{table}]\n{key} = {value!r}\n".replace("'", '"'))
    res = _quadtk("train", "--config", f, "--out", tmp_path / "run", "--quiet")
    assert res.exit_code != 0
    line = _one_error_line(res)
    assert f"{table}.{key} = {value!r}" in line and "was removed" in line and "docs/experiments.md" in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.toml"]


def test_a_removed_option_left_off_reads_as_before(tmp_path):
    """Settings files and checkpoints written before the removal name the options at their off values."""
    f = tmp_path / "old.toml"
    f.write_text("[train.model.head]\nchamfer = 0.0\nchamfer_points = 4096\n"
                 "[train.model.anchors]\nplaced_inset = 0.0\nplaced_thickness = 0.0\n")
    assert _printed("--config", f)["model"] == _printed()["model"]
