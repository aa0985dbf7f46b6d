"""Training recipes other than the learner/falsifier loop: Wei et al. 2023 and 2025, as adapted
by the PolarNet paper (Section 4.3 and Appendix D; ``shared/notes/baselines.md``).

Each recipe trains the given V network and controller in place and returns its history (one
row per outer iteration). ``nlc.loop.synthesise`` then runs the same final falsifier check,
verifier and analysis as for the ``cegis`` trainer, so the comparison tables measure every
recipe the same way.
"""
from __future__ import annotations

import math
import time

import torch

from nlc_registry import Registry, UnknownNameError
from .analysis import lie_derivative
from .errors import TrainingDiverged

__all__ = ["TRAINERS", "wei2023", "wei2025", "names", "check_name"]

TRAINERS: Registry = Registry("trainer")


def names() -> list[str]:
    return ["cegis", *TRAINERS.names()]


def check_name(name: str) -> None:
    """Raise ``UnknownNameError`` (naming the closest trainer) unless ``name`` is cegis or a recipe."""
    if name in names():
        return
    import difflib
    close = difflib.get_close_matches(name, names(), n=1)
    raise UnknownNameError(f"unknown trainer {name!r}." + (f" Did you mean {close[0]!r}?" if close else "")
                           + f" Available: {', '.join(names())}.")


def _grid(system, per_axis: int, dtype):
    return system.domain.grid(per_axis if system.n_states <= 2 else max(8, int(round(10000 ** (1 / system.n_states)))),
                              dtype=dtype)


def _grad_norm(params) -> float:
    sq = [p.grad.detach().pow(2).sum() for p in params if p.grad is not None]
    return float(torch.stack(sq).sum().sqrt()) if sq else 0.0


def _check_finite(value: float, where: str):
    if not math.isfinite(value):
        raise TrainingDiverged(f"the loss became {value} in {where}; lower the learning rates")


@TRAINERS.register("wei2023")
def wei2023(system, vnet, ctrl, gen, *, outer: int = 200, inner: int = 100, batch: int = 32, lr: float = 5e-6,
            pretrain_steps: int = 10_000, level_multiplier: float = 2.0, cutoff_radius: float = 0.1,
            grid: int = 100, progress=None) -> list[dict]:
    """Wei et al. 2023 as in the PolarNet paper (Sec. 4.3, Appendix C).

    V pre-trained by MSE to ``0.1 ||x||^2`` (SGD, lr 1e-3, batch 32); then ``outer`` iterations:
    estimate the largest level ``c`` of ``V`` on whose sublevel set ``V' + 0.1 ||x||^2 < 0`` holds at
    the grid points (sorted by V, stopped at the first failure, capped at V's minimum on the box
    boundary); train ``inner`` SGD steps (lr ``lr`` for both networks, halved every 50 outer
    iterations) on grid points with ``V <= c * level_multiplier`` plus the initial ball of
    ``cutoff_radius``. Loss: ``1000 mean relu(V' + 0.1 ||x||^2 + 0.01) + 0.1 mean |slope of V|``
    (finite differences over random steps of 1e-2). The level multiplier stays fixed
    (``roa_adaptive_level_multiplier = False``); its value is not stated in the paper.
    """
    dtype = next(vnet.parameters()).dtype
    X = _grid(system, grid, dtype)
    boundary = ~system.domain.contains(X, strict=True)
    ball = X[X.norm(dim=-1) <= cutoff_radius]
    opt_pre = torch.optim.SGD(vnet.parameters(), lr=1e-3)
    for _ in range(pretrain_steps):
        x = system.domain.sample(batch, gen, dtype=dtype)
        loss = ((vnet(x) - 0.1 * (x * x).sum(-1)) ** 2).mean()
        opt_pre.zero_grad(set_to_none=True)
        loss.backward()
        opt_pre.step()
    params_v = [p for p in vnet.parameters() if p.requires_grad]
    params_u = [p for p in ctrl.parameters() if p.requires_grad]
    opt = torch.optim.SGD([{"params": params_v}, {"params": params_u}], lr=lr)
    history = []
    for it in range(outer):
        t0 = time.perf_counter()
        if it and it % 50 == 0:
            for g in opt.param_groups:
                g["lr"] *= 0.5
        v, vdot, _ = lie_derivative(vnet, system, ctrl, X)
        v, vdot = v.detach(), vdot.detach()
        cond = vdot + 0.1 * (X * X).sum(-1) < 0
        order = torch.argsort(v)
        bad = (~cond[order]) & (X[order].norm(dim=-1) > 1e-9)
        c = float(v[order][bad.nonzero()[0, 0]]) if bad.any() else float(v.max())
        c = min(c, float(v[boundary].min()))
        train = torch.cat([X[v <= c * level_multiplier], ball])
        losses, gnorm = [], []
        for _ in range(inner):
            x = train[torch.randint(0, len(train), (batch,), generator=gen)]
            fx = system.f(x, ctrl(x))
            vx, vd = vnet.value_and_lie(x, fx)
            step = 1e-2 * torch.randn(x.shape, generator=gen, dtype=dtype)
            slope = ((vnet(x + step) - vx).abs() / step.norm(dim=-1)).mean()
            loss = 1000 * torch.relu(vd + 0.1 * (x * x).sum(-1) + 0.01).mean() + 0.1 * slope
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm.append(_grad_norm(params_v) + _grad_norm(params_u))
            opt.step()
            losses.append(float(loss.detach()))
        _check_finite(losses[-1], f"wei2023 iteration {it}")
        history.append({"iteration": it, "loss": sum(losses) / len(losses), "final_loss": losses[-1],
                        "roa_level": c, "roa_points": int((v <= c).sum()), "train_points": len(train),
                        "grad_norm": sum(gnorm) / len(gnorm), "wall_time_s": time.perf_counter() - t0})
        if progress:
            progress(it + 1, f"level {c:.3g} points {int((v <= c).sum())}")
    return history


@TRAINERS.register("wei2025")
def wei2025(system, vnet, ctrl, gen, *, epochs: int = 200, batch: int = 512, lr_v: float = 5e-4, lr_u: float = 2e-3,
            weight_decay: float = 1e-5, warmup_epochs: int = 60, grad_clip: float = 1.0, gamma: float = 0.1,
            margin: float = 0.1, cutoff_radius: float = 0.1, grid: int = 100, progress=None) -> list[dict]:
    """Wei et al. 2025 as in the PolarNet paper (Appendix D).

    A fixed ``grid x grid`` grid over the box, shuffled each epoch, batch 512, ``epochs`` epochs;
    Adam (V lr 5e-4, controller lr 2e-3, weight decay 1e-5 each), cosine schedule with
    ``warmup_epochs`` of linear warm-up, gradient-norm clip 1.0. Loss:
    ``mean relu(V' + gamma V + margin)`` over grid points with ``||x|| >= cutoff_radius``. The
    controller's input bounds (``paper_appendix``: (-5, 5)) come from the system.
    """
    dtype = next(vnet.parameters()).dtype
    X = _grid(system, grid, dtype)
    X = X[X.norm(dim=-1) >= cutoff_radius]
    params_v = [p for p in vnet.parameters() if p.requires_grad]
    params_u = [p for p in ctrl.parameters() if p.requires_grad]
    opt = torch.optim.Adam([{"params": params_v, "lr": lr_v, "weight_decay": weight_decay},
                            {"params": params_u, "lr": lr_u, "weight_decay": weight_decay}])
    steps_per_epoch = math.ceil(len(X) / batch)
    total = epochs * steps_per_epoch
    warm = warmup_epochs * steps_per_epoch

    def schedule(step):
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * (step - warm) / max(total - warm, 1)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)
    history = []
    for ep in range(epochs):
        t0 = time.perf_counter()
        perm = torch.randperm(len(X), generator=gen)
        losses, gnorm = [], []
        for i in range(0, len(X), batch):
            x = X[perm[i:i + batch]]
            fx = system.f(x, ctrl(x))
            vx, vd = vnet.value_and_lie(x, fx)
            loss = torch.relu(vd + gamma * vx + margin).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm.append(_grad_norm(params_v) + _grad_norm(params_u))
            torch.nn.utils.clip_grad_norm_(params_v + params_u, grad_clip)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
        _check_finite(losses[-1], f"wei2025 epoch {ep}")
        history.append({"iteration": ep, "loss": sum(losses) / len(losses), "final_loss": losses[-1],
                        "grad_norm": sum(gnorm) / len(gnorm), "wall_time_s": time.perf_counter() - t0})
        if progress:
            progress(ep + 1, f"loss {history[-1]['loss']:.3g}")
    return history
