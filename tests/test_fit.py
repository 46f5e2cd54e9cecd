"""Fitting: metrics, losses, initialisation, recovery of a known scene, the CLI and dataset mode."""

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from quadtk import GridSpec, Superquadrics, superquadric_mixture
from quadtk.fit import FitConfig, fit, initialize
from quadtk.fit.init import allocate
from quadtk.io import OccupancyGrid, save_grid
from quadtk.losses import fit_loss, head_loss, lovasz_softmax, lovasz_softmax_batched
from quadtk.metrics import occupancy_metrics

GRID = GridSpec((-4.0, -4.0, -1.5), 0.25, (32, 32, 12))


def known_scene():
    """Five superquadrics of four classes, rendered to labels by the mixture op itself.

    Their eps1 are small (boxes, cylinders, rounded slabs: the shapes of a driving scene). An
    ellipsoid (eps1 = 1) has a soft occupancy profile, and the fitting losses, which reward
    confident probabilities, prefer a sharper box-like stand-in for it.
    """
    sq = Superquadrics.create(
        [[-2.0, -2.0, 0.0], [1.5, -1.0, -0.5], [0.0, 2.0, 0.2], [2.0, 2.2, 0.0], [-1.8, 1.5, -0.6]],
        [[1.2, 0.6, 0.5], [0.8, 0.8, 0.8], [1.5, 0.4, 0.6], [0.5, 0.5, 1.0], [0.6, 1.2, 0.4]],
        quats=[[1, 0, 0, 0], [0.92, 0, 0, 0.38], [0.97, 0.1, 0, 0.2], [1, 0, 0, 0], [0.9, 0, 0.3, 0]],
        eps1=[0.3, 0.5, 0.4, 0.2, 0.3], eps2=[0.3, 1.0, 0.8, 1.0, 0.4],
        semantics=[4, 15, 10, 16, 4], dtype=torch.float64,
    )
    labels = superquadric_mixture(sq, GRID, threshold=0.0).labels()[0].to(torch.uint8)
    return sq, labels


def test_metrics_conventions():
    gt = torch.tensor([1, 1, 2, 17, 17, 0, 3])
    pred = torch.tensor([1, 2, 2, 17, 1, 5, 17])
    m = occupancy_metrics(pred, gt)
    # class 1: tp 1, fp 1 (from empty), fn 1 -> 1/3; class 2: tp 1, fp 1 -> 1/2; class 3: fn -> 0
    assert m.per_class["barrier"] == pytest.approx(1 / 3)
    assert m.per_class["bicycle"] == pytest.approx(1 / 2)
    assert m.per_class["bus"] == 0.0
    assert m.per_class["car"] is None  # absent from both
    assert m.miou == pytest.approx((1 / 3 + 1 / 2 + 0) / 3)
    # binary: occupied gt {0,1,2,6}, predicted occupied {0,1,2,4}; noise voxel ignored
    assert m.iou == pytest.approx(3 / 5)
    masked = occupancy_metrics(pred, gt, mask=torch.tensor([1, 1, 1, 1, 0, 1, 0]).bool())
    assert masked.iou == 1.0
    assert (m + m).confusion.sum() == 2 * m.confusion.sum()


def test_batched_lovasz_matches_reference():
    gen = torch.Generator().manual_seed(0)
    p = torch.softmax(torch.randn(400, 5, generator=gen, dtype=torch.float64) * 2, -1).requires_grad_(True)
    t = torch.randint(0, 5, (400,), generator=gen)
    for skip in (0.0, 0.05):
        a = lovasz_softmax(p, t, classes=[0, 1, 3], skip_below=skip)
        b = lovasz_softmax_batched(p.T, t, [0, 1, 3], skip_below=skip)
        torch.testing.assert_close(a, b)
        ga, gb = torch.autograd.grad(a, p)[0], torch.autograd.grad(b, p)[0]
        torch.testing.assert_close(ga, gb)


def test_losses_prefer_the_truth():
    sq, labels = known_scene()
    good = superquadric_mixture(sq, GRID)
    bad = superquadric_mixture(sq.replace(means=sq.means + 0.7), GRID)
    target = labels.long()[None]
    for loss in (fit_loss, head_loss):
        assert loss(good, target) < loss(bad, target)
    # false positives alone (everything inflated, nothing missed) still cost the fit loss
    fat = superquadric_mixture(sq.replace(scales=sq.scales * 1.6), GRID)
    assert fit_loss(fat, target) > 1.5 * fit_loss(good, target)


def test_allocation():
    counts = torch.tensor([0, 500, 3, 0, 10000, 1])
    a = allocate(counts, 40)
    assert int(a.sum()) == 40 and (a[counts > 0] >= 1).all() and (a[counts == 0] == 0).all()
    assert a[4] > a[1] > a[2]
    assert int(allocate(counts, 2).sum()) == 2
    assert (allocate(torch.tensor([0, 2, 1]), 10) <= torch.tensor([0, 2, 1])).all()
    # minimums (objects per class) are honoured when they fit in half the budget ...
    counts = torch.tensor([10000, 13, 76])
    a = allocate(counts, 100, minimum=torch.tensor([1, 13, 16]))
    assert int(a.sum()) == 100 and a[1] == 13 and a[2] >= 16
    assert allocate(counts, 100)[1] < 13  # (the count rule alone gives the 13 cones fewer)
    # ... and otherwise served round-robin, largest class first, within half of it
    a = allocate(counts, 20, minimum=torch.tensor([1, 13, 16]))
    assert int(a.sum()) == 20 and (a >= 1).all() and a[1] + a[2] <= 10 + 2


def test_initialisation_gives_every_object_a_primitive():
    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (24, 24, 4))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[:, :, 0] = 11  # road
    cones = [(2, 3), (5, 18), (9, 9), (14, 2), (20, 20), (17, 11), (3, 12)]
    for x, y in cones:
        labels[x, y, 1] = 8  # one-voxel traffic cones
    init = initialize(labels, grid, 16, seed=0)  # half of it covers the 1 + 7 objects
    cls = init.semantics[0].argmax(-1)
    assert int((cls == 8).sum()) == len(cones)
    # one primitive on each cone
    centres = init.means[0, cls == 8]
    cone_xyz = grid.centers()[tuple(torch.tensor(cones).T)][:, 1]
    assert torch.cdist(cone_xyz, centres).min(1).values.max() < 0.01


def test_initialisation_covers_every_class():
    _, labels = known_scene()
    init = initialize(labels, GRID, 12, seed=0)
    assert init.num_primitives == 12
    assert set(init.semantics[0].argmax(-1).tolist()) == {4, 10, 15, 16}
    init.validate()


def test_recovers_a_scene_of_known_superquadrics():
    _, labels = known_scene()
    # sharper than the default (4, best on driving scenes with small objects): these clean
    # box-like shapes on a fine grid profit from a loss closer to the argmax
    cfg = FitConfig(primitives=8, iters=150, eval_every=50, scale_max=4.0, patience=0, seed=1, sharpness=16.0)
    res = fit(labels, GRID, cfg)
    assert res.metrics.iou >= 0.98, res.metrics.to_dict()
    assert res.metrics.miou >= 0.97, res.metrics.to_dict()
    assert res.superquadrics.num_primitives == 8
    assert torch.isfinite(res.superquadrics.means).all()


def test_fit_is_reproducible_and_gaussians_keep_eps_one():
    _, labels = known_scene()
    cfg = FitConfig(primitives=6, iters=15, shape="gaussian", eval_every=5, seed=3)
    a = fit(labels, GRID, cfg)
    b = fit(labels, GRID, cfg)
    for name, t in a.superquadrics.tensors().items():
        assert torch.equal(t, getattr(b.superquadrics, name)), name
    assert torch.all(a.superquadrics.eps1 == 1) and torch.all(a.superquadrics.eps2 == 1)


def test_bad_input_to_fit():
    labels = torch.full(GRID.shape, 17, dtype=torch.uint8)
    with pytest.raises(ValueError, match="no occupied voxel"):
        fit(labels, GRID, FitConfig(primitives=4, iters=2))
    with pytest.raises(ValueError, match="shape"):
        fit(labels[:5], GRID, FitConfig(primitives=4, iters=2))
    with pytest.raises(ValueError, match="0..17"):
        fit(labels.long() + 3, GRID, FitConfig(primitives=4, iters=2))
    with pytest.raises(ValueError, match="shape must be one of"):
        FitConfig(shape="blob")


def test_config_files(tmp_path):
    p = tmp_path / "fit.toml"
    p.write_text("[fit]\nprimitives = 64\nshape = 'gaussian'\n[fit.lr]\nmeans = 0.02\n")
    cfg = FitConfig.from_file(p)
    assert cfg.primitives == 64 and cfg.shape == "gaussian" and cfg.lr.means == 0.02
    (tmp_path / "bad.json").write_text('{"primitive": 3}')
    with pytest.raises(ValueError, match="unknown fit setting"):
        FitConfig.from_file(tmp_path / "bad.json")


# --- CLI -------------------------------------------------------------------------------


def _app():
    from quadtk_cli.main import app

    return app


def _grid_file(path, labels):
    save_grid(path, OccupancyGrid(labels=labels.numpy().astype(np.uint8), grid=GRID, format="dense"), format="dense")
    return path


def test_cli_fit_writes_outputs_and_refuses_to_overwrite(tmp_path):
    _, labels = known_scene()
    src = _grid_file(tmp_path / "scene.npz", labels)
    out = tmp_path / "out"
    args = ["fit", str(src), "--out", str(out), "-p", "8", "--iters", "20", "--scale-max", "4", "--quiet"]
    runner = CliRunner()
    res = runner.invoke(_app(), args + ["--save-prediction"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["primitives"] == 8 and metrics["iterations"] == 20 and 0 < metrics["iou"] <= 1
    assert set(metrics["per_class_iou"]) >= {"car", "manmade"}
    from quadtk.io import load_grid, load_primitives

    sq, grid, info = load_primitives(out / "primitives.safetensors")
    assert grid == GRID and sq.num_primitives == 8 and info["extra"]["metrics"]["iterations"] == 20
    assert load_grid(out / "prediction.npz").labels.shape == GRID.shape
    before = (out / "metrics.json").read_bytes()
    res = runner.invoke(_app(), args)
    assert res.exit_code == 1 and "exists" in res.output and len(res.output.strip().splitlines()) == 1
    assert (out / "metrics.json").read_bytes() == before
    assert runner.invoke(_app(), args + ["--force"]).exit_code == 0


def test_cli_fit_bad_input(tmp_path):
    runner = CliRunner()
    (tmp_path / "junk.npy").write_bytes(b"not numpy at all")
    for args, code in [
        (["fit", str(tmp_path / "missing.npy")], 1),
        (["fit", str(tmp_path / "junk.npy")], 1),
        (["fit", "--shape", "blob"], 2),
        (["fit", "--config", str(tmp_path / "nope.toml")], 2),
    ]:
        res = runner.invoke(_app(), args + ["--out", str(tmp_path / "o"), "--quiet"])
        assert res.exit_code == code, (args, res.output)
        assert res.output.startswith("error:") and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "o").exists()


def test_cli_dataset_mode_resumes_shards_and_reports_failures(tmp_path):
    _, labels = known_scene()
    data = tmp_path / "grids"
    data.mkdir()
    for name in ("a", "b"):
        _grid_file(data / f"{name}.npz", labels)
    (data / "c.npy").write_bytes(b"corrupt")
    out = tmp_path / "fits"
    runner = CliRunner()
    base = ["fit", str(data), "--out", str(out), "-p", "6", "--iters", "5", "--scale-max", "4"]
    res = runner.invoke(_app(), base)
    assert res.exit_code == 1, res.output  # one frame failed
    assert "2 fitted" in res.output and "1 failed" in res.output
    assert (out / "a" / "metrics.json").exists() and (out / "b" / "metrics.json").exists()
    assert "c:" in (out / "failures.log").read_text()
    res = runner.invoke(_app(), base + ["--shard", "0/2"])
    assert "already done" in res.output and "0 fitted" in res.output
    res = runner.invoke(_app(), base + ["--shard", "3/2"])
    assert res.exit_code == 2 and "shard" in res.output


def test_dataset_frames_of_an_infos_pickle(tmp_path):
    """Frames of an infos pickle: each one's occ_path, found from the pickle's folder, named by token."""
    import pickle

    from quadtk.fit.run import dataset_frames

    (tmp_path / "gts" / "s1").mkdir(parents=True)
    for name in ("t0", "t1"):
        (tmp_path / "gts" / "s1" / f"{name}.npy").write_bytes(b"")
    frames = [{"token": "t1", "occ_path": "./data/nuscenes/gts/s1/t1.npy"}, {"token": "t0", "occ_path": "gts/s1/t0.npy"}]
    infos = tmp_path / "infos.pkl"
    infos.write_bytes(pickle.dumps({"infos": {"s1": frames}}))
    assert dataset_frames(infos) == [(t, (tmp_path / "gts" / "s1" / f"{t}.npy").resolve()) for t in ("t0", "t1")]
    infos.write_bytes(pickle.dumps({"infos": [{"token": "t2"}]}))
    with pytest.raises(ValueError, match="infos.pkl: frame 0 has no 'occ_path' key"):
        dataset_frames(infos)
    infos.write_bytes(b"\x00junk")
    with pytest.raises(ValueError, match="infos.pkl: cannot read the info pickle") as err:
        dataset_frames(infos)
    assert len(str(err.value).splitlines()) == 1


def test_cli_fits_surroundocc_and_occ3d_files(tmp_path):
    """The real formats end to end: SurroundOcc rows and Occ3D labels.npz with its camera mask."""
    _, labels = known_scene()
    runner = CliRunner()
    # SurroundOcc: (M, 4) rows on the SurroundOcc grid; put the known scene near the ego
    full = np.full((200, 200, 16), 17, np.uint8)
    full[84:116, 84:116, 2:14] = labels.numpy()
    np.save(tmp_path / "frame.npy", OccupancyGrid(full, GridSpec.surroundocc()).to_sparse())
    out = tmp_path / "so"
    res = runner.invoke(_app(), ["fit", str(tmp_path / "frame.npy"), "--out", str(out), "-p", "8", "--iters", "3",
                                 "--quiet", "--save-prediction"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["format"] == "surroundocc" and m["grid"]["shape"] == [200, 200, 16]
    assert (out / "prediction.npy").exists()
    # Occ3D: semantics + masks; voxels outside the camera mask do not count
    sem = np.full((200, 200, 16), 17, np.uint8)
    sem[84:116, 84:116, 2:14] = labels.numpy()
    cam = np.ones_like(sem)
    cam[:, :100] = 0
    occ3d = tmp_path / "gts" / "scene-0001" / "tok" / "labels.npz"
    occ3d.parent.mkdir(parents=True)
    np.savez_compressed(occ3d, semantics=sem, mask_lidar=np.ones_like(sem), mask_camera=cam)
    out = tmp_path / "o3"
    res = runner.invoke(_app(), ["fit", str(occ3d), "--out", str(out), "-p", "8", "--iters", "3", "--quiet"])
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["format"] == "occ3d" and m["grid"]["voxel_size"] == [0.4, 0.4, 0.4]
    # the camera mask is honoured by the metric: only voxels inside it are counted
    from quadtk.io import load_grid

    g = load_grid(occ3d)
    assert g.mask is not None and g.mask.mean() == 0.5
    res = fit(g.labels, g.grid, FitConfig(primitives=8, iters=2, eval_every=1), valid=g.mask)
    assert int(res.metrics.confusion.sum()) == int((g.mask & (g.labels != 0)).sum())


def test_balanced_class_weights():
    from quadtk.fit.fitter import nll_weights

    t = torch.tensor([4] * 1000 + [8] * 10 + [11] * 4000 + [17] * 50 + [0] * 5)
    w = nll_weights("balanced", t, None)
    assert w[8] > w[4] >= 1.0 and w[11] == 1.0 and w[17] == 1.0 and w[8] <= 8.0
    assert nll_weights("uniform", t, None) is None
    assert nll_weights("reference", t, None)[17] == 0.5
    with pytest.raises(ValueError, match="class_weights"):
        FitConfig(class_weights="heavy")


def test_cli_fit_help_states_the_config_defaults():
    import re
    import typing

    from quadtk_cli.fit import fit_command

    cfg = FitConfig()
    hints = typing.get_type_hints(fit_command, include_extras=True)
    helps = {name: a.__metadata__[0].help for name, a in hints.items()
             if hasattr(a, "__metadata__") and getattr(a.__metadata__[0], "help", None)}
    for name in ("primitives", "iters", "seed", "scale_min", "scale_max"):
        m = re.search(r"default ([0-9.]+)", helps[name])
        assert m and float(m.group(1)) == float(getattr(cfg, name)), (name, helps[name])
    assert f"{cfg.shape} (default)" in helps["shape"]


def test_thin_parts_of_an_object_get_their_own_primitive():
    from quadtk.fit.init import THIN_PART_VOXELS, voxel_objects

    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (32, 24, 12))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[2:14, 2:14, 1:9] = 15  # a block, 12 x 12 x 8
    labels[14:30, 7:9, 4:6] = 15  # a 2 x 2 bar sticking out of it, 16 long (64 voxels)
    labels[20:23, 20:23, 0:2] = 15  # a separate small piece
    objects, is_thin = voxel_objects(labels == 15)
    assert int(objects.max()) + 1 == 3 and is_thin.tolist().count(True) == 1
    idx = torch.nonzero(labels == 15)
    bar = (idx[:, 0] >= 14) & (idx[:, 1] < 10)
    assert objects[bar].unique().numel() == 1 and not (objects[~bar] == objects[bar][0]).any()
    assert is_thin[objects[bar][0]]
    assert int(bar.sum()) >= THIN_PART_VOXELS
    # the bar gets a primitive of its own even though k-means over the block would not spend one
    # (with 4 primitives, k-means over the whole block + bar gives the bar none)
    init = initialize(labels, grid, 4, seed=0)
    x, y = init.means[0, :, 0], init.means[0, :, 1]
    on_bar = (x > 7.0) & (x < 15.0) & (y > 3.5) & (y < 4.5)  # centred on the bar (x 7..15 m, y 3.5..4.5 m)
    thin = init.scales[0].sort(-1).values[:, :2].max(-1).values < 1.0  # and as thin as it (1 m)
    assert (on_bar & thin).any()


def test_hollow_shell_is_a_thin_object_covered_by_slabs():
    """A building as LiDAR ground truth has it (one-voxel facades and a roof, empty inside) is
    thin through and through: it is a thin object, and its primitives start as slabs on its
    faces, not as one blob over the empty inside. A solid block of the same size is not thin."""
    from quadtk.fit.init import split_pieces, voxel_objects

    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (24, 20, 10))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[2:20, 2:16, 0:8] = 15
    solid = labels == 15
    labels[3:19, 3:15, 0:7] = 17  # hollow: facades and a roof, one voxel thick
    objects, is_thin = voxel_objects(labels == 15)
    assert int(objects.max()) + 1 == 1 and is_thin.tolist() == [True]
    assert voxel_objects(solid)[1].tolist() == [False]
    pts = torch.nonzero(labels == 15).double() * 0.5
    faces = split_pieces(pts, 0.5, torch.Generator().manual_seed(0))
    # roof 18 x 14, two facades 18 x 7, two 12 x 7 (corners go to the face found first)
    assert sorted(torch.bincount(faces).tolist(), reverse=True) == [252, 126, 126, 84, 84]
    for P in (3, 5, 9):  # fewer than its faces (the largest get one each), one per face, more
        init = initialize(labels, grid, P, seed=0)
        assert init.num_primitives == P and (init.opacity[0] > 0.5).all()  # all placed, none spare
        thickness = init.scales[0].min(-1).values  # semi-axis across the slab, metres
        assert (thickness < 0.5).all(), (P, thickness)  # every primitive is a slab (under 2 voxels)
    assert (initialize(labels, grid, 3, seed=0).means[0, :, 2] > 3.0).any()  # the roof, at z = 3.75 m


def test_thin_parts_are_cut_into_straight_pieces():
    from quadtk.fit.init import box_fill, pieces

    def centres(mask):
        return torch.nonzero(mask).double() * 0.5

    u = torch.zeros(16, 4, 24, dtype=torch.bool)
    u[0:12, 0:2, 0:2] = u[0:12, 0:2, 22:24] = u[10:12, 0:2, 0:24] = True  # a U of three 2x2 bars
    plate = torch.zeros(16, 4, 24, dtype=torch.bool)
    plate[0:12, 0:2, 0:20] = True
    assert box_fill(centres(plate), 0.5) == pytest.approx(1.0)
    assert box_fill(centres(u), 0.5) < 0.4
    gen = torch.Generator().manual_seed(0)
    assert pieces(centres(plate), 0.5, gen) == 1
    assert 3 <= pieces(centres(u), 0.5, gen) <= 5  # three bars (k-means cuts at the corners)


def _densify_case():
    from quadtk.fit.fitter import _Model

    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (16, 16, 8))
    labels = torch.full(grid.shape, 17, dtype=torch.uint8)
    labels[2:6, 2:6, 1:5] = 4  # a car block
    labels[9:15, 8:14, 0:2] = 10  # a slab of another class
    cfg = FitConfig(primitives=8)
    model = _Model(initialize(labels, grid, 8, seed=0), grid, cfg, "cpu")
    return grid, labels.long(), model


def test_leave_one_out_worth_matches_removing_each_primitive():
    """Worth = right voxels lost minus wrong voxels freed when a primitive is removed, checked
    against re-running the mixture without it (one class, so the class probabilities cannot
    change): one inside a larger one is worth 0, one mostly over empty space less than 0."""
    from quadtk.fit.fitter import leave_one_out_worth
    from quadtk.ops import superquadric_mixture

    grid = GridSpec((0.0, 0.0, 0.0), 0.5, (16, 16, 8))
    target = torch.full(grid.shape, 17, dtype=torch.long)
    target[2:8, 2:8, 1:5] = 4
    target[10:14, 3:6, 0:2] = 0  # noise: counts for nothing
    sq = Superquadrics.create(
        means=[[2.5, 2.5, 1.5], [2.5, 2.5, 1.5], [1.5, 2.5, 1.5], [6.0, 6.0, 2.0], [3.75, 3.75, 2.25]],
        scales=[[1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [0.8, 1.2, 0.9], [0.8, 0.8, 0.8], [0.3, 0.3, 0.3]],
        eps1=0.3, eps2=0.3, semantics=[4, 4, 4, 4, 4], dtype=torch.float64,
    )
    valid = torch.ones(grid.shape, dtype=torch.bool)
    valid[:, :, 0] = False  # the bottom layer does not count
    worth = leave_one_out_worth(sq, grid, 0.01, target, valid)

    def occupied(s):
        return superquadric_mixture(s, grid).labels()[0] != 17

    full = occupied(sq)
    sign = torch.where((target >= 1) & (target <= 16), 1, torch.where(target == 17, -1, 0)) * valid
    for i in range(sq.num_primitives):
        without = occupied(sq.select(torch.tensor([j for j in range(sq.num_primitives) if j != i])))
        assert worth[i] == float((sign * (full & ~without)).sum()), i
    assert worth[0] > 0 and worth[1] == 0  # the small one inside the large one is not needed
    assert worth[3] < 0  # mostly outside the block: its voxels are false positives
    assert worth[4] > 0  # alone on a corner of the block


@pytest.mark.parametrize("kind", ["faded", "collapsed"])
def test_prune_and_split_reuses_useless_primitives(kind):
    from quadtk.fit.fitter import RESEED_OPACITY, densify

    grid, target, model = _densify_case()
    with torch.no_grad():
        if kind == "faded":
            model.params["opacity"][:, [0, 1]] = -5.0  # opacity 0.007
        else:  # shrunk to a sliver between voxel centres: no mass at any centre
            model.params["log_scales"][:, [0, 1]] = math.log(0.1)
            model.params["means"][:, [0, 1]] = torch.tensor([[3.0, 3.0, 3.0], [6.0, 6.0, 2.0]])
    before = {k: v.detach().clone() for k, v in model.params.items()}
    pred = torch.full_like(target, 17)  # nothing predicted: every ground-truth voxel is missed
    rec = densify(model, pred, target, None, torch.Generator().manual_seed(0))
    assert rec == {"pruned": 2, "split": 1, "reseeded": 1}
    after = model.superquadrics()
    changed = {i for i in range(8) if not torch.equal(model.params["means"][0, i], before["means"][0, i])}
    assert {0, 1} <= changed and len(changed) == 3  # the two freed slots and the split parent
    assert model.params["means"].shape[1] == 8  # P is kept
    op = after.opacity[0, [0, 1]].detach()
    assert torch.isclose(op, torch.tensor(RESEED_OPACITY)).sum() == 1  # one slot re-seeded ...
    cls = after.semantics[0].argmax(-1)
    assert set(cls[[0, 1]].tolist()) <= {4, 10}  # ... both with a class of the missed voxels

