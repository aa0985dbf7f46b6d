"""``python -m nlc.verify RUN_DIR``: re-verify a saved run (local certificate + interval B&B).

Writes ``RUN_DIR/verify.json`` and prints the verdict (``--json``: one JSON object on stdout
instead of the text). The budget is ``--max-boxes`` boxes (deterministic: the same networks get
the same verdict on any machine, idle or busy); ``--time-limit`` adds a wall-clock limit,
reported as ``stopped_by: time_limit`` when it is what ended the run. ``--jobs N`` runs the
branch and bound on N local worker processes (a Dask ``LocalCluster``), ``--scheduler ADDRESS``
on an existing Dask cluster; a search that completes processes the same boxes as the serial one.
Exit codes: 0 certified, 1 not certified (unknown, counterexamples or a refused premise), 2 usage
error, 3 a runtime failure (a cluster lost mid-run).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from falsifiers.verify import DEFAULT_MAX_BOXES, RELAXATIONS


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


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


def main(argv=None) -> int:
    p = _Parser(prog="python -m nlc.verify", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--max-boxes", type=_positive(int), default=DEFAULT_MAX_BOXES,
                   help=f"boxes the verifier may process in all (default {DEFAULT_MAX_BOXES:,})")
    p.add_argument("--time-limit", type=_positive(float), default=None,
                   help="seconds before giving up (default: no clock)")
    p.add_argument("--json", action="store_true", help="print one JSON object (status, reason, boxes, ...)")
    p.add_argument("--relaxation", choices=RELAXATIONS, default="affine",
                   help="how a box is bounded (default affine: the linear relaxation)")
    p.add_argument("--branching", choices=("widest", "sensitivity"), default="widest",
                   help="which side of a box is split (default widest)")
    p.add_argument("--coordinates", choices=("auto", "state", "whitened"), default="auto",
                   help="split boxes of the state or of z = L^T x, with L L^T the local certificate's P "
                        "(default auto: the state up to 3 states, whitened above)")
    p.add_argument("--jobs", type=_positive(int), default=1,
                   help="worker processes for the branch and bound (a local Dask cluster; needs dask)")
    p.add_argument("--scheduler", help="address of a Dask scheduler to run the branch and bound on")
    p.add_argument("--scheduler-timeout", type=_positive(float), default=5.0,
                   help="seconds to wait for the scheduler (default 5)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1, as nlc.run: two threads beside a busy process were 4.6x slower)")
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    import os

    import torch

    from .certify import certify
    from .rundir import load_run
    if args.threads < 0:
        print(f"error: --threads expects 0 (one per core) or a positive count, got {args.threads}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    d = Path(args.run_dir)
    try:
        _, system, vnet, ctrl = load_run(d)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        print(f"error: cannot load {d}: {e}", file=sys.stderr)
        return 2
    if args.jobs > 1 and args.scheduler:
        print("error: give --jobs (local processes) or --scheduler (a cluster), not both", file=sys.stderr)
        return 2
    from nlc_registry import ParameterError
    executor = None
    try:
        if args.scheduler:
            from .cluster import DaskExecutor
            executor = DaskExecutor.connect(args.scheduler, timeout=args.scheduler_timeout)
        elif args.jobs > 1:
            from .cluster import DaskExecutor
            executor = DaskExecutor.local(args.jobs)
    except ParameterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        cert = certify(system, vnet, ctrl, time_limit=args.time_limit, max_boxes=args.max_boxes,
                       relaxation=args.relaxation, branching=args.branching, executor=executor,
                       coordinates=args.coordinates)
    except (OSError, RuntimeError) as e:
        print(f"error: the verification failed: {e}", file=sys.stderr)
        return 3
    finally:
        if executor is not None:
            executor.close()
    out = cert.as_dict()
    out["seconds"] = out["wall_time_s"]
    try:
        (d / "verify.json").write_text(json.dumps(out, indent=2))
    except OSError as e:
        print(f"warning: could not write {d / 'verify.json'}: {e}", file=sys.stderr)
    if args.json:
        keys = ("status", "reason", "stopped_by", "boxes", "seconds", "level", "area_fraction", "certified")
        print(json.dumps({k: out[k] for k in keys}))
    else:
        print(f"{cert.status}: {cert.reason}")
        print(f"boxes {cert.boxes}, {cert.wall_time_s:.1f} s; local certificate radius {cert.local.rho:.3g}"
              + (f"; certified level {cert.level:.4g}, area fraction {cert.area_fraction:.3f}" if cert.certified else ""))
    return 0 if cert.certified else 1


if __name__ == "__main__":
    sys.exit(main())
