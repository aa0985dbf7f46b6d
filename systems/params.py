"""Checks for the physical parameters of systems: one message per bad value, naming it."""
from __future__ import annotations

import math

from nlc_registry import ParameterError
from .base import Box

__all__ = ["positive", "input_limit", "half_width_box"]


def positive(name: str, value) -> float:
    """``value`` as a float that is finite and > 0 (a mass, a length, a limit)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ParameterError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def input_limit(name: str, u_limit, m: int) -> Box | None:
    """The box ``|u_i| <= u_limit`` of ``m`` inputs (``None``: unbounded inputs)."""
    if u_limit is None:
        return None
    v = positive(f"{name} u_limit", u_limit)
    return Box((-v,) * m, (v,) * m)


def half_width_box(name: str, half_widths, n: int) -> Box:
    """The box ``|x_i| <= half_widths[i]`` of ``n`` states."""
    try:
        hw = [float(h) for h in half_widths]
    except (TypeError, ValueError):
        raise ParameterError(f"{name} domain must be {n} half-widths, got {half_widths!r}") from None
    if len(hw) != n:
        raise ParameterError(f"{name} domain needs {n} half-widths (one per state), got {half_widths!r}")
    return Box.symmetric([positive(f"{name} domain half-width", h) for h in hw])
