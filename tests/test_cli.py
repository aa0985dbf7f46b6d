"""What a new user hits first: their own system through --import, resume and its flags, a
read-only --out, log lines when not on a terminal, provenance, --list --verbose."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from nlc.run import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--iterations", "2", "--steps", "5", "--no-figures", "--no-analysis", "--verifier", "none",
        "--set", "loop.n_initial=128", "--set", "loop.batch_size=64", "--set", "loop.pretrain_steps=50",
        "--set", 'falsifier={"name": "pgd", "params": {"n_starts": 64, "steps": 5}}', "--quiet"]

USER_SYSTEM = textwrap.dedent('''
    import torch, systems

    @systems.register("my_chain3")
    class MyChain3(systems.System):
        """A user's 3-state chain: x1' = x2, x2' = x3, x3' = -x1 - 2 x2 - 2 x3 + u."""
        n_states, n_inputs = 3, 1
        domain = systems.Box((-1.0,) * 3, (1.0,) * 3)

        def f(self, x, u):
            return torch.stack([x[..., 1], x[..., 2], -x[..., 0] - 2 * x[..., 1] - 2 * x[..., 2] + u[..., 0]], -1)

        def f_symbolic(self, x, u, ops):
            return [x[1], x[2], -x[0] - 2 * x[1] - 2 * x[2] + u[0]]
''')


@pytest.fixture
def user_file(tmp_path):
    f = tmp_path / "my_systems.py"
    f.write_text(USER_SYSTEM)
    return f


def _run_dir(out: Path) -> Path:
    return next(p for p in out.iterdir() if p.is_dir())


def test_user_system_from_a_file_reaches_run_verify_and_resume(tmp_path, user_file, capsys):
    out = tmp_path / "runs"
    assert main(["--import", str(user_file), "--system", "my_chain3", "--vnet", "quadratic", "--out", str(out), *TINY]) == 0
    d = _run_dir(out)
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["imports"] == [str(user_file.resolve())]
    summary = json.loads((d / "summary.json").read_text())
    assert summary["provenance"]["imports"] == cfg["imports"]
    # the run directory remembers the module: verify and resume find the system again
    from nlc.verify import main as verify_main
    capsys.readouterr()
    assert verify_main([str(d), "--json", "--max-boxes", "4000"]) in (0, 1)
    serial = json.loads(capsys.readouterr().out)
    assert serial["status"] in ("certified", "unknown", "counterexamples")
    # split over two worker processes, from a fresh interpreter: the workers import the user's
    # file by its path alone (they could not unpickle its classes, and the search hung)
    # (dask is a dev extra: pip install -e ".[dev]")
    p = subprocess.run([sys.executable, "-m", "nlc.verify", str(d), "--json", "--max-boxes", "4000",
                        "--jobs", "2"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode in (0, 1) and "Traceback" not in p.stderr, p.stderr[-2000:]
    split = json.loads(p.stdout.strip().splitlines()[-1])
    # a verdict, not necessarily the serial one: the workers' shares of a 4,000-box budget
    # end the level search's rungs at other places (falsifiers.verify.branch_and_bound)
    assert split["status"] in ("certified", "unknown", "counterexamples") and split["boxes"] > 0
    assert main(["--resume", str(d), "--iterations", "3", "--quiet"]) == 0
    assert json.loads((d / "config.json").read_text())["loop"]["iterations"] == 3


def test_nlc_import_environment_variable(tmp_path, user_file):
    env = {**os.environ, "NLC_IMPORT": str(user_file)}
    p = subprocess.run([sys.executable, "-m", "nlc.run", "--list"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and "my_chain3" in p.stdout


@pytest.mark.parametrize("module,match", [("no_such_module_xyz", "no module named 'no_such_module_xyz'"),
                                          ("missing_file.py", "no such file"), ("raises", "raised ZeroDivisionError")])
def test_bad_import_is_one_message_and_exit_2(tmp_path, module, match, capsys):
    if module == "raises":
        bad = tmp_path / "bad.py"
        bad.write_text("1 / 0\n")
        module = str(bad)
    elif module.endswith(".py"):
        module = str(tmp_path / module)
    assert main(["--import", module, "--system", "paper_eq12", "--out", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_unknown_user_system_without_import_says_so(tmp_path):
    # a fresh interpreter: this one may have imported the user's module in another test
    p = subprocess.run([sys.executable, "-m", "nlc.run", "--system", "my_chain3", "--out", str(tmp_path), *TINY],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "unknown system 'my_chain3'" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.skipif(os.geteuid() == 0 if hasattr(os, "geteuid") else False,
                    reason="root ignores directory permissions; the missing-parent case below still runs")
def test_read_only_out_is_exit_2(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(["--system", "paper_eq12", "--out", str(ro / "runs"), *TINY]) == 2
        assert "choose a writable --out" in capsys.readouterr().err
    finally:
        ro.chmod(0o700)


def test_out_under_a_file_is_exit_2_and_writes_nothing(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["--system", "paper_eq12", "--out", str(blocker / "runs"), *TINY]) == 2
    err = capsys.readouterr().err
    assert "choose a writable --out" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_resume_flags(tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["--system", "paper_eq12", "--out", str(out), *TINY]) == 0
    d = _run_dir(out)
    capsys.readouterr()
    assert main(["--resume", str(d), "--seed", "3"]) == 2
    assert "--seed cannot be changed on a resumed run" in capsys.readouterr().err
    assert main(["--resume", str(d), "--iterations", "2", "--quiet"]) == 2  # not more than done
    assert "must exceed the 2 iterations done" in capsys.readouterr().err
    assert main(["--resume", str(d), "--iterations", "4", "--quiet"]) == 0
    s = json.loads((d / "summary.json").read_text())
    assert s["iterations"] == 4


def test_log_lines_when_not_on_a_terminal_and_provenance(tmp_path):
    p = subprocess.run([sys.executable, "-m", "nlc.run", "--system", "paper_eq12", "--out", str(tmp_path),
                        *[a for a in TINY if a != "--quiet"], "--threads", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "nlc: iteration 1/2" in p.stderr and "nlc: iteration 2/2" in p.stderr
    assert "nlc: pre-training V" in p.stderr
    s = json.loads((_run_dir(tmp_path) / "summary.json").read_text())
    prov = s["provenance"]
    assert prov["threads"] == 1 and prov["torch"] and prov["numpy"] and prov["cpu_count"] >= 1
    assert prov["started_at"] <= prov["finished_at"]
    assert len(prov["commit"] or "0" * 40) == 40


def test_list_verbose_prints_parameters(capsys):
    assert main(["--list", "--verbose"]) == 0
    out = capsys.readouterr().out
    assert "paper_eq12: k=0.02, u2_damping=0.1" in out and "polarnet: layers=4, width=12, depth=2" in out
    assert "interval: max_boxes=1000000" in out


def test_slice_names_two_states_of_the_system(tmp_path, capsys):
    assert main(["--system", "paper_eq12", "--slice", "0,5", "--out", str(tmp_path), *TINY]) == 2
    assert "--slice 0,5: paper_eq12 has states 0..1" in capsys.readouterr().err
    assert main(["--system", "paper_eq12", "--slice", "a,b", "--out", str(tmp_path), *TINY]) == 2
    assert "--slice expects two state indices" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing half-written


@pytest.mark.parametrize("system,setting,message", [
    ("cartpole", "system.params.mp=-0.1", "cartpole mp must be a finite number > 0, got -0.1"),
    ("pendulum_small_torque", "system.params.u_limit=0", "pendulum_small_torque u_limit must be a finite number > 0"),
    ("path_tracking", "system.params.u_max=0.05", "u_max must exceed the equilibrium input L / R = 0.1"),
    ("cartpole", "verify_coordinates=polar", "verify_coordinates must be 'auto', 'state' or 'whitened', got 'polar'"),
])
def test_a_parameter_or_setting_out_of_range_is_one_error(system, setting, message, tmp_path, capsys):
    assert main(["--system", system, "--set", setting, "--out", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_three_state_figure_is_a_slice(tmp_path):
    import numpy as np
    import nlc.controllers as controllers
    import nlc.vnets as vnets
    import systems
    from nlc.analysis import simulate
    from nlc.plots import fig4
    from nlc.report import initial_states
    rb = systems.make("rigid_body")
    u = controllers.make("linear", rb, K=np.eye(3).tolist())
    tr = simulate(rb, u, initial_states(rb).float(), t_final=5.0, dt=0.01)
    (path,) = fig4(rb, vnets.make("polarnet", 3), u, tr, [], [], tmp_path, certified_level=0.3, plane=(0, 2))
    assert path.is_file() and path.stat().st_size > 20_000


def test_the_figure_draws_the_simulated_region_on_a_2_state_system_only(tmp_path, monkeypatch):
    # the summary's region samples go under the phase portrait in 2-D; a slice of a 3-state
    # system has no place for them (they are samples of the whole box), so it ignores them
    import numpy as np
    import torch
    import nlc.controllers as controllers
    import nlc.plots as plots
    import nlc.vnets as vnets
    import systems
    from nlc.analysis import simulate
    from nlc.report import initial_states

    def setup(name, K=None):
        sys_ = systems.make(name)
        u = controllers.make("linear", sys_, **({} if K is None else {"K": K}))
        tr = simulate(sys_, u, initial_states(sys_).float(), t_final=1.0, dt=0.01)
        x0 = sys_.domain.sample(64, torch.Generator().manual_seed(0), dtype=torch.float32)
        return sys_, vnets.make("polarnet", sys_.n_states), u, tr, (x0, torch.arange(64) % 2 == 0)

    sys_, v, u, tr, region = setup("paper_eq12")
    (a,) = plots.fig4(sys_, v, u, tr, [], [], tmp_path, name="without.png")
    (b,) = plots.fig4(sys_, v, u, tr, [], [], tmp_path, name="with.png", region=region)
    assert a.read_bytes() != b.read_bytes()  # drawn
    # the 3-state slice's panels are not given the samples (the panels themselves are those above)
    sys_, v, u, tr, region = setup("rigid_body", np.eye(3).tolist())
    given = []
    monkeypatch.setattr(plots, "_plane_panels", lambda *args: given.append(args[-1]))
    plots.fig4(sys_, v, u, tr, [], [], tmp_path, name="sliced.png", region=region)
    assert given == [None]


def test_autonomous_system_end_to_end(tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["--system", "nonpoly0", "--vnet", "quadratic", "--out", str(out), "--quiet", "--no-figures"]) == 0
    d = _run_dir(out)
    s = json.loads((d / "summary.json").read_text())
    assert s["status"] == "certified" and s["converged_fraction"] == 1.0
    assert json.loads((d / "config.json").read_text())["controller"]["name"] == "none"  # auto, resolved
    from nlc.verify import main as verify_main
    assert verify_main([str(d)]) == 0
    capsys.readouterr()
    assert main(["--system", "nonpoly0", "--controller", "linear", "--out", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert "has no input" in err and "use --controller none" in err


def test_unknown_goes_on_only_where_the_risk_is_positive():
    import torch
    import nlc.controllers as controllers
    import nlc.vnets as vnets
    import systems
    from nlc.certificate import Certificate, LocalCertificate
    from nlc.config import RunConfig
    from nlc.loop import _learnable
    sys_ = systems.make("paper_eq12")
    v = vnets.make("quadratic", 2)
    u = controllers.make("none", sys_)  # open loop: V' > 0 somewhere
    cfg = RunConfig()
    lo = torch.tensor([[[0.5, 0.5], [0.6, 0.6]]], dtype=torch.float64)  # x1 = x2 > 0: V' = 2 x1 x2 + ... > 0
    cert = Certificate(False, "unknown", "budget", LocalCertificate(False, ""), unproved=lo)
    assert _learnable(sys_, v, u, cert, cfg, False, torch.float32, "cpu")
    local_ok = LocalCertificate(True, "", rho=0.1, inner_radius=0.05)
    assert not _learnable(sys_, v, u, Certificate(False, "unknown", "budget", local_ok),
                          cfg, False, torch.float32, "cpu")  # no undecided box: nothing to add
    # a failed local certificate (here: the open loop is unstable at 0) trains just outside
    # the falsifier's excluded ball, where V' > 0
    assert _learnable(sys_, v, u, Certificate(False, "unknown", "not Hurwitz", LocalCertificate(False, "")),
                      cfg, False, torch.float32, "cpu")
    from nlc.loop import _undecided_points
    ring = _undecided_points(sys_, Certificate(False, "unknown", "", LocalCertificate(False, "")), cfg).norm(dim=-1)
    assert len(ring) == 4096 and ring.min() >= 0.02 - 1e-12 and ring.max() <= 0.06 + 1e-12
    # a spent depth-first search leaves its large unreached boxes first and the small ones where
    # the bound failed last: the small ones are what the learner gets
    big = torch.tensor([[[-1.0, -1.0], [0.0, 0.0]]] * 5, dtype=torch.float64)
    tiny = torch.tensor([[[0.10, 0.20], [0.11, 0.21]], [[0.30, 0.40], [0.32, 0.41]]], dtype=torch.float64)
    cert_mixed = Certificate(False, "unknown", "budget", LocalCertificate(True, ""), unproved=torch.cat([big, tiny]))
    first = _undecided_points(sys_, cert_mixed, cfg, most=2)
    torch.testing.assert_close(first, tiny.mean(1))
    stable = systems.make("nonpoly0")
    cert_s = Certificate(False, "unknown", "budget", LocalCertificate(False, ""),
                         unproved=torch.tensor([[[0.2, 0.2], [0.3, 0.3]]], dtype=torch.float64))
    big_margin_free = RunConfig.from_dict({"loss": {"margin": 0.0, "margin_rate": 0.0}})
    assert not _learnable(stable, v, controllers.make("none", stable), cert_s, big_margin_free, False,
                          torch.float32, "cpu")  # V' < 0 there already: nothing to learn


def test_a_bug_after_the_loop_raises_with_its_traceback_and_keeps_the_run(tmp_path, monkeypatch):
    # only the project's own errors are exit 2/3; anything else is a bug and is not hidden
    import nlc.run

    def broken(res):
        raise ZeroDivisionError("a bug in the summary")

    monkeypatch.setattr(nlc.run, "_print_summary", broken)
    with pytest.raises(ZeroDivisionError, match="a bug in the summary"):
        main(["--system", "paper_eq12", "--out", str(tmp_path), *TINY])
    assert (_run_dir(tmp_path) / "summary.json").is_file()  # the run's results are on disk


UNSTABILISABLE = textwrap.dedent('''
    import systems

    @systems.register("my_unreachable_mode")
    class Unreachable(systems.System):
        """x1' = x1 (unstable, no input reaches it), x2' = u."""
        n_states, n_inputs = 2, 1
        domain = systems.Box((-1.0, -1.0), (1.0, 1.0))

        def f_symbolic(self, x, u, ops):
            return [x[0] * 1.0, u[0] * 1.0]
''')


def test_an_unstabilisable_linearisation_says_which_mode(tmp_path):
    f = tmp_path / "unreachable.py"
    f.write_text(UNSTABILISABLE)
    p = subprocess.run([sys.executable, "-m", "nlc.run", "--import", str(f), "--system", "my_unreachable_mode",
                        "--controller", "linear", "--out", str(tmp_path / "runs"), *TINY],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "cannot be stabilised" in p.stderr and "eigenvalue(s) 1 of A" in p.stderr


def test_the_verifier_settings_of_a_run_are_checked_before_it_starts(tmp_path, capsys, monkeypatch):
    assert main(["--system", "paper_eq12", "--set", "verify_relaxation=zonotope", "--out", str(tmp_path), *TINY]) == 2
    err = capsys.readouterr().err
    assert "verify_relaxation" in err and "affine" in err and not list(tmp_path.iterdir())  # nothing written
    assert main(["--system", "paper_eq12", "--set", "verify_branching=best", "--out", str(tmp_path), *TINY]) == 2
    assert "verify_branching must be 'widest' or 'sensitivity'" in capsys.readouterr().err
    assert main(["--system", "paper_eq12", "--set", "verify_fill=-1", "--out", str(tmp_path), *TINY]) == 2
    assert "verify_fill must be >= 0" in capsys.readouterr().err
    from falsifiers.verify import DEFAULT_FILL
    from nlc.config import RunConfig
    assert RunConfig().verify_fill == DEFAULT_FILL  # the run's default is the verifier's
    import nlc.loop as loop
    seen = {}
    monkeypatch.setattr(loop, "certify", lambda *a, **k: seen.update(k))
    loop._certify(RunConfig(verify_fill=0, verify_branching="sensitivity"), None, None, None)
    assert seen["fill"] == 0 and seen["branching"] == "sensitivity"  # what the run's verifier is given


def test_no_analysis_skips_the_summary_analysis_and_says_so(tmp_path, capsys):
    assert main(["--system", "paper_eq12", "--out", str(tmp_path), *TINY]) == 0  # TINY has --no-analysis
    assert "analysis skipped (--no-analysis); region: box volume 4" in capsys.readouterr().out
    s = json.loads((_run_dir(tmp_path) / "summary.json").read_text())
    assert s["converged_fraction"] is None and s["spurious_equilibria"] is None and s["domain_volume"] == 4.0
    assert json.loads((_run_dir(tmp_path) / "config.json").read_text())["analysis"] is False
