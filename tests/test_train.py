"""quadtk train / eval / predict on a micro network and a tiny synthetic dataset (CPU)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from quadtk import GridSpec
from quadtk.train import DataConfig, OptimConfig, TrainConfig, train
from quadtk.train.checkpoint import load_checkpoint, save_checkpoint
from tests.test_model_quadricformer import micro

GRID = GridSpec((-12.0, -12.0, -5.0), 0.5, (48, 48, 16))
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def small_data(tmp_path_factory):
    """4 training and 2 validation frames on a 24 x 24 m grid, 48x84 images."""
    from quadtk.data import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("train_data")
    generate_dataset(root, SynthConfig(scenes=4, seed=0, split="train", resolution=(48, 84), grid=GRID))
    generate_dataset(root, SynthConfig(scenes=2, seed=1, split="val", resolution=(48, 84), grid=GRID))
    return root


def micro_run(root, **over) -> TrainConfig:
    d = dict(model=micro(grid=GRID.to_dict()), data=DataConfig(train=str(root)), optim=OptimConfig(warmup=2),
             steps=4, batch_size=2, val_every=2, ckpt_every=2, log_every=1, device="cpu")
    d.update(over)
    return TrainConfig(**d)


def _records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_a_few_steps_write_logs_checkpoints_and_summary(small_data, tmp_path):
    res = train(micro_run(small_data), tmp_path / "run", log=lambda m: None)
    assert res.step == 4 and len(res.losses) == 4 and all(map(lambda v: v == v, res.losses))
    run = tmp_path / "run"
    recs = _records(run)
    assert [r["step"] for r in recs if "loss" in r] == [1, 2, 3, 4]
    assert [r["step"] for r in recs if "val" in r] == [2, 4]
    for name in ("last.pt", "best.pt", "step-000004.pt", "step-000002.pt"):
        assert (run / "checkpoints" / name).is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["step"] == 4 and summary["ranks_in_sync"] and 0 <= summary["final"]["iou"] <= 1
    assert TrainConfig.from_file(run / "config.json") == micro_run(small_data)
    assert any(p.name.startswith("events") for p in (run / "tb").iterdir())


def test_resumed_run_repeats_the_uninterrupted_losses(small_data, tmp_path):
    cfg = micro_run(small_data, steps=5, ckpt_every=0, val_every=0, data=DataConfig(train=str(small_data), augment=True))
    whole = train(cfg, tmp_path / "whole", log=lambda m: None)
    first = train(cfg, tmp_path / "split", until_step=2, log=lambda m: None)
    torch.manual_seed(123)  # a different global RNG state: the checkpoint must restore it
    rest = train(cfg, tmp_path / "split", log=lambda m: None)
    assert first.losses + rest.losses == whole.losses
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["step"] for r in _records(tmp_path / "split") if "loss" in r] == [1, 2, 3, 4, 5]


def test_a_run_stored_with_earlier_setting_names_continues_exactly_and_evaluates(small_data, tmp_path):
    """A run folder and checkpoints whose settings hold the grid, ranges and position bound under
    ``head`` (earlier versions) are today's settings: the run continues as if uninterrupted, and
    such a checkpoint evaluates."""
    from quadtk.train import evaluate_checkpoint
    from tests.test_model_config import _earlier_layout

    cfg = micro_run(small_data, steps=3, ckpt_every=0, val_every=0)
    whole = train(cfg, tmp_path / "whole", log=lambda m: None)
    run = tmp_path / "split"
    first = train(cfg, run, until_step=2, log=lambda m: None)
    stored = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**stored, "model": _earlier_layout(stored["model"])}))
    for name in ("last.pt", "step-000002.pt"):
        ckpt = torch.load(run / "checkpoints" / name, weights_only=True)
        ckpt["config"]["model"] = _earlier_layout(ckpt["config"]["model"])
        torch.save(ckpt, run / "checkpoints" / name)
    moved = {"head.grid", "head.ranges", "head.position_bound", "head.loss"}
    with pytest.warns(FutureWarning) as warned:
        rest = train(cfg, run, log=lambda m: None)
    assert {str(w.message).split("'")[1] for w in warned} == moved
    assert first.losses + rest.losses == whole.losses
    with pytest.warns(FutureWarning) as warned:
        res = evaluate_checkpoint(run / "checkpoints" / "step-000002.pt", frames=1, log=lambda m: None)
    assert {str(w.message).split("'")[1] for w in warned} == moved
    assert res.step == 2 and res.result.frames == 1


def test_until_step_stops_inside_the_schedule_and_continues_it(small_data, tmp_path):
    cfg = micro_run(small_data, steps=5, ckpt_every=0, val_every=0)
    whole = train(cfg, tmp_path / "whole", log=lambda m: None)
    first = train(cfg, tmp_path / "part", until_step=3, log=lambda m: None)
    assert first.step == 3
    again = train(cfg, tmp_path / "part", until_step=3, log=lambda m: None)  # already there: no step
    assert again.step == 3 and again.losses == []
    rest = train(cfg, tmp_path / "part", log=lambda m: None)
    assert first.losses + rest.losses == whole.losses  # the learning rate followed the 5-step schedule


def test_sigkill_during_a_checkpoint_write_keeps_the_previous_one(tmp_path):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"step": 1, "epoch": 0, "position": 1, "config": TrainConfig().to_dict(), "model": {},
                           "optimizer": {}, "scheduler": {}, "rng": {}})
    code = (
        "import torch, sys\n"
        "from quadtk.train.checkpoint import save_checkpoint\n"
        "from quadtk.train import TrainConfig\n"
        "big = {f'w{i}': torch.randn(4_000_000) for i in range(40)}\n"
        f"save_checkpoint({str(path)!r}, {{'step': 2, 'epoch': 0, 'position': 2, 'config': TrainConfig().to_dict(),"
        " 'model': big, 'optimizer': {}, 'scheduler': {}, 'rng': {}})\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(ROOT))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(p.name.startswith(".last.") for p in tmp_path.iterdir()):
        time.sleep(0.01)
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert load_checkpoint(path)["step"] == 1  # the old checkpoint, whole


def test_sigterm_finishes_the_step_writes_a_checkpoint_and_the_run_continues(small_data, tmp_path):
    cfg = micro_run(small_data, steps=500, batch_size=1, val_every=0, ckpt_every=0)
    cfg.save(tmp_path / "train.json")
    run = tmp_path / "run"
    env = dict(os.environ, QUADTK_THREADS="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "quadtk_cli", "train", "--config", str(tmp_path / "train.json"), "--out", str(run), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (run / "metrics.jsonl").exists() and len(_records(run)) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 143, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("error: stopped by SIGTERM at step ")
    n = int(err.strip().splitlines()[-1].split("at step ")[1].split(";")[0])
    assert 2 <= n < 500
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == n
    assert [r["step"] for r in _records(run)] == list(range(1, n + 1))  # the step in progress was finished
    res = train(cfg, run, until_step=n + 2, log=lambda m: None)  # continues at step n + 1
    assert res.step == n + 2 and len(res.losses) == 2
    assert [r["step"] for r in _records(run)] == list(range(1, n + 3))


def test_two_process_torchrun_on_cpu_keeps_ranks_in_sync(small_data, tmp_path):
    # every parameter takes part in the graph, or DDP stops at step 2 waiting for its gradient (both
    # shapes: test_model_quadricformer.py::test_every_parameter_takes_part_in_the_graph)
    cfg = micro_run(small_data, model=micro("superquadric", grid=GRID.to_dict()), steps=2, batch_size=1,
                    val_every=0, ckpt_every=0)
    cfg.save(tmp_path / "train.json")
    env = dict(os.environ, QUADTK_THREADS="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29517",
           "-m", "quadtk_cli", "train", "--config", str(tmp_path / "train.json"), "--out", str(tmp_path / "run"), "--quiet"]
    res = subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["ranks_in_sync"] is True and summary["step"] == 2
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert ckpt["world_size"] == 2


def test_rank_setup_gives_each_rank_its_own_gpu(monkeypatch):
    from quadtk.train import distributed

    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # the narrowing, not the GPU, is tested
    env = {"WORLD_SIZE": "4", "LOCAL_RANK": "2", "RANK": "6"}
    assert distributed.select_device("cuda", env) == "cuda"
    assert env["CUDA_VISIBLE_DEVICES"] == "2"
    env = {"WORLD_SIZE": "2", "LOCAL_RANK": "1", "CUDA_VISIBLE_DEVICES": "5,7"}
    distributed.select_device("cuda", env)
    assert env["CUDA_VISIBLE_DEVICES"] == "7"
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    with pytest.raises(RuntimeError, match="before the rank set-up"):
        distributed.select_device("cuda", {"WORLD_SIZE": "2", "LOCAL_RANK": "0"})
    assert distributed.select_device("cpu", {"WORLD_SIZE": "2", "LOCAL_RANK": "1"}) == "cpu"


def test_eval_metrics_equal_the_confusion_matrix_by_hand(small_data):
    from quadtk.train import evaluate, open_dataset

    ds = open_dataset(small_data / "synth_infos_val.pkl", DataConfig(), (48, 96))
    gts = [torch.from_numpy(ds.ground_truth(i).labels.astype("int64")) for i in range(len(ds))]
    guess = torch.full(GRID.shape, 17, dtype=torch.long)
    guess[:, :, :4] = 11  # everything below 2 m above the bottom is road
    res = evaluate(lambda batch: guess[None], ds)
    tp = fp = fn = 0
    for gt in gts:
        occ_gt, occ_pred = (gt != 17) & (gt != 0), guess != 17
        keep = gt != 0
        tp += int((occ_gt & occ_pred & keep).sum())
        fp += int((~occ_gt & occ_pred & keep).sum())
        fn += int((occ_gt & ~occ_pred & keep).sum())
    assert res.metrics.iou == pytest.approx(tp / (tp + fp + fn))
    t11 = sum(int(((g == 11) & (guess == 11)).sum()) for g in gts)
    u11 = sum(int((((g == 11) | (guess == 11)) & (g != 0)).sum()) for g in gts)
    assert res.metrics.per_class["driveable_surface"] == pytest.approx(t11 / u11)
    present = [v for v in res.metrics.per_class.values() if v is not None]
    assert res.metrics.miou == pytest.approx(sum(present) / len(present))


def _cli(*args):
    from quadtk_cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


def _one_error_line(res):
    lines = [line for line in res.output.strip().splitlines() if line.strip()]
    return res.exit_code != 0 and lines and lines[-1].startswith("error:") and "Traceback" not in res.output


def test_cli_train_eval_predict_and_bad_inputs(small_data, tmp_path):
    cfg = micro_run(small_data, steps=2, val_every=0, ckpt_every=0)
    cfg.save(tmp_path / "train.toml")
    run = tmp_path / "run"
    res = _cli("train", "--config", tmp_path / "train.toml", "--out", run, "--quiet")
    assert res.exit_code == 0, res.output
    ckpt = run / "checkpoints" / "last.pt"
    res = _cli("eval", ckpt, "--quiet")
    assert res.exit_code == 0, res.output
    report = json.loads((run / "eval" / "val-step2.json").read_text())
    assert report["frames"] == 2 and report["latency_s"] > 0 and "per_class_iou" in report
    res = _cli("predict", ckpt, small_data / "synth_infos_val.pkl", "--frame", "0", "--out", tmp_path / "pred")
    assert res.exit_code == 0, res.output
    (folder,) = (tmp_path / "pred").iterdir()
    from quadtk.io import load_grid, load_primitives

    sq, grid, meta = load_primitives(folder / "primitives.safetensors")
    assert grid == GRID and meta["shape"] == "superquadric" and sq.num_primitives == 40
    assert load_grid(folder / "prediction.npy", grid=GRID).labels.shape == GRID.shape
    assert _cli("export", folder / "primitives.safetensors", "--out", tmp_path / "p.ply").exit_code == 0

    # bad inputs: one line, non-zero exit, nothing written
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(ckpt.read_bytes()[:1000])
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, foreign)
    early = tmp_path / "early"  # a run folder before its first validation: last.pt, no best.pt yet
    early.mkdir()
    (early / "last.pt").write_bytes(ckpt.read_bytes())
    for args, match in [
        (("eval", bad), "truncated or corrupt"),
        (("eval", foreign), "not a quadtk checkpoint"),
        (("eval", tmp_path / "none.pt"), "checkpoint not found"),
        (("eval", early / "best.pt"), "best.pt is written at the run's first validation"),
        (("train", "--config", tmp_path / "train.toml", "--out", run, "--resume", bad, "--quiet"), "truncated or corrupt"),
        (("train", "--config", tmp_path / "train.toml", "--out", run, "--lr", "1e-3", "--quiet"), "settings differ"),
        (("train", "--data", tmp_path / "missing.pkl", "--out", tmp_path / "run2", "--quiet"), "not found"),
    ]:
        res = _cli(*args)
        assert _one_error_line(res) and match in res.output, (args, res.output)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before
    assert not (tmp_path / "run2" / "checkpoints").exists()


def test_cli_until_step_and_time_limit_leave_with_a_checkpoint_and_errors_name_the_options(small_data, tmp_path):
    from quadtk.train import RunError, SettingsDiffer

    cfg = micro_run(small_data, steps=3, val_every=0, ckpt_every=0)
    cfg.save(tmp_path / "train.toml")
    run = tmp_path / "run"
    base = ("train", "--config", tmp_path / "train.toml", "--out", run, "--quiet")
    last = run / "checkpoints" / "last.pt"
    res = _cli(*base, "--time-limit", "1e-9")  # past the limit once the first step ends
    assert res.exit_code == 0 and "left at step 1 of 3" in res.output, res.output
    assert load_checkpoint(last)["step"] == 1
    res = _cli(*base, "--until-step", "2")
    assert res.exit_code == 0 and "left at step 2 of 3" in res.output and "without --until-step" in res.output
    assert load_checkpoint(last)["step"] == 2
    res = _cli(*base)
    assert res.exit_code == 0 and json.loads((run / "summary.json").read_text())["step"] == 3
    assert [r["step"] for r in _records(run) if "loss" in r] == [1, 2, 3]
    for args, match in [(("--until-step", "0"), "--until-step must be >= 1"),
                        (("--time-limit", "0"), "--time-limit must be > 0")]:
        res = _cli(*base, *args)
        assert res.exit_code == 2 and _one_error_line(res) and match in res.output, (args, res.output)

    # the library's messages name no options; the command adds the one that gets past the error
    with pytest.raises(SettingsDiffer) as differ:
        train(cfg.replace(seed=5), run, log=lambda m: None)
    assert "--" not in str(differ.value)
    res = _cli(*base, "--seed", "5")
    assert _one_error_line(res) and "use another --out folder to start a new run" in res.output
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(last.read_bytes()[:1000])
    with pytest.raises(RunError) as unusable:
        train(cfg, run, resume=bad, log=lambda m: None)
    assert "--" not in str(unusable.value) and unusable.value.older == run / "checkpoints" / "step-000003.pt"
    res = _cli(*base, "--resume", bad)
    assert _one_error_line(res) and f"resume from an older one with --resume {unusable.value.older}" in res.output


def test_a_checkpoint_whose_optimizer_does_not_fit_the_model_is_one_error(small_data, tmp_path):
    # e.g. a Gaussian run written while the anchors still had exponent parameters (one more in
    # the optimizer's first group; the model itself ignores a stored anchors.eps)
    from quadtk.train import RunError

    cfg = micro_run(small_data, model=micro("gaussian", grid=GRID.to_dict()), steps=2, val_every=0,
                    ckpt_every=0)
    train(cfg, tmp_path / "run", until_step=1, log=lambda m: None)
    path = tmp_path / "run" / "checkpoints" / "last.pt"
    ckpt = load_checkpoint(path)
    ckpt["model"]["anchors.eps"] = torch.zeros(40, 2)
    groups = ckpt["optimizer"]["param_groups"]
    groups[0]["params"].append(1 + max(i for g in groups for i in g["params"]))
    save_checkpoint(path, {k: v for k, v in ckpt.items() if k not in ("format", "version", "quadtk_version", "train_config")})
    with pytest.raises(RunError, match="last.pt: its optimizer state does not fit the model's parameters"):
        train(cfg, tmp_path / "run", log=lambda m: None)


def test_stored_settings_without_the_newer_options_read_with_them_off():
    """Run settings written before ``tiny`` took the ray head, placed anchors and residual refine
    lack those keys: read as stored settings they are off (what those runs trained with), while a
    user's settings file without them gets today's ``tiny``."""
    from quadtk.model import preset

    cfg = TrainConfig(model=preset("tiny-paper"))
    old = cfg.to_dict()
    del old["model"]["ray_head"], old["model"]["refine"]["residual"], old["model"]["anchors"]["placed"]
    assert TrainConfig.from_stored(old) == cfg
    mine = TrainConfig.from_dict(old).model
    assert mine.refine.residual and mine.ray_head.enabled and mine.anchors.placed == (6, 12)


def test_learning_rate_multipliers_make_their_own_groups_and_default_to_one():
    """``optim.lr_mult``: the anchors', refine layers' and heads' rates as factors of ``optim.lr``;
    all 1 is the paper's single rate in one group (the trunk apart), in the model's order."""
    from quadtk.model import QuadricFormer
    from quadtk.train.step import build_optimizer

    torch.manual_seed(0)
    model = QuadricFormer(micro(grid=GRID.to_dict(), ray_head={"enabled": True}, anchors={"num": 20, "placed": [2, 3]}))
    groups = model.parameter_groups()
    assert all(groups[k] for k in ("backbone", "anchors", "refine", "heads", "other"))
    assert sum(len(v) for v in groups.values()) == sum(1 for p in model.parameters() if p.requires_grad)
    trunk = {id(p) for p in model.backbone.parameters()}
    opt, _ = build_optimizer(model, micro_run(Path("."), model=model.cfg, optim=OptimConfig(lr=1e-3)))
    assert [len(g["params"]) for g in opt.param_groups] == [sum(len(groups[k]) for k in ("anchors", "refine", "heads", "other")),
                                                             len(groups["backbone"])]
    assert [id(p) for p in opt.param_groups[0]["params"]] == [id(p) for p in model.parameters()
                                                              if p.requires_grad and id(p) not in trunk]
    cfg = micro_run(Path("."), model=model.cfg, optim=OptimConfig(lr=1e-3, lr_mult={"anchors": 10.0, "heads": 3.0}))
    opt, _ = build_optimizer(model, cfg)
    got = [(g["initial_lr"], {id(p) for p in g["params"]}) for g in opt.param_groups]
    ids = lambda k: {id(p) for p in groups[k]}  # noqa: E731
    assert got[1:] == [(pytest.approx(1e-2), ids("anchors")), (pytest.approx(3e-3), ids("heads")),
                       (pytest.approx(1e-3 * model.cfg.backbone.lr_mult), ids("backbone"))]
    assert got[0] == (1e-3, ids("refine") | ids("other"))


def test_learning_rate_multipliers_round_trip_refuse_bad_values_and_resume_exactly(small_data, tmp_path):
    cfg = micro_run(small_data, steps=4, ckpt_every=0, val_every=0,
                    optim=OptimConfig(warmup=1, lr_mult={"anchors": 10.0, "refine": 3.0}))
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg and cfg.optim.lr_mult.anchors == 10.0
    with pytest.raises(ValueError, match="optim.lr_mult.heads must be a finite number > 0"):
        TrainConfig.from_dict({"optim": {"lr_mult": {"heads": 0}}})
    whole = train(cfg, tmp_path / "whole", log=lambda m: None)
    first = train(cfg, tmp_path / "split", until_step=2, log=lambda m: None)
    rest = train(cfg, tmp_path / "split", log=lambda m: None)
    assert first.losses + rest.losses == whole.losses
