"""``build(config)``: the system, V network, controller and falsifier a run config names."""
from __future__ import annotations

import numpy as np
import torch

import falsifiers
import systems
from . import controllers, vnets
from .config import ComponentConfig, RunConfig
from .plugins import import_modules

__all__ = ["build", "controller_name", "lqr_start_is_clean", "make_system", "resolve_controller", "saved_controller"]


def lqr_start_is_clean(system) -> bool:
    """Whether LQR on the linearisation (``Q = R = I``) exists and its closed loop has no
    equilibrium in the domain other than the origin (``nlc.analysis.closed_loop_equilibria``).
    Where it has one, a controller started at LQR starts at a spurious equilibrium: on
    ``paper_eq12`` and ``paper_appendix`` (roots at x1 = +-0.54 and +-0.6) the cegis loop
    started from LQR certified 0 of 5 seeds each, against 9 and 10 of 10 from a random MLP."""
    from .analysis import closed_loop_equilibria
    lqr = _lqr(system)
    return lqr is not None and not closed_loop_equilibria(system, lqr)


def _lqr(system):
    """LQR on the linearisation (``Q = R = I``), or ``None`` where it does not exist."""
    try:
        return controllers.make("linear", system).double()
    except (ValueError, np.linalg.LinAlgError):  # not stabilisable: scipy's ARE solver fails
        return None


def controller_name(config: RunConfig, system) -> str:
    """The controller a config names. ``auto``: ``none`` for an autonomous system; ``lqr_mlp``
    (LQR plus a trained correction) where :func:`lqr_start_is_clean`; ``mlp`` otherwise. The
    choice is the ablation's (``benchmarks/README.md``): from LQR, ``inverted_pendulum`` was
    certified in 9 of 10 seeds instead of 3 (a random MLP often starts with the wrong sign of
    gain and never recovers).

    A recipe of ``nlc.trainers.REFINED`` (``zubov``) gets ``lqr_mlp`` wherever LQR exists: it
    certifies a sublevel set, so other equilibria in the box do not matter, and it keeps the
    controller it starts with. On ``path_tracking_small_torque`` in the box (-10, 10)^2 the
    rule above gave a random MLP, from which no sampled state converged (seeds 0 and 1)."""
    from .trainers import REFINED
    if config.controller.name != "auto":
        return config.controller.name
    if system.n_inputs == 0:
        return "none"
    if config.trainer.name in REFINED:
        return "lqr_mlp" if _lqr(system) is not None else "mlp"
    return "lqr_mlp" if lqr_start_is_clean(system) else "mlp"


def make_system(config: RunConfig):
    """The system a config names, after importing the config's user modules."""
    import_modules(config.imports)  # user components register themselves before names are resolved
    return systems.make(config.system.name, **config.system.params)


def resolve_controller(config: RunConfig) -> RunConfig:
    """``config`` with ``controller: auto`` replaced by the name it resolves to, which is what a
    run saves (so that loading it does not depend on the rule of another version)."""
    if config.controller.name != "auto":
        return config
    return config.replace(controller=ComponentConfig(controller_name(config, make_system(config)),
                                                     config.controller.params))


def saved_controller(config: RunConfig) -> RunConfig:
    """The config of a saved run, as it ran. Runs saved before ``auto`` was resolved at the start
    kept ``auto`` in ``config.json``, which then meant ``mlp`` (``none`` without an input)."""
    if config.controller.name != "auto":
        return config
    name = "none" if make_system(config).n_inputs == 0 else "mlp"
    return config.replace(controller=ComponentConfig(name, config.controller.params))


def build(config: RunConfig):
    """``(system, vnet, controller, falsifier)`` from a config; networks seeded by ``config.seed``."""
    system = make_system(config)
    systems.check_system(system, n_points=64, sympy_points=0)  # a broken user system fails here, not mid-run
    torch.manual_seed(config.seed)
    dtype = getattr(torch, config.dtype)
    vnet = vnets.make(config.vnet.name, system.n_states, **config.vnet.params).to(config.device, dtype)
    ctrl = controllers.make(controller_name(config, system), system, **config.controller.params).to(config.device, dtype)
    falsifier = falsifiers.make(config.falsifier.name, **config.falsifier.params)
    return system, vnet, ctrl, falsifier
