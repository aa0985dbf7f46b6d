"""Verifier cost on saved runs: ``python -m benchmarks.verify_scaling RUN_DIR [RUN_DIR ...]``.

For each run directory (``config.json``, ``vnet.pt``, ``controller.pt``) it certifies the saved
networks once per bounding and branching setting and prints a markdown table: status, boxes, seconds, the
certified level and the certified fraction of the domain. ``--rigid-body`` adds the 3-state
closed form (``u = -w``, quadratic V from the LMI). Run it alone on the machine (or with
``OMP_NUM_THREADS=1``): the seconds column is wall time; the boxes column does not depend on load.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _rows(name, system, vnet, ctrl, settings, max_boxes):
    from nlc.certificate import certify

    for relaxation, branching, coordinates in settings:
        t = time.perf_counter()
        cert = certify(system, vnet, ctrl, max_boxes=max_boxes, relaxation=relaxation, branching=branching,
                       coordinates=coordinates)
        wall = time.perf_counter() - t
        level = "-" if cert.level is None else f"{cert.level:.4g}"
        frac = "-" if cert.area_fraction is None else f"{cert.area_fraction:.3g}"
        volume = "-" if cert.area_fraction is None else f"{cert.area_fraction * system.domain.volume():.4g}"
        yield (f"| {name} | {system.n_states} | {relaxation} | {branching} | {coordinates} | {cert.status} | {cert.boxes:,} "
               f"| {wall:.1f} | {level} | {frac} | {volume} |")


def _lqr_closed_form(name, scale, v_kind="lyapunov"):
    """``u = -Kx`` from LQR on the linearisation (``Q = R = I``) and ``V = x'Px``: ``P`` solves
    the closed loop's Lyapunov equation ``A_cl' P + P A_cl = -I`` (``"lyapunov"``), or is the
    Riccati solution ``S``, the LQR cost-to-go (``"riccati"``). ``scale``: a factor on the
    system's box, or its half-widths (a sequence)."""
    import scipy.linalg
    import nlc.controllers as controllers
    import nlc.vnets as vnets
    import systems
    from nlc.lqr import lqr
    base = systems.make(name)
    half = ([float(h) for h in scale] if isinstance(scale, (list, tuple))
            else [scale * float(h) for h in base.domain.upper])
    sys_ = systems.make(name, domain=half)
    A, B = sys_.linearize()
    K, S = lqr(A, B)
    if v_kind == "lyapunov":
        S = scipy.linalg.solve_continuous_lyapunov((A - B @ np.asarray(K)).T, -np.eye(sys_.n_states))
    u = controllers.make("linear", sys_, K=K.tolist()).double()
    v = vnets.make("quadratic", sys_.n_states, P=np.asarray(S).tolist()).double()
    return sys_, u, v


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.verify_scaling", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="*")
    p.add_argument("--settings", nargs="+", default=["affine/sensitivity", "centred/sensitivity", "centred/widest"],
                   help="RELAXATION/BRANCHING[/COORDINATES] settings to compare (relaxation: affine, "
                        "affine+centred, centred, natural; branching: sensitivity, widest; coordinates: state "
                        "(default), whitened)")
    p.add_argument("--max-boxes", type=int, default=1_000_000)
    p.add_argument("--rigid-body", action="store_true")
    p.add_argument("--lqr", nargs="+", default=[], metavar="SYSTEM[:SCALE|:H1,H2,...]",
                   help="add the closed form u = -Kx (LQR on the linearisation, Q = R = I) with a quadratic V "
                        "(--lqr-v), on the system's box scaled by SCALE, or on the box of half-widths H1,H2,... "
                        "(cartpole:3.6,2.4,12,12 is Li et al.'s)")
    p.add_argument("--lqr-v", choices=["lyapunov", "riccati"], default="lyapunov",
                   help="the closed form's V: the closed loop's Lyapunov equation with Q = I (default) or "
                        "the Riccati solution")
    a = p.parse_args(argv)
    from falsifiers.verify import RELAXATIONS
    settings = [tuple(x.split("/")) + (("state",) if x.count("/") == 1 else ()) for x in a.settings]
    for triple in settings:
        if len(triple) != 3 or triple[0] not in RELAXATIONS or triple[1] not in ("sensitivity", "widest") \
                or triple[2] not in ("state", "whitened"):
            p.error("--settings expects RELAXATION/BRANCHING[/COORDINATES] such as affine/widest/whitened, "
                    f"got {'/'.join(triple)!r}")
    from pathlib import Path
    from nlc.rundir import load_run

    print("| run | n | relaxation | branching | coordinates | status | boxes | seconds | certified level | certified fraction "
          "| certified volume |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for run in a.runs:
        try:
            _, system, vnet, ctrl = load_run(run)
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        for row in _rows(Path(run).name, system, vnet, ctrl, settings, a.max_boxes):
            print(row, flush=True)
    if a.rigid_body:
        import nlc.controllers as controllers
        import nlc.vnets as vnets
        import systems
        from nlc.lqr import lyapunov_lmi
        sys_ = systems.make("rigid_body")
        u = controllers.make("linear", sys_, K=np.eye(3).tolist()).double()
        A, B = sys_.linearize()
        v = vnets.make("quadratic", 3, P=lyapunov_lmi(A - B @ np.eye(3)).tolist()).double()
        for row in _rows("rigid_body (u = -w, LMI quadratic V)", sys_, v, u, settings, a.max_boxes):
            print(row, flush=True)
    for spec in a.lqr:
        name, _, scale = spec.partition(":")
        try:
            factor = [float(h) for h in scale.split(",")] if "," in scale else float(scale) if scale else 1.0
        except ValueError:
            p.error(f"--lqr expects SYSTEM[:SCALE|:H1,H2,...] such as cartpole:0.5 or cartpole:3.6,2.4,12,12, got {spec!r}")
        sys_, u, v = _lqr_closed_form(name, factor, a.lqr_v)
        box = "" if not scale else f", box x {scale}" if "," not in scale else f", box of half-widths ({scale})"
        label = f"{name} (LQR u = -Kx, {a.lqr_v} V{box})"
        for row in _rows(label, sys_, v, u, settings, a.max_boxes):
            print(row, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
