"""The learner/falsifier loop: ``synthesise(config) -> RunResult`` (what the CLI calls).

Each iteration trains V and the controller for ``steps_per_iteration`` Adam steps on the data
set, runs the falsifier on the region (box minus the ball of ``exclude_radius``), and adds its
counterexamples plus jittered copies (Fossil-style) to the data. When the falsifier comes back
clean, a final check with ``final_check_factor`` times its budget decides: clean again ends the
loop as ``falsifier_clean`` — nothing proved yet — and the verifier (``nlc.certify``) runs:
``certified`` when it proves the certificate, its counterexamples back into the data when it
refutes it (and iterations remain), ``unknown`` when it can do neither in its time limit.
A checkpoint is written atomically after every iteration, so ``resume`` continues a killed run.
"""
from __future__ import annotations

import copy
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

import falsifiers
import systems
from . import analysis, controllers, vnets
from .certify import certify
from .config import ConfigError, RunConfig

__all__ = ["synthesise", "RunResult", "TrainingDiverged", "build", "load_run", "detect", "lyapunov_risk", "Interrupted"]

FORMAT_VERSION = 1
SIM_TIME = 50.0  # seconds of simulated closed loop for the converged fraction (slow decays need it)


class TrainingDiverged(RuntimeError):
    """The loss or the parameters became NaN/Inf; the last good checkpoint is kept."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run; the checkpoint of the last finished iteration is on disk."""

    def __init__(self, run_dir):
        super().__init__(f"interrupted; resume with: python -m nlc.run --resume {run_dir}")
        self.run_dir = run_dir


@dataclass
class RunResult:
    run_dir: Path
    summary: dict
    history: list
    system: object = field(repr=False)
    vnet: object = field(repr=False)
    controller: object = field(repr=False)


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


def lyapunov_risk(system, vnet, ctrl, x, config: RunConfig, canonical: bool):
    """The empirical Lyapunov risk on ``x: (N, n)``.

    Reduced (eq. 5, with margin and decay rate): ``mean relu(V' + margin + rate ||x||^2 + decay V)``.
    Canonical (eq. 2): adds ``mean relu(-V) + V(0)^2`` for V not positive definite by construction.
    """
    fx = system.f(x, ctrl(x))
    v, vdot = vnet.value_and_lie(x, fx)
    c = config.loss
    risk = torch.relu(vdot + c.margin + c.margin_rate * (x * x).sum(-1) + c.decay_rate * v).mean()
    if c.lower_bound_rate:
        risk = risk + torch.relu(c.lower_bound_rate * (x * x).sum(-1) - v).mean()
    if canonical:
        v0 = vnet(torch.zeros(1, system.n_states, dtype=x.dtype, device=x.device))
        risk = risk + torch.relu(-v).mean() + (v0 * v0).sum()
    return risk


def pretrain_v(system, vnet, ctrl, config: RunConfig, gen: torch.Generator) -> float:
    """Fit V by MSE to a quadratic before the loop (Wei et al. 2023 fit 0.1 ||x||^2).

    ``pretrain_target="lqr"``: ``x^T P x`` with ``P`` the LMI Lyapunov matrix of the closed
    loop linearised at the origin (``nlc.lqr.lyapunov_lmi``), scaled to ``max = 1`` on the
    box corners; ``"norm"``: ``0.1 ||x||^2``. Returns the final MSE.
    """
    import numpy as np
    from .lqr import lyapunov_lmi

    dtype = next(vnet.parameters()).dtype
    if config.loop.pretrain_target == "lqr":
        x0 = torch.zeros(system.n_states, dtype=torch.float64)
        c64 = copy.deepcopy(ctrl).double()
        A = torch.autograd.functional.jacobian(lambda z: system.f(z, c64(z)), x0).numpy()
        try:
            P = lyapunov_lmi(A)
        except Exception:  # the linearised closed loop is not Hurwitz: fall back to the norm
            P = 0.1 * np.eye(system.n_states)
        corner = np.array(system.domain.upper)
        P = P / max(float(corner @ P @ corner), 1e-12)
    else:
        P = 0.1 * np.eye(system.n_states)
    P = torch.tensor(P, dtype=dtype)
    if config.loop.pretrain_target.startswith("field:"):
        from .fields import field
        if system.n_states != 2:
            raise ConfigError(f"pretrain_target {config.loop.pretrain_target} needs 2 states, the system has {system.n_states}")
        target = field(config.loop.pretrain_target.split(":", 1)[1])
    else:
        target = lambda x: ((x @ P) * x).sum(-1)
    opt = torch.optim.Adam(vnet.parameters(), lr=config.loop.lr_v if not config.loop.pretrain_target.startswith("field:") else 5e-3)
    err = float("nan")
    for _ in range(config.loop.pretrain_steps):
        x = system.domain.sample(config.loop.batch_size, gen, dtype=dtype)
        loss = ((vnet(x) - target(x)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        err = float(loss.detach())
    return err


def _grad_norm(params) -> float:
    sq = [p.grad.detach().pow(2).sum() for p in params if p.grad is not None]
    return float(torch.stack(sq).sum().sqrt()) if sq else 0.0


def _atomic_save(obj, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


RUN_FILES = ("config.json", "vnet.pt", "controller.pt")


def load_run(run_dir) -> tuple:
    """``(config, system, vnet, controller)`` of a finished run directory, on the CPU.

    Raises ``FileNotFoundError`` naming the first of :data:`RUN_FILES` that is missing."""
    d = Path(run_dir)
    for f in RUN_FILES:
        if not (d / f).is_file():
            raise FileNotFoundError(f"{d} is not a finished run directory (no {f}); run python -m nlc.run first")
    config = RunConfig.from_dict(json.loads((d / "config.json").read_text())).replace(device="cpu")
    system, vnet, ctrl, _ = build(config)
    vnet.load_state_dict(torch.load(d / "vnet.pt", map_location="cpu"))
    ctrl.load_state_dict(torch.load(d / "controller.pt", map_location="cpu"))
    return config, system, vnet, ctrl


def _atomic_write_text(text: str, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _budget_param(falsifier) -> str | None:
    for key in ("n_starts", "n_samples"):
        if hasattr(falsifier, key):
            return key
    return None


def _stronger(config: RunConfig, falsifier):
    key = _budget_param(falsifier)
    if key is None:
        return falsifier
    params = {**config.falsifier.params, key: getattr(falsifier, key) * config.loop.final_check_factor}
    return falsifiers.make(config.falsifier.name, **params)


def _new_run_dir(config: RunConfig) -> Path:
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


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.t0 = total, bool(enabled) and sys.stderr.isatty(), time.time()

    def update(self, i: int, text: str):
        if not self.enabled:
            return
        width = 24
        done = int(width * i / max(self.total, 1))
        sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{self.total} {text} "
                         f"{time.time() - self.t0:6.1f}s ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def synthesise(config: RunConfig | dict | None = None, *, resume: str | os.PathLike | None = None,
               run_dir: str | os.PathLike | None = None, progress: bool = True,
               stop_after: int | None = None) -> RunResult:
    """Run the learner/falsifier loop and write a run directory.

    Arguments:
        config: a :class:`RunConfig` or a mapping for ``RunConfig.from_dict``.
        resume: a run directory to continue from its last checkpoint (``config`` is then read
            from it and must be ``None``).
        run_dir: where to write (default: a new folder under ``config.out``).
        progress: show a progress bar on a terminal.
        stop_after: end after this many iterations of this call (tests use it to simulate a kill).

    Returns:
        :class:`RunResult` with the run directory, ``summary.json``'s content and the history.
    """
    if resume is not None:
        run_path = Path(resume)
        ckpt_path = run_path / "checkpoint.pt"
        if not (run_path / "config.json").is_file() or not ckpt_path.is_file():
            raise ConfigError(f"--resume {run_path}: expected a run directory with config.json and checkpoint.pt")
        config = RunConfig.from_dict(json.loads((run_path / "config.json").read_text()))
        state = torch.load(ckpt_path, weights_only=False)
        if state.get("format") != FORMAT_VERSION:
            raise ConfigError(f"{ckpt_path} has checkpoint format {state.get('format')}, expected {FORMAT_VERSION}")
    else:
        if config is None:
            config = RunConfig()
        elif isinstance(config, dict):
            config = RunConfig.from_dict(config)
        else:
            config.validate()
        state = None
    if config.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {config.device!r} was asked for but torch.cuda.is_available() is False; "
                          "use --device cpu or install a CUDA build of torch")
    from systems.registry import UnknownNameError
    from .trainers import check_name
    try:
        check_name(config.trainer.name)
    except UnknownNameError as e:
        raise ConfigError(str(e)) from None
    if config.trainer.name != "cegis":
        if resume is not None:
            raise ConfigError("--resume continues cegis runs only; re-run the recipe instead")
    elif config.trainer.params:
        raise ConfigError(f"trainer 'cegis' takes its settings from loop.*, got trainer.params {config.trainer.params}")

    system, vnet, ctrl, falsifier = build(config)
    missing = falsifier.unavailable_reason()
    if missing:
        raise RuntimeError(f"falsifier {config.falsifier.name!r} is unavailable: {missing}")
    if config.verifier == "dreal":
        missing = falsifiers.make("dreal").unavailable_reason()
        if missing:
            raise RuntimeError(f"verifier 'dreal' is unavailable: {missing}")
    region = falsifiers.Region(system.domain, config.loop.exclude_radius)
    canonical = config.loss.kind == "canonical" or (config.loss.kind == "auto" and not vnet.positive_definite)
    condition = falsifiers.Condition(config.loss.margin, config.loss.margin_rate, check_positivity=canonical)
    dtype, device = getattr(torch, config.dtype), config.device
    opt = torch.optim.Adam([{"params": [p for p in vnet.parameters() if p.requires_grad], "lr": config.loop.lr_v},
                            {"params": [p for p in ctrl.parameters() if p.requires_grad], "lr": config.loop.lr_u}])
    gen = torch.Generator().manual_seed(config.seed)
    lo, hi = system.domain.tensors(dtype)
    width = hi - lo

    if state is None:
        run_path = Path(run_dir) if run_dir is not None else _new_run_dir(config)
        run_path.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(json.dumps(config.to_dict(), indent=2), run_path / "config.json")
        if config.loop.pretrain_steps and config.trainer.name == "cegis":  # recipes pre-train their own way
            pretrain_v(system, vnet, ctrl, config, gen)
        data = region.sample(config.loop.n_initial, gen, dtype=dtype)
        history, start, warm, t_used, status = [], 0, None, 0.0, None
        certificate = None
    else:
        vnet.load_state_dict(state["vnet"])
        ctrl.load_state_dict(state["controller"])
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        data, history, start, warm = state["data"], state["history"], state["iteration"], state["warm"]
        t_used, status = state["wall_time_s"], state["status"]
        certificate = state.get("certificate")

    def checkpoint(iteration, status):
        _atomic_save({"format": FORMAT_VERSION, "vnet": vnet.state_dict(), "controller": ctrl.state_dict(),
                      "optimizer": opt.state_dict(), "generator": gen.get_state(), "torch_rng": torch.get_rng_state(),
                      "data": data, "history": history, "iteration": iteration, "warm": warm,
                      "wall_time_s": t_used, "status": status, "certificate": certificate},
                     run_path / "checkpoint.pt")
        _write_history(history, run_path / "history.csv")

    if config.trainer.name != "cegis":
        return _run_recipe(config, system, vnet, ctrl, falsifier, region, condition, gen, run_path, progress)

    bar = _Progress(config.loop.iterations, progress)
    t_start = time.perf_counter() - t_used
    it = start
    try:
        while status is None and it < config.loop.iterations:
            if stop_after is not None and it - start >= stop_after:
                break
            t_iter = time.perf_counter()
            losses, gv, gu = [], [], []
            for _ in range(config.loop.steps_per_iteration):
                idx = torch.randint(0, len(data), (min(config.loop.batch_size, len(data)),), generator=gen)
                x = data[idx].to(device)
                loss = lyapunov_risk(system, vnet, ctrl, x, config, canonical)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                gv.append(_grad_norm(vnet.parameters()))
                gu.append(_grad_norm(ctrl.parameters()))
                torch.nn.utils.clip_grad_norm_(list(vnet.parameters()) + list(ctrl.parameters()), config.loop.grad_clip)
                loss_value = float(loss.detach())
                if not math.isfinite(loss_value) or not all(math.isfinite(g) for g in (gv[-1], gu[-1])):
                    raise TrainingDiverged(
                        f"the loss became {loss_value} at iteration {it}; the last good checkpoint "
                        f"(iteration {it - 1 if it else 'none'}) is in {run_path}. Lower loop.lr_v / loop.lr_u.")
                opt.step()
                losses.append(loss_value)
            problem = falsifiers.Problem(system, vnet, ctrl, region, condition, seed=config.seed * 100_003 + it)
            result = falsifier(problem, warm)
            final_check = False
            if not result.found and result.status != falsifiers.Status.UNAVAILABLE:
                final_check = True
                problem.seed += 7919
                result = _stronger(config, falsifier)(problem, warm)
            if result.status == falsifiers.Status.UNAVAILABLE:
                raise RuntimeError(f"falsifier {config.falsifier.name!r} is unavailable: {result.message}")
            pts = result.points.detach().to("cpu", dtype)
            at = _at_counterexamples(system, vnet, ctrl, pts)
            if len(pts):
                copies = [pts] + [pts + config.loop.jitter_scale * width * torch.randn(pts.shape, generator=gen, dtype=dtype)
                                  for _ in range(config.loop.jitter_copies)]
                new = region.project(torch.cat(copies))
                data = torch.cat([data, new])[-config.loop.max_data:]
                warm = pts
            else:
                warm = None
            history.append({"iteration": it, "loss": sum(losses) / len(losses), "final_loss": losses[-1],
                            "n_counterexamples": len(pts),
                            "worst_violation": float(result.violations.max()) if len(pts) else None,
                            "grad_norm_v": gv[-1], "grad_norm_u": gu[-1],
                            "grad_norm_v_mean": sum(gv) / len(gv), "grad_norm_u_mean": sum(gu) / len(gu),
                            "cex_grad_v_norm": at[0], "cex_f_norm": at[1],
                            "falsifier_status": str(result.status), "final_check": final_check,
                            "evaluations": result.stats.get("evaluations"),
                            "data_size": len(data), "wall_time_s": time.perf_counter() - t_iter})
            it += 1
            if not len(pts):
                status = "falsifier_clean"
                if config.verifier != "none":
                    cert = _certify(config, system, vnet, ctrl)
                    history[-1]["verifier_status"] = cert.status
                    history[-1]["verifier_boxes"] = cert.boxes
                    history[-1]["verifier_time_s"] = cert.wall_time_s
                    certificate = cert.as_dict()
                    if cert.certified:
                        status = "certified"
                    elif cert.counterexamples is not None and len(cert.counterexamples) and it < config.loop.iterations:
                        new = cert.counterexamples.to(dtype)
                        history[-1]["verifier_counterexamples"] = len(new)
                        data = add_verifier_counterexamples(data, new, region, config.loop.max_data)
                        warm, status = new, None
                    else:
                        status = cert.status if cert.status == "counterexamples" else "unknown"
            t_used = time.perf_counter() - t_start
            checkpoint(it, status)
            bar.update(it, f"loss {history[-1]['loss']:.3g} cex {len(pts)}")
    except KeyboardInterrupt:
        bar.close()
        raise Interrupted(run_path) from None
    bar.close()
    if status is None and it < config.loop.iterations:  # stop_after: leave it resumable
        return RunResult(run_path, {"status": "incomplete", "iterations": it}, history, system, vnet, ctrl)
    if status is None:
        status = "stalled" if _stall_signature(history)["stalled"] else "budget_exhausted"
    checkpoint(it, status)
    return _finish(config, system, vnet, ctrl, history, status, t_used, run_path, certificate,
                   _stall_signature(history))


def _finish(config, system, vnet, ctrl, history, status, wall, run_path, certificate, stall) -> RunResult:
    level = certificate["level"] if certificate and certificate.get("certified") else None
    summary = _summarise(config, system, vnet, ctrl, history, status, wall, run_path, stall, level)
    summary["certified"] = status == "certified"
    summary["certificate"] = certificate
    if certificate is not None:
        summary.update({"certified_level": certificate["level"], "certified_area_fraction": certificate["area_fraction"],
                        "verifier_boxes": certificate["boxes"], "verifier_time_s": certificate["wall_time_s"]})
    _write_history(history, run_path / "history.csv")
    _atomic_write_text(json.dumps(summary, indent=2), run_path / "summary.json")
    torch.save(vnet.state_dict(), run_path / "vnet.pt")
    torch.save(ctrl.state_dict(), run_path / "controller.pt")
    return RunResult(run_path, summary, history, system, vnet, ctrl)


def add_verifier_counterexamples(data: torch.Tensor, points: torch.Tensor, region, max_data: int) -> torch.Tensor:
    """The verifier's counterexamples go back into the training data where they are: onto the
    box, but not pushed out of the falsifier's excluded ball. The verifier checks down to its
    local certificate's radius, so its points may lie inside that ball; moved to the ball's
    edge they would no longer be violations, and training could never remove them."""
    return torch.cat([data, region.domain.project(points)])[-max_data:]


def _certify(config, system, vnet, ctrl):
    annulus = None
    if config.verifier == "dreal":
        annulus = falsifiers.make("dreal", **({"timeout": config.verify_time_limit} if config.verify_time_limit else {}))
    return certify(system, vnet, ctrl, time_limit=config.verify_time_limit, max_boxes=config.verify_max_boxes,
                   annulus_verifier=annulus)


def _run_recipe(config, system, vnet, ctrl, falsifier, region, condition, gen, run_path, progress) -> RunResult:
    """A recipe of ``nlc.trainers``, then the same final falsifier check and verifier as cegis."""
    from .trainers import TRAINERS

    t0 = time.perf_counter()
    bar = _Progress(config.trainer.params.get("outer", config.trainer.params.get("epochs", 200)), progress)
    history = TRAINERS.make(config.trainer.name, system, vnet, ctrl, gen, progress=bar.update, **config.trainer.params)
    bar.close()
    problem = falsifiers.Problem(system, vnet, ctrl, region, condition, seed=config.seed * 100_003 + 1)
    final = _stronger(config, falsifier)(problem)
    n_cex = len(final.points)
    history[-1]["n_counterexamples"] = n_cex
    history[-1]["worst_violation"] = float(final.violations.max()) if n_cex else None
    certificate, status = None, None
    if n_cex == 0:
        status = "falsifier_clean"
        if config.verifier != "none":
            cert = _certify(config, system, vnet, ctrl)
            certificate = cert.as_dict()
            status = "certified" if cert.certified else ("counterexamples" if cert.status == "counterexamples" else "unknown")
    gmax = max(h["grad_norm"] for h in history) or 1.0
    ratio = history[-1]["grad_norm"] / gmax
    zero_loss = history[-1]["final_loss"] == 0.0
    stall = {"stalled": bool(n_cex and (ratio < 0.05 or zero_loss)), "persisting_rounds": None,
             "grad_ratio": ratio, "zero_loss_with_counterexamples": bool(n_cex and zero_loss)}
    if status is None:
        status = "stalled" if stall["stalled"] else "counterexamples"
    return _finish(config, system, vnet, ctrl, history, status, time.perf_counter() - t0, run_path, certificate, stall)


def _at_counterexamples(system, vnet, ctrl, pts):
    if not len(pts):
        return None, None
    _, g = vnet.value_and_grad(pts)
    with torch.no_grad():
        fx = system.f(pts, ctrl(pts))
    return float(g.norm(dim=-1).mean()), float(fx.norm(dim=-1).mean())


def _stall_signature(history: list, window: int = 5) -> dict:
    """Counterexamples in every one of the last ``window`` rounds while the loss gradient has
    collapsed (< 5% of its largest value), or a zero loss while counterexamples persist."""
    if not history:
        return {"stalled": False, "persisting_rounds": 0, "grad_ratio": None}
    tail = history[-window:]
    persisting = all(h["n_counterexamples"] > 0 for h in tail) and len(tail) == window
    gmax = max(h["grad_norm_v_mean"] + h["grad_norm_u_mean"] for h in history) or 1.0
    ratio = (tail[-1]["grad_norm_v_mean"] + tail[-1]["grad_norm_u_mean"]) / gmax
    zero_loss = tail[-1]["final_loss"] == 0.0
    k = 0
    for h in reversed(history):
        if h["n_counterexamples"] == 0:
            break
        k += 1
    return {"stalled": bool(persisting and (ratio < 0.05 or zero_loss)), "persisting_rounds": k,
            "grad_ratio": ratio, "zero_loss_with_counterexamples": bool(persisting and zero_loss)}


def initial_states(system, per_axis: int = 6, fraction: float = 0.8) -> torch.Tensor:
    """The paper's 36 initial states: a 6 x 6 grid of ``[-0.8, 0.8]^2`` (scaled to the domain);
    36 points on a line for n = 1; 36 seeded uniform points of the scaled box for n >= 3."""
    lo, hi = system.domain.tensors()
    box = systems.Box(tuple((fraction * lo).tolist()), tuple((fraction * hi).tolist()))
    if system.n_states == 2:
        return box.grid(per_axis)
    if system.n_states == 1:
        return box.grid(per_axis * per_axis)
    return box.sample(per_axis * per_axis, torch.Generator().manual_seed(0))


def detect(config, system, vnet, ctrl):
    """``(spurious equilibria of the closed loop, critical points of V away from 0)`` of a trained
    run, as every summary reports them (critical points only for n <= 2)."""
    eqs = analysis.closed_loop_equilibria(system, ctrl, exclude_radius=1e-3, starts_per_axis=15)
    crit = analysis.critical_points(vnet, system.domain, exclude_radius=config.loop.exclude_radius / 2,
                                    starts_per_axis=15) if system.n_states <= 2 else []
    return eqs, crit


def _summarise(config, system, vnet, ctrl, history, status, wall, run_path, stall, certified_level=None) -> dict:
    eqs, crit = detect(config, system, vnet, ctrl)
    x0 = initial_states(system).to(next(ctrl.parameters()).dtype)
    traj = analysis.simulate(system, ctrl, x0, t_final=SIM_TIME, dt=0.01)
    level, area = analysis.estimate_roa_level(vnet, system, ctrl, n_samples=50_000,
                                              exclude_radius=config.loop.exclude_radius)
    summary = {
        "status": status, "iterations": len(history), "wall_time_s": wall,
        "final_loss": history[-1]["final_loss"] if history else None,
        "counterexamples_per_iteration": [h.get("n_counterexamples") for h in history],
        "trainer": config.trainer.name,
        "spurious_equilibria": [p.as_dict() for p in eqs],
        "critical_points": [p.as_dict() for p in crit],
        "converged_fraction": traj.converged_fraction,
        "n_trajectories": int(len(x0)),
        "roa_level_estimate": level if math.isfinite(level) else None,
        "roa_area_fraction_estimate": area,
        "stall_signature": stall,
        "vnet_structurally_positive_definite": vnet.positive_definite,
        "vnet_structurally_single_critical_point": vnet.single_critical_point,
        "seed": config.seed,
    }
    if config.figures:
        from .plots import fig4
        summary["figures"] = [str(p.name) for p in fig4(system, vnet, ctrl, traj, crit, eqs, run_path,
                                                      exclude_radius=config.loop.exclude_radius,
                                                      certified_level=certified_level)]
    return summary


def _write_history(history: list, path: Path):
    if not history:
        return
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        keys = list(dict.fromkeys(k for h in history for k in h))  # later rows may add verifier columns
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(history)
    os.replace(tmp, path)
