"""A run's `mlp` V and linear controller as nn.Sequential files, V in the published form
``sigmoid(h(x) - h(0))``: ``python make_models.py RUN_DIR [OUT_DIR]`` writes ``li_V.pt`` and
``li_U.pt`` (``OUT_DIR`` defaults to /tmp) and prints the band ends ``sigmoid(h)`` used."""
import math
import sys
from pathlib import Path

import torch


def sequential_v(v) -> torch.nn.Sequential:
    """``sigmoid(h(x) - h(0))`` for an `mlp` V ``h(x) - h(0)``: h's layers, the last bias minus h(0)."""
    layers = list(v.h.layers)
    seq = []
    for i, layer in enumerate(layers):
        lin = torch.nn.Linear(layer.in_features, layer.out_features).double()
        with torch.no_grad():
            lin.weight.copy_(layer.weight)
            lin.bias.copy_(layer.bias if layer.bias is not None else torch.zeros_like(lin.bias))
        seq += [lin] + ([torch.nn.Tanh()] if i < len(layers) - 1 else [])
    with torch.no_grad():
        seq[-1].bias.sub_(v.h(torch.zeros(1, v.n_states, dtype=torch.float64))[0, 0])
    return torch.nn.Sequential(*seq, torch.nn.Sigmoid())


def main(argv) -> int:
    from nlc.rundir import load_run

    out = Path(argv[1] if len(argv) > 1 else "/tmp")
    _, system, v, u = load_run(argv[0])
    v, u = v.double(), u.double()
    V = sequential_v(v)
    U = torch.nn.Sequential(torch.nn.Linear(system.n_states, system.n_inputs, bias=False)).double()
    with torch.no_grad():
        U[0].weight.copy_(-u.K.double())  # u = -K x
    x = torch.rand(1000, system.n_states, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        print("V check", float((torch.sigmoid(v(x)) - V(x)[:, 0]).abs().max()))
        print("u check", float((U(x) - u(x)).abs().max()))
    torch.save(V, out / "li_V.pt")
    torch.save(U, out / "li_U.pt")
    for h in (1e-5, 2e-4, 5e-4):
        print(f"h = {h:g}: V = {1 / (1 + math.exp(-h))!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
