"""``build(config)``: the system, V network, controller and falsifier a run config names."""
from __future__ import annotations

import torch

import falsifiers
import systems
from . import controllers, vnets
from .config import RunConfig

__all__ = ["build"]


def build(config: RunConfig):
    """``(system, vnet, controller, falsifier)`` from a config; networks seeded by ``config.seed``."""
    system = systems.make(config.system.name, **config.system.params)
    systems.check_system(system, n_points=64, sympy_points=0)  # a broken user system fails here, not mid-run
    torch.manual_seed(config.seed)
    dtype = getattr(torch, config.dtype)
    vnet = vnets.make(config.vnet.name, system.n_states, **config.vnet.params).to(config.device, dtype)
    ctrl = controllers.make(config.controller.name, system, **config.controller.params).to(config.device, dtype)
    falsifier = falsifiers.make(config.falsifier.name, **config.falsifier.params)
    return system, vnet, ctrl, falsifier
