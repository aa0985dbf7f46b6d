"""User modules that register components: ``--import MODULE``, the config key ``imports`` and
the environment variable ``NLC_IMPORT``.

A module (a dotted name on ``sys.path``, or a path to a ``.py`` file) is imported before any
name is resolved, so that the ``@systems.register`` / ``@nlc.vnets.register`` decorators in it
have run. The run directory's ``config.json`` records the modules (files as absolute paths), so
``python -m nlc.verify RUN`` and ``--resume RUN`` find the same components again.

Example:
    python -m nlc.run --import my_systems.py --system my_chain3
    NLC_IMPORT=my_package.dynamics python -m nlc.run --system my_chain3
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from pathlib import Path

from nlc_registry import UsageError

__all__ = ["ENV", "from_environment", "import_modules", "imported", "module", "normalise"]

ENV = "NLC_IMPORT"
_IMPORTED: list[str] = []  # in the order imported: what a worker process must import too


class ImportFailed(UsageError):
    """A user module that does not exist or raised while being imported."""


def normalise(name: str) -> str:
    """A file path becomes absolute (the run directory records it); a module name stays."""
    if not isinstance(name, str) or not name.strip():
        raise ImportFailed(f"--import expects a module name or a .py file, got {name!r}")
    name = name.strip()
    if name.endswith(".py") or os.sep in name:
        return str(Path(name).expanduser().resolve())
    return name


def from_environment() -> list[str]:
    """The modules named in ``NLC_IMPORT`` (separated by commas or the path separator)."""
    raw = os.environ.get(ENV, "")
    return [normalise(p) for p in raw.replace(os.pathsep, ",").split(",") if p.strip()]


def _file_key(path: Path) -> str:
    return f"nlc_user_{path.stem}_{hashlib.sha1(str(path).encode()).hexdigest()[:12]}"


def _record(name: str) -> None:
    if name not in _IMPORTED:
        _IMPORTED.append(name)


def import_modules(names) -> None:
    """Import each module once; raise :class:`ImportFailed` saying which and why."""
    for name in names:
        path = Path(name)
        if name.endswith(".py"):
            if not path.is_file():
                raise ImportFailed(f"--import {name}: no such file")
            # the same name in every process (str hashes are salted per process), so that an
            # object of a class defined there unpickles in a worker that imported the file too
            key = _file_key(path)
            if key in sys.modules:
                continue
            spec = importlib.util.spec_from_file_location(key, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[key] = module
            try:
                spec.loader.exec_module(module)
            except Exception as e:
                del sys.modules[key]
                raise ImportFailed(f"--import {name} raised {type(e).__name__}: {e}") from None
            _record(name)
            continue
        if name in sys.modules:
            _record(name)
            continue
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and name.startswith(e.name):
                raise ImportFailed(f"--import {name}: no module named {e.name!r} on sys.path "
                                   "(give a path to a .py file, or install the package)") from None
            raise ImportFailed(f"--import {name} raised ModuleNotFoundError: {e}") from None
        except Exception as e:
            raise ImportFailed(f"--import {name} raised {type(e).__name__}: {e}") from None
        _record(name)


def module(name: str):
    """The module ``name`` (a dotted name, or a ``.py`` file's path), imported once."""
    name = normalise(name)
    import_modules([name])
    if name.endswith(".py"):
        return sys.modules[_file_key(Path(name))]
    return sys.modules[name]


def imported() -> list[str]:
    """The user modules this process imported (files as absolute paths), in that order."""
    return list(_IMPORTED)
