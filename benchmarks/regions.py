"""The certified regions of a grid's cells, one markdown row per cell, from its ``cells.jsonl``.

    python -m benchmarks.regions benchmarks/results/zubov/pendulum_small_torque [--reference 1380]

Each row: the cell, its status, the certified volume in the box's units and as a fraction of
the box, the simulated fraction of the box that converges (the summary's uniform samples), the
conservatism (certified / simulated), the verifier's boxes and the run's wall time. With
``--reference V`` (a volume from elsewhere, in the same units) the last line counts the cells
whose certified volume reaches it. ``--exact`` adds, for cells whose networks are on disk and
whose V is a quadratic form ``x^T P x`` (checked on samples), the certified ellipsoid's volume
in closed form, ``|B_n| c^(n/2) / sqrt(det P)``, beside the sampled estimate (which every cell
of a grid draws from the same samples, so their errors are alike), and for cells whose V is a
PolarNet the flow's estimate of the certified set's volume (``nlc.certificate.flow_fraction``:
the ball's volume times the mean ``|det D Psi^{-1}|``, precise where uniform samples of a 6-state
box see nothing; summaries made before it keep their sample counts).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def rows(folder: Path) -> list[dict]:
    """The summaries of ``folder/cells.jsonl``, ordered by cell name."""
    path = Path(folder) / "cells.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: give a folder that benchmarks.synthesis wrote (its --out)")
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [entry["summary"] | {"cell": entry["cell"]} for entry in sorted(lines, key=lambda e: e["cell"])]


def ellipsoid_volume(cell_dir: Path, level: float) -> float | None:
    """The volume of ``{V <= level}`` where the cell's V is ``x^T P x`` (its Hessian at 0 over 2
    reproduces V at 256 states of the box to 1e-9) and the ellipsoid's bounding box lies in the
    domain; ``None`` otherwise (no networks on disk, or another V)."""
    import math

    import torch
    from nlc.rundir import load_run

    if not (cell_dir / "vnet.pt").is_file():
        return None
    _, system, vnet, _ = load_run(cell_dir)
    v = vnet.double()
    n = system.n_states
    P = v.value_grad_hessian(torch.zeros(1, n, dtype=torch.float64))[2][0] / 2
    x = system.domain.sample(256, torch.Generator().manual_seed(0), dtype=torch.float64)
    with torch.no_grad():
        vx = v(x)
    if not torch.allclose(vx, ((x @ P) * x).sum(-1), rtol=1e-9, atol=0.0):
        return None
    reach = torch.sqrt(level * torch.diag(torch.linalg.inv(P)))
    if (reach > torch.tensor(system.domain.upper, dtype=torch.float64)).any():
        return None
    ball = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
    return ball * level ** (n / 2) / math.sqrt(float(torch.linalg.det(P)))


def flow_volume(cell_dir: Path, level: float) -> float | None:
    """The flow's estimate of the volume of ``{V <= level}`` where the cell's V is a PolarNet
    (``psi_inverse_logdet``) and ``level`` is certified (so the set lies in the domain);
    ``None`` otherwise (no networks on disk, or another V)."""
    from nlc.certificate import flow_fraction
    from nlc.rundir import load_run

    if not (cell_dir / "vnet.pt").is_file():
        return None
    _, system, vnet, _ = load_run(cell_dir)
    got = flow_fraction(system, vnet.double(), level)
    return None if got is None else got[0] * system.domain.volume()


def table(summaries: list[dict], reference: float | None = None, exact: Path | None = None) -> str:
    """The rows; ``exact``: the grid's folder, whose cells' ellipsoid and flow volumes get columns."""
    extra = " exact volume (quadratic V) | flow volume (PolarNet) |" if exact else ""
    out = ["| cell | status | certified volume |" + extra + " of the box | simulated converging | certified / "
           "simulated | verifier boxes | wall time s |", "|" + " --- |" * (8 + 2 * bool(exact))]
    reached = 0
    for s in summaries:
        vol, frac, sim = s.get("certified_volume"), s.get("certified_area_fraction"), s.get("simulated_roa_fraction")
        boxes = (s.get("certificate") or {}).get("boxes")
        ratio = f"{frac / sim:.2f}" if frac is not None and sim else "-"
        reached += vol is not None and reference is not None and vol >= reference
        col = ""
        if exact:
            level = s.get("certified_level")
            e = None if level is None else ellipsoid_volume(exact / s["cell"], level)
            f = None if level is None else flow_volume(exact / s["cell"], level)
            col = f" {'-' if e is None else f'{e:.4g}'} | {'-' if f is None else f'{f:.4g}'} |"
        out.append(f"| {Path(s['cell']).name} | {s['status']} | {'-' if vol is None else f'{vol:.4g}'} |{col} "
                   f"{'-' if frac is None else f'{frac:.3g}'} | {'-' if sim is None else f'{sim:.3f}'} | {ratio} | "
                   f"{'-' if boxes is None else f'{boxes:,}'} | {s['wall_time_s']:.0f} |")
    if reference is not None:
        out.append(f"\n{reached} of {len(summaries)} cells certify a volume >= {reference:g}.")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.regions", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+")
    p.add_argument("--reference", type=float, help="a certified volume to compare with (same units)")
    p.add_argument("--exact", action="store_true",
                   help="the closed-form volume of cells whose V is a quadratic form and the flow's volume "
                        "estimate of PolarNet cells (needs their networks)")
    a = p.parse_args(argv)
    if a.exact and len(a.folders) != 1:
        p.error("--exact reads the networks of one folder's cells: give one folder")
    try:
        summaries = [s for f in a.folders for s in rows(Path(f))]
    except (FileNotFoundError, json.JSONDecodeError, KeyError) as e:
        print(f"benchmarks.regions: {e}", file=sys.stderr)
        return 2
    print(table(summaries, a.reference, Path(a.folders[0]) if a.exact else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
