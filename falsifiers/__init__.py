"""Falsifiers and verifiers behind one interface: ``make(name, **params)(problem) -> Result``."""
from .base import (Condition, Falsifier, Problem, Region, Result, Status, dedupe, make, names,
                   parameters, register, search_device)
from . import dreal, search, verify  # noqa: F401  (registers dreal, pgd, sampling, scipy, interval)

__all__ = ["Condition", "Falsifier", "Problem", "Region", "Result", "Status", "dedupe", "make", "names",
           "parameters", "register", "search_device"]
