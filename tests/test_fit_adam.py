"""The fitter's Adam gives torch.optim.Adam's bits on the CPU, and fitting never imports torch._dynamo."""

import subprocess
import sys

import pytest
import torch

from quadtk.fit.adam import Adam


def _params(seed):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(1, 50, 3, generator=g, dtype=torch.float32).requires_grad_(True),
            torch.randn(1, 50, 18, generator=g, dtype=torch.float32).requires_grad_(True),
            torch.randn(1, 50, 2, generator=g, dtype=torch.float64).requires_grad_(True)]


def test_the_same_bits_as_torch_optim_adam_with_changing_rates_and_reset_moments():
    ours, theirs = _params(0), _params(0)
    lrs = (0.05, 0.01, 0.2)
    a = Adam([{"params": [p], "lr": lr} for p, lr in zip(ours, lrs)], eps=1e-6)
    b = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(theirs, lrs)], eps=1e-6)
    g = torch.Generator().manual_seed(1)
    for it in range(60):
        grads = [torch.randn(p.shape, generator=g, dtype=p.dtype) * 10 ** (it % 5 - 2) for p in ours]
        for opt, ps in ((a, ours), (b, theirs)):
            opt.zero_grad()
            for p, gr in zip(ps, grads):
                p.grad = gr.clone()
            opt.step()
            for group, lr in zip(opt.param_groups, lrs):  # the fitter's decay
                group["lr"] = lr * 0.1 ** min((it + 1) / 60, 1.0)
            if it == 30:  # the fitter zeroes the moments of re-seeded slots
                for p in ps:
                    for key in ("exp_avg", "exp_avg_sq"):
                        opt.state[p][key][:, 5:9] = 0
        for p, q in zip(ours, theirs):
            assert torch.equal(p, q), it
    assert a.state[ours[0]]["step"] == float(b.state[theirs[0]]["step"]) == 60


def test_a_parameter_without_a_gradient_is_left_alone_and_bad_settings_are_refused():
    p, q = _params(2)[:2]
    opt = Adam([{"params": [p, q], "lr": 0.1}])
    before = q.detach().clone()
    p.grad = torch.ones_like(p)
    opt.step()
    assert torch.equal(q, before) and q not in opt.state and not torch.equal(p, _params(2)[0])
    with pytest.raises(ValueError, match="eps"):
        Adam([{"params": [p], "lr": 0.1}], eps=0.0)
    with pytest.raises(ValueError, match="betas"):
        Adam([{"params": [p], "lr": 0.1}], betas=(0.9, 1.0))


def test_a_fit_does_not_import_torch_dynamo():
    code = ("import sys, torch; from quadtk import GridSpec; from quadtk.fit import FitConfig, fit\n"
            "grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=(1.0, 1.0, 1.0), shape=(8, 8, 4))\n"
            "labels = torch.full(grid.shape, 17, dtype=torch.long); labels[2:5, 2:6, 0:2] = 4\n"
            "fit(labels, grid, FitConfig(primitives=2, optim={'iters': 3}))\n"
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
