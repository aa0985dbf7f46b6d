"""The loss terms, the loop on small budgets, the CLI end to end, resume after SIGKILL, determinism."""
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import nlc.controllers as controllers
import nlc.vnets as vnets
import systems
from nlc.config import ConfigError, RunConfig
from nlc.loop import load_run, lyapunov_risk, synthesise
from nlc.run import main

TINY = {
    "system": "paper_eq12",
    # 50 pre-training steps, not 500: no test here needs a well pre-trained V, and 500 took a
    # third of each run
    "loop": {"iterations": 4, "steps_per_iteration": 15, "n_initial": 256, "batch_size": 128, "pretrain_steps": 50},
    "falsifier": {"name": "pgd", "params": {"n_starts": 128, "steps": 10}},
    "figures": False,
    "analysis": False,  # the summary's simulation is 5,000 RK4 steps; tests of it turn it on
    "verifier": "none",
}


def tiny(tmp_path, **over):
    data = json.loads(json.dumps(TINY))
    data["out"] = str(tmp_path)
    for k, v in over.items():
        data[k] = v
    return RunConfig.from_dict(data)


def _numbers(summary):
    # provenance holds the start and end times: everything else must be equal
    return {k: v for k, v in summary.items() if k not in ("wall_time_s", "figures", "provenance")}


def test_reduced_risk_matches_hand_computation():
    sys_ = systems.make("paper_eq12")
    v = vnets.make("quadratic", 2).double()
    u = controllers.make("linear", sys_).double()
    x = torch.randn(64, 2, dtype=torch.float64) * 0.5
    cfg = RunConfig.from_dict({"loss": {"margin": 0.01, "margin_rate": 0.1, "decay_rate": 0.2, "lower_bound_rate": 0.0}})
    P = v.matrix().detach()
    fx = sys_.f(x, u(x)).detach()
    vdot = 2 * ((x @ P) * fx).sum(-1)
    vx = ((x @ P) * x).sum(-1)
    expected = torch.relu(vdot + 0.01 + 0.1 * (x * x).sum(-1) + 0.2 * vx).mean()
    torch.testing.assert_close(lyapunov_risk(sys_, v, u, x, cfg, canonical=False), expected)


class _Linear(systems.System):
    """x' = A x with a non-normal Hurwitz A: |x|^2 grows along some directions."""

    n_states, n_inputs = 2, 0
    domain = systems.Box((-1.0, -1.0), (1.0, 1.0))
    A = torch.tensor([[-1.0, 4.0], [0.0, -1.0]], dtype=torch.float64)

    def f(self, x, u):
        return x @ self.A.T

    def f_symbolic(self, x, u, ops):
        return [-x[0] + 4 * x[1], -x[1]]


def test_origin_risk_is_the_scaled_decrease_condition_and_does_not_depend_on_the_radius():
    from nlc.risk import origin_risk
    sys_ = _Linear()
    u = controllers.make("none", sys_).double()
    cfg = RunConfig.from_dict({"loss": {"margin": 0.5, "margin_rate": 0.1, "decay_rate": 0.2}})
    d = torch.randn(512, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    d = d / d.norm(dim=-1, keepdim=True)
    v = vnets.make("quadratic", 2).double()  # V = x^T P x, P the identity
    P = v.matrix().detach()
    # closed form on unit directions: x^T (P A + A^T P) x + rate |x|^2 + decay x^T P x, the
    # constant margin left out (it does not vanish at 0, so no V could meet it there)
    M = P @ sys_.A + sys_.A.T @ P + 0.1 * torch.eye(2, dtype=torch.float64) + 0.2 * P
    expected = torch.relu(((d @ M) * d).sum(-1)).mean()
    assert float(expected) > 0  # |x|^2 is no Lyapunov function of this A
    for r in (1e-3, 0.05, 0.7):
        torch.testing.assert_close(origin_risk(sys_, v, u, r * d, cfg).detach(), expected, rtol=1e-9, atol=0)
    # P with A^T P + P A = -I: V' = -|x|^2, below the rate's 0.1 |x|^2 (no decay asked): 0
    import nlc.lqr as lqr
    good = vnets.make("quadratic", 2, P=lqr.lyapunov_matrix(sys_.A.numpy()).tolist()).double()
    cfg = RunConfig.from_dict({"loss": {"margin_rate": 0.1, "decay_rate": 0.0}})
    assert float(origin_risk(sys_, good, u, 0.01 * d, cfg).detach()) == 0.0
    # an offset V + 1 (V(0) = 1, as an MLP V may have) is the same term, not 0.2 / |x|^2 more
    cfg = RunConfig.from_dict({"loss": {"margin_rate": 0.1, "decay_rate": 0.2}})

    class Offset(torch.nn.Module):
        def __init__(self, v):
            super().__init__()
            self.v = v

        def forward(self, x):
            return self.v(x) + 1.0

        def value_and_lie(self, x, fx):
            value, lie = self.v.value_and_lie(x, fx)
            return value + 1.0, lie

    torch.testing.assert_close(origin_risk(sys_, Offset(v), u, 0.01 * d, cfg).detach(), expected, rtol=1e-9, atol=0)


def test_origin_states_are_in_the_domain_at_log_uniform_radii():
    from nlc.risk import origin_states
    sys_ = systems.make("pvtol")
    x = origin_states(sys_, 0.02, 20_000, torch.Generator().manual_seed(0), torch.float64)
    lo_d, hi_d = sys_.domain.tensors(torch.float64)
    assert ((x >= lo_d) & (x <= hi_d)).all()
    r = x.norm(dim=-1)
    half = min(min(-a, b) for a, b in zip(sys_.domain.lower, sys_.domain.upper))
    lo, hi = 0.005, half / 4
    assert float(r.min()) >= lo * (1 - 1e-12) and float(r.max()) <= hi * (1 + 1e-12)
    # log-uniform: each decade of radii holds its share (uniform in the ball, almost all would be near hi)
    q = torch.log(r / lo) / math.log(hi / lo)
    for a in (0.25, 0.5, 0.75):
        assert abs(float((q <= a).double().mean()) - a) < 0.02


def test_the_origin_term_trains_and_is_validated(tmp_path):
    short = {**TINY["loop"], "iterations": 1}
    base = synthesise(tiny(tmp_path / "a", loop=short), progress=False)
    near = synthesise(tiny(tmp_path / "b", loop=short, loss={"origin_weight": 1.0, "origin_samples": 64}), progress=False)
    assert base.history[0]["loss"] != near.history[0]["loss"]
    for bad in ({"origin_weight": -1.0}, {"origin_samples": 0}):
        with pytest.raises(ConfigError, match="loss.origin_"):
            RunConfig.from_dict({"loss": bad})


@pytest.mark.parametrize("name", ["paper_eq12", "inverted_pendulum", "cartpole", "pvtol"])
def test_pretraining_quadratics_solve_their_lyapunov_equations(name):
    """``lqr``: ``A^T P + P A = -I``; ``cost_to_go``: under the LQR gain (``Q = R = I``) the
    Riccati solution (scipy's ``solve_continuous_are``); both scaled to 1 on the box's corner."""
    import numpy as np
    import scipy.linalg
    from nlc.risk import pretrain_matrix

    s = systems.make(name)
    u = controllers.make("linear", s).double()
    A, B = (np.asarray(m, float) for m in s.linearize())
    corner = np.asarray(s.domain.upper, float)
    S = scipy.linalg.solve_continuous_are(A, B, np.eye(s.n_states), np.eye(s.n_inputs))
    P = pretrain_matrix(s, u, "cost_to_go")
    assert np.allclose(P, S / (corner @ S @ corner), rtol=1e-5, atol=1e-9)
    A_cl = A - B @ u.K.detach().numpy()
    L = pretrain_matrix(s, u, "lqr")
    assert corner @ L @ corner == pytest.approx(1.0, rel=1e-12)
    lhs = A_cl.T @ L + L @ A_cl
    assert np.allclose(lhs, -np.eye(s.n_states) * (-lhs[0, 0]), rtol=1e-5, atol=1e-9 * abs(lhs).max())
    assert np.array_equal(pretrain_matrix(s, u, "norm"), 0.1 * np.eye(s.n_states))
    # an open loop that is not Hurwitz: the identity, scaled to 1 on the corner like the others
    # (what the card's untrained controller gets; an unscaled 0.1 I changed the card's run)
    none = controllers.make("none", s).double()
    if np.linalg.eigvals(A).real.max() >= 0:
        for target in ("lqr", "cost_to_go"):
            F = pretrain_matrix(s, none, target)
            assert np.allclose(F, np.eye(s.n_states) / (corner @ corner), rtol=1e-14), target


def test_sublevel_risk_counts_only_the_points_below_the_level():
    sys_ = systems.make("paper_eq12")
    v = vnets.make("quadratic", 2).double()
    u = controllers.make("none", sys_).double()  # open loop: V' > 0 somewhere
    x = torch.randn(256, 2, dtype=torch.float64) * 0.5
    cfg = RunConfig.from_dict({"loss": {"lower_bound_rate": 0.0}})
    P = v.matrix().detach()
    vx = ((x @ P) * x).sum(-1)
    fx = sys_.f(x, u(x)).detach()
    per_point = torch.relu(2 * ((x @ P) * fx).sum(-1) + cfg.loss.margin_rate * (x * x).sum(-1)
                           + cfg.loss.decay_rate * vx)  # V' <= -decay V: 0.1 by default
    assert cfg.loss.decay_rate == 0.1
    level = float(vx.median())
    expected = (per_point * (vx <= level)).mean()
    got = lyapunov_risk(sys_, v, u, x, cfg, canonical=False, level=level)
    torch.testing.assert_close(got, expected)
    assert 0 < float(got.detach()) < float(lyapunov_risk(sys_, v, u, x, cfg, canonical=False).detach())


def test_sublevel_region_searches_and_records_the_level(tmp_path):
    """loop.region = "sublevel": each iteration's level is level_fraction x V's minimum on the
    boundary samples (recomputed here at the end); bad settings are one ConfigError each."""
    res = synthesise(tiny(tmp_path, loop={**TINY["loop"], "region": "sublevel", "level_fraction": 0.5}), progress=False)
    levels = [h["level"] for h in res.history]
    assert len(levels) == 4 and all(lv > 0 for lv in levels)
    b, ring = _boundary_and_ring(res.system, seed=0, radius=TINY["loop"].get("exclude_radius", 0.02))
    with torch.no_grad():
        assert levels[-1] == pytest.approx(max(0.5 * float(res.vnet(b).min()), float(res.vnet(ring).max())), rel=1e-6)
        assert levels[-1] == pytest.approx(0.5 * float(res.vnet(b).min()), rel=1e-6)  # the floor is far below here
    for key, bad in (("region", "ball"), ("level_fraction", 1.5), ("level_fraction", 0.0)):
        with pytest.raises(ConfigError, match=f"loop.{key}"):
            tiny(tmp_path, loop={**TINY["loop"], key: bad})


def _boundary_and_ring(system, seed, radius):
    g = torch.Generator().manual_seed(seed + 7)
    b = system.domain.boundary_sample(8192, g, dtype=torch.float32)
    d = torch.randn(1024, system.n_states, generator=g, dtype=torch.float32)
    return b, 3 * radius * d / d.norm(dim=-1, keepdim=True)


def test_sublevel_region_keeps_the_ring_outside_the_excluded_ball(tmp_path):
    """A level far below V on the sphere of 3x the excluded radius would leave the falsifier an
    empty region (an inverted-pendulum seed with an unstable linearisation passed as falsifier
    clean that way): the level is floored at V's maximum on that sphere."""
    res = synthesise(tiny(tmp_path, loop={**TINY["loop"], "region": "sublevel", "level_fraction": 1e-6, "iterations": 1}),
                     progress=False)
    _, ring = _boundary_and_ring(res.system, seed=0, radius=TINY["loop"].get("exclude_radius", 0.02))
    with torch.no_grad():
        assert res.history[-1]["level"] == pytest.approx(float(res.vnet(ring).max()), rel=1e-6)


def test_a_run_saves_the_controller_auto_resolved_to_and_old_auto_runs_still_load(tmp_path):
    res = synthesise(tiny(tmp_path / "new", system="inverted_pendulum", loop={**TINY["loop"], "iterations": 1}),
                     progress=False)
    cfg = json.loads((res.run_dir / "config.json").read_text())
    assert cfg["controller"]["name"] == "lqr_mlp"
    _, _, _, ctrl = load_run(res.run_dir)
    assert type(ctrl).__name__ == "LQRMLPController"
    # a run saved while auto meant mlp kept "auto" in config.json: load_run and --resume read it
    # through saved_controller, as the mlp it was
    from nlc.components import resolve_controller, saved_controller
    old = RunConfig.from_dict({"system": "inverted_pendulum"})
    assert (saved_controller(old).controller.name, resolve_controller(old).controller.name) == ("mlp", "lqr_mlp")
    from nlc.components import build
    _, v, u, _ = build(saved_controller(old))
    d = tmp_path / "old"
    d.mkdir()
    (d / "config.json").write_text(json.dumps(old.to_dict()))
    torch.save(v.state_dict(), d / "vnet.pt")
    torch.save(u.state_dict(), d / "controller.pt")
    assert type(load_run(d)[3]).__name__ == "MLPController"


def test_lower_bound_term_is_added_by_default():
    sys_ = systems.make("paper_eq12")
    v = vnets.make("quadratic", 2).double()
    u = controllers.make("linear", sys_).double()
    x = torch.randn(128, 2, dtype=torch.float64)
    with torch.no_grad():
        for p in v.parameters():
            p.mul_(0.01)  # V far below 0.1 |x|^2
    off = RunConfig.from_dict({"loss": {"lower_bound_rate": 0.0}})
    gap = lyapunov_risk(sys_, v, u, x, RunConfig(), canonical=False) - lyapunov_risk(sys_, v, u, x, off, canonical=False)
    torch.testing.assert_close(gap, torch.relu(0.1 * (x * x).sum(-1) - v(x)).mean())
    assert RunConfig().loss.lower_bound_rate == 0.1 and float(gap) > 0
    # a floor function in place of |x|^2 (--trainer zubov: its first stage's V)
    floor = lambda z: 3.0 * (z[:, 0] ** 2)
    gap = (lyapunov_risk(sys_, v, u, x, RunConfig(), canonical=False, floor=floor)
           - lyapunov_risk(sys_, v, u, x, off, canonical=False, floor=floor))
    torch.testing.assert_close(gap, torch.relu(0.1 * floor(x) - v(x)).mean())


def test_canonical_risk_adds_positivity():
    sys_ = systems.make("paper_eq12")
    v = vnets.make("mlp", 2).double()
    u = controllers.make("linear", sys_).double()
    x = torch.randn(256, 2, dtype=torch.float64)
    cfg = RunConfig()
    reduced = lyapunov_risk(sys_, v, u, x, cfg, canonical=False)
    canon = lyapunov_risk(sys_, v, u, x, cfg, canonical=True)
    torch.testing.assert_close(canon - reduced, torch.relu(-v(x)).mean())


def test_loop_runs_and_writes_run_directory(tmp_path):
    res = synthesise(tiny(tmp_path), progress=False)
    d = res.run_dir
    for f in ("config.json", "history.csv", "summary.json", "checkpoint.pt", "vnet.pt", "controller.pt"):
        assert (d / f).is_file(), f
    s = json.loads((d / "summary.json").read_text())
    for key in ("status", "iterations", "wall_time_s", "final_loss", "counterexamples_per_iteration",
                "spurious_equilibria", "critical_points", "converged_fraction", "roa_level_estimate"):
        assert key in s
    assert s["status"] in ("falsifier_clean", "budget_exhausted", "stalled")
    assert len(s["counterexamples_per_iteration"]) == s["iterations"] == len(res.history)
    saved = RunConfig.from_dict(json.loads((d / "config.json").read_text()))
    assert saved.controller.name == "mlp"  # auto, resolved (paper_eq12's LQR loop has other roots)
    assert saved.replace(controller=tiny(tmp_path).controller) == tiny(tmp_path)


def test_loop_ends_clean_when_falsifier_finds_nothing(tmp_path):
    # the linearised neighbourhood: LQR + its quadratic V already satisfy the decrease condition
    cfg = tiny(tmp_path, system={"name": "paper_eq12"}, vnet={"name": "quadratic"},
               controller={"name": "linear", "params": {"trainable": False}})
    cfg = cfg.replace(loop=cfg.loop.__class__(**{**cfg.loop.__dict__, "lr_v": 1e-2}))
    res = synthesise(cfg, progress=False)
    assert res.summary["status"] in ("falsifier_clean", "budget_exhausted", "stalled")
    if res.summary["status"] == "falsifier_clean":
        assert res.history[-1]["n_counterexamples"] == 0 and res.history[-1]["final_check"]


@pytest.fixture(scope="module")
def tiny_seed0(tmp_path_factory):
    """One uninterrupted tiny run at seed 0, shared by the reproducibility and resume tests."""
    return synthesise(tiny(tmp_path_factory.mktemp("seed0")), progress=False)


def test_same_seed_same_numbers_different_seed_differs(tmp_path, tiny_seed0):
    a = tiny_seed0.summary
    b = synthesise(tiny(tmp_path / "b"), progress=False).summary
    c = synthesise(tiny(tmp_path / "c", seed=1), progress=False).summary
    assert _numbers(a) == _numbers(b)
    assert _numbers(a) != _numbers(c)


def test_resume_after_stop_matches_uninterrupted(tmp_path, tiny_seed0):
    full = tiny_seed0
    part = synthesise(tiny(tmp_path / "part"), progress=False, stop_after=2)
    assert part.summary["status"] == "incomplete"
    resumed = synthesise(resume=part.run_dir, progress=False)
    assert _numbers(resumed.summary) == _numbers(full.summary)


KILL_AFTER_CHECKPOINT = """
import os, signal, sys
import nlc.loop as loop
write = loop._Cegis.checkpoint
def write_then_die(self, state):  # SIGKILL right after the checkpoint of iteration 2: no race
    write(self, state)
    if state.iteration == 2 and state.status is None:
        os.kill(os.getpid(), signal.SIGKILL)
loop._Cegis.checkpoint = write_then_die
from nlc.run import main
sys.exit(main(sys.argv[1:]))
"""


def test_cli_sigkill_then_resume(tmp_path, tiny_seed0):
    cfg = dict(TINY, out=str(tmp_path / "killed"))
    assert cfg["loop"]["iterations"] == 4  # killed after 2, resumed for the other 2
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(cfg))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER_CHECKPOINT, "--config", str(cfg_file), "--quiet"],
                          env=env, timeout=300)
    assert proc.returncode == -signal.SIGKILL, "the run ended before it was killed"
    (ckpt,) = (tmp_path / "killed").glob("*/checkpoint.pt")
    assert torch.load(ckpt, weights_only=False)["iteration"] == 2  # loadable after the kill
    assert main(["--resume", str(ckpt.parent), "--quiet"]) == 0
    resumed = json.loads((ckpt.parent / "summary.json").read_text())
    assert _numbers(resumed) == _numbers(tiny_seed0.summary)  # the uninterrupted run of this config


def test_ctrl_c_keeps_checkpoint_and_prints_resume_command(tmp_path):
    cfg = dict(TINY, out=str(tmp_path / "int"))
    cfg["loop"] = dict(cfg["loop"], iterations=50)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(cfg))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    # a shell's background job (`pytest ... &`) ignores SIGINT, and a child inherits that, so the
    # run gets the default disposition back: this tests what Ctrl-C does to nlc.run
    proc = subprocess.Popen([sys.executable, "-m", "nlc.run", "--config", str(cfg_file), "--quiet"], env=env,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list((tmp_path / "int").glob("*/checkpoint.pt")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    ckpt = next((tmp_path / "int").glob("*/checkpoint.pt"))
    assert f"python -m nlc.run --resume {ckpt.parent}" in err and "Traceback" not in err
    assert torch.load(ckpt, weights_only=False)["iteration"] >= 1


def test_cli_end_to_end_with_figures(tmp_path, capsys, short_simulation):
    rc = main(["--system", "paper_eq12", "--vnet", "polarnet", "--falsifier", "pgd", "--iterations", "2",
               "--steps", "10", "--out", str(tmp_path), "--quiet",
               "--set", "falsifier.params.n_starts=128", "--set", "falsifier.params.steps=5",
               "--set", "loop.n_initial=256", "--set", "loop.pretrain_steps=50"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "status:" in out and "run directory:" in out
    d = next(tmp_path.iterdir())
    assert (d / "fig4.png").stat().st_size > 10_000
    assert json.loads((d / "summary.json").read_text())["figures"] == ["fig4.png"]


def test_cli_list(capsys):
    assert main(["--list"]) == 0
    out = capsys.readouterr().out
    assert "paper_eq12" in out and "polarnet" in out and "pgd" in out


@pytest.mark.parametrize("argv,match", [
    (["--system", "paper_eq1"], "unknown system 'paper_eq1'. Did you mean 'paper_eq12'"),
    (["--vnet", "polarnett"], "Did you mean 'polarnet'"),
    (["--falsifier", "pgdd"], "Did you mean 'pgd'"),
    (["--iterations", "0"], "loop.iterations must be >= 1, got 0"),
    (["--set", "loop.exclude_radius=-0.1"], "loop.exclude_radius must be >= 0.0, got -0.1"),
    (["--set", "loop.lr_u=-0.1"], "loop.lr_u must be >= 0.0, got -0.1"),  # 0 is allowed: the controller is kept
    (["--set", "loop.lr_vv=0.1"], "unknown config key 'loop.lr_vv'. Did you mean 'loop.lr_v'"),
    (["--set", "vnet.params.widht=3"], "has no parameter 'widht'. Did you mean 'width'"),
    (["--set", "seed=\"a\""], "seed must be of type int"),
    (["--device", "tpu"], "device must be 'cpu' or 'cuda"),
    (["--config", "/nonexistent.json"], "no such file"),
    (["--resume", "/nonexistent"], "expected a run directory with config.json and checkpoint.pt"),
    (["--iterations", "x"], "invalid int value"),
    (["--trainer", "wei2024"], "unknown trainer 'wei2024'. Did you mean 'wei2025'.*cegis"),
])
def test_cli_bad_input_exits_2_with_one_clear_message(argv, match, tmp_path, capsys):
    rc = main(argv + ["--out", str(tmp_path), "--quiet"]) if "--config" not in argv else main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    import re
    assert re.search(match, err), err
    assert not any(tmp_path.iterdir()) or "--resume" in argv


def test_cli_bad_input_via_subprocess_has_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "nlc.run", "--system", "nope", "--out", str(tmp_path)],
                       capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert p.returncode == 2 and "Traceback" not in p.stderr and "unknown system 'nope'" in p.stderr


def test_divergence_after_good_iterations_keeps_their_checkpoint(tmp_path):
    from nlc.loop import TrainingDiverged
    part = synthesise(tiny(tmp_path), progress=False, stop_after=2)
    state = torch.load(part.run_dir / "checkpoint.pt", weights_only=False)
    state["data"][:] = float("nan")  # poison the data: the next training step is NaN
    torch.save(state, part.run_dir / "checkpoint.pt")
    with pytest.raises(TrainingDiverged, match=r"last good checkpoint \(iteration 1\)"):
        synthesise(resume=part.run_dir, progress=False)
    state = torch.load(part.run_dir / "checkpoint.pt", weights_only=False)
    assert state["iteration"] == 2 and all(torch.isfinite(p).all() for p in state["vnet"].values())


def test_diverged_training_keeps_last_checkpoint(tmp_path):
    cfg = tiny(tmp_path)
    cfg = cfg.replace(loop=cfg.loop.__class__(**{**cfg.loop.__dict__, "lr_v": 1e12, "lr_u": 1e12, "grad_clip": 1e30}))
    from nlc.loop import TrainingDiverged
    with pytest.raises(TrainingDiverged, match="last good checkpoint"):
        synthesise(cfg, progress=False)


@pytest.mark.slow
def test_card_command_with_defaults_is_certified_and_verify_agrees(tmp_path, capsys):
    # the README's headline run, with every default: PolarNet on paper_eq12, seed 0 (about a
    # minute: opt-in since the default test run passed 5 minutes on a slower machine)
    rc = main(["--system", "paper_eq12", "--vnet", "polarnet", "--falsifier", "pgd", "--out", str(tmp_path),
               "--quiet", "--no-figures"])
    assert rc == 0
    d = next(tmp_path.iterdir())
    s = json.loads((d / "summary.json").read_text())
    assert s["status"] == "certified" and s["certified"]
    assert s["certified_level"] > 0 and 0 < s["certified_area_fraction"] < 1
    assert s["converged_fraction"] == 1.0 and s["spurious_equilibria"] == []
    from nlc.verify import main as verify_main
    assert verify_main([str(d)]) == 0
    assert json.loads((d / "verify.json").read_text())["level"] == pytest.approx(s["certified_level"])


def test_retain_freed_memory(monkeypatch):
    import platform

    from nlc.allocator import retain_freed_memory
    if platform.libc_ver()[0] == "glibc":
        assert retain_freed_memory() is True  # both mallopt calls accepted
    monkeypatch.setattr(platform, "libc_ver", lambda: ("musl", "1.2"))
    assert retain_freed_memory() is False  # elsewhere it does nothing and says so


def test_verifier_counterexamples_inside_the_excluded_ball_stay_there():
    from falsifiers import Region
    from nlc.loop import add_verifier_counterexamples
    sys = systems.make("paper_eq12")
    region = Region(sys.domain, 0.02)
    data = torch.zeros(3, 2, dtype=torch.float64)
    pts = torch.tensor([[0.001, -0.0005], [2.0, 0.5]], dtype=torch.float64)  # inside the ball; outside the box
    out = add_verifier_counterexamples(data, pts, region, max_data=10)
    torch.testing.assert_close(out[3], pts[0])  # a violation of V' < 0 near 0 is trained on as it is
    torch.testing.assert_close(out[4], torch.tensor([1.0, 0.5], dtype=torch.float64))  # clipped to the box
    assert len(add_verifier_counterexamples(data, pts, region, max_data=4)) == 4


def test_max_verifications_ends_the_run_at_the_last_verdict(tmp_path, monkeypatch):
    """Each clean round of a 4-6 state run can spend minutes in the verifier: with
    loop.max_verifications the last verdict it allows ends the run (here every verdict is an
    unknown with something to learn, so without the cap the run goes on verifying)."""
    import nlc.loop as loop_mod
    from nlc.certificate import Certificate, LocalCertificate
    box = torch.tensor([[[0.5, 0.5], [0.6, 0.6]]], dtype=torch.float64)
    seen = []

    def unknown(*args):
        seen.append(1)
        return Certificate(False, "unknown", "budget", LocalCertificate(True, ""), unproved=box, stopped_by="max_boxes")

    monkeypatch.setattr(loop_mod, "_certify", unknown)
    monkeypatch.setattr(loop_mod, "_learnable", lambda *args: True)
    for cap in (None, 1):
        seen.clear()
        cfg = tiny(tmp_path / str(cap), verifier="interval", loop={**TINY["loop"], "iterations": 3, "max_verifications": cap},
                   falsifier={"name": "sampling", "params": {"n_samples": 1}})
        res = synthesise(cfg, progress=False)
        verified = [i for i, h in enumerate(res.history) if "verifier_status" in h]
        assert len(seen) == len(verified)
        if cap is None:
            assert len(verified) >= 2 and len(res.history) == 3
        else:
            assert len(verified) == 1 and len(res.history) == verified[0] + 1
            assert res.summary["status"] == "unknown"


@pytest.mark.parametrize("later", ["unknown", "larger"])
def test_a_held_certificate_goes_on_and_the_largest_set_is_the_runs(tmp_path, monkeypatch, later):
    """A certificate held below points with V' >= 0 does not end the run: its points go into
    the data and the loop goes on. The run ends certified with the networks of the largest set
    certified: the first when a later verdict is unknown, the later one when it is larger."""
    import nlc.loop as loop_mod
    from nlc.certificate import Certificate, LocalCertificate
    points = torch.tensor([[0.01, 0.02]], dtype=torch.float64)
    snapshots = []

    def verdicts(config, system, vnet, ctrl):
        snapshots.append({k: t.detach().clone() for k, t in vnet.state_dict().items()})
        if len(snapshots) == 1:
            return Certificate(True, "certified", "held", LocalCertificate(True, ""), 1e-6, 0.001, counterexamples=points)
        if later == "larger":
            return Certificate(True, "certified", "top level", LocalCertificate(True, ""), 0.1, 0.3)
        return Certificate(False, "unknown", "budget", LocalCertificate(True, ""), stopped_by="max_boxes")

    monkeypatch.setattr(loop_mod, "_certify", verdicts)
    monkeypatch.setattr(loop_mod, "_learnable", lambda *args: False)
    cfg = tiny(tmp_path, verifier="interval", loop={**TINY["loop"], "iterations": 6},
               falsifier={"name": "sampling", "params": {"n_samples": 1}})
    res = synthesise(cfg, progress=False)
    verified = [h for h in res.history if "verifier_status" in h]
    assert len(snapshots) == len(verified) == 2
    assert verified[0]["verifier_counterexamples"] == 1
    assert res.summary["status"] == "certified"
    which = 0 if later == "unknown" else 1
    assert res.summary["certified_area_fraction"] == [0.001, 0.3][which]
    assert res.summary["certificate"]["iteration"] == res.history.index(verified[which]) + 1
    saved = torch.load(res.run_dir / "vnet.pt")
    for k, t in snapshots[which].items():
        torch.testing.assert_close(saved[k], t)
        torch.testing.assert_close(res.vnet.state_dict()[k], t)
    if later == "unknown":  # the later rounds trained V on: the first networks were put back
        assert any(not torch.equal(snapshots[0][k], snapshots[1][k]) for k in snapshots[0])


@pytest.mark.parametrize("status,certified,points,again,learnable,expected", [
    ("certified", True, False, True, None, ("certified", None)),
    ("certified", True, True, True, None, (None, "counterexamples")),    # held below points: go on
    ("certified", True, True, False, None, ("certified", None)),          # ... unless nothing remains
    ("counterexamples", False, True, True, None, (None, "counterexamples")),
    ("counterexamples", False, True, False, None, ("counterexamples", None)),
    ("unknown", False, False, True, True, (None, "undecided")),
    ("unknown", False, False, True, False, ("unknown", None)),           # a zero risk: nothing to learn
    ("unknown", False, False, False, True, ("unknown", None)),
    ("refused", False, False, True, True, ("unknown", None)),
])
def test_after_verification_decides_from_the_verdict_alone(status, certified, points, again, learnable, expected):
    from nlc.loop import after_verification
    calls = []

    def ask():
        calls.append(1)
        return learnable

    assert after_verification(status, certified, points, again, ask) == expected
    assert len(calls) <= 1 and (learnable is not None or not calls)  # asked only where it decides


def test_loop_state_round_trips_through_its_checkpoint(tmp_path):
    from nlc.loop import LoopState
    sys_ = systems.make("paper_eq12")
    v, u = vnets.make("polarnet", 2), controllers.make("mlp", sys_)
    opt = torch.optim.Adam(list(v.parameters()) + list(u.parameters()), lr=1e-3)
    gen = torch.Generator().manual_seed(3)
    state = LoopState(torch.randn(5, 2, generator=gen), [{"iteration": 0}], 1, torch.ones(1, 2), 2.5, None,
                      {"status": "unknown"}, None)
    torch.save(state.to_checkpoint(v, u, opt, gen), tmp_path / "c.pt")
    expected_draw = torch.rand(3, generator=gen)
    v2, u2 = vnets.make("polarnet", 2), controllers.make("mlp", sys_)
    opt2 = torch.optim.Adam(list(v2.parameters()) + list(u2.parameters()), lr=1e-3)
    gen2 = torch.Generator().manual_seed(99)
    back = LoopState.from_checkpoint(torch.load(tmp_path / "c.pt", weights_only=False), v2, u2, opt2, gen2)
    assert torch.equal(back.data, state.data) and back.history == state.history and back.iteration == 1
    assert torch.equal(back.warm, state.warm) and back.wall_time_s == 2.5 and back.certificate == {"status": "unknown"}
    assert torch.equal(torch.rand(3, generator=gen2), expected_draw)  # the generator goes on where it was
    for a, b in zip(v.state_dict().values(), v2.state_dict().values()):
        assert torch.equal(a, b)


def test_the_run_config_chooses_the_verifier_relaxation_and_branching(tmp_path, monkeypatch):
    import nlc.loop as loop_mod
    from nlc.certificate import Certificate, LocalCertificate
    seen = {}

    def fake(system, vnet, ctrl, **kw):
        seen.update(kw)
        return Certificate(False, "unknown", "budget", LocalCertificate(True, ""), stopped_by="max_boxes")

    monkeypatch.setattr(loop_mod, "certify", fake)
    monkeypatch.setattr(loop_mod, "summarise", lambda *a: {"domain_volume": 4.0, "simulated_roa_fraction": 0.5})
    cfg = tiny(tmp_path, verifier="interval", verify_relaxation="centred", verify_branching="sensitivity",
               loop={**TINY["loop"], "iterations": 4}, falsifier={"name": "sampling", "params": {"n_samples": 1}})
    synthesise(cfg, progress=False)
    assert (seen["relaxation"], seen["branching"]) == ("centred", "sensitivity")
    assert json.loads((next(tmp_path.iterdir()) / "config.json").read_text())["verify_relaxation"] == "centred"


def test_every_summary_reports_the_region_certified_and_simulated(tmp_path, monkeypatch, short_simulation):
    import nlc.loop as loop_mod
    from nlc.certificate import Certificate, LocalCertificate
    monkeypatch.setattr(loop_mod, "_certify", lambda *a: Certificate(True, "certified", "stub", LocalCertificate(True, ""),
                                                                      0.1, 0.25))
    cfg = tiny(tmp_path, verifier="interval", loop={**TINY["loop"], "iterations": 4},
               falsifier={"name": "sampling", "params": {"n_samples": 1}}, analysis=True)
    s = synthesise(cfg, progress=False).summary
    assert s["status"] == "certified" and s["domain_volume"] == pytest.approx(4.0)  # paper_eq12: (-1, 1)^2
    assert s["certified_volume"] == pytest.approx(0.25 * 4.0)
    from nlc.report import ROA_SAMPLES
    assert 0 <= s["simulated_roa_fraction"] <= 1 and s["simulated_roa_samples"] == ROA_SAMPLES == 256
    sim = s["simulated_roa_fraction"]  # a barely trained pair: few samples, if any, converge
    assert s["certified_of_simulated"] == (None if sim == 0 else pytest.approx(0.25 / sim))
    # --no-analysis gives the same keys, those of the analysis None
    from nlc.report import ANALYSIS_KEYS
    bare = synthesise(tiny(tmp_path / "bare", verifier="interval", loop={**TINY["loop"], "iterations": 4},
                           falsifier={"name": "sampling", "params": {"n_samples": 1}}), progress=False).summary
    assert bare["status"] == "certified" and set(bare) == set(s) and all(bare[k] is None for k in ANALYSIS_KEYS)
    assert all(s[k] is not None for k in ANALYSIS_KEYS if k != "roa_level_estimate")


def test_the_region_samples_ride_with_the_36_without_changing_them():
    # the summary simulates its 36 trajectories and the region's samples in one batch: the 36
    # must come out as they do alone (the figure and converged_fraction read them)
    from nlc import analysis
    from nlc.report import initial_states
    sys_ = systems.make("paper_eq12")
    torch.manual_seed(0)
    u = controllers.make("lqr_mlp", sys_)
    x0 = initial_states(sys_).float()
    extra = sys_.domain.sample(256, torch.Generator().manual_seed(1)).float()
    alone = analysis.simulate(sys_, u, x0, t_final=2.0, dt=0.01)
    both = analysis.simulate(sys_, u, torch.cat([x0, extra]), t_final=2.0, dt=0.01)
    assert torch.equal(both.take(slice(0, 36)).states, alone.states)
    assert torch.equal(both.take(slice(0, 36)).converged, alone.converged)
