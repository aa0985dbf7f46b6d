"""Every error this project raises on purpose, in one hierarchy.

- :class:`NLCError`: the base.
  - :class:`UsageError` (a ``ValueError``): bad input; the CLIs print one line and exit 2.
    ``ParameterError``, ``UnknownNameError``, ``ConfigError``, ``ImportFailed`` (a user module),
    ``SystemCheckError`` (a system that breaks the contract), ``NotStabilisable`` (LQR on an
    ``(A, B)`` with an uncontrollable unstable mode), ``SolverUnavailable`` (an optional solver
    missing: the message says what to install).
  - :class:`RunFailure` (a ``RuntimeError``): the run could not go on; one line, exit 3.
    ``TrainingDiverged``, ``LMIError``, ``UndefinedOnBox`` (a ``sqrt`` or ``1/x`` the verifier
    met on a box where it is not defined), ``ClusterLost`` (a Dask cluster that stopped answering).
  A run directory that cannot be read is a ``RunDirError`` (a usage error).

Any other exception is a bug: the CLIs let it raise with its traceback (exit 1). The classes
live beside the modules that raise them (``systems`` and ``falsifiers`` do not import ``nlc``);
this module gathers them. ``Interrupted`` (Ctrl-C, exit 130) is not an error.
"""
from __future__ import annotations

from nlc_registry import NLCError, ParameterError, RunFailure, UnknownNameError, UsageError

__all__ = ["NLCError", "UsageError", "RunFailure", "ParameterError", "UnknownNameError", "ConfigError",
           "ImportFailed", "SystemCheckError", "NotStabilisable", "SolverUnavailable", "TrainingDiverged",
           "LMIError", "UndefinedOnBox", "ClusterLost", "RunDirError", "Interrupted"]


class TrainingDiverged(RunFailure):
    """The loss or the parameters became NaN/Inf; the last good checkpoint is kept."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run; the checkpoint of the last finished iteration is on disk."""

    def __init__(self, run_dir):
        super().__init__(f"interrupted; resume with: python -m nlc.run --resume {run_dir}")
        self.run_dir = run_dir


def __getattr__(name):  # the classes defined beside their modules, without import cycles
    where = {"ConfigError": "nlc.config", "ImportFailed": "nlc.plugins", "SystemCheckError": "systems.check",
             "NotStabilisable": "nlc.lqr", "LMIError": "nlc.lqr", "SolverUnavailable": "falsifiers.dreal",
             "UndefinedOnBox": "falsifiers.interval", "ClusterLost": "nlc.cluster", "RunDirError": "nlc.rundir"}
    if name in where:
        import importlib
        return getattr(importlib.import_module(where[name]), name)
    raise AttributeError(f"module 'nlc.errors' has no attribute {name!r}")
