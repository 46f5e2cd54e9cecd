"""Teacher primitives: the matching, the set loss, the store and the fits behind it."""

import pytest
import torch

from quadtk.core.superquadrics import Superquadrics
from quadtk.train.teacher import TeacherError, TeacherStore, hungarian, match_cost, set_loss


def _set(n: int, seed: int = 0, requires_grad: bool = False) -> Superquadrics:
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(1, n, 3, generator=g) - 0.5) * 20
    scales = 0.3 + 2 * torch.rand(1, n, 3, generator=g)
    quats = torch.nn.functional.normalize(torch.randn(1, n, 4, generator=g), dim=-1)
    eps1, eps2 = 0.3 + torch.rand(1, n, generator=g), 0.3 + torch.rand(1, n, generator=g)
    opacity = 0.2 + 0.7 * torch.rand(1, n, generator=g)
    sem = torch.softmax(3 * torch.randn(1, n, 17, generator=g), -1)
    t = [means, scales, quats, eps1, eps2, opacity, sem]
    if requires_grad:
        t = [x.clone().requires_grad_(True) for x in t]
    return Superquadrics(*t)


def test_identical_sets_match_to_themselves_and_a_permuted_set_is_recovered():
    a = _set(40)
    i, j = hungarian(match_cost(a, a))
    assert torch.equal(i, j)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    b = a.map(lambda t: t[:, perm])
    i, j = hungarian(match_cost(a, b))
    assert torch.equal(perm[j], i)  # prediction i is matched to the teacher that is its copy


def test_unequal_sizes_leave_the_extra_predictions_unmatched():
    teacher = _set(10, seed=2)
    far = _set(5, seed=3).map(lambda t: t)
    far.means.add_(1000.0)  # five predictions far from every teacher
    pred = Superquadrics.cat([teacher, far])
    i, j = hungarian(match_cost(pred, teacher))
    assert sorted(i.tolist()) == list(range(10)) and torch.equal(i, j)
    res = set_loss(pred.map(lambda t: t.clone().requires_grad_(True)), teacher, unmatched=1.0)
    assert res["matched"] == 10 and res["unmatched"] == 5


def test_the_set_loss_is_zero_at_the_teacher_and_pulls_a_displaced_primitive_to_its_match():
    teacher = _set(12, seed=4)
    exact = teacher.map(lambda t: t.clone().requires_grad_(True))
    res = set_loss(exact, teacher)
    # at the teacher: only the class term's -log p of the teacher's own (soft) distribution is left
    nll = -teacher.semantics[0].max(-1).values.log().mean()
    assert float(res["loss"].detach()) == pytest.approx(float(nll), rel=1e-5)
    moved = teacher.map(lambda t: t.clone())
    moved.means[0, 3] += torch.tensor([0.8, -0.4, 0.3])
    moved = moved.map(lambda t: t.requires_grad_(True))
    set_loss(moved, teacher)["loss"].backward()
    g = moved.means.grad[0, 3]
    step = -g / g.norm()  # gradient descent moves the primitive along -g
    towards = (teacher.means[0, 3] - moved.means[0, 3]).detach()
    assert float(step @ towards / towards.norm()) > 0.9
    assert torch.isfinite(moved.means.grad).all() and float(moved.means.grad[0, :3].abs().sum()) == 0.0


def test_unmatched_predictions_are_pushed_to_low_opacity():
    teacher = _set(4, seed=5)
    pred = Superquadrics.cat([teacher, _set(3, seed=6)]).map(lambda t: t.clone().requires_grad_(True))
    set_loss(pred, teacher, unmatched=1.0)["loss"].backward()
    i, _ = hungarian(match_cost(pred.detach(), teacher))
    left = sorted(set(range(7)) - set(i.tolist()))
    assert len(left) == 3 and (pred.opacity.grad[0, left] > 0).all()


def test_the_store_reads_fits_and_names_missing_and_failed_frames(tmp_path):
    from quadtk.core.grid import GridSpec
    from quadtk.io.primitives import save_primitives

    with pytest.raises(TeacherError, match="no teacher folder"):
        TeacherStore(tmp_path / "none")
    sq = _set(6, seed=7)
    (tmp_path / "t" / "tok1").mkdir(parents=True)
    save_primitives(tmp_path / "t" / "tok1" / "primitives.safetensors", sq, GridSpec((-10.0, -10.0, -2.0), 0.5, (40, 40, 8)))
    (tmp_path / "t" / "tok3").mkdir()
    (tmp_path / "t" / "tok3" / "failed.txt").write_text("the grid has no occupied voxel\n")
    store = TeacherStore(tmp_path / "t")
    assert torch.allclose(store.get("tok1").means, sq.means)
    assert store.missing(["tok1", "tok2", "tok3"]) == ["tok2", "tok3"]
    with pytest.raises(TeacherError, match="tok2 \\(not fitted\\)"):
        store.get("tok2")
    with pytest.raises(TeacherError, match="its fit failed: the grid has no occupied voxel"):
        store.get("tok3")


def test_settings_round_trip_and_refuse_bad_values():
    from quadtk.train import TrainConfig
    from quadtk.train.config import ConfigError

    cfg = TrainConfig.from_dict({"teacher": {"weight": 0.5, "folder": "data/teachers", "unmatched": 2.0}})
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg and cfg.teacher.weight == 0.5
    for bad, match in [({"weight": -1.0}, "teacher.weight"), ({"weight": 1.0}, "needs teacher.folder"),
                       ({"unmatched": float("nan")}, "teacher.unmatched")]:
        with pytest.raises((ConfigError, ValueError), match=match):
            TrainConfig.from_dict({"teacher": bad})


def test_a_run_with_teachers_refuses_missing_fits_then_trains_logs_and_resumes_exactly(tmp_path, monkeypatch):
    """The teachers of a dataset are fitted once (a second call keeps them), a run whose frames
    lack one does not start, and a run with them logs the term and continues as if uninterrupted."""
    from quadtk.train import DataConfig, OptimConfig, TrainConfig, train
    from quadtk.train.checkpoint import RunError
    from quadtk.train.config import TeacherConfig
    from quadtk.train.teacher import fit_teachers, teacher_fit_config
    from tests.test_model_quadricformer import micro
    from tests.test_train import GRID, _records

    from quadtk.data import SynthConfig, generate_dataset

    root = tmp_path / "data"
    generate_dataset(root, SynthConfig(scenes=1, seed=0, split="train", resolution=(48, 84), grid=GRID))
    generate_dataset(root, SynthConfig(scenes=1, seed=1, split="val", resolution=(48, 84), grid=GRID))
    folder = tmp_path / "teachers"
    model = micro(grid=GRID.to_dict())
    cfg = TrainConfig(model=model, data=DataConfig(train=str(root)), optim=OptimConfig(warmup=1), steps=2, batch_size=1,
                      val_every=0, ckpt_every=0, log_every=1, device="cpu",
                      teacher=TeacherConfig(weight=1.0, folder=str(folder)))
    folder.mkdir()
    with pytest.raises(RunError, match="1 of 1 training frames have no teacher fit"):
        train(cfg, tmp_path / "refused", log=lambda m: None)
    from quadtk.train import open_dataset

    frames = open_dataset(root / "synth_infos_train.pkl", cfg.data, cfg.model.image_size)
    import quadtk.fit.run as fit_run

    def broken(*args, **kwargs):
        raise ValueError("the grid is broken")

    monkeypatch.setattr(fit_run, "fit_one", broken)
    failed = fit_teachers(frames, folder, teacher_fit_config(cfg.model, iters=3))
    (token,) = failed.failed
    assert failed.failed[token] == "the grid is broken" and not failed.done
    with pytest.raises(TeacherError, match="its fit failed: the grid is broken"):
        TeacherStore(folder).get(token)
    monkeypatch.undo()
    from typer.testing import CliRunner

    from quadtk_cli.main import app

    cfg.save(tmp_path / "train.json")
    res = CliRunner().invoke(app, ["teachers", "--config", str(tmp_path / "train.json"), "--iters", "3", "--quiet"])
    assert res.exit_code == 0 and "1 fitted, 0 already done, 0 failed" in res.output, res.output
    assert not (folder / token / "failed.txt").exists()  # the failure is cleared once the frame is fitted
    res = CliRunner().invoke(app, ["teachers", "--config", str(tmp_path / "train.json"), "--iters", "0"])
    assert res.exit_code == 2 and "--iters must be >= 1" in res.output
    again = fit_teachers(frames, folder, teacher_fit_config(cfg.model, iters=3))
    assert again.done == [] and len(again.skipped) == 1
    with pytest.raises(TeacherError, match="fitted with other settings"):
        fit_teachers(frames, folder, teacher_fit_config(cfg.model, iters=4))
    whole = train(cfg, tmp_path / "whole", log=lambda m: None)
    assert all("teacher" in r and r["teacher"] > 0 for r in _records(tmp_path / "whole") if "loss" in r)
    part = train(cfg, tmp_path / "split", until_step=1, log=lambda m: None)
    rest = train(cfg, tmp_path / "split", log=lambda m: None)
    assert part.losses + rest.losses == whole.losses
