"""``python -m nlc.verify RUN_DIR``: re-verify a saved run (local certificate + interval B&B).

Writes ``RUN_DIR/verify.json`` and prints the verdict. Exit codes: 0 certified, 1 not
certified (unknown or counterexamples), 2 usage error.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nlc.verify", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--time-limit", type=float, default=120.0)
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    from .certify import certify
    from .loop import load_run
    d = Path(args.run_dir)
    try:
        _, system, vnet, ctrl = load_run(d)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        print(f"error: cannot load {d}: {e}", file=sys.stderr)
        return 2
    cert = certify(system, vnet, ctrl, time_limit=args.time_limit)
    out = cert.as_dict()
    (d / "verify.json").write_text(json.dumps(out, indent=2))
    print(f"{cert.status}: {cert.reason}")
    print(f"boxes {cert.boxes}, {cert.wall_time_s:.1f} s; local certificate radius {cert.local.rho:.3g}"
          + (f"; certified level {cert.level:.4g}, area fraction {cert.area_fraction:.3f}" if cert.certified else ""))
    return 0 if cert.certified else 1


if __name__ == "__main__":
    sys.exit(main())
