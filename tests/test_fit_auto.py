"""``primitives = "auto"`` (quadtk/fit/auto.py): the smallest P that reaches the targets."""

import json

import pytest
import torch
from typer.testing import CliRunner

from quadtk import Superquadrics, superquadric_mixture
from quadtk.fit import FitConfig, fit
from quadtk.fit.auto import grow, prune_to

from .known_scene import GRID, grid_file, known_scene

AUTO = {"start": 2, "iou": 0.95, "miou": 0.95, "stage_iters": 60}


def _one_box():
    box = Superquadrics.create([[0.0, 0.0, 0.0]], [[1.5, 1.0, 0.75]], eps1=[0.2], eps2=[0.2], semantics=[4],
                               dtype=torch.float64)
    return superquadric_mixture(box, GRID, threshold=0.0).labels()[0].to(torch.uint8)


def test_auto_reaches_the_targets_and_picks_fewer_primitives_for_a_simpler_scene():
    _, labels = known_scene()  # five superquadrics of four classes
    cfg = FitConfig(primitives="auto", optim={"iters": 100}, auto=AUTO)
    scene = fit(labels, GRID, cfg)
    box = fit(_one_box(), GRID, cfg)
    for r in (scene, box):
        assert r.auto["reached"] and r.metrics.iou >= 0.95 and r.metrics.miou >= 0.95
        assert r.auto["primitives"] == r.superquadrics.num_primitives
        chosen = [s for s in r.auto["stages"] if s["primitives"] == r.auto["primitives"] and s["reached"]]
        assert chosen, "the chosen P must be a stage that reached the targets"
        # no stage below the chosen P reached them
        assert not any(s["reached"] and s["primitives"] < r.auto["primitives"] for s in r.auto["stages"])
        # only the first stage starts from the initialisation: the others grow or prune a fit
        assert [s["from"] == "init" for s in r.auto["stages"]] == [True] + [False] * (len(r.auto["stages"]) - 1)
    assert box.auto["primitives"] < scene.auto["primitives"]
    assert scene.auto["primitives"] >= 4, "five primitives of four classes need more than a few"
    assert any(s["from"].startswith("grown") for s in scene.auto["stages"])
    assert scene.iterations == sum(s["iterations"] for s in scene.auto["stages"])


def test_auto_stops_at_max_primitives_and_says_it_missed():
    _, labels = known_scene()
    cfg = FitConfig(primitives="auto", optim={"iters": 20},
                    auto={"start": 1, "max_primitives": 2, "iou": 1.0, "miou": 1.0, "stage_iters": 10})
    r = fit(labels, GRID, cfg)
    assert not r.auto["reached"] and r.superquadrics.num_primitives == 2
    assert [s["primitives"] for s in r.auto["stages"]] == [1, 2]


def test_grow_keeps_the_fit_and_adds_splits_and_seeds():
    _, labels = known_scene()
    cfg = FitConfig(primitives=3, optim={"iters": 30})
    r = fit(labels, GRID, cfg)
    target = torch.as_tensor(labels).long()
    grown = grow(r.superquadrics, 8, target, GRID, cfg, None, seed=0)
    assert grown.num_primitives == 8
    kept = torch.isclose(grown.means[0, :3], r.superquadrics.means[0]).all(-1)
    assert kept.any(), "primitives that are not split keep their fitted values"
    smaller = prune_to(grown, 5, target, GRID, cfg, None)
    assert smaller.num_primitives == 5
    # pruning keeps primitives of the grown set, in their order
    rows = [int(torch.nonzero((grown.means[0] == m).all(-1))[0]) for m in smaller.means[0]]
    assert rows == sorted(rows)


@pytest.mark.parametrize("value, ok", [("auto", True), ("12", True), (12, True), ("many", False), (0, False),
                                       (True, False)])
def test_primitives_setting(value, ok):
    if ok:
        assert FitConfig(primitives=value).primitives in ("auto", 12)
    else:
        with pytest.raises(ValueError, match="primitives"):
            FitConfig(primitives=value)


def test_bad_auto_settings_are_clear_errors():
    for bad in ({"growth": 1.0}, {"iou": 1.5}, {"start": 0}, {"start": 64, "max_primitives": 32}):
        with pytest.raises(ValueError, match="auto"):
            FitConfig(primitives="auto", auto=bad)
    with pytest.raises(ValueError, match="unknown fit setting.*auto.speed"):
        FitConfig.from_dict({"auto": {"speed": 2}})


def test_cli_fit_primitives_auto_writes_the_choice_and_its_curve(tmp_path):
    from quadtk_cli.main import app

    src = grid_file(tmp_path / "box.npz", _one_box())
    cfg = tmp_path / "fit.toml"
    cfg.write_text("[fit.auto]\nstart = 2\niou = 0.95\nmiou = 0.95\nstage_iters = 40\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["fit", str(src), "-p", "auto", "--config", str(cfg), "--iters", "60",
                                   "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["auto"]["reached"] and m["primitives"] == m["auto"]["primitives"] <= 2
    assert m["auto"]["targets"] == {"iou": 0.95, "miou": 0.95} and len(m["auto"]["stages"]) >= 1
    assert m["config"]["primitives"] == "auto"
    res = CliRunner().invoke(app, ["fit", str(src), "-p", "lots", "--out", str(tmp_path / "o2"), "--quiet"])
    assert res.exit_code == 2 and "primitives" in res.output and len(res.output.strip().splitlines()) == 1
