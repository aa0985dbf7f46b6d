"""``build(config)``: the system, V network, controller and falsifier a run config names."""
from __future__ import annotations

import torch

import falsifiers
import systems
from . import controllers, vnets
from .config import RunConfig
from .plugins import import_modules

__all__ = ["build", "controller_name"]


def controller_name(config: RunConfig, system) -> str:
    """The controller a config names; ``auto`` is ``mlp``, or ``none`` for an autonomous system."""
    if config.controller.name == "auto":
        return "none" if system.n_inputs == 0 else "mlp"
    return config.controller.name


def build(config: RunConfig):
    """``(system, vnet, controller, falsifier)`` from a config; networks seeded by ``config.seed``."""
    import_modules(config.imports)  # user components register themselves before names are resolved
    system = systems.make(config.system.name, **config.system.params)
    systems.check_system(system, n_points=64, sympy_points=0)  # a broken user system fails here, not mid-run
    torch.manual_seed(config.seed)
    dtype = getattr(torch, config.dtype)
    vnet = vnets.make(config.vnet.name, system.n_states, **config.vnet.params).to(config.device, dtype)
    ctrl = controllers.make(controller_name(config, system), system, **config.controller.params).to(config.device, dtype)
    falsifier = falsifiers.make(config.falsifier.name, **config.falsifier.params)
    return system, vnet, ctrl, falsifier
