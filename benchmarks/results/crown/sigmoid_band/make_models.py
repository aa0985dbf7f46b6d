"""The run directory's V and controller as nn.Sequential files: python make_models.py RUN_DIR."""
import math
import sys

import torch
from nlc.rundir import load_run

_, system, v, u = load_run(sys.argv[1])
v = v.double(); u = u.double()
lin = [l for l in v.h.layers]
seq = []
for i, l in enumerate(lin):
    L = torch.nn.Linear(l.in_features, l.out_features, bias=True).double()
    with torch.no_grad():
        L.weight.copy_(l.weight)
        if l.bias is not None: L.bias.copy_(l.bias)
        else: L.bias.zero_()
    seq.append(L)
    if i < len(lin) - 1: seq.append(torch.nn.Tanh())
with torch.no_grad():
    h0 = v.h(torch.zeros(1, 4, dtype=torch.float64))[0, 0]
    seq[-1].bias.sub_(h0)
seq.append(torch.nn.Sigmoid())
V = torch.nn.Sequential(*seq)
x = torch.rand(1000, 4, dtype=torch.float64) * 2 - 1
with torch.no_grad():
    print("check", (torch.sigmoid(v(x)) - V(x)[:, 0]).abs().max().item())
torch.save(V, "/tmp/li_V.pt")
U = torch.nn.Sequential(torch.nn.Linear(4, 1, bias=False)).double()
with torch.no_grad(): U[0].weight.copy_(-u.K.double())
print("u check", (U(x) - u(x)).abs().max().item())
torch.save(U, "/tmp/li_U.pt")
for h in (1e-5, 2e-5, 5e-4):
    print(h, repr(1/(1+math.exp(-h))))
