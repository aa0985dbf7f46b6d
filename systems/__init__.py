"""Controlled systems ``x' = f(x, u)``, found by name.

Example:
    >>> import systems
    >>> sys = systems.make("paper_eq12", k=0.02)
    >>> systems.check_system(sys)
"""
from nlc_registry import ParameterError, UnknownNameError
from .base import SYSTEMS as _REGISTRY, Box, System, register


def names() -> list[str]:
    """Registered system names."""
    return _REGISTRY.names()


def make(name: str, **params) -> System:
    """Build the system registered as ``name`` with its keyword parameters.

    ``domain=(h1, ..., hn)`` (half-widths of the box ``|x_i| <= h_i``) is accepted by every
    system: one whose constructor does not take it is built with its own box and then moved to
    that one (:meth:`System.with_domain`)."""
    if "domain" in params and "domain" not in _REGISTRY.parameters(name):
        from .params import half_width_box
        domain = params.pop("domain")
        system = _REGISTRY.make(name, **params)
        return system.with_domain(half_width_box(name, domain, system.n_states))
    return _REGISTRY.make(name, **params)


def parameters(name: str) -> dict:
    return _REGISTRY.parameters(name)


from . import paper, classic, literature, robotics  # noqa: E402, F401  (registers the built-in systems)
from .check import SystemCheckError, check_system  # noqa: E402

__all__ = ["Box", "System", "register", "names", "make", "parameters", "check_system",
           "SystemCheckError", "UnknownNameError", "ParameterError"]
