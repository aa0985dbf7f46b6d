"""``python -m nlc.run``: train a controller and a Lyapunov function, falsify, write a run directory.

Exit codes: 0 the run finished (whatever its status; see summary.json), 2 a usage or
configuration error, 3 a runtime failure (diverged training, unavailable solver), 130
interrupted (Ctrl-C; the checkpoint is kept and the resume command printed).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from .cli import EXIT_INTERRUPTED, EXIT_OK, EXIT_RUNTIME, Parser, fail

if TYPE_CHECKING:  # the CLI imports torch and the config only when it runs (a fast --help)
    from .config import RunConfig


def parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m nlc.run", description=__doc__.split("\n\n")[0],
                epilog="Exit codes: 0 finished, 2 usage/config error, 3 runtime failure, 130 interrupted.")
    p.add_argument("--system", help="registered system (see --list)")
    p.add_argument("--vnet", help="registered V network")
    p.add_argument("--controller", help="registered controller")
    p.add_argument("--falsifier", help="registered falsifier")
    p.add_argument("--trainer", help="training recipe: cegis (default), wei2023, wei2025, zubov (large regions: "
                   "Zubov-guided first stage, then cegis on a sublevel set)")
    p.add_argument("--verifier", choices=["interval", "dreal", "none"],
                   help="verifier run when the falsifier is clean (interval; dreal needs dReal)")
    p.add_argument("--seed", type=int)
    p.add_argument("--iterations", type=int, help="loop iterations (budget)")
    p.add_argument("--steps", type=int, dest="steps_per_iteration", help="training steps per iteration")
    p.add_argument("--device", help="cpu or cuda")
    p.add_argument("--dtype", choices=["float32", "float64"])
    p.add_argument("--out", help="folder for run directories (default runs/)")
    p.add_argument("--config", help="JSON or YAML file with any settings; flags override it")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting, e.g. --set loop.lr_v=1e-3 --set vnet.params.width=16")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-analysis", action="store_true",
                   help="skip the summary's analysis (equilibria, critical points, trajectories, figure)")
    p.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                   help="import a module or .py file that registers systems, V networks, ... before names are "
                        "resolved (repeatable; also NLC_IMPORT=mod1,mod2); recorded in the run's config.json")
    p.add_argument("--slice", metavar="I,J", help="the two states the figure shows for n >= 3 (default 0,1; others at 0)")
    p.add_argument("--threads", type=int, help="torch threads (default 1: safe on a shared machine; 0 = one per core)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its last checkpoint")
    p.add_argument("--list", action="store_true", help="list registered components and exit")
    p.add_argument("--verbose", action="store_true", help="with --list: each component's parameters and defaults")
    p.add_argument("--quiet", action="store_true")
    return p


def _load_file(path: str) -> dict:
    from .config import ConfigError
    f = Path(path)
    if not f.is_file():
        raise ConfigError(f"--config {path}: no such file")
    text = f.read_text()
    try:
        if f.suffix in (".yaml", ".yml"):
            import yaml
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:
        raise ConfigError(f"--config {path}: cannot parse ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def config_from_args(args) -> "RunConfig":
    from .config import ConfigError, RunConfig, apply_setting
    data = RunConfig().to_dict()
    if args.config:
        for k, v in _load_file(args.config).items():
            if isinstance(v, dict) and isinstance(data.get(k), dict) and k not in ("system", "vnet", "controller", "falsifier"):
                data[k] = {**data[k], **v}
            else:
                data[k] = v
    for comp in ("system", "vnet", "controller", "falsifier"):
        name = getattr(args, comp)
        if name is not None:
            data[comp] = {"name": name, "params": {}}
    data["imports"] = list(dict.fromkeys([*data.get("imports", []), *_imports(args)]))
    for key in ("trainer", "verifier", "seed", "device", "dtype", "out", "threads"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    for key in ("iterations", "steps_per_iteration"):
        if getattr(args, key) is not None:
            data["loop"][key] = getattr(args, key)
    if args.no_figures:
        data["figures"] = False
    if args.no_analysis:
        data["analysis"] = False
    if args.slice is not None:
        try:
            data["figure_slice"] = [int(k) for k in args.slice.split(",")]
        except ValueError:
            raise ConfigError(f"--slice expects two state indices like 0,1, got {args.slice!r}") from None
    for item in args.set:
        apply_setting(data, item)
    return RunConfig.from_dict(data)


def _imports(args) -> list[str]:
    from .plugins import from_environment, normalise
    return [*from_environment(), *(normalise(m) for m in args.imports)]


def _list(verbose: bool = False):
    import falsifiers, systems
    from . import controllers, trainers, vnets
    families = [("systems", systems.names(), systems.parameters), ("V networks", vnets.names(), vnets.parameters),
                ("controllers", controllers.names(), controllers.parameters),
                ("falsifiers", falsifiers.names(), falsifiers.parameters),
                ("trainers", trainers.names(), lambda n: {} if n == "cegis" else trainers.TRAINERS.parameters(n))]
    for title, names, params in families:
        print(f"{title + ':':13s}", ", ".join(names))
        if verbose:
            for n in names:
                p = {k: v for k, v in params(n).items() if k not in ("gen", "progress", "system", "vnet", "ctrl")}
                print(f"    {n}: " + (", ".join(f"{k}={v!r}" for k, v in p.items()) or "(no parameters)"))


def _print_summary(res):
    from .trainers import REFINED
    s = res.summary
    print(f"status: {s['status']}   iterations: {s['iterations']}   wall time: {s['wall_time_s']:.1f} s")
    cex = [c for c in s["counterexamples_per_iteration"] if c is not None]
    print(f"counterexamples per {'iteration' if s.get('trainer', 'cegis') in ('cegis', *REFINED) else 'final check'}: {cex}")
    certified = (f"; certified volume {s['certified_volume']:.4g}" if s.get("certified_volume") is not None else "")
    if s.get("converged_fraction") is None:  # --no-analysis
        print(f"analysis skipped (--no-analysis); region: box volume {s['domain_volume']:.4g}{certified}")
    else:
        print(f"spurious closed-loop equilibria: {len(s['spurious_equilibria'])}   "
              f"critical points of V away from 0: {len(s['critical_points'])}")
        print(f"trajectories converging: {s['converged_fraction'] * s['n_trajectories']:.0f}/{s['n_trajectories']}   "
              f"estimated RoA level: {s['roa_level_estimate']}  (area fraction {s['roa_area_fraction_estimate']:.3f})")
        print(f"region: box volume {s['domain_volume']:.4g}; {s['simulated_roa_fraction']:.3f} of "
              f"{s['simulated_roa_samples']} uniform samples converge in simulation" + certified
              + (f" ({s['certified_of_simulated']:.2f} of the simulated)"
                 if s.get("certified_of_simulated") is not None else ""))
    if s.get("certificate"):
        c = s["certificate"]
        print(f"verifier: {c['status']} — {c['reason']}; {c['boxes']} boxes, {c['wall_time_s']:.1f} s"
              + (f"; certified level {c['level']:.4g}, area fraction {c['area_fraction']:.3f}" if c["certified"] else "")
              + (f" (the networks of iteration {c['iteration']}, the largest set certified)"
                 if c.get("iteration") is not None and c["iteration"] != s["iterations"] else ""))
    print(f"run directory: {res.run_dir}")


def main(argv=None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2), already printed by argparse
        return int(e.code or 0)
    from nlc_registry import RunFailure, UnknownNameError, UsageError
    if args.list:
        from .plugins import import_modules
        try:
            import_modules(_imports(args))
        except UsageError as e:
            return fail(str(e))
        _list(args.verbose)
        return EXIT_OK
    if args.resume:
        fixed = [f"--{k.replace('_', '-')}" for k in ("system", "vnet", "controller", "falsifier", "trainer",
                                                     "verifier", "seed", "steps_per_iteration",
                                                     "device", "dtype", "out", "config", "threads", "slice")
                 if getattr(args, k) is not None] + (["--set"] if args.set else []) + \
                (["--no-figures"] if args.no_figures else []) + (["--no-analysis"] if args.no_analysis else []) + \
                (["--import"] if args.imports else [])
        is_run = (Path(args.resume) / "config.json").is_file() and (Path(args.resume) / "checkpoint.pt").is_file()
        if fixed and is_run:  # (a path that is no run directory is reported as such below)
            return fail(f"--resume continues a run with the settings in its config.json; {', '.join(fixed)} "
                        "cannot be changed on a resumed run (only --iterations N, to go on further; start a new run, "
                        "or re-verify a finished one with python -m nlc.verify RUN_DIR --max-boxes N)")
    from .allocator import retain_freed_memory
    from .loop import Interrupted, synthesise

    retain_freed_memory()
    if not args.quiet and not sys.stderr.isatty():  # a log line per iteration when redirected
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        if args.resume:
            res = synthesise(resume=args.resume, progress=not args.quiet, iterations=args.iterations)
        else:
            res = synthesise(config_from_args(args), progress=not args.quiet)
    except UsageError as e:  # bad input, found before the loop starts
        hint = (" A component defined in your own module or file: --import MODULE_OR_FILE."
                if isinstance(e, UnknownNameError) else "")
        return fail(f"{e}{hint}")
    except (RunFailure, OSError) as e:  # the run could not go on (its checkpoint stays on disk)
        return fail(str(e), EXIT_RUNTIME)
    except Interrupted as e:
        print(f"\n{e}", file=sys.stderr)
        return EXIT_INTERRUPTED
    # anything else is a bug: it raises with its traceback (exit 1)
    _print_summary(res)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
