"""Adam for the fitter, without ``torch.optim``.

Building a ``torch.optim`` optimiser imports ``torch._dynamo`` (``add_param_group`` is wrapped
to disable the compiler, and the wrapper imports it on its first call): 0.6 s of every fit
process on the 2-core development CPU (BENCHMARKS.md, the ``make fit`` section; docs/design.md
§9.2). The fitter needs none of what ``torch.optim`` adds, so it steps with this class instead. On the CPU it
computes exactly what ``torch.optim.Adam`` (no weight decay, no AMSGrad) computes there — its
single-tensor path, operation for operation: the same bits (tests/test_fit_adam.py checks it).
"""

from __future__ import annotations

import torch


class Adam:
    """Adam (Kingma & Ba) over parameter groups ``[{"params": [...], "lr": float}, ...]``.

    ``param_groups`` and ``state`` (per parameter: ``step``, ``exp_avg``, ``exp_avg_sq``) have
    ``torch.optim``'s layout, so code that edits a group's ``lr`` or zeroes moments works on both.
    """

    def __init__(self, groups, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if not eps > 0:
            raise ValueError(f"Adam's eps must be positive, got {eps}")
        if not all(0.0 <= b < 1.0 for b in betas):
            raise ValueError(f"Adam's betas must lie in [0, 1), got {betas}")
        self.param_groups = [{"params": list(g["params"]), "lr": float(g["lr"])} for g in groups]
        self.betas, self.eps = betas, eps
        self.state: dict[torch.Tensor, dict] = {}

    def zero_grad(self) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for group in self.param_groups:
            lr = group["lr"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                st = self.state.get(p)
                if not st:
                    st = self.state[p] = {"step": 0.0,
                                          "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                          "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
                st["step"] += 1.0
                step, m, v, grad = st["step"], st["exp_avg"], st["exp_avg_sq"], p.grad
                m.lerp_(grad, 1 - beta1)
                v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step_size = lr / (1 - beta1 ** step)
                denom = (v.sqrt() / (1 - beta2 ** step) ** 0.5).add_(self.eps)
                p.addcdiv_(m, denom, value=-step_size)
