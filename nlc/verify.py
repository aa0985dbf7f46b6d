"""``python -m nlc.verify RUN_DIR``: re-verify a saved run (local certificate + interval B&B).

Writes ``RUN_DIR/verify.json`` and prints the verdict (``--json``: one JSON object on stdout
instead of the text). The budget is ``--max-boxes`` boxes (deterministic: the same networks get
the same verdict on any machine, idle or busy); ``--time-limit`` adds a wall-clock limit,
reported as ``stopped_by: time_limit`` when it is what ended the run. ``--jobs N`` runs the
branch and bound on N local worker processes (a Dask ``LocalCluster``), ``--scheduler ADDRESS``
on an existing Dask cluster; a search that completes processes the same boxes as the serial one.
Exit codes: 0 certified, 1 not certified (unknown, counterexamples or a refused premise), 2 usage
error, 3 a runtime failure (a cluster lost mid-run).

A model trained elsewhere, and a claim of the field's form (``nlc.band.certify_band``):
``python -m nlc.verify --system NAME --vnet-from V.pt --controller-from U.pt --band C1 C2
[--box H1,...,Hn] [--controller-scale S] [--import my_models.py] [--json]``, where ``V.pt`` is an
``nn.Sequential`` saved with ``torch.save(model, path)``, an ONNX file ``V.onnx`` of the same layers
(needs ``pip install onnx``), or ``MODULE:OBJECT`` / ``FILE.py:OBJECT``,
and ``--box`` gives the half-widths of the box (default the system's domain). Without ``--band``
the same models get this project's own certificate (a region of attraction ``{V <= c}``) on
``V(x) - V(0)`` and ``u = h(x) - h(0)``, in the box: it needs V's minimum at the origin.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from falsifiers.verify import DEFAULT_FILL, DEFAULT_MAX_BOXES, RELAXATIONS
from .cli import EXIT_NOT_CERTIFIED, EXIT_OK, EXIT_RUNTIME, Parser, fail


def _count(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def _positive(kind):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return v
    return parse


def parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m nlc.verify", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", nargs="?", help="a run directory of nlc.run (or give --system and --vnet-from: a model trained elsewhere)")
    p.add_argument("--system", help="with --vnet-from: the system (a registered name)")
    p.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                   help="with --vnet-from: import a module or .py file that registers systems (repeatable; a run "
                        "directory imports the modules its config.json names)")
    p.add_argument("--vnet-from", metavar="FILE.pt|FILE.onnx|MODULE:OBJ", help="V, a torch nn.Sequential (.pt), an ONNX file (.onnx) or MODULE:OBJ: a model trained elsewhere")
    p.add_argument("--controller-from", metavar="FILE.pt|FILE.onnx|MODULE:OBJ",
                   help="with --vnet-from: the controller network (default none: u = 0)")
    p.add_argument("--controller-scale", type=float, default=None,
                   help="u = scale * tanh(h(x) - h(0)) (default: u = h(x) - h(0))")
    p.add_argument("--band", nargs=2, type=float, metavar=("C1", "C2"),  # with --vnet-from
                   help="prove V' < 0 on {x in the box : C1 <= V(x) <= C2}")
    p.add_argument("--box", help="with --vnet-from: half-widths H1,...,Hn of the box (default the system's domain)")
    p.add_argument("--max-boxes", type=_positive(int), default=DEFAULT_MAX_BOXES,
                   help=f"boxes the verifier may process in all (default {DEFAULT_MAX_BOXES:,})")
    p.add_argument("--time-limit", type=_positive(float), default=None,
                   help="seconds before giving up (default: no clock)")
    p.add_argument("--json", action="store_true", help="print one JSON object (status, reason, boxes, ...)")
    p.add_argument("--relaxation", choices=list(RELAXATIONS), default="affine",
                   help="how a box is bounded (default affine: the linear relaxation)")
    p.add_argument("--branching", choices=("widest", "sensitivity"), default="widest",
                   help="which side of a box is split (default widest)")
    p.add_argument("--fill", type=_count, default=DEFAULT_FILL,
                   help=f"where few boxes are undecided, split each into enough pieces to bound about FILL "
                        f"boxes at once (default {DEFAULT_FILL}; 0 bisects once; more pays on a GPU)")
    p.add_argument("--coordinates", choices=("auto", "state", "whitened"), default="auto",
                   help="split boxes of the state or of z = L^T x, with L L^T the local certificate's P "
                        "(default auto: the state up to 3 states, whitened above)")
    p.add_argument("--jobs", type=_positive(int), default=1,
                   help="worker processes for the branch and bound (a local Dask cluster; needs dask)")
    p.add_argument("--scheduler", help="address of a Dask scheduler to run the branch and bound on")
    p.add_argument("--scheduler-timeout", type=_positive(float), default=5.0,
                   help="seconds to wait for the scheduler (default 5)")
    p.add_argument("--device", default="cpu",
                   help="torch device of the branch and bound: cpu (default), cuda or cuda:N (docs/certificate.md, 'Devices')")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1, as nlc.run: safe beside other busy processes; docs/guide.md, 'Threads')")
    return p


def main(argv=None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    import os

    import torch
    if args.threads < 0:
        return fail(f"--threads expects 0 (one per core) or a positive count, got {args.threads}")
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    if args.vnet_from is not None or args.band is not None:
        return _external(args)
    if args.run_dir is None:
        return fail("give a run directory, or --system NAME and --vnet-from FILE (with --band C1 C2 for a band claim)")
    if args.jobs > 1 and args.scheduler:
        return fail("give --jobs (local processes) or --scheduler (a cluster), not both")
    return _run_dir(args)


def _run_dir(args) -> int:
    """Re-verify a saved run directory (this project's certificate)."""
    from nlc_registry import RunFailure, UsageError
    from .certificate import certify
    from .rundir import load_run
    d = Path(args.run_dir)
    executor = None
    try:
        _, system, vnet, ctrl = load_run(d)
        if args.scheduler:
            from .cluster import DaskExecutor
            executor = DaskExecutor.connect(args.scheduler, timeout=args.scheduler_timeout)
        elif args.jobs > 1:
            from .cluster import DaskExecutor
            executor = DaskExecutor.local(args.jobs)
        cert = certify(system, vnet, ctrl, time_limit=args.time_limit, max_boxes=args.max_boxes,
                       relaxation=args.relaxation, branching=args.branching, executor=executor,
                       coordinates=args.coordinates, device=args.device, fill=args.fill)
    except UsageError as e:
        return fail(str(e))
    except (RunFailure, OSError) as e:
        return fail(f"the verification failed: {e}", EXIT_RUNTIME)
    finally:
        if executor is not None:
            executor.close()
    return _report(cert, args, d / "verify.json")


def _report(cert, args, path=None) -> int:
    """Print a certificate of :func:`nlc.certify` (and write it to ``path``); the exit code."""
    out = cert.as_dict()
    out["seconds"] = out["wall_time_s"]
    if path is not None:
        try:
            path.write_text(json.dumps(out, indent=2))
        except OSError as e:
            print(f"warning: could not write {path}: {e}", file=sys.stderr)
    if args.json:
        keys = ("status", "reason", "stopped_by", "boxes", "seconds", "level", "area_fraction", "certified")
        print(json.dumps({k: out[k] for k in keys}))
    else:
        print(f"{cert.status}: {cert.reason}")
        print(f"boxes {cert.boxes}, {cert.wall_time_s:.1f} s; local certificate radius {cert.local.rho:.3g}"
              + (f"; certified level {cert.level:.4g}, area fraction {cert.area_fraction:.3f}" if cert.certified else ""))
    return EXIT_OK if cert.certified else EXIT_NOT_CERTIFIED


def _load_model(spec: str):
    """An ``nn.Module`` from ``FILE.pt`` (``torch.save(model)``), ``FILE.onnx`` or ``MODULE:OBJ`` / ``FILE.py:OBJ``."""
    import torch
    from nlc_registry import ParameterError
    from .plugins import module
    if spec.endswith(".onnx"):
        from .external import sequential_from_onnx
        return sequential_from_onnx(spec)
    if spec.endswith((".pt", ".pth")):
        try:
            return torch.load(spec, map_location="cpu", weights_only=False)
        except (OSError, RuntimeError, EOFError) as e:
            raise ParameterError(f"cannot load {spec}: {e}") from None
    where, sep, name = spec.rpartition(":")
    if not sep or not where:
        raise ParameterError(f"expected FILE.pt or MODULE:OBJECT, got {spec!r}")
    obj = getattr(module(where), name, None)
    if obj is None:
        raise ParameterError(f"{spec}: the module has no object {name!r}")
    return obj


def _external(args) -> int:
    """Models trained elsewhere: the band claim (``--band``), or this project's certificate on
    ``V - V(0)`` and ``u = h(x) - h(0)`` (the controller re-centred), in the box."""
    import systems
    from nlc_registry import ParameterError, RunFailure, UsageError
    from .band import certify_band
    from .certificate import certify
    from .external import controller_from_torch, vnet_from_torch
    from .plugins import import_modules, normalise
    band = args.band is not None
    try:
        if not args.system or not args.vnet_from:
            raise ParameterError("a model trained elsewhere needs --system NAME and --vnet-from FILE.pt|FILE.onnx|MODULE:OBJ")
        if band and not args.band[0] < args.band[1]:
            raise ParameterError(f"--band needs C1 < C2, got {args.band[0]} {args.band[1]}")
        import_modules([normalise(m) for m in args.imports])
        system = systems.make(args.system)
        if args.box:
            try:
                half = [float(h) for h in args.box.split(",")]
            except ValueError:
                raise ParameterError(f"--box expects half-widths H1,...,Hn, got {args.box!r}") from None
            if len(half) != system.n_states:
                raise ParameterError(f"--box has {len(half)} half-widths; {system.name} has {system.n_states} states")
            system = systems.make(args.system, domain=half)
        vnet = vnet_from_torch(_load_model(args.vnet_from), centre=not band)
        if args.controller_from:
            ctrl = controller_from_torch(_load_model(args.controller_from), system, scale=args.controller_scale)
        else:
            import nlc.controllers as controllers
            ctrl = controllers.make("none", system).double()
    except UsageError as e:  # bad input, found before the proof starts
        return fail(str(e))
    try:
        if not band:
            cert = certify(system, vnet, ctrl, time_limit=args.time_limit, max_boxes=args.max_boxes,
                           relaxation=args.relaxation, branching=args.branching, coordinates=args.coordinates,
                           device=args.device, fill=args.fill)
            return _report(cert, args)
        cert = certify_band(system, vnet, ctrl, args.band[0], args.band[1], box=system.domain,
                            max_boxes=args.max_boxes, relaxation=args.relaxation, time_limit=args.time_limit,
                            device=args.device)
    except RunFailure as e:
        return fail(f"the verification failed: {e}", EXIT_RUNTIME)
    out = cert.as_dict()
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{cert.status}: {cert.reason}")
        print(f"boxes {cert.boxes}, {cert.wall_time_s:.1f} s; not claimed: {cert.not_proved}")
    return EXIT_OK if cert.certified else EXIT_NOT_CERTIFIED


if __name__ == "__main__":
    sys.exit(main())
