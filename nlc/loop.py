"""The learner/falsifier loop: ``synthesise(config) -> RunResult`` (what the CLI calls).

Each iteration trains V and the controller for ``steps_per_iteration`` Adam steps on the data
set, runs the falsifier on the region (box minus the ball of ``exclude_radius``), and adds its
counterexamples plus jittered copies (Fossil-style) to the data. When the falsifier comes back
clean, a final check with ``final_check_factor`` times its budget decides: clean again ends the
loop as ``falsifier_clean`` — nothing proved yet — and the verifier (``nlc.certify``) runs:
``certified`` when it proves the certificate, its counterexamples back into the data when it
refutes it (and iterations remain). A certificate held below a top level where the verifier
found ``V' >= 0`` is kept, its points go into the data, and the loop goes on while iterations and
verifications remain; the run ends with the networks of the largest set certified. When its box budget ends with boxes undecided, their centres
go into the data and the loop goes on while iterations remain and the risk there is positive
(a zero risk gives no gradient: the run ends ``unknown``).
A checkpoint is written atomically after every iteration, so ``resume`` continues a killed run.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

import falsifiers
from falsifiers.dreal import SolverUnavailable
from falsifiers.verify import relaxation_named
from nlc_registry import ParameterError, RunFailure, UnknownNameError
from .certificate import certify
from .components import build, resolve_controller, saved_controller
from .config import ConfigError, RunConfig
from .errors import Interrupted, TrainingDiverged
from .report import at_counterexamples, detect, initial_states, provenance, stall_signature, summarise
from .optim import Adam, clip_grad_norm
from .risk import lyapunov_risk, origin_risk, origin_states, pretrain_v
from .trainers import REFINED, TRAINERS, check_name
from .rundir import (FORMAT_VERSION, RUN_FILES, atomic_save, atomic_write_text, load_run, new_run_dir,
                     write_history)

# the loop's public names; build, load_run, detect, lyapunov_risk and the exceptions live in the
# modules imported above and are re-exported here for the callers that know them from nlc.loop
_LOG = logging.getLogger("nlc")

__all__ = ["synthesise", "RunResult", "LoopState", "after_verification", "add_verifier_counterexamples", "TrainingDiverged", "Interrupted", "build",
           "load_run", "detect", "initial_states", "lyapunov_risk", "RUN_FILES"]

@dataclass
class RunResult:
    run_dir: Path
    summary: dict
    history: list
    system: object = field(repr=False)
    vnet: object = field(repr=False)
    controller: object = field(repr=False)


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


class _Progress:
    """A bar on a terminal; one ``logging`` line per update otherwise (logger ``nlc``)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.t0 = total, time.time()
        self.tty = bool(enabled) and sys.stderr.isatty()
        self.log = bool(enabled) and not self.tty
        self.last = 0

    def update(self, i: int, text: str):
        self.last = i
        if self.log:
            _LOG.info("iteration %d/%d: %s (%.1f s)", i, self.total, text, time.time() - self.t0)
        if not self.tty:
            return
        width = 24
        done = int(width * i / max(self.total, 1))
        sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {i}/{self.total} {text} "
                         f"{time.time() - self.t0:6.1f}s ")
        sys.stderr.flush()

    def phase(self, text: str):
        """A step between iterations (pre-training, the final check, verification)."""
        if self.log:
            _LOG.info("%s (%.1f s)", text, time.time() - self.t0)
        elif self.tty:
            sys.stderr.write(f"\r{text} ... {time.time() - self.t0:6.1f}s" + " " * 20)
            sys.stderr.flush()

    def close(self, stopped_at: int | None = None):
        if stopped_at is not None and stopped_at < self.total:
            self.total = stopped_at  # the bar ends where the run stopped, not at the budget
            if self.tty:
                self.update(stopped_at, "stopped")
        if self.tty:
            sys.stderr.write("\n")


def synthesise(config: RunConfig | dict | None = None, *, resume: str | os.PathLike | None = None,
               run_dir: str | os.PathLike | None = None, progress: bool = True,
               stop_after: int | None = None, iterations: int | None = None) -> RunResult:
    """Run the learner/falsifier loop and write a run directory.

    Arguments:
        config: a :class:`RunConfig` or a mapping for ``RunConfig.from_dict``.
        resume: a run directory to continue from its last checkpoint (``config`` is then read
            from it and must be ``None``).
        run_dir: where to write (default: a new folder under ``config.out``).
        progress: show a progress bar on a terminal.
        stop_after: end after this many iterations of this call (tests use it to simulate a kill).
        iterations: with ``resume``, continue a finished (uncertified) run up to this many
            iterations in all; its ``config.json`` is updated to say so.

    Returns:
        :class:`RunResult` with the run directory, ``summary.json``'s content and the history.
    """
    config, state = _resolve(config, resume, iterations)
    previous = torch.get_num_threads()
    torch.set_num_threads(config.threads or os.cpu_count() or 1)
    try:
        return _synthesise(config, state, resume, run_dir, progress, stop_after)
    finally:
        torch.set_num_threads(previous)


def _resolve(config, resume, iterations=None):
    """The run's config and, for ``resume``, its checkpoint state (extended to ``iterations``)."""
    if resume is not None:
        run_path = Path(resume)
        ckpt_path = run_path / "checkpoint.pt"
        if not (run_path / "config.json").is_file() or not ckpt_path.is_file():
            raise ConfigError(f"--resume {run_path}: expected a run directory with config.json and checkpoint.pt")
        config = saved_controller(RunConfig.from_dict(json.loads((run_path / "config.json").read_text())))
        state = torch.load(ckpt_path, weights_only=False)
        if state.get("format") != FORMAT_VERSION:
            raise ConfigError(f"{ckpt_path} has checkpoint format {state.get('format')}, expected {FORMAT_VERSION}")
        if iterations is not None:
            done = state["iteration"]
            if state["status"] == "certified":
                raise ConfigError(f"--resume {run_path}: the run is certified already; re-verify it with "
                                  f"python -m nlc.verify {run_path}")
            if not (isinstance(iterations, int) and iterations > done):
                raise ConfigError(f"--iterations {iterations} on --resume must exceed the {done} iterations done")
            config = config.replace(loop=dataclasses.replace(config.loop, iterations=iterations))
            state = {**state, "status": None}  # a finished run goes on from its last checkpoint
            atomic_write_text(json.dumps(config.to_dict(), indent=2), run_path / "config.json")
    else:
        if config is None:
            config = RunConfig()
        elif isinstance(config, dict):
            config = RunConfig.from_dict(config)
        else:
            config.validate()
        state = None
    return config, state


@dataclass
class LoopState:
    """What the cegis loop carries from one iteration to the next; its checkpoint is this plus
    the networks, the optimiser and the random generators (:meth:`to_checkpoint`)."""

    data: torch.Tensor
    history: list = field(default_factory=list)
    iteration: int = 0
    warm: torch.Tensor | None = None
    wall_time_s: float = 0.0
    status: str | None = None
    certificate: dict | None = None
    best: dict | None = None

    def to_checkpoint(self, vnet, ctrl, opt, gen) -> dict:
        return {"format": FORMAT_VERSION, "vnet": vnet.state_dict(), "controller": ctrl.state_dict(),
                "optimizer": opt.state_dict(), "generator": gen.get_state(), "torch_rng": torch.get_rng_state(),
                "data": self.data, "history": self.history, "iteration": self.iteration, "warm": self.warm,
                "wall_time_s": self.wall_time_s, "status": self.status, "certificate": self.certificate,
                "best": self.best}

    @classmethod
    def from_checkpoint(cls, ckpt: dict, vnet, ctrl, opt, gen) -> "LoopState":
        """The state of ``ckpt`` (:meth:`to_checkpoint`), with the networks, the optimiser and
        the generators restored from it."""
        vnet.load_state_dict(ckpt["vnet"])
        ctrl.load_state_dict(ckpt["controller"])
        opt.load_state_dict(ckpt["optimizer"])
        gen.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["torch_rng"])
        return cls(ckpt["data"], ckpt["history"], ckpt["iteration"], ckpt["warm"], ckpt["wall_time_s"],
                   ckpt["status"], ckpt.get("certificate"), ckpt.get("best"))


def after_verification(status: str, certified: bool, has_points: bool, again: bool, learnable) -> tuple:
    """What the loop does with a verdict: ``(run status or None to go on, what goes into the data)``.

    Arguments:
        status, certified: the certificate's ``status`` and ``certified``.
        has_points: it holds points with ``V' >= 0`` (a refutation, or a certificate held below them).
        again: iterations and verifications remain.
        learnable: ``() -> bool``, whether the undecided boxes give training a positive risk
            (called only when it matters).

    Returns ``(None, "counterexamples")``: train on the verifier's points and go on;
    ``("certified", None)``; ``(None, "undecided")``: train on the undecided boxes' centres and go
    on; ``("counterexamples" | "unknown", None)``: the run ends there."""
    if has_points and again:
        return None, "counterexamples"
    if certified:
        return "certified", None
    if status == "unknown" and again and learnable():
        return None, "undecided"
    return ("counterexamples" if status == "counterexamples" else "unknown"), None


def _check_recipe_settings(trainer):
    """A recipe's unknown settings (and, for ``zubov``, values out of range) as one ConfigError,
    before a run directory is written."""
    try:
        TRAINERS.check_params(trainer.name, trainer.params, positional=4)  # system, vnet, ctrl, gen
        if trainer.name == "zubov":
            from .zubov import check_settings
            check_settings(**trainer.params)
    except ParameterError as e:
        raise ConfigError(str(e)) from None


def _checked_components(config, resume):
    """The config with its controller resolved, and the built components, after every check
    that needs no training: bad input fails here, before a run directory is written."""
    if config.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {config.device!r} was asked for but torch.cuda.is_available() is False; "
                          "use --device cpu or install a CUDA build of torch")
    try:
        check_name(config.trainer.name)
    except UnknownNameError as e:
        raise ConfigError(str(e)) from None
    if config.trainer.name != "cegis":
        if resume is not None:
            raise ConfigError("--resume continues cegis runs only; re-run the recipe instead")
        _check_recipe_settings(config.trainer)
    elif config.trainer.params:
        raise ConfigError(f"trainer 'cegis' takes its settings from loop.*, got trainer.params {config.trainer.params}")
    config = resolve_controller(config)  # the name it resolves to is what config.json keeps
    system, vnet, ctrl, falsifier = build(config)  # imports the run's modules first
    try:
        relaxation_named(config.verify_relaxation)
    except ParameterError as e:
        raise ConfigError(f"verify_relaxation: {e}") from None
    if system.n_states >= 2 and max(config.figure_slice) >= system.n_states:
        raise ConfigError(f"--slice {config.figure_slice[0]},{config.figure_slice[1]}: {system.name} has states "
                          f"0..{system.n_states - 1} ({', '.join(system.state_names) or 'unnamed'}); name two of them")
    missing = falsifier.unavailable_reason()
    if missing:
        raise SolverUnavailable(f"falsifier {config.falsifier.name!r} is unavailable: {missing}")
    if config.verifier == "dreal":
        missing = falsifiers.make("dreal").unavailable_reason()
        if missing:
            raise SolverUnavailable(f"verifier 'dreal' is unavailable: {missing}")
    return config, system, vnet, ctrl, falsifier


def _new_run_path(config, run_dir) -> Path:
    try:
        run_path = Path(run_dir) if run_dir is not None else new_run_dir(config)
        run_path.mkdir(parents=True, exist_ok=True)
        atomic_write_text(json.dumps(config.to_dict(), indent=2), run_path / "config.json")
    except OSError as e:
        raise ConfigError(f"cannot write a run directory under {str(run_dir or config.out)!r}: "
                          f"{e.strerror or e}; choose a writable --out") from None
    return run_path


def _synthesise(config, ckpt, resume, run_dir, progress, stop_after) -> RunResult:
    started = time.time()
    config, system, vnet, ctrl, falsifier = _checked_components(config, resume)
    loop = _Cegis(config, system, vnet, ctrl, falsifier, progress)
    if ckpt is None:
        loop.run_path = _new_run_path(config, run_dir)
        if config.loop.pretrain_steps and config.trainer.name == "cegis":  # recipes pre-train their own way
            loop.bar.phase(f"pre-training V ({config.loop.pretrain_steps} steps)")
            pretrain_v(system, vnet, ctrl, config, loop.gen)
        # drawn for a recipe too, which gets the generator after it (its runs' numbers depend on that)
        state = LoopState(loop.region.sample(config.loop.n_initial, loop.gen, dtype=loop.dtype))
        if config.trainer.name in REFINED:
            t0 = time.perf_counter()
            loop.first_stage()
            state.wall_time_s = time.perf_counter() - t0  # the run's wall time counts the first stage
        elif config.trainer.name != "cegis":
            return _run_recipe(config, system, vnet, ctrl, falsifier, loop.region, loop.condition, loop.gen,
                               loop.run_path, loop.bar, started)
    else:
        loop.run_path = Path(resume)
        state = LoopState.from_checkpoint(ckpt, vnet, ctrl, loop.opt, loop.gen)
    return loop.run(state, stop_after, started)


class _Cegis:
    """The cegis loop over one run's components: what stays fixed while a :class:`LoopState`
    goes from iteration to iteration."""

    def __init__(self, config, system, vnet, ctrl, falsifier, progress):
        self.config, self.system, self.vnet, self.ctrl, self.falsifier = config, system, vnet, ctrl, falsifier
        self.region = falsifiers.Region(system.domain, config.loop.exclude_radius)
        self.canonical = config.loss.kind == "canonical" or (config.loss.kind == "auto" and not vnet.positive_definite)
        self.condition = falsifiers.Condition(config.loss.margin, config.loss.margin_rate,
                                              check_positivity=self.canonical)
        self.dtype, self.device = getattr(torch, config.dtype), config.device
        self.opt = Adam(
            [{"params": [p for p in vnet.parameters() if p.requires_grad], "lr": config.loop.lr_v},
             {"params": [p for p in ctrl.parameters() if p.requires_grad], "lr": config.loop.lr_u}])
        self.gen = torch.Generator().manual_seed(config.seed)
        lo, hi = system.domain.tensors(self.dtype)
        self.width = hi - lo
        self.bar = _Progress(config.loop.iterations if config.trainer.name in ("cegis", *REFINED) else
                             config.trainer.params.get("outer", config.trainer.params.get("epochs", 200)), progress)
        self.run_path = None
        # loop.region = "sublevel": V must decrease only inside {V <= level}, level a fraction of
        # V's minimum on the boundary samples (drawn from the seed alone, so a resumed run sees
        # the same), but never below V's maximum on the sphere of 3x the excluded radius: a V
        # whose sublevel sets shrank into the excluded ball would leave the falsifier nothing to
        # search (an unstable linearisation then passed as falsifier clean)
        # a refined recipe's first stage adds ``outside``: simulated states that do not converge,
        # which the level keeps out of {V <= level} in the same way
        self.boundary = self.ring = self.outside = self.floor = None
        if config.loop.region == "sublevel" or config.trainer.name in REFINED:
            g = torch.Generator().manual_seed(config.seed + 7)
            self.boundary = system.domain.boundary_sample(8192, g, dtype=self.dtype)
            d = torch.randn(1024, system.n_states, generator=g, dtype=self.dtype)
            self.ring = system.domain.project(3 * config.loop.exclude_radius * d / d.norm(dim=-1, keepdim=True))

    def level(self):
        if self.boundary is None:
            return None
        with torch.no_grad():
            above = self.boundary if self.outside is None else torch.cat([self.boundary, self.outside])
            return max(self.config.loop.level_fraction * float(self.vnet(above.to(self.device)).min()),
                       float(self.vnet(self.ring.to(self.device)).max()))

    def first_stage(self):
        """A refined recipe (``zubov``) trains V and the controller before the loop; its history
        goes to ``<recipe>_history.csv``, the states whose simulated trajectories do not converge
        under the trained controller bound the loop's level from above, and the risk's lower
        bound keeps V above ``lower_bound_rate`` times the first stage's V (frozen) instead of
        ``lower_bound_rate ||x||^2``: the decrease term alone is smaller for a smaller V (it is
        positively homogeneous in V), and ``||x||^2`` in a large box's units would set V's shape
        instead of the first stage."""
        from .zubov import OUTSIDE_SAMPLES, outside_points
        name = self.config.trainer.name
        self.bar.phase(f"first stage: {name}")
        history = TRAINERS.make(name, self.system, self.vnet, self.ctrl, self.gen, **self.config.trainer.params)
        write_history(history, self.run_path / f"{name}_history.csv")
        self.floor = copy.deepcopy(self.vnet).requires_grad_(False)
        self.outside = outside_points(self.system, self.ctrl, torch.Generator().manual_seed(self.config.seed + 11),
                                      dtype=self.dtype, **self.config.trainer.params)
        self.bar.phase(f"first stage: {len(self.outside)} of {OUTSIDE_SAMPLES} sampled states do not converge")

    def checkpoint(self, state: LoopState):
        atomic_save(state.to_checkpoint(self.vnet, self.ctrl, self.opt, self.gen), self.run_path / "checkpoint.pt")
        write_history(state.history, self.run_path / "history.csv")

    def run(self, state: LoopState, stop_after, started) -> RunResult:
        config, start = self.config, state.iteration
        t_start = time.perf_counter() - state.wall_time_s
        try:
            while state.status is None and state.iteration < config.loop.iterations:
                if stop_after is not None and state.iteration - start >= stop_after:
                    break
                n_points = self.iterate(state)
                state.wall_time_s = time.perf_counter() - t_start
                self.checkpoint(state)
                self.bar.update(state.iteration, f"loss {state.history[-1]['loss']:.3g} cex {n_points}")
        except KeyboardInterrupt:
            self.bar.close()
            raise Interrupted(self.run_path) from None
        self.bar.close(stopped_at=state.iteration)
        if state.status is None and state.iteration < config.loop.iterations:  # stop_after: leave it resumable
            return RunResult(self.run_path, {"status": "incomplete", "iterations": state.iteration}, state.history,
                             self.system, self.vnet, self.ctrl)
        if state.best is not None:  # the networks of the largest certified set, whatever the later rounds did
            self.vnet.load_state_dict(state.best["vnet"])
            self.ctrl.load_state_dict(state.best["controller"])
            state.certificate, state.status = state.best["certificate"], "certified"
        if state.status is None:
            state.status = "stalled" if stall_signature(state.history)["stalled"] else "budget_exhausted"
        self.checkpoint(state)
        self.bar.phase("summary: equilibria, critical points, trajectories")
        return _finish(config, self.system, self.vnet, self.ctrl, state.history, state.status, state.wall_time_s,
                       self.run_path, state.certificate, stall_signature(state.history), started)

    def iterate(self, state: LoopState) -> int:
        """One iteration: train, falsify, add the counterexamples, verify when clean; the number
        of counterexamples."""
        t_iter = time.perf_counter()
        losses, gv, gu = self.train(state)
        level = self.level()
        result, final_check = self.falsify(state, level)
        pts = result.points.detach().to("cpu", self.dtype)
        at = at_counterexamples(self.system, self.vnet, self.ctrl, pts)
        if len(pts):
            cfg = self.config.loop
            copies = [pts] + [pts + cfg.jitter_scale * self.width * torch.randn(pts.shape, generator=self.gen,
                                                                                 dtype=self.dtype)
                              for _ in range(cfg.jitter_copies)]
            state.data = torch.cat([state.data, self.region.project(torch.cat(copies))])[-cfg.max_data:]
        state.warm = pts if len(pts) else None
        state.history.append({
            "iteration": state.iteration, "loss": sum(losses) / len(losses), "final_loss": losses[-1],
            "n_counterexamples": len(pts), "worst_violation": float(result.violations.max()) if len(pts) else None,
            "grad_norm_v": gv[-1], "grad_norm_u": gu[-1],
            "grad_norm_v_mean": sum(gv) / len(gv), "grad_norm_u_mean": sum(gu) / len(gu),
            "cex_grad_v_norm": at[0], "cex_f_norm": at[1], "falsifier_status": str(result.status),
            "final_check": final_check, "evaluations": result.stats.get("evaluations"),
            "data_size": len(state.data), "wall_time_s": time.perf_counter() - t_iter,
            **({} if level is None else {"level": level})})
        state.iteration += 1
        if not len(pts):
            state.status = "falsifier_clean"
            if self.config.verifier != "none":
                self.bar.phase(f"iteration {state.iteration}: falsifier clean twice ({result.status}), verifying")
                self.verify(state)
        return len(pts)

    def train(self, state: LoopState):
        """``steps_per_iteration`` Adam steps on batches of the data; the losses and gradient norms."""
        config, losses, gv, gu = self.config, [], [], []
        level = self.level()
        params_v, params_u = list(self.vnet.parameters()), list(self.ctrl.parameters())
        for _ in range(config.loop.steps_per_iteration):
            idx = torch.randint(0, len(state.data), (min(config.loop.batch_size, len(state.data)),), generator=self.gen)
            x = state.data[idx].to(self.device)
            loss = lyapunov_risk(self.system, self.vnet, self.ctrl, x, config, self.canonical, level, self.floor)
            if config.loss.origin_weight:
                near = origin_states(self.system, config.loop.exclude_radius, config.loss.origin_samples, self.gen,
                                     self.dtype).to(self.device)
                loss = loss + config.loss.origin_weight * origin_risk(self.system, self.vnet, self.ctrl, near, config)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            norm_v, norm_u = clip_grad_norm((params_v, params_u), config.loop.grad_clip)
            gv.append(norm_v)
            gu.append(norm_u)
            loss_value = float(loss.detach())
            if not math.isfinite(loss_value) or not all(math.isfinite(g) for g in (gv[-1], gu[-1])):
                it = state.iteration
                raise TrainingDiverged(
                    f"the loss became {loss_value} at iteration {it}; the last good checkpoint "
                    f"(iteration {it - 1 if it else 'none'}) is in {self.run_path}. Lower loop.lr_v / loop.lr_u.")
            self.opt.step()
            losses.append(loss_value)
        return losses, gv, gu

    def falsify(self, state: LoopState, level):
        """The falsifier on the region (within ``{V <= level}`` when given), and the stronger final
        check when it comes back clean; ``(result, whether the final check ran)``."""
        config = self.config
        searched = self.region if level is None or not level > 0 else dataclasses.replace(self.region, level=level)
        problem = falsifiers.Problem(self.system, self.vnet, self.ctrl, searched, self.condition,
                                     seed=config.seed * 100_003 + state.iteration)
        result = self.falsifier(problem, state.warm)
        final_check = False
        if not result.found and result.status != falsifiers.Status.UNAVAILABLE:
            final_check = True
            self.bar.phase(f"iteration {state.iteration + 1}: falsifier clean ({result.status}), final check with "
                           f"{config.loop.final_check_factor}x the budget")
            problem.seed += 7919
            result = _stronger(config, self.falsifier)(problem, state.warm)
        if result.status == falsifiers.Status.UNAVAILABLE:
            raise RunFailure(f"falsifier {config.falsifier.name!r} is unavailable: {result.message}")
        return result, final_check

    def verify(self, state: LoopState):
        """The verifier on the current networks, and what its verdict does (:func:`after_verification`)."""
        config, row = self.config, state.history[-1]
        cert = _certify(config, self.system, self.vnet, self.ctrl)
        self.bar.phase(f"verifier: {cert.status} after {cert.boxes:,} boxes")
        row.update(verifier_status=cert.status, verifier_boxes=cert.boxes, verifier_time_s=cert.wall_time_s)
        state.certificate = cert.as_dict()
        verified = sum(1 for h in state.history if "verifier_status" in h)
        again = state.iteration < config.loop.iterations and (config.loop.max_verifications is None or
                                                              verified < config.loop.max_verifications)
        if cert.certified:
            state.best = _better(state.best, cert, self.vnet, self.ctrl, state.iteration)
        learnable = lambda: _learnable(self.system, self.vnet, self.ctrl, cert, config, self.canonical, self.dtype,
                                       self.device)
        has_points = cert.counterexamples is not None and len(cert.counterexamples) > 0
        state.status, add = after_verification(cert.status, cert.certified, has_points, again, learnable)
        if add == "counterexamples":
            # refuted, or certified but held below points where V' >= 0 (kept in best: the
            # largest certified set is the run's): train on them, go on
            new = cert.counterexamples.to(self.dtype)
            row["verifier_counterexamples"] = len(new)
            state.data = add_verifier_counterexamples(state.data, new, self.region, config.loop.max_data)
            state.warm = new
        elif add == "undecided":
            # unproved is not refuted: train where the verifier could not decide, go on
            centres = _undecided_points(self.system, cert, config).to(self.dtype)
            row["verifier_unproved_added"] = len(centres)
            state.data = add_verifier_counterexamples(state.data, centres, self.region, config.loop.max_data)
            state.warm = None


def _finish(config, system, vnet, ctrl, history, status, wall, run_path, certificate, stall, started) -> RunResult:
    level = certificate["level"] if certificate and certificate.get("certified") else None
    summary = summarise(config, system, vnet, ctrl, history, status, wall, run_path, stall, level)
    summary["provenance"] = provenance(config, started)
    summary["certified"] = status == "certified"
    summary["certificate"] = certificate
    if certificate is not None:
        frac = certificate["area_fraction"]
        summary.update({"certified_volume": None if frac is None else frac * summary["domain_volume"],
                        # certified / simulated: how much of the region the certificate covers
                        "certified_of_simulated": None if frac is None or not summary["simulated_roa_fraction"]
                        else frac / summary["simulated_roa_fraction"]})
        summary.update({"certified_level": certificate["level"], "certified_area_fraction": certificate["area_fraction"],
                        "verifier_boxes": certificate["boxes"], "verifier_time_s": certificate["wall_time_s"]})
    write_history(history, run_path / "history.csv")
    atomic_write_text(json.dumps(summary, indent=2), run_path / "summary.json")
    torch.save(vnet.state_dict(), run_path / "vnet.pt")
    torch.save(ctrl.state_dict(), run_path / "controller.pt")
    return RunResult(run_path, summary, history, system, vnet, ctrl)


def _better(best: dict | None, cert, vnet, ctrl, iteration: int) -> dict:
    """``best`` or, where ``cert`` certifies a larger share of the domain, a copy of the networks
    that ``cert`` certifies with its dict (which records the ``iteration`` they are from)."""
    if best is not None and best["certificate"]["area_fraction"] >= cert.area_fraction:
        return best
    copy_of = lambda m: {k: v.detach().clone() for k, v in m.state_dict().items()}
    return {"vnet": copy_of(vnet), "controller": copy_of(ctrl), "certificate": {**cert.as_dict(), "iteration": iteration}}


def add_verifier_counterexamples(data: torch.Tensor, points: torch.Tensor, region, max_data: int) -> torch.Tensor:
    """The verifier's counterexamples go back into the training data where they are: onto the
    box, but not pushed out of the falsifier's excluded ball. The verifier checks down to its
    local certificate's radius, so its points may lie inside that ball; moved to the ball's
    edge they would no longer be violations, and training could never remove them."""
    return torch.cat([data, region.domain.project(points)])[-max_data:]


def _undecided_points(system, cert, config, most: int = 4096) -> torch.Tensor:
    """Where an ``unknown`` verdict leaves the learner something to train on: the centres of the
    ``most`` smallest boxes it left undecided or, when the local certificate failed (an unstable
    or too wide linearisation at 0, which no box search reaches), points on spheres of 1 to 3
    times the falsifier's excluded radius, just outside the ball the falsifier does not search.

    Smallest first: the search is depth first, so what a spent budget leaves are the boxes it
    split down to where the bound failed and, below them on its stack, the large boxes it never
    reached; the first ``most`` in stack order were those large boxes, at random points where V
    already decreased (a cart-pole run trained on them for 8 rounds without V changing)."""
    if cert.unproved is not None and len(cert.unproved):
        lo, hi = system.domain.tensors(torch.float64)
        size = ((cert.unproved[:, 1] - cert.unproved[:, 0]) / (hi - lo)).max(-1).values
        return cert.unproved[torch.argsort(size, stable=True)[:most]].mean(1)
    if cert.local is not None and not cert.local.ok:
        g = torch.Generator().manual_seed(config.seed + 11)
        d = torch.randn(most, system.n_states, generator=g, dtype=torch.float64)
        r = config.loop.exclude_radius * (1 + 2 * torch.rand(most, 1, generator=g, dtype=torch.float64))
        return system.domain.project(r * d / d.norm(dim=-1, keepdim=True))
    return torch.zeros(0, system.n_states, dtype=torch.float64)


def _learnable(system, vnet, ctrl, cert, config, canonical, dtype, device) -> bool:
    """Whether an ``unknown`` verdict gives the learner anything: the points of
    :func:`_undecided_points` have a positive risk (at risk 0 the loss has no gradient there,
    and another round would spend the same verification on the same V)."""
    points = _undecided_points(system, cert, config)
    if not len(points):
        return False
    with torch.enable_grad():
        risk = lyapunov_risk(system, vnet, ctrl, points.to(device, dtype), config, canonical)
    return float(risk.detach()) > 0


def _certify(config, system, vnet, ctrl):
    annulus = None
    if config.verifier == "dreal":
        annulus = falsifiers.make("dreal", **({"timeout": config.verify_time_limit} if config.verify_time_limit else {}))
    return certify(system, vnet, ctrl, time_limit=config.verify_time_limit, max_boxes=config.verify_max_boxes,
                   annulus_verifier=annulus, coordinates=config.verify_coordinates,
                   relaxation=config.verify_relaxation, branching=config.verify_branching, device=config.device,
                   fill=config.verify_fill)


def _run_recipe(config, system, vnet, ctrl, falsifier, region, condition, gen, run_path, bar, started) -> RunResult:
    """A recipe of ``nlc.trainers``, then the same final falsifier check and verifier as cegis."""

    t0 = time.perf_counter()
    history = TRAINERS.make(config.trainer.name, system, vnet, ctrl, gen, progress=bar.update, **config.trainer.params)
    bar.close(stopped_at=len(history))
    bar.phase("final falsifier check")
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
    return _finish(config, system, vnet, ctrl, history, status, time.perf_counter() - t0, run_path, certificate, stall,
                   started)
