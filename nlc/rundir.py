"""Run directories: atomic writes, the history CSV, new folders, and loading a finished run."""
from __future__ import annotations

import csv
import json
import os
import pickle
import time
from pathlib import Path

import torch

from nlc_registry import UsageError
from .components import build, saved_controller
from .config import RunConfig

__all__ = ["FORMAT_VERSION", "RUN_FILES", "RunDirError", "load_run", "atomic_save", "atomic_write_text", "write_history",
           "new_run_dir"]

FORMAT_VERSION = 1


RUN_FILES = ("config.json", "vnet.pt", "controller.pt")


class RunDirError(UsageError):
    """A path that is not a readable run directory of ``nlc.run``: the message says which file and why."""


def load_run(run_dir) -> tuple:
    """``(config, system, vnet, controller)`` of a finished run directory, on the CPU.

    Raises :class:`RunDirError` naming the first of :data:`RUN_FILES` that is missing or cannot
    be read (a configuration error keeps its own ``ConfigError``)."""
    d = Path(run_dir)
    for f in RUN_FILES:
        if not (d / f).is_file():
            raise RunDirError(f"{d} is not a finished run directory (no {f}); run python -m nlc.run first")
    try:
        data = json.loads((d / "config.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunDirError(f"cannot load {d}: config.json is not readable JSON ({e})") from None
    config = saved_controller(RunConfig.from_dict(data)).replace(device="cpu")
    system, vnet, ctrl, _ = build(config)
    for net, f in ((vnet, "vnet.pt"), (ctrl, "controller.pt")):
        try:
            net.load_state_dict(torch.load(d / f, map_location="cpu"))
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
            raise RunDirError(f"cannot load {d}: {f} does not hold the weights of the networks config.json "
                              f"describes ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    return config, system, vnet, ctrl


def atomic_save(obj, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def new_run_dir(config: RunConfig) -> Path:
    base = Path(config.out)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"{config.system.name}-{config.vnet.name}-{config.falsifier.name}-s{config.seed}-{stamp}"
    d = base / name
    k = 1
    while d.exists():
        d = base / f"{name}-{k}"
        k += 1
    d.mkdir(parents=True)
    return d


#: significant digits of the history's floats: the history is for plots and tables, and 7 digits
#: halve the committed benchmark histories without changing a printed number
HISTORY_DIGITS = 7


def _compact(value):
    return f"{value:.{HISTORY_DIGITS}g}" if isinstance(value, float) else value


def write_history(history: list, path: Path):
    if not history:
        return
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        keys = list(dict.fromkeys(k for h in history for k in h))  # later rows may add verifier columns
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows({k: _compact(v) for k, v in row.items()} for row in history)
    os.replace(tmp, path)
