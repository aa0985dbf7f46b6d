"""Training recipes other than the learner/falsifier loop: Wei et al. 2023 and 2025, as adapted
by the PolarNet paper (Section 4.3 and Appendix D; what each changes is in each docstring).

Each recipe trains the given V network and controller in place and returns its history (one
row per outer iteration). ``nlc.loop.synthesise`` then runs the same final falsifier check,
verifier and analysis as for the ``cegis`` trainer, so the comparison tables measure every
recipe the same way. The recipes in ``REFINED`` are a first stage instead: the cegis loop
refines what they trained (``zubov``: Zubov-guided training for large regions, ``nlc.zubov``).
"""
from __future__ import annotations

import math
import time

import torch

from nlc_registry import Registry, UnknownNameError
from .analysis import lie_derivative
from .errors import TrainingDiverged
from .optim import SGD, Adam, clip_grad_norm, grad_norms
from .zubov import zubov

__all__ = ["TRAINERS", "REFINED", "wei2023", "wei2025", "zubov", "names", "check_name"]

TRAINERS: Registry = Registry("trainer")
TRAINERS.register("zubov")(zubov)
#: recipes that are the first stage of a cegis run: the loop, on a sublevel set, refines them
REFINED = ("zubov",)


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


def _check_finite(value: float, where: str):
    if not math.isfinite(value):
        raise TrainingDiverged(f"the loss became {value} in {where}; lower the learning rates")


def _exp_stable_level(v, vdot, X, alpha, safe_ball, boundary, floor=1e-4) -> float:
    """Wei et al.'s "largest exponentially stable level" on the grid: the points sorted by V are
    safe while ``V' + alpha ||x||^2 < 0`` (the points of the initial safe ball always are); the
    level is V at the last safe point before the first unsafe one, capped at V's minimum on the
    grid's boundary and floored at ``floor``."""
    order = torch.argsort(v)
    safe = ((vdot + alpha * (X * X).sum(-1)) < 0) | safe_ball
    safe = safe[order]
    first_bad = int((~safe).nonzero()[0, 0]) if (~safe).any() else len(safe)
    c = float(v[order][max(first_bad - 1, 0)])
    return max(min(c, float(v[boundary].min())), floor)


def _fit_quadratic(vnet, X, gen, steps: int, lr: float, batch: int, scale: float):
    """V fitted by MSE to ``scale ||x||^2`` on batches of the points ``X`` (plain SGD)."""
    opt = SGD(vnet.parameters(), lr=lr)
    for _ in range(steps):
        x = X[torch.randint(0, len(X), (batch,), generator=gen)]
        loss = ((vnet(x) - scale * (x * x).sum(-1)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


@TRAINERS.register("wei2023")
def wei2023(system, vnet, ctrl, gen, *, outer: int = 200, inner: int = 100, batch: int = 32,
            lr_v: float = 5e-6, lr_u: float = 5e-6, lr_step: int = 50, lr_gamma: float = 0.5,
            pretrain_steps: int = 10_000, pretrain_lr: float = 1e-3, pretrain_batch: int = 32,
            pretrain_scale: float = 0.1, level_multiplier: float = 5.0, decrease_coeff: float = 1000.0,
            alpha: float = 0.1, offset: float = 0.01, lipschitz_coeff: float = 0.1, lipschitz_step: float = 0.1,
            cutoff_radius: float = 0.1, grid: int = 100, level_floor: float = 1e-4, lr: float | None = None,
            progress=None) -> list[dict]:
    """Wei et al. 2023 at the settings of their released inverted-pendulum experiment
    (``eg1_inverted_pendulum_2d/inv_pend_2d_sum4_nn_controller.py`` in
    shiqingw/Neural-Lyapunov-Uncertainties), with the PolarNet paper's changes (Appendix C).

    Every default is the released value unless it says otherwise:

    - ``pretrain_*``: V fitted by MSE to ``0.1 ||x||^2`` on points drawn from the grid, SGD, lr
      1e-3, batch 32, 10,000 steps (``roa_pre_*``).
    - ``outer`` 200, ``inner`` 100, ``batch`` 32 (``roa_outer_iters``, ``roa_inner_iters``,
      ``roa_batchsize``); SGD with ``lr_v`` = ``lr_u`` = 5e-6 (``roa_train_lr``,
      ``controller_train_lr``), halved (``lr_gamma``) every ``lr_step`` = 50 outer iterations
      (a StepLR stepped every inner step with step size 50 x 100). ``lr`` sets both at once.
    - each outer iteration recomputes the largest exponentially stable level ``c`` on the
      ``grid`` x ``grid`` grid (100, ``roa_gridsize``; see :func:`_exp_stable_level`, floored at
      1e-4 as released) and trains on the grid points with ``V <= level_multiplier * c`` plus
      the initial safe ball. ``level_multiplier`` 5 (``roa_level_multiplier``): the released
      code shrinks it over time (``roa_adaptive_level_multiplier True``), the paper turns that
      off, so the training set is ``{V <= 5 c}``.
    - ``cutoff_radius`` 0.1: the paper's value (released: 0.05).
    - loss ``decrease_coeff * mean relu(V' + alpha ||x||^2 + offset) + lipschitz_coeff * mean
      |V(x + lipschitz_step 1) - V(x)| / lipschitz_step``: 1000, 0.1, 0.01, 0.1 and a step of
      0.1 added to every coordinate (``roa_decrease_loss_coeff``, ``roa_decrease_alpha``, the
      fixed offset, ``roa_lipschitz_loss_coeff``, and ``e = 0.1`` in ``train_largest_ROA_SGD``;
      the size loss has coefficient 0 there and is left out).

    Where the released code differs and the paper changes it, the paper is followed: the
    nominal dynamics equal the true ones (so Wei et al.'s dynamics-error networks, which would
    learn zero, are not trained), the controller's loose output saturation is removed (the
    ``lqr_mlp`` controller, ``u = -K x + h(x)``), and ``c`` is not intersected with a simulated
    region of attraction (the released level also requires each safe point's simulated
    trajectory to converge; on ``{V <= c}`` with ``V' < -0.1 ||x||^2`` it does). The released
    main script pre-trains no controller, and neither does this.
    """
    if lr is not None:
        lr_v = lr_u = float(lr)
    dtype = next(vnet.parameters()).dtype
    X = _grid(system, grid, dtype)
    boundary, in_ball = ~system.domain.contains(X, strict=True), X.norm(dim=-1) <= cutoff_radius
    ball = X[in_ball]
    _fit_quadratic(vnet, X, gen, pretrain_steps, pretrain_lr, pretrain_batch, pretrain_scale)
    params_v, params_u = [p for p in vnet.parameters() if p.requires_grad], [p for p in ctrl.parameters() if p.requires_grad]
    opt = SGD([{"params": params_v, "lr": lr_v}, {"params": params_u, "lr": lr_u}])
    shift, history = torch.full((system.n_states,), float(lipschitz_step), dtype=dtype), []
    for it in range(outer):
        t0 = time.perf_counter()
        if it and it % lr_step == 0:
            for g in opt.param_groups:
                g["lr"] *= lr_gamma
        v, vdot, _ = lie_derivative(vnet, system, ctrl, X)
        v, vdot = v.detach(), vdot.detach()
        c = _exp_stable_level(v, vdot, X, alpha, in_ball, boundary, level_floor)
        train = torch.cat([X[v <= c * level_multiplier], ball])
        losses, gnorm = [], []
        for _ in range(inner):
            x = train[torch.randint(0, len(train), (batch,), generator=gen)]
            fx = system.f(x, ctrl(x))
            vx, vd = vnet.value_and_lie(x, fx)
            slope = ((vnet(x + shift) - vx).abs() / lipschitz_step).mean()
            loss = decrease_coeff * torch.relu(vd + alpha * (x * x).sum(-1) + offset).mean() + lipschitz_coeff * slope
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm.append(sum(grad_norms((params_v, params_u))))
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
    opt = Adam([{"params": params_v, "lr": lr_v, "weight_decay": weight_decay},
                {"params": params_u, "lr": lr_u, "weight_decay": weight_decay}])
    steps_per_epoch = math.ceil(len(X) / batch)
    total = epochs * steps_per_epoch
    warm = warmup_epochs * steps_per_epoch

    def schedule(step):
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * (step - warm) / max(total - warm, 1)))

    # torch.optim.lr_scheduler.LambdaLR's rule: the k-th step's rate is the group's rate times schedule(k)
    base = [g["lr"] for g in opt.param_groups]

    def set_rates(k):
        for g, b in zip(opt.param_groups, base):
            g["lr"] = b * schedule(k)

    set_rates(step := 0)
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
            gnorm.append(sum(clip_grad_norm((params_v, params_u), grad_clip)))
            opt.step()
            step += 1
            set_rates(step)
            losses.append(float(loss.detach()))
        _check_finite(losses[-1], f"wei2025 epoch {ep}")
        history.append({"iteration": ep, "loss": sum(losses) / len(losses), "final_loss": losses[-1],
                        "grad_norm": sum(gnorm) / len(gnorm), "wall_time_s": time.perf_counter() - t0})
        if progress:
            progress(ep + 1, f"loss {history[-1]['loss']:.3g}")
    return history
