"""The fitter (quadtk.fit.fitter): recovery of a known scene, reproducibility, prune-and-split."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from quadtk import GridSpec, Superquadrics
from quadtk.fit import FitConfig, fit, initialize

from .known_scene import GRID, known_scene


def test_recovers_a_scene_of_known_superquadrics():
    _, labels = known_scene()
    # sharper than the default (4, best on driving scenes with small objects): these clean
    # box-like shapes on a fine grid profit from a loss closer to the argmax
    cfg = FitConfig(primitives=8, eval_every=50, seed=1, optim={"iters": 150, "patience": 0},
                    ranges={"scale_max": 4.0}, loss={"sharpness": 16.0})
    res = fit(labels, GRID, cfg)
    assert res.metrics.iou >= 0.98, res.metrics.to_dict()
    assert res.metrics.miou >= 0.97, res.metrics.to_dict()
    assert res.superquadrics.num_primitives == 8
    assert torch.isfinite(res.superquadrics.means).all()


def test_fit_is_reproducible_and_gaussians_keep_eps_one():
    _, labels = known_scene()
    cfg = FitConfig(primitives=6, shape="gaussian", eval_every=5, seed=3, optim={"iters": 15})
    a = fit(labels, GRID, cfg)
    b = fit(labels, GRID, cfg)
    for name, t in a.superquadrics.tensors().items():
        assert torch.equal(t, getattr(b.superquadrics, name)), name
    assert torch.all(a.superquadrics.eps1 == 1) and torch.all(a.superquadrics.eps2 == 1)


def test_zero_iterations_evaluate_the_initialisation():
    _, labels = known_scene()
    res = fit(labels, GRID, FitConfig(primitives=6, seed=2, optim={"iters": 0}))
    init = initialize(labels, GRID, 6, seed=2)
    assert res.iterations == 0 and res.stopped == "iters"
    torch.testing.assert_close(res.superquadrics.means, init.means, rtol=0, atol=1e-6)
    torch.testing.assert_close(res.superquadrics.semantics, init.semantics, rtol=0, atol=1e-6)
    assert 0 < res.metrics.iou < 1 and res.hull_pairs > 0



def test_bad_input_to_fit():
    labels = torch.full(GRID.shape, 17, dtype=torch.uint8)
    with pytest.raises(ValueError, match="no occupied voxel"):
        fit(labels, GRID, FitConfig(primitives=4, optim={"iters": 2}))
    with pytest.raises(ValueError, match="shape"):
        fit(labels[:5], GRID, FitConfig(primitives=4, optim={"iters": 2}))
    with pytest.raises(ValueError, match="0..17"):
        fit(labels.long() + 3, GRID, FitConfig(primitives=4, optim={"iters": 2}))
    with pytest.raises(ValueError, match="shape must be one of"):
        FitConfig(shape="blob")


def test_balanced_class_weights():
    from quadtk.fit.fitter import nll_weights

    t = torch.tensor([4] * 1000 + [8] * 10 + [11] * 4000 + [17] * 50 + [0] * 5)
    w = nll_weights("balanced", t, None)
    assert w[8] > w[4] >= 1.0 and w[11] == 1.0 and w[17] == 1.0 and w[8] <= 8.0
    assert nll_weights("uniform", t, None) is None
    assert nll_weights("reference", t, None)[17] == 0.5
    with pytest.raises(ValueError, match="class_weights"):
        FitConfig(loss={"class_weights": "heavy"})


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
    from quadtk.fit.edits import leave_one_out_worth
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
    from quadtk.fit.edits import RESEED_OPACITY, leave_one_out_worth
    from quadtk.fit.fitter import densify

    grid, target, model = _densify_case()
    with torch.no_grad():
        if kind == "faded":
            model.params["opacity"][:, [0, 1]] = -5.0  # opacity 0.007
        else:  # shrunk to a sliver between voxel centres: no mass at any centre
            model.params["log_scales"][:, [0, 1]] = math.log(0.1)
            model.params["means"][:, [0, 1]] = torch.tensor([[3.0, 3.0, 3.0], [6.0, 6.0, 2.0]])
    before = {k: v.detach().clone() for k, v in model.params.items()}
    # useless: the two made useless here (worth 0, or opacity faded) and any initial primitive
    # that does more harm than good (worth < 0; on some CPUs one of the block's four is worth -3)
    worth = leave_one_out_worth(model.superquadrics().detach(), grid, model.cfg.threshold, target, None)
    useless = {0, 1} | {i for i in range(8) if float(worth[i]) < 0}
    pred = torch.full_like(target, 17)  # nothing predicted: every ground-truth voxel is missed
    rec = densify(model, pred, target, None, torch.Generator().manual_seed(0))
    assert rec == {"pruned": 2, "split": 1, "reseeded": 1}
    after = model.superquadrics()
    changed = {i for i in range(8) if not torch.equal(model.params["means"][0, i], before["means"][0, i])}
    assert len(changed) == 3 and changed & {0, 1}  # two freed slots (a made-useless one among them) and the split parent
    freed = sorted(changed & useless) if len(changed & useless) == 2 else sorted(changed & {0, 1})
    assert len(freed) == 2
    assert model.params["means"].shape[1] == 8  # P is kept
    op = after.opacity[0, freed].detach()
    assert torch.isclose(op, torch.tensor(RESEED_OPACITY)).sum() == 1  # one slot re-seeded ...
    cls = after.semantics[0].argmax(-1)
    assert set(cls[freed].tolist()) <= {4, 10}  # ... both with a class of the missed voxels


# A fit in a fresh process: a hollow building (its faces are found by RANSAC), a car, a cone and a
# sparse bush (never fitted exactly), through two prune-and-split steps; prints a digest of the
# primitives and the history.
_FIT_IN_A_PROCESS = """
import hashlib, json, torch
from quadtk import GridSpec
from quadtk.fit import FitConfig, fit
from quadtk.ops.runtime import set_threads
set_threads(2)
grid = GridSpec((0.0, 0.0, 0.0), 0.5, (28, 24, 10))
labels = torch.full(grid.shape, 17, dtype=torch.uint8)
labels[2:20, 2:16, 0:8] = 15
labels[3:19, 3:15, 0:7] = 17
labels[21:26, 17:22, 0:3] = 4
labels[22:24, 4:6, 0:2] = 8
bush = torch.rand(10, 6, 4, generator=torch.Generator().manual_seed(0)) < 0.5
labels[4:14, 17:23, 0:4][bush] = 16
cfg = FitConfig(primitives=24, eval_every=6, seed=5, optim={"iters": 14}, prune_split={"every": 6, "until": 1.0})
res = fit(labels, grid, cfg)
h = hashlib.sha256()
for name, t in res.superquadrics.tensors().items():
    h.update(name.encode() + t.numpy().tobytes())
steps = [r for r in res.history if "pruned" in r]
print(json.dumps({"digest": h.hexdigest(), "steps": [[r["pruned"], r["reseeded"]] for r in steps],
                  "loss": [r["loss"] for r in res.history[:-1]], "iou": res.metrics.iou}))
"""


def test_fits_in_separate_processes_are_bit_identical():
    """Same seed, threads and machine: the same primitives, bit for bit, through the
    initialisation's RANSAC planes and prune-and-split (both processes run at once)."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "QUADTK_THREADS": "2"}
    procs = [subprocess.Popen([sys.executable, "-c", _FIT_IN_A_PROCESS], cwd=root, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        outs.append(json.loads(out.strip().splitlines()[-1]))
    a, b = outs
    assert len(a["steps"]) == 2 and a["steps"][0][1] > 0, a  # the first step pruned and re-seeded
    assert a == b



def test_a_converged_fit_stops_and_loses_nothing():
    """Once the primitives are frozen and the labels stop changing, the fit stops; a run of all
    the iterations is not better."""
    _, labels = known_scene()
    base = dict(primitives=8, eval_every=10, seed=1, ranges={"scale_max": 4.0})
    stopped = fit(labels, GRID, FitConfig(**base, optim={"iters": 600, "patience": 0}))
    full = fit(labels, GRID, FitConfig(**base, optim={"iters": 600, "patience": 0, "stable_evals": 0}))
    assert stopped.stopped == "converged" and stopped.iterations < 600
    assert full.stopped == "iters" and full.iterations == 600
    assert stopped.metrics.iou >= full.metrics.iou - 2e-3 and stopped.metrics.miou >= full.metrics.miou - 2e-3
    assert stopped.iterations > int(0.7 * 600), "not before the primitives are frozen (prune_split.until)"


def test_a_fit_goes_on_while_its_labels_change():
    """The stop needs stable_evals consecutive evaluations with (almost) no changed label: every
    evaluation whose labels still changed is followed by more iterations."""
    _, labels = known_scene()
    occupied = int(((labels >= 1) & (labels <= 16)).sum())
    limit = max(1, int(FitConfig().optim.stable_fraction * occupied))
    # primitives frozen early (after 10 % of the run), while the fit is still moving
    res = fit(labels, GRID, FitConfig(primitives=8, eval_every=5, seed=1, ranges={"scale_max": 4.0},
                                      optim={"iters": 400, "patience": 0}, prune_split={"until": 0.1}))
    rows = [r for r in res.history if "changed" in r and not r.get("final")]
    assert rows, "evaluations after the primitives froze record how many labels changed"
    assert any(r["changed"] > limit for r in rows), "the fit should still be changing after the freeze"
    for r in rows:
        if r["changed"] > limit:
            assert r["iteration"] < res.iterations
    if res.stopped == "converged":
        assert [r["changed"] <= limit for r in rows[-2:]] == [True, True]
