"""Name registries and parameter checks shared by systems, V networks, controllers, falsifiers
and trainers.

A neutral package: ``systems``, ``falsifiers`` and ``nlc`` all import it and it imports none of
them, so ``systems`` stays about dynamics and never depends on the learning side.
"""
from __future__ import annotations

import difflib
import inspect
from typing import Callable, Generic, TypeVar

T = TypeVar("T")

__all__ = ["Registry", "NLCError", "UsageError", "RunFailure", "UnknownNameError", "ParameterError",
           "positive_int"]


class NLCError(Exception):
    """The base of every error this project raises on purpose (``nlc.errors`` lists them all).

    The command-line tools turn a :class:`UsageError` into one line and exit 2, a
    :class:`RunFailure` into one line and exit 3; any other exception is a bug and keeps its
    traceback (exit 1)."""


class UsageError(NLCError, ValueError):
    """Bad input: a name, parameter, file or setting that cannot be used; the message says what
    was expected and how to fix it."""


class RunFailure(NLCError, RuntimeError):
    """Valid input, but the run could not go on (a diverged training, a solver that failed, a
    lost cluster); what was saved is kept."""


class UnknownNameError(UsageError, KeyError):
    """An unknown registered name; the message lists the names and the closest match."""

    def __str__(self):  # KeyError would quote the message
        return str(self.args[0])


class ParameterError(UsageError, TypeError):
    """A parameter that does not exist or has a value of the wrong type or range."""


class Registry(Generic[T]):
    """Names -> factories, with ``make(name, **params)`` that validates the parameters.

    Arguments:
        kind: what is registered, for messages ("system", "V network", ...).
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._factories: dict[str, Callable[..., T]] = {}

    def register(self, name: str):
        def deco(factory):
            if name in self._factories:
                raise UsageError(f"{self.kind} {name!r} is registered twice")
            self._factories[name] = factory
            factory.registry_name = name
            return factory

        return deco

    def names(self) -> list[str]:
        return sorted(self._factories)

    def get(self, name: str) -> Callable[..., T]:
        if not isinstance(name, str):
            raise ParameterError(f"{self.kind} name must be a string, got {type(name).__name__} {name!r}")
        try:
            return self._factories[name]
        except KeyError:
            close = difflib.get_close_matches(name, self.names(), n=1, cutoff=0.4)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}.{hint} Registered: {', '.join(self.names())}."
            ) from None

    def parameters(self, name: str) -> dict:
        """Keyword parameters the factory accepts, with their defaults."""
        sig = inspect.signature(self.get(name))
        return {k: p.default for k, p in sig.parameters.items()
                if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}

    def check_params(self, name: str, params: dict, positional: int = 0) -> None:
        """Raise ``ParameterError`` (with a did-you-mean) for a key of ``params`` that the factory
        does not take; its first ``positional`` parameters are given positionally."""
        sig = inspect.signature(self.get(name))
        if any(p.kind == p.VAR_KEYWORD for p in sig.parameters.values()):
            return
        allowed = [k for k, p in sig.parameters.items()
                   if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)][positional:]
        for key in params:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.5)
                hint = f" Did you mean {close[0]!r}?" if close else ""
                raise ParameterError(
                    f"{self.kind} {name!r} has no parameter {key!r}.{hint} "
                    f"Its parameters: {', '.join(allowed) or '(none)'}."
                )

    def make(self, name: str, *args, **params) -> T:
        self.check_params(name, params, positional=len(args))
        return self.get(name)(*args, **params)


def positive_int(name: str, value) -> int:
    """``value`` if it is an ``int >= 1`` (not a bool), else :class:`ParameterError` naming it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ParameterError(f"{name} must be a positive int, got {value!r}")
    return value
