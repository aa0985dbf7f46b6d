"""Typed, frozen configuration: one dataclass per component, nested in ``RunConfig``.

``RunConfig.from_dict`` validates every key and value (unknown keys get "did you mean");
``to_dict`` is what is saved beside every result.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

from nlc_registry import ParameterError

__all__ = ["ComponentConfig", "LossConfig", "LoopConfig", "RunConfig", "ConfigError", "apply_setting"]


class ConfigError(ParameterError):
    """A configuration key or value that is not valid; the message names the setting."""


@dataclass(frozen=True)
class ComponentConfig:
    """A registered component by ``name`` with its keyword ``params``."""

    name: str
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class LossConfig:
    """The Lyapunov risk. ``kind="auto"`` uses the canonical risk (eq. 2) for V networks that
    are not positive definite by construction and the reduced risk (eq. 5) otherwise.
    A point counts as violating when ``V' + margin + margin_rate ||x||^2 >= 0``.
    ``lower_bound_rate`` adds ``mean relu(rate ||x||^2 - V)``: it keeps V from flattening into
    a valley that reaches the domain boundary (then no sublevel set fits in the domain). 0.1 by
    default: in the ablation of ``benchmarks/README.md`` (6 systems x 5 seeds) it raised the
    certified runs from 21 to 27 of 30, lost none, and shortened the runs.
    ``decay_rate`` asks the learner for ``V' <= -decay_rate V`` (a term of the risk only; the
    falsifier and the verifier still ask for ``V' < 0``). 0.1 by default: in the same ablation
    (6 systems x 10 seeds) it certified 59 of 60 runs against 58, and ``paper_eq12`` in 3-8
    iterations instead of 10-30 (one of those ten ended with counterexamples)."""

    kind: str = "auto"
    margin: float = 0.0
    margin_rate: float = 0.01
    decay_rate: float = 0.1
    lower_bound_rate: float = 0.1
    #: weight of the origin term (``nlc.risk.origin_risk``): the decrease condition divided by
    #: ``||x||^2`` on ``origin_samples`` states a step at log-uniform radii near the origin,
    #: where uniform samples of a 4-6 state box (and the falsifier's starts) almost never land
    #: and ``V'`` is too small for the plain risk to weigh. 0 (off) by default.
    origin_weight: float = 0.0
    origin_samples: int = 256

    def validate(self):
        if self.kind not in ("auto", "canonical", "reduced"):
            raise ConfigError(f"loss.kind must be 'auto', 'canonical' or 'reduced', got {self.kind!r}")
        _integer("loss.origin_samples", self.origin_samples, minimum=1)
        for k in ("margin", "margin_rate", "decay_rate", "lower_bound_rate", "origin_weight"):
            _number(f"loss.{k}", getattr(self, k), minimum=0.0)


@dataclass(frozen=True)
class LoopConfig:
    """The learner/falsifier loop (see ``nlc.loop``)."""

    iterations: int = 30
    steps_per_iteration: int = 200
    batch_size: int = 1024
    n_initial: int = 4096
    lr_v: float = 1e-3
    lr_u: float = 1e-3
    exclude_radius: float = 0.02
    jitter_copies: int = 4
    jitter_scale: float = 0.01
    max_data: int = 200_000
    final_check_factor: int = 4
    grad_clip: float = 10.0
    pretrain_steps: int = 500
    #: the cegis loop's pre-training quadratic (``nlc.risk.pretrain_v``): "lqr" (the linearised
    #: closed loop's Lyapunov matrix, ``Q = I``), "cost_to_go" (``Q = I + K^T K``: the Riccati
    #: solution under an LQR gain, whose certified set on the cart-pole in Li et al.'s box is 30x
    #: the Lyapunov matrix's), "norm" or "field:NAME"
    pretrain_target: str = "lqr"
    #: where V must decrease: "box" (the domain minus the ball) or "sublevel" (only inside
    #: ``{V <= level_fraction * min V on the domain boundary}``, re-estimated every iteration: the
    #: set a certificate can prove, for systems whose box is larger than any region of attraction)
    region: str = "box"
    level_fraction: float = 0.9
    #: the most verifier calls a run makes (``None``: no limit); the verdict of the last one
    #: ends the run, so a budget of hours per verification stays bounded in 4-6 states
    max_verifications: int | None = None

    def validate(self):
        for k in ("iterations", "steps_per_iteration", "batch_size", "n_initial", "final_check_factor", "max_data"):
            _integer(f"loop.{k}", getattr(self, k), minimum=1)
        _integer("loop.jitter_copies", self.jitter_copies, minimum=0)
        _integer("loop.pretrain_steps", self.pretrain_steps, minimum=0)
        from .fields import FIELDS
        allowed = ["lqr", "cost_to_go", "norm", *(f"field:{k}" for k in FIELDS)]
        if self.pretrain_target not in allowed:
            raise ConfigError(f"loop.pretrain_target must be one of {allowed}, got {self.pretrain_target!r}")
        for k in ("lr_v", "grad_clip"):
            _number(f"loop.{k}", getattr(self, k), minimum=0.0, strict=True)
        _number("loop.lr_u", self.lr_u, minimum=0.0)  # 0 keeps the controller
        _number("loop.exclude_radius", self.exclude_radius, minimum=0.0)
        if self.region not in ("box", "sublevel"):
            raise ConfigError(f"loop.region must be 'box' or 'sublevel', got {self.region!r}")
        _number("loop.level_fraction", self.level_fraction, minimum=0.0, strict=True)
        if self.level_fraction > 1:
            raise ConfigError(f"loop.level_fraction must be <= 1 (a fraction of V's minimum on the boundary), "
                              f"got {self.level_fraction!r}")
        _number("loop.jitter_scale", self.jitter_scale, minimum=0.0)
        if self.max_verifications is not None:
            _integer("loop.max_verifications", self.max_verifications, minimum=1)


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs; saved as ``config.json`` in the run directory."""

    system: ComponentConfig = ComponentConfig("paper_eq12")
    vnet: ComponentConfig = ComponentConfig("polarnet")
    #: ``auto``: ``none`` for an autonomous system; ``lqr_mlp`` where LQR on the linearisation
    #: exists and its closed loop has no other equilibrium in the domain, else ``mlp``
    #: (``nlc.components.resolve_controller``; config.json keeps the resolved name)
    controller: ComponentConfig = ComponentConfig("auto")
    falsifier: ComponentConfig = ComponentConfig("pgd")
    verifier: str = "interval"
    verify_max_boxes: int = 1_000_000
    verify_time_limit: float | None = None
    #: the boxes the verifier splits: ``auto`` (state up to 3 states, whitened above), ``state``
    #: or ``whitened`` (``nlc.certify``)
    verify_coordinates: str = "auto"
    #: how the verifier bounds a box: a name registered in ``falsifiers.verify.RELAXATIONS``
    #: (``affine``, ``affine+centred``, ``centred``, ``natural``, or a user's; checked once the
    #: run's ``imports`` are imported)
    verify_relaxation: str = "affine"
    #: which side of a box the verifier splits: ``widest`` or ``sensitivity``
    verify_branching: str = "widest"
    #: where fewer boxes are undecided, the verifier splits each so that a batch holds about
    #: this many (``falsifiers.verify.IntervalVerifier``'s ``fill``; 0 bisects once)
    verify_fill: int = 256
    loss: LossConfig = LossConfig()
    loop: LoopConfig = LoopConfig()
    trainer: ComponentConfig = ComponentConfig("cegis")
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"
    out: str = "runs"
    figures: bool = True
    #: the summary's analysis: spurious equilibria, critical points of V, the 36 simulated
    #: trajectories and the region's samples, the estimated RoA level and the figure. Off
    #: (``--no-analysis``), those fields are ``None`` and no figure is drawn
    analysis: bool = True
    #: the two states the figure's contour and phase panels show (``--slice i,j``), others at 0
    figure_slice: list = field(default_factory=lambda: [0, 1])
    #: torch threads for the run; 0 = one per core. 1 by default: two threads beside another busy
    #: process are several times slower than one (measured in docs/guide.md, "Threads")
    threads: int = 1
    #: user modules imported before names are resolved (``--import``, ``NLC_IMPORT``)
    imports: list = field(default_factory=list)

    def validate(self) -> "RunConfig":
        self.loss.validate()
        self.loop.validate()
        _integer("seed", self.seed, minimum=0)
        _integer("threads", self.threads, minimum=0)
        sl = self.figure_slice
        if not (isinstance(sl, (list, tuple)) and len(sl) == 2 and all(isinstance(k, int) and not isinstance(k, bool)
                                                                      and k >= 0 for k in sl) and sl[0] != sl[1]):
            raise ConfigError(f"figure_slice must be two different state indices like [0, 1] (--slice 0,1), got {sl!r}")
        if not isinstance(self.imports, (list, tuple)) or not all(isinstance(m, str) and m for m in self.imports):
            raise ConfigError(f"imports must be a list of module names or .py paths, got {self.imports!r}")
        if self.verifier not in ("interval", "dreal", "none"):
            raise ConfigError(f"verifier must be 'interval', 'dreal' or 'none', got {self.verifier!r}")
        _integer("verify_max_boxes", self.verify_max_boxes, minimum=1)
        if self.verify_coordinates not in ("auto", "state", "whitened"):
            raise ConfigError(f"verify_coordinates must be 'auto', 'state' or 'whitened', got {self.verify_coordinates!r}")
        if not isinstance(self.verify_relaxation, str) or not self.verify_relaxation:
            raise ConfigError(f"verify_relaxation must be a relaxation's name, got {self.verify_relaxation!r}")
        if self.verify_branching not in ("widest", "sensitivity"):
            raise ConfigError(f"verify_branching must be 'widest' or 'sensitivity', got {self.verify_branching!r}")
        _integer("verify_fill", self.verify_fill, minimum=0)
        if self.verify_time_limit is not None:
            _number("verify_time_limit", self.verify_time_limit, minimum=0.0, strict=True)
        if not isinstance(self.analysis, bool) or not isinstance(self.figures, bool):
            raise ConfigError(f"analysis and figures must be true or false, got {self.analysis!r}, {self.figures!r}")
        if self.dtype not in ("float32", "float64"):
            raise ConfigError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if not isinstance(self.device, str) or not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ConfigError(f"device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "RunConfig":
        return _build(cls, data, "").validate()

    def replace(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, **changes)


def _number(name, value, minimum=None, strict=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if minimum is not None and (value < minimum or (strict and value == minimum)):
        raise ConfigError(f"{name} must be {'>' if strict else '>='} {minimum}, got {value!r}")


def _integer(name, value, minimum=None):
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name} must be >= {minimum}, got {value!r}")


def _build(cls, data: Any, prefix: str):
    if cls is ComponentConfig:
        if isinstance(data, str):
            return ComponentConfig(data)
        if not isinstance(data, dict) or "name" not in data:
            raise ConfigError(f"{prefix.rstrip('.')} must be a name or {{'name': ..., 'params': {{...}}}}, got {data!r}")
        extra = set(data) - {"name", "params"}
        if extra:
            raise ConfigError(f"{prefix.rstrip('.')} has unknown key(s) {sorted(extra)}; expected 'name' and 'params'")
        params = data.get("params", {}) or {}
        if not isinstance(params, dict):
            raise ConfigError(f"{prefix}params must be a mapping, got {params!r}")
        return ComponentConfig(str(data["name"]), dict(params))
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a mapping, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in known:
            close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.5)
            hint = f" Did you mean '{prefix}{close[0]}'?" if close else ""
            raise ConfigError(f"unknown config key '{prefix}{key}'.{hint} Valid keys: {', '.join(known)}")
        ftype = known[key].type
        sub = {"ComponentConfig": ComponentConfig, "LossConfig": LossConfig, "LoopConfig": LoopConfig}.get(
            ftype if isinstance(ftype, str) else getattr(ftype, "__name__", ""))
        if sub is not None:
            kwargs[key] = _build(sub, value, f"{prefix}{key}.")
        else:
            default = known[key].default
            if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if isinstance(default, (bool, int, float, str)) and not isinstance(value, type(default)):
                raise ConfigError(f"{prefix}{key} must be of type {type(default).__name__}, got {value!r}")
            kwargs[key] = value
    return cls(**kwargs)


def apply_setting(data: dict, item: str) -> dict:
    """Apply one ``KEY=VALUE`` (``--set loop.lr_v=1e-3``) to a config mapping, in place: the key
    is dotted, the value JSON where it parses (a string otherwise); a component given by name
    (``"system": "cartpole"``) becomes ``{"name": ...}`` when a key reaches into it."""
    if not isinstance(item, str) or "=" not in item:
        raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
    dotted, value = item.split("=", 1)
    try:
        value = json.loads(value)
    except json.JSONDecodeError:
        pass
    keys = dotted.split(".")
    d = data
    for k in keys[:-1]:
        cur = d.get(k)
        if isinstance(cur, str):
            cur = {"name": cur}
        d[k] = cur if isinstance(cur, dict) else {}
        d = d[k]
    d[keys[-1]] = value
    return data
